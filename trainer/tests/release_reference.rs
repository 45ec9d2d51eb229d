//! Each term and choice of `--recipe released` against code ported from the NRSeg release
//! (`scripts/release_reference.py`, one subcommand per term, each citing the release file and
//! function it ports). Every reference also carries the result of a plausible wrong port
//! (`*_mutated`), and each test checks that its comparison tells the two apart, so a check that
//! cannot fail fails. Inputs and references are float64.

mod common;

use std::collections::HashMap;
use std::path::Path;

use common::run_project_script;
use nalgebra::Point2;
use nrseg::data::augment::{Affine2, AugmentSettings};
use nrseg::data::lidar::{self, DepthTargetSettings};
use nrseg::data::rng::Rng;
use nrseg::data::views::{EvalView, TeacherView};
use nrseg::heads::BiDppOutput;
use nrseg::loss::{DepthLoss, DiceLoss, DiceReduction, DiceWeighting};
use nrseg::model::erfnet::ErfnetHead;
use nrseg::model::lss::DepthBins;
use nrseg::model::temporal::{ConvGru, align, released_alignment_loss, released_motion_theta};
use nrseg::model::{GruInit, LssOutput};
use nrseg::objective::{Objective, Pass, StepInputs, StepSchedule};
use nrseg::settings::{Recipe, TrainSettings};
use nrseg_fixtures::{VERSION, shared_world};
use pgcm::bev::BevGrid;
use pgcm::geometry::GroundPose;
use pgcm::reference::{Reference, ReferenceSettings};
use tch::nn::{ModuleT, VarStore};
use tch::{Device, Kind, Tensor};

const TOLERANCE: f64 = 1e-6;

fn reference(command: &str, dir: &Path) -> HashMap<String, Tensor> {
    let out = dir.join(format!("{command}.safetensors"));
    run_project_script("release_reference.py", &[command, out.to_str().unwrap(), "--seed", "5"]);
    Tensor::read_safetensors(&out).unwrap().into_iter().collect()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size());
    (a.to_kind(Kind::Double) - b.to_kind(Kind::Double)).abs().max().double_value(&[])
}

/// Agrees with the reference within the tolerance, and tells the mutated one apart.
fn assert_matches(name: &str, got: &Tensor, expected: &Tensor, mutated: &Tensor) {
    let d = max_diff(got, expected);
    assert!(d <= TOLERANCE, "{name}: max |rust - release| = {d:e}");
    let m = max_diff(got, mutated);
    assert!(m > 100.0 * TOLERANCE, "{name}: the mutated reference is only {m:e} away: the check cannot fail");
}

#[test]
fn the_depth_loss_is_the_releases_weighted_cross_entropy() {
    let dir = tempfile::tempdir().unwrap();
    let r = reference("depth-loss", dir.path());
    let loss = DepthLoss::default().forward(&r["depth"], &r["occupancy"]).unwrap().unwrap();
    assert_matches("depth loss", &loss.view([1]), &r["loss"], &r["loss_mutated"]);
    // Without a point the release's loss is NaN and skipped; here it is absent.
    assert!(DepthLoss::default().forward(&r["depth"], &r["occupancy"].zeros_like()).unwrap().is_none());
}

#[test]
fn the_batch_dice_is_hierdamaps_dice_loss() {
    let dir = tempfile::tempdir().unwrap();
    let r = reference("dice", dir.path());
    let dice = DiceLoss::new(DiceWeighting::Plain).unwrap().with_reduction(DiceReduction::Batch);
    let loss = dice.forward(&r["logits"].sigmoid(), &r["labels"], None).unwrap();
    assert_matches("batch dice", &loss.view([1]), &r["loss"], &r["loss_mutated"]);
    // Released weighting with every R = 1 is the same loss.
    let released =
        DiceLoss::new(DiceWeighting::Released { threshold: 0.85 }).unwrap().with_reduction(DiceReduction::Batch);
    let ones = Tensor::ones([3], (Kind::Double, Device::Cpu));
    let same = released.forward(&r["logits"].sigmoid(), &r["labels"], Some(&ones)).unwrap();
    assert!(max_diff(&same, &loss) < 1e-12);
}

/// An affine's rows as the release's `post_rot` / `post_tran` pair.
fn post(a: &Affine2) -> Tensor {
    let [[a0, a1, a2], [b0, b1, b2]] = a.rows;
    Tensor::from_slice(&[a0, a1, b0, b1, a2, b2])
}

fn post_of(v: &serde_json::Value) -> Tensor {
    let f = |x: &serde_json::Value| x.as_f64().unwrap();
    let (rot, tran) = (&v[0], &v[1]);
    Tensor::from_slice(&[f(&rot[0][0]), f(&rot[0][1]), f(&rot[1][0]), f(&rot[1][1]), f(&tran[0]), f(&tran[1])])
}

#[test]
fn the_teacher_and_evaluation_views_are_the_releases() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("views.json");
    run_project_script("release_reference.py", &["views", path.to_str().unwrap()]);
    let cases: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    assert_eq!(cases.len(), 3);
    let aug = AugmentSettings::default();
    for c in cases {
        let dims = |v: &serde_json::Value| (v[0].as_u64().unwrap() as u32, v[1].as_u64().unwrap() as u32);
        let (real, input) = (dims(&c["real"]), dims(&c["input"]));
        let released = post(&EvalView::Released.view(&aug, real, input).affine);
        assert_matches("released eval view", &released, &post_of(&c["released"]), &post_of(&c["released_mutated"]));
        let squashed = post(&TeacherView::Squashed.view(EvalView::Released, &aug, real, input).affine);
        assert_matches("teacher view", &squashed, &post_of(&c["squashed"]), &post_of(&c["squashed_mutated"]));
        let centred = post(&EvalView::Centred.view(&aug, real, input).affine);
        assert!(max_diff(&centred, &post_of(&c["centred"])) <= TOLERANCE, "LSS's centred view");
    }
}

#[test]
fn lidar_depth_targets_are_the_releases_occupancy_on_the_fixture_world() {
    let reference = Reference::open(shared_world(), VERSION, ReferenceSettings::default()).unwrap();
    let index = &reference.index;
    let samples: Vec<_> = index.samples().iter().map(|s| s.token).collect();
    let aug = AugmentSettings::default();
    let input = (352_u32, 128_u32);
    let settings = DepthTargetSettings { sweeps: 3, bins: DepthBins::LSS, stride: 8 };
    let dir = tempfile::tempdir().unwrap();
    // A scene's third sample (two earlier sweeps to aggregate) and a first one (none), each camera
    // in a random augmented view (flips and rotations) but one, which has the evaluation view.
    for (k, &sample) in [samples[2], samples[10]].iter().enumerate() {
        let frame = reference.frame(sample).unwrap();
        let views: Vec<Affine2> = frame
            .cameras
            .iter()
            .enumerate()
            .map(|(c, view)| {
                let real = (view.camera.width, view.camera.height);
                if c == 0 {
                    EvalView::Released.view(&aug, real, input).affine
                } else {
                    aug.view(real, input, Some(&mut Rng::derive(17, &[k as u64, c as u64]))).affine
                }
            })
            .collect();
        let (points, key_ego) = lidar::key_frame_points(index, sample, settings.sweeps).unwrap();
        let mut ours = Vec::new();
        for (view, affine) in frame.cameras.iter().zip(&views) {
            ours.extend(lidar::camera_targets(&points, &key_ego, view, affine, input, &settings));
        }
        let request = serde_json::json!({
            "version": VERSION,
            "sample": sample.to_string(),
            "sweeps": settings.sweeps,
            "input": [input.0, input.1],
            "downsample": settings.stride,
            "cameras": frame.cameras.iter().map(|c| c.channel).collect::<Vec<_>>(),
            "affines": views.iter().map(|a| a.rows).collect::<Vec<_>>(),
        });
        let req = dir.path().join(format!("request-{k}.json"));
        std::fs::write(&req, serde_json::to_vec(&request).unwrap()).unwrap();
        let out = dir.path().join(format!("lidar-{k}.safetensors"));
        let world = shared_world().display().to_string();
        run_project_script("release_reference.py", &["lidar", &world, req.to_str().unwrap(), out.to_str().unwrap()]);
        let r: HashMap<String, Tensor> = Tensor::read_safetensors(&out).unwrap().into_iter().collect();
        let ours = Tensor::from_slice(&ours).view(r["occupancy"].size().as_slice()).to_kind(Kind::Double);
        let occupied = ours.sum(Kind::Double).double_value(&[]);
        assert!(occupied > 1000.0, "sample {k}: only {occupied} occupied bins");
        assert_eq!(max_diff(&ours, &r["occupancy"]), 0.0, "sample {k}: occupancy differs from the release's");
        assert!(max_diff(&ours, &r["occupancy_mutated"]) >= 1.0, "counts and occupancy should differ");
    }
}

#[test]
fn the_released_alignment_and_loss_tr_are_update_bev_features() {
    let dir = tempfile::tempdir().unwrap();
    let r = reference("temporal", dir.path());
    let grid = BevGrid::default();
    let poses = Vec::<f64>::try_from(r["poses"].flatten(0, -1)).unwrap();
    let first = Vec::<f64>::try_from(&r["first"]).unwrap();
    let mut thetas = Vec::new();
    for (k, p) in poses.chunks(6).enumerate() {
        let previous = GroundPose { yaw: p[0], origin: Point2::new(p[2], p[3]) };
        let current = GroundPose { yaw: p[1], origin: Point2::new(p[4], p[5]) };
        if first[k] == 1.0 {
            thetas.extend([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
        } else {
            thetas.extend(released_motion_theta(&previous, &current, &grid));
        }
    }
    let theta = Tensor::from_slice(&thetas).view([3, 2, 3]);
    let carried: Tensor = 1.0 - &r["first"];
    let carried = carried.view([3, 1, 1, 1]);
    let (aligned, mask) = align(&r["prev"], &theta);
    let state = aligned * (&mask * &carried);
    assert_matches("released alignment", &state, &r["warped"], &r["warped_mutated"]);
    let loss = released_alignment_loss(&state, &r["curr"], &carried);
    let d = max_diff(&loss.view([1]), &r["trans_loss"]);
    assert!(d <= TOLERANCE, "Loss_tr: {d:e}");
}

#[test]
fn target_consistency_terms_add_up_to_the_releases_loss_bev() {
    let settings = TrainSettings::for_recipe(
        Recipe::Released,
        "/unused".into(),
        VERSION.into(),
        nrseg::data::splits::Task::Uda { source: "boston".into(), target: "singapore".into() },
    );
    let objective = Objective::new(&settings).unwrap();
    tch::manual_seed(11);
    let opts = (Kind::Double, Device::Cpu);
    let out = |fused: Tensor| LssOutput {
        heads: BiDppOutput {
            multinomial_logits: Tensor::randn([2, 6, 8, 8], opts),
            dirichlet_logits: Tensor::randn([2, 6, 8, 8], opts) * 2.0,
        },
        splat: Tensor::randn([2, 4, 8, 8], opts),
        fused: Some(fused),
        pv_logits: None,
        depth: Tensor::zeros([2, 6, 41, 1, 1], opts),
    };
    let (source, student, teacher) = (
        out(Tensor::randn([2, 4, 8, 8], opts)),
        out(Tensor::randn([2, 4, 8, 8], opts)),
        out(Tensor::randn([2, 4, 8, 8], opts)),
    );
    let labels = Tensor::rand([2, 6, 8, 8], opts).gt(0.5).to_kind(Kind::Double);
    let scores = Tensor::from_slice(&[1.0_f64, 0.6]);
    let inputs = StepInputs {
        source: Pass { out: &source, history: None },
        target: Some((Pass { out: &student, history: None }, &teacher)),
        labels: &labels,
        scores: &scores,
        pv_labels: [None, None],
        depth: None,
    };
    let w1 = 0.037;
    let schedule = StepSchedule { lr: 0.0, kl_weight: 0.5, beta: w1, temporal: false };
    let terms = objective.terms(&settings, &inputs, &schedule).unwrap();
    let target: f64 = ["pl", "e_t", "feature_consistency"]
        .iter()
        .map(|n| {
            let t = &terms.terms[n];
            t.weight * t.value.double_value(&[])
        })
        .sum();
    // The release's formula, from the same heads' probabilities.
    let p = |o: &LssOutput| settings.clusters.maps(&o.heads.dirichlet_logits).unwrap().probability;
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.safetensors");
    Tensor::write_safetensors(
        &[
            ("w1", Tensor::from_slice(&[w1])),
            ("student_logits", student.heads.multinomial_logits.shallow_clone()),
            ("teacher_logits", teacher.heads.multinomial_logits.shallow_clone()),
            ("student_p", p(&student)),
            ("teacher_p", p(&teacher)),
            ("student_fused", student.fused.as_ref().unwrap().shallow_clone()),
            ("teacher_fused", teacher.fused.as_ref().unwrap().shallow_clone()),
        ],
        &input,
    )
    .unwrap();
    let out_path = dir.path().join("out.safetensors");
    run_project_script("release_reference.py", &["consistency", input.to_str().unwrap(), out_path.to_str().unwrap()]);
    let r: HashMap<String, Tensor> = Tensor::read_safetensors(&out_path).unwrap().into_iter().collect();
    let got = Tensor::from_slice(&[target]);
    assert_matches("loss_bev", &got, &r["loss_bev"], &r["loss_bev_mutated"]);
}

#[test]
fn stream_pieces_are_the_releases_sub_sequences() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("split.json");
    run_project_script("release_reference.py", &["split", path.to_str().unwrap(), "--seed", "5"]);
    let cases: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let ranges = |v: &serde_json::Value| -> Vec<Option<(usize, usize)>> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|p| (!p.is_null()).then(|| (p[0].as_u64().unwrap() as usize, p[1].as_u64().unwrap() as usize)))
            .collect()
    };
    let mut told_apart = 0;
    for c in &cases {
        let perm: Vec<usize> =
            c["permutation"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as usize).collect();
        let ours: Vec<Option<(usize, usize)>> = nrseg::data::stream::sub_sequences(
            c["len"].as_u64().unwrap() as usize,
            c["parts"].as_u64().unwrap() as usize,
            &perm,
        )
        .into_iter()
        .map(|r| Some((r.start, r.end)))
        .collect();
        assert_eq!(ours, ranges(&c["pieces"]), "{c}");
        told_apart += usize::from(ours != ranges(&c["mutated"]));
    }
    assert!(told_apart > 0, "no case tells the mutated split apart");
}

#[test]
fn the_erfnet_perspective_decoder_is_the_releases() {
    let dir = tempfile::tempdir().unwrap();
    let r = reference("erfnet", dir.path());
    let mut vs = VarStore::new(Device::Cpu);
    let head = ErfnetHead::new(&(vs.root() / "pvhead"), 64, 16, 6);
    vs.set_kind(Kind::Double);
    let mut loaded = 0;
    for (name, mut var) in vs.variables() {
        let saved = r.get(&name).unwrap_or_else(|| panic!("the reference has no {name}"));
        assert_eq!(saved.size(), var.size(), "{name}");
        tch::no_grad(|| var.copy_(saved));
        loaded += 1;
    }
    let release_tensors = r.keys().filter(|k| k.starts_with("pvhead.")).count();
    assert_eq!(loaded, release_tensors, "every release tensor has a variable and back");
    let logits = tch::no_grad(|| head.forward_t(&r["context"], false));
    assert_eq!(logits.size(), [3, 6, 128, 352], "8x the feature stride: the input resolution");
    assert_matches("erfnet logits", &logits, &r["logits"], &r["logits_mutated"]);
}

/// Standard deviation and kurtosis of a tensor's values.
fn moments(t: &Tensor) -> (f64, f64) {
    let v = t.to_kind(Kind::Double).flatten(0, -1);
    let centred = &v - v.mean(Kind::Double);
    let var = centred.square().mean(Kind::Double).double_value(&[]);
    let kurt = centred.pow_tensor_scalar(4).mean(Kind::Double).double_value(&[]) / (var * var);
    (var.sqrt(), kurt)
}

#[test]
fn the_kaiming_gru_starts_as_mmcvs_kaiming_init() {
    // mmcv kaiming_init: kaiming_normal_(mode='fan_out', nonlinearity='relu'): a normal with
    // std sqrt(2 / fan_out), fan_out = C for 1x1 kernels; Xavier uniform has std
    // sqrt(6 / 3C) / sqrt(3) and a uniform's kurtosis 1.8 (a normal's is 3).
    tch::manual_seed(3);
    let c = 64;
    let std_of = |init: GruInit| {
        let vs = VarStore::new(Device::Cpu);
        let _gru = ConvGru::with_init(&(vs.root() / "temporal"), c, init);
        let weights: Vec<Tensor> = vs
            .variables()
            .into_iter()
            .filter(|(n, _)| n.ends_with("weight") && n.contains("conv"))
            .map(|(_, t)| t.flatten(0, -1))
            .collect();
        assert_eq!(weights.len(), 3, "convz, convr, convq");
        moments(&Tensor::cat(&weights, 0))
    };
    let (kaiming, kurt) = std_of(GruInit::Kaiming);
    let expected = (2.0 / c as f64).sqrt();
    assert!((kaiming / expected - 1.0).abs() < 0.03, "std {kaiming} vs {expected}");
    assert!((kurt - 3.0).abs() < 0.3, "kurtosis {kurt}: not a normal");
    let (xavier, kurt) = std_of(GruInit::Xavier);
    assert!((xavier / ((6.0 / (3 * c) as f64).sqrt() / 3f64.sqrt()) - 1.0).abs() < 0.03);
    assert!((kurt - 1.8).abs() < 0.2, "kurtosis {kurt}: not a uniform");
}

#[test]
fn calibration_only_camera_poses_are_the_calibrated_sensor_records() {
    use nrseg::data::sample::{CameraInput, CameraPose};
    let reference = Reference::open(shared_world(), VERSION, ReferenceSettings::default()).unwrap();
    // The tables themselves, read apart from the index.
    let table = |name: &str| -> Vec<serde_json::Value> {
        serde_json::from_str(
            &std::fs::read_to_string(shared_world().join(VERSION).join(format!("{name}.json"))).unwrap(),
        )
        .unwrap()
    };
    let calibs: HashMap<String, serde_json::Value> =
        table("calibrated_sensor").into_iter().map(|c| (c["token"].as_str().unwrap().to_owned(), c)).collect();
    let data: HashMap<String, serde_json::Value> =
        table("sample_data").into_iter().map(|d| (d["token"].as_str().unwrap().to_owned(), d)).collect();
    let sample = reference.index.samples()[4].token;
    let frame = reference.frame(sample).unwrap();
    let dataset = common::fixture_dataset(CameraPose::Calibration);
    let prepared = nrseg::data::sample::prepare(&dataset, &common::eval_plan(sample)).unwrap();
    let mut moved = 0.0_f64;
    for (view, packed) in frame.cameras.iter().zip(&prepared.cameras) {
        let calib = &calibs[data[&view.sample_data.to_string()]["calibrated_sensor_token"].as_str().unwrap()];
        let t: Vec<f64> = calib["translation"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        let got: Vec<f64> = packed[18..21].iter().map(|&v| f64::from(v)).collect();
        common::assert_close(&got, &t, 1e-5);
        let ego = CameraInput::new(view, &frame.bev, &Affine2::IDENTITY);
        moved = moved.max((ego.translation - nalgebra::Vector3::from_row_slice(&t)).norm());
    }
    // The fixture's cameras fire while the car moves: their ego poses are not the lidar's.
    assert!(moved > 0.05, "ego and calibration placements agree to {moved} m: the check cannot fail");
}
