//! What each batch contains, as a pure function of the seed and the iteration.
//!
//! Labelled frames (real frames of the task's source list, then every synthetic frame) form
//! one pool; an epoch is a random permutation of it, drawn from `(seed, epoch)`, cut into
//! `max(1, floor(len / B))` batches (slot `k` of step `j` takes element `(j B + k) mod len`, so
//! a pool smaller than a batch repeats frames). Unlabelled target frames form their own pool
//! and epochs. A synthetic frame rendered by several worlds picks one uniformly per draw, from
//! `(seed, iteration, slot)`; each slot's augmentation draws from its own stream too. Synthetic
//! sets are additive ([`super::manifest`]): only a Mix frame has several worlds to pick from.

use std::sync::Arc;

use nrseg_schemas::Token;

use super::manifest::SyntheticSet;
use super::rng::Rng;
use super::{Augment, BatchPlan, DataError, FramePlan, ImageChoice};

/// Random stream purposes (the first element of an [`Rng::derive`] path).
const SOURCE_STREAM: u64 = 1;
const TARGET_STREAM: u64 = 2;
const WORLD_STREAM: u64 = 4;
const AUGMENT_STREAM: u64 = 5;

/// The student's augmentation of slot `k` (of role 0 labelled, 1 unlabelled) of batch `it`,
/// drawn from the random stream `purpose`; the evaluation view when `purpose` is `None`.
pub(crate) fn augmentation(seed: u64, purpose: Option<u64>, it: u64, role: u64, k: usize) -> Augment {
    match purpose {
        Some(p) => Augment::Train(Rng::derive(seed, &[p, it, role, k as u64]).next_u64()),
        None => Augment::Eval,
    }
}

/// Something that plans batch `index` (the loader's workers call it from several threads).
pub trait Planner: Send + Sync {
    /// The frames of batch `index`.
    fn plan(&self, index: u64) -> BatchPlan;
}

/// A labelled frame of the source pool.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum SourceItem {
    /// The real images.
    Real,
    /// Index into the synthetic frames, and how many renderings it draws from.
    Synthetic(usize, usize),
}

impl SourceItem {
    /// The images of this item at one draw, the rendering chosen from `rng` when there are
    /// several.
    pub(crate) fn images(self, rng: impl FnOnce() -> Rng) -> ImageChoice {
        match self {
            SourceItem::Real => ImageChoice::Real,
            SourceItem::Synthetic(frame, 1) => ImageChoice::Synthetic { frame, choice: 0 },
            SourceItem::Synthetic(frame, n) => ImageChoice::Synthetic { frame, choice: rng().below(n) },
        }
    }
}

/// The training batches of a run.
#[derive(Debug, Clone)]
pub struct TrainSampler {
    seed: u64,
    batch: usize,
    target_batch: usize,
    source: Vec<(Token, SourceItem)>,
    target: Vec<Token>,
    augment: bool,
}

impl TrainSampler {
    /// The sampler over `real` labelled frames, every frame of `synthetic`, and unlabelled
    /// `target` frames (`target_batch` of them per batch; 0 or an empty pool for none).
    pub fn new(
        seed: u64,
        batch: usize,
        target_batch: usize,
        real: &[Token],
        synthetic: &SyntheticSet,
        target: &[Token],
    ) -> Result<Self, DataError> {
        if batch == 0 {
            return Err(DataError::Split("the batch size must be at least 1".to_owned()));
        }
        let mut source: Vec<(Token, SourceItem)> = real.iter().map(|&t| (t, SourceItem::Real)).collect();
        source.extend(
            synthetic.frames.iter().enumerate().map(|(i, f)| (f.sample, SourceItem::Synthetic(i, f.choices.len()))),
        );
        if source.is_empty() {
            return Err(DataError::Split("no labelled frame to train on".to_owned()));
        }
        let target_batch = if target.is_empty() { 0 } else { target_batch };
        Ok(TrainSampler { seed, batch, target_batch, source, target: target.to_vec(), augment: true })
    }

    /// With `false`, the student sees the evaluation view too (no random augmentation).
    pub fn with_augmentation(self, augment: bool) -> Self {
        TrainSampler { augment, ..self }
    }

    /// Batches per epoch of the labelled pool, `max(1, floor(len / B))`.
    pub fn steps_per_epoch(&self) -> u64 {
        (self.source.len() / self.batch).max(1) as u64
    }

    /// Element `k` of step `it` of a pool of `len` cut into batches of `batch`.
    fn draw(&self, stream: u64, len: usize, batch: usize, it: u64, k: usize) -> usize {
        let steps = (len / batch).max(1) as u64;
        let (epoch, step) = (it / steps, it % steps);
        let perm = Rng::derive(self.seed, &[stream, epoch]).permutation(len);
        perm[(step as usize * batch + k) % len]
    }

    fn augment(&self, it: u64, role: u64, k: usize) -> Augment {
        augmentation(self.seed, self.augment.then_some(AUGMENT_STREAM), it, role, k)
    }
}

impl Planner for TrainSampler {
    fn plan(&self, index: u64) -> BatchPlan {
        let source = (0..self.batch)
            .map(|k| {
                let (sample, item) = self.source[self.draw(SOURCE_STREAM, self.source.len(), self.batch, index, k)];
                let images = item.images(|| Rng::derive(self.seed, &[WORLD_STREAM, index, k as u64]));
                FramePlan {
                    sample,
                    images,
                    labelled: true,
                    augment: self.augment(index, 0, k),
                    teacher_view: false,
                    previous: None,
                }
            })
            .collect();
        let target = (0..self.target_batch)
            .map(|k| FramePlan {
                sample: self.target[self.draw(TARGET_STREAM, self.target.len(), self.target_batch, index, k)],
                images: ImageChoice::Real,
                labelled: false,
                augment: self.augment(index, 1, k),
                teacher_view: true,
                previous: None,
            })
            .collect();
        BatchPlan { index, source, target }
    }
}

/// Evaluation batches: consecutive real frames, labelled, in the evaluation view.
#[derive(Debug, Clone)]
pub struct EvalPlanner {
    samples: Vec<Token>,
    batch: usize,
}

impl EvalPlanner {
    /// Batches of `batch` (at least 1) frames of `samples` in order; the last may be short.
    pub fn new(samples: Vec<Token>, batch: usize) -> Self {
        EvalPlanner { samples, batch: batch.max(1) }
    }

    /// The number of batches.
    pub fn batches(&self) -> u64 {
        self.samples.len().div_ceil(self.batch) as u64
    }
}

impl Planner for EvalPlanner {
    fn plan(&self, index: u64) -> BatchPlan {
        let start = index as usize * self.batch;
        let end = (start + self.batch).min(self.samples.len());
        let source = self.samples[start.min(end)..end]
            .iter()
            .map(|&sample| FramePlan {
                sample,
                images: ImageChoice::Real,
                labelled: true,
                augment: Augment::Eval,
                teacher_view: false,
                previous: None,
            })
            .collect();
        BatchPlan { index, source, target: Vec::new() }
    }
}

/// Batches from `first` for the iterations before `switch`, then from `then` (its batch
/// `it - switch`): the release's random epochs before streaming (`num_iters_to_seq`).
pub struct Phased {
    first: Arc<dyn Planner>,
    then: Arc<dyn Planner>,
    switch: u64,
}

impl Phased {
    /// `first` for iterations `0..switch`, `then` after.
    pub fn new(first: Arc<dyn Planner>, then: Arc<dyn Planner>, switch: u64) -> Self {
        Phased { first, then, switch }
    }
}

impl Planner for Phased {
    fn plan(&self, index: u64) -> BatchPlan {
        if index < self.switch {
            self.first.plan(index)
        } else {
            BatchPlan { index, ..self.then.plan(index - self.switch) }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phased_plans_from_the_first_planner_then_from_the_second_from_its_start() {
        let samples = |ids: [u128; 2]| ids.iter().map(|&i| Token(i)).collect::<Vec<_>>();
        let first: Arc<dyn Planner> = Arc::new(EvalPlanner::new(samples([1, 2]), 1));
        let then: Arc<dyn Planner> = Arc::new(EvalPlanner::new(samples([10, 11]), 1));
        let phased = Phased::new(first, then, 2);
        let seen: Vec<(u64, Token)> = (0..4).map(|i| phased.plan(i)).map(|p| (p.index, p.source[0].sample)).collect();
        assert_eq!(seen, [(0, Token(1)), (1, Token(2)), (2, Token(10)), (3, Token(11))]);
    }
}
