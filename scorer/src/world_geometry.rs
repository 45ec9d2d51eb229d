//! How a world model's stored image relates to the real 1600x900 camera frame, stated as the
//! part of the real frame it shows and the padding around it (FACTS.md section 3).
//!
//! A geometry is a crop of the real frame (`crop=x,y,w,h` in real-frame pixels; `full` is the
//! whole frame), resized to fill the file below `pad_top` rows of padding. For a `W x H` file:
//!
//! ```text
//! sx = W / w,  sy = (H - pad_top) / h,  u' = sx (u - x),  v' = sy (v - y) + pad_top
//! ```
//!
//! Padding, and anything else outside the crop, belongs to no mask: [`ImageGeometry::region`]
//! is the part of an image (at any size) that shows the crop, and the scorer zeroes M_r and M_s
//! outside it. MagicDrive's output is the real frame with its top 4 rows replaced by padding
//! (`val_set_gen.py`: the model sees the frame resized to 400x225 with the top row cropped,
//! bevfusion's `ImageAug3D`; the output is upsampled x4 and padded with 4 rows on top), so its
//! geometry is `crop=0,4,1600,896,pad-top=4`: the identity, rows 0-3 excluded.
//!
//! Which file sizes fit is part of the geometry ([`SizeRule`]): a preset's own output size, any
//! size (`full`: the frame may be resized anisotropically, as PerLDiff's 384x256 is), or any size
//! whose content keeps the crop's aspect ratio within [`ASPECT_TOLERANCE`] (a stated crop or
//! padding, and a custom world with no stated geometry), so a cropped or padded file is never
//! scored as a full frame without a word.

use std::fmt::Write;

use crate::geometry::camera::ImageTransform;
use crate::masks::Region;

/// Native width of nuScenes camera images.
pub const REAL_WIDTH: u32 = 1600;
/// Native height of nuScenes camera images.
pub const REAL_HEIGHT: u32 = 900;
/// Largest relative difference between a file's content aspect ratio and its crop's.
pub const ASPECT_TOLERANCE: f64 = 0.01;

/// Which stored-image sizes fit a geometry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum SizeRule {
    /// Exactly this size: a preset world's own output.
    Exact {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
    },
    /// Any size; the crop is stretched to it (`--geometry full`).
    Any,
    /// Any size whose content (below the padding) has the crop's aspect ratio within
    /// [`ASPECT_TOLERANCE`].
    Aspect,
}

/// A world's image geometry: crop, padding and the sizes that fit.
///
/// Reads pgcm-score 0.1's form too (manifests' `pgcm.world` metadata written before
/// geometries were stated as crop + padding): see [`LegacyGeometry`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(from = "GeometryRepr")]
pub struct ImageGeometry {
    /// The real-frame rectangle the image shows: `[x, y, w, h]`, real pixels.
    pub crop: [u32; 4],
    /// Rows of padding above it, stored-image pixels.
    pub pad_top: u32,
    /// Which stored sizes fit.
    pub size: SizeRule,
}

/// What a serialized geometry may look like: the current fields, or 0.1's tagged form.
#[derive(serde::Deserialize)]
#[serde(untagged)]
enum GeometryRepr {
    Current { crop: [u32; 4], pad_top: u32, size: SizeRule },
    Legacy(LegacyGeometry),
}

/// pgcm-score 0.1's geometry: a fixed transform of the real frame (images of other sizes were
/// errors) or the whole frame resized to the file. A fixed transform `u' = sx u + ox`,
/// `v' = sy v + oy` is the crop `x = -ox / sx`, `w = W / sx` and, with `oy > 0`, `oy` rows of
/// padding above the frame's top, else no padding and `y = -oy / sy`, `h = H / sy`; exactly
/// that file size fits. Resize-to-file is [`ImageGeometry::FULL`].
///
/// ```
/// use pgcm::world_geometry::{ImageGeometry, SizeRule};
/// let old = r#"{"kind":"fixed","sx":0.24,"sy":0.28444444444444444,"ox":0.0,"oy":0.0,"width":384,"height":256}"#;
/// assert_eq!(serde_json::from_str::<ImageGeometry>(old).unwrap(), ImageGeometry::PERLDIFF);
/// let any = serde_json::from_str::<ImageGeometry>(r#"{"kind":"resize_to_file"}"#).unwrap();
/// assert_eq!(any, ImageGeometry::FULL);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LegacyGeometry {
    /// A fixed transform.
    Fixed(ImageTransform),
    /// The whole frame resized to whatever size the file has.
    ResizeToFile,
}

impl From<LegacyGeometry> for ImageGeometry {
    fn from(g: LegacyGeometry) -> Self {
        match g {
            LegacyGeometry::ResizeToFile => ImageGeometry::FULL,
            LegacyGeometry::Fixed(t) => {
                let (pad, y) = if t.oy > 0.0 { (t.oy, 0.0) } else { (0.0, -t.oy / t.sy) };
                let px = |v: f64| v.round().max(0.0) as u32;
                ImageGeometry {
                    crop: [
                        px(-t.ox / t.sx),
                        px(y),
                        px(f64::from(t.width) / t.sx),
                        px((f64::from(t.height) - pad) / t.sy),
                    ],
                    pad_top: px(pad),
                    size: SizeRule::Exact { width: t.width, height: t.height },
                }
            }
        }
    }
}

impl From<GeometryRepr> for ImageGeometry {
    fn from(r: GeometryRepr) -> Self {
        match r {
            GeometryRepr::Current { crop, pad_top, size } => ImageGeometry { crop, pad_top, size },
            GeometryRepr::Legacy(g) => g.into(),
        }
    }
}

/// A stored image whose size does not fit the geometry.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("the image is {width}x{height}, but the geometry `{geometry}` expects {expected}")]
pub struct SizeMismatch {
    /// The image's width.
    pub width: u32,
    /// The image's height.
    pub height: u32,
    /// The geometry, as `--geometry` spells it.
    pub geometry: String,
    /// What it expects, in words (a size or an aspect ratio).
    pub expected: String,
}

/// A `--geometry` that cannot be parsed or describes no image.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("--geometry `{spec}`: {problem} (expected parts full, pad-top=N, crop=x,y,w,h, joined by `,` or `+`)")]
pub struct GeometryParseError {
    /// The text given.
    pub spec: String,
    /// What is wrong.
    pub problem: String,
}

impl ImageGeometry {
    /// The whole frame resized to any size (`--geometry full`).
    pub const FULL: ImageGeometry =
        ImageGeometry { crop: [0, 0, REAL_WIDTH, REAL_HEIGHT], pad_top: 0, size: SizeRule::Any };
    /// A custom world with no stated geometry: the whole frame, at the real aspect ratio.
    pub const UNSTATED: ImageGeometry =
        ImageGeometry { crop: [0, 0, REAL_WIDTH, REAL_HEIGHT], pad_top: 0, size: SizeRule::Aspect };
    /// PerLDiff (and BEVControl as NRSeg pairs it): the whole frame resized to 384x256.
    pub const PERLDIFF: ImageGeometry = ImageGeometry {
        crop: [0, 0, REAL_WIDTH, REAL_HEIGHT],
        pad_top: 0,
        size: SizeRule::Exact { width: 384, height: 256 },
    };
    /// MagicDrive: the real frame pixel for pixel, its top 4 rows padding (module docs).
    pub const MAGICDRIVE: ImageGeometry = ImageGeometry {
        crop: [0, 4, REAL_WIDTH, REAL_HEIGHT - 4],
        pad_top: 4,
        size: SizeRule::Exact { width: REAL_WIDTH, height: REAL_HEIGHT },
    };

    /// Parses `--geometry`: `full`, `pad-top=N`, `crop=x,y,w,h` (real-frame pixels), composed
    /// with `,` or `+`. A stated crop or padding fits files of the crop's aspect ratio; `full`
    /// fits any size.
    ///
    /// ```
    /// use pgcm::world_geometry::{ImageGeometry, SizeRule};
    /// let g = ImageGeometry::parse("crop=0,4,1600,896+pad-top=4").unwrap();
    /// assert_eq!((g.crop, g.pad_top, g.size), ([0, 4, 1600, 896], 4, SizeRule::Aspect));
    /// let t = g.check(1600, 900).unwrap();
    /// assert_eq!((t.sx, t.sy, t.ox, t.oy), (1.0, 1.0, 0.0, 0.0)); // MagicDrive: the identity
    /// assert_eq!(ImageGeometry::parse("full").unwrap(), ImageGeometry::FULL);
    /// assert!(ImageGeometry::parse("crop=0,0,2000,900").is_err());
    /// ```
    pub fn parse(spec: &str) -> Result<Self, GeometryParseError> {
        let fail = |problem: String| GeometryParseError { spec: spec.to_owned(), problem };
        let number =
            |s: &str, what: &str| s.trim().parse::<u32>().map_err(|_| fail(format!("{what} `{s}` is not a number")));
        let mut parts = spec.split([',', '+']).map(str::trim).filter(|p| !p.is_empty());
        let (mut full, mut crop, mut pad_top) = (false, None, None);
        while let Some(part) = parts.next() {
            if part == "full" {
                full = true;
            } else if let Some(n) = part.strip_prefix("pad-top=") {
                pad_top = Some(number(n, "pad-top")?);
            } else if let Some(x) = part.strip_prefix("crop=") {
                let mut v = [number(x, "crop x")?, 0, 0, 0];
                for (slot, what) in v[1..].iter_mut().zip(["crop y", "crop width", "crop height"]) {
                    *slot = number(parts.next().ok_or_else(|| fail(format!("{what} is missing")))?, what)?;
                }
                crop = Some(v);
            } else {
                return Err(fail(format!("unknown part `{part}`")));
            }
        }
        if full && crop.is_some() {
            return Err(fail("`full` and `crop=` contradict each other".to_owned()));
        }
        if !full && crop.is_none() && pad_top.is_none() {
            return Err(fail("nothing stated".to_owned()));
        }
        let crop = crop.unwrap_or([0, 0, REAL_WIDTH, REAL_HEIGHT]);
        let [x, y, w, h] = crop;
        if w == 0 || h == 0 || x + w > REAL_WIDTH || y + h > REAL_HEIGHT {
            return Err(fail(format!("crop {x},{y},{w},{h} is not inside the {REAL_WIDTH}x{REAL_HEIGHT} real frame")));
        }
        Ok(ImageGeometry {
            crop,
            pad_top: pad_top.unwrap_or(0),
            size: if full { SizeRule::Any } else { SizeRule::Aspect },
        })
    }

    /// The geometry as `--geometry` spells it (with the size rule of a preset in brackets).
    ///
    /// ```
    /// use pgcm::world_geometry::ImageGeometry;
    /// assert_eq!(ImageGeometry::MAGICDRIVE.spec(), "crop=0,4,1600,896,pad-top=4 [1600x900]");
    /// assert_eq!(ImageGeometry::FULL.spec(), "full");
    /// ```
    pub fn spec(&self) -> String {
        let [x, y, w, h] = self.crop;
        let whole = self.crop == [0, 0, REAL_WIDTH, REAL_HEIGHT];
        let mut parts = Vec::new();
        match (whole, self.size) {
            (true, SizeRule::Any | SizeRule::Exact { .. }) => parts.push("full".to_owned()),
            (true, SizeRule::Aspect) => {}
            (false, _) => parts.push(format!("crop={x},{y},{w},{h}")),
        }
        if self.pad_top > 0 || parts.is_empty() {
            parts.push(format!("pad-top={}", self.pad_top));
        }
        let mut s = parts.join(",");
        if let SizeRule::Exact { width, height } = self.size {
            let _ = write!(s, " [{width}x{height}]");
        }
        s
    }

    /// The transform from real-frame pixels to a `width` x `height` stored image, or why that
    /// size does not fit.
    pub fn check(&self, width: u32, height: u32) -> Result<ImageTransform, SizeMismatch> {
        let [x, y, w, h] = self.crop;
        let mismatch = |expected: String| SizeMismatch { width, height, geometry: self.spec(), expected };
        if height <= self.pad_top {
            return Err(mismatch(format!("more than {} rows (the padding)", self.pad_top)));
        }
        let content = f64::from(height - self.pad_top);
        match self.size {
            SizeRule::Exact { width: ew, height: eh } if (ew, eh) != (width, height) => {
                return Err(mismatch(format!("{ew}x{eh}")));
            }
            SizeRule::Aspect => {
                let want = f64::from(w) / f64::from(h);
                let got = f64::from(width) / content;
                if (got / want - 1.0).abs() > ASPECT_TOLERANCE {
                    let fitting = (f64::from(width) / want).round() as u32 + self.pad_top;
                    return Err(mismatch(format!(
                        "a content aspect ratio of {want:.4}, e.g. {width}x{fitting} (width / height below the \
                         padding; this file has {got:.4}); state the geometry with --geometry"
                    )));
                }
            }
            SizeRule::Exact { .. } | SizeRule::Any => {}
        }
        let sx = f64::from(width) / f64::from(w);
        let sy = content / f64::from(h);
        Ok(ImageTransform {
            sx,
            sy,
            ox: -f64::from(x) * sx,
            oy: f64::from(self.pad_top) - f64::from(y) * sy,
            width,
            height,
        })
    }

    /// [`check`](Self::check) without the reason.
    pub fn transform_for(&self, width: u32, height: u32) -> Option<ImageTransform> {
        self.check(width, height).ok()
    }

    /// The pixels of an image with transform `t` (the stored image's, or one resized from it)
    /// whose centres show the crop: `(u0, u1, v0, v1)`, half-open. The rest is in no mask.
    ///
    /// ```
    /// use pgcm::world_geometry::ImageGeometry;
    /// let g = ImageGeometry::MAGICDRIVE;
    /// let t = g.check(1600, 900).unwrap();
    /// assert_eq!(g.region(&t), (0, 1600, 4, 900));
    /// // At 384x256, the 4 padding rows are 1.14 rows: row 0 (centre 0.5 * 900 / 256 = 1.76) is out.
    /// assert_eq!(g.region(&t.then_resize(384, 256)), (0, 384, 1, 256));
    /// ```
    pub fn region(&self, t: &ImageTransform) -> Region {
        let [x, y, w, h] = self.crop.map(f64::from);
        // First and one-past-last pixel whose centre lies in [a, b).
        let span = |a: f64, b: f64, n: u32| {
            let edge = |e: f64| ((e - 0.5).ceil().max(0.0) as u32).min(n);
            (edge(a), edge(b))
        };
        let (u0, u1) = span(t.ox + t.sx * x, t.ox + t.sx * (x + w), t.width);
        let (v0, v1) = span(t.oy + t.sy * y, t.oy + t.sy * (y + h), t.height);
        (u0, u1, v0, v1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn geometries_of_pgcm_score_0_1_read_as_the_crop_and_padding_they_stated() {
        let old = |t: ImageTransform| {
            let json = serde_json::json!({"kind": "fixed", "sx": t.sx, "sy": t.sy, "ox": t.ox, "oy": t.oy,
                "width": t.width, "height": t.height});
            serde_json::from_value::<ImageGeometry>(json).unwrap()
        };
        // 0.1's MagicDrive: the identity on 1600x900.
        let identity = old(ImageTransform::identity(1600, 900));
        assert_eq!(identity.crop, [0, 0, 1600, 900]);
        assert_eq!((identity.pad_top, identity.size), (0, SizeRule::Exact { width: 1600, height: 900 }));
        // A padded transform: the frame resized to 1600x896 below 4 rows.
        let padded = old(ImageTransform::resize_pad(1600, 900, 1600, 896, 0, 4, 1600, 900));
        assert_eq!((padded.crop, padded.pad_top), ([0, 0, 1600, 900], 4));
        // The mapping is the one 0.1 scored with.
        let t = ImageTransform::resize_pad(1600, 900, 1600, 896, 0, 4, 1600, 900);
        let back = padded.transform_for(1600, 900).unwrap();
        assert!((back.sy - t.sy).abs() < 1e-12 && (back.oy - t.oy).abs() < 1e-12, "{back:?} vs {t:?}");
        // The current form round-trips.
        let g = ImageGeometry::MAGICDRIVE;
        assert_eq!(serde_json::from_str::<ImageGeometry>(&serde_json::to_string(&g).unwrap()).unwrap(), g);
    }

    #[test]
    fn parts_compose_in_any_order() {
        let a = ImageGeometry::parse("pad-top=4,crop=0,4,1600,896").unwrap();
        let b = ImageGeometry::parse("crop=0,4,1600,896+pad-top=4").unwrap();
        assert_eq!(a, b);
        let g = ImageGeometry::parse("full+pad-top=8").unwrap();
        assert_eq!((g.crop, g.pad_top, g.size), ([0, 0, 1600, 900], 8, SizeRule::Any));
        for bad in ["", "crop=0,0,10", "full,crop=0,0,10,10", "scale=2", "pad-top=x", "crop=0,0,0,10"] {
            assert!(ImageGeometry::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn a_crop_maps_its_corner_to_the_origin() {
        // The central 800x450 of the frame stored at 400x225: scale 1/2, corner (400, 225) -> 0.
        let g = ImageGeometry::parse("crop=400,225,800,450").unwrap();
        let t = g.check(400, 225).unwrap();
        assert_eq!((t.sx, t.sy, t.ox, t.oy), (0.5, 0.5, -200.0, -112.5));
        assert_eq!(g.region(&t), (0, 400, 0, 225));
        let e = g.check(400, 300).unwrap_err().to_string();
        assert!(e.contains("400x300") && e.contains("1.7778"), "{e}");
    }

    #[test]
    fn an_unstated_geometry_accepts_the_real_aspect_within_one_percent() {
        let g = ImageGeometry::UNSTATED;
        assert_eq!(g.check(800, 450).unwrap().sx, 0.5);
        // 1600x896 is 0.45 % off the real aspect: a plain resize within tolerance.
        assert!(g.check(1600, 896).is_ok());
        // A MagicDrive frame cropped to 1600x880 is 2.3 % off: refused, naming the size.
        let e = g.check(1600, 880).unwrap_err().to_string();
        assert!(e.contains("1600x880") && e.contains("1600x900"), "{e}");
        // PerLDiff's 384x256 is not the real aspect: only a stated `full` accepts it.
        assert!(g.check(384, 256).is_err());
        assert!(ImageGeometry::FULL.check(384, 256).is_ok());
    }

    #[test]
    fn presets_fix_their_own_size() {
        // MagicDrive's file is the real frame pixel for pixel (what the trainer's images follow).
        assert_eq!(ImageGeometry::MAGICDRIVE.check(1600, 900).unwrap(), ImageTransform::identity(1600, 900));
        let e = ImageGeometry::MAGICDRIVE.check(1600, 896).unwrap_err().to_string();
        assert!(e.contains("1600x896") && e.contains("1600x900"), "{e}");
        let p = ImageGeometry::PERLDIFF.check(384, 256).unwrap();
        assert_eq!((p.sx, p.sy), (384.0 / 1600.0, 256.0 / 900.0));
        assert!(ImageGeometry::PERLDIFF.check(400, 224).is_err());
    }
}
