//! The data pipeline's random numbers: SplitMix64 streams derived from the run's seed and the
//! position they are used at (iteration, batch slot, camera), so every batch is a pure function
//! of `(seed, iteration)`. That makes the loader's output independent of the number of worker
//! threads and of the order they finish in, and a resumed run sees the batches it would have
//! seen (the data cursor is just the iteration).

/// A SplitMix64 generator (Steele, Lea and Flood 2014): `state += 0x9e3779b97f4a7c15`, output
/// the state through two xor-shift-multiply rounds.
#[derive(Debug, Clone)]
pub struct Rng {
    state: u64,
}

const GOLDEN: u64 = 0x9e37_79b9_7f4a_7c15;

fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

impl Rng {
    /// A stream for `seed` and a path of integers naming where it is used, e.g.
    /// `[purpose, iteration, slot]`; different paths give independent streams.
    ///
    /// ```
    /// use nrseg::data::rng::Rng;
    /// let a = Rng::derive(7, &[1, 2]).next_u64();
    /// assert_eq!(a, Rng::derive(7, &[1, 2]).next_u64());
    /// assert_ne!(a, Rng::derive(7, &[2, 1]).next_u64());
    /// ```
    pub fn derive(seed: u64, path: &[u64]) -> Self {
        let state = path.iter().fold(mix(seed ^ GOLDEN), |h, &p| mix(h ^ mix(p.wrapping_add(GOLDEN))));
        Rng { state }
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(GOLDEN);
        mix(self.state)
    }

    /// Uniform in `[0, 1)` with 53 random bits.
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1_u64 << 53) as f64
    }

    /// Uniform in `[lo, hi)` (`lo` when `hi <= lo`).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        if hi <= lo { lo } else { lo + (hi - lo) * self.unit() }
    }

    /// Uniform in `0..n` (`n > 0`), by multiply-shift (bias below 2^-32 for any `n` used here).
    pub fn below(&mut self, n: usize) -> usize {
        ((u128::from(self.next_u64()) * n as u128) >> 64) as usize
    }

    /// A random permutation of `0..n` (Fisher-Yates).
    pub fn permutation(&mut self, n: usize) -> Vec<usize> {
        let mut p: Vec<usize> = (0..n).collect();
        for i in (1..n).rev() {
            p.swap(i, self.below(i + 1));
        }
        p
    }
}
