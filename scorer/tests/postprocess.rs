//! The semantic post-processing against the Mask2Former formula, on numbers worked out by hand.

use pgcm::segment::{Postprocess, QueryLogits, semantic_map};

/// Two queries over classes {0, 1} plus "no object", a 1 x 2 mask.
///
/// Class softmax: q0 logits [ln 3, 0, 0] -> [3/5, 1/5, 1/5], so p_class(q0) = [0.6, 0.2];
/// q1 logits [0, ln 6, 0] -> [1/8, 6/8, 1/8], so p_class(q1) = [0.125, 0.75].
/// Mask sigmoid: q0 [0, ln 9] -> [0.5, 0.9]; q1 [ln 3, 0] -> [0.75, 0.5].
/// seg(px 0) = [0.6*0.5 + 0.125*0.75, 0.2*0.5 + 0.75*0.75] = [0.39375, 0.6625]   -> class 1
/// seg(px 1) = [0.6*0.9 + 0.125*0.5,  0.2*0.9 + 0.75*0.5]  = [0.6025,  0.555]    -> class 0
fn hand_made() -> QueryLogits {
    QueryLogits {
        queries: 2,
        classes_with_void: 3,
        class_logits: vec![3f32.ln(), 0.0, 0.0, 0.0, 6f32.ln(), 0.0],
        mask_height: 1,
        mask_width: 2,
        mask_logits: vec![0.0, 9f32.ln(), 3f32.ln(), 0.0],
    }
}

/// detectron2's order with the network input at the mask size (no upsampling before the sigmoid).
fn at_mask_size(q: &QueryLogits, width: u32, height: u32) -> Vec<u8> {
    semantic_map(q, Postprocess::Detectron2, (q.mask_width as u32, q.mask_height as u32), width, height)
}

#[test]
fn argmax_of_query_weighted_masks_at_native_size() {
    assert_eq!(at_mask_size(&hand_made(), 2, 1), vec![1, 0]);
}

#[test]
fn bilinear_resizing_of_class_scores_happens_before_the_argmax() {
    // Width 2 -> 4 with align_corners = false samples src = 0, 0.25, 0.75, 1.25 (-> 1):
    // x = 0.25: [0.75*0.39375 + 0.25*0.6025, 0.75*0.6625 + 0.25*0.555] = [0.4459, 0.6356] -> 1
    // x = 0.75: [0.25*0.39375 + 0.75*0.6025, 0.25*0.6625 + 0.75*0.555] = [0.5503, 0.5819] -> 1
    // Nearest-neighbour resizing of the class map would give [1, 1, 0, 0] instead.
    assert_eq!(at_mask_size(&hand_made(), 4, 1), vec![1, 1, 1, 0]);
    // Height 1 -> 3 repeats the row.
    assert_eq!(at_mask_size(&hand_made(), 2, 3), vec![1, 0, 1, 0, 1, 0]);
}

#[test]
fn detectron2_upsamples_the_mask_logits_before_the_sigmoid() {
    // q0 is class 0 (softmax of [30, 0, 0] = 1 - 2e-13), its mask logit a constant c with
    // sigmoid(c) = 0.53; q1 is class 1 with mask logits [10, -6] on a 1 x 2 mask.
    // detectron2: the network input is 4 x 1; logits 2 -> 4 at src 0.25 and 0.75 for columns 1
    // and 2, which the final 4 -> 1 resize averages (src 1.5):
    //   q1 = (sigmoid(0.75*10 - 0.25*6) + sigmoid(0.25*10 - 0.75*6)) / 2
    //      = (sigmoid(6) + sigmoid(-2)) / 2 = (0.997527 + 0.119203) / 2 = 0.558365 > 0.53 -> 1.
    // Sigmoid first and one 2 -> 1 resize: (sigmoid(10) + sigmoid(-6)) / 2 = 0.501214 < 0.53 -> 0.
    let c = (0.53f32 / 0.47).ln();
    let q = QueryLogits {
        queries: 2,
        classes_with_void: 3,
        class_logits: vec![30.0, 0.0, 0.0, 0.0, 30.0, 0.0],
        mask_height: 1,
        mask_width: 2,
        mask_logits: vec![c, c, 10.0, -6.0],
    };
    assert_eq!(semantic_map(&q, Postprocess::Detectron2, (4, 1), 1, 1), vec![1]);
    assert_eq!(at_mask_size(&q, 1, 1), vec![0]);
}
