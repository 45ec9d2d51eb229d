//! On a machine where libtorch sees a GPU (`--features cuda`), the losses, maps and label
//! statistics give the CPU's values and gradients. Without a GPU the test has nothing to check.

mod common;

use common::{assert_close, values};
use nrseg::hlse::ClusterConfig;
use nrseg::label_stats::LabelStats;
use nrseg::loss::{DiceLoss, DiceWeighting, HlseLoss};
use tch::{Device, Kind, Tensor};

/// Dice (every variant) + HLSE on `device`: the loss and the gradients of both logit tensors.
fn losses_on(device: Device) -> Vec<f64> {
    tch::manual_seed(3);
    let options = (Kind::Double, Device::Cpu);
    let xm = Tensor::randn([2, 6, 8, 8], options).to_device(device).set_requires_grad(true);
    let xd = Tensor::randn([2, 6, 8, 8], options).to_device(device).set_requires_grad(true);
    let labels = Tensor::randint(2, [2, 6, 8, 8], options).to_device(device);
    // Scores and weights stay on the CPU: the losses move them.
    let r = Tensor::from_slice(&[0.4_f64, 1.0]);
    let hlse = HlseLoss::new(ClusterConfig::nuscenes_default());
    let hlse_loss = hlse.forward(&xd, &labels, 0.3, Some(&r)).unwrap().total;
    let weightings = [
        DiceWeighting::Paper,
        DiceWeighting::Released { threshold: 0.85 },
        DiceWeighting::M1,
        DiceWeighting::M2,
        DiceWeighting::Plain,
    ];
    let loss = weightings
        .into_iter()
        .fold(hlse_loss, |acc, w| acc + DiceLoss::new(w).unwrap().forward(&xm.sigmoid(), &labels, Some(&r)).unwrap());
    loss.backward();
    let maps = ClusterConfig::nuscenes_default().maps(&xd).unwrap();
    let fused = maps.fuse(&xm.sigmoid(), 0.45).unwrap();
    let mut stats = LabelStats::new(pgcm::bev::BevClass::ALL.iter().map(|c| c.name().to_owned()).collect()).unwrap();
    stats.add(&labels.get(0)).unwrap();
    let mut out = vec![loss.double_value(&[]), stats.overlap(0, 5) as f64];
    for t in [xm.grad(), xd.grad(), maps.uncertainty, fused] {
        out.extend(values(&t.to_device(Device::Cpu)));
    }
    out
}

#[test]
fn cuda_matches_cpu() {
    if !tch::Cuda::is_available() {
        eprintln!("no CUDA device: nothing to compare");
        return;
    }
    assert_close(&losses_on(Device::Cuda(0)), &losses_on(Device::Cpu), 1e-9);
}
