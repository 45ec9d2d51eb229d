//! Property-based fuzzing of the loaders a user's files go through: the map expansion (parsed
//! and resolved into the scorer's geometry) and the nuScenes tables (indexed). Arbitrary finite
//! and non-finite numbers, missing and duplicated tokens: they return errors, never panic, and
//! geometry that would hurt (a node off the canvas, an ambiguous token) is always an error.

use std::path::Path;

use nrseg_schemas::map_expansion::{Line, MapExpansion, Node, Polygon};
use nrseg_schemas::nuscenes::CAMERAS;
use nrseg_schemas::nuscenes::index::NuScenesIndex;
use pgcm::bev::map::MapGeometry;
use proptest::prelude::*;
use serde_json::{Value, json};

const CASES: u32 = 64;

/// Mostly plausible map coordinates, sometimes anything an f64 can be.
fn coordinate() -> impl Strategy<Value = f64> {
    prop_oneof![
        6 => 0.0..1500.0f64,
        1 => prop::num::f64::ANY,
        1 => prop::sample::select(vec![1e30, -1e10, 1e10, f64::NAN, f64::INFINITY, -0.0, 2000.0]),
    ]
}

/// A map of up to 10 nodes, 5 lines, 5 polygons and the layers pointing at them. Indices beyond
/// what exists make dangling tokens; repeated indices make duplicated tokens.
fn map_expansion() -> impl Strategy<Value = MapExpansion> {
    let nodes = prop::collection::vec((0..10usize, coordinate(), coordinate()), 0..10);
    let rings = prop::collection::vec((0..6usize, prop::collection::vec(0..12usize, 0..6)), 0..5);
    let lines = prop::collection::vec((0..6usize, prop::collection::vec(0..12usize, 0..4)), 0..5);
    let layers = (prop::collection::vec(0..7usize, 0..5), prop::collection::vec(0..7usize, 0..4));
    let canvas = prop_oneof![4 => Just([1600.0, 1600.0]), 1 => [coordinate(), coordinate()]];
    (nodes, rings, lines, layers, canvas).prop_map(|(nodes, rings, lines, (segments, dividers), canvas)| {
        let mut m: MapExpansion = serde_json::from_value(json!({
            "version": "1.3", "canvas_edge": [1.0, 1.0], "node": [], "line": [], "polygon": []
        }))
        .unwrap();
        m.canvas_edge = canvas;
        m.node = nodes.into_iter().map(|(i, x, y)| Node { token: format!("n{i}"), x, y }).collect();
        let tokens = |v: Vec<usize>| v.into_iter().map(|i| format!("n{i}")).collect::<Vec<_>>();
        m.polygon = rings
            .into_iter()
            .map(|(i, ring)| Polygon { token: format!("p{i}"), exterior_node_tokens: tokens(ring), holes: Vec::new() })
            .collect();
        m.line = lines.into_iter().map(|(i, ns)| Line { token: format!("l{i}"), node_tokens: tokens(ns) }).collect();
        m.road_segment = segments
            .into_iter()
            .enumerate()
            .map(|(k, i)| {
                serde_json::from_value(json!({"token": format!("r{k}"), "polygon_token": format!("p{i}")})).unwrap()
            })
            .collect();
        m.lane_divider = dividers
            .into_iter()
            .enumerate()
            .map(|(k, i)| {
                serde_json::from_value(json!({"token": format!("d{k}"), "line_token": format!("l{i}")})).unwrap()
            })
            .collect();
        m
    })
}

fn token(n: u32) -> String {
    format!("{n:032x}")
}

/// A one-sample dataset with every table the index reads, as JSON values by table name.
fn tiny_tables() -> Vec<(&'static str, Vec<Value>)> {
    let channels: Vec<&str> = CAMERAS.iter().copied().chain(["LIDAR_TOP"]).collect();
    let per_channel = |f: &dyn Fn(u32, &str) -> Value| -> Vec<Value> {
        channels.iter().enumerate().map(|(c, ch)| f(c as u32, ch)).collect()
    };
    vec![
        ("category", vec![json!({"token": token(1), "name": "vehicle.car"})]),
        (
            "instance",
            vec![json!({"token": token(2), "category_token": token(1), "nbr_annotations": 1,
                "first_annotation_token": token(3), "last_annotation_token": token(3)})],
        ),
        (
            "sensor",
            per_channel(&|c, ch| {
                let modality = if ch == "LIDAR_TOP" { "lidar" } else { "camera" };
                json!({"token": token(10 + c), "channel": ch, "modality": modality})
            }),
        ),
        (
            "calibrated_sensor",
            per_channel(&|c, ch| {
                let k = if ch == "LIDAR_TOP" {
                    json!([])
                } else {
                    json!([[1266.0, 0.0, 816.0], [0.0, 1266.0, 491.0], [0.0, 0.0, 1.0]])
                };
                json!({"token": token(20 + c), "sensor_token": token(10 + c), "translation": [1.0, 0.0, 1.5],
                    "rotation": [0.5, -0.5, 0.5, -0.5], "camera_intrinsic": k})
            }),
        ),
        ("log", vec![json!({"token": token(30), "location": "boston-seaport"})]),
        (
            "scene",
            vec![json!({"token": token(40), "log_token": token(30), "nbr_samples": 1, "first_sample_token": token(50),
                "last_sample_token": token(50), "name": "scene-0001"})],
        ),
        ("sample", vec![json!({"token": token(50), "timestamp": 1, "prev": "", "next": "", "scene_token": token(40)})]),
        (
            "ego_pose",
            per_channel(
                &|c, _| json!({"token": token(60 + c), "timestamp": 1, "rotation": [1.0, 0.0, 0.0, 0.0], "translation": [100.0, 100.0, 0.0]}),
            ),
        ),
        (
            "sample_data",
            per_channel(&|c, ch| {
                json!({"token": token(70 + c), "sample_token": token(50), "ego_pose_token": token(60 + c),
                    "calibrated_sensor_token": token(20 + c), "timestamp": 1, "fileformat": "jpg", "is_key_frame": true,
                    "height": 900, "width": 1600, "filename": format!("samples/{ch}/f{c}.jpg"), "prev": "", "next": ""})
            }),
        ),
        (
            "sample_annotation",
            vec![
                json!({"token": token(3), "sample_token": token(50), "instance_token": token(2), "visibility_token": "4",
                "attribute_tokens": [], "translation": [110.0, 100.0, 1.0], "size": [2.0, 4.0, 1.5],
                "rotation": [1.0, 0.0, 0.0, 0.0], "prev": "", "next": "", "num_lidar_pts": 1, "num_radar_pts": 0}),
            ],
        ),
    ]
}

/// One change to the tiny dataset.
#[derive(Debug, Clone)]
enum Mutation {
    /// Component `k` of numeric array field `field` of record `record` of table `table`.
    Number { table: usize, record: usize, field: &'static str, k: usize, value: f64 },
    /// Drop a record (references to it dangle).
    Remove { table: usize, record: usize },
    /// Append a copy of a record, identical or with its first number changed.
    Duplicate { table: usize, record: usize, changed: bool },
    /// Point a reference field at a token nothing has.
    Dangle { table: usize, record: usize },
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let at = (0..10usize, 0..7usize);
    let field = prop::sample::select(vec!["translation", "rotation", "size"]);
    prop_oneof![
        3 => (at.clone(), field, 0..4usize, coordinate()).prop_map(|((table, record), field, k, value)| Mutation::Number { table, record, field, k, value }),
        1 => at.clone().prop_map(|(table, record)| Mutation::Remove { table, record }),
        2 => (at.clone(), any::<bool>()).prop_map(|((table, record), changed)| Mutation::Duplicate { table, record, changed }),
        1 => at.prop_map(|(table, record)| Mutation::Dangle { table, record }),
    ]
}

/// A JSON number, or for a non-finite value the text a hostile writer would put there.
fn number(v: f64) -> Value {
    serde_json::Number::from_f64(v).map_or_else(|| Value::String(v.to_string()), Value::Number)
}

fn apply(tables: &mut [(&'static str, Vec<Value>)], m: &Mutation) {
    let pick = |tables: &mut [(&'static str, Vec<Value>)], t: usize, r: usize| -> Option<(usize, usize)> {
        let t = t % tables.len();
        let n = tables[t].1.len();
        (n > 0).then(|| (t, r % n))
    };
    match *m {
        Mutation::Number { table, record, field, k, value } => {
            if let Some((t, r)) = pick(tables, table, record)
                && let Some(a) = tables[t].1[r].get_mut(field).and_then(Value::as_array_mut)
                && !a.is_empty()
            {
                let k = k % a.len();
                a[k] = number(value);
            }
        }
        Mutation::Remove { table, record } => {
            if let Some((t, r)) = pick(tables, table, record) {
                tables[t].1.remove(r);
            }
        }
        Mutation::Duplicate { table, record, changed } => {
            if let Some((t, r)) = pick(tables, table, record) {
                let mut copy = tables[t].1[r].clone();
                if changed {
                    copy["fuzz_changed"] = Value::Bool(true);
                    for key in ["translation", "timestamp", "name", "location", "nbr_annotations", "channel"] {
                        if let Some(v) = copy.get_mut(key) {
                            *v = match v {
                                Value::Array(_) => json!([7.0, 7.0, 7.0]),
                                Value::Number(_) => json!(7),
                                _ => json!("changed"),
                            };
                            break;
                        }
                    }
                }
                tables[t].1.push(copy);
            }
        }
        Mutation::Dangle { table, record } => {
            if let Some((t, r)) = pick(tables, table, record)
                && let Some(obj) = tables[t].1[r].as_object_mut()
                && let Some(key) = obj.keys().find(|k| k.ends_with("_token") && *k != "visibility_token").cloned()
            {
                obj.insert(key, json!(token(0xdead)));
            }
        }
    }
}

fn write_tables(root: &Path, tables: &[(&'static str, Vec<Value>)]) {
    let dir = root.join("v1.0-fuzz");
    std::fs::create_dir_all(&dir).unwrap();
    for (name, records) in tables {
        std::fs::write(dir.join(format!("{name}.json")), serde_json::to_vec(records).unwrap()).unwrap();
    }
}

#[test]
fn the_tiny_dataset_loads() {
    let dir = tempfile::tempdir().unwrap();
    write_tables(dir.path(), &tiny_tables());
    let index = NuScenesIndex::load(dir.path(), "v1.0-fuzz").unwrap();
    assert_eq!(index.key_frame_count(), 7);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: CASES, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn map_expansions_resolve_or_fail_never_panic(raw in map_expansion()) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("maps/expansion/boston-seaport.json");
        let resolved = MapGeometry::from_expansion("boston-seaport", &raw, &path);
        let [w, h] = raw.canvas_edge;
        let off = |v: f64, edge: f64| !(-500.0..=edge + 500.0).contains(&v);
        let off_canvas = raw.node.iter().any(|n| off(n.x, w) || off(n.y, h));
        if off_canvas || !(0.0..=20_000.0).contains(&w) || !(0.0..=20_000.0).contains(&h) {
            let e = resolved.as_ref().map(|_| ()).unwrap_err().to_string();
            prop_assert!(e.contains("boston-seaport.json"), "{}", e);
        }
        if let Ok(map) = &resolved {
            prop_assert!(map.polygon_count() <= raw.road_segment.len());
        }
        // The same map through the file: JSON writes non-finite numbers as null, which the
        // parser refuses with the file's name.
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, serde_json::to_vec(&raw).unwrap()).unwrap();
        match MapGeometry::load(dir.path(), "boston-seaport") {
            Ok(_) => prop_assert!(resolved.is_ok()),
            Err(e) => prop_assert!(e.to_string().contains("boston-seaport.json"), "{}", e),
        }
    }

    #[test]
    fn tables_index_or_fail_never_panic(mutations in prop::collection::vec(mutation(), 1..4)) {
        let mut tables = tiny_tables();
        for m in &mutations {
            apply(&mut tables, m);
        }
        let dir = tempfile::tempdir().unwrap();
        write_tables(dir.path(), &tables);
        let loaded = NuScenesIndex::load(dir.path(), "v1.0-fuzz");
        if let [Mutation::Duplicate { changed: true, .. }] = mutations.as_slice() {
            let e = loaded.as_ref().map(|_| ()).unwrap_err().to_string();
            prop_assert!(e.contains("twice"), "{}", e);
        }
        if let [Mutation::Duplicate { changed: false, .. }] = mutations.as_slice() {
            prop_assert!(loaded.is_ok(), "{:?}", loaded.err());
        }
        if let [Mutation::Number { table, field: "translation", value, .. }] = mutations.as_slice()
            && tables[table % tables.len()].0 == "ego_pose"
            && !(0.0..=100_000.0).contains(&value.abs())
        {
            prop_assert!(loaded.is_err(), "ego pose translation {} accepted", value);
        }
    }
}
