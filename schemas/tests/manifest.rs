//! The manifest round-trips and opens as-is in pyarrow, polars and DuckDB.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use nrseg_schemas::manifest::{self, CameraScore, Drift, ManifestRow};

fn row(i: usize, r: Option<f64>, status: &str) -> ManifestRow {
    ManifestRow {
        world: "perldiff".into(),
        variant: String::new(),
        sample_token: format!("{i:032x}"),
        scene_token: "ab".repeat(16),
        scene_name: "scene-9001".into(),
        location: "boston-seaport".into(),
        timestamp: 1_533_151_603_512_404 + i as i64,
        cameras: (0..6)
            .map(|c| CameraScore {
                sample_data_token: format!("{:032x}", 100 * i + c),
                image: format!("/w/samples/CAM_{c}/{i}.png"),
                iou: (c != 3).then_some(0.1 * c as f64),
                intersection: 10 * c as u64,
                union: 20 * c as u64,
                reference_pixels: 15 * c as u64,
                segmented_pixels: 12 * c as u64,
                iou_aligned: (c == 1).then_some(0.75),
                iou_objects: (c != 4).then_some(0.05 * c as f64),
                iou_walkway: (c == 0).then_some(0.625),
                iou_real: (c != 5).then_some(0.9 - 0.01 * c as f64),
                objects_missing: (c != 2).then_some(c as u32 % 2),
                objects_extra: (c != 2).then_some(u32::from(c == 4)),
            })
            .collect(),
        r,
        cameras_scored: 5,
        status: status.into(),
        error: (status == "error").then(|| "CAM_BACK: image missing".into()),
        drift: (i == 2).then_some(Drift {
            x_m: 1.25,
            y_m: -0.5,
            yaw_deg: 1.5,
            r_aligned: Some(0.95),
            confidence: 0.4,
            axis_deg: Some(12.5),
            along_m: Some(1.1),
            across_m: Some(-0.76),
            sigma_along_m: Some(3.0),
            sigma_across_m: Some(0.0625),
            sigma_yaw_deg: Some(0.25),
            r_aligned_cv: Some(0.875),
        }),
        r_objects: (status == "ok").then_some(0.125),
        r_walkway: (status == "ok").then_some(0.625),
        r_real: (status == "ok").then_some(0.8),
        r_rel: (status == "ok").then(|| r.unwrap() / 0.8),
        objects_missing: (status == "ok").then_some(2),
        objects_extra: (status == "ok").then_some(1),
    }
}

fn rows() -> Vec<ManifestRow> {
    vec![row(0, Some(0.25), "ok"), row(1, None, "error"), row(2, Some(0.9), "ok")]
}

fn write_sample(dir: &Path) -> PathBuf {
    let path = dir.join("scores.parquet");
    let meta = BTreeMap::from([("pgcm.tool_version".to_owned(), "0.1.0".to_owned())]);
    manifest::write(&path, &rows(), &meta).unwrap();
    path
}

#[test]
fn rows_and_metadata_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_sample(dir.path());
    let m = manifest::read(&path).unwrap();
    assert_eq!(m.rows, rows());
    assert_eq!(m.metadata.get("pgcm.tool_version").map(String::as_str), Some("0.1.0"));
    // No temporary files are left beside the output.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
}

/// Writes the sample rows without the columns `later` names (as a file of an earlier schema
/// revision would be) and reads them back.
fn read_without(later: impl Fn(&str) -> bool) -> Vec<ManifestRow> {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("old.parquet");
    let batch = manifest::to_batch(&rows());
    let old: Vec<usize> = (0..batch.num_columns()).filter(|&i| !later(batch.schema().field(i).name())).collect();
    assert!(old.len() < batch.num_columns(), "some columns are left out");
    let batch = batch.project(&old).unwrap();
    let mut w =
        parquet::arrow::ArrowWriter::try_new(std::fs::File::create(&path).unwrap(), batch.schema(), None).unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
    manifest::read(&path).unwrap().rows
}

#[test]
fn a_manifest_written_before_the_drift_columns_reads_with_no_drift() {
    let read = read_without(|name| name.ends_with("_iou_aligned") || name.starts_with("drift_") || name == "r_aligned");
    let mut expected = rows();
    for r in &mut expected {
        r.drift = None;
        for c in &mut r.cameras {
            c.iou_aligned = None;
        }
    }
    assert_eq!(read, expected);
}

#[test]
fn a_manifest_written_before_the_object_columns_reads_with_them_null() {
    let read = read_without(|name| {
        name.ends_with("_iou_objects") || name.ends_with("_iou_walkway") || name == "r_objects" || name == "r_walkway"
    });
    let mut expected = rows();
    for r in &mut expected {
        (r.r_objects, r.r_walkway) = (None, None);
        for c in &mut r.cameras {
            (c.iou_objects, c.iou_walkway) = (None, None);
        }
    }
    assert_eq!(read, expected);
}

#[test]
fn a_manifest_written_before_the_real_axis_and_object_count_columns_reads_with_them_null() {
    let later = [
        "drift_axis_deg",
        "drift_along_m",
        "drift_across_m",
        "drift_sigma_along_m",
        "drift_sigma_across_m",
        "drift_sigma_yaw_deg",
        "r_aligned_cv",
        "r_real",
        "r_rel",
        "objects_missing",
        "objects_extra",
    ];
    let read = read_without(|name| {
        later.contains(&name) || ["_iou_real", "_objects_missing", "_objects_extra"].iter().any(|s| name.ends_with(s))
    });
    let mut expected = rows();
    for r in &mut expected {
        (r.r_real, r.r_rel, r.objects_missing, r.objects_extra) = (None, None, None, None);
        if let Some(d) = &mut r.drift {
            let Drift { x_m, y_m, yaw_deg, r_aligned, confidence, .. } = *d;
            *d = Drift { x_m, y_m, yaw_deg, r_aligned, confidence, ..Drift::default() };
        }
        for c in &mut r.cameras {
            (c.iou_real, c.objects_missing, c.objects_extra) = (None, None, None);
        }
    }
    assert_eq!(read, expected);
}

#[test]
fn a_directory_of_shards_reads_as_one_table() {
    let dir = tempfile::tempdir().unwrap();
    let all = rows();
    manifest::write(&dir.path().join("shard-0001-of-0002.parquet"), &all[2..], &BTreeMap::new()).unwrap();
    manifest::write(&dir.path().join("shard-0000-of-0002.parquet"), &all[..2], &BTreeMap::new()).unwrap();
    assert_eq!(manifest::read_all(&[dir.path().to_path_buf()]).unwrap().rows, all);
}

#[test]
fn a_file_that_is_not_a_manifest_is_named_in_the_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("junk.parquet");
    std::fs::write(&path, b"not parquet").unwrap();
    let err = manifest::read(&path).unwrap_err().to_string();
    assert!(err.contains("junk.parquet"), "{err}");
}

fn python() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python")
}

#[test]
fn pyarrow_polars_and_duckdb_read_it_as_is() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_sample(dir.path());
    let script = r#"
import sys, pyarrow.parquet as pq, polars as pl, duckdb
p = sys.argv[1]
t = pq.read_table(p)
meta = pq.read_metadata(p).metadata
assert meta[b"pgcm.tool_version"] == b"0.1.0", meta
assert t.num_rows == 3 and t.column("r").to_pylist() == [0.25, None, 0.9]
df = pl.read_parquet(p)
assert df.filter(pl.col("status") == "ok").height == 2
assert df["cam_back_iou"].null_count() == 3
n, mean = duckdb.sql(f"SELECT count(*), avg(r) FROM '{p}' WHERE cam_front_right_iou > 0.05").fetchall()[0]
assert n == 3 and abs(mean - 0.575) < 1e-12, (n, mean)
print("ok")
"#;
    let out = Command::new(python()).arg("-c").arg(script).arg(&path).output().expect("run .venv python (just setup)");
    assert!(out.status.success(), "{}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
}

#[test]
fn manifests_resaved_by_pyarrow_and_pandas_with_their_codecs_read_back() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_sample(dir.path());
    // pyarrow's and pandas' defaults (snappy), and the other codecs Spark and users pick.
    let script = r#"
import sys, pyarrow.parquet as pq, pandas as pd
src, out = sys.argv[1], sys.argv[2]
t = pq.read_table(src)
pq.write_table(t, f"{out}/pyarrow_default.parquet")
for codec in ["gzip", "lz4", "brotli", "none"]:
    pq.write_table(t, f"{out}/pyarrow_{codec}.parquet", compression=codec)
pd.read_parquet(src).to_parquet(f"{out}/pandas_default.parquet")
"#;
    let resaved = dir.path().join("resaved");
    std::fs::create_dir(&resaved).unwrap();
    let out = Command::new(python()).arg("-c").arg(script).arg(&path).arg(&resaved).output().expect("run .venv python");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let mut names: Vec<PathBuf> = std::fs::read_dir(&resaved).unwrap().map(|e| e.unwrap().path()).collect();
    names.sort();
    assert_eq!(names.len(), 6);
    for p in names {
        let m = manifest::read(&p).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(m.rows, rows(), "{}", p.display());
    }
}

#[test]
fn repeated_frames_and_files_are_refused_or_kept_once_with_keep_first() {
    let dir = tempfile::tempdir().unwrap();
    let a = write_sample(dir.path());
    let e = manifest::read_all(&[a.clone(), a.clone()]).unwrap_err().to_string();
    assert!(e.contains("given twice") && e.contains("scores.parquet"), "{e}");
    let once = manifest::read_all_with(
        &[a.clone(), dir.path().join(".").join("scores.parquet")],
        manifest::Duplicates::KeepFirst,
    );
    assert_eq!(once.unwrap().rows, rows());
    // The same frame in two files (shards of two runs): refused naming both, or the first kept.
    let b = dir.path().join("other.parquet");
    let mut again = rows();
    again[0].r = Some(0.75);
    manifest::write(&b, &again[..1], &BTreeMap::new()).unwrap();
    let e = manifest::read_all(&[a.clone(), b.clone()]).unwrap_err().to_string();
    assert!(e.contains(&rows()[0].sample_token) && e.contains("scores.parquet") && e.contains("other.parquet"), "{e}");
    let kept = manifest::read_all_with(&[a, b], manifest::Duplicates::KeepFirst).unwrap().rows;
    assert_eq!(kept, rows(), "the first row of each frame is kept");
}

#[test]
fn an_output_path_that_is_not_a_regular_file_is_refused_before_and_at_writing() {
    let dir = tempfile::tempdir().unwrap();
    let meta = BTreeMap::new();
    for special in [Path::new("/dev/null"), dir.path()] {
        let e = manifest::check_output(special).unwrap_err().to_string();
        assert!(e.contains(&special.display().to_string()) && e.contains("is "), "{e}");
        assert!(manifest::write(special, &rows(), &meta).is_err());
    }
    assert!(Path::new("/dev/null").exists(), "the device is still there");
    let target = write_sample(dir.path());
    let link = dir.path().join("link.parquet");
    std::os::unix::fs::symlink(&target, &link).unwrap();
    assert!(manifest::check_output(&link).unwrap_err().to_string().contains("symbolic link"));
    assert!(std::fs::symlink_metadata(&link).unwrap().file_type().is_symlink(), "the link is left alone");
    let trailing = format!("{}/new/", dir.path().display());
    assert!(manifest::check_output(Path::new(&trailing)).is_err());
    manifest::check_output(&dir.path().join("sub/new.parquet")).unwrap();
    manifest::check_output(&target).unwrap();
}

#[test]
fn a_written_manifest_has_the_permissions_of_a_new_file() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let path = write_sample(dir.path());
    let plain = dir.path().join("plain");
    std::fs::File::create(&plain).unwrap();
    let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode(&path), mode(&plain), "0666 minus the umask, as for File::create");
}

#[test]
fn shard_file_names_round_trip() {
    for (k, n) in [(0, 1), (3, 8), (9999, 10000)] {
        assert_eq!(manifest::parse_shard_file_name(&manifest::shard_file_name(k, n)), Some((k, n)));
    }
    assert_eq!(manifest::parse_shard_file_name("shard-x-of-0002.parquet"), None);
}
