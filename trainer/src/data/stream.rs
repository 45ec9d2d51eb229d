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
//!
//! **Sub-sequences** (`--stream-split N`, the release's `seq_split_num`). With `N > 1` each run
//! is cut, afresh for every stream and epoch, into up to `N` pieces at random points, and the
//! pieces of all runs are walked in a shuffled order, each from its start (a reset): the
//! release's `InfiniteGroupEachSampleInBatchSampler._sample_sub_sequence`
//! (`data/sampler/group_sampler.py`), whose cut points are the first `N - 1` entries of a
//! random permutation of `0..len` without 0, sorted ([`sub_sequences`]).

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
const SPLIT_STREAM: u64 = 16;

/// The pieces of a run of `len` samples cut into (up to) `parts` sub-sequences, given a
/// permutation of `0..len`: the cut points are its first `parts - 1` entries other than 0,
/// sorted (the release's `_sample_sub_sequence`: `idx = randperm(len); idx.remove(0);
/// split = [0] + sorted(idx[:n - 1]) + [len]`).
///
/// ```
/// use nrseg::data::stream::sub_sequences;
/// assert_eq!(sub_sequences(5, 2, &[3, 0, 1, 4, 2]), vec![0..3, 3..5]);
/// assert_eq!(sub_sequences(5, 3, &[0, 4, 1, 2, 3]), vec![0..1, 1..4, 4..5]);
/// assert_eq!(sub_sequences(1, 2, &[0]), vec![0..1]);
/// ```
pub fn sub_sequences(len: usize, parts: usize, permutation: &[usize]) -> Vec<std::ops::Range<usize>> {
    let mut cuts: Vec<usize> = permutation.iter().copied().filter(|&i| i != 0).take(parts.saturating_sub(1)).collect();
    cuts.sort_unstable();
    let mut bounds = vec![0];
    bounds.extend(cuts);
    bounds.push(len);
    bounds.windows(2).map(|w| w[0]..w[1]).collect()
}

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
    /// Sub-sequences per run (1: whole runs).
    split: usize,
}

impl Streams {
    fn new(runs: Vec<Run>, purpose: u64, split: usize) -> Self {
        let total = runs.iter().map(Vec::len).sum();
        Streams { runs, total, purpose, split: split.max(1) }
    }

    /// The pieces stream `k` walks in `epoch`, as `(run, samples of it)`, in walking order.
    fn pieces(&self, seed: u64, k: usize, epoch: u64) -> Vec<(usize, std::ops::Range<usize>)> {
        let mut pieces = Vec::with_capacity(self.runs.len() * self.split);
        for (r, run) in self.runs.iter().enumerate() {
            if self.split == 1 {
                pieces.push((r, 0..run.len()));
            } else {
                let perm =
                    Rng::derive(seed, &[SPLIT_STREAM, self.purpose, k as u64, epoch, r as u64]).permutation(run.len());
                pieces.extend(sub_sequences(run.len(), self.split, &perm).into_iter().map(|p| (r, p)));
            }
        }
        let order = Rng::derive(seed, &[self.purpose, k as u64, epoch]).permutation(pieces.len());
        order.into_iter().map(|i| pieces[i].clone()).collect()
    }

    /// `(sample and its source, previous sample in its piece)` of stream `k` of `slots` at
    /// iteration `it`.
    fn at(&self, seed: u64, k: usize, slots: usize, it: u64) -> ((Token, SourceItem), Option<Token>) {
        let position = it + (k * self.total / slots.max(1)) as u64;
        let (epoch, mut offset) = (position / self.total as u64, (position % self.total as u64) as usize);
        for (r, piece) in self.pieces(seed, k, epoch) {
            let run = &self.runs[r][piece];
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
    /// (kept apart), and over the runs of the unlabelled `target` frames, each run walked as
    /// `split` sub-sequences (module docs; 1: whole).
    pub fn new(
        seed: u64,
        (batch, target_batch): (usize, usize),
        index: &NuScenesIndex,
        real: &[Token],
        synthetic: &SyntheticSet,
        target: &[Token],
    ) -> Result<Self, DataError> {
        Self::with_split(seed, (batch, target_batch), index, real, synthetic, target, 1)
    }

    /// [`StreamSampler::new`] with each run walked as `split` sub-sequences.
    #[allow(clippy::too_many_arguments)]
    pub fn with_split(
        seed: u64,
        (batch, target_batch): (usize, usize),
        index: &NuScenesIndex,
        real: &[Token],
        synthetic: &SyntheticSet,
        target: &[Token],
        split: usize,
    ) -> Result<Self, DataError> {
        if batch == 0 {
            return Err(DataError::Split("the batch size must be at least 1".to_owned()));
        }
        let (runs, _) = source_runs(index, real, synthetic)?;
        if runs.is_empty() {
            return Err(DataError::Split("no labelled frame to train on".to_owned()));
        }
        let source = Streams::new(runs, SOURCE_STREAM, split);
        let target = if target.is_empty() || target_batch == 0 {
            None
        } else {
            Some(Streams::new(item_runs(index, target, |_| SourceItem::Real)?, TARGET_STREAM, split))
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
        let s = Streams::new(vec![real([1, 2, 3]), real([10, 11])], 1, 1);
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
    fn a_split_stream_walks_each_run_as_pieces_that_each_start_with_a_reset() {
        let s = Streams::new(vec![real(1..=6), real(10..=13)], 1, 2);
        for epoch in 0..4_u64 {
            let walk: Vec<(Token, Option<Token>)> =
                (epoch * 10..epoch * 10 + 10).map(|it| s.at(5, 0, 1, it)).map(|(x, p)| (x.0, p)).collect();
            // Two runs, each in up to two pieces: three or four resets per epoch, every sample once.
            let resets = walk.iter().filter(|w| w.1.is_none()).count();
            assert!((3..=4).contains(&resets), "epoch {epoch}: {walk:?}");
            let mut seen: Vec<u128> = walk.iter().map(|w| w.0.0).collect();
            seen.sort_unstable();
            assert_eq!(seen, [1, 2, 3, 4, 5, 6, 10, 11, 12, 13]);
            for w in walk.windows(2) {
                if let Some(previous) = w[1].1 {
                    assert_eq!(previous, w[0].0, "a piece is walked in order");
                    assert_eq!(w[1].0.0, previous.0 + 1, "within a run");
                }
            }
        }
        // Whole runs (split 1) give exactly the unsplit walk.
        let whole = Streams::new(vec![real(1..=6), real(10..=13)], 1, 1);
        let unsplit: Vec<_> = (0..10).map(|it| whole.at(5, 0, 1, it)).collect();
        assert_eq!(unsplit.iter().filter(|w| w.1.is_none()).count(), 2);
    }

    #[test]
    fn streams_start_apart() {
        let s = Streams::new(vec![real(1..=8)], 1, 1);
        let (a, b) = (s.at(7, 0, 2, 0), s.at(7, 1, 2, 0));
        assert_eq!(a, ((t(1), SourceItem::Real), None));
        assert_eq!(b, ((t(5), SourceItem::Real), Some(t(4))));
    }
}
