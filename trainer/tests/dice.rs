//! PGCM-weighted Dice against hand-computed values, its gradients, bounds and the paper's claim.
//! Most cases use the pooled reduction (the paper's equation); the class-mean cases are at the
//! end.

mod common;

use common::{assert_close, check_gradient, t, values};
use nrseg::LossError;
use nrseg::loss::{DiceLoss, DiceReduction, DiceWeighting, released_threshold_named, released_weight};
use tch::{Kind, Tensor};

const ALL: [DiceWeighting; 6] = [
    DiceWeighting::Paper,
    DiceWeighting::PaperHinge,
    DiceWeighting::Released { threshold: 0.85 },
    DiceWeighting::M1,
    DiceWeighting::M2,
    DiceWeighting::Plain,
];

/// The pooled loss (the paper's equation as written).
fn dice(weighting: DiceWeighting) -> DiceLoss {
    DiceLoss::new(weighting).unwrap().with_reduction(DiceReduction::Pooled)
}

/// The class-mean loss (the default).
fn class_mean(weighting: DiceWeighting) -> DiceLoss {
    DiceLoss::new(weighting).unwrap()
}

/// Two samples, one class, 2 x 2 cells.
/// Sample 0: P = [0.9, 0.2, 0.6, 0.1], L = [1, 0, 1, 0]: I = 1.5, Π = 1.8, Λ = 2, σ = 1, so
/// Π + Λ + σ = 4.8 and plain Dice = 1 - 3 / 4.8 = 0.375.
/// Sample 1: P = [0.5, 0.5, 0.5, 0.5], L = [0, 0, 0, 1]: I = 0.5, Π = 2, Λ = 1, so
/// Π + Λ + σ = 4 and plain Dice = 1 - 1 / 4 = 0.75.
fn batch() -> (Tensor, Tensor) {
    let p = t(&[0.9, 0.2, 0.6, 0.1, 0.5, 0.5, 0.5, 0.5], &[2, 1, 2, 2]);
    let l = t(&[1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0], &[2, 1, 2, 2]);
    (p, l)
}

#[test]
fn every_variant_is_plain_dice_when_r_is_one() {
    let (p, l) = batch();
    let ones = t(&[1.0, 1.0], &[2]);
    for w in ALL {
        for r in [None, Some(&ones)] {
            let loss = dice(w).per_sample(&p, &l, r).unwrap();
            assert_close(&values(&loss), &[0.375, 0.75], 1e-12);
            // Class-mean with one class: σ joins the numerator, 1 - (2 I + σ) / (Π + Λ + σ).
            let loss = class_mean(w).per_sample(&p, &l, r).unwrap();
            assert_close(&values(&loss), &[1.0 - 4.0 / 4.8, 1.0 - 2.0 / 4.0], 1e-12);
        }
    }
}

#[test]
fn variants_with_r_below_one_match_the_hand_arithmetic() {
    let (p, l) = batch();
    let r = t(&[0.5, 0.8], &[2]);
    let per_sample = |w| values(&dice(w).per_sample(&p, &l, Some(&r)).unwrap());
    // Paper: 1 - 2I / (R (Π + Λ + σ)).
    let paper = [1.0 - 3.0 / (0.5 * 4.8), 1.0 - 1.0 / (0.8 * 4.0)];
    assert_close(&paper, &[-0.25, 0.6875], 1e-12);
    assert_close(&per_sample(DiceWeighting::Paper), &paper, 1e-12);
    // Paper hinge: max(0, 1 - D / R): the first sample is past its optimum.
    assert_close(&per_sample(DiceWeighting::PaperHinge), &[0.0, 0.6875], 1e-12);
    // Released, threshold 0.85: both scores are <= 0.85, so w = R multiplies plain Dice.
    let released = per_sample(DiceWeighting::Released { threshold: 0.85 });
    assert_close(&released, &[0.5 * 0.375, 0.8 * 0.75], 1e-12);
    // Threshold 0.7: 0.8 > 0.7 weighs 1.
    let released = per_sample(DiceWeighting::Released { threshold: 0.7 });
    assert_close(&released, &[0.5 * 0.375, 0.75], 1e-12);
    // M1: 1 - 2 R I / (R Π + Λ + σ).
    let m1 = [1.0 - 2.0 * 0.5 * 1.5 / (0.5 * 1.8 + 2.0 + 1.0), 1.0 - 2.0 * 0.8 * 0.5 / (0.8 * 2.0 + 1.0 + 1.0)];
    assert_close(&per_sample(DiceWeighting::M1), &m1, 1e-12);
    // M2: q = 2 - R = [1.5, 1.2]; 1 - 2 q I / (q Π + Λ + σ).
    let m2 = [1.0 - 2.0 * 1.5 * 1.5 / (1.5 * 1.8 + 2.0 + 1.0), 1.0 - 2.0 * 1.2 * 0.5 / (1.2 * 2.0 + 1.0 + 1.0)];
    assert_close(&per_sample(DiceWeighting::M2), &m2, 1e-12);
    // Plain ignores R.
    assert_close(&per_sample(DiceWeighting::Plain), &[0.375, 0.75], 1e-12);
    // The batch loss is the mean over samples.
    let mean = dice(DiceWeighting::Paper).forward(&p, &l, Some(&r)).unwrap();
    assert_close(&[mean.double_value(&[])], &[f64::midpoint(paper[0], paper[1])], 1e-12);
}

#[test]
fn sums_run_over_classes_and_cells_of_each_sample() {
    // One sample, two classes, 1 x 2 cells: class 0 P = [1, 0], L = [1, 0]; class 1
    // P = [0.5, 0.5], L = [0, 1]. I = 1 + 0.5 = 1.5, Π = 2, Λ = 2: 1 - 3 / 5 = 0.4.
    let p = t(&[1.0, 0.0, 0.5, 0.5], &[1, 2, 1, 2]);
    let l = t(&[1.0, 0.0, 0.0, 1.0], &[1, 2, 1, 2]);
    let loss = dice(DiceWeighting::Plain).forward(&p, &l, None).unwrap();
    assert_close(&[loss.double_value(&[])], &[0.4], 1e-12);
}

#[test]
fn sigma_is_added_once_per_sample() {
    let (p, l) = batch();
    let loss = dice(DiceWeighting::Plain).with_sigma(0.5).unwrap();
    let got = values(&loss.per_sample(&p, &l, None).unwrap());
    assert_close(&got, &[1.0 - 3.0 / 4.3, 1.0 - 1.0 / 3.5], 1e-12);
}

#[test]
fn scores_are_clamped_to_r_min_and_one() {
    let (p, l) = batch();
    let r = t(&[0.0, 1.7], &[2]);
    // R = 0 -> r_min = 0.1: 1 - 3 / (0.1 * 4.8) = -5.25; R = 1.7 -> 1: plain 0.75.
    let got = values(&dice(DiceWeighting::Paper).per_sample(&p, &l, Some(&r)).unwrap());
    assert_close(&got, &[-5.25, 0.75], 1e-12);
    let strict = dice(DiceWeighting::Paper).with_r_min(0.5).unwrap();
    let got = values(&strict.per_sample(&p, &l, Some(&r)).unwrap());
    assert_close(&got, &[1.0 - 3.0 / (0.5 * 4.8), 0.75], 1e-12);
    assert_close(&values(&strict.clamp_scores(&r)), &[0.5, 1.0], 0.0);
}

#[test]
fn the_paper_loss_is_bounded_by_one_minus_one_over_r_min() {
    // Perfect prediction, R at the clamp: 1 - 2N / (r_min (2N + σ)) > 1 - 1 / r_min = -9.
    let p = t(&[1.0; 4], &[1, 1, 2, 2]);
    let r = t(&[0.0], &[1]);
    let loss = dice(DiceWeighting::Paper).forward(&p, &p, Some(&r)).unwrap();
    let expected = 1.0 - 8.0 / (0.1 * 9.0);
    assert_close(&[loss.double_value(&[])], &[expected], 1e-12);
    assert!(expected > -9.0);
}

#[test]
fn released_weight_is_one_above_the_threshold_and_r_below() {
    let r = t(&[0.2, 0.85, 0.86, 1.0], &[4]);
    assert_close(&values(&released_weight(&r, 0.85)), &[0.2, 0.85, 1.0, 1.0], 0.0);
}

#[test]
fn the_loss_stays_finite_at_the_extremes() {
    let logits = t(&[-1e4, 1e4, 0.0, -30.0, 30.0, 1e4, -1e4, 5.0], &[2, 1, 2, 2]);
    let empty = Tensor::zeros([2, 1, 2, 2], (Kind::Double, tch::Device::Cpu));
    let full = empty.ones_like();
    let r = t(&[0.0, 1.0], &[2]);
    for w in ALL {
        for labels in [&empty, &full] {
            let x = logits.copy().set_requires_grad(true);
            let loss = dice(w).forward(&x.sigmoid(), labels, Some(&r)).unwrap();
            loss.backward();
            assert!(loss.double_value(&[]).is_finite(), "{w:?}");
            assert!(values(&x.grad()).iter().all(|g| g.is_finite()), "{w:?}");
        }
    }
    // Empty labels and an empty prediction: 1 - 0 / σ = 1, not NaN.
    let loss = dice(DiceWeighting::Paper).forward(&empty, &empty, Some(&r)).unwrap();
    assert_eq!(loss.double_value(&[]), 1.0);
}

#[test]
fn gradients_match_finite_differences() {
    let logits = t(&[0.3, -1.2, 2.0, 0.1, -0.4, 0.8, 1.5, -2.2, 0.05, -0.7, 1.1, 0.6], &[2, 2, 1, 3]);
    let labels = t(&[1.0, 0.0, 1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0], &[2, 2, 1, 3]);
    let r = t(&[0.3, 1.0], &[2]);
    for w in ALL {
        let loss = dice(w);
        check_gradient(&logits, |x| loss.forward(&x.sigmoid(), &labels, Some(&r)).unwrap());
    }
}

#[test]
fn the_paper_weighting_rescales_the_plain_gradient_by_one_over_r() {
    // R only multiplies the ratio, so d loss / dP = (1 / R) d plain / dP: the direction, and
    // so the minimiser over P, is the plain one (see docs/losses.md).
    let (p, l) = batch();
    let grad = |w, r: &Tensor| {
        let x = p.copy().set_requires_grad(true);
        dice(w).forward(&x, &l, Some(r)).unwrap().backward();
        values(&x.grad())
    };
    let r = t(&[0.5, 0.8], &[2]);
    let plain = grad(DiceWeighting::Plain, &r);
    let paper = grad(DiceWeighting::Paper, &r);
    let scaled: Vec<f64> = plain.iter().enumerate().map(|(i, g)| g / if i < 4 { 0.5 } else { 0.8 }).collect();
    assert_close(&paper, &scaled, 1e-12);
}

/// One class on 2 x 4 cells, two labelled (N+ = 2, P = 1 there) and six not, each predicted
/// `q`, so P+ = 2 and P- = 6 q.
fn prediction_with_mass_outside(q: f64) -> (Tensor, Tensor) {
    let p = t(&[1.0, 1.0, q, q, q, q, q, q], &[1, 1, 2, 4]);
    let l = t(&[1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], &[1, 1, 2, 4]);
    (p, l)
}

#[test]
fn with_r_below_one_the_dice_optimum_allows_mass_outside_the_label() {
    // The paper's optimality condition 2 P+ = R (P+ + P- + N+ + σ) (loss 0), solved for P-:
    // P- = (2 - R) / R * P+ - N+ - σ. With R = 0.5, P+ = N+ = 2, σ = 1: P- = 3 * 2 - 2 - 1 = 3,
    // i.e. q = 0.5 on each of the six unlabelled cells, and P+ = 2 lies in the paper's interval
    // (N+ R / (2 - R), N+] = (2/3, 2].
    let r = t(&[0.5], &[1]);
    let paper = dice(DiceWeighting::Paper);
    let (p, l) = prediction_with_mass_outside(0.5);
    let at_optimum = paper.forward(&p, &l, Some(&r)).unwrap().double_value(&[]);
    assert_close(&[at_optimum], &[1.0 - 4.0 / (0.5 * (2.0 + 3.0 + 2.0 + 1.0))], 1e-12);
    assert_close(&[at_optimum], &[0.0], 1e-12);
    // Every prediction with 0 < P- <= 3 reaches the target: its loss is <= 0.
    for q in [0.1, 0.25, 0.4, 0.5] {
        let (p, l) = prediction_with_mass_outside(q);
        let loss = paper.forward(&p, &l, Some(&r)).unwrap().double_value(&[]);
        assert!(loss <= 1e-12, "q = {q}: {loss}");
    }
}

#[test]
fn with_r_one_the_dice_optimum_allows_no_mass_outside_the_label() {
    // With R = 1 the condition gives P- = P+ - N+ - σ <= -σ < 0: no prediction with P- > 0
    // reaches loss 0, and at P+ = N+ the loss (P- + σ) / (2 N+ + P- + σ) grows with P-.
    let r = t(&[1.0], &[1]);
    let paper = dice(DiceWeighting::Paper);
    let mut previous = f64::NEG_INFINITY;
    for q in [0.0, 0.1, 0.25, 0.4, 0.5, 1.0] {
        let (p, l) = prediction_with_mass_outside(q);
        let loss = paper.forward(&p, &l, Some(&r)).unwrap().double_value(&[]);
        let p_minus = 6.0 * q;
        assert_close(&[loss], &[(p_minus + 1.0) / (4.0 + p_minus + 1.0)], 1e-12);
        assert!(loss > 0.0 && loss > previous, "q = {q}: {loss}");
        previous = loss;
    }
}

#[test]
fn bad_settings_and_shapes_are_errors() {
    assert!(DiceLoss::new(DiceWeighting::Released { threshold: 1.2 }).is_err());
    let plain = dice(DiceWeighting::Plain);
    for sigma in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        assert!(plain.with_sigma(sigma).is_err(), "{sigma}");
    }
    for r_min in [0.0, -0.1, 1.5, f64::NAN] {
        assert!(plain.with_r_min(r_min).is_err(), "{r_min}");
    }
    let (p, l) = batch();
    let shape_error = |r: Result<Tensor, LossError>| {
        assert!(matches!(r, Err(LossError::Shape { .. })), "{r:?}");
    };
    shape_error(plain.forward(&p, &l.narrow(0, 0, 1), None));
    shape_error(plain.forward(&p.view([2, 2, 2]), &l.view([2, 2, 2]), None));
    shape_error(plain.forward(&p, &l, Some(&t(&[1.0, 1.0, 1.0], &[3]))));
}

#[test]
fn labels_and_scores_of_other_kinds_are_converted() {
    let (p, l) = batch();
    let p32 = p.to_kind(Kind::Float);
    let r = t(&[0.5, 0.8], &[2]);
    let got = dice(DiceWeighting::Paper).per_sample(&p32, &l.to_kind(Kind::Uint8), Some(&r)).unwrap();
    assert_eq!(got.kind(), Kind::Float);
    assert_close(&values(&got), &[-0.25, 0.6875], 1e-6);
}

#[test]
fn the_paper_hinge_stops_pushing_a_sample_past_its_optimum() {
    // Sample 0 has D = 3 / 4.8 = 0.625 >= R = 0.5: loss 0 and no gradient; sample 1 has
    // D = 0.25 < R = 0.8 and the paper's gradient.
    let (p, l) = batch();
    let r = t(&[0.5, 0.8], &[2]);
    let grad = |w| {
        let x = p.copy().set_requires_grad(true);
        dice(w).forward(&x, &l, Some(&r)).unwrap().backward();
        values(&x.grad())
    };
    let hinge = grad(DiceWeighting::PaperHinge);
    let paper = grad(DiceWeighting::Paper);
    assert_close(&hinge[..4], &[0.0; 4], 0.0);
    assert_close(&hinge[4..], &paper[4..], 1e-12);
    assert!(paper[..4].iter().any(|g| g.abs() > 0.0));
}

#[test]
fn under_the_released_weighting_a_score_of_zero_weighs_zero() {
    let (p, l) = batch();
    let r = t(&[0.0, 0.3], &[2]);
    let released = dice(DiceWeighting::Released { threshold: 0.85 });
    // No r_min clamp: w(0) = 0, w(0.3) = 0.3.
    assert_close(&values(&released.per_sample(&p, &l, Some(&r)).unwrap()), &[0.0, 0.3 * 0.75], 1e-12);
    assert_close(&values(&released.sample_weights(&r).unwrap()), &[0.0, 0.3], 0.0);
    let x = p.copy().set_requires_grad(true);
    released.forward(&x, &l, Some(&r)).unwrap().backward();
    assert_close(&values(&x.grad())[..4], &[0.0; 4], 0.0);
    // The paper's variants still clamp to r_min and have no sample weight.
    assert!(dice(DiceWeighting::Paper).sample_weights(&r).is_none());
    assert_close(&values(&dice(DiceWeighting::Paper).clamp_scores(&r)), &[0.1, 0.3], 0.0);
}

#[test]
fn the_night_and_rain_thresholds_are_selectable_by_name() {
    let r = t(&[0.87, 0.92, 0.99, 1.0], &[4]);
    let weight = |name| values(&released_weight(&r, released_threshold_named(name).unwrap()));
    assert_close(&weight("default"), &[1.0, 1.0, 1.0, 1.0], 0.0);
    assert_close(&weight("night"), &[0.87, 1.0, 1.0, 1.0], 0.0);
    // Rain: always R.
    assert_close(&weight("rain"), &[0.87, 0.92, 0.99, 1.0], 0.0);
    assert!(released_threshold_named("0.5").is_none());
}

#[test]
fn class_mean_averages_the_dice_of_each_class() {
    // One sample, two classes, 1 x 2 cells: class 0 P = [1, 0], L = [1, 0]: I = Π = Λ = 1,
    // D_0 = (2 + 1) / (1 + 1 + 1) = 1; class 1 P = [0.5, 0.5], L = [0, 1]: I = 0.5, Π = Λ = 1,
    // D_1 = (1 + 1) / 3 = 2/3. Plain: mean(0, 1/3) = 1/6 (pooled: 0.4).
    let p = t(&[1.0, 0.0, 0.5, 0.5], &[1, 2, 1, 2]);
    let l = t(&[1.0, 0.0, 0.0, 1.0], &[1, 2, 1, 2]);
    let plain = class_mean(DiceWeighting::Plain).forward(&p, &l, None).unwrap();
    assert_close(&[plain.double_value(&[])], &[1.0 / 6.0], 1e-12);
    // Paper with R = 0.5: mean(1 - 1 / 0.5, 1 - (2/3) / 0.5) = mean(-1, -1/3) = -2/3.
    let r = t(&[0.5], &[1]);
    let paper = class_mean(DiceWeighting::Paper).forward(&p, &l, Some(&r)).unwrap();
    assert_close(&[paper.double_value(&[])], &[-2.0 / 3.0], 1e-12);
    // Released: w(0.5) = 0.5 times the plain class mean.
    let released = class_mean(DiceWeighting::Released { threshold: 0.85 }).forward(&p, &l, Some(&r)).unwrap();
    assert_close(&[released.double_value(&[])], &[0.5 / 6.0], 1e-12);
    // M1, q = R = 0.5: class 0 1 - (1 + 1) / (0.5 + 1 + 1) = 0.2, class 1
    // 1 - (0.5 + 1) / (0.5 + 1 + 1) = 0.4: mean 0.3.
    let m1 = class_mean(DiceWeighting::M1).forward(&p, &l, Some(&r)).unwrap();
    assert_close(&[m1.double_value(&[])], &[0.3], 1e-12);
}

#[test]
fn class_mean_penalises_mass_on_a_class_absent_from_the_sample() {
    // One class, no label, P = q on 2 cells: loss = Π / (Π + σ) = 2q / (2q + 1), gradient
    // σ / (Π + σ)^2 per cell. Pooled, the same sample costs 1 whatever q is.
    let l = t(&[0.0, 0.0], &[1, 1, 1, 2]);
    for q in [0.0, 0.25, 0.5] {
        let x = t(&[q, q], &[1, 1, 1, 2]).set_requires_grad(true);
        let loss = class_mean(DiceWeighting::Plain).forward(&x, &l, None).unwrap();
        loss.backward();
        assert_close(&[loss.double_value(&[])], &[2.0 * q / (2.0 * q + 1.0)], 1e-12);
        let g = 1.0 / (2.0 * q + 1.0).powi(2);
        assert_close(&values(&x.grad()), &[g, g], 1e-12);
        let pooled = dice(DiceWeighting::Plain).forward(&x, &l, None).unwrap();
        assert_close(&[pooled.double_value(&[])], &[1.0], 1e-12);
    }
}

#[test]
fn class_mean_gradients_match_finite_differences() {
    let logits = t(&[0.3, -1.2, 2.0, 0.1, -0.4, 0.8, 1.5, -2.2, 0.05, -0.7, 1.1, 0.6], &[2, 2, 1, 3]);
    let labels = t(&[1.0, 0.0, 1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0], &[2, 2, 1, 3]);
    let r = t(&[0.3, 1.0], &[2]);
    for w in ALL {
        let loss = class_mean(w);
        check_gradient(&logits, |x| loss.forward(&x.sigmoid(), &labels, Some(&r)).unwrap());
    }
}
