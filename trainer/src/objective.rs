//! The loss of one training step, term by term (the paper's "The Overall Loss", and every term
//! the release's `train_UDA.py` adds):
//!
//! ```text
//! loss = Loss_gt + λ3 Loss_e + w_d Loss_depth + λ1 (Loss_pv^s + Loss_pv^t) + λ2 (Loss_tr^s + Loss_tr^t)
//!      + β (Loss_pl + λ3t Loss_e^t + w_f Loss_f)                                        (target frames)
//! Loss_pl  = mean (σ(D_m^student) - σ(D_m^teacher))^2              over [B, C, X, Y]
//! Loss_e^t = mean (p_e^student - p_e^teacher)^2,  p_e = α_j / S_m  per HLSE cluster, in class order
//! Loss_f   = mean (F'^student - F'^teacher)^2                      the fused BEV features [B, C, X, Y]
//! ```
//!
//! | log name | term | weight | release (`train_UDA.py`) |
//! |---|---|---|---|
//! | `dice` | `Loss_gt`, [`crate::loss::DiceLoss`] | 1 | `loss_f` |
//! | `evidential_ml`, `evidential_kl` | `Loss_e`, [`crate::loss::HlseLoss`] (`ml + λ_k kl`) | `λ3` | `loss_e * 0.5` |
//! | `depth` | [`crate::loss::DepthLoss`] on the labelled frames | `w_d` (`--depth-loss`) | `loss_d = 0.1 * loss_depth(depth, lidars)` |
//! | `pv`, `pv_target` | the perspective head's Dice ([`PvDice`]) | `λ1` | `loss_p`, `loss_p_un` (`wp = 0.5`) |
//! | `temporal`, `temporal_target` | `Loss_tr` ([`crate::model::temporal::TemporalLoss`]) | `λ2` | `0.1 * trans_loss`, `0.1 * trans_loss_un` |
//! | `pl` | `Loss_pl` | `β` | `w1 * mean(square(σ - σ))` |
//! | `e_t` | `Loss_e^t` | `β λ3t` | `w1 * w_edl * mean(square(p - p))` |
//! | `feature_consistency` | `Loss_f` | `β w_f` (`--feature-consistency`) | `0.1 * w1 * mean(square(x_bev_un - x_bev_un_ori))` |
//!
//! `β` is `w1` of the release under `--consistency-schedule released`. A term that is off is
//! `None` (`null` in the log): its weight is 0, its inputs are missing (no teacher, no
//! perspective labels, no stream history, no LiDAR point in any cell), or `Loss_tr` is still
//! off during the random epochs. The release's `a.mean() + w_consist * b.mean()` line names a
//! `b` that is the batch size (an `int`, which has no `mean`); that term cannot run as
//! published and has no counterpart here.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use crate::LossError;
use crate::loss::{DepthLoss, DiceLoss, DiceReduction, DiceWeighting, HlseLoss};
use crate::model::LssOutput;
use crate::model::temporal::History;
use crate::settings::TrainSettings;

/// How the perspective head's Dice is taken (`--pv-dice`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum PvDice {
    /// Per camera, pooled over its valid classes, each camera weighted by its frame's `R` as
    /// the BEV Dice weighs it, averaged over the cameras with a valid class (the default).
    #[default]
    Weighted,
    /// The release's `loss_pv = Dice_Loss()`: HierDAMap's Dice over all cameras of the batch
    /// ([`DiceReduction::Batch`]), unweighted.
    Released,
}

/// Every term's log name, in the order of the module docs' table (the evidential term's parts
/// are logged apart).
pub const TERM_NAMES: [&str; 10] = [
    "dice",
    "evidential",
    "depth",
    "pv",
    "pv_target",
    "temporal",
    "temporal_target",
    "pl",
    "e_t",
    "feature_consistency",
];

/// The losses a run uses.
#[derive(Debug)]
pub struct Objective {
    dice: DiceLoss,
    hlse: HlseLoss,
    /// The perspective head's Dice.
    pv: DiceLoss,
    pv_mode: PvDice,
    depth: DepthLoss,
}

impl Objective {
    /// The losses of `settings`.
    pub fn new(settings: &TrainSettings) -> Result<Self, LossError> {
        let pv = match settings.pv_dice {
            // The BEV Dice's weighting of R (a real frame, R = 1, gets plain Dice from each),
            // pooled over a camera's classes.
            PvDice::Weighted => settings.dice_loss()?.with_reduction(DiceReduction::Pooled),
            PvDice::Released => DiceLoss::new(DiceWeighting::Plain)?.with_reduction(DiceReduction::Batch),
        };
        Ok(Objective {
            dice: settings.dice_loss()?,
            hlse: HlseLoss::new(settings.clusters.clone()).with_reduction(settings.edl_reduction),
            pv,
            pv_mode: settings.pv_dice,
            depth: DepthLoss::default(),
        })
    }
}

/// The schedules' values at one iteration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepSchedule {
    /// The learning rate.
    pub lr: f64,
    /// KL annealing weight `λ_k`.
    pub kl_weight: f64,
    /// `β`.
    pub beta: f64,
    /// Whether `Loss_tr` is on (off during the random epochs before streaming).
    pub temporal: bool,
}

/// One forward pass of the student with the history it was fused with.
#[derive(Debug)]
pub struct Pass<'a> {
    /// What the network gave.
    pub out: &'a LssOutput,
    /// The aligned history (streaming models).
    pub history: Option<&'a History>,
}

/// What the loss of a step is computed from.
#[derive(Debug)]
pub struct StepInputs<'a> {
    /// The student on the labelled frames.
    pub source: Pass<'a>,
    /// The student on the target frames, and the teacher's output on them.
    pub target: Option<(Pass<'a>, &'a LssOutput)>,
    /// The labelled frames' BEV labels `[B, 6, X, Y]`.
    pub labels: &'a Tensor,
    /// Their scores `R` `[B]`.
    pub scores: &'a Tensor,
    /// Perspective labels and validity of the labelled and the target frames.
    pub pv_labels: [Option<(Tensor, Tensor)>; 2],
    /// The labelled frames' LiDAR depth occupancy `[B, N, D, fH, fW]`.
    pub depth: Option<Tensor>,
}

/// One term of the loss: its value (with its graph) and its weight in the total.
#[derive(Debug)]
pub struct Term {
    /// The value.
    pub value: Tensor,
    /// Its multiplier in the total.
    pub weight: f64,
}

/// Every term of one step's loss by its log name (module docs); the terms that are off are
/// absent.
#[derive(Debug, Default)]
pub struct Terms {
    /// The terms.
    pub terms: BTreeMap<&'static str, Term>,
    /// The evidential loss's parts `(ml, kl)` (the term `evidential` is `ml + λ_k kl`).
    pub evidential_parts: Option<(f64, f64)>,
}

impl Terms {
    fn push(&mut self, name: &'static str, value: Tensor, weight: f64) {
        self.terms.insert(name, Term { value, weight });
    }

    /// `sum weight * value`, a scalar with the graph of every term.
    pub fn total(&self) -> Tensor {
        let parts: Vec<Tensor> = self.terms.values().map(|t| t.weight * &t.value).collect();
        Tensor::stack(&parts, 0).sum(Kind::Float)
    }

    /// A term's value as a number.
    pub fn value(&self, name: &str) -> Option<f64> {
        self.terms.get(name).map(|t| t.value.double_value(&[]))
    }

    /// Each term's weight in the total, by log name.
    pub fn weights(&self) -> BTreeMap<String, f64> {
        self.terms.iter().map(|(n, t)| ((*n).to_owned(), t.weight)).collect()
    }
}

/// Mean squared difference, a scalar.
pub fn mse(a: &Tensor, b: &Tensor) -> Tensor {
    (a - b).square().mean(a.kind())
}

impl Objective {
    /// Every term of a step's loss (module docs).
    pub fn terms(
        &self,
        settings: &TrainSettings,
        inputs: &StepInputs<'_>,
        schedule: &StepSchedule,
    ) -> Result<Terms, LossError> {
        let mut t = Terms::default();
        let source = inputs.source.out;
        let (d_m, d_d) = (&source.heads.multinomial_logits, &source.heads.dirichlet_logits);
        t.push("dice", self.dice.forward(&d_m.sigmoid(), inputs.labels, Some(inputs.scores))?, 1.0);
        if settings.lambda_evidential > 0.0 {
            let weight = self.dice.sample_weights(inputs.scores);
            let e = self.hlse.forward(d_d, inputs.labels, schedule.kl_weight, weight.as_ref())?;
            t.evidential_parts = Some((e.ml.double_value(&[]), e.kl.double_value(&[])));
            t.push("evidential", e.total, settings.lambda_evidential);
        }
        if settings.depth_loss > 0.0
            && let Some(occupancy) = &inputs.depth
            && let Some(l) = self.depth.forward(&source.depth, occupancy)?
        {
            t.push("depth", l, settings.depth_loss);
        }
        if settings.lambda_pv > 0.0 {
            let target = inputs.target.as_ref().map(|(p, _)| p.out);
            for (name, out, labels, scores) in [
                ("pv", Some(source), &inputs.pv_labels[0], Some(inputs.scores)),
                ("pv_target", target, &inputs.pv_labels[1], None),
            ] {
                let (Some(logits), Some((pv_labels, valid))) = (out.and_then(|o| o.pv_logits.as_ref()), labels) else {
                    continue;
                };
                if let Some(l) = self.pv_loss(logits, pv_labels, valid, scores)? {
                    t.push(name, l, settings.lambda_pv);
                }
            }
        }
        if schedule.temporal && settings.lambda_temporal > 0.0 {
            let target = inputs.target.as_ref().map(|(p, _)| p);
            for (name, pass) in [("temporal", Some(&inputs.source)), ("temporal_target", target)] {
                if let Some(Pass { out, history: Some(h) }) = pass {
                    t.push(name, h.loss(&out.splat, settings.temporal_loss), settings.lambda_temporal);
                }
            }
        }
        if let Some((student, teacher)) = &inputs.target {
            let (s, te) = (&student.out.heads, &teacher.heads);
            t.push("pl", mse(&s.multinomial_logits.sigmoid(), &te.multinomial_logits.sigmoid()), schedule.beta);
            if settings.lambda_evidential > 0.0 {
                let p_student = settings.clusters.maps(&s.dirichlet_logits)?.probability;
                let p_teacher = settings.clusters.maps(&te.dirichlet_logits)?.probability;
                t.push("e_t", mse(&p_student, &p_teacher), schedule.beta * settings.target_evidential_weight());
            }
            if settings.feature_consistency > 0.0 {
                let features = |o: &LssOutput| o.fused.as_ref().unwrap_or(&o.splat).shallow_clone();
                let f = mse(&features(student.out), &features(teacher));
                t.push("feature_consistency", f, schedule.beta * settings.feature_consistency);
            }
        }
        Ok(t)
    }

    /// The perspective Dice of logits `[B, N, C, h, w]` against labels of that shape with
    /// validity `[B, N, C]` ([`pv_loss`] under [`PvDice::Weighted`], the batch Dice of every
    /// camera under [`PvDice::Released`]); `None` when no camera has a valid class.
    fn pv_loss(
        &self,
        logits: &Tensor,
        labels: &Tensor,
        valid: &Tensor,
        scores: Option<&Tensor>,
    ) -> Result<Option<Tensor>, LossError> {
        match self.pv_mode {
            PvDice::Weighted => pv_loss(&self.pv, logits, labels, valid, scores),
            PvDice::Released => {
                let s = logits.size();
                let v = valid.view([s[0] * s[1], s[2], 1, 1]);
                if v.sum(Kind::Float).double_value(&[]) == 0.0 {
                    return Ok(None);
                }
                let flat = |t: &Tensor| t.reshape([s[0] * s[1], s[2], s[3], s[4]]) * &v;
                Ok(Some(self.pv.forward(&flat(&logits.sigmoid()), &flat(labels), None)?))
            }
        }
    }
}

/// `Loss_pv` under [`PvDice::Weighted`]: Dice of the perspective probabilities against the
/// labels (`[B, N, C, h, w]`) per camera, pooled over the camera's valid classes (`valid`
/// `[B, N, C]`; an invalid class is masked out of prediction and label), averaged over the
/// cameras with any valid class; each camera weighted by its frame's `R` (`scores` `[B]`,
/// `None`: all real) as the BEV Dice weighs it. `None` when no camera has a valid class.
pub fn pv_loss(
    dice: &DiceLoss,
    logits: &Tensor,
    labels: &Tensor,
    valid: &Tensor,
    scores: Option<&Tensor>,
) -> Result<Option<Tensor>, LossError> {
    let s = logits.size();
    let v = valid.view([s[0] * s[1], s[2], 1, 1]);
    let flat = |t: &Tensor| t.reshape([s[0] * s[1], s[2], s[3], s[4]]) * &v;
    let per_camera_r = scores.map(|r| r.repeat_interleave_self_int(s[1], 0, None));
    let per_camera = dice.per_sample(&flat(&logits.sigmoid()), &flat(labels), per_camera_r.as_ref())?;
    let cameras = v.amax([1_i64, 2, 3].as_slice(), false);
    let n = cameras.sum(Kind::Float);
    if n.double_value(&[]) == 0.0 {
        return Ok(None);
    }
    Ok(Some((per_camera * cameras).sum(Kind::Float) / n))
}

#[cfg(test)]
mod tests {
    use tch::Device;

    use super::*;

    /// One camera whose prediction is 0.5 everywhere on a 2 x 1 map with labels `[1, 0]` in
    /// one class: pooled Dice `D = 2 * 0.5 / (1 + 1) = 0.5` (σ aside).
    fn one_camera(dice: &DiceLoss, r: Option<f64>) -> f64 {
        let logits = Tensor::zeros([1, 1, 1, 1, 2], (Kind::Float, Device::Cpu));
        let labels = Tensor::from_slice(&[1.0_f32, 0.0]).view([1, 1, 1, 1, 2]);
        let valid = Tensor::ones([1, 1, 1], (Kind::Float, Device::Cpu));
        let r = r.map(|r| Tensor::from_slice(&[r]));
        pv_loss(dice, &logits, &labels, &valid, r.as_ref()).unwrap().unwrap().double_value(&[])
    }

    #[test]
    fn the_perspective_dice_weighs_a_synthetic_frame_as_the_bev_dice_does() {
        let released = DiceLoss::new(DiceWeighting::Released { threshold: 0.85 })
            .unwrap()
            .with_reduction(DiceReduction::Pooled)
            .with_sigma(1e-9)
            .unwrap();
        let real = one_camera(&released, None);
        assert!((real - 0.5).abs() < 1e-6, "{real}");
        // w(R) = R below the threshold, 1 above it.
        assert!((one_camera(&released, Some(0.5)) - 0.25).abs() < 1e-6);
        assert!((one_camera(&released, Some(0.9)) - 0.5).abs() < 1e-6);
        // The paper's 1 - D / R.
        let paper = DiceLoss::new(DiceWeighting::Paper)
            .unwrap()
            .with_reduction(DiceReduction::Pooled)
            .with_sigma(1e-9)
            .unwrap();
        assert!((one_camera(&paper, Some(0.625)) - (1.0 - 0.5 / 0.625)).abs() < 1e-6);
    }
}
