//! Streaming temporal fusion: alignment by a known ego motion moves a marked cell to the cell
//! computed by hand, the overlap mask is exact for a pure translation, the alignment loss has
//! its closed form, the ConvGRU keeps a state where its update gate is shut, and stream state
//! resets between scenes.

use nalgebra::Point2;
use nrseg::model::temporal::{
    ConvGru, StreamAlign, StreamFrame, StreamMemory, align, alignment_loss, ego_motion_theta,
};
use nrseg_schemas::Token;
use pgcm::bev::BevGrid;
use pgcm::geometry::GroundPose;
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

const GRID: BevGrid = BevGrid { lo: -50.0, resolution: 0.5, size: 200 };

fn pose(x: f64, y: f64, yaw_deg: f64) -> GroundPose {
    GroundPose { yaw: yaw_deg.to_radians(), origin: Point2::new(x, y) }
}

/// A `[1, 1, 200, 200]` feature that is 1 at `(row, col)` and 0 elsewhere.
fn marked(row: i64, col: i64) -> Tensor {
    let t = Tensor::zeros([1, 1, 200, 200], (Kind::Float, Device::Cpu));
    let _ = t.get(0).get(0).get(row).get(col).fill_(1.0);
    t
}

fn theta(previous: &GroundPose, current: &GroundPose) -> Tensor {
    let t: Vec<f32> = ego_motion_theta(previous, current, &GRID).iter().map(|&v| v as f32).collect();
    Tensor::from_slice(&t).view([1, 2, 3])
}

fn at(t: &Tensor, row: i64, col: i64) -> f64 {
    t.get(0).get(0).get(row).get(col).double_value(&[])
}

#[test]
fn a_forward_move_shifts_a_static_point_back_by_its_cells() {
    // Previous frame at the origin, heading +x; the point (20, 5) m is in cell
    // row (20 + 50) / 0.5 = 140, column (5 + 50) / 0.5 = 110. The ego drives 2 m forward:
    // the point is now at (18, 5) m, row 136, column 110.
    let (prev, cur) = (pose(0.0, 0.0, 0.0), pose(2.0, 0.0, 0.0));
    let (aligned, _) = align(&marked(140, 110), &theta(&prev, &cur));
    assert!((at(&aligned, 136, 110) - 1.0).abs() < 1e-5, "{}", at(&aligned, 136, 110));
    assert!((aligned.sum(Kind::Float).double_value(&[]) - 1.0).abs() < 1e-5);
}

#[test]
fn a_turn_in_place_rotates_a_static_point_about_the_ego() {
    // The ego turns 90 degrees left on the spot: the global point (10, 5) (row
    // (10 + 50) / 0.5 = 120, column 110) is, in the new frame, R(-90) (10, 5) = (5, -10) m:
    // row (5 + 50) / 0.5 = 110, column (-10 + 50) / 0.5 = 80.
    let (prev, cur) = (pose(0.0, 0.0, 0.0), pose(0.0, 0.0, 90.0));
    let (aligned, _) = align(&marked(120, 110), &theta(&prev, &cur));
    assert!((at(&aligned, 110, 80) - 1.0).abs() < 1e-4, "{}", at(&aligned, 110, 80));
    assert!((aligned.sum(Kind::Float).double_value(&[]) - 1.0).abs() < 1e-4);
}

#[test]
fn motion_in_a_rotated_global_frame_uses_the_previous_heading() {
    // Both frames head along global +y (yaw 90); the ego moves 3 m along global +y, i.e. 3 m
    // forward: a static point 13 m ahead (row 126, column 100) is now 10 m ahead (row 120).
    let (prev, cur) = (pose(4.0, -2.0, 90.0), pose(4.0, 1.0, 90.0));
    let (aligned, _) = align(&marked(126, 100), &theta(&prev, &cur));
    assert!((at(&aligned, 120, 100) - 1.0).abs() < 1e-4, "{}", at(&aligned, 120, 100));
}

#[test]
fn the_overlap_mask_is_exact_for_a_pure_translation() {
    // 2 m forward = 4 rows: current row i shows previous row i + 4, which exists for i <= 195.
    // 1.5 m to the left = 3 columns: column j shows previous column j + 3, for j <= 196.
    let (prev, cur) = (pose(10.0, 20.0, 0.0), pose(12.0, 21.5, 0.0));
    let ones = Tensor::ones([1, 3, 200, 200], (Kind::Float, Device::Cpu));
    let (aligned, mask) = align(&ones, &theta(&prev, &cur));
    let expected = Tensor::zeros([1, 1, 200, 200], (Kind::Float, Device::Cpu));
    let _ = expected.narrow(2, 0, 196).narrow(3, 0, 197).fill_(1.0);
    let diff = (&mask - &expected).abs().max().double_value(&[]);
    assert!(diff < 1e-5, "mask differs from the hand-computed overlap by {diff}");
    // Align(ones) is the mask in every channel.
    let diff = (&aligned - mask.expand([1, 3, 200, 200], false)).abs().max().double_value(&[]);
    assert!(diff < 1e-6);
}

#[test]
fn the_alignment_loss_is_the_mean_l1_over_the_overlap() {
    // Two channels, a 1 x 2 grid; the mask keeps the first cell only.
    let a = Tensor::from_slice(&[1.0_f32, 5.0, -2.0, 7.0]).view([1, 2, 1, 2]);
    let f = Tensor::from_slice(&[0.5_f32, 0.0, 1.0, 0.0]).view([1, 2, 1, 2]);
    let m = Tensor::from_slice(&[1.0_f32, 0.0]).view([1, 1, 1, 2]);
    // (|1 - 0.5| + |-2 - 1|) / (2 channels x 1 cell) = 1.75.
    let l = alignment_loss(&a, &f, &m).double_value(&[]);
    assert!((l - 1.75).abs() < 1e-6, "{l}");
    // No overlap: 0, not NaN.
    let l = alignment_loss(&a, &f, &m.zeros_like()).double_value(&[]);
    assert_eq!(l, 0.0);
}

#[test]
fn the_convgru_is_the_released_gated_linear_update_under_a_layer_norm() {
    // h' = LN_C((1 - z) h + z q), z = σ(W_z [h, x]), r = σ(W_r [h, x]), q = W_q [r h, x], with
    // 1 x 1 convolutions: per cell, a 2 x 4 matrix each (C = 2). Set the weights by hand.
    let vs = nn::VarStore::new(Device::Cpu);
    let gru = ConvGru::new(&vs.root(), 2);
    let mut vars = vs.variables();
    let set = |vars: &mut std::collections::HashMap<String, Tensor>, name: &str, w: &[f32]| {
        let v = vars.get_mut(name).unwrap();
        tch::no_grad(|| v.copy_(&Tensor::from_slice(w).view([2, 4, 1, 1])));
    };
    // z = σ(0) = 1/2 everywhere; r = σ(0) = 1/2; q = [h_0 + x_1, -x_0] (r h enters with 1/2).
    set(&mut vars, "convz.weight", &[0.0; 8]);
    set(&mut vars, "convr.weight", &[0.0; 8]);
    set(&mut vars, "convq.weight", &[2.0, 0.0, 0.0, 1.0, 0.0, 0.0, -1.0, 0.0]);
    // One cell: h = [1, 5], x = [2, -1]. q = [2 * 0.5 * 1 + (-1), -2] = [0, -2];
    // (1 - z) h + z q = [0.5, 2.5] + [0, -1] = [0.5, 1.5]: mean 1, variance 0.25, so the
    // LayerNorm (γ = 1, β = 0, eps 1e-5) gives [-0.5, 0.5] / sqrt(0.25 + 1e-5).
    let h = Tensor::from_slice(&[1.0_f32, 5.0]).view([1, 2, 1, 1]);
    let x = Tensor::from_slice(&[2.0_f32, -1.0]).view([1, 2, 1, 1]);
    let out = Vec::<f32>::try_from(&gru.step(&h, &x).flatten(0, -1)).unwrap();
    let expected = 1.0 / (1.0_f32 + 1e-5 / 0.25).sqrt();
    assert!((out[0] + expected).abs() < 1e-6 && (out[1] - expected).abs() < 1e-6, "{out:?}");
    // A reset fuses the feature with itself; forward() is the same step.
    let x = Tensor::randn([1, 2, 4, 4], (Kind::Float, Device::Cpu));
    assert!((gru.first(&x) - gru.step(&x, &x)).abs().max().double_value(&[]) < 1e-7);
    assert!((gru.forward(&x) - gru.first(&x)).abs().max().double_value(&[]) < 1e-7);
}

#[test]
fn stream_state_carries_within_a_scene_and_resets_between_scenes() {
    let (a1, a2, b1) = (Token(1), Token(2), Token(10));
    let c = 3;
    let mut memory = StreamMemory::default();
    let first = [StreamFrame { sample: a1, previous: None, pose: pose(0.0, 0.0, 0.0) }];
    let (h, resets) = memory.history(&first, &GRID, c, Device::Cpu, StreamAlign::Exact);
    assert_eq!(resets, 1);
    assert_eq!(h.mask.sum(Kind::Float).double_value(&[]), 0.0);
    assert_eq!(h.state.abs().sum(Kind::Float).double_value(&[]), 0.0);
    assert_eq!(h.reset.double_value(&[0, 0, 0, 0]), 1.0);
    // A reset slot's GRU input state is the current feature itself.
    let x = Tensor::full([1, c, 200, 200], 3.0, (Kind::Float, Device::Cpu));
    assert_eq!(h.state_for(&x).mean(Kind::Float).double_value(&[]), 3.0);
    let fused = Tensor::ones([1, c, 200, 200], (Kind::Float, Device::Cpu));
    memory.store(&first, &fused);

    // The next sample of the same scene: the stored state, aligned (no motion: unchanged).
    let next = [StreamFrame { sample: a2, previous: Some(a1), pose: pose(0.0, 0.0, 0.0) }];
    let (h, resets) = memory.history(&next, &GRID, c, Device::Cpu, StreamAlign::Exact);
    assert_eq!(resets, 0);
    assert!((h.mask.mean(Kind::Float).double_value(&[]) - 1.0).abs() < 1e-6);
    assert!((h.state.mean(Kind::Float).double_value(&[]) - 1.0).abs() < 1e-6);
    assert_eq!(h.reset.double_value(&[0, 0, 0, 0]), 0.0);
    assert!((h.state_for(&x).mean(Kind::Float).double_value(&[]) - 1.0).abs() < 1e-6);

    // The slot moved on to another scene: its first sample has no predecessor there.
    let other = [StreamFrame { sample: b1, previous: None, pose: pose(0.0, 0.0, 0.0) }];
    let (h, resets) = memory.history(&other, &GRID, c, Device::Cpu, StreamAlign::Exact);
    assert_eq!(resets, 1);
    assert_eq!(h.mask.sum(Kind::Float).double_value(&[]), 0.0);
    assert_eq!(h.state.abs().sum(Kind::Float).double_value(&[]), 0.0);
}
