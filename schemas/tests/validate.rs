//! The shared validation pass of manifest readers (`nrseg_schemas::validate`): values no scorer
//! writes are refused naming the column and the first bad row, or dropped and counted; a
//! foreign type, a null where the schema has none and an unknown schema version are refused;
//! and, as properties over random tables, a strict read succeeds exactly when every row is
//! valid and a lenient read returns exactly the valid rows.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use arrow_array::{ArrayRef, Int32Array, RecordBatch, StringArray};
use arrow_schema::{Field, Schema};
use nrseg_schemas::manifest::{self, CameraScore, Drift, InvalidRows, ManifestError, ManifestRow, ReadOptions};
use proptest::prelude::*;

fn row(i: usize, r: Option<f64>) -> ManifestRow {
    ManifestRow {
        world: "perldiff".into(),
        sample_token: format!("{i:032x}"),
        cameras: vec![CameraScore { iou: r.filter(|r| (0.0..=1.0).contains(r)), ..CameraScore::default() }; 6],
        r,
        cameras_scored: 6,
        status: "ok".into(),
        ..ManifestRow::default()
    }
}

fn meta() -> BTreeMap<String, String> {
    BTreeMap::from([("pgcm.schema_version".to_owned(), "1".to_owned())])
}

fn write(path: &Path, rows: &[ManifestRow]) {
    manifest::write(path, rows, &meta()).unwrap();
}

/// The manifest's batch of `rows` with column `name` replaced by `column` (every field made
/// nullable, so a null may stand where the scorer never writes one), written with `metadata`.
fn write_with_column(
    path: &Path,
    rows: &[ManifestRow],
    name: &str,
    column: &ArrayRef,
    metadata: &BTreeMap<String, String>,
) {
    let batch = manifest::to_batch(rows);
    let mut fields = Vec::new();
    let mut columns = Vec::new();
    for (f, c) in batch.schema().fields().iter().zip(batch.columns()) {
        if f.name() == name {
            fields.push(Field::new(name, column.data_type().clone(), true));
            columns.push(Arc::clone(column));
        } else {
            fields.push(f.as_ref().clone().with_nullable(true));
            columns.push(Arc::clone(c));
        }
    }
    let batch = RecordBatch::try_new(Arc::new(Schema::new(fields)), columns).unwrap();
    let mut w =
        parquet::arrow::ArrowWriter::try_new(std::fs::File::create(path).unwrap(), batch.schema(), None).unwrap();
    w.write(&batch).unwrap();
    for (k, v) in metadata {
        w.append_key_value_metadata(parquet::file::metadata::KeyValue::new(k.clone(), v.clone()));
    }
    w.close().unwrap();
}

fn invalid(e: &ManifestError) -> (usize, &str, &str, usize) {
    match e {
        ManifestError::Invalid(v) => (v.row, v.column.as_str(), v.value.as_str(), v.count),
        other => panic!("not an invalid-row error: {other}"),
    }
}

/// A change to a row.
type Edit = Box<dyn Fn(&mut ManifestRow)>;

#[test]
fn out_of_range_and_non_finite_values_are_refused_naming_the_column_and_the_first_bad_row() {
    let dir = tempfile::tempdir().unwrap();
    let cases: [(&str, Edit, &str); 7] = [
        ("r", Box::new(|r| r.r = Some(1.5)), "1.5"),
        ("r", Box::new(|r| r.r = Some(-0.3)), "-0.3"),
        ("r", Box::new(|r| r.r = Some(f64::INFINITY)), "inf"),
        ("r", Box::new(|r| r.r = Some(f64::NAN)), "NaN"),
        ("cam_back_iou", Box::new(|r| r.cameras[3].iou = Some(7.0)), "7"),
        ("r_aligned", Box::new(|r| r.drift = Some(Drift { r_aligned: Some(5.0), ..Drift::default() })), "5"),
        ("status", Box::new(|r| r.status = "maybe".into()), "\"maybe\""),
    ];
    for (k, (column, edit, value)) in cases.iter().enumerate() {
        let mut rows: Vec<ManifestRow> = (0..5).map(|i| row(i, Some(0.5))).collect();
        edit(&mut rows[2]);
        edit(&mut rows[4]);
        let path = dir.path().join(format!("{k}.parquet"));
        write(&path, &rows);
        let e = manifest::read(&path).unwrap_err();
        assert_eq!(invalid(&e), (2, *column, *value, 2), "{e}");
        let text = e.to_string();
        assert!(text.contains(&format!("{:032x}", 2)) && text.contains("--allow-invalid"), "{text}");

        let lenient = manifest::read_with(&path, InvalidRows::Drop).unwrap();
        assert_eq!(lenient.dropped_invalid, 2);
        let kept: Vec<&str> = lenient.rows.iter().map(|r| r.sample_token.as_str()).collect();
        assert_eq!(kept, [format!("{:032x}", 0), format!("{:032x}", 1), format!("{:032x}", 3)]);
    }
}

#[test]
fn a_null_world_an_int32_status_and_an_unknown_schema_version_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let rows: Vec<ManifestRow> = (0..3).map(|i| row(i, Some(0.5))).collect();

    let nulls = dir.path().join("null_world.parquet");
    let world: ArrayRef = Arc::new(StringArray::from(vec![Some("perldiff"), None, Some("perldiff")]));
    write_with_column(&nulls, &rows, "world", &world, &meta());
    let e = manifest::read(&nulls).unwrap_err();
    assert_eq!(invalid(&e), (1, "world", "null", 1), "{e}");

    let empty = dir.path().join("empty_world.parquet");
    let mut unnamed = rows.clone();
    unnamed[0].world = String::new();
    write(&empty, &unnamed);
    assert_eq!(invalid(&manifest::read(&empty).unwrap_err()).1, "world");

    let int_status = dir.path().join("int_status.parquet");
    let status: ArrayRef = Arc::new(Int32Array::from(vec![0, 0, 1]));
    write_with_column(&int_status, &rows, "status", &status, &meta());
    let e = manifest::read(&int_status).unwrap_err();
    assert!(matches!(e, ManifestError::Schema { .. }), "{e}");
    assert!(e.to_string().contains("`status` is Int32"), "{e}");
    // --allow-invalid drops rows; it does not make a foreign column a manifest.
    assert!(manifest::read_with(&int_status, InvalidRows::Drop).is_err());

    let negative = dir.path().join("negative_count.parquet");
    let union: ArrayRef = Arc::new(arrow_array::Int64Array::from(vec![5, -3, 7]));
    write_with_column(&negative, &rows, "cam_front_union", &union, &meta());
    let e = manifest::read(&negative).unwrap_err().to_string();
    assert!(e.contains("cam_front_union") && e.contains("row 1") && e.contains("-3"), "{e}");

    let future = dir.path().join("v99.parquet");
    manifest::write(&future, &rows, &BTreeMap::from([("pgcm.schema_version".to_owned(), "99".to_owned())])).unwrap();
    let e = manifest::read(&future).unwrap_err();
    assert!(matches!(e, ManifestError::Version { .. }) && e.to_string().contains("`99`"), "{e}");
}

#[test]
fn a_shard_name_beyond_the_bound_is_no_shard_and_the_missing_list_stays_short() {
    assert_eq!(manifest::parse_shard_file_name("shard-0001-of-99999999999.parquet"), None);
    assert_eq!(manifest::parse_shard_file_name("shard-0001-of-10000.parquet"), Some((1, 10_000)));
    // A directory of 2 of 10000 shards reads at once, its warning naming ten missing ones.
    let dir = tempfile::tempdir().unwrap();
    for k in [0, 5000] {
        write(&dir.path().join(manifest::shard_file_name(k, 10_000)), &[row(k, Some(0.5))]);
    }
    let start = std::time::Instant::now();
    let m = manifest::read_all(&[dir.path().to_path_buf()]).unwrap();
    assert_eq!(m.rows.len(), 2);
    assert!(start.elapsed() < std::time::Duration::from_secs(10));
}

/// An R as a writer might store it: valid, out of range, non-finite, or null.
fn any_r() -> impl Strategy<Value = Option<f64>> {
    prop_oneof![
        4 => (0.0..=1.0f64).prop_map(Some),
        1 => (1.0001..100.0f64).prop_map(Some),
        1 => (-100.0..-0.0001f64).prop_map(Some),
        1 => Just(Some(f64::NAN)),
        1 => Just(Some(f64::INFINITY)),
        1 => Just(None),
    ]
}

fn valid_r(r: Option<f64>) -> bool {
    r.is_none_or(|r| r.is_finite() && (0.0..=1.0).contains(&r))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    /// A strict read succeeds exactly when every row is valid; a lenient one returns exactly
    /// the valid rows, in order, and counts the rest.
    #[test]
    fn reads_keep_exactly_the_valid_rows(rs in proptest::collection::vec((any_r(), any::<bool>()), 1..40)) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.parquet");
        let rows: Vec<ManifestRow> = rs
            .iter()
            .enumerate()
            .map(|(i, &(r, named))| ManifestRow { world: if named { "perldiff".into() } else { String::new() }, ..row(i, r) })
            .collect();
        write(&path, &rows);
        let ok = |r: &ManifestRow| valid_r(r.r) && !r.world.is_empty();
        let expected: Vec<&ManifestRow> = rows.iter().filter(|r| ok(r)).collect();
        let strict = manifest::read(&path);
        prop_assert_eq!(strict.is_ok(), expected.len() == rows.len());
        if let Err(e) = &strict {
            let first = rows.iter().position(|r| !ok(r)).unwrap();
            prop_assert_eq!(invalid(e).0, first);
        }
        let options = ReadOptions { invalid: InvalidRows::Drop, ..ReadOptions::default() };
        let lenient = manifest::read_many(&[path], &options).unwrap();
        prop_assert_eq!(lenient.dropped_invalid, rows.len() - expected.len());
        let got: Vec<&str> = lenient.rows.iter().map(|r| r.sample_token.as_str()).collect();
        let want: Vec<&str> = expected.iter().map(|r| r.sample_token.as_str()).collect();
        prop_assert_eq!(got, want);
        for r in &lenient.rows {
            prop_assert!(r.r.is_none_or(|v| v.is_finite() && (0.0..=1.0).contains(&v)));
        }
    }
}

// Second probe, F6: the columns added after the first rules, and the rules between columns.
#[test]
fn later_columns_and_cross_column_rules_are_validated() {
    let dir = tempfile::tempdir().unwrap();
    let drift = |f: fn(&mut Drift)| -> Edit {
        Box::new(move |r: &mut ManifestRow| {
            let mut d = Drift { r_aligned: Some(0.5), ..Drift::default() };
            f(&mut d);
            r.drift = Some(d);
        })
    };
    let long_path = "x".repeat(5000);
    let long_shown = format!("{long_path:?}");
    let long_world = "w".repeat(5000);
    let long_world_shown = format!("{long_world:?}");
    let cases: Vec<(&str, Edit, &str)> = vec![
        ("r_aligned_cv", drift(|d| d.r_aligned_cv = Some(1.5)), "1.5"),
        ("r_aligned_cv", drift(|d| d.r_aligned_cv = Some(f64::NAN)), "NaN"),
        ("r_real", Box::new(|r| r.r_real = Some(1.5)), "1.5"),
        ("r_rel", Box::new(|r| r.r_rel = Some(-1.0)), "-1"),
        ("r_rel", Box::new(|r| r.r_rel = Some(f64::INFINITY)), "inf"),
        ("cam_front_iou_real", Box::new(|r| r.cameras[0].iou_real = Some(2.0)), "2"),
        ("drift_sigma_along_m", drift(|d| d.sigma_along_m = Some(-1.0)), "-1"),
        ("drift_sigma_across_m", drift(|d| d.sigma_across_m = Some(f64::NAN)), "NaN"),
        ("drift_sigma_yaw_deg", drift(|d| d.sigma_yaw_deg = Some(f64::INFINITY)), "inf"),
        ("drift_axis_deg", drift(|d| d.axis_deg = Some(90.0)), "90"),
        (
            "cam_front_intersection",
            Box::new(|r| {
                r.cameras[0].intersection = 100;
                r.cameras[0].union = 10;
            }),
            "100",
        ),
        // Third probe, F: counts beyond what a camera scored at 1600x900 holds, and a
        // timestamp before 1970.
        ("cam_front_intersection", Box::new(|r| r.cameras[0].intersection = 1_000_000_000_000), "1000000000000"),
        ("cam_back_reference_pixels", Box::new(|r| r.cameras[3].reference_pixels = 2_000_000), "2000000"),
        ("cam_front_segmented_pixels", Box::new(|r| r.cameras[0].segmented_pixels = u64::MAX), "18446744073709552000"),
        ("cam_front_objects_missing", Box::new(|r| r.cameras[0].objects_missing = Some(4_000_000_000)), "4000000000"),
        ("cam_front_objects_extra", Box::new(|r| r.cameras[0].objects_extra = Some(1_440_001)), "1440001"),
        ("timestamp", Box::new(|r| r.timestamp = -1), "-1"),
        // Fourth probe: frame-level object counts beyond six cameras' pixels, drift beyond any
        // search range, names that are no directory name, a path no file system opens.
        ("objects_missing", Box::new(|r| r.objects_missing = Some(4_000_000_000)), "4000000000"),
        ("objects_extra", Box::new(|r| r.objects_extra = Some(8_640_001)), "8640001"),
        ("drift_x_m", drift(|d| d.x_m = 500.0), "500"),
        ("drift_y_m", drift(|d| d.y_m = -150.0), "-150"),
        ("drift_along_m", drift(|d| d.along_m = Some(1e9)), "1000000000"),
        ("world", Box::new(|r| r.world = "../../etc".into()), "\"../../etc\""),
        ("variant", Box::new(|r| r.variant = "night\nrain".into()), "\"night\\nrain\""),
        ("world", Box::new(move |r| r.world.clone_from(&long_world)), &long_world_shown),
        ("cam_back_image", Box::new(move |r| r.cameras[3].image.clone_from(&long_path)), &long_shown),
        (
            "r",
            Box::new(|r| {
                r.status = "error".into();
                r.error = Some("CAM_BACK: broken".into());
            }),
            "0.5",
        ),
    ];
    for (k, (column, edit, value)) in cases.iter().enumerate() {
        let mut rows: Vec<ManifestRow> = (0..5).map(|i| row(i, Some(0.5))).collect();
        edit(&mut rows[2]);
        let path = dir.path().join(format!("{k}.parquet"));
        write(&path, &rows);
        let e = manifest::read(&path).unwrap_err();
        assert_eq!(invalid(&e), (2, *column, *value, 1), "{column}: {e}");
        assert_eq!(manifest::read_with(&path, InvalidRows::Drop).unwrap().rows.len(), 4);
    }
    // What the scorer writes passes: an error row without R, drift values in range.
    let mut rows: Vec<ManifestRow> = (0..3).map(|i| row(i, Some(0.5))).collect();
    rows[1].r = None;
    rows[1].status = "error".into();
    rows[2].drift = Some(Drift {
        r_aligned: Some(0.6),
        axis_deg: Some(-45.0),
        sigma_along_m: Some(3.0),
        r_aligned_cv: Some(0.55),
        ..Drift::default()
    });
    rows[2].r_rel = Some(1.2);
    rows[0].variant = "night".into();
    rows[0].cameras[0].image = "worlds/perldiff-night/samples/CAM_FRONT/a b+0800.png".into();
    rows[0].objects_missing = Some(6 * 1_440_000);
    let ok = dir.path().join("ok.parquet");
    write(&ok, &rows);
    assert_eq!(manifest::read(&ok).unwrap().rows.len(), 3);
}
