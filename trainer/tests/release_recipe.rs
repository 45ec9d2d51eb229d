//! `--recipe released --task uda --stream --pv` on the fixture world: every term of the
//! release's total loss is logged by name with a finite value and its weight, and evaluation
//! uses the release's view and labels. The perspective labels are the release's six classes
//! from the fixture's trainId maps of the real images (`--pv-labels masks`; the published
//! release reads SAN's maps, which the fixture world has none of).

mod common;

use common::{dataroot, nrseg_train, nrseg_train_ok, read_jsonl};
use serde_json::Value;

#[test]
fn a_released_uda_stream_pv_run_logs_every_term_of_the_releases_loss() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("released");
    let masks = format!("{}/labels/{{camera}}/{{basename}}.png", dataroot());
    let out = run.display().to_string();
    let world = dataroot();
    #[rustfmt::skip]
    let args = [
        "train", "--version", nrseg_fixtures::VERSION, "--dataroot", &world, "--out", &out,
        "--recipe", "released", "--task", "uda", "--source", "boston", "--target", "singapore",
        "--stream", "--pv", "--pv-labels", "masks", "--pv-masks", &masks,
        "--encoder", "tiny", "--image-size", "64x192", "--batch", "1", "--target-batch", "1",
        // The streams from the start (the release's random epoch would be boston's 20 samples),
        // so Loss_tr is on; a stream's first frame adds 0 to it, as in the release.
        "--iterations", "6", "--random-epochs", "0", "--workers", "2", "--quiet", "--json",
    ];
    let summary: Value = serde_json::from_slice(&nrseg_train_ok(&args).stdout).unwrap();
    assert_eq!(summary["end_iteration"], 6);
    let run_json: Value = serde_json::from_str(&std::fs::read_to_string(run.join("run.json")).unwrap()).unwrap();
    let s = &run_json["settings"];
    for (key, value) in [
        ("raster", "release"),
        ("eval_view", "released"),
        ("teacher_view", "squashed"),
        ("camera_pose", "calibration"),
        ("pv_dice", "released"),
        ("temporal_loss", "released"),
        ("stream_align", "released"),
    ] {
        assert_eq!(s[key], value, "{key}");
    }
    assert_eq!((s["model"]["pv_decoder"].as_str(), s["model"]["gru_init"].as_str()), (Some("erfnet"), Some("kaiming")));
    assert_eq!(
        (s["depth_loss"].as_f64(), s["feature_consistency"].as_f64(), s["stream_split"].as_u64()),
        (Some(0.1), Some(0.1), Some(2))
    );

    let log = read_jsonl(&run.join("train.jsonl"));
    assert_eq!(log.len(), 6);
    // The release's total: loss_f + 0.5 loss_e + loss_d + loss_p + loss_p_un + loss_bev
    // (w1 (pl + e_t) + 0.1 w1 feature consistency) + 0.1 (trans_loss + trans_loss_un).
    let always =
        ["dice", "evidential_ml", "evidential_kl", "depth", "pv", "pv_target", "pl", "e_t", "feature_consistency"];
    for (it, l) in log.iter().enumerate() {
        for name in always {
            let v = l[name].as_f64().unwrap_or_else(|| panic!("iteration {it}: `{name}` is {}", l[name]));
            assert!(v.is_finite() && v >= 0.0, "iteration {it}: {name} = {v}");
        }
        let w = &l["weights"];
        let beta = l["beta"].as_f64().unwrap();
        assert_eq!(w["evidential"].as_f64(), Some(0.5), "iteration {it}");
        assert_eq!(w["depth"].as_f64(), Some(0.1));
        assert_eq!((w["pv"].as_f64(), w["pv_target"].as_f64()), (Some(0.5), Some(0.5)));
        assert_eq!((w["pl"].as_f64(), w["e_t"].as_f64()), (Some(beta), Some(beta)), "w1 (pl + w_edl e_t), w_edl = 1");
        assert!((w["feature_consistency"].as_f64().unwrap() - 0.1 * beta).abs() < 1e-15);
        // The logged terms make the back-propagated loss.
        let term = |n: &str| l[n].as_f64().unwrap_or(0.0);
        let total: f64 =
            ["dice", "depth", "pv", "pv_target", "pl", "e_t", "feature_consistency", "temporal", "temporal_target"]
                .iter()
                .map(|n| w[*n].as_f64().unwrap_or(0.0) * term(n))
                .sum::<f64>()
                + 0.5 * (term("evidential_ml") + l["kl_weight"].as_f64().unwrap() * term("evidential_kl"));
        let loss = l["loss"].as_f64().unwrap();
        assert!((total - loss).abs() < 1e-4 * loss.abs().max(1.0), "iteration {it}: {total} vs {loss}");
    }
    // Loss_tr once the streams run, both domains, with the release's 0.1.
    let streamed: Vec<&Value> = log.iter().filter(|l| !l["temporal"].is_null()).collect();
    assert!(!streamed.is_empty(), "no iteration with Loss_tr");
    for l in &streamed {
        assert!(l["temporal"].as_f64().unwrap().is_finite() && l["temporal_target"].as_f64().unwrap().is_finite());
        assert_eq!(l["weights"]["temporal"].as_f64(), Some(0.1));
    }

    // Evaluation in the release's view, on the release's labels.
    let eval = dir.path().join("eval.json");
    nrseg_train_ok(&["eval", "--checkpoint", &out, "--workers", "2", "--json", &eval.display().to_string()]);
    let report: Value = serde_json::from_str(&std::fs::read_to_string(&eval).unwrap()).unwrap();
    assert_eq!((report["eval_view"].as_str(), report["raster"].as_str()), (Some("released"), Some("release")));
    assert_eq!(report["split"], "singapore_val");

    // A released run without segmenter maps is refused before any work, naming the flag.
    let refused = nrseg_train(&[
        "train",
        "--version",
        nrseg_fixtures::VERSION,
        "--dataroot",
        &world,
        "--out",
        &dir.path().join("refused").display().to_string(),
        "--recipe",
        "released",
        "--task",
        "uda",
        "--source",
        "boston",
        "--target",
        "singapore",
        "--pv",
        "--encoder",
        "tiny",
        "--iterations",
        "1",
    ]);
    assert_eq!(refused.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(stderr.contains("--pv-labels san") && stderr.contains("--pv-masks"), "{stderr}");
}
