//! `pgcm-score report` and `pgcm-score filter` on the fixture world: the gallery shows the
//! gross-error frames first, the noisier world's histogram sits lower, and the filtered manifest
//! drops exactly the frames below the threshold. Checks are relative (orderings), not absolute R
//! values, so they hold while the fixture segmenter improves.

mod report_common;

use std::collections::HashSet;
use std::path::PathBuf;
use std::sync::OnceLock;

use nrseg_fixtures::shared_world;
use nrseg_schemas::drift::{DriftFile, GrossError};
use nrseg_schemas::manifest::{self, ManifestRow};
use report_common::{pgcm, report, report_ok, score};
use serde_json::Value;

/// PerLDiff (the least noisy world model of the fixture) and BEVControl (more noise, larger
/// drift), scored once for all tests of this file.
fn manifests() -> &'static (PathBuf, PathBuf) {
    static SCORED: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    SCORED.get_or_init(|| {
        // One directory per process: nextest runs every test of this file in its own process.
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("report_fixture-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        (score("perldiff", &dir), score("bevcontrol", &dir))
    })
}

fn gross_frames(world: &str) -> HashSet<String> {
    let path = shared_world().join("worlds").join(world).join("drift.json");
    let drift: DriftFile = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
    drift.frames.iter().filter(|f| f.gross_error != GrossError::None).map(|f| f.sample_token.to_string()).collect()
}

fn section<'a>(report: &'a Value, world: &str) -> &'a Value {
    report["worlds"].as_array().unwrap().iter().find(|w| w["stats"]["world"] == world).unwrap()
}

fn tokens(entries: &Value) -> Vec<String> {
    entries.as_array().unwrap().iter().map(|e| e["row"]["sample_token"].as_str().unwrap().to_owned()).collect()
}

/// The mean of the histogram's bin centres weighted by their counts: where its mass sits.
fn histogram_centre(hist: &Value) -> f64 {
    let counts: Vec<f64> = hist.as_array().unwrap().iter().map(|c| c.as_f64().unwrap()).collect();
    let bin = 1.0 / counts.len() as f64;
    let total: f64 = counts.iter().sum();
    counts.iter().enumerate().map(|(i, c)| (i as f64 + 0.5) * bin * c).sum::<f64>() / total
}

#[test]
fn the_gallery_shows_gross_errors_first_and_the_noisier_world_sits_lower() {
    let (perldiff, bevcontrol) = manifests();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("report");
    let report = report_ok(&[perldiff.clone(), bevcontrol.clone()], &out, &["--worst", "8", "--random", "3"]);
    let index = std::fs::read_to_string(out.join("index.html")).unwrap();
    for world in ["perldiff", "bevcontrol"] {
        let w = section(&report, world);
        let worst = tokens(&w["worst"]);
        let rs: Vec<f64> = w["worst"].as_array().unwrap().iter().map(|e| e["row"]["r"].as_f64().unwrap()).collect();
        assert!(rs.windows(2).all(|p| p[0] <= p[1]), "{world}: lowest R first: {rs:?}");
        let rows = manifest::read(if world == "perldiff" { perldiff } else { bevcontrol }).unwrap().rows;
        let above = rows.iter().filter(|r| r.r.is_some_and(|r| r > rs[rs.len() - 1])).count();
        let with_r = rows.iter().filter(|r| r.r.is_some()).count();
        assert_eq!(above, with_r - worst.len(), "{world}: the gallery holds the lowest-R frames of the manifest");
        let gross = gross_frames(world);
        assert!(!gross.is_empty() && gross.len() <= worst.len(), "{world}: {} gross-error frames", gross.len());
        let first: HashSet<String> = worst[..gross.len()].iter().cloned().collect();
        let r_of = |t: &String| rows.iter().find(|r| r.sample_token == *t).and_then(|r| r.r);
        let gross_r: Vec<(Option<f64>, &String)> = gross.iter().map(|t| (r_of(t), t)).collect();
        assert_eq!(
            first, gross,
            "{world}: the gallery starts with the gross-error frames ({gross_r:?}); it lists frames by R (checked \
             above), so a failure here means they no longer score lowest: the fixture world or segmenter regressed"
        );
        assert_eq!(w["random"].as_array().unwrap().len(), 3);
        assert!(tokens(&w["random"]).iter().all(|t| !worst.contains(t)), "the sample is of the other frames");
        // The page shows them in the same order.
        let key = w["key"].as_str().unwrap();
        let gallery = &index[index.find(&format!("id=\"w-{key}-worst\"")).unwrap()..];
        let mut at = 0;
        for t in &worst {
            let pos = gallery.find(&format!("data-sample=\"{t}\"")).unwrap_or_else(|| panic!("{world}: {t} not shown"));
            assert!(pos >= at, "{world}: {t} is out of order on the page");
            at = pos;
        }
        // Every shown frame was drawn: six overlays and six real images, and a detail page.
        for e in w["worst"].as_array().unwrap().iter().chain(w["random"].as_array().unwrap()) {
            assert!(e["draw_error"].is_null(), "{world}: {}", e["draw_error"]);
            for cam in e["drawn"]["cameras"].as_array().unwrap() {
                assert!(cam["error"].is_null(), "{world}: {}", cam["error"]);
                assert!(
                    out.join(cam["overlay"].as_str().unwrap()).is_file()
                        && out.join(cam["real"].as_str().unwrap()).is_file()
                );
                assert_eq!(
                    cam["iou"].as_f64().map(|v| (v * 1e9).round()),
                    {
                        let i = nrseg_schemas::nuscenes::CAMERAS.iter().position(|c| *c == cam["channel"]).unwrap();
                        e["row"]["cameras"][i]["iou"].as_f64().map(|v| (v * 1e9).round())
                    },
                    "{world}: the redrawn masks are the scored ones"
                );
            }
            assert!(out.join(e["page"].as_str().unwrap()).is_file());
            assert!(out.join(e["drawn"]["bev"].as_str().unwrap()).is_file());
        }
    }
    let (p, b) = (section(&report, "perldiff"), section(&report, "bevcontrol"));
    let mean = |w: &Value| w["stats"]["mean_r"].as_f64().unwrap();
    assert!(mean(b) < mean(p), "BEVControl (noisier, larger drift) scores lower: {} vs {}", mean(b), mean(p));
    let (hp, hb) = (histogram_centre(&p["histogram"]), histogram_centre(&b["histogram"]));
    assert!(hb < hp, "the noisier world's histogram sits lower: {hb:.3} vs {hp:.3}");
    for w in [p, b] {
        let counted: u64 = w["histogram"].as_array().unwrap().iter().map(|c| c.as_u64().unwrap()).sum();
        assert_eq!(counted, w["stats"]["frames"].as_u64().unwrap() - w["stats"]["failed"].as_u64().unwrap());
    }
}

#[test]
fn filter_drops_exactly_the_frames_below_the_threshold() {
    let (perldiff, bevcontrol) = manifests();
    let dir = tempfile::tempdir().unwrap();
    let input = manifest::read_all(&[perldiff.clone(), bevcontrol.clone()]).unwrap();
    let mut rs: Vec<f64> = input.rows.iter().filter_map(|r| r.r).collect();
    rs.sort_by(f64::total_cmp);
    let min_r = rs[rs.len() / 2]; // the median: about half the frames go
    let out = dir.path().join("kept.parquet");
    let arg = min_r.to_string();
    let o = pgcm(&[
        "filter",
        perldiff.to_str().unwrap(),
        bevcontrol.to_str().unwrap(),
        "--min-r",
        &arg,
        "--out",
        out.to_str().unwrap(),
    ])
    .output()
    .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", String::from_utf8_lossy(&o.stderr));
    let kept = manifest::read(&out).unwrap();
    let expected: Vec<&ManifestRow> =
        input.rows.iter().filter(|r| r.status == "ok" && r.r.is_some_and(|v| v >= min_r)).collect();
    assert!(!expected.is_empty() && expected.len() < input.rows.len());
    assert_eq!(kept.rows.iter().collect::<Vec<_>>(), expected, "exactly the rows at or above the threshold, in order");
    let record: Value = serde_json::from_str(&kept.metadata["pgcm.filter"]).unwrap();
    assert_eq!(record["min_r"].as_f64(), Some(min_r));
    assert_eq!(record["kept"].as_u64(), Some(expected.len() as u64));
    assert_eq!(record["dropped"].as_u64(), Some((input.rows.len() - expected.len()) as u64));
    assert_eq!(record["sources"].as_array().unwrap().len(), 2);
    for key in ["pgcm.world", "pgcm.score_settings", "pgcm.model_sha256"] {
        assert_eq!(kept.metadata[key], input.metadata[key], "{key} is kept");
    }
}

#[test]
fn usage_errors_name_what_is_wrong() {
    let (perldiff, _) = manifests();
    let dir = tempfile::tempdir().unwrap();
    let busy = dir.path().join("busy");
    std::fs::create_dir_all(&busy).unwrap();
    std::fs::write(busy.join("notes.txt"), "mine").unwrap();
    let o = report(std::slice::from_ref(perldiff), &busy, &[]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("holds no .pgcm-report.json"));
    assert!(busy.join("notes.txt").is_file(), "a folder that is no report is never replaced");
    let o = report(&[dir.path().join("none.parquet")], &dir.path().join("r"), &[]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("none.parquet"));
    let o = pgcm(&[
        "filter",
        perldiff.to_str().unwrap(),
        "--min-r",
        "1.5",
        "--out",
        dir.path().join("k.parquet").to_str().unwrap(),
    ])
    .output()
    .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("1.5"));
    // A report replaces an older report in place: the files the older one wrote (its gallery
    // images, gone from the new one) are removed, a file someone added is not.
    let out = dir.path().join("again");
    report_ok(std::slice::from_ref(perldiff), &out, &["--worst", "1", "--random", "0"]);
    assert!(out.join("img").is_dir());
    std::fs::write(out.join("notes.txt"), "mine").unwrap();
    report_ok(std::slice::from_ref(perldiff), &out, &["--worst", "0", "--random", "0"]);
    assert!(!out.join("img").exists(), "the older report's files are removed");
    assert_eq!(std::fs::read_to_string(out.join("notes.txt")).unwrap(), "mine", "and only those");
}
