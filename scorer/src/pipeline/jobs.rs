//! Which frames a run scores: the samples of the selected scenes in a fixed order, this shard's
//! share of them, and at most `--limit`, each rendered by every world of the run.

use nrseg_schemas::Token;
use nrseg_schemas::nuscenes::index::NuScenesIndex;

/// One shard of a run split over N processes: frame `i` belongs to shard `i mod N`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Shard {
    /// This shard, 0-based.
    pub index: usize,
    /// Number of shards.
    pub count: usize,
}

impl Shard {
    /// Parses `K/N`, `slurm` (`SLURM_ARRAY_TASK_ID - SLURM_ARRAY_TASK_MIN` of
    /// `SLURM_ARRAY_TASK_COUNT`) or `k8s/N` (`JOB_COMPLETION_INDEX` of N), reading variables
    /// through `env`.
    ///
    /// ```
    /// use pgcm::pipeline::jobs::Shard;
    /// let none = |_: &str| None;
    /// assert_eq!(Shard::parse("3/8", none).unwrap(), Shard { index: 3, count: 8 });
    /// assert!(Shard::parse("8/8", none).is_err());
    /// assert!(Shard::parse("1/99999999999", none).unwrap_err().contains("at most 10000"));
    /// let slurm = |k: &str| match k { "SLURM_ARRAY_TASK_ID" => Some("5".into()), "SLURM_ARRAY_TASK_MIN" => Some("1".into()),
    ///     "SLURM_ARRAY_TASK_COUNT" => Some("10".into()), _ => None };
    /// assert_eq!(Shard::parse("slurm", slurm).unwrap(), Shard { index: 4, count: 10 });
    /// ```
    pub fn parse(spec: &str, env: impl Fn(&str) -> Option<String>) -> Result<Self, String> {
        let var = |k: &str| -> Result<usize, String> {
            env(k)
                .ok_or_else(|| format!("--shard {spec}: {k} is not set"))?
                .parse()
                .map_err(|_| format!("--shard {spec}: {k} is not a number"))
        };
        let (index, count) = if spec == "slurm" {
            let min = env("SLURM_ARRAY_TASK_MIN")
                .map_or(Ok(0), |v| v.parse().map_err(|_| "SLURM_ARRAY_TASK_MIN is not a number".to_owned()))?;
            (
                var("SLURM_ARRAY_TASK_ID")?.checked_sub(min).ok_or("SLURM_ARRAY_TASK_ID < SLURM_ARRAY_TASK_MIN")?,
                var("SLURM_ARRAY_TASK_COUNT")?,
            )
        } else if let Some(n) = spec.strip_prefix("k8s/") {
            (var("JOB_COMPLETION_INDEX")?, n.parse().map_err(|_| format!("--shard {spec}: N is not a number"))?)
        } else {
            let (k, n) = spec.split_once('/').ok_or_else(|| format!("--shard {spec}: expected K/N, slurm or k8s/N"))?;
            (
                k.parse().map_err(|_| format!("--shard {spec}: K is not a number"))?,
                n.parse().map_err(|_| format!("--shard {spec}: N is not a number"))?,
            )
        };
        if count > nrseg_schemas::limits::MAX_SHARDS {
            return Err(format!(
                "--shard {spec}: {count} shards; at most {} (shard files are named with four digits, and every \
                 reader of the directory lists the missing ones)",
                nrseg_schemas::limits::MAX_SHARDS
            ));
        }
        if count == 0 || index >= count {
            return Err(format!("--shard {spec}: shard {index} of {count} does not exist (0 <= K < N)"));
        }
        Ok(Shard { index, count })
    }

    /// The output file of this shard inside a run's output directory.
    pub fn file_name(&self) -> String {
        nrseg_schemas::manifest::shard_file_name(self.index, self.count)
    }
}

/// The samples of `scenes` (by name; `None` = every scene), scenes in name order and samples in
/// time order, then this shard's share, then the first `limit`.
pub fn select(
    index: &NuScenesIndex,
    scenes: Option<&[String]>,
    shard: Option<Shard>,
    limit: Option<usize>,
) -> Vec<Token> {
    let mut chosen: Vec<_> = index.scenes().iter().filter(|s| scenes.is_none_or(|l| l.contains(&s.name))).collect();
    chosen.sort_by(|a, b| a.name.cmp(&b.name));
    let all = chosen.into_iter().flat_map(|s| index.scene_samples(s).map(|x| x.token));
    let sharded: Vec<Token> = match shard {
        Some(sh) => all.enumerate().filter(|(i, _)| i % sh.count == sh.index).map(|(_, t)| t).collect(),
        None => all.collect(),
    };
    sharded.into_iter().take(limit.unwrap_or(usize::MAX)).collect()
}

/// One frame of a run: a sample as one of the run's worlds (an index into them) rendered it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameJob {
    /// Index into the run's worlds.
    pub world: usize,
    /// The nuScenes sample.
    pub sample: Token,
}

/// The frames of `worlds` worlds over `samples`: world by world, so a `--variant all` manifest
/// reads as one block per variant, each in the samples' order.
///
/// ```
/// use pgcm::pipeline::jobs::{FrameJob, frames};
/// let (a, b) = ("a".repeat(32).parse().unwrap(), "b".repeat(32).parse().unwrap());
/// let f = frames(2, &[a, b]);
/// assert_eq!(f[1], FrameJob { world: 0, sample: b });
/// assert_eq!(f[2], FrameJob { world: 1, sample: a });
/// ```
pub fn frames(worlds: usize, samples: &[Token]) -> Vec<FrameJob> {
    (0..worlds).flat_map(|world| samples.iter().map(move |&sample| FrameJob { world, sample })).collect()
}
