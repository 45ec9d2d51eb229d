//! How a world model's stored image relates to the real 1600x900 camera frame, stated as the
//! part of the real frame it shows and the padding around it (FACTS.md section 3).
//!
//! A geometry is a crop of the real frame (`crop=x,y,w,h` in real-frame pixels; `full` is the
//! whole frame), resized to the file's content rectangle: the file minus `pad_left`, `pad_top`,
//! `pad_right` and `pad_bottom` (file pixels). For a `W x H` file with content
//! `cw = W - pad_left - pad_right`, `ch = H - pad_top - pad_bottom`:
//!
//! ```text
//! sx = cw / w,  sy = ch / h,  u' = sx (u - x) + pad_left,  v' = sy (v - y) + pad_top
//! ```
//!
//! Padding, and anything else outside the crop, belongs to no mask: [`ImageGeometry::region`]
//! is the part of an image (at any size) that shows the crop, and the scorer zeroes M_r and M_s
//! outside it. MagicDrive's saving code (`perception/data_prepare/val_set_gen.py`) resizes the
//! generated image to `back_resize` and pads it with `back_pad` (left, top, right, bottom);
//! `back-resize=WxH` says the same here, so each of its released resolutions is one string (the
//! presets, docs/scoring.md): 224x400 is `crop=0,4,1600,896,back-resize=1600x896,pad-top=4`, the
//! real frame pixel for pixel below 4 rows of padding.
//!
//! Which file sizes fit is part of the geometry ([`SizeRule`]): exactly the content size plus
//! the padding (`back-resize`, and every preset), any size (`full`: the frame may be resized
//! anisotropically, as PerLDiff's 384x256 is), or any size whose content keeps the crop's aspect
//! ratio within [`ASPECT_TOLERANCE`] (a stated crop or padding, and a custom world with no stated
//! geometry), so a cropped or padded file is never scored as a full frame without a word.

use crate::geometry::camera::ImageTransform;
use crate::masks::Region;

/// Native width of nuScenes camera images.
pub const REAL_WIDTH: u32 = 1600;
/// Native height of nuScenes camera images.
pub const REAL_HEIGHT: u32 = 900;
/// Largest relative difference between a file's content aspect ratio and its crop's.
pub const ASPECT_TOLERANCE: f64 = 0.01;
/// Largest padding or `back-resize` side a `--geometry` may state, pixels: ten times the real
/// frame's width, far beyond any world model's output, so a typo cannot ask for gigapixels.
pub const MAX_GEOMETRY_PIXELS: u32 = 16_000;

/// Which stored-image sizes fit a geometry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum SizeRule {
    /// Exactly this size: the content (`back-resize`) plus the padding.
    Exact {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
    },
    /// Any size; the crop is stretched to it (`--geometry full`).
    Any,
    /// Any size whose content (inside the padding) has the crop's aspect ratio within
    /// [`ASPECT_TOLERANCE`].
    Aspect,
}

/// Padding of a stored image, file pixels, per edge.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct Padding {
    /// Columns on the left.
    pub left: u32,
    /// Rows on top.
    pub top: u32,
    /// Columns on the right.
    pub right: u32,
    /// Rows at the bottom.
    pub bottom: u32,
}

impl Padding {
    /// No padding.
    pub const NONE: Padding = Padding { left: 0, top: 0, right: 0, bottom: 0 };

    /// The four edges in the order `--geometry` and MagicDrive's `back_pad` list them: left,
    /// top, right, bottom.
    pub fn edges(&self) -> [u32; 4] {
        [self.left, self.top, self.right, self.bottom]
    }

    /// The edges that have padding, in words (`left 64 top 356 right 64`; `none`).
    ///
    /// ```
    /// use pgcm::world_geometry::Padding;
    /// assert_eq!(Padding { left: 64, top: 356, right: 64, bottom: 0 }.describe(), "left 64 top 356 right 64");
    /// assert_eq!(Padding::NONE.describe(), "none");
    /// ```
    pub fn describe(&self) -> String {
        let parts: Vec<String> = EDGE_NAMES
            .iter()
            .zip(self.edges())
            .filter(|(_, n)| *n > 0)
            .map(|(name, n)| format!("{name} {n}"))
            .collect();
        if parts.is_empty() { "none".to_owned() } else { parts.join(" ") }
    }
}

/// The edges' names, in [`Padding::edges`] order.
pub const EDGE_NAMES: [&str; 4] = ["left", "top", "right", "bottom"];

// serde's `skip_serializing_if` passes a reference.
#[allow(clippy::trivially_copy_pass_by_ref)]
fn is_zero(v: &u32) -> bool {
    *v == 0
}

/// A world's image geometry: crop, padding and the sizes that fit.
///
/// Reads pgcm-score 0.1's form too (manifests' `pgcm.world` metadata written before
/// geometries were stated as crop + padding): see [`LegacyGeometry`]. The left, right and
/// bottom padding are left out of the serialized form when zero, so a geometry without them
/// reads and writes as it did before they existed.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(from = "GeometryRepr")]
pub struct ImageGeometry {
    /// The real-frame rectangle the image shows: `[x, y, w, h]`, real pixels.
    pub crop: [u32; 4],
    /// Rows of padding above it, stored-image pixels.
    pub pad_top: u32,
    /// Columns of padding left of it, stored-image pixels.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub pad_left: u32,
    /// Columns of padding right of it, stored-image pixels.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub pad_right: u32,
    /// Rows of padding below it, stored-image pixels.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub pad_bottom: u32,
    /// Which stored sizes fit.
    pub size: SizeRule,
}

/// What a serialized geometry may look like: the current fields, or 0.1's tagged form.
#[derive(serde::Deserialize)]
#[serde(untagged)]
enum GeometryRepr {
    Current {
        crop: [u32; 4],
        pad_top: u32,
        #[serde(default)]
        pad_left: u32,
        #[serde(default)]
        pad_right: u32,
        #[serde(default)]
        pad_bottom: u32,
        size: SizeRule,
    },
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
                    ..ImageGeometry::FULL
                }
            }
        }
    }
}

impl From<GeometryRepr> for ImageGeometry {
    fn from(r: GeometryRepr) -> Self {
        match r {
            GeometryRepr::Current { crop, pad_top, pad_left, pad_right, pad_bottom, size } => {
                ImageGeometry { crop, pad_top, pad_left, pad_right, pad_bottom, size }
            }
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
#[error(
    "--geometry `{spec}`: {problem} (expected parts full, crop=x,y,w,h, back-resize=WxH, pad-left=N, pad-top=N, \
     pad-right=N, pad-bottom=N, each at most once, joined by `,` or `+`)"
)]
pub struct GeometryParseError {
    /// The text given.
    pub spec: String,
    /// What is wrong.
    pub problem: String,
}

/// The real frame's rectangle.
const WHOLE: [u32; 4] = [0, 0, REAL_WIDTH, REAL_HEIGHT];

/// The real frame pixel for pixel inside `pad` on a 1600x900 file: MagicDrive's saving code
/// undoes the generation crop exactly (each preset's `back_resize` is its crop's size).
const fn identity_padded(pad: Padding) -> ImageGeometry {
    ImageGeometry {
        crop: [pad.left, pad.top, REAL_WIDTH - pad.left - pad.right, REAL_HEIGHT - pad.top - pad.bottom],
        pad_top: pad.top,
        pad_left: pad.left,
        pad_right: pad.right,
        pad_bottom: pad.bottom,
        size: SizeRule::Exact { width: REAL_WIDTH, height: REAL_HEIGHT },
    }
}

impl ImageGeometry {
    /// The whole frame resized to any size (`--geometry full`).
    pub const FULL: ImageGeometry =
        ImageGeometry { crop: WHOLE, pad_top: 0, pad_left: 0, pad_right: 0, pad_bottom: 0, size: SizeRule::Any };
    /// A custom world with no stated geometry: the whole frame, at the real aspect ratio.
    pub const UNSTATED: ImageGeometry = ImageGeometry { size: SizeRule::Aspect, ..ImageGeometry::FULL };
    /// PerLDiff (and BEVControl as NRSeg pairs it): the whole frame resized to 384x256.
    pub const PERLDIFF: ImageGeometry =
        ImageGeometry { size: SizeRule::Exact { width: 384, height: 256 }, ..ImageGeometry::FULL };
    /// MagicDrive 224x400: the real frame pixel for pixel, its top 4 rows padding (module docs).
    pub const MAGICDRIVE: ImageGeometry = identity_padded(Padding { left: 0, top: 4, right: 0, bottom: 0 });
    /// MagicDrive 272x736 (`back_pad [64, 356, 64, 0]`): the real frame pixel for pixel in
    /// x 64..1536, y 356..900; bars left, right and on top.
    pub const MAGICDRIVE_272X736: ImageGeometry = identity_padded(Padding { left: 64, top: 356, right: 64, bottom: 0 });
    /// MagicDrive 424x800 (`back_pad [0, 52, 0, 0]`), and MagicDrive-V2's 848x1600: the real
    /// frame pixel for pixel below 52 rows of padding.
    pub const MAGICDRIVE_424X800: ImageGeometry = identity_padded(Padding { left: 0, top: 52, right: 0, bottom: 0 });
    /// The whole frame at the real frame's size (SyntheOcc resizes its 448x800 output back to
    /// 1600x900).
    pub const REAL_SIZE: ImageGeometry =
        ImageGeometry { size: SizeRule::Exact { width: REAL_WIDTH, height: REAL_HEIGHT }, ..ImageGeometry::FULL };

    /// The padding, per edge.
    pub fn padding(&self) -> Padding {
        Padding { left: self.pad_left, top: self.pad_top, right: self.pad_right, bottom: self.pad_bottom }
    }

    /// Parses `--geometry`: `full`, `crop=x,y,w,h` (real-frame pixels), `back-resize=WxH` (the
    /// content's size in the file, as MagicDrive's `back_resize` but width first), `pad-left=N`,
    /// `pad-top=N`, `pad-right=N`, `pad-bottom=N` (file pixels), composed with `,` or `+`, each
    /// at most once. With `back-resize` exactly the content plus the padding fits; otherwise a
    /// stated crop or padding fits files of the crop's aspect ratio, and `full` any size.
    ///
    /// ```
    /// use pgcm::world_geometry::{ImageGeometry, SizeRule};
    /// let g = ImageGeometry::parse("crop=0,4,1600,896+pad-top=4").unwrap();
    /// assert_eq!((g.crop, g.pad_top, g.size), ([0, 4, 1600, 896], 4, SizeRule::Aspect));
    /// let t = g.check(1600, 900).unwrap();
    /// assert_eq!((t.sx, t.sy, t.ox, t.oy), (1.0, 1.0, 0.0, 0.0)); // MagicDrive: the identity
    /// assert_eq!(ImageGeometry::parse("full").unwrap(), ImageGeometry::FULL);
    /// // MagicDrive 272x736 as its config states it: back_resize [544, 1472], back_pad [64, 356, 64, 0].
    /// let md = ImageGeometry::parse("crop=64,356,1472,544,back-resize=1472x544,pad-left=64,pad-top=356,pad-right=64");
    /// assert_eq!(md.unwrap(), ImageGeometry::MAGICDRIVE_272X736);
    /// assert!(ImageGeometry::parse("crop=0,0,2000,900").is_err());
    /// assert!(ImageGeometry::parse("pad-top=4,pad-top=8").unwrap_err().to_string().contains("`pad-top` is given twice"));
    /// ```
    pub fn parse(spec: &str) -> Result<Self, GeometryParseError> {
        let fail = |problem: String| GeometryParseError { spec: spec.to_owned(), problem };
        let number = |s: &str, what: &str| -> Result<u32, GeometryParseError> {
            let n = s.trim().parse::<u32>().map_err(|_| fail(format!("{what} `{s}` is not a number")))?;
            if n > MAX_GEOMETRY_PIXELS {
                return Err(fail(format!("{what} {n} is more than {MAX_GEOMETRY_PIXELS} pixels")));
            }
            Ok(n)
        };
        let mut parts = spec.split([',', '+']).map(str::trim).filter(|p| !p.is_empty());
        let mut full = false;
        let mut crop: Option<[u32; 4]> = None;
        let mut back: Option<(u32, u32)> = None;
        // left, top, right, bottom
        let mut pads: [Option<u32>; 4] = [None; 4];
        let mut seen: Vec<&str> = Vec::new();
        while let Some(part) = parts.next() {
            let (key, value) = part.split_once('=').map_or((part, None), |(k, v)| (k.trim(), Some(v)));
            if seen.contains(&key) {
                return Err(fail(format!("`{key}` is given twice")));
            }
            match (key, value) {
                ("full", None) => full = true,
                ("crop", Some(x)) => {
                    let mut v = [number(x, "crop x")?, 0, 0, 0];
                    for (slot, what) in v[1..].iter_mut().zip(["crop y", "crop width", "crop height"]) {
                        *slot = number(parts.next().ok_or_else(|| fail(format!("{what} is missing")))?, what)?;
                    }
                    crop = Some(v);
                }
                ("back-resize", Some(size)) => {
                    let (w, h) = size
                        .split_once('x')
                        .ok_or_else(|| fail(format!("back-resize `{size}` is not WIDTHxHEIGHT")))?;
                    let (w, h) = (number(w, "back-resize width")?, number(h, "back-resize height")?);
                    if w == 0 || h == 0 {
                        return Err(fail(format!("back-resize {w}x{h} is empty")));
                    }
                    back = Some((w, h));
                }
                (edge, Some(n)) if edge.strip_prefix("pad-").is_some_and(|e| EDGE_NAMES.contains(&e)) => {
                    let i = EDGE_NAMES.iter().position(|e| Some(*e) == edge.strip_prefix("pad-")).expect("an edge");
                    pads[i] = Some(number(n, edge)?);
                }
                _ => return Err(fail(format!("unknown part `{part}`"))),
            }
            seen.push(key);
        }
        if full && crop.is_some() {
            return Err(fail("`full` and `crop=` contradict each other".to_owned()));
        }
        if full && back.is_some() {
            return Err(fail("`full` fits any size and `back-resize=` one; give one of them".to_owned()));
        }
        if seen.is_empty() {
            return Err(fail("nothing stated".to_owned()));
        }
        let crop = crop.unwrap_or(WHOLE);
        let [x, y, w, h] = crop;
        if w == 0 || h == 0 || x + w > REAL_WIDTH || y + h > REAL_HEIGHT {
            return Err(fail(format!("crop {x},{y},{w},{h} is not inside the {REAL_WIDTH}x{REAL_HEIGHT} real frame")));
        }
        let [pad_left, pad_top, pad_right, pad_bottom] = pads.map(|p| p.unwrap_or(0));
        let size = match back {
            Some((w, h)) => SizeRule::Exact { width: w + pad_left + pad_right, height: h + pad_top + pad_bottom },
            None if full => SizeRule::Any,
            None => SizeRule::Aspect,
        };
        Ok(ImageGeometry { crop, pad_top, pad_left, pad_right, pad_bottom, size })
    }

    /// Checks a geometry read back from a manifest: it must be one `--geometry` can state (a
    /// crop inside the real frame, sides and padding of at most [`MAX_GEOMETRY_PIXELS`]), so a
    /// hand-edited crop of 4e9 pixels never reaches the resampler.
    ///
    /// ```
    /// use pgcm::world_geometry::ImageGeometry;
    /// assert!(ImageGeometry::MAGICDRIVE_272X736.check_recorded().is_ok());
    /// let huge = ImageGeometry { pad_top: 4_000_000_000, ..ImageGeometry::MAGICDRIVE };
    /// assert!(huge.check_recorded().is_err());
    /// ```
    pub fn check_recorded(&self) -> Result<(), GeometryParseError> {
        // The fields first, named as recorded: `spec()` saturates, and would report a padding
        // of 4e9 as an empty back-resize.
        let fail = |problem: String| GeometryParseError { spec: format!("{self:?}"), problem };
        let [x, y, w, h] = self.crop;
        let [left, top, right, bottom] = self.padding().edges();
        let fields = [
            ("crop x", x),
            ("crop y", y),
            ("crop width", w),
            ("crop height", h),
            ("pad-left", left),
            ("pad-top", top),
            ("pad-right", right),
            ("pad-bottom", bottom),
        ];
        if let Some((what, n)) = fields.into_iter().find(|&(_, n)| n > MAX_GEOMETRY_PIXELS) {
            return Err(fail(format!("recorded {what} {n} is more than {MAX_GEOMETRY_PIXELS} pixels")));
        }
        if let SizeRule::Exact { width, height } = self.size
            && (width <= self.pad_left + self.pad_right || height <= self.pad_top + self.pad_bottom)
        {
            return Err(fail(format!("recorded size {width}x{height} holds no more than its padding")));
        }
        let spec = self.spec();
        match Self::parse(&spec) {
            Ok(g) if g == *self => Ok(()),
            Ok(_) => Err(GeometryParseError { spec, problem: "not a geometry --geometry can state".to_owned() }),
            Err(e) => Err(e),
        }
    }

    /// The geometry as `--geometry` spells it; [`parse`](Self::parse) reads it back as this
    /// geometry.
    ///
    /// ```
    /// use pgcm::world_geometry::ImageGeometry;
    /// assert_eq!(ImageGeometry::MAGICDRIVE.spec(), "crop=0,4,1600,896,back-resize=1600x896,pad-top=4");
    /// assert_eq!(ImageGeometry::PERLDIFF.spec(), "back-resize=384x256");
    /// assert_eq!(ImageGeometry::FULL.spec(), "full");
    /// for g in [ImageGeometry::MAGICDRIVE_272X736, ImageGeometry::UNSTATED, ImageGeometry::REAL_SIZE] {
    ///     assert_eq!(ImageGeometry::parse(&g.spec()).unwrap(), g);
    /// }
    /// ```
    pub fn spec(&self) -> String {
        let [x, y, w, h] = self.crop;
        let mut parts = Vec::new();
        if self.crop != WHOLE {
            parts.push(format!("crop={x},{y},{w},{h}"));
        } else if self.size == SizeRule::Any {
            parts.push("full".to_owned());
        }
        if let SizeRule::Exact { width, height } = self.size {
            let cw = width.saturating_sub(self.pad_left.saturating_add(self.pad_right));
            let ch = height.saturating_sub(self.pad_top.saturating_add(self.pad_bottom));
            parts.push(format!("back-resize={cw}x{ch}"));
        }
        for (name, n) in EDGE_NAMES.iter().zip(self.padding().edges()) {
            if n > 0 {
                parts.push(format!("pad-{name}={n}"));
            }
        }
        if parts.is_empty() {
            parts.push("pad-top=0".to_owned());
        }
        parts.join(",")
    }

    /// The transform from real-frame pixels to a `width` x `height` stored image, or why that
    /// size does not fit.
    pub fn check(&self, width: u32, height: u32) -> Result<ImageTransform, SizeMismatch> {
        let [x, y, w, h] = self.crop;
        let mismatch = |expected: String| SizeMismatch { width, height, geometry: self.spec(), expected };
        let (pad_w, pad_h) =
            (self.pad_left.saturating_add(self.pad_right), self.pad_top.saturating_add(self.pad_bottom));
        if width <= pad_w || height <= pad_h {
            return Err(mismatch(format!("more than {pad_w}x{pad_h} pixels (the padding)")));
        }
        let content_w = f64::from(width - pad_w);
        let content_h = f64::from(height - pad_h);
        match self.size {
            SizeRule::Exact { width: ew, height: eh } if (ew, eh) != (width, height) => {
                return Err(mismatch(format!("{ew}x{eh}")));
            }
            SizeRule::Aspect => {
                let want = f64::from(w) / f64::from(h);
                let got = content_w / content_h;
                if (got / want - 1.0).abs() > ASPECT_TOLERANCE {
                    let fitting = (content_w / want).round() as u32 + pad_h;
                    return Err(mismatch(format!(
                        "a content aspect ratio of {want:.4}, e.g. {width}x{fitting} (width / height inside the \
                         padding; this file has {got:.4}); state the geometry with --geometry"
                    )));
                }
            }
            SizeRule::Exact { .. } | SizeRule::Any => {}
        }
        let sx = content_w / f64::from(w);
        let sy = content_h / f64::from(h);
        Ok(ImageTransform {
            sx,
            sy,
            ox: f64::from(self.pad_left) - f64::from(x) * sx,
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
    /// let g = ImageGeometry::MAGICDRIVE_272X736;
    /// assert_eq!(g.region(&g.check(1600, 900).unwrap()), (64, 1536, 356, 900));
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
    fn a_part_given_twice_is_refused_naming_it() {
        // pgcm-score 0.2 took the last silently: `pad-top=4,pad-top=52` scored with 52.
        for (spec, part) in [
            ("pad-top=4,pad-top=52", "pad-top"),
            ("crop=0,4,1600,896,crop=0,0,1600,900", "crop"),
            ("full+full", "full"),
            ("back-resize=1600x896,pad-top=4,back-resize=1600x848", "back-resize"),
            ("pad-left=1,pad-right=2,pad-left=3", "pad-left"),
            ("pad-bottom=1,pad-bottom=1", "pad-bottom"),
        ] {
            let e = ImageGeometry::parse(spec).unwrap_err().to_string();
            assert!(e.contains(&format!("`{part}` is given twice")), "{spec}: {e}");
        }
    }

    #[test]
    fn back_resize_fixes_the_file_size_to_the_content_plus_the_padding() {
        let g = ImageGeometry::parse("back-resize=1472x544,pad-left=64,pad-top=356,pad-right=64").unwrap();
        assert_eq!(g.size, SizeRule::Exact { width: 1600, height: 900 });
        // No crop stated: the whole frame squeezed into the content rectangle.
        let t = g.check(1600, 900).unwrap();
        assert_eq!((t.sx, t.sy, t.ox, t.oy), (1472.0 / 1600.0, 544.0 / 900.0, 64.0, 356.0));
        assert_eq!(g.region(&t), (64, 1536, 356, 900));
        assert!(g.check(1472, 544).is_err());
        // MagicDrive's three releases are the identity inside their bars.
        for g in [ImageGeometry::MAGICDRIVE, ImageGeometry::MAGICDRIVE_272X736, ImageGeometry::MAGICDRIVE_424X800] {
            let t = g.check(1600, 900).unwrap();
            assert_eq!((t.sx, t.sy, t.ox, t.oy), (1.0, 1.0, 0.0, 0.0), "{}", g.spec());
        }
        assert_eq!(ImageGeometry::parse("back-resize=384x256").unwrap(), ImageGeometry::PERLDIFF);
        for bad in ["full,back-resize=384x256", "back-resize=384", "back-resize=0x256", "back-resize=20000x10"] {
            assert!(ImageGeometry::parse(bad).is_err(), "{bad}");
        }
        // Padding that leaves no content.
        assert!(ImageGeometry::parse("pad-left=800,pad-right=800").unwrap().check(1600, 900).is_err());
        assert!(ImageGeometry::parse("pad-top=99999").is_err());
    }

    #[test]
    fn geometries_without_side_padding_serialize_as_before() {
        let json = serde_json::to_string(&ImageGeometry::MAGICDRIVE).unwrap();
        assert_eq!(json, r#"{"crop":[0,4,1600,896],"pad_top":4,"size":{"kind":"exact","width":1600,"height":900}}"#);
        let g = ImageGeometry::MAGICDRIVE_272X736;
        let json = serde_json::to_string(&g).unwrap();
        assert!(json.contains(r#""pad_left":64"#) && json.contains(r#""pad_right":64"#), "{json}");
        assert_eq!(serde_json::from_str::<ImageGeometry>(&json).unwrap(), g);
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
        assert_eq!(ImageGeometry::MAGICDRIVE.padding().describe(), "top 4");
        // MagicDrive's file is the real frame pixel for pixel (what the trainer's images follow).
        assert_eq!(ImageGeometry::MAGICDRIVE.check(1600, 900).unwrap(), ImageTransform::identity(1600, 900));
        let e = ImageGeometry::MAGICDRIVE.check(1600, 896).unwrap_err().to_string();
        assert!(e.contains("1600x896") && e.contains("1600x900"), "{e}");
        let p = ImageGeometry::PERLDIFF.check(384, 256).unwrap();
        assert_eq!((p.sx, p.sy), (384.0 / 1600.0, 256.0 / 900.0));
        assert!(ImageGeometry::PERLDIFF.check(400, 224).is_err());
    }
}
