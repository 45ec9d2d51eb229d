//! The tasks' frame lists (FACTS.md section 8) and the leakage guard.
//!
//! Scene lists come from the dataset's `splits.json` or the published NRSeg lists
//! (`nrseg_schemas::splits::SplitsFile::for_dataset`), restricted to the scenes the dataset has.
//! A scene of the dataset that is in *no* list of the file (another dataset, a fixture) is
//! assigned by the release's rules: city from `log.location` (`boston*`, `singapore*`), night /
//! rain when the lower-cased `scene.description` contains `night` / `rain`, `day` / `dry` the
//! complements; such scenes count as training scenes (`train`, `mini_train`, `new_train`,
//! `<domain>_train` and the whole-domain lists), never as validation scenes.
//!
//! | task | labelled (source) | unlabelled (target, teacher) | evaluation |
//! |---|---|---|---|
//! | `supervised` | `--train-split` (train) | none | `--eval-split` (val) |
//! | `uda --source S --target T` | list `S` (boston, singapore, day, dry) | `T_train` | `T_val` |
//! | `ssl --labelled p/q` | per `train` scene, a consecutive run of `max(1, round(n p / q))` of its `n` frames | the scene's other frames | `val` |
//!
//! The SSL run starts at a position drawn from the seed and the scene name, so the split is the
//! same in every run with the same seed.

use std::fmt;
use std::str::FromStr;

use nrseg_schemas::Token;
use nrseg_schemas::nuscenes::index::NuScenesIndex;
use nrseg_schemas::splits::SplitsFile;
use serde::{Deserialize, Serialize};

use super::DataError;
use super::manifest::SyntheticSet;
use super::rng::Rng;

/// A labelled fraction `p/q` in `(0, 1]`, written `1/8`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct Fraction {
    /// Numerator.
    pub num: u32,
    /// Denominator.
    pub den: u32,
}

impl FromStr for Fraction {
    type Err = String;
    /// ```
    /// use nrseg::data::splits::Fraction;
    /// assert_eq!("1/8".parse::<Fraction>().unwrap(), Fraction { num: 1, den: 8 });
    /// assert!("3/2".parse::<Fraction>().is_err() && "x".parse::<Fraction>().is_err());
    /// ```
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("`{s}` is not a fraction p/q in (0, 1] such as 1/8, 1/4 or 1/2");
        let (p, q) = s.split_once('/').ok_or_else(bad)?;
        let (num, den): (u32, u32) = (p.trim().parse().map_err(|_| bad())?, q.trim().parse().map_err(|_| bad())?);
        if num == 0 || den == 0 || num > den {
            return Err(bad());
        }
        Ok(Fraction { num, den })
    }
}

impl TryFrom<String> for Fraction {
    type Error = String;
    fn try_from(s: String) -> Result<Self, String> {
        s.parse()
    }
}

impl From<Fraction> for String {
    fn from(f: Fraction) -> String {
        f.to_string()
    }
}

impl fmt::Display for Fraction {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.num, self.den)
    }
}

/// What a run trains for.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Task {
    /// Labelled frames only, no teacher.
    Supervised {
        /// The labelled scenes' list.
        train_split: String,
        /// The evaluation list.
        eval_split: String,
    },
    /// Unsupervised domain adaptation with a mean teacher.
    Uda {
        /// The source domain list (boston, singapore, day, dry).
        source: String,
        /// The target domain (singapore, boston, night, rain).
        target: String,
    },
    /// Semi-supervised learning with a mean teacher.
    Ssl {
        /// The labelled share of each training scene.
        labelled: Fraction,
    },
}

/// Source domains (whole-domain lists) and target domains (with `_train` / `_val` halves).
const SOURCES: [&str; 4] = ["boston", "singapore", "day", "dry"];
const TARGETS: [&str; 4] = ["singapore", "boston", "night", "rain"];

impl Task {
    /// Whether the task trains a mean teacher on unlabelled target frames.
    pub fn uses_teacher(&self) -> bool {
        !matches!(self, Task::Supervised { .. })
    }

    /// The evaluation list's key.
    pub fn eval_split(&self) -> String {
        match self {
            Task::Supervised { eval_split, .. } => eval_split.clone(),
            Task::Uda { target, .. } => format!("{target}_val"),
            Task::Ssl { .. } => "val".to_owned(),
        }
    }

    /// Checks the domain names of a UDA task.
    pub fn validate(&self) -> Result<(), DataError> {
        if let Task::Uda { source, target } = self
            && (!SOURCES.contains(&source.as_str()) || !TARGETS.contains(&target.as_str()) || source == target)
        {
            return Err(DataError::Split(format!(
                "uda --source {source} --target {target}: the source is one of {SOURCES:?}, the target one of \
                 {TARGETS:?} (the published pairs: boston->singapore, singapore->boston, day->night, dry->rain)"
            )));
        }
        Ok(())
    }
}

/// The frames of a task on a dataset.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TaskFrames {
    /// Labelled real frames.
    pub source: Vec<Token>,
    /// Unlabelled frames for the teacher (empty for `supervised`).
    pub target: Vec<Token>,
    /// The evaluation list's key.
    pub eval_split: String,
    /// Its scenes on this dataset.
    pub eval_scenes: Vec<String>,
}

/// A scene in no list of the splits file, with the rule-based domains.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Unlisted {
    name: String,
    location: String,
    night: bool,
    rain: bool,
}

/// The scene lists of a splits file on one dataset.
#[derive(Debug)]
pub struct SceneLists<'a> {
    splits: &'a SplitsFile,
    index: &'a NuScenesIndex,
    unlisted: Vec<Unlisted>,
}

/// Every key of the splits file.
const KEYS: [&str; 18] = [
    "train",
    "val",
    "mini_train",
    "mini_val",
    "new_train",
    "new_val",
    "boston",
    "boston_train",
    "boston_val",
    "singapore",
    "singapore_train",
    "singapore_val",
    "day",
    "night_train",
    "night_val",
    "dry",
    "rain_train",
    "rain_val",
];

impl<'a> SceneLists<'a> {
    /// The lists of `splits` on `index`'s scenes, with the rule-based fallback for scenes the
    /// file does not list.
    pub fn new(splits: &'a SplitsFile, index: &'a NuScenesIndex) -> Result<Self, DataError> {
        let listed: std::collections::HashSet<&str> =
            KEYS.iter().flat_map(|k| splits.splits.get(k).unwrap_or_default()).map(String::as_str).collect();
        let mut unlisted = Vec::new();
        for scene in index.scenes().iter().filter(|s| !listed.contains(s.name.as_str())) {
            let description = scene.description.to_lowercase();
            unlisted.push(Unlisted {
                name: scene.name.clone(),
                location: index.location(scene).map_err(|e| DataError::Split(e.to_string()))?.to_owned(),
                night: description.contains("night"),
                rain: description.contains("rain"),
            });
        }
        Ok(SceneLists { splits, index, unlisted })
    }

    /// The scenes the file does not list (assigned by the rules).
    pub fn unlisted(&self) -> Vec<&str> {
        self.unlisted.iter().map(|u| u.name.as_str()).collect()
    }

    /// Whether the rules put an unlisted scene into list `key`.
    fn rule(key: &str, u: &Unlisted) -> bool {
        match key {
            "train" | "mini_train" | "new_train" => true,
            "boston" | "boston_train" => u.location.starts_with("boston"),
            "singapore" | "singapore_train" => u.location.starts_with("singapore"),
            "day" => !u.night,
            "night_train" => u.night,
            "dry" => !u.rain,
            "rain_train" => u.rain,
            _ => false,
        }
    }

    /// The scenes of list `key` (or `all`) that this dataset has, in the file's order, then
    /// the unlisted scenes the rules assign to it. Errors for an unknown key or an empty list.
    pub fn scenes(&self, key: &str) -> Result<Vec<String>, DataError> {
        let mut scenes: Vec<String> = if key == "all" {
            self.index.scenes().iter().map(|s| s.name.clone()).collect()
        } else {
            let list =
                self.splits.splits.get(key).ok_or_else(|| {
                    DataError::Split(format!("unknown split `{key}` (known: all, {})", KEYS.join(", ")))
                })?;
            let mut scenes: Vec<String> =
                list.iter().filter(|n| self.index.scene_by_name(n).is_some()).cloned().collect();
            scenes.extend(self.unlisted.iter().filter(|u| Self::rule(key, u)).map(|u| u.name.clone()));
            scenes
        };
        let mut seen = std::collections::HashSet::new();
        scenes.retain(|s| seen.insert(s.clone()));
        if scenes.is_empty() {
            return Err(DataError::Split(format!("split `{key}` has no scene in this dataset")));
        }
        Ok(scenes)
    }

    /// The samples of `scenes`, scene by scene, in time order.
    pub fn samples(&self, scenes: &[String]) -> Vec<Token> {
        scenes
            .iter()
            .filter_map(|n| self.index.scene_by_name(n))
            .flat_map(|s| self.index.scene_samples(s).map(|x| x.token))
            .collect()
    }

    /// The frames of `task` (`seed` fixes the SSL runs).
    pub fn task_frames(&self, task: &Task, seed: u64) -> Result<TaskFrames, DataError> {
        task.validate()?;
        let eval_split = task.eval_split();
        let eval_scenes = self.scenes(&eval_split)?;
        let (source, target) = match task {
            Task::Supervised { train_split, .. } => (self.samples(&self.scenes(train_split)?), Vec::new()),
            Task::Uda { source, target } => {
                (self.samples(&self.scenes(source)?), self.samples(&self.scenes(&format!("{target}_train"))?))
            }
            Task::Ssl { labelled } => self.ssl(*labelled, seed)?,
        };
        Ok(TaskFrames { source, target, eval_split, eval_scenes })
    }

    /// SSL: per `train` scene, a consecutive labelled run; the rest unlabelled.
    fn ssl(&self, labelled: Fraction, seed: u64) -> Result<(Vec<Token>, Vec<Token>), DataError> {
        let (mut source, mut target) = (Vec::new(), Vec::new());
        for name in self.scenes("train")? {
            let scene = self.index.scene_by_name(&name).expect("listed scenes exist");
            let samples: Vec<Token> = self.index.scene_samples(scene).map(|s| s.token).collect();
            let (start, len) = ssl_run(samples.len(), labelled, seed, &name);
            for (i, s) in samples.into_iter().enumerate() {
                if (start..start + len).contains(&i) { source.push(s) } else { target.push(s) }
            }
        }
        Ok((source, target))
    }
}

/// The labelled run `(start, length)` of a scene of `n` frames: length `max(1, round(n p / q))`
/// (at most `n`), start uniform in `0..=n - length` from the seed and the scene name.
///
/// ```
/// use nrseg::data::splits::{Fraction, ssl_run};
/// let (start, len) = ssl_run(40, Fraction { num: 1, den: 8 }, 7, "scene-0001");
/// assert_eq!(len, 5);
/// assert!(start + len <= 40);
/// ```
pub fn ssl_run(n: usize, labelled: Fraction, seed: u64, scene: &str) -> (usize, usize) {
    if n == 0 {
        return (0, 0);
    }
    let len = ((n as f64 * f64::from(labelled.num) / f64::from(labelled.den)).round() as usize).clamp(1, n);
    let name_hash =
        scene.bytes().fold(0xcbf2_9ce4_8422_2325_u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3));
    let start = Rng::derive(seed, &[SSL_STREAM, name_hash]).below(n - len + 1);
    (start, len)
}

/// The random stream of the SSL runs.
const SSL_STREAM: u64 = 3;

/// Synthetic frames that come from scenes of the evaluation split.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct Overlap {
    /// The scenes, sorted.
    pub scenes: Vec<String>,
    /// The synthetic frames in them (every set counts: additive sets count a sample per set).
    pub frames: usize,
}

/// The synthetic frames of `synthetic` whose scene is one of `eval_scenes`.
pub fn overlap(synthetic: &SyntheticSet, eval_scenes: &[String]) -> Overlap {
    let eval: std::collections::HashSet<&str> = eval_scenes.iter().map(String::as_str).collect();
    let leaked: Vec<&str> = synthetic.frames.iter().map(|f| f.scene.as_str()).filter(|s| eval.contains(s)).collect();
    let mut scenes: Vec<String> = leaked.iter().map(|&s| s.to_owned()).collect();
    scenes.sort();
    scenes.dedup();
    Overlap { scenes, frames: leaked.len() }
}

/// The leakage guard: an error naming the scenes of `eval_scenes` that synthetic frames come
/// from (world models generate from the validation scenes, which overlap the domain targets'
/// evaluation scenes, FACTS.md section 8).
pub fn check_leakage(synthetic: &SyntheticSet, eval_split: &str, eval_scenes: &[String]) -> Result<(), DataError> {
    let o = overlap(synthetic, eval_scenes);
    if o.frames == 0 {
        return Ok(());
    }
    Err(DataError::Leakage { split: eval_split.to_owned(), scenes: o.scenes, count: o.frames })
}

/// Which overlap of synthetic frames with the evaluation scenes a run accepts (`--protocol`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Protocol {
    /// No synthetic frame from an evaluation scene (the leakage guard; `--allow-leakage`
    /// overrides it).
    #[default]
    Clean,
    /// The paper's setup: the world models render the official `val` scenes, and those of them
    /// that are evaluation scenes stay in training. Synthetic frames from an evaluation scene
    /// outside `val` are still refused. The overlap is recorded
    /// (`synthetic_frames_from_eval_scenes`).
    Paper,
}

/// Applies the protocol: the overlap a run trains with, or the leakage error. `val_scenes`
/// are the scenes of the official `val` list (what the world models render).
pub fn accept_overlap(
    synthetic: &SyntheticSet,
    protocol: Protocol,
    allow_leakage: bool,
    (eval_split, eval_scenes): (&str, &[String]),
    val_scenes: &[String],
) -> Result<Overlap, DataError> {
    let all = overlap(synthetic, eval_scenes);
    let refused = match (protocol, allow_leakage) {
        (_, true) => Vec::new(),
        (Protocol::Clean, false) => all.scenes.clone(),
        (Protocol::Paper, false) => all.scenes.iter().filter(|s| !val_scenes.contains(s)).cloned().collect(),
    };
    if refused.is_empty() {
        return Ok(all);
    }
    let count = synthetic.frames.iter().filter(|f| refused.contains(&f.scene)).count();
    Err(DataError::Leakage { split: eval_split.to_owned(), scenes: refused, count })
}
