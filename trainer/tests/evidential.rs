//! The evidential loss, the KL term, its annealing and the HLSE maps against hand-computed
//! values; gradients against finite differences.

mod common;

use common::{assert_close, check_gradient, t, values};
use nrseg::LossError;
use nrseg::hlse::{Cluster, ClusterConfig, ClusterError, NoneRule};
use nrseg::loss::{
    EdlReduction, HlseLoss, KlAnnealing, dirichlet_alpha, kl_to_uniform, remove_true_evidence, type2_ml_loss,
};
use tch::{Device, Kind, Tensor};

fn cluster(name: &str, classes: &[usize], none: NoneRule) -> Cluster {
    Cluster { name: name.to_owned(), classes: classes.to_vec(), none, parent: None }
}

fn nested(name: &str, classes: &[usize], parent: &str) -> Cluster {
    Cluster { parent: Some(parent.to_owned()), ..cluster(name, classes, NoneRule::ImplicitNone) }
}

/// Three classes: A = {0, 1} with `none_a`, B = {2} with an implicit none state.
fn three_classes(none_a: NoneRule) -> ClusterConfig {
    ClusterConfig::new(3, vec![cluster("A", &[0, 1], none_a), cluster("B", &[2], NoneRule::ImplicitNone)]).unwrap()
}

/// One sample, 3 classes, 1 x 2 cells. Cell 0: logits [2, -1, 0.5], labels [1, 0, 1];
/// cell 1: logits [0, 3, -2], labels [0, 0, 0]. So α is [3, 1, 1.5] and [1, 4, 1].
fn tiny() -> (Tensor, Tensor) {
    // Channel-major [1, 3, 1, 2]: channel c holds (cell 0, cell 1).
    let logits = t(&[2.0, 0.0, -1.0, 3.0, 0.5, -2.0], &[1, 3, 1, 2]);
    let labels = t(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0], &[1, 3, 1, 2]);
    (logits, labels)
}

#[test]
fn type2_loss_is_the_sum_of_log_s_over_alpha_of_labelled_categories() {
    // α = [3, 1, 2], S = 6: y = [0, 0, 1] costs log(6 / 2); y = [1, 0, 1] costs
    // log(6 / 3) + log(6 / 2) = log 6; y = 0 costs nothing.
    let alpha = t(&[3.0, 1.0, 2.0, 3.0, 1.0, 2.0, 3.0, 1.0, 2.0], &[3, 3]);
    let y = t(&[0.0, 0.0, 1.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0], &[3, 3]);
    let got = values(&type2_ml_loss(&alpha, &y));
    assert_close(&got, &[3.0_f64.ln(), 6.0_f64.ln(), 0.0], 1e-12);
}

#[test]
fn kl_to_the_uniform_dirichlet_matches_closed_forms() {
    // KL(Beta(2, 1) || Beta(1, 1)) = ∫ 2x ln(2x) dx = ln 2 - 1/2.
    // KL(Dir(3, 1, 1) || Dir(1, 1, 1)): density ratio 12 x² / 2, so
    // KL = ln 6 + 2 E[ln x] = ln 6 + 2 (ψ(3) - ψ(5)) = ln 6 - 2 (1/3 + 1/4) = ln 6 - 7/6.
    let beta = kl_to_uniform(&t(&[2.0, 1.0], &[1, 2]));
    assert_close(&values(&beta), &[2.0_f64.ln() - 0.5], 1e-12);
    let dir = kl_to_uniform(&t(&[3.0, 1.0, 1.0], &[1, 3]));
    assert_close(&values(&dir), &[6.0_f64.ln() - 7.0 / 6.0], 1e-12);
    // Per cell on [B, n, H, W]: the category axis is dimension 1.
    let cells = t(&[2.0, 1.0, 1.0, 1.0], &[1, 2, 1, 2]);
    assert_close(&values(&kl_to_uniform(&cells)), &[2.0_f64.ln() - 0.5, 0.0], 1e-12);
}

#[test]
fn kl_is_exactly_zero_at_alpha_one_and_positive_elsewhere() {
    for kind in [Kind::Float, Kind::Double] {
        for n in [2, 3, 5, 7] {
            let ones = Tensor::ones([2, n, 3, 3], (kind, Device::Cpu));
            let kl = kl_to_uniform(&ones);
            assert!(values(&kl).iter().all(|&v| v == 0.0), "{kind:?} n = {n}: {kl:?}");
        }
    }
    let alpha = t(&[1.0, 1.5, 1.0, 1.0, 1.0, 9.0], &[2, 3]);
    assert!(values(&kl_to_uniform(&alpha)).iter().all(|&v| v > 0.0));
}

#[test]
fn removing_true_evidence_sets_labelled_alphas_to_one() {
    let alpha = t(&[3.0, 2.0, 5.0], &[1, 3]);
    let y = t(&[1.0, 0.0, 1.0], &[1, 3]);
    assert_close(&values(&remove_true_evidence(&alpha, &y)), &[1.0, 2.0, 1.0], 0.0);
}

#[test]
fn annealing_is_min_of_one_and_it_over_total() {
    let anneal = KlAnnealing::new(400);
    let got: Vec<f64> = [0, 1, 100, 200, 399, 400, 401, 10_000].iter().map(|&it| anneal.weight(it)).collect();
    assert_close(&got, &[0.0, 1.0 / 400.0, 0.25, 0.5, 399.0 / 400.0, 1.0, 1.0, 1.0], 0.0);
    assert_eq!(KlAnnealing::new(0).weight(0), 1.0);
}

#[test]
fn hlse_loss_with_implicit_none_matches_the_hand_arithmetic() {
    // Cluster A = {0, 1} + none (α_none = 1):
    //   cell 0: α = [3, 1, 1], S = 5, y = [1, 0, 0]: ml = ln(5/3); α̃ = [1, 1, 1]: kl = 0.
    //   cell 1: α = [1, 4, 1], S = 6, y = [0, 0, 1] (none): ml = ln 6; α̃ = α:
    //     KL(Dir(1, 4, 1)) = ln(Γ(6)/Γ(4) / 2) + 3 (ψ(4) - ψ(6)) = ln 10 - 3 (1/4 + 1/5).
    // Cluster B = {2} + none:
    //   cell 0: α = [1.5, 1], S = 2.5, y = [1, 0]: ml = ln(2.5/1.5); kl = 0.
    //   cell 1: α = [1, 1], y = [0, 1]: ml = ln 2; kl = 0.
    // Mean over the 2 cells of the sum over clusters.
    let (logits, labels) = tiny();
    let loss = HlseLoss::new(three_classes(NoneRule::ImplicitNone));
    let out = loss.forward(&logits, &labels, 0.5, None).unwrap();
    let ml = ((5.0_f64 / 3.0).ln() + (2.5_f64 / 1.5).ln() + 6.0_f64.ln() + 2.0_f64.ln()) / 2.0;
    let kl = (10.0_f64.ln() - 3.0 * (0.25 + 0.2)) / 2.0;
    assert_close(&[out.ml.double_value(&[])], &[ml], 1e-12);
    assert_close(&[out.kl.double_value(&[])], &[kl], 1e-12);
    assert_close(&[out.total.double_value(&[])], &[ml + 0.5 * kl], 1e-12);
}

#[test]
fn hlse_loss_with_kl_only_supervises_unlabelled_cells_by_kl_alone() {
    // Cluster A = {0, 1}, no none state:
    //   cell 0: α = [3, 1], S = 4, y = [1, 0]: ml = ln(4/3); α̃ = [1, 1]: kl = 0.
    //   cell 1: α = [1, 4], y = [0, 0]: ml = 0; α̃ = [1, 4]:
    //     KL(Beta(1, 4)) = ln 4 + 3 (ψ(4) - ψ(5)) = ln 4 - 3/4.
    // Cluster B as before: ml = ln(2.5/1.5) and ln 2, kl = 0.
    let (logits, labels) = tiny();
    let loss = HlseLoss::new(three_classes(NoneRule::KlOnly));
    let out = loss.forward(&logits, &labels, 1.0, None).unwrap();
    let ml = ((4.0_f64 / 3.0).ln() + (2.5_f64 / 1.5).ln() + 2.0_f64.ln()) / 2.0;
    let kl = (4.0_f64.ln() - 0.75) / 2.0;
    assert_close(&[out.ml.double_value(&[])], &[ml], 1e-12);
    assert_close(&[out.kl.double_value(&[])], &[kl], 1e-12);
    assert_close(&[out.total.double_value(&[])], &[ml + kl], 1e-12);
}

#[test]
fn sample_weights_scale_each_sample_before_the_batch_mean() {
    // The same sample twice with w = [0.5, 1]: (0.5 l + 1 l) / 2 = 0.75 l.
    let (logits, labels) = tiny();
    let loss = HlseLoss::new(three_classes(NoneRule::ImplicitNone));
    let single = loss.forward(&logits, &labels, 0.5, None).unwrap();
    let two = |x: &Tensor| Tensor::cat(&[x, x], 0);
    let w = t(&[0.5, 1.0], &[2]);
    let weighted = loss.forward(&two(&logits), &two(&labels), 0.5, Some(&w)).unwrap();
    let expected = 0.75 * single.total.double_value(&[]);
    assert_close(&[weighted.total.double_value(&[])], &[expected], 1e-12);
}

#[test]
fn hlse_gradients_match_finite_differences() {
    // Logits kept away from 0, where ReLU has its kink.
    let logits = t(
        &[
            0.7, -0.3, 1.9, 0.4, -1.1, 2.5, 0.2, 0.9, -0.6, 1.3, 0.35, -2.0, 1.7, 0.15, -0.45, 0.8, 2.2, -0.9, 0.6,
            1.05, -0.25, 0.5, 3.0, 0.3,
        ],
        &[2, 3, 2, 2],
    );
    let labels = t(
        &[
            1.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0,
            1.0, 1.0, 0.0,
        ],
        &[2, 3, 2, 2],
    );
    let w = t(&[0.4, 1.0], &[2]);
    for none in [NoneRule::ImplicitNone, NoneRule::KlOnly] {
        let loss = HlseLoss::new(three_classes(none));
        check_gradient(&logits, |x| loss.forward(x, &labels, 0.7, Some(&w)).unwrap().total);
    }
}

#[test]
fn hlse_loss_stays_finite_at_the_extremes() {
    let config = ClusterConfig::nuscenes_default();
    let shape = [2, 6, 4, 4];
    let empty = Tensor::zeros(shape, (Kind::Float, Device::Cpu));
    let full = empty.ones_like();
    tch::manual_seed(0);
    let signs = Tensor::randint(2, shape, (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
    for none in [NoneRule::ImplicitNone, NoneRule::KlOnly] {
        let mut clusters = config.clusters().to_vec();
        // KlOnly needs two members; the single-class clusters keep their none state.
        for c in clusters.iter_mut().filter(|c| c.classes.len() >= 2) {
            c.none = none;
        }
        let loss = HlseLoss::new(ClusterConfig::new(6, clusters).unwrap());
        for scale in [0.0, 1.0, 1e4, 1e30] {
            for labels in [&empty, &full] {
                let x = (&signs * scale).set_requires_grad(true);
                let out = loss.forward(&x, labels, 1.0, None).unwrap();
                out.total.backward();
                let total = out.total.double_value(&[]);
                assert!(total.is_finite(), "{none:?} {scale}: {total}");
                assert!(values(&x.grad()).iter().all(|g| g.is_finite()), "{none:?} {scale}");
            }
        }
    }
}

#[test]
fn hlse_loss_rejects_mismatched_shapes() {
    let (logits, labels) = tiny();
    let loss = HlseLoss::new(three_classes(NoneRule::ImplicitNone));
    let shape_error = |r: Result<_, LossError>| assert!(matches!(r, Err(LossError::Shape { .. })));
    shape_error(loss.forward(&Tensor::cat(&[&logits, &logits], 1), &labels, 1.0, None));
    shape_error(loss.forward(&logits, &labels.narrow(3, 0, 1), 1.0, None));
    shape_error(loss.forward(&logits, &labels, 1.0, Some(&t(&[1.0, 1.0], &[2]))));
}

#[test]
fn maps_are_alpha_over_s_and_n_over_s_in_class_order() {
    // Clusters listed out of class order: {2, 0} + none and {1} + none.
    // Cell 0 α = [3, 1, 1.5], cell 1 α = [1, 4, 1].
    //   {2, 0}: cell 0 S = 1.5 + 3 + 1 = 5.5, cell 1 S = 1 + 1 + 1 = 3; n = 3.
    //   {1}:    cell 0 S = 1 + 1 = 2,          cell 1 S = 4 + 1 = 5;     n = 2.
    let config = ClusterConfig::new(
        3,
        vec![cluster("a", &[2, 0], NoneRule::ImplicitNone), cluster("b", &[1], NoneRule::ImplicitNone)],
    )
    .unwrap();
    let (logits, _) = tiny();
    let maps = config.maps(&logits).unwrap();
    // Channel-major (class 0 cells, class 1 cells, class 2 cells).
    let p = [3.0 / 5.5, 1.0 / 3.0, 1.0 / 2.0, 4.0 / 5.0, 1.5 / 5.5, 1.0 / 3.0];
    let u = [3.0 / 5.5, 3.0 / 3.0, 2.0 / 2.0, 2.0 / 5.0, 3.0 / 5.5, 3.0 / 3.0];
    assert_close(&values(&maps.probability), &p, 1e-12);
    assert_close(&values(&maps.uncertainty), &u, 1e-12);
    // Only class 1 at cell 1 (u = 0.4) is reliable at 0.45: the fused map takes p_e there and
    // the multinomial probability everywhere else.
    let reliable: Vec<bool> = Vec::try_from(&maps.reliable(0.45).flatten(0, -1)).unwrap();
    assert_eq!(reliable, [false, false, false, true, false, false]);
    let p_m = t(&[0.11, 0.12, 0.13, 0.14, 0.15, 0.16], &[1, 3, 1, 2]);
    let fused = maps.fuse(&p_m, 0.45).unwrap();
    assert_close(&values(&fused), &[0.11, 0.12, 0.13, 0.8, 0.15, 0.16], 1e-12);
    assert!(maps.fuse(&p_m.narrow(1, 0, 2), 0.45).is_err());
}

#[test]
fn uncertainty_is_n_over_s_with_and_without_a_none_state() {
    // α = [3, 1] for cluster {0, 1}: KlOnly n = 2, S = 4, u = 1/2; ImplicitNone n = 3, S = 5,
    // u = 3/5. Zero evidence gives u = 1 either way.
    let logits = t(&[2.0, -5.0, 0.0, -1.0], &[1, 2, 1, 2]);
    for (none, u) in [(NoneRule::KlOnly, 0.5), (NoneRule::ImplicitNone, 0.6)] {
        let config = ClusterConfig::new(2, vec![cluster("c", &[0, 1], none)]).unwrap();
        let maps = config.maps(&logits).unwrap();
        assert_close(&values(&maps.uncertainty), &[u, 1.0, u, 1.0], 1e-12);
        let alpha = values(&dirichlet_alpha(&logits));
        assert_close(&alpha, &[3.0, 1.0, 1.0, 1.0], 0.0);
    }
}

#[test]
fn cluster_configs_must_partition_the_classes() {
    let implicit = |name, classes: &[usize]| cluster(name, classes, NoneRule::ImplicitNone);
    let err = |n, clusters| ClusterConfig::new(n, clusters).unwrap_err();
    assert!(matches!(err(0, vec![]), ClusterError::NoClasses));
    assert!(matches!(err(2, vec![implicit("e", &[]), implicit("a", &[0, 1])]), ClusterError::Empty(_)));
    assert!(matches!(
        err(2, vec![cluster("k", &[0], NoneRule::KlOnly), implicit("a", &[1])]),
        ClusterError::Degenerate(_)
    ));
    assert!(matches!(err(2, vec![implicit("a", &[0, 2])]), ClusterError::OutOfRange { class: 2, .. }));
    assert!(matches!(err(2, vec![implicit("a", &[0, 1]), implicit("b", &[1])]), ClusterError::Duplicate(1)));
    assert!(matches!(err(3, vec![implicit("a", &[0, 2])]), ClusterError::Uncovered(1)));
}

#[test]
fn the_nuscenes_default_nests_each_road_marking_in_the_ground_and_round_trips_as_json() {
    let config = ClusterConfig::nuscenes_default();
    let shape: Vec<(&str, &[usize], Option<&str>)> =
        config.clusters().iter().map(|c| (c.name.as_str(), c.classes.as_slice(), c.parent.as_deref())).collect();
    assert_eq!(
        shape,
        [
            ("ground", &[0, 2][..], None),
            ("ped_crossing", &[1][..], Some("ground")),
            ("stop_line", &[3][..], Some("ground")),
            ("divider", &[5][..], Some("ground")),
            ("carpark", &[4][..], None),
        ]
    );
    assert!(config.clusters().iter().all(|c| c.none == NoneRule::ImplicitNone));
    assert_eq!((config.parent(0), config.parent(1), config.parent(4)), (None, Some(0), None));
    let json = serde_json::to_string(&config).unwrap();
    assert_eq!(serde_json::from_str::<ClusterConfig>(&json).unwrap(), config);
}

#[test]
fn a_nested_cluster_counts_only_on_the_cells_of_its_parent() {
    // A = {0, 1} + none at the top, B = {2} + none nested in A. tiny(): cell 0 is labelled
    // [1, 0, 1] with α = [3, 1, 1.5]; cell 1 has no label and α = [1, 4, 1].
    //   A, cell 0: S = 3 + 1 + 1 = 5, y = class 0: log(5/3). Cell 1: S = 6, y = none: log 6.
    //   B, cell 0 (A is labelled there): S = 1.5 + 1, y = class 2: log(2.5/1.5).
    //   B, cell 1: outside A's labels, 0 (a top-level B would add log 2).
    // KL: α̃ = 1 everywhere except A at cell 1, α̃ = [1, 4, 1].
    let config =
        ClusterConfig::new(3, vec![cluster("A", &[0, 1], NoneRule::ImplicitNone), nested("B", &[2], "A")]).unwrap();
    let (logits, labels) = tiny();
    let mean = HlseLoss::new(config.clone()).forward(&logits, &labels, 1.0, None).unwrap();
    let ml = ((5.0_f64 / 3.0).ln() + 6.0_f64.ln() + (2.5_f64 / 1.5).ln()) / 2.0;
    assert_close(&[mean.ml.double_value(&[])], &[ml], 1e-12);
    let kl_cell1 = kl_to_uniform(&t(&[1.0, 4.0, 1.0], &[1, 3])).double_value(&[0]);
    assert!(kl_cell1 > 0.0);
    assert_close(&[mean.kl.double_value(&[])], &[kl_cell1 / 2.0], 1e-12);
    // The sum over cells is the mean times the 2 cells.
    let sum = HlseLoss::new(config).with_reduction(EdlReduction::Sum).forward(&logits, &labels, 1.0, None).unwrap();
    assert_close(&[sum.ml.double_value(&[]), sum.kl.double_value(&[])], &[2.0 * ml, kl_cell1], 1e-12);
}

#[test]
fn a_parent_must_be_another_top_level_cluster() {
    let top = |name, classes: &[usize]| cluster(name, classes, NoneRule::ImplicitNone);
    let err = |clusters| ClusterConfig::new(3, clusters).unwrap_err();
    assert!(matches!(err(vec![top("a", &[0, 1]), nested("b", &[2], "x")]), ClusterError::Parent { .. }));
    assert!(matches!(err(vec![top("a", &[0, 1]), nested("b", &[2], "b")]), ClusterError::Parent { .. }));
    assert!(matches!(
        err(vec![top("a", &[0]), nested("b", &[1], "a"), nested("c", &[2], "b")]),
        ClusterError::Parent { .. }
    ));
    let json = r#"{"num_classes": 2, "clusters": [
        {"name": "a", "classes": [0], "none": "implicit_none"},
        {"name": "b", "classes": [1], "none": "implicit_none", "parent": "nowhere"}]}"#;
    assert!(serde_json::from_str::<ClusterConfig>(json).is_err());
}
