//! Mask2Former query logits -> trainId map, in detectron2's order (NRSeg's M_s) or HF's.
//!
//! With `Q` queries, `K` classes, mask logits `L[q]` at `h x w` (a quarter of the network input
//! `H x W`) and an output of `Ho x Wo`, detectron2's `MaskFormer.forward` (Mask2Former
//! `mask2former/maskformer_model.py`, `SEM_SEG_POSTPROCESSING_BEFORE_INFERENCE = False`) computes
//!
//! ```text
//! up[q]   = bilinear(L[q], H x W)                       (align_corners = false)
//! seg[c]  = sum_q softmax(class_logits[q])[c] * sigmoid(up[q])     c < K ("no object" dropped)
//! out     = argmax_c bilinear(seg[c], Ho x Wo)          (detectron2 `sem_seg_postprocess`)
//! ```
//!
//! HF transformers' `post_process_semantic_segmentation` is the same with a fixed 384x384 in
//! place of `H x W` ([`Postprocess::Hf`]). The upsampling comes *before* the sigmoid, so the
//! order matters (FACTS.md section 5).
//!
//! Materialising `up` would take `Q x H x W` floats (100 x 1536 x 1024: 630 MB). The final
//! resize reads only two rows and two columns of `H x W` per output row and column, and both
//! resizes and the query sum are linear, so per query only those taps are computed: the mask
//! logits are interpolated to the needed rows and columns, passed through the sigmoid, resized
//! to the output, and added to the class planes with the query's class probabilities. At
//! NRSeg's scale that is 512 x 768 sigmoids per query instead of 1024 x 1536.

use crate::segment::QueryLogits;

/// The fixed size (width, height) HF's `post_process_semantic_segmentation` upsamples the mask
/// logits to (transformers `models/mask2former/image_processing_mask2former.py`).
pub const HF_MASK_SIZE: (u32, u32) = (384, 384);

/// Where the mask logits are upsampled to before the sigmoid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "snake_case")]
pub enum Postprocess {
    /// detectron2 (what NRSeg ran): to the network input size.
    #[default]
    Detectron2,
    /// Hugging Face transformers: to a fixed 384x384.
    Hf,
}

impl Postprocess {
    /// The size (width, height) the mask logits are upsampled to for a network input of
    /// `input_size`.
    pub fn upsampled_size(self, input_size: (u32, u32)) -> (u32, u32) {
        match self {
            Postprocess::Detectron2 => input_size,
            Postprocess::Hf => HF_MASK_SIZE,
        }
    }
}

/// The trainId map at `width` x `height` of one image whose network input was `input_size`
/// (see the module docs for the formula); the lowest class wins ties.
///
/// ```
/// use pgcm::segment::QueryLogits;
/// use pgcm::segment::postprocess::{Postprocess, semantic_map};
/// // One query that is surely class 1 (of classes {0, 1, void}), mask on the right pixel only:
/// // seg = [p0 m, p1 m] with p1 > p0 wherever m > 0, so class 1 wins on both pixels.
/// let q = QueryLogits {
///     queries: 1, classes_with_void: 3, class_logits: vec![0.0, 5.0, 0.0],
///     mask_height: 1, mask_width: 2, mask_logits: vec![-9.0, 9.0],
/// };
/// assert_eq!(semantic_map(&q, Postprocess::Detectron2, (8, 4), 2, 1), vec![1, 1]);
/// ```
pub fn semantic_map(q: &QueryLogits, order: Postprocess, input_size: (u32, u32), width: u32, height: u32) -> Vec<u8> {
    let k = q.classes_with_void - 1;
    let (mh, mw) = (q.mask_height, q.mask_width);
    let (uw, uh) = order.upsampled_size(input_size);
    let (uw, uh, ow, oh) = (uw as usize, uh as usize, width as usize, height as usize);
    // Output pixel -> two upsampled rows/columns -> two mask rows/columns each.
    let (rows, out_y) = needed(uh, oh);
    let (cols, out_x) = needed(uw, ow);
    let row_taps: Vec<Tap> = rows.iter().map(|&r| tap(mh, uh, r)).collect();
    let col_taps: Vec<Tap> = cols.iter().map(|&c| tap(mw, uw, c)).collect();

    let mut seg = vec![0f32; k * oh * ow];
    let mut by_row = vec![0f32; rows.len() * mw];
    let mut up = vec![0f32; rows.len() * cols.len()];
    let mut half = vec![0f32; rows.len() * ow];
    let mut prob = vec![0f32; oh * ow];
    let mut p_class = vec![0f32; q.classes_with_void];
    for (row, mask) in q.class_logits.chunks_exact(q.classes_with_void).zip(q.mask_logits.chunks_exact(mh * mw)) {
        softmax(row, &mut p_class);
        // The upsampled logits at the needed taps, then their sigmoid.
        for (dst, t) in by_row.chunks_exact_mut(mw).zip(&row_taps) {
            lerp_rows(&mask[t.0 * mw..(t.0 + 1) * mw], &mask[t.1 * mw..(t.1 + 1) * mw], t.2, dst);
        }
        for (dst, src) in up.chunks_exact_mut(cols.len()).zip(by_row.chunks_exact(mw)) {
            for (d, t) in dst.iter_mut().zip(&col_taps) {
                let logit = src[t.0] + t.2 * (src[t.1] - src[t.0]);
                *d = 1.0 / (1.0 + (-logit).exp());
            }
        }
        // The final resize of this query's probabilities (linear, so it commutes with the sum).
        for (dst, src) in half.chunks_exact_mut(ow).zip(up.chunks_exact(cols.len())) {
            for (d, t) in dst.iter_mut().zip(&out_x) {
                *d = src[t.0] + t.2 * (src[t.1] - src[t.0]);
            }
        }
        for (dst, t) in prob.chunks_exact_mut(ow).zip(&out_y) {
            lerp_rows(&half[t.0 * ow..(t.0 + 1) * ow], &half[t.1 * ow..(t.1 + 1) * ow], t.2, dst);
        }
        for (plane, &pc) in seg.chunks_exact_mut(oh * ow).zip(&p_class[..k]) {
            for (s, &p) in plane.iter_mut().zip(&prob) {
                *s += pc * p;
            }
        }
    }
    let plane = oh * ow;
    (0..plane)
        .map(|px| (1..k).fold(0, |best, c| if seg[c * plane + px] > seg[best * plane + px] { c } else { best }) as u8)
        .collect()
}

/// Two source indices and the weight of the second: `v = v0 + w (v1 - v0)`.
type Tap = (usize, usize, f32);

/// PyTorch's bilinear source tap of output `d` when resizing `input` samples to `output` with
/// `align_corners = false`: `src = (d + 0.5) * input / output - 0.5`, clamped at 0.
fn tap(input: usize, output: usize, d: usize) -> Tap {
    let scale = input as f32 / output as f32;
    let src = ((d as f32 + 0.5) * scale - 0.5).max(0.0);
    let i0 = (src.floor() as usize).min(input - 1);
    let i1 = (i0 + 1).min(input - 1);
    (i0, i1, src - i0 as f32)
}

/// The source samples a resize from `input` to `output` reads (sorted, distinct) and each
/// output's tap as indices into that list.
fn needed(input: usize, output: usize) -> (Vec<usize>, Vec<Tap>) {
    let taps: Vec<Tap> = (0..output).map(|d| tap(input, output, d)).collect();
    let mut used: Vec<usize> = taps.iter().flat_map(|t| [t.0, t.1]).collect();
    used.sort_unstable();
    used.dedup();
    let at = |i: usize| used.binary_search(&i).expect("listed above");
    let local = taps.iter().map(|t| (at(t.0), at(t.1), t.2)).collect();
    (used, local)
}

fn lerp_rows(a: &[f32], b: &[f32], w: f32, dst: &mut [f32]) {
    for ((d, &x), &y) in dst.iter_mut().zip(a).zip(b) {
        *d = x + w * (y - x);
    }
}

fn softmax(logits: &[f32], out: &mut [f32]) {
    let m = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0;
    for (o, &x) in out.iter_mut().zip(logits) {
        *o = (x - m).exp();
        sum += *o;
    }
    for o in out.iter_mut() {
        *o /= sum;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn taps_match_torch_align_corners_false() {
        // torch.nn.functional.interpolate(x, size=4, mode="linear", align_corners=False) on
        // 2 samples: src = (d + 0.5) / 2 - 0.5 = -0.25, 0.25, 0.75, 1.25 -> clamped 0, 0.25,
        // 0.75, 1.25 -> taps (0,1,0), (0,1,.25), (0,1,.75), (1,1,.25).
        let t: Vec<Tap> = (0..4).map(|d| tap(2, 4, d)).collect();
        assert_eq!(t, vec![(0, 1, 0.0), (0, 1, 0.25), (0, 1, 0.75), (1, 1, 0.25)]);
        // x4 down (NRSeg's 1536 -> 384): src = 4 d + 1.5, the mean of samples 4d + 1 and 4d + 2.
        assert_eq!(tap(1536, 384, 10), (41, 42, 0.5));
        let (used, local) = needed(16, 4);
        assert_eq!(used, vec![1, 2, 5, 6, 9, 10, 13, 14]);
        assert_eq!(local[1], (2, 3, 0.5));
    }

    /// detectron2's formula with nothing skipped: every query's logits upsampled to the full
    /// `uw x uh`, sigmoid, query sum per class, full bilinear resize of every class, argmax.
    fn bilinear(
        img: impl Fn(usize, usize) -> f32,
        (ih, iw): (usize, usize),
        (oh, ow): (usize, usize),
        y: usize,
        x: usize,
    ) -> f32 {
        let (y0, y1, wy) = tap(ih, oh, y);
        let (x0, x1, wx) = tap(iw, ow, x);
        (1.0 - wy) * ((1.0 - wx) * img(y0, x0) + wx * img(y0, x1)) + wy * ((1.0 - wx) * img(y1, x0) + wx * img(y1, x1))
    }

    fn naive_map(q: &QueryLogits, (uw, uh): (usize, usize), width: usize, height: usize) -> Vec<u8> {
        let k = q.classes_with_void - 1;
        let (mh, mw) = (q.mask_height, q.mask_width);
        let mut seg = vec![0f32; k * uh * uw];
        for qi in 0..q.queries {
            let row = &q.class_logits[qi * (k + 1)..(qi + 1) * (k + 1)];
            let m = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let z: f32 = row.iter().map(|v| (v - m).exp()).sum();
            let mask = |y: usize, x: usize| q.mask_logits[(qi * mh + y) * mw + x];
            for y in 0..uh {
                for x in 0..uw {
                    let logit = bilinear(mask, (mh, mw), (uh, uw), y, x);
                    let pm = 1.0 / (1.0 + (-logit).exp());
                    for c in 0..k {
                        seg[(c * uh + y) * uw + x] += (row[c] - m).exp() / z * pm;
                    }
                }
            }
        }
        let mut out = Vec::new();
        for y in 0..height {
            for x in 0..width {
                let v: Vec<f32> = (0..k)
                    .map(|c| bilinear(|yy, xx| seg[(c * uh + yy) * uw + xx], (uh, uw), (height, width), y, x))
                    .collect();
                out.push((1..k).fold(0, |b, c| if v[c] > v[b] { c } else { b }) as u8);
            }
        }
        out
    }

    #[test]
    fn computing_only_the_read_taps_matches_the_full_formula() {
        // Pseudo-random logits (a fixed LCG): several classes and sharp masks.
        let mut state = 12345u64;
        let mut rnd = || {
            state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
            ((state >> 33) as f32 / (1u64 << 31) as f32) * 2.0 - 1.0
        };
        let (queries, k, mh, mw) = (7, 5, 9, 13);
        let q = QueryLogits {
            queries,
            classes_with_void: k + 1,
            class_logits: (0..queries * (k + 1)).map(|_| 4.0 * rnd()).collect(),
            mask_height: mh,
            mask_width: mw,
            mask_logits: (0..queries * mh * mw).map(|_| 12.0 * rnd()).collect(),
        };
        // NRSeg's shape (input 4x the mask, output = mask size), an upsampling output, an odd one.
        for (input, (w, h)) in [((52, 36), (13, 9)), ((52, 36), (60, 40)), ((52, 36), (37, 20))] {
            let fast = semantic_map(&q, Postprocess::Detectron2, (input.0 as u32, input.1 as u32), w as u32, h as u32);
            let slow = naive_map(&q, input, w, h);
            let differ = fast.iter().zip(&slow).filter(|(a, b)| a != b).count();
            assert!(differ <= 1, "{differ} of {} pixels differ at {w}x{h}", fast.len());
            assert!(fast.iter().collect::<std::collections::HashSet<_>>().len() >= 3);
        }
        let hf = semantic_map(&q, Postprocess::Hf, (52, 36), 13, 9);
        let slow = naive_map(&q, (384, 384), 13, 9);
        assert!(hf.iter().zip(&slow).filter(|(a, b)| a != b).count() <= 1);
    }
}
