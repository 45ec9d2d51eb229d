//! IoU counting on a hand-made prediction / label pair: per-class tp / fp / fn, `miou` over all
//! six classes with an absent class counting 0, and `miou_present` over the present ones.

use nrseg::eval::{Counts, HeadReport, counts};
use tch::{Kind, Tensor};

/// A bool `[1, 6, 2, 2]` from six 2 x 2 masks written row by row.
fn grid(masks: [[u8; 4]; 6]) -> Tensor {
    let flat: Vec<u8> = masks.iter().flatten().copied().collect();
    Tensor::from_slice(&flat).view([1, 6, 2, 2]).to_kind(Kind::Bool)
}

#[test]
fn iou_counts_absent_classes_as_zero_in_miou_and_leaves_them_out_of_miou_present() {
    let pred = grid([[1, 1, 0, 0], [1, 1, 1, 1], [0, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0], [1, 1, 1, 0]]);
    let label = grid([[1, 0, 0, 0], [1, 1, 1, 1], [0, 0, 0, 0], [0, 1, 0, 0], [1, 0, 0, 0], [0, 1, 1, 1]]);
    let c = counts(&pred, &label, None).unwrap();
    let expected = [(1, 1, 0), (4, 0, 0), (0, 0, 0), (0, 1, 1), (0, 0, 1), (2, 1, 1)];
    let expected: Vec<Counts> = expected.iter().map(|&(tp, fp, fn_)| Counts { tp, fp, fn_ }).collect();
    assert_eq!(c, expected);

    let r = HeadReport::new(&c, &[4; 6], 4);
    // IoUs: drivable 1/2, ped_crossing 1, walkway absent, stop_line 0, carpark 0, divider 2/4.
    assert_eq!(r.iou["walkway"], None);
    assert_eq!(r.iou["drivable"], Some(0.5));
    assert_eq!(r.iou["stop_line"], Some(0.0));
    let sum = 0.5 + 1.0 + 0.0 + 0.0 + 0.5;
    assert!((r.miou - sum / 6.0).abs() < 1e-12, "miou {}", r.miou);
    assert!((r.miou_present.unwrap() - sum / 5.0).abs() < 1e-12, "miou_present {:?}", r.miou_present);

    // With a mask, only the masked cells count: the first cell of every class.
    let first = grid([[1, 0, 0, 0]; 6]);
    let masked = counts(&pred, &label, Some(&first)).unwrap();
    let tp: Vec<u64> = masked.iter().map(|c| c.tp).collect();
    let fp: Vec<u64> = masked.iter().map(|c| c.fp).collect();
    let fn_: Vec<u64> = masked.iter().map(|c| c.fn_).collect();
    assert_eq!((tp, fp, fn_), (vec![1, 1, 0, 0, 0, 0], vec![0, 0, 0, 1, 0, 1], vec![0, 0, 0, 0, 1, 0]));
}
