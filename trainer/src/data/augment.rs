//! Image augmentation with the camera intrinsics kept consistent.
//!
//! Every geometric step is a 2D affine map of continuous pixel coordinates (the convention of
//! `pgcm::geometry::camera`: pixel `(c, r)` is the square `[c, c + 1) x [r, r + 1)`), so the whole
//! chain is one [`Affine2`] `A` and the intrinsics of the augmented image are `K' = A K`
//! (`A` as a 3x3 matrix with last row `0 0 1`): a camera point `p` lands at
//! `A (K p / p_z) = (A K p) / p_z`. That holds for any affine `A`, flips and rotations
//! included, which is why `K'` is a general matrix rather than `(fx, fy, cx, cy)`.
//!
//! The chain, for a frame whose real camera has a `W x H` image:
//!
//! ```text
//! real image --M_w--> stored image (a world model's geometry: pgcm::world::ImageGeometry;
//!                                   the identity for a real image)
//! real image --A----> network input fW x fH:
//!   A = Rot_c(θ) ∘ Flip ∘ Crop(c_w, c_h) ∘ Resize(s)       (the LSS / NRSeg release order)
//!   Resize: x -> (floor(s W) / W, floor(s H) / H) x
//!   Crop:   x -> x - (c_w, c_h)
//!   Flip:   (u, v) -> (fW - u, v)
//!   Rot_c:  x -> Q(θ) (x - c) + c,  c = (fW / 2, fH / 2),  Q = [[cos θ, sin θ], [-sin θ, cos θ]]
//! ```
//!
//! `A` is defined against the real frame, so the same settings give the same view of the world
//! whatever a world model's resolution; the stored image is resampled by `A ∘ M_w^-1`
//! (bilinear, after an exact box filter by an integer factor when it shrinks by more than
//! that factor), and `K' = A K` with the real `K`. Pixels that fall outside the stored image
//! are black, as PIL's crop and rotate fill them.
//!
//! Random draws (training, as the NRSeg release): `s ~ U(resize) · fW / 352`,
//! bottom-crop fraction `b ~ U(bottom_crop)`, `c_h = floor((1 - b) floor(s H)) - fH`,
//! `c_w ~ floor(U(0, max(0, floor(s W) - fW)))`, flip with probability 1/2, `θ ~ U(±rotation)`.
//! The release's resize limits are for 352-wide inputs; they scale with `fW / 352` so another
//! input width sees the same field of view. Evaluation (LSS): `s = max(fH / H, fW / W)`,
//! `b` = the middle of `bottom_crop`, `c_w` centred, no flip, no rotation, no colour change.

use nalgebra::{Matrix3, Point2};
use serde::{Deserialize, Serialize};

use super::rng::Rng;

/// A 2D affine map `x' = L x + o` of continuous pixel coordinates, stored as the rows
/// `[[l00, l01, o0], [l10, l11, o1]]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Affine2 {
    /// The two rows of the 2x3 matrix.
    pub rows: [[f64; 3]; 2],
}

impl Affine2 {
    /// The identity.
    pub const IDENTITY: Affine2 = Affine2 { rows: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]] };

    /// `x' = (sx u, sy v)`.
    pub fn scale(sx: f64, sy: f64) -> Self {
        Affine2 { rows: [[sx, 0.0, 0.0], [0.0, sy, 0.0]] }
    }

    /// `x' = x + (tx, ty)`.
    pub fn translate(tx: f64, ty: f64) -> Self {
        Affine2 { rows: [[1.0, 0.0, tx], [0.0, 1.0, ty]] }
    }

    /// The mirror `u' = width - u`.
    pub fn flip_horizontal(width: f64) -> Self {
        Affine2 { rows: [[-1.0, 0.0, width], [0.0, 1.0, 0.0]] }
    }

    /// `x' = Q(θ) (x - c) + c` with `Q = [[cos θ, sin θ], [-sin θ, cos θ]]` (LSS's `get_rot`).
    pub fn rotation_about(theta: f64, centre: Point2<f64>) -> Self {
        let (s, c) = theta.sin_cos();
        let q = Affine2 { rows: [[c, s, 0.0], [-s, c, 0.0]] };
        Affine2::translate(-centre.x, -centre.y).then(&q).then(&Affine2::translate(centre.x, centre.y))
    }

    /// A scorer image transform (`u' = sx u + ox`, `v' = sy v + oy`).
    pub fn from_image_transform(t: &pgcm::geometry::camera::ImageTransform) -> Self {
        Affine2 { rows: [[t.sx, 0.0, t.ox], [0.0, t.sy, t.oy]] }
    }

    /// `next ∘ self`: first `self`, then `next`.
    pub fn then(&self, next: &Affine2) -> Self {
        let [a, b] = next.rows;
        let [c, d] = self.rows;
        let row =
            |n: [f64; 3]| [n[0] * c[0] + n[1] * d[0], n[0] * c[1] + n[1] * d[1], n[0] * c[2] + n[1] * d[2] + n[2]];
        Affine2 { rows: [row(a), row(b)] }
    }

    /// The inverse map (the linear part must be invertible).
    pub fn inverse(&self) -> Self {
        let [[a, b, e], [c, d, f]] = self.rows;
        let det = a * d - b * c;
        let (ia, ib, ic, id) = (d / det, -b / det, -c / det, a / det);
        Affine2 { rows: [[ia, ib, -(ia * e + ib * f)], [ic, id, -(ic * e + id * f)]] }
    }

    /// Maps a point.
    pub fn apply(&self, p: Point2<f64>) -> Point2<f64> {
        let [r0, r1] = self.rows;
        Point2::new(r0[0] * p.x + r0[1] * p.y + r0[2], r1[0] * p.x + r1[1] * p.y + r1[2])
    }

    /// The 3x3 homogeneous matrix (last row `0 0 1`), to multiply intrinsics with.
    pub fn matrix(&self) -> Matrix3<f64> {
        let [r0, r1] = self.rows;
        Matrix3::new(r0[0], r0[1], r0[2], r1[0], r1[1], r1[2], 0.0, 0.0, 1.0)
    }

    /// `sqrt(|det L|)`, the map's area scale as a length factor.
    pub fn length_scale(&self) -> f64 {
        let [[a, b, _], [c, d, _]] = self.rows;
        (a * d - b * c).abs().sqrt()
    }
}

/// Colour jitter strengths, as torchvision's `ColorJitter(brightness, contrast, saturation,
/// hue)`: factors in `[1 - x, 1 + x]`, the hue shift in `[-hue, hue]` turns.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ColorJitter {
    /// Brightness strength.
    pub brightness: f64,
    /// Contrast strength.
    pub contrast: f64,
    /// Saturation strength.
    pub saturation: f64,
    /// Hue strength, in turns (at most 0.5).
    pub hue: f64,
}

/// The augmentation settings (defaults: the NRSeg release, FACTS.md section 7).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AugmentSettings {
    /// Resize factor range against the real image width, for a 352-wide input.
    pub resize: (f64, f64),
    /// Range of the fraction of the resized image cut off at the bottom.
    pub bottom_crop: (f64, f64),
    /// Rotation range, degrees either way.
    pub rotation_deg: f64,
    /// Random horizontal flips.
    pub flip: bool,
    /// Colour jitter; `None` for none.
    pub color: Option<ColorJitter>,
}

impl Default for AugmentSettings {
    fn default() -> Self {
        AugmentSettings {
            resize: (0.20, 0.235),
            bottom_crop: (0.0, 0.22),
            rotation_deg: 5.4,
            flip: true,
            color: Some(ColorJitter { brightness: 0.2, contrast: 0.2, saturation: 0.2, hue: 0.1 }),
        }
    }
}

/// Drawn colour factors (torchvision's semantics; applied in the fixed order brightness,
/// contrast, saturation, hue, where torchvision draws a random order).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColorParams {
    /// `x <- b x`.
    pub brightness: f64,
    /// `x <- c x + (1 - c) mean(gray)`.
    pub contrast: f64,
    /// `x <- s x + (1 - s) gray`.
    pub saturation: f64,
    /// Hue shift in turns, applied in HSV.
    pub hue: f64,
}

/// One camera's augmentation: the geometric map from the real image to the input, and colours.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// `A`: real-image pixels to input pixels.
    pub affine: Affine2,
    /// Colour jitter, if any.
    pub color: Option<ColorParams>,
}

/// The release's resize limits refer to 352-pixel-wide inputs.
const REFERENCE_WIDTH: f64 = 352.0;

impl AugmentSettings {
    /// Checks settings read back from a checkpoint (no flag sets them one by one): a
    /// hand-edited rotation of 1e300 degrees or a crop of the whole image must not reach the
    /// sampler.
    ///
    /// ```
    /// use nrseg::data::augment::AugmentSettings;
    /// assert!(AugmentSettings::default().check().is_ok());
    /// let spun = AugmentSettings { rotation_deg: 1e300, ..AugmentSettings::default() };
    /// assert!(spun.check().unwrap_err().contains("rotation_deg"));
    /// ```
    pub fn check(&self) -> Result<(), String> {
        let range = |name: &str, (lo, hi): (f64, f64), min: f64, max: f64| {
            if lo.is_finite() && hi.is_finite() && min <= lo && lo <= hi && hi <= max {
                Ok(())
            } else {
                Err(format!("augment.{name} ({lo}, {hi}) must be an increasing range inside [{min}, {max}]"))
            }
        };
        let at_most = |name: &str, v: f64, max: f64| {
            if (0.0..=max).contains(&v) { Ok(()) } else { Err(format!("augment.{name} = {v} must lie in [0, {max}]")) }
        };
        if self.resize.0 <= 0.0 {
            return Err(format!("augment.resize ({}, {}) must be above 0", self.resize.0, self.resize.1));
        }
        range("resize", self.resize, 0.0, 10.0)?;
        range("bottom_crop", self.bottom_crop, 0.0, 0.9)?;
        at_most("rotation_deg", self.rotation_deg, 180.0)?;
        if let Some(c) = &self.color {
            at_most("color.brightness", c.brightness, 10.0)?;
            at_most("color.contrast", c.contrast, 10.0)?;
            at_most("color.saturation", c.saturation, 10.0)?;
            at_most("color.hue", c.hue, 0.5)?;
        }
        Ok(())
    }

    /// The view of a `real = (W, H)` image in a `input = (fW, fH)` input: random with `rng`
    /// (training), LSS's fixed evaluation view without (see the module docs for both;
    /// [`crate::data::views`] holds the other fixed views).
    pub fn view(&self, real: (u32, u32), input: (u32, u32), rng: Option<&mut Rng>) -> View {
        let Some(rng) = rng else {
            return self.fixed_view(real, input, 0.5 * (self.bottom_crop.0 + self.bottom_crop.1));
        };
        let (w, h) = (f64::from(real.0), f64::from(real.1));
        let (fw, fh) = (f64::from(input.0), f64::from(input.1));
        let k = fw / REFERENCE_WIDTH;
        let s = rng.uniform(self.resize.0 * k, self.resize.1 * k);
        let (rw, rh) = ((s * w).floor(), (s * h).floor());
        let ch = ((1.0 - rng.uniform(self.bottom_crop.0, self.bottom_crop.1)) * rh).floor() - fh;
        let cw = rng.uniform(0.0, (rw - fw).max(0.0)).floor();
        let flip = self.flip && rng.below(2) == 1;
        let theta = rng.uniform(-self.rotation_deg, self.rotation_deg).to_radians();
        let color = self.color.map(|j| ColorParams {
            brightness: rng.uniform(1.0 - j.brightness, 1.0 + j.brightness),
            contrast: rng.uniform(1.0 - j.contrast, 1.0 + j.contrast),
            saturation: rng.uniform(1.0 - j.saturation, 1.0 + j.saturation),
            hue: rng.uniform(-j.hue, j.hue),
        });
        let resize = Affine2::scale(rw / w, rh / h);
        let mut affine = resize.then(&Affine2::translate(-cw, -ch));
        if flip {
            affine = affine.then(&Affine2::flip_horizontal(fw));
        }
        if theta != 0.0 {
            affine = affine.then(&Affine2::rotation_about(theta, Point2::new(fw / 2.0, fh / 2.0)));
        }
        View { affine, color }
    }

    /// A fixed view (no flip, rotation or colour change): `s = max(fH / H, fW / W)`, the
    /// fraction `bottom` of the resized image cut off at the bottom, the crop centred across.
    pub fn fixed_view(&self, real: (u32, u32), input: (u32, u32), bottom: f64) -> View {
        let (w, h) = (f64::from(real.0), f64::from(real.1));
        let (fw, fh) = (f64::from(input.0), f64::from(input.1));
        let s = (fh / h).max(fw / w);
        let (rw, rh) = ((s * w).floor(), (s * h).floor());
        let ch = ((1.0 - bottom) * rh).floor() - fh;
        let cw = ((rw - fw).max(0.0) / 2.0).floor();
        View { affine: Affine2::scale(rw / w, rh / h).then(&Affine2::translate(-cw, -ch)), color: None }
    }
}

/// Resamples a stored image into the input: output pixel `(c, r)` shows stored position
/// `M_w A^-1 (c + 1/2, r + 1/2)`, bilinearly interpolated (black outside the stored image).
/// `real_to_stored` is `M_w`. Returns planar RGB `[3, fH, fW]` in `[0, 1]`.
pub fn warp(stored: &image::RgbImage, real_to_stored: &Affine2, view: &Affine2, input: (u32, u32)) -> Vec<f32> {
    // Shrinking by more than 2x: an exact box filter by the integer factor k first (pixel j of
    // the reduced image covers stored pixels [j k, (j + 1) k), so positions scale by 1 / k).
    let scale = view.then(&real_to_stored.inverse()).length_scale();
    let k = if scale < 0.5 { (1.0 / scale).floor() as u32 } else { 1 };
    let (reduced, to_stored) = if k > 1 {
        (box_reduce(stored, k), real_to_stored.then(&Affine2::scale(1.0 / f64::from(k), 1.0 / f64::from(k))))
    } else {
        (Reduced::from_image(stored), *real_to_stored)
    };
    let input_to_stored = view.inverse().then(&to_stored);
    let (fw, fh) = (input.0 as usize, input.1 as usize);
    let plane = fw * fh;
    let mut out = vec![0.0_f32; 3 * plane];
    for r in 0..fh {
        for c in 0..fw {
            let p = input_to_stored.apply(Point2::new(c as f64 + 0.5, r as f64 + 0.5));
            if let Some(rgb) = reduced.bilinear(p) {
                for (ch, v) in rgb.into_iter().enumerate() {
                    out[ch * plane + r * fw + c] = v;
                }
            }
        }
    }
    out
}

/// An RGB image as f32 in `[0, 1]`, interleaved.
struct Reduced {
    width: usize,
    height: usize,
    data: Vec<f32>,
}

impl Reduced {
    fn from_image(img: &image::RgbImage) -> Self {
        Reduced {
            width: img.width() as usize,
            height: img.height() as usize,
            data: img.as_raw().iter().map(|&b| f32::from(b) / 255.0).collect(),
        }
    }

    /// Bilinear value at continuous position `p` (pixel centres at `+1/2`), clamped to the edge
    /// pixels inside the image, `None` outside it.
    fn bilinear(&self, p: Point2<f64>) -> Option<[f32; 3]> {
        let (w, h) = (self.width as f64, self.height as f64);
        if !(p.x >= 0.0 && p.x < w && p.y >= 0.0 && p.y < h) {
            return None;
        }
        let (x, y) = ((p.x - 0.5).clamp(0.0, w - 1.0), (p.y - 0.5).clamp(0.0, h - 1.0));
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(self.width - 1), (y0 + 1).min(self.height - 1));
        let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
        let at = |xx: usize, yy: usize, ch: usize| self.data[(yy * self.width + xx) * 3 + ch];
        Some(std::array::from_fn(|ch| {
            let top = at(x0, y0, ch) * (1.0 - fx) + at(x1, y0, ch) * fx;
            let bottom = at(x0, y1, ch) * (1.0 - fx) + at(x1, y1, ch) * fx;
            top * (1.0 - fy) + bottom * fy
        }))
    }
}

/// The mean of each `k x k` block (partial blocks at the right and bottom are dropped).
fn box_reduce(img: &image::RgbImage, k: u32) -> Reduced {
    let (w, h) = ((img.width() / k) as usize, (img.height() / k) as usize);
    let k = k as usize;
    let stride = img.width() as usize * 3;
    let raw = img.as_raw();
    let mut data = vec![0.0_f32; w * h * 3];
    let norm = 1.0 / (255.0 * (k * k) as f32);
    for r in 0..h {
        for c in 0..w {
            let mut sum = [0_u32; 3];
            for dy in 0..k {
                let row = &raw[(r * k + dy) * stride + c * k * 3..][..k * 3];
                for px in row.chunks_exact(3) {
                    for ch in 0..3 {
                        sum[ch] += u32::from(px[ch]);
                    }
                }
            }
            for ch in 0..3 {
                data[(r * w + c) * 3 + ch] = sum[ch] as f32 * norm;
            }
        }
    }
    Reduced { width: w, height: h, data }
}

/// ITU-R 601 luma, torchvision's grayscale.
fn gray(r: f32, g: f32, b: f32) -> f32 {
    0.299 * r + 0.587 * g + 0.114 * b
}

impl ColorParams {
    /// Applies the jitter to planar RGB `[3, H W]` in `[0, 1]`, clamping after each step.
    pub fn apply(&self, image: &mut [f32]) {
        let plane = image.len() / 3;
        let (b, c, s, hue) = (self.brightness as f32, self.contrast as f32, self.saturation as f32, self.hue as f32);
        let clamp = |v: f32| v.clamp(0.0, 1.0);
        for v in image.iter_mut() {
            *v = clamp(*v * b);
        }
        let mean =
            (0..plane).map(|i| gray(image[i], image[plane + i], image[2 * plane + i])).sum::<f32>() / plane as f32;
        for v in image.iter_mut() {
            *v = clamp(c * *v + (1.0 - c) * mean);
        }
        for i in 0..plane {
            let g = gray(image[i], image[plane + i], image[2 * plane + i]);
            for ch in 0..3 {
                let v = &mut image[ch * plane + i];
                *v = clamp(s * *v + (1.0 - s) * g);
            }
        }
        if hue != 0.0 {
            for i in 0..plane {
                let (h, sat, val) = rgb_to_hsv(image[i], image[plane + i], image[2 * plane + i]);
                let [r, g, bl] = hsv_to_rgb((h + hue).rem_euclid(1.0), sat, val);
                image[i] = r;
                image[plane + i] = g;
                image[2 * plane + i] = bl;
            }
        }
    }
}

/// RGB in `[0, 1]` to (hue in turns, saturation, value).
fn rgb_to_hsv(r: f32, g: f32, b: f32) -> (f32, f32, f32) {
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let delta = max - min;
    let s = if max > 0.0 { delta / max } else { 0.0 };
    if delta <= 0.0 {
        return (0.0, s, max);
    }
    let h = if max == r {
        ((g - b) / delta).rem_euclid(6.0)
    } else if max == g {
        (b - r) / delta + 2.0
    } else {
        (r - g) / delta + 4.0
    };
    (h / 6.0, s, max)
}

/// (hue in turns, saturation, value) to RGB.
fn hsv_to_rgb(h: f32, s: f32, v: f32) -> [f32; 3] {
    let h6 = h * 6.0;
    let sector = h6.floor();
    let f = h6 - sector;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    match sector as i32 % 6 {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    }
}

/// ImageNet normalisation in place, planar `[3, H W]`: `(x - mean_c) / std_c`.
pub fn normalize(image: &mut [f32]) {
    let plane = image.len() / 3;
    for (ch, values) in image.chunks_mut(plane).enumerate() {
        let (m, s) = (crate::model::IMAGENET_MEAN[ch], crate::model::IMAGENET_STD[ch]);
        for v in values {
            *v = (*v - m) / s;
        }
    }
}
