//! Broken datasets give errors that name what is missing, never panics.

use std::path::Path;

use nrseg_fixtures::{VERSION, shared_world};
use nrseg_schemas::Token;
use nrseg_schemas::nuscenes::index::NuScenesIndex;
use pgcm::reference::{Reference, ReferenceSettings};
use serde_json::Value;

/// A copy of the fixture's tables, maps and splits (no images) that a test may break.
fn copy_tables() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    nrseg_fixtures::copy_tables_into(dir.path()).unwrap();
    dir
}

fn edit_table(root: &Path, table: &str, f: impl FnOnce(&mut Vec<Value>)) {
    let path = root.join(VERSION).join(format!("{table}.json"));
    let mut v: Vec<Value> = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&path, serde_json::to_vec(&v).unwrap()).unwrap();
}

fn load_err(root: &Path) -> String {
    NuScenesIndex::load(root, VERSION).unwrap_err().to_string()
}

#[test]
fn a_missing_table_is_named() {
    let d = copy_tables();
    std::fs::remove_file(d.path().join(VERSION).join("calibrated_sensor.json")).unwrap();
    let e = load_err(d.path());
    assert!(e.contains("calibrated_sensor.json"), "{e}");
    assert!(load_err(&d.path().join("nowhere")).contains("nowhere"));
}

#[test]
fn a_dangling_reference_names_table_record_and_token() {
    let d = copy_tables();
    let bogus = "0123456789abcdef0123456789abcdef";
    let mut record = String::new();
    edit_table(d.path(), "sample_data", |v| {
        let sd = v.iter_mut().find(|r| r["is_key_frame"] == true).unwrap();
        record = sd["token"].as_str().unwrap().to_owned();
        sd["calibrated_sensor_token"] = bogus.into();
    });
    let e = load_err(d.path());
    assert!(
        e.contains("sample_data") && e.contains(&record) && e.contains(bogus) && e.contains("calibrated_sensor.json"),
        "{e}"
    );
}

#[test]
fn a_token_that_resolves_to_nothing_is_named() {
    let index = NuScenesIndex::load(shared_world(), VERSION).unwrap();
    let e = index.sample(Token(0xdead)).unwrap_err().to_string();
    assert!(e.contains("0000000000000000000000000000dead") && e.contains("sample.json"), "{e}");
}

#[test]
fn a_camera_without_intrinsics_is_named() {
    let d = copy_tables();
    let mut cal_token = String::new();
    let sensors: Vec<Value> =
        serde_json::from_slice(&std::fs::read(d.path().join(VERSION).join("sensor.json")).unwrap()).unwrap();
    let back = sensors.iter().find(|s| s["channel"] == "CAM_BACK").unwrap()["token"].clone();
    edit_table(d.path(), "calibrated_sensor", |v| {
        let c = v.iter_mut().find(|c| c["sensor_token"] == back).unwrap();
        cal_token = c["token"].as_str().unwrap().to_owned();
        c["camera_intrinsic"] = Value::Array(vec![]);
    });
    let r = Reference::open(d.path(), VERSION, ReferenceSettings::default()).unwrap();
    let sample = r.index.samples()[0].token;
    let e = r.frame(sample).unwrap_err().to_string();
    assert!(e.contains("CAM_BACK") && e.contains(&cal_token) && e.contains("camera_intrinsic"), "{e}");
}

#[test]
fn a_missing_map_names_the_location_and_file() {
    let d = copy_tables();
    std::fs::remove_file(d.path().join("maps/expansion/boston-seaport.json")).unwrap();
    let r = Reference::open(d.path(), VERSION, ReferenceSettings::default()).unwrap();
    let scene = r.index.scenes().iter().find(|s| r.index.location(s).unwrap() == "boston-seaport").unwrap();
    let sample = r.index.scene_samples(scene).next().unwrap().token;
    let frame = r.frame(sample).unwrap();
    let e = r.bev_labels(&frame).unwrap_err().to_string();
    assert!(e.contains("boston-seaport") && e.contains("maps/expansion/boston-seaport.json"), "{e}");
}
