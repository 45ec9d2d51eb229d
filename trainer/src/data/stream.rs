//! Batches for streaming temporal fusion: each batch slot is a stream that walks through runs of
//! consecutive samples of a scene, one sample per iteration, so its fused BEV state carries from
//! one iteration to the next.
//!
//! A *run* is a maximal sequence of samples of one scene, in time order, each the `next` of the
//! one before (an SSL labelled run, a whole scene, ...). Stream `k` visits the runs in the order
//! of a permutation drawn from `(seed, k, epoch)` (so the runs are shuffled across scenes and
//! streams differ), starting `k L / B` samples into its first epoch (`L` samples in all) so the
//! streams do not reset together. Slot `k` of batch `it` is sample `it + k L / B` of stream `k`;
//! its [`FramePlan::previous`] is the sample before it in its run (`None` at a run's start:
//! the model resets that stream's state).
//!
//! Real frames and each synthetic set ([`super::manifest`]) form runs of their own, as the
//! release keeps synthetic sequences apart (scene names prefixed by the world): a stream
//! through a world's run shows that world's renderings only and never splices a real frame in.
//! A Mix run draws its world afresh at every visit of every sample.

use std::collections::HashMap;

use nrseg_schemas::Token;
use nrseg_schemas::nuscenes::index::NuScenesIndex;

use super::manifest::SyntheticSet;
use super::rng::Rng;
use super::sampler::{Planner, SourceItem, augmentation};
use super::{Augment, BatchPlan, DataError, FramePlan, ImageChoice};

const SOURCE_STREAM: u64 = 11;
const TARGET_STREAM: u64 = 12;
const CHOICE_STREAM: u64 = 13;
const AUGMENT_STREAM: u64 = 15;

/// Runs of consecutive samples of `tokens` (any order, no duplicates), each in time order.
pub fn runs(index: &NuScenesIndex, tokens: &[Token]) -> Result<Vec<Vec<Token>>, DataError> {
    let mut by_scene: HashMap<Token, Vec<(i64, Token)>> = HashMap::new();
    for &t in tokens {
        let s = index.sample(t).map_err(|e| DataError::Split(e.to_string()))?;
        by_scene.entry(s.scene_token).or_default().push((s.timestamp, t));
    }
    let mut scenes: Vec<(Token, Vec<(i64, Token)>)> = by_scene.into_iter().collect();
    scenes.sort_by_key(|(scene, _)| *scene);
    let mut out = Vec::new();
    for (_, mut samples) in scenes {
        samples.sort_unstable();
        let mut run: Vec<Token> = Vec::new();
        for (_, t) in samples {
            let follows = run.last().is_some_and(|&p| index.sample(p).is_ok_and(|s| s.next == Some(t)));
            if !follows && !run.is_empty() {
                out.push(std::mem::take(&mut run));
            }
            run.push(t);
        }
        if !run.is_empty() {
            out.push(run);
        }
    }
    Ok(out)
}

/// A run of consecutive samples, each with where its images come from.
pub(crate) type Run = Vec<(Token, SourceItem)>;

/// Streams over runs: which item slot `k` holds at an iteration, and its predecessor.
#[derive(Debug, Clone)]
struct Streams {
    runs: Vec<Run>,
    total: usize,
    purpose: u64,
}

impl Streams {
    fn new(runs: Vec<Run>, purpose: u64) -> Self {
        let total = runs.iter().map(Vec::len).sum();
        Streams { runs, total, purpose }
    }

    /// `(sample and its source, previous sample in its run)` of stream `k` of `slots` at
    /// iteration `it`.
    fn at(&self, seed: u64, k: usize, slots: usize, it: u64) -> ((Token, SourceItem), Option<Token>) {
        let position = it + (k * self.total / slots.max(1)) as u64;
        let (epoch, mut offset) = (position / self.total as u64, (position % self.total as u64) as usize);
        let order = Rng::derive(seed, &[self.purpose, k as u64, epoch]).permutation(self.runs.len());
        for r in order {
            let run = &self.runs[r];
            if offset < run.len() {
                return (run[offset], offset.checked_sub(1).map(|p| run[p].0));
            }
            offset -= run.len();
        }
        unreachable!("offset < total")
    }
}

/// The runs of `tokens` with every sample's source `item`.
fn item_runs(
    index: &NuScenesIndex,
    tokens: &[Token],
    item: impl Fn(Token) -> SourceItem,
) -> Result<Vec<Run>, DataError> {
    Ok(runs(index, tokens)?.into_iter().map(|run| run.into_iter().map(|t| (t, item(t))).collect()).collect())
}

/// The runs of the real labelled frames, then of each synthetic set, and how many runs each
/// of these parts has (real first, then the sets in order).
pub(crate) fn source_runs(
    index: &NuScenesIndex,
    real: &[Token],
    synthetic: &SyntheticSet,
) -> Result<(Vec<Run>, Vec<usize>), DataError> {
    let mut all = item_runs(index, real, |_| SourceItem::Real)?;
    let mut counts = vec![all.len()];
    for set in 0..synthetic.sets.len() {
        let frame_of: HashMap<Token, (usize, usize)> =
            synthetic.set_frames(set).map(|(i, f)| (f.sample, (i, f.choices.len()))).collect();
        let tokens: Vec<Token> = synthetic.set_frames(set).map(|(_, f)| f.sample).collect();
        let runs = item_runs(index, &tokens, |t| {
            let (i, n) = frame_of[&t];
            SourceItem::Synthetic(i, n)
        })?;
        counts.push(runs.len());
        all.extend(runs);
    }
    Ok((all, counts))
}

/// The training batches of a streaming run.
#[derive(Debug, Clone)]
pub struct StreamSampler {
    seed: u64,
    batch: usize,
    target_batch: usize,
    source: Streams,
    target: Option<Streams>,
    augment: bool,
}

impl StreamSampler {
    /// Streams over the runs of the `real` labelled frames and those of each `synthetic` set
    /// (kept apart), and over the runs of the unlabelled `target` frames.
    pub fn new(
        seed: u64,
        (batch, target_batch): (usize, usize),
        index: &NuScenesIndex,
        real: &[Token],
        synthetic: &SyntheticSet,
        target: &[Token],
    ) -> Result<Self, DataError> {
        if batch == 0 {
            return Err(DataError::Split("the batch size must be at least 1".to_owned()));
        }
        let (runs, _) = source_runs(index, real, synthetic)?;
        if runs.is_empty() {
            return Err(DataError::Split("no labelled frame to train on".to_owned()));
        }
        let source = Streams::new(runs, SOURCE_STREAM);
        let target = if target.is_empty() || target_batch == 0 {
            None
        } else {
            Some(Streams::new(item_runs(index, target, |_| SourceItem::Real)?, TARGET_STREAM))
        };
        let target_batch = if target.is_some() { target_batch } else { 0 };
        Ok(StreamSampler { seed, batch, target_batch, source, target, augment: true })
    }

    /// With `false`, the student sees the evaluation view (no random augmentation).
    pub fn with_augmentation(self, augment: bool) -> Self {
        StreamSampler { augment, ..self }
    }

    /// Iterations per epoch: each stream has then walked `L / B` samples, so all streams
    /// together cover the labelled samples once.
    pub fn steps_per_epoch(&self) -> u64 {
        (self.source.total / self.batch).max(1) as u64
    }

    fn augment(&self, it: u64, role: u64, k: usize) -> Augment {
        augmentation(self.seed, self.augment.then_some(AUGMENT_STREAM), it, role, k)
    }
}

impl Planner for StreamSampler {
    fn plan(&self, index: u64) -> BatchPlan {
        let source = (0..self.batch)
            .map(|k| {
                let ((sample, item), previous) = self.source.at(self.seed, k, self.batch, index);
                FramePlan {
                    sample,
                    images: item.images(|| Rng::derive(self.seed, &[CHOICE_STREAM, index, k as u64])),
                    labelled: true,
                    augment: self.augment(index, 0, k),
                    teacher_view: false,
                    previous,
                }
            })
            .collect();
        let target = self.target.as_ref().map_or_else(Vec::new, |streams| {
            (0..self.target_batch)
                .map(|k| {
                    let ((sample, _), previous) = streams.at(self.seed, k, self.target_batch, index);
                    FramePlan {
                        sample,
                        images: ImageChoice::Real,
                        labelled: false,
                        augment: self.augment(index, 1, k),
                        teacher_view: true,
                        previous,
                    }
                })
                .collect()
        });
        BatchPlan { index, source, target }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(i: u128) -> Token {
        Token(i)
    }

    fn real(tokens: impl IntoIterator<Item = u128>) -> Vec<(Token, SourceItem)> {
        tokens.into_iter().map(|i| (t(i), SourceItem::Real)).collect()
    }

    #[test]
    fn a_stream_walks_its_runs_in_order_and_names_the_predecessor() {
        let s = Streams::new(vec![real([1, 2, 3]), real([10, 11])], 1);
        let walk: Vec<(Token, Option<Token>)> = (0..5).map(|it| s.at(7, 0, 1, it)).map(|(x, p)| (x.0, p)).collect();
        // One epoch visits both runs whole, in some order, each starting with no predecessor.
        let starts: Vec<usize> = walk.iter().enumerate().filter(|(_, w)| w.1.is_none()).map(|(i, _)| i).collect();
        assert_eq!(starts.len(), 2, "{walk:?}");
        for w in walk.windows(2) {
            if let (current, Some(previous)) = w[1] {
                assert_eq!(previous, w[0].0, "{current:?} follows {:?}", w[0].0);
            }
        }
        let mut seen: Vec<Token> = walk.iter().map(|w| w.0).collect();
        seen.sort();
        assert_eq!(seen, vec![t(1), t(2), t(3), t(10), t(11)]);
    }

    #[test]
    fn streams_start_apart() {
        let s = Streams::new(vec![real(1..=8)], 1);
        let (a, b) = (s.at(7, 0, 2, 0), s.at(7, 1, 2, 0));
        assert_eq!(a, ((t(1), SourceItem::Real), None));
        assert_eq!(b, ((t(5), SourceItem::Real), Some(t(4))));
    }
}
