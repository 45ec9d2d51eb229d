//! Image -> network input: the resizes NRSeg's M_s went through, and ImageNet normalisation.
//!
//! NRSeg (release `mask2former_demo/demo_pre.py`) resized every image to 384x256 with
//! `PIL.Image.resize` (Pillow's default filter, BICUBIC: a = -0.5, support widened by the scale
//! when downscaling) and handed the uint8 result to detectron2's `DefaultPredictor`, whose
//! `ResizeShortestEdge(MIN_SIZE_TEST = 1024, MAX_SIZE_TEST = 2048)` (Cityscapes configs,
//! detectron2 `data/transforms/transform.py` `ResizeTransform`, Pillow BILINEAR on uint8)
//! scales it x4: the network ran at **1536x1024**, and its mask logits are 384x256.
//! [`Preprocess::Nrseg`] repeats both steps with `fast_image_resize`, whose convolution
//! filters follow Pillow's (`CatmullRom` is Pillow's BICUBIC, `Bilinear` its BILINEAR; the
//! passes run in Pillow's order with its uint8 rounding, see [`resize_rgb`]), then normalises. [`Preprocess::Direct`] is one Pillow-BILINEAR
//! resize to a chosen size, as Hugging Face's `Mask2FormerImageProcessor` resizes (resample
//! BILINEAR), for models or setups other than NRSeg's.
//!
//! The output is `[3, H, W]` f32 planes of `(v / 255 - mean) / std` per RGB channel.

use fast_image_resize::images::TypedImage;
use fast_image_resize::pixels::F32x3;
use fast_image_resize::{FilterType, ImageView, ResizeAlg, ResizeOptions, Resizer};

/// ImageNet mean of the RGB channels, in [0, 1].
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet standard deviation of the RGB channels, in [0, 1].
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];
/// NRSeg's `Image.resize((384, 256))` (width, height).
pub const NRSEG_IMAGE_SIZE: (u32, u32) = (384, 256);
/// detectron2 `INPUT.MIN_SIZE_TEST` of Mask2Former's Cityscapes configs
/// (`configs/cityscapes/semantic-segmentation/Base-Cityscapes-SemanticSegmentation.yaml`).
pub const CITYSCAPES_MIN_SIZE_TEST: u32 = 1024;
/// detectron2 `INPUT.MAX_SIZE_TEST` of the same configs.
pub const CITYSCAPES_MAX_SIZE_TEST: u32 = 2048;

/// How an image becomes the network input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preprocess {
    /// NRSeg's M_s: Pillow BICUBIC to 384x256, then detectron2's shortest edge 1024 (Pillow
    /// BILINEAR): the network sees 1536x1024.
    #[default]
    Nrseg,
    /// One Pillow-BILINEAR resize to `input_size` (width, height).
    Direct {
        /// Network input (width, height).
        input_size: (u32, u32),
    },
}

/// detectron2's `ResizeShortestEdge.get_output_shape` for a `(width, height)` image: the short
/// edge becomes `short`, unless the long edge would then exceed `max`; sizes round half up.
///
/// ```
/// use pgcm::segment::preprocess::shortest_edge_size;
/// assert_eq!(shortest_edge_size((384, 256), 1024, 2048), (1536, 1024));
/// // 1600x900 -> 1820.4x1024, within 2048.
/// assert_eq!(shortest_edge_size((1600, 900), 1024, 2048), (1820, 1024));
/// // 4000x1000 -> 4096x1024 exceeds 2048: scaled to a 2048 long edge instead.
/// assert_eq!(shortest_edge_size((4000, 1000), 1024, 2048), (2048, 512));
/// ```
pub fn shortest_edge_size((w, h): (u32, u32), short: u32, max: u32) -> (u32, u32) {
    let (w, h) = (f64::from(w), f64::from(h));
    let scale = f64::from(short) / w.min(h);
    let (mut nw, mut nh) = if h < w { (scale * w, f64::from(short)) } else { (f64::from(short), scale * h) };
    if nw.max(nh) > f64::from(max) {
        let s = f64::from(max) / nw.max(nh);
        (nw, nh) = (nw * s, nh * s);
    }
    ((nw + 0.5) as u32, (nh + 0.5) as u32)
}

impl Preprocess {
    /// The network input (width, height) this preprocessing produces, whatever the image size.
    ///
    /// ```
    /// use pgcm::segment::preprocess::Preprocess;
    /// assert_eq!(Preprocess::Nrseg.network_size(), (1536, 1024));
    /// assert_eq!(Preprocess::Direct { input_size: (384, 256) }.network_size(), (384, 256));
    /// ```
    pub fn network_size(&self) -> (u32, u32) {
        match *self {
            Preprocess::Nrseg => {
                shortest_edge_size(NRSEG_IMAGE_SIZE, CITYSCAPES_MIN_SIZE_TEST, CITYSCAPES_MAX_SIZE_TEST)
            }
            Preprocess::Direct { input_size } => input_size,
        }
    }

    /// The resized uint8 image the network input is normalised from.
    pub fn resize(&self, img: &image::RgbImage) -> image::RgbImage {
        match *self {
            Preprocess::Nrseg => {
                let small = resize_rgb(img, NRSEG_IMAGE_SIZE, FilterType::CatmullRom);
                resize_rgb(&small, self.network_size(), FilterType::Bilinear)
            }
            Preprocess::Direct { input_size } => resize_rgb(img, input_size, FilterType::Bilinear),
        }
    }

    /// The network input of `img`: [`Preprocess::resize`], then [`normalise`].
    pub fn run(&self, img: &image::RgbImage) -> Vec<f32> {
        normalise(&self.resize(img))
    }

    /// A one-line description for logs and `pgcm-score model`.
    pub fn describe(&self) -> String {
        match *self {
            Preprocess::Nrseg => {
                let ((sw, sh), (nw, nh)) = (NRSEG_IMAGE_SIZE, self.network_size());
                format!("nrseg: image -> {sw}x{sh} (Pillow BICUBIC) -> {nw}x{nh} (shortest edge, Pillow BILINEAR)")
            }
            Preprocess::Direct { input_size: (w, h) } => format!("direct: image -> {w}x{h} (Pillow BILINEAR)"),
        }
    }
}

/// Pillow's `Image.resize(size, filter)` of an RGB image (a copy when the size already matches,
/// as Pillow does).
///
/// Pillow runs the horizontal pass first and rounds and clips the intermediate image to uint8,
/// with 22-bit fixed-point coefficients. fast_image_resize's u8 path runs the vertical pass
/// first (with BICUBIC's negative lobes the clipping then lands elsewhere: up to 3 grey levels
/// at sharp edges) and 16-bit coefficients (1 more). So both passes run here as one-axis f32
/// fast_image_resize convolutions, in Pillow's order, each rounded half up and clipped to
/// 0..=255 as Pillow's `clip8` does: within 1 grey level of Pillow
/// (`scorer/tests/preprocess_pillow.rs`), the difference being only where Pillow's fixed-point
/// sum lands on the other side of a rounding boundary.
///
/// ```
/// use fast_image_resize::FilterType;
/// use pgcm::segment::preprocess::resize_rgb;
/// let img = image::RgbImage::from_pixel(8, 6, image::Rgb([10, 200, 30]));
/// let out = resize_rgb(&img, (3, 2), FilterType::CatmullRom);
/// assert_eq!(out.dimensions(), (3, 2));
/// assert!(out.pixels().all(|p| p.0 == [10, 200, 30]));
/// ```
pub fn resize_rgb(img: &image::RgbImage, (w, h): (u32, u32), filter: FilterType) -> image::RgbImage {
    if img.dimensions() == (w, h) {
        return img.clone();
    }
    let options = ResizeOptions::new().resize_alg(ResizeAlg::Convolution(filter));
    let mut resizer = Resizer::new();
    let mut pass = |src: TypedImage<'static, F32x3>, size: (u32, u32)| {
        if (src.width(), src.height()) == size {
            return src;
        }
        let mut out = TypedImage::<F32x3>::new(size.0, size.1);
        resizer.resize_typed(&src, &mut out, &options).expect("f32 RGB of non-empty sizes is always supported");
        for p in out.pixels_mut() {
            p.0 = p.0.map(|v| (v + 0.5).floor().clamp(0.0, 255.0));
        }
        out
    };
    let pixels = img.pixels().map(|p| F32x3::new(p.0.map(f32::from))).collect();
    let src = TypedImage::from_pixels(img.width(), img.height(), pixels).expect("one pixel per pixel");
    let horizontal = pass(src, (w, img.height()));
    let out = pass(horizontal, (w, h));
    image::RgbImage::from_raw(w, h, out.pixels().iter().flat_map(|p| p.0.map(|v| v as u8)).collect())
        .expect("w * h pixels")
}

/// ImageNet normalisation of an RGB image into `[3, H, W]` planes.
///
/// ```
/// use pgcm::segment::preprocess::normalise;
/// let v = normalise(&image::RgbImage::from_pixel(1, 1, image::Rgb([255, 0, 0])));
/// assert!((v[0] - (1.0 - 0.485) / 0.229).abs() < 1e-5);
/// assert!((v[1] + 0.456 / 0.224).abs() < 1e-5);
/// ```
pub fn normalise(img: &image::RgbImage) -> Vec<f32> {
    let plane = (img.width() * img.height()) as usize;
    let mut out = vec![0f32; 3 * plane];
    let scale: [f32; 3] = std::array::from_fn(|c| 1.0 / (255.0 * IMAGENET_STD[c]));
    let shift: [f32; 3] = std::array::from_fn(|c| -IMAGENET_MEAN[c] / IMAGENET_STD[c]);
    for (i, p) in img.pixels().enumerate() {
        for c in 0..3 {
            out[c * plane + i] = f32::from(p.0[c]) * scale[c] + shift[c];
        }
    }
    out
}
