//! Mask overlays a person can check at a glance: the reference road M_r outlined in green, the
//! segmented road M_s in blue, their disagreement filled in magenta, boxes M_c tinted red.

use image::{Rgb, RgbImage};

use crate::masks::Mask;

const GREEN: [u8; 3] = [40, 230, 60];
const BLUE: [u8; 3] = [40, 120, 255];
const MAGENTA: [u8; 3] = [255, 0, 200];
const RED: [u8; 3] = [255, 40, 40];

fn blend(p: &mut Rgb<u8>, c: [u8; 3], alpha: f32) {
    for (v, c) in p.0.iter_mut().zip(c) {
        *v = (f32::from(*v) * (1.0 - alpha) + f32::from(c) * alpha).round() as u8;
    }
}

/// Whether pixel `i` of `m` is set and has an unset 4-neighbour (or lies on the image border).
fn on_edge(m: &Mask, i: usize) -> bool {
    let (w, h) = (m.width as usize, m.height as usize);
    let (x, y) = (i % w, i / w);
    m.data[i] == 1
        && (x == 0
            || y == 0
            || x + 1 == w
            || y + 1 == h
            || m.data[i - 1] == 0
            || m.data[i + 1] == 0
            || m.data[i - w] == 0
            || m.data[i + w] == 0)
}

/// Draws the masks over `base` (resized to the masks' size if needed).
///
/// ```
/// use pgcm::masks::Mask;
/// let base = image::RgbImage::new(4, 4);
/// let mr = Mask { width: 4, height: 4, data: vec![1; 16] };
/// let out = pgcm::overlay::overlay(&base, &mr, None, None);
/// assert_eq!(out.get_pixel(0, 0).0, [40, 230, 60]); // the border of M_r is outlined
/// ```
pub fn overlay(base: &RgbImage, mr: &Mask, mc: Option<&Mask>, ms: Option<&Mask>) -> RgbImage {
    let mut img = if base.dimensions() == (mr.width, mr.height) {
        base.clone()
    } else {
        image::imageops::resize(base, mr.width, mr.height, image::imageops::FilterType::Triangle)
    };
    for (i, p) in img.pixels_mut().enumerate() {
        if mc.is_some_and(|m| m.data[i] == 1) {
            blend(p, RED, 0.35);
        }
        match ms {
            Some(ms) if ms.data[i] != mr.data[i] => blend(p, MAGENTA, 0.45),
            None if mr.data[i] == 1 => blend(p, GREEN, 0.35),
            _ => {}
        }
    }
    for (i, p) in img.pixels_mut().enumerate() {
        if ms.is_some_and(|m| on_edge(m, i)) {
            *p = Rgb(BLUE);
        }
        if on_edge(mr, i) {
            *p = Rgb(GREEN);
        }
    }
    img
}
