//! Padding bars found from the pixels, and whether a stated geometry agrees with them
//! (`--geometry-check`, docs/scoring.md).
//!
//! World models that generate less than the real frame pad their output back to 1600x900 with
//! bars of one colour (MagicDrive's `back_pad`: black; MagicDrive-V2's: grey). A geometry that
//! expects other bars scores the bars as image and the image as bars, so every file is checked.
//!
//! Per edge, from the outside in ([`find_bars`]): the outermost line (row or column) sets the bar
//! colour, its per-channel median, and must itself be uniform; the bar grows while the next line
//! is uniform in that colour. A line is uniform when at least [`UNIFORM_FRACTION`] of its pixels
//! are within [`FLAT_TOLERANCE`] of the colour in every channel. A JPEG's padding far from the
//! content decodes flat (its 8x8 blocks have no AC energy), but the rows or columns that share a
//! block (a 16x16 MCU with 4:2:0 chroma) with content ring by tens of grey levels; so where a bar
//! was found, its end is refined over up to [`REFINE_LINES`] more lines: through lines whose mean
//! stays within [`REFINE_MEAN_TOLERANCE`] of the colour, to the largest step of the line mean
//! (at least [`REFINE_MIN_STEP`]), which is where the content starts. Columns are scanned only
//! between the top and bottom bars.
//!
//! A frame disagrees with its geometry ([`judge`]) on an edge where **every** decoded camera has
//! bars more than [`MATCH_TOLERANCE`] beyond the stated padding, or where every camera's bar falls
//! short of the stated padding by more than that. Padding is the same in all six cameras of a
//! world model; dark content (a night sky, a tunnel roof, a blank camera) is not, so a frame is
//! never refused because some of its cameras start with dark rows.
//!
//! ```
//! use pgcm::bars::find_bars;
//! use pgcm::world_geometry::Padding;
//! // MagicDrive 272x736: black left 64, top 356, right 64 around the content.
//! let img = image::RgbImage::from_fn(1600, 900, |u, v| {
//!     if u < 64 || u >= 1536 || v < 356 { image::Rgb([0, 0, 0]) } else { image::Rgb([(u % 200) as u8, 90, (v % 150) as u8]) }
//! });
//! let bars = find_bars(&img);
//! assert_eq!(bars.padding, Padding { left: 64, top: 356, right: 64, bottom: 0 });
//! assert_eq!(bars.colour, Some([0, 0, 0]));
//! ```

use crate::world::{PRESETS, Preset, World};
use crate::world_geometry::{ImageGeometry, Padding, REAL_HEIGHT, REAL_WIDTH, SizeRule};

/// Largest difference from the bar colour, per channel, of a pixel of a uniform line.
pub const FLAT_TOLERANCE: u8 = 4;
/// Share of a line's pixels that must be within [`FLAT_TOLERANCE`] for it to be uniform.
pub const UNIFORM_FRACTION: f64 = 0.98;
/// Lines past the uniform run searched for the bar's true end (a JPEG MCU of 4:2:0 chroma).
pub const REFINE_LINES: u32 = 16;
/// Largest distance of a line's mean from the bar colour for the refinement to pass through it.
pub const REFINE_MEAN_TOLERANCE: f64 = 24.0;
/// Smallest step in the line mean that the refinement takes for the start of the content.
pub const REFINE_MIN_STEP: f64 = 12.0;
/// Largest difference, pixels, between found and stated padding that still agrees: one JPEG MCU.
pub const MATCH_TOLERANCE: u32 = 16;

/// The bars found along one image's edges.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct Bars {
    /// Bar width per edge, pixels.
    pub padding: Padding,
    /// The bars' colour (the first edge's that has one), if any.
    pub colour: Option<[u8; 3]>,
}

/// An image line: a row or a part of a column.
#[derive(Clone, Copy)]
enum Line {
    Row(u32),
    Column { u: u32, v0: u32, v1: u32 },
}

fn pixels(img: &image::RgbImage, line: Line) -> impl Iterator<Item = [u8; 3]> + '_ {
    let (w, raw) = (img.width() as usize, img.as_raw());
    let at = move |u: usize, v: usize| {
        let i = 3 * (v * w + u);
        [raw[i], raw[i + 1], raw[i + 2]]
    };
    let (row, col) = match line {
        Line::Row(v) => (Some((0..w).map(move |u| at(u, v as usize))), None),
        Line::Column { u, v0, v1 } => (None, Some((v0 as usize..v1 as usize).map(move |v| at(u as usize, v)))),
    };
    row.into_iter().flatten().chain(col.into_iter().flatten())
}

/// The per-channel median of a line.
fn median(img: &image::RgbImage, line: Line) -> [u8; 3] {
    let mut hist = [[0u32; 256]; 3];
    let mut n = 0u32;
    for p in pixels(img, line) {
        for (h, &c) in hist.iter_mut().zip(&p) {
            h[usize::from(c)] += 1;
        }
        n += 1;
    }
    hist.map(|h| {
        let mut seen = 0;
        // The lower median: the first value with more than half the pixels at or below it.
        h.iter()
            .position(|&c| {
                seen += c;
                2 * seen > n
            })
            .unwrap_or(0) as u8
    })
}

/// Whether at least [`UNIFORM_FRACTION`] of the line is within [`FLAT_TOLERANCE`] of `colour`.
fn uniform(img: &image::RgbImage, line: Line, len: u32, colour: [u8; 3]) -> bool {
    let allowed = (f64::from(len) * (1.0 - UNIFORM_FRACTION)).floor() as u32;
    let mut misses = 0;
    for p in pixels(img, line) {
        if p.iter().zip(&colour).any(|(a, b)| a.abs_diff(*b) > FLAT_TOLERANCE) {
            misses += 1;
            if misses > allowed {
                return false;
            }
        }
    }
    true
}

fn mean(img: &image::RgbImage, line: Line) -> [f64; 3] {
    let mut sum = [0.0; 3];
    let mut n = 0.0f64;
    for p in pixels(img, line) {
        for (s, &c) in sum.iter_mut().zip(&p) {
            *s += f64::from(c);
        }
        n += 1.0;
    }
    sum.map(|s| s / n.max(1.0))
}

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

/// The bar along one edge: its width and colour. `line(k)` is the k-th line from the edge
/// inwards, `len` its length, `depth` the most lines there are.
fn edge_bar(img: &image::RgbImage, depth: u32, len: u32, line: impl Fn(u32) -> Line) -> (u32, Option<[u8; 3]>) {
    if depth == 0 || len == 0 {
        return (0, None);
    }
    let colour = median(img, line(0));
    let mut k = 0;
    while k < depth && uniform(img, line(k), len, colour) {
        k += 1;
    }
    if k == 0 {
        return (0, None);
    }
    // Refine past JPEG ringing: to the largest step of the line mean, if it is a real edge.
    let c = colour.map(f64::from);
    let (mut best, mut best_step) = (k, REFINE_MIN_STEP);
    let mut previous = mean(img, line(k - 1));
    for j in k..depth.min(k + REFINE_LINES) {
        if distance(previous, c) > REFINE_MEAN_TOLERANCE {
            break;
        }
        let m = mean(img, line(j));
        let step = distance(m, previous);
        if step >= best_step {
            (best, best_step) = (j, step);
        }
        previous = m;
    }
    (best, Some(colour))
}

/// The uniform bars along the four edges of `img` (module docs).
pub fn find_bars(img: &image::RgbImage) -> Bars {
    let (w, h) = img.dimensions();
    let (top, c_top) = edge_bar(img, h, w, Line::Row);
    let (bottom, c_bottom) = edge_bar(img, h - top, w, |k| Line::Row(h - 1 - k));
    let (v0, v1) = (top, h - bottom);
    let (left, c_left) = edge_bar(img, w, v1 - v0, |k| Line::Column { u: k, v0, v1 });
    let (right, c_right) = edge_bar(img, w - left, v1 - v0, |k| Line::Column { u: w - 1 - k, v0, v1 });
    Bars { padding: Padding { left, top, right, bottom }, colour: c_left.or(c_top).or(c_right).or(c_bottom) }
}

/// How a frame's bars disagree with its geometry's padding.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Disagreement {
    /// The bars found, per edge the median over the frame's cameras.
    pub found: Padding,
    /// The colour of the bars, as most cameras have it.
    pub colour: Option<[u8; 3]>,
    /// The padding the geometry states.
    pub stated: Padding,
}

/// Whether the bars of a frame's decoded cameras disagree with `stated` (module docs): `None`
/// when they agree or no camera was decoded.
///
/// ```
/// use pgcm::bars::{judge, Bars};
/// use pgcm::world_geometry::Padding;
/// let bar = |top| Bars { padding: Padding { top, ..Padding::NONE }, colour: Some([0, 0, 0]) };
/// let stated = Padding { top: 4, ..Padding::NONE };
/// // Every camera barred 356 rows deep: not the 4 the geometry states.
/// assert!(judge(stated, &[bar(356); 6]).is_some());
/// // JPEG moved the end of the bar by a few rows; one camera's night sky adds 40 dark rows.
/// assert!(judge(stated, &[bar(0), bar(4), bar(7), bar(44), bar(4), bar(4)]).is_none());
/// ```
pub fn judge(stated: Padding, cameras: &[Bars]) -> Option<Disagreement> {
    if cameras.is_empty() {
        return None;
    }
    let expected = stated.edges();
    let edge = |b: &Bars, e: usize| b.padding.edges()[e];
    let disagrees = (0..4).any(|e| {
        let beyond = cameras.iter().all(|b| edge(b, e) > expected[e] + MATCH_TOLERANCE);
        let short = cameras.iter().all(|b| edge(b, e) + MATCH_TOLERANCE < expected[e]);
        beyond || short
    });
    if !disagrees {
        return None;
    }
    let median_of = |e: usize| {
        let mut v: Vec<u32> = cameras.iter().map(|b| edge(b, e)).collect();
        v.sort_unstable();
        v[(v.len() - 1) / 2]
    };
    let [left, top, right, bottom] = [0, 1, 2, 3].map(median_of);
    let mut colours: Vec<[u8; 3]> = cameras.iter().filter_map(|b| b.colour).collect();
    colours.sort_unstable();
    let colour = colours.get(colours.len().saturating_sub(1) / 2).copied();
    Some(Disagreement { found: Padding { left, top, right, bottom }, colour, stated })
}

/// Whether `found` is within [`MATCH_TOLERANCE`] of `stated` on every edge.
pub fn matches(found: Padding, stated: Padding) -> bool {
    found.edges().iter().zip(stated.edges()).all(|(f, s)| f.abs_diff(s) <= MATCH_TOLERANCE)
}

/// The presets whose geometry fits a `width` x `height` file with bars `found` of `colour`, best
/// first: those whose file names are `template` (the world's layout), then by the closeness of
/// their bar colour.
///
/// ```
/// use pgcm::bars::presets_fitting;
/// use pgcm::world_geometry::Padding;
/// let top52 = Padding { top: 52, ..Padding::NONE };
/// let names = |c, t| presets_fitting(top52, Some(c), (1600, 900), t).iter().map(|p| p.name).collect::<Vec<_>>();
/// // MagicDrive 424x800 pads with black, MagicDrive-V2 with grey: the colour tells them apart.
/// assert_eq!(names([0, 0, 0], None), ["magicdrive-424x800", "magicdrive-v2"]);
/// assert_eq!(names([128, 128, 128], None), ["magicdrive-v2", "magicdrive-424x800"]);
/// // The world's own file names come first.
/// assert_eq!(names([128, 128, 128], Some("{camera}/{basename}_gen_{gen}.jpg"))[0], "magicdrive-424x800");
/// ```
pub fn presets_fitting(
    found: Padding,
    colour: Option<[u8; 3]>,
    (width, height): (u32, u32),
    template: Option<&str>,
) -> Vec<&'static Preset> {
    let mut fitting: Vec<(usize, &'static Preset)> = PRESETS
        .iter()
        .enumerate()
        .filter(|(_, p)| p.geometry.check(width, height).is_ok() && matches(found, p.geometry.padding()))
        .collect();
    let colour_distance = |p: &Preset| match (colour, p.bar_colour) {
        (Some(a), Some(b)) => a.iter().zip(&b).map(|(x, y)| x.abs_diff(*y)).max().unwrap_or(0),
        _ => 0,
    };
    let own_layout = |p: &Preset| template.is_some_and(|t| t == p.template || p.samples_template == Some(t));
    fitting.sort_by_key(|(i, p)| (!own_layout(p), colour_distance(p), *i));
    fitting.into_iter().map(|(_, p)| p).collect()
}

/// A geometry for a `width` x `height` file with bars `found`, when no preset fits: on a
/// 1600x900 file the real frame pixel for pixel inside the bars (what MagicDrive's saving code
/// does for each of its resolutions), otherwise the whole frame resized into the content.
///
/// ```
/// use pgcm::bars::geometry_for_bars;
/// use pgcm::world_geometry::Padding;
/// let g = geometry_for_bars(Padding { top: 100, ..Padding::NONE }, (1600, 900));
/// assert_eq!(g.spec(), "crop=0,100,1600,800,back-resize=1600x800,pad-top=100");
/// assert_eq!(geometry_for_bars(Padding::NONE, (512, 320)).spec(), "back-resize=512x320");
/// ```
pub fn geometry_for_bars(found: Padding, (width, height): (u32, u32)) -> ImageGeometry {
    let Padding { left, top, right, bottom } = found;
    let (cw, ch) = (width.saturating_sub(left + right).max(1), height.saturating_sub(top + bottom).max(1));
    let crop = if (width, height) == (REAL_WIDTH, REAL_HEIGHT) {
        [left, top, cw, ch]
    } else {
        [0, 0, REAL_WIDTH, REAL_HEIGHT]
    };
    ImageGeometry {
        crop,
        pad_top: top,
        pad_left: left,
        pad_right: right,
        pad_bottom: bottom,
        size: SizeRule::Exact { width, height },
    }
}

/// What to try instead of `world`'s geometry for files of `size` with the bars of `d`.
pub fn advice(world: &World, d: &Disagreement, size: (u32, u32)) -> String {
    let own = world.preset().map(|p| p.template);
    let candidates = presets_fitting(d.found, d.colour, size, own.or(Some(world.template.as_str())));
    match candidates.into_iter().find(|p| p.geometry != world.geometry) {
        // A preset world renamed: the other preset, if its files are named alike.
        Some(p) if world.preset().is_some() && world.layout_source().is_some() => format!("try --world {}", p.name),
        Some(p) => format!("try --geometry {} (preset {}'s)", p.geometry.spec(), p.name),
        None => format!("try --geometry {}", geometry_for_bars(d.found, size).spec()),
    }
}

/// Where `world`'s geometry comes from, in words: its preset, or the `--geometry` given.
fn geometry_source(world: &World) -> String {
    match world.preset() {
        Some(p) if p.geometry == world.geometry => format!("preset {}", p.name),
        _ => format!("--geometry {}", world.geometry.spec()),
    }
}

/// How a geometry mismatch's error message starts.
pub const MISMATCH_PREFIX: &str = "geometry_mismatch:";

/// The error of a frame whose bars disagree with its world's geometry:
/// `geometry_mismatch: found bars ..., geometry says ... (preset ...); try ...`.
pub fn mismatch_message(world: &World, d: &Disagreement, size: (u32, u32)) -> String {
    let stated = if d.stated == Padding::NONE { "no padding".to_owned() } else { d.stated.describe() };
    format!(
        "{MISMATCH_PREFIX} found bars {}, geometry says {stated} ({}); {}",
        d.found.describe(),
        geometry_source(world),
        advice(world, d, size)
    )
}

/// The bars of a frame's images (those whose size fits the world's geometry) against the
/// geometry: the error message when they disagree ([`judge`]), `None` otherwise.
pub fn frame_mismatch<'a>(world: &World, images: impl Iterator<Item = &'a image::RgbImage>) -> Option<String> {
    let mut size = None;
    let bars: Vec<Bars> = images
        .map(|img| {
            size.get_or_insert(img.dimensions());
            find_bars(img)
        })
        .collect();
    let d = judge(world.geometry.padding(), &bars)?;
    Some(mismatch_message(world, &d, size.expect("bars come from images")))
}

/// `--geometry-check`: what a frame whose bars disagree with the geometry becomes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum GeometryCheck {
    /// Not checked.
    Off,
    /// Scored, with a warning per frame and the count in the summary.
    Warn,
    /// An error row `geometry_mismatch: ...`; a run whose first frames mostly disagree stops (exit 2).
    #[default]
    Error,
}

impl GeometryCheck {
    /// Whether this is the default, which the recorded settings leave out (so runs before the
    /// check existed resume as before).
    pub fn is_default(&self) -> bool {
        *self == GeometryCheck::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn jpeg_roundtrip(img: &image::RgbImage, quality: u8) -> image::RgbImage {
        let mut buf = Vec::new();
        let enc = jpeg_encoder::Encoder::new(&mut buf, quality);
        enc.encode(img.as_raw(), img.width() as u16, img.height() as u16, jpeg_encoder::ColorType::Rgb).unwrap();
        image::load_from_memory(&buf).unwrap().to_rgb8()
    }

    /// A textured scene: a bright sky band, a dark band, then road-like noise.
    fn scene(w: u32, h: u32, seed: u32) -> image::RgbImage {
        let mut s = seed;
        image::RgbImage::from_fn(w, h, |u, v| {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            let n = (s >> 28) as u8;
            // The sky brightens along the row, as an illumination field does.
            let sky = [100 + ((u / 4) % 60) as u8, 160, 200];
            let base = if v < h / 3 { sky } else { [90 + (u % 37) as u8, 80, 100 + (v % 23) as u8] };
            image::Rgb(base.map(|c: u8| c.saturating_add(n)))
        })
    }

    fn padded(pad: Padding, fill: [u8; 3]) -> image::RgbImage {
        let content = scene(1600 - pad.left - pad.right, 900 - pad.top - pad.bottom, 7);
        let mut img = image::RgbImage::from_pixel(1600, 900, image::Rgb(fill));
        image::imageops::replace(&mut img, &content, i64::from(pad.left), i64::from(pad.top));
        img
    }

    #[test]
    fn jpeg_ringing_moves_a_bar_end_by_less_than_the_tolerance() {
        for (pad, fill) in [
            (Padding { top: 4, ..Padding::NONE }, [0, 0, 0]),
            (Padding { left: 64, top: 356, right: 64, bottom: 0 }, [0, 0, 0]),
            (Padding { top: 52, ..Padding::NONE }, [0, 0, 0]),
            (Padding { top: 52, ..Padding::NONE }, [128, 128, 128]),
            (Padding { left: 10, top: 20, right: 30, bottom: 40 }, [255, 255, 255]),
        ] {
            for quality in [75, 95] {
                let bars = find_bars(&jpeg_roundtrip(&padded(pad, fill), quality));
                assert!(matches(bars.padding, pad), "q{quality}: found {:?} for {pad:?}", bars.padding);
                let c = bars.colour.unwrap();
                assert!(c.iter().zip(&fill).all(|(a, b)| a.abs_diff(*b) <= 8), "{c:?} for {fill:?}");
            }
        }
        // Losslessly stored, a bar is found to the pixel.
        let pad = Padding { left: 64, top: 356, right: 64, bottom: 0 };
        assert_eq!(find_bars(&padded(pad, [0, 0, 0])).padding, pad);
    }

    #[test]
    fn content_has_no_bars_and_a_blank_image_is_all_bar() {
        let bars = find_bars(&jpeg_roundtrip(&scene(1600, 900, 3), 75));
        assert_eq!(bars, Bars::default());
        let blank = image::RgbImage::from_pixel(384, 256, image::Rgb([0, 0, 0]));
        assert_eq!(find_bars(&blank).padding.top, 256);
    }

    #[test]
    fn a_dark_noisy_sky_is_no_bar() {
        // Night: the top 200 rows near black with sensor noise of a few grey levels.
        let mut s = 5u32;
        let img = image::RgbImage::from_fn(1600, 900, |u, v| {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            let n = (s >> 28) as u8; // 0..15
            if v < 200 { image::Rgb([2 + n, 3 + n, 6 + n]) } else { image::Rgb([60 + (u % 50) as u8, 60, 70]) }
        });
        let bars = find_bars(&jpeg_roundtrip(&img, 75));
        assert!(bars.padding.top < 200, "{bars:?}");
    }

    #[test]
    fn a_frame_disagrees_only_where_every_camera_does() {
        let bars = |p: Padding| Bars { padding: p, colour: Some([0, 0, 0]) };
        let md272 = Padding { left: 64, top: 356, right: 64, bottom: 0 };
        let md224 = Padding { top: 4, ..Padding::NONE };
        let d = judge(md224, &[bars(md272); 6]).unwrap();
        assert_eq!((d.found, d.stated), (md272, md224));
        // Content where the geometry says padding: 224x400 files scored as 272x736.
        assert!(judge(md272, &[bars(md224); 6]).is_some());
        // Five cameras agree with the stated padding, one is blank: the frame agrees.
        let blank = Padding { top: 900, ..Padding::NONE };
        let mut cams = vec![bars(md224); 5];
        cams.push(bars(blank));
        assert!(judge(md224, &cams).is_none());
        assert!(judge(md224, &[]).is_none());
        assert!(matches(Padding { left: 63, top: 352, right: 64, bottom: 0 }, md272));
        assert!(!matches(md224, Padding { top: 52, ..Padding::NONE }));
    }
}
