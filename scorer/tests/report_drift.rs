//! The drift section of `pgcm-score report`: histograms counted from known drift estimates, the
//! largest-drift gallery in order of translation, and no drift section for manifests scored
//! without `--drift`.

mod report_common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nrseg_schemas::manifest::{self, CameraScore, Drift, ManifestRow};
use pgcm::drift::DriftSettings;
use report_common::{report_ok, score};
use serde_json::Value;

fn drift(x_m: f64, y_m: f64, yaw_deg: f64, r_aligned: Option<f64>) -> Drift {
    Drift { x_m, y_m, yaw_deg, r_aligned, confidence: 0.25, ..Drift::default() }
}

fn row(world: &str, token: usize, r: Option<f64>, drift: Option<Drift>) -> ManifestRow {
    ManifestRow {
        world: world.into(),
        sample_token: format!("{token:032x}"),
        scene_name: "scene-0001".into(),
        timestamp: token as i64 * 500_000,
        cameras: vec![CameraScore::default(); 6],
        r,
        status: if r.is_some() { "ok" } else { "error" }.into(),
        drift,
        ..ManifestRow::default()
    }
}

/// `pgcm.score_settings` as a `--drift --drift-range M,D` run records it (the report reads only
/// the drift part when it draws nothing).
fn drift_metadata(range_m: f64, range_deg: f64) -> BTreeMap<String, String> {
    let settings = DriftSettings { range_m, range_deg, ..DriftSettings::default() };
    [("pgcm.score_settings".to_owned(), serde_json::json!({ "drift": settings }).to_string())].into()
}

fn section<'a>(report: &'a Value, world: &str) -> &'a Value {
    report["worlds"].as_array().unwrap().iter().find(|w| w["stats"]["world"] == world).unwrap()
}

fn counts(h: &Value) -> Vec<u64> {
    h["counts"].as_array().unwrap().iter().map(|c| c.as_u64().unwrap()).collect()
}

/// `n` bins with `hits` counted in them.
fn bins(n: usize, hits: &[usize]) -> Vec<u64> {
    let mut c = vec![0; n];
    for &k in hits {
        c[k] += 1;
    }
    c
}

fn close(v: &Value, expected: f64) -> bool {
    v.as_f64().is_some_and(|v| (v - expected).abs() < 1e-9)
}

#[test]
fn drift_histograms_count_the_estimates_and_worlds_without_them_show_none() {
    let dir = tempfile::tempdir().unwrap();
    // Searched ±2 m, ±3°: translation bins of 2√2 / 12 = 0.2357 m, yaw bins of 0.25°.
    let rows = vec![
        row("alpha", 1, Some(0.8), Some(drift(0.0, 0.0, 0.0, Some(0.8)))), // 0 m (bin 0), 0° (bin 0)
        row("alpha", 2, Some(0.4), Some(drift(0.5, 0.0, -1.0, Some(0.7)))), // 0.5 m (2.12: bin 2), 1° (bin 4, left edge)
        row("alpha", 3, Some(0.3), Some(drift(-0.6, 0.8, 2.6, Some(0.9)))), // 1 m (4.24: bin 4), 2.6° (10.4: bin 10)
        row("alpha", 4, Some(0.2), Some(drift(2.0, -2.0, 3.0, None))), // 2√2 (top edge: bin 11), 3° (top edge: bin 11)
        row("alpha", 5, Some(0.6), None),                              // no estimate: not counted
        row("alpha", 6, None, None),                                   // failed
        row("beta", 1, Some(0.5), None),
        row("beta", 2, Some(0.7), None),
    ];
    let with = dir.path().join("with.parquet");
    manifest::write(&with, &rows, &drift_metadata(2.0, 3.0)).unwrap();
    let out = dir.path().join("report");
    let report = report_ok(std::slice::from_ref(&with), &out, &["--worst", "0", "--random", "0"]);

    let d = &section(&report, "alpha")["drift"];
    assert_eq!(d["frames"], 4, "four rows hold an estimate");
    assert_eq!(d["compared"], 3, "three of them have both R and r_aligned");
    assert!(close(&d["mean_r"], (0.8 + 0.4 + 0.3) / 3.0), "{}", d["mean_r"]);
    assert!(close(&d["mean_r_aligned"], (0.8 + 0.7 + 0.9) / 3.0), "{}", d["mean_r_aligned"]);
    assert!(close(&d["searched"]["metres"], 2.0) && close(&d["searched"]["degrees"], 3.0));
    let (t, y) = (&d["translation"], &d["yaw"]);
    assert_eq!((&t["range_from"], &y["range_from"]), (&Value::from("settings"), &Value::from("settings")));
    assert!(close(&t["range"][1], 2.0 * std::f64::consts::SQRT_2) && close(&y["range"][1], 3.0));
    assert_eq!(counts(t), bins(12, &[0, 2, 4, 11]));
    assert_eq!(counts(y), bins(12, &[0, 4, 10, 11]));
    assert!(d["gallery"].as_array().unwrap().is_empty(), "--worst 0: no gallery frames");
    assert!(section(&report, "beta")["drift"].is_null(), "beta has no estimate");

    let index = std::fs::read_to_string(out.join("index.html")).unwrap();
    assert_eq!(index.matches("-drift-estimate\"").count(), 1, "one drift section, alpha's");
    assert!(index.contains("id=\"w-alpha-drift-estimate\"") && !index.contains("id=\"w-beta-drift"));
    assert!(index.contains("frames with a drift estimate"), "the overview has the drift rows");
    for (plot, file) in [("translation", "plots/alpha_drift_translation.svg"), ("yaw", "plots/alpha_drift_yaw.svg")] {
        assert_eq!(d["plots"][plot], file);
        let svg = std::fs::read_to_string(out.join(file)).unwrap();
        assert_eq!(svg.matches("<rect").count() - 1, 12, "{file}: a background and one bar per bin");
    }
    assert!(!out.join("plots/beta_drift_translation.svg").exists() && !out.join("plots/beta_drift_yaw.svg").exists());

    // Without a recorded range the bins span what was seen; a manifest without any estimate has
    // no drift section at all.
    let unrecorded = dir.path().join("unrecorded.parquet");
    manifest::write(&unrecorded, &rows[..6], &BTreeMap::new()).unwrap();
    let plain = dir.path().join("plain.parquet");
    manifest::write(&plain, &rows[6..], &BTreeMap::new()).unwrap();
    let out = dir.path().join("report2");
    let report = report_ok(&[unrecorded, plain], &out, &["--worst", "0", "--random", "0"]);
    let t = &section(&report, "alpha")["drift"]["translation"];
    assert_eq!(t["range_from"], "observed");
    assert!(close(&t["range"][1], 2.0 * std::f64::consts::SQRT_2), "the largest translation seen");
    let out = dir.path().join("report3");
    let report = report_ok(&[dir.path().join("plain.parquet")], &out, &["--worst", "0", "--random", "0"]);
    assert!(section(&report, "beta")["drift"].is_null());
    let index = std::fs::read_to_string(out.join("index.html")).unwrap();
    for text in ["Drift estimate", "drift estimate", "Largest drift", "_drift_"] {
        assert!(!index.contains(text), "no drift section, rows or plots without estimates: {text}");
    }
    let plots: Vec<String> =
        std::fs::read_dir(out.join("plots")).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    assert_eq!(plots.len(), 3, "only the R plots: {plots:?}");
}

/// The fixture's PerLDiff, scored with the fixture segmenter, with known drift written into its
/// rows: the gallery machinery draws real frames.
fn scored_with_drift(dir: &Path) -> (PathBuf, Vec<ManifestRow>) {
    let scored = score("perldiff", dir);
    let mut m = manifest::read(&scored).unwrap();
    let mut settings: Value = serde_json::from_str(&m.metadata["pgcm.score_settings"]).unwrap();
    settings["drift"] = serde_json::to_value(DriftSettings::default()).unwrap();
    m.metadata.insert("pgcm.score_settings".into(), settings.to_string());
    // Translations growing by 0.25 m every two rows, so each pair ties (same magnitude, |yaw|
    // deciding: 1 degree before 0.5); failed rows keep no estimate.
    for (i, r) in m.rows.iter_mut().enumerate() {
        r.drift = (r.status == "ok").then(|| {
            let t = 0.25 * (i / 2) as f64;
            let yaw = if i % 2 == 0 { 0.5 } else { -1.0 };
            let (x_m, y_m) = if i % 2 == 0 { (t, 0.0) } else { (0.0, -t) };
            Drift {
                x_m,
                y_m,
                yaw_deg: yaw,
                r_aligned: r.r.map(|v| (v + 0.1).min(1.0)),
                confidence: 0.5,
                ..Drift::default()
            }
        });
        for c in &mut r.cameras {
            c.iou_aligned = c.iou.map(|v| (v + 0.1).min(1.0));
        }
    }
    let out = dir.join("perldiff-drift.parquet");
    manifest::write(&out, &m.rows, &m.metadata).unwrap();
    (out, m.rows)
}

#[test]
fn the_largest_drift_gallery_is_ordered_by_translation_and_drawn() {
    let dir = tempfile::tempdir().unwrap();
    let (path, rows) = scored_with_drift(dir.path());
    let out = dir.path().join("report");
    let report = report_ok(std::slice::from_ref(&path), &out, &["--worst", "5", "--random", "0"]);
    let w = section(&report, "perldiff");
    let gallery = w["drift"]["gallery"].as_array().unwrap();
    assert_eq!(gallery.len(), 5, "as many frames as the lowest-R gallery");

    // Reference order: translation descending, ties by |yaw| descending, then token.
    let mut expected: Vec<&ManifestRow> = rows.iter().filter(|r| r.drift.is_some()).collect();
    let key = |r: &ManifestRow| {
        let d = r.drift.unwrap();
        (d.x_m.hypot(d.y_m), d.yaw_deg.abs())
    };
    expected.sort_by(|a, b| {
        let (ka, kb) = (key(a), key(b));
        kb.0.total_cmp(&ka.0).then(kb.1.total_cmp(&ka.1)).then(a.sample_token.cmp(&b.sample_token))
    });
    let expected: Vec<&str> = expected.iter().take(5).map(|r| r.sample_token.as_str()).collect();
    let shown: Vec<&str> = gallery.iter().map(|e| e["row"]["sample_token"].as_str().unwrap()).collect();
    assert_eq!(shown, expected);
    let t: Vec<f64> = gallery
        .iter()
        .map(|e| e["row"]["drift"]["x_m"].as_f64().unwrap().hypot(e["row"]["drift"]["y_m"].as_f64().unwrap()))
        .collect();
    assert!(t.windows(2).all(|p| p[0] >= p[1]), "largest translation first: {t:?}");
    assert!(t.windows(2).any(|p| p[0] == p[1]), "the fixture has a tie, decided by |yaw|: {t:?}");

    let index = std::fs::read_to_string(out.join("index.html")).unwrap();
    let page = &index[index.find("id=\"w-perldiff-drift\"").expect("the drift gallery")..];
    let mut at = 0;
    for (e, token) in gallery.iter().zip(&shown) {
        let pos = page.find(&format!("data-sample=\"{token}\"")).unwrap_or_else(|| panic!("{token} not shown"));
        assert!(pos >= at, "{token} is out of order on the page");
        at = pos;
        let d = &e["row"]["drift"];
        let caption = format!(
            "dx {:+.2} m · dy {:+.2} m · dyaw {:+.2}°",
            d["x_m"].as_f64().unwrap(),
            d["y_m"].as_f64().unwrap(),
            d["yaw_deg"].as_f64().unwrap()
        );
        assert!(page[pos..].split("</article>").next().unwrap().contains(&caption), "{token}: caption {caption}");
        assert!(e["draw_error"].is_null(), "{token}: {}", e["draw_error"]);
        for cam in e["drawn"]["cameras"].as_array().unwrap() {
            assert!(cam["error"].is_null(), "{token}: {}", cam["error"]);
            assert!(out.join(cam["overlay"].as_str().unwrap()).is_file());
        }
        let detail = std::fs::read_to_string(out.join(e["page"].as_str().unwrap())).unwrap();
        assert!(
            detail.contains("Drift estimate: ") && detail.contains(&caption),
            "{token}: the detail page states the drift"
        );
        assert!(detail.contains("IoU aligned"));
    }
    // report.json holds the numbers the section shows.
    let d = &w["drift"];
    let estimated = rows.iter().filter(|r| r.drift.is_some()).count();
    assert_eq!(d["frames"].as_u64(), Some(estimated as u64));
    assert_eq!(counts(&d["translation"]).iter().sum::<u64>(), estimated as u64);
    assert_eq!(counts(&d["yaw"]).iter().sum::<u64>(), estimated as u64);
    assert_eq!(d["translation"]["range_from"], "settings");
}
