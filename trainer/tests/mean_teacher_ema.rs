//! The EMA teacher on a 2-layer model (linear, then BatchNorm): one training-mode forward pass
//! updates the student's BatchNorm running statistics, and one EMA step moves every teacher
//! variable, running statistics included, as computed by hand below.

mod common;

use common::{assert_close, t, values};
use nrseg::teacher::{ema_update, init_teacher};
use tch::nn::{self, Module, ModuleT, VarStore};
use tch::{Device, Kind};

/// The 2-layer model: `linear 2 -> 2`, then `batch_norm1d(2)` (momentum 0.1).
fn model(vs: &VarStore) -> (nn::Linear, nn::BatchNorm) {
    let root = vs.root();
    let linear = nn::linear(&root / "linear", 2, 2, nn::LinearConfig::default());
    (linear, nn::batch_norm1d(&root / "bn", 2, nn::BatchNormConfig::default()))
}

#[test]
fn the_ema_step_averages_weights_and_batchnorm_statistics_as_by_hand() {
    let student_vs = VarStore::new(Device::Cpu);
    let (mut linear, mut bn) = model(&student_vs);
    tch::no_grad(|| {
        linear.ws.copy_(&t(&[1.0, 2.0, 3.0, 4.0], &[2, 2]).to_kind(Kind::Float));
        linear.bs.as_mut().unwrap().copy_(&t(&[0.5, -0.5], &[2]).to_kind(Kind::Float));
        // tch draws the BatchNorm weight at random; the hand computation starts from 1.
        bn.ws.as_mut().unwrap().copy_(&t(&[1.0, 1.0], &[2]).to_kind(Kind::Float));
    });
    let mut teacher_vs = VarStore::new(Device::Cpu);
    let (teacher_linear, teacher_bn) = model(&teacher_vs);
    init_teacher(&mut teacher_vs, &student_vs).unwrap();

    // y = x W^T + b for x = [1, 0], [0, 1], [2, 2]: [1.5, 2.5], [2.5, 3.5], [6.5, 13.5].
    // Batch mean [3.5, 6.5]; unbiased variance [(4 + 1 + 9) / 2, (16 + 9 + 49) / 2] = [7, 37].
    // Running stats (momentum 0.1): mean 0.9 * 0 + 0.1 * [3.5, 6.5] = [0.35, 0.65],
    // variance 0.9 * 1 + 0.1 * [7, 37] = [1.6, 4.6].
    let x = t(&[1.0, 0.0, 0.0, 1.0, 2.0, 2.0], &[3, 2]).to_kind(Kind::Float);
    let _ = bn.forward_t(&linear.forward(&x), true);
    assert_close(&values(&bn.running_mean), &[0.35, 0.65], 1e-6);
    assert_close(&values(&bn.running_var), &[1.6, 4.6], 1e-6);
    // An optimiser step stands in: new student weights.
    tch::no_grad(|| {
        linear.ws.copy_(&t(&[3.0, 2.0, 1.0, 0.0], &[2, 2]).to_kind(Kind::Float));
        bn.ws.as_mut().unwrap().copy_(&t(&[2.0, 3.0], &[2]).to_kind(Kind::Float));
    });

    // θ_t <- 0.75 θ_t + 0.25 θ_s for every variable.
    ema_update(&teacher_vs, &student_vs, 0.75).unwrap();
    // W: 0.75 [[1, 2], [3, 4]] + 0.25 [[3, 2], [1, 0]] = [[1.5, 2], [2.5, 3]]; b unchanged.
    assert_close(&values(&teacher_linear.ws), &[1.5, 2.0, 2.5, 3.0], 1e-6);
    assert_close(&values(teacher_linear.bs.as_ref().unwrap()), &[0.5, -0.5], 1e-6);
    // BN weight: 0.75 * 1 + 0.25 * [2, 3] = [1.25, 1.5]; bias stays 0.
    assert_close(&values(teacher_bn.ws.as_ref().unwrap()), &[1.25, 1.5], 1e-6);
    assert_close(&values(teacher_bn.bs.as_ref().unwrap()), &[0.0, 0.0], 1e-6);
    // Running mean: 0.75 * 0 + 0.25 * [0.35, 0.65]; variance: 0.75 * 1 + 0.25 * [1.6, 4.6].
    assert_close(&values(&teacher_bn.running_mean), &[0.0875, 0.1625], 1e-6);
    assert_close(&values(&teacher_bn.running_var), &[1.15, 1.9], 1e-6);
}
