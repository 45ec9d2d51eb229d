//! The BiDPP heads: shapes, the two distributions' ranges, gradients reaching both heads, and a
//! few optimiser steps of Dice + HLSE through them.

mod common;

use common::{assert_close, values};
use nrseg::heads::{BiDppConfig, BiDppHead, BiDppOutput};
use nrseg::hlse::ClusterConfig;
use nrseg::loss::{DiceLoss, DiceWeighting, HlseLoss};
use tch::nn::{self, ModuleT, OptimizerConfig};
use tch::{Device, Kind, Tensor};

fn head(hidden_channels: Option<i64>) -> (nn::VarStore, BiDppHead) {
    tch::manual_seed(7);
    let vs = nn::VarStore::new(Device::Cpu);
    let config = BiDppConfig { in_channels: 4, classes: 6, hidden_channels };
    let head = BiDppHead::new(&(vs.root() / "bidpp"), config);
    (vs, head)
}

#[test]
fn both_heads_map_any_feature_map_to_c_channels() {
    for hidden in [None, Some(8)] {
        let (_vs, head) = head(hidden);
        assert_eq!(head.classes(), 6);
        for (h, w) in [(5, 7), (16, 16)] {
            let features = Tensor::randn([3, 4, h, w], (Kind::Float, Device::Cpu));
            let out = head.heads(&features, false);
            assert_eq!(out.multinomial_logits.size(), [3, 6, h, w]);
            assert_eq!(out.dirichlet_logits.size(), [3, 6, h, w]);
            let p = values(&out.probabilities());
            assert!(p.iter().all(|&v| v > 0.0 && v < 1.0));
            assert!(values(&out.evidence()).iter().all(|&v| v >= 0.0));
            assert!(values(&out.alpha()).iter().all(|&v| v >= 1.0));
        }
    }
}

#[test]
fn the_module_output_is_both_logits_concatenated() {
    let (_vs, head) = head(Some(8));
    let features = Tensor::randn([2, 4, 6, 6], (Kind::Float, Device::Cpu));
    let out = head.heads(&features, false);
    let concatenated = head.forward_t(&features, false);
    assert_eq!(concatenated.size(), [2, 12, 6, 6]);
    let split = BiDppOutput::split(&concatenated, 6);
    assert_close(&values(&split.multinomial_logits), &values(&out.multinomial_logits), 0.0);
    assert_close(&values(&split.dirichlet_logits), &values(&out.dirichlet_logits), 0.0);
    // alpha = relu(D_d) + 1, probabilities = sigmoid(D_m), elementwise.
    let d = values(&out.dirichlet_logits);
    let expected: Vec<f64> = d.iter().map(|&x| x.max(0.0) + 1.0).collect();
    assert_close(&values(&out.alpha()), &expected, 1e-6);
    let m = values(&out.multinomial_logits);
    let expected: Vec<f64> = m.iter().map(|&x| 1.0 / (1.0 + (-x).exp())).collect();
    assert_close(&values(&out.probabilities()), &expected, 1e-6);
}

#[test]
fn the_heads_share_the_3x3_block_and_have_their_own_outputs_and_all_receive_gradients() {
    let (vs, head) = head(Some(8));
    let features = Tensor::randn([2, 4, 6, 6], (Kind::Float, Device::Cpu));
    let labels = Tensor::randint(2, [2, 6, 6, 6], (Kind::Float, Device::Cpu));
    let out = head.heads(&features, true);
    let dice = DiceLoss::new(DiceWeighting::Paper).unwrap();
    let hlse = HlseLoss::new(ClusterConfig::nuscenes_default());
    let r = Tensor::from_slice(&[1.0_f32, 0.6]);
    let loss = dice.forward(&out.probabilities(), &labels, Some(&r)).unwrap()
        + hlse.forward(&out.dirichlet_logits, &labels, 0.5, None).unwrap().total;
    loss.backward();
    let variables = vs.variables();
    let mut names: Vec<&str> = variables.keys().map(String::as_str).collect();
    names.sort_unstable();
    // As released: one conv3x3 -> BN (gamma 1) block, two 1x1 outputs.
    assert_eq!(
        names,
        [
            "bidpp.dirichlet.out.bias",
            "bidpp.dirichlet.out.weight",
            "bidpp.multinomial.out.bias",
            "bidpp.multinomial.out.weight",
            "bidpp.shared.bn.bias",
            "bidpp.shared.bn.running_mean",
            "bidpp.shared.bn.running_var",
            "bidpp.shared.bn.weight",
            "bidpp.shared.conv.weight",
        ]
    );
    assert_eq!(values(&variables["bidpp.shared.bn.weight"]), [1.0; 8]);
    for (name, var) in variables.iter().filter(|(_, v)| v.requires_grad()) {
        let grad = var.grad();
        assert!(grad.defined(), "{name} got no gradient");
        assert!(grad.abs().sum(Kind::Double).double_value(&[]) > 0.0, "{name}");
    }
}

#[test]
fn a_few_steps_of_dice_plus_hlse_reduce_the_loss() {
    let (vs, head) = head(Some(8));
    let features = Tensor::randn([2, 4, 8, 8], (Kind::Float, Device::Cpu));
    let labels = features.narrow(1, 0, 1).gt(0.0).to_kind(Kind::Float).repeat([1, 6, 1, 1]);
    let dice = DiceLoss::new(DiceWeighting::Paper).unwrap();
    let hlse = HlseLoss::new(ClusterConfig::nuscenes_default());
    let r = Tensor::from_slice(&[1.0_f32, 0.7]);
    let mut opt = nn::Adam::default().build(&vs, 1e-2).unwrap();
    let mut losses = Vec::new();
    for _ in 0..30 {
        let out = head.heads(&features, true);
        let loss = dice.forward(&out.probabilities(), &labels, Some(&r)).unwrap()
            + hlse.forward(&out.dirichlet_logits, &labels, 1.0, None).unwrap().total;
        opt.backward_step(&loss);
        losses.push(loss.double_value(&[]));
    }
    assert!(losses[29] < losses[0] - 0.1, "{losses:?}");
}
