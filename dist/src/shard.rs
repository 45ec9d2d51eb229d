//! Which part of the data each rank reads: the rule that makes N ranks with batch B train on
//! what one process with batch N x B would.
//!
//! **Training batches.** Every rank plans the *global* batch of N x B slots, exactly as one
//! process with batch N x B would (the samplers here draw each slot from `(seed, iteration,
//! slot)`, so the plan is the same on every rank), and rank r takes the contiguous block of
//! slots `r B .. (r + 1) B` ([`Shard::batch`]). The ranks' batches, concatenated in rank order,
//! are the global batch: the labelled slots, the synthetic frames among them (with the world
//! each slot drew), the target slots and the streams (stream k of the global batch is stream
//! `k - r B` of rank r) alike, with each slot's augmentation unchanged. A global batch that N
//! does not divide has no such split and is refused; with a per-rank `--batch` it cannot occur.
//! An epoch's remainder (the last `len mod (N B)` frames of a permutation) is dropped, as one
//! process with batch N x B drops it, so every rank runs the same number of steps.
//!
//! **Whole lists** (evaluation frames, which are reduced once at the end rather than per
//! step): rank r takes the contiguous block [`Shard::block`], the first `len mod N` ranks one
//! item more than the others. Nothing is padded or repeated, so summed confusion matrices count
//! every frame exactly once, and consecutive frames stay together on one rank.

use std::ops::Range;

use thiserror::Error;

/// A share that cannot be cut.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum ShardError {
    /// The rank is not below the world size, or the world is empty.
    #[error("rank {rank} is not a rank of a world of {world_size}")]
    Rank {
        /// The rank.
        rank: usize,
        /// The world size.
        world_size: usize,
    },
    /// A global batch the world size does not divide.
    #[error("a global batch of {global} does not split over {world_size} ranks")]
    Uneven {
        /// The global batch.
        global: usize,
        /// The world size.
        world_size: usize,
    },
}

/// One rank's position, for cutting its share.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    rank: usize,
    world_size: usize,
}

impl Shard {
    /// Rank `rank` of `world_size`.
    pub fn new(rank: usize, world_size: usize) -> Result<Self, ShardError> {
        if rank >= world_size {
            return Err(ShardError::Rank { rank, world_size });
        }
        Ok(Shard { rank, world_size })
    }

    /// The whole job as one process.
    pub fn single() -> Self {
        Shard { rank: 0, world_size: 1 }
    }

    /// The rank.
    pub fn rank(self) -> usize {
        self.rank
    }

    /// The world size.
    pub fn world_size(self) -> usize {
        self.world_size
    }

    /// The global batch of `per_rank` slots per rank.
    pub fn global_batch(self, per_rank: usize) -> usize {
        per_rank * self.world_size
    }

    /// This rank's slots of a global batch of `global` slots.
    ///
    /// ```
    /// use nrseg_dist::Shard;
    /// // Rank 1 of 3 with batch 2 takes slots 2 and 3 of the global batch of 6.
    /// assert_eq!(Shard::new(1, 3).unwrap().batch(6).unwrap(), 2..4);
    /// assert!(Shard::new(1, 3).unwrap().batch(7).is_err());
    /// ```
    pub fn batch(self, global: usize) -> Result<Range<usize>, ShardError> {
        if !global.is_multiple_of(self.world_size) {
            return Err(ShardError::Uneven { global, world_size: self.world_size });
        }
        let per_rank = global / self.world_size;
        Ok(self.rank * per_rank..(self.rank + 1) * per_rank)
    }

    /// This rank's share of a global batch's items.
    pub fn split<T>(self, global: &[T]) -> Result<&[T], ShardError> {
        Ok(&global[self.batch(global.len())?])
    }

    /// This rank's block of a list of `len` items: `len / N` each, the first `len mod N`
    /// ranks one more.
    ///
    /// ```
    /// use nrseg_dist::Shard;
    /// let blocks: Vec<_> = (0..3).map(|r| Shard::new(r, 3).unwrap().block(8)).collect();
    /// assert_eq!(blocks, [0..3, 3..6, 6..8]);
    /// ```
    pub fn block(self, len: usize) -> Range<usize> {
        let (base, extra) = (len / self.world_size, len % self.world_size);
        let start = self.rank * base + self.rank.min(extra);
        start..start + base + usize::from(self.rank < extra)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batch_shares_are_disjoint_and_concatenate_to_the_global_batch() {
        for world in 1..=5 {
            for per_rank in 1..=4 {
                let global: Vec<usize> = (0..world * per_rank).map(|i| 100 + i).collect();
                let joined: Vec<usize> =
                    (0..world).flat_map(|r| Shard::new(r, world).unwrap().split(&global).unwrap().to_vec()).collect();
                assert_eq!(joined, global, "world {world}, batch {per_rank}");
                for r in 0..world {
                    assert_eq!(Shard::new(r, world).unwrap().split(&global).unwrap().len(), per_rank);
                }
            }
        }
    }

    #[test]
    fn an_uneven_global_batch_is_refused() {
        assert_eq!(Shard::new(0, 2).unwrap().batch(5), Err(ShardError::Uneven { global: 5, world_size: 2 }));
        assert_eq!(Shard::new(0, 4).unwrap().batch(0), Ok(0..0));
    }

    #[test]
    fn blocks_cover_every_item_once_and_differ_by_at_most_one() {
        for world in 1..=6 {
            for len in 0..=20 {
                let blocks: Vec<Range<usize>> = (0..world).map(|r| Shard::new(r, world).unwrap().block(len)).collect();
                let covered: Vec<usize> = blocks.iter().cloned().flatten().collect();
                assert_eq!(covered, (0..len).collect::<Vec<_>>(), "world {world}, len {len}");
                let sizes: Vec<usize> = blocks.iter().map(ExactSizeIterator::len).collect();
                assert!(sizes.iter().max().unwrap() - sizes.iter().min().unwrap() <= 1);
                assert!(sizes.windows(2).all(|w| w[0] >= w[1]), "larger blocks first: {sizes:?}");
            }
        }
    }

    #[test]
    fn a_rank_outside_the_world_is_refused() {
        assert_eq!(Shard::new(2, 2), Err(ShardError::Rank { rank: 2, world_size: 2 }));
        assert_eq!(Shard::new(0, 0), Err(ShardError::Rank { rank: 0, world_size: 0 }));
        assert_eq!(Shard::single().block(3), 0..3);
    }
}
