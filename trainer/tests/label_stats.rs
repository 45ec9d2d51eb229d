//! Label statistics against counts done by hand, and the `.npy` label rasters they read.

use std::io::Write;

use nrseg::label_stats::{LabelStats, LabelStatsError, npy_label_files, read_label_npy};
use tch::{Kind, Tensor};

fn names(n: usize) -> Vec<String> {
    ["a", "b", "c", "d"][..n].iter().map(|s| (*s).to_owned()).collect()
}

/// Four classes on 1 x 6 cells (one row per class):
///
/// ```text
/// a: 1 1 1 0 0 0
/// b: 0 0 1 1 0 0
/// c: 0 0 0 0 1 0
/// d: 0 0 0 0 1 0
/// ```
///
/// n = [3, 2, 1, 1]; a & b share cell 2, c & d share cell 4, every other pair shares nothing.
fn grid() -> Tensor {
    let cells: [u8; 24] = [
        1, 1, 1, 0, 0, 0, //
        0, 0, 1, 1, 0, 0, //
        0, 0, 0, 0, 1, 0, //
        0, 0, 0, 0, 1, 0,
    ];
    Tensor::from_slice(&cells).view([4, 1, 6])
}

#[test]
fn counts_overlaps_and_fractions_by_hand() {
    let mut stats = LabelStats::new(names(4)).unwrap();
    stats.add(&grid()).unwrap();
    stats.add(&grid().to_kind(Kind::Bool)).unwrap();
    assert_eq!(stats.samples(), 2);
    assert_eq!(stats.cells(), 12);
    let n: Vec<u64> = (0..4).map(|i| stats.class_cells(i)).collect();
    assert_eq!(n, [6, 4, 2, 2]);
    assert_eq!(stats.overlap(0, 1), 2);
    assert_eq!(stats.overlap(2, 3), 2);
    assert_eq!(stats.overlap(0, 2), 0);
    assert_eq!(stats.overlap(1, 1), 4);
    // a & b: 2 shared of min(6, 4) = 4 cells; c & d: 2 of 2.
    assert_eq!(stats.overlap_fraction(0, 1), 0.5);
    assert_eq!(stats.overlap_fraction(2, 3), 1.0);
    assert_eq!(stats.overlap_fraction(1, 3), 0.0);
}

#[test]
fn the_report_lists_pairs_and_maximal_exclusive_groups() {
    let mut stats = LabelStats::new(names(4)).unwrap();
    stats.add(&grid()).unwrap();
    let report = stats.report(0.01).unwrap();
    assert_eq!(report.class_cells, [3, 2, 1, 1]);
    assert_eq!(report.cooccurrence[0], [3, 1, 0, 0]);
    assert_eq!(report.cooccurrence[3], [0, 0, 1, 1]);
    let verdicts: Vec<(String, bool)> = report.pairs.iter().map(|p| (p.classes.join("&"), p.exclusive)).collect();
    let expected = [("a&b", false), ("a&c", true), ("a&d", true), ("b&c", true), ("b&d", true), ("c&d", false)];
    let expected: Vec<(String, bool)> = expected.iter().map(|&(p, e)| (p.into(), e)).collect();
    assert_eq!(verdicts, expected);
    // Exclusivity graph: a-c, a-d, b-c, b-d. Maximal cliques: {a,c}, {a,d}, {b,c}, {b,d}.
    let groups: Vec<Vec<usize>> = report.exclusive_groups.iter().map(|g| g.indices.clone()).collect();
    assert_eq!(groups, [vec![0, 2], vec![0, 3], vec![1, 2], vec![1, 3]]);
    // {a, c}: member cells 0, 1, 2, 4 (4 cells), none of them carry both: multi 0; none cells
    // are 3 and 5: 2 of 6.
    let ac = &report.exclusive_groups[0];
    assert_eq!((ac.multi_label_cells, ac.none_cells), (0, 2));
    assert_eq!(ac.none_fraction, 2.0 / 6.0);
}

#[test]
fn the_threshold_decides_exclusivity_and_groups_grow_with_it() {
    let mut stats = LabelStats::new(names(4)).unwrap();
    stats.add(&grid()).unwrap();
    // At 0.5, a & b (0.5) become exclusive; c & d (1.0) do not: {a, b, c} and {a, b, d}.
    let report = stats.report(0.5).unwrap();
    let groups: Vec<Vec<usize>> = report.exclusive_groups.iter().map(|g| g.indices.clone()).collect();
    assert_eq!(groups, [vec![0, 1, 2], vec![0, 1, 3]]);
    // {a, b, c}: member cells 0..=4 (5), cell 2 carries a and b: multi 1 / 5; none: cell 5.
    let abc = &report.exclusive_groups[0];
    assert_eq!((abc.multi_label_cells, abc.none_cells), (1, 1));
    assert_eq!(abc.multi_label_fraction, 0.2);
    // At 1.0 everything is exclusive: one group of all four.
    let all = stats.report(1.0).unwrap();
    assert_eq!(all.exclusive_groups.len(), 1);
    assert_eq!(all.exclusive_groups[0].indices, [0, 1, 2, 3]);
    assert!(matches!(stats.report(1.5), Err(LabelStatsError::MaxOverlap(_))));
}

#[test]
fn a_class_that_overlaps_everything_is_a_group_of_one() {
    // a covers every cell; b and c never meet. Groups: {b, c} and {a}.
    let cells: [u8; 6] = [1, 1, 1, 0, 0, 1];
    let grid = Tensor::from_slice(&cells).view([3, 1, 2]);
    let mut stats = LabelStats::new(names(3)).unwrap();
    stats.add(&grid).unwrap();
    let report = stats.report(0.0).unwrap();
    let groups: Vec<Vec<usize>> = report.exclusive_groups.iter().map(|g| g.indices.clone()).collect();
    assert_eq!(groups, [vec![1, 2], vec![0]]);
}

#[test]
fn the_report_prints_as_text_and_json() {
    let mut stats = LabelStats::new(names(4)).unwrap();
    stats.add(&grid()).unwrap();
    let report = stats.report(0.01).unwrap();
    let text = report.to_string();
    assert!(text.contains("1 samples, 6 cells"), "{text}");
    assert!(text.contains("a & b"), "{text}");
    assert!(text.contains("overlapping"), "{text}");
    assert!(text.contains("{a, c}"), "{text}");
    let json: serde_json::Value = serde_json::to_value(&report).unwrap();
    assert_eq!(json["class_cells"], serde_json::json!([3, 2, 1, 1]));
    assert_eq!(json["pairs"][0]["overlap_fraction"], 0.5);
    assert_eq!(json["exclusive_groups"][0]["classes"], serde_json::json!(["a", "c"]));
}

#[test]
fn grids_of_the_wrong_shape_and_too_many_classes_are_errors() {
    let mut stats = LabelStats::new(names(4)).unwrap();
    assert!(matches!(stats.add(&grid().narrow(0, 0, 3)), Err(LabelStatsError::Shape { expected: 4, .. })));
    assert!(matches!(stats.add(&grid().view([4, 6])), Err(LabelStatsError::Shape { .. })));
    let many = (0..17).map(|i| i.to_string()).collect();
    assert!(matches!(LabelStats::new(many), Err(LabelStatsError::Classes(17))));
    assert!(matches!(LabelStats::new(vec![]), Err(LabelStatsError::Classes(0))));
}

/// A `.npy` file exactly as `numpy.save` writes a one-byte array (format 1.0, `descr` `'|u1'`
/// or `'|b1'`, header padded with spaces to a multiple of 64 bytes and ended by a newline).
fn numpy_style_npy(descr: &str, shape: &[usize], data: &[u8]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(ToString::to_string).collect();
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': ({}), }}", dims.join(", "));
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

#[test]
fn npy_rasters_in_a_directory_are_read_in_name_order() {
    let dir = tempfile::tempdir().unwrap();
    let cells: Vec<u8> = Vec::try_from(&grid().flatten(0, -1)).unwrap();
    for (name, descr) in [("tok_b.npy", "|u1"), ("tok_a.npy", "|b1")] {
        std::fs::File::create(dir.path().join(name))
            .unwrap()
            .write_all(&numpy_style_npy(descr, &[4, 1, 6], &cells))
            .unwrap();
    }
    // libtorch's own writer (`'<u1'`) reads too.
    grid().write_npy(dir.path().join("tok_c.npy")).unwrap();
    std::fs::write(dir.path().join("README.txt"), "not a raster").unwrap();
    let files = npy_label_files(dir.path()).unwrap();
    let stems: Vec<_> = files.iter().map(|f| f.file_stem().unwrap().to_owned()).collect();
    assert_eq!(stems, ["tok_a", "tok_b", "tok_c"]);
    let mut stats = LabelStats::new(names(4)).unwrap();
    for file in &files {
        let grid = read_label_npy(file).unwrap();
        assert_eq!(grid.size(), [4, 1, 6]);
        stats.add(&grid).unwrap();
    }
    assert_eq!(stats.overlap(0, 1), 3);
}

#[test]
fn unreadable_or_non_label_npy_files_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    assert!(matches!(npy_label_files(dir.path()), Err(LabelStatsError::Empty(_))));
    assert!(matches!(npy_label_files(&dir.path().join("missing")), Err(LabelStatsError::Io { .. })));
    let float = dir.path().join("float.npy");
    Tensor::zeros([6, 2, 2], (Kind::Float, tch::Device::Cpu)).write_npy(&float).unwrap();
    assert!(matches!(read_label_npy(&float), Err(LabelStatsError::Dtype { .. })));
    let garbage = dir.path().join("garbage.npy");
    std::fs::write(&garbage, b"definitely not numpy").unwrap();
    assert!(matches!(read_label_npy(&garbage), Err(LabelStatsError::Npy { .. })));
}
