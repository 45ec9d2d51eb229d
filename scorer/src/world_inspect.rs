//! `pgcm-score inspect-world`: what a directory of world-model output holds (its file layout,
//! image sizes and padding bars) and the `--world` preset, or the `--layout` and `--geometry`,
//! that score it as it is.
//!
//! The layout is read from the file names: camera directories (`<root>/<CAM>/` or
//! `<root>/samples/<CAM>/`) holding files named after the real images, `<basename><suffix>`,
//! where `<basename>` ends with nuScenes' `__<CAM>__<timestamp>` and the suffix is what the
//! model's saving code adds (`_gen_0.jpg`, `_gen0.jpg`, `.png`). A few images per camera are
//! decoded for their size and bars ([`crate::bars`]); the preset whose file names, size and
//! padding match is the answer, else a geometry that fits the bars
//! ([`crate::bars::geometry_for_bars`]).

use std::collections::BTreeMap;
use std::fmt::Write;
use std::path::{Path, PathBuf};

use nrseg_schemas::nuscenes::CAMERAS;

use crate::bars::{Bars, find_bars, geometry_for_bars, presets_fitting};
use crate::world_geometry::Padding;

/// Most directory entries listed per camera directory.
pub const MAX_LISTED: usize = 1_000_000;
/// Most images decoded per camera (`--images`).
pub const MAX_IMAGES_PER_CAMERA: usize = 100;

/// Why a directory cannot be inspected.
#[derive(Debug, thiserror::Error)]
pub enum InspectError {
    /// The root is not a directory.
    #[error("{0} is not a directory")]
    NotADirectory(PathBuf),
    /// No camera directory under the root.
    #[error("no camera directory ({}) under {root} or {root}/samples", CAMERAS.join(", "), root = .0.display())]
    NoCameras(PathBuf),
    /// No file named after a real camera image.
    #[error("no file under {0} is named after a nuScenes camera image (`<...>__<CAM>__<timestamp><suffix>`)")]
    NoImages(PathBuf),
    /// A directory could not be listed.
    #[error("cannot list {path}: {source}")]
    List {
        /// The directory.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// `--images` out of range.
    #[error("--images {0}: give 1 to {MAX_IMAGES_PER_CAMERA} images per camera")]
    Images(usize),
}

/// The file layout found.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Layout {
    /// The file template under the root, as `--layout` takes it.
    pub template: String,
    /// Camera directories found.
    pub cameras: Vec<String>,
    /// Files named after real camera images, over all cameras.
    pub files: usize,
    /// Other files in the camera directories.
    pub other_files: usize,
    /// Generation indices seen in the file names (`{gen}`), smallest first.
    pub generations: Vec<u32>,
    /// Presets that write these file names.
    pub presets: Vec<&'static str>,
}

/// How many of the images read have one size.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct SizeCount {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Images of this size.
    pub images: usize,
}

/// The bars of the images read.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct BarsSummary {
    /// Per edge, the median over the images.
    pub padding: Padding,
    /// The bars' colour, the median over the images that have bars.
    pub colour: Option<[u8; 3]>,
    /// Images with a bar on some edge.
    pub images_with_bars: usize,
}

/// What a world directory holds and how to score it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct WorldReport {
    /// The directory inspected.
    pub root: PathBuf,
    /// Its file layout.
    pub layout: Layout,
    /// Sizes of the images read, most common first.
    pub sizes: Vec<SizeCount>,
    /// Images that could not be decoded.
    pub unreadable: Vec<PathBuf>,
    /// Their bars.
    pub bars: BarsSummary,
    /// The preset that scores it as it is, if one does.
    pub preset: Option<&'static str>,
    /// The geometry that fits, as `--geometry` spells it.
    pub geometry: String,
    /// The `pgcm-score` flags that score it (besides `--world-root`).
    pub flags: String,
}

/// The camera and the suffix of a file named `<...>__<CAM>__<digits><suffix>`.
fn split_name<'a>(name: &'a str, channel: &str) -> Option<&'a str> {
    let marker = format!("__{channel}__");
    let at = name.find(&marker)? + marker.len();
    let rest = &name[at..];
    let digits = rest.bytes().take_while(u8::is_ascii_digit).count();
    (digits > 0).then(|| &rest[digits..])
}

/// A suffix as a template part and the generation index in it: `_gen_3.jpg` -> (`_gen_{gen}.jpg`, 3).
fn suffix_template(suffix: &str) -> (String, Option<u32>) {
    for sep in ["_gen_", "_gen"] {
        if let Some(rest) = suffix.strip_prefix(sep) {
            let digits = rest.bytes().take_while(u8::is_ascii_digit).count();
            if let (true, Ok(k)) = (digits > 0, rest[..digits].parse::<u32>()) {
                return (format!("{sep}{{gen}}{}", &rest[digits..]), Some(k));
            }
        }
    }
    (suffix.to_owned(), None)
}

fn list(dir: &Path) -> Result<Vec<(String, PathBuf)>, InspectError> {
    let entries = std::fs::read_dir(dir).map_err(|source| InspectError::List { path: dir.to_owned(), source })?;
    let mut out: Vec<(String, PathBuf)> = entries
        .take(MAX_LISTED)
        .filter_map(Result::ok)
        .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
        .filter_map(|e| Some((e.file_name().into_string().ok()?, e.path())))
        .collect();
    out.sort();
    Ok(out)
}

/// Inspects `root`, decoding `per_camera` images of each camera.
pub fn inspect(root: &Path, per_camera: usize) -> Result<WorldReport, InspectError> {
    if !(1..=MAX_IMAGES_PER_CAMERA).contains(&per_camera) {
        return Err(InspectError::Images(per_camera));
    }
    if !root.is_dir() {
        return Err(InspectError::NotADirectory(root.to_owned()));
    }
    let has_cameras = |d: &Path| CAMERAS.iter().any(|c| d.join(c).is_dir());
    let (base, prefix) = if has_cameras(&root.join("samples")) && !has_cameras(root) {
        (root.join("samples"), "samples/")
    } else {
        (root.to_owned(), "")
    };
    let cameras: Vec<&str> = CAMERAS.iter().copied().filter(|c| base.join(c).is_dir()).collect();
    if cameras.is_empty() {
        return Err(InspectError::NoCameras(root.to_owned()));
    }
    // Per suffix template: files, generations, and the first files of each camera to read.
    let mut suffixes: BTreeMap<String, (usize, Vec<u32>, Vec<PathBuf>)> = BTreeMap::new();
    let mut other_files = 0;
    for channel in &cameras {
        let mut taken: BTreeMap<String, usize> = BTreeMap::new();
        for (name, path) in list(&base.join(channel))? {
            let Some(suffix) = split_name(&name, channel) else {
                other_files += 1;
                continue;
            };
            let (template, generation) = suffix_template(suffix);
            let entry = suffixes.entry(template.clone()).or_default();
            entry.0 += 1;
            if let Some(k) = generation.filter(|k| !entry.1.contains(k)) {
                entry.1.push(k);
            }
            let n = taken.entry(template).or_default();
            if *n < per_camera {
                entry.2.push(path);
                *n += 1;
            }
        }
    }
    let (suffix, (files, mut generations, to_read)) =
        suffixes.into_iter().max_by_key(|(_, (n, ..))| *n).ok_or_else(|| InspectError::NoImages(root.to_owned()))?;
    generations.sort_unstable();
    let template = format!("{prefix}{{camera}}/{{basename}}{suffix}");
    let presets = crate::world::PRESETS
        .iter()
        .filter(|p| p.template == template || p.samples_template == Some(template.as_str()))
        .map(|p| p.name)
        .collect();
    let layout = Layout {
        template,
        cameras: cameras.iter().map(|c| (*c).to_owned()).collect(),
        files,
        other_files,
        generations,
        presets,
    };

    let mut sizes: BTreeMap<(u32, u32), usize> = BTreeMap::new();
    let mut bars: Vec<((u32, u32), Bars)> = Vec::new();
    let mut unreadable = Vec::new();
    for path in to_read {
        match crate::jpeg::open(&path) {
            Ok(img) => {
                let img = img.to_rgb8();
                *sizes.entry(img.dimensions()).or_default() += 1;
                bars.push((img.dimensions(), find_bars(&img)));
            }
            Err(_) => unreadable.push(path),
        }
    }
    let mut sizes: Vec<SizeCount> =
        sizes.into_iter().map(|((width, height), images)| SizeCount { width, height, images }).collect();
    sizes.sort_by_key(|s| std::cmp::Reverse(s.images));
    let size = sizes.first().map(|s| (s.width, s.height));
    // The bars of the images of the most common size.
    let of_size: Vec<Bars> = bars.iter().filter(|(d, _)| Some(*d) == size).map(|(_, b)| *b).collect();
    let summary = summarize(&of_size);
    let fitting = size
        .map_or_else(Vec::new, |s| presets_fitting(summary.padding, summary.colour, s, Some(layout.template.as_str())));
    let own = fitting.iter().find(|p| layout.presets.contains(&p.name)).copied();
    let (preset, geometry, flags) = match (own, fitting.first(), size) {
        (Some(p), _, _) => (Some(p.name), p.geometry.spec(), format!("--world {}", p.name)),
        (None, Some(p), _) => (None, p.geometry.spec(), format!("--world {} --layout '{}'", p.name, layout.template)),
        (None, None, s) => {
            let g = geometry_for_bars(summary.padding, s.unwrap_or((0, 0))).spec();
            let flags = format!("--world NAME --layout '{}' --geometry {g}", layout.template);
            (None, g, flags)
        }
    };
    Ok(WorldReport { root: root.to_owned(), layout, sizes, unreadable, bars: summary, preset, geometry, flags })
}

fn summarize(bars: &[Bars]) -> BarsSummary {
    let median = |mut v: Vec<u32>| {
        v.sort_unstable();
        v.get(v.len().saturating_sub(1) / 2).copied().unwrap_or(0)
    };
    let edge = |e: usize| median(bars.iter().map(|b| b.padding.edges()[e]).collect());
    let [left, top, right, bottom] = [0, 1, 2, 3].map(edge);
    let mut colours: Vec<[u8; 3]> = bars.iter().filter_map(|b| b.colour).collect();
    colours.sort_unstable();
    BarsSummary {
        padding: Padding { left, top, right, bottom },
        colour: colours.get(colours.len().saturating_sub(1) / 2).copied(),
        images_with_bars: bars.iter().filter(|b| b.padding != Padding::NONE).count(),
    }
}

impl WorldReport {
    /// The report as text, one fact a line.
    pub fn render(&self) -> String {
        let l = &self.layout;
        let layout_of =
            if l.presets.is_empty() { String::new() } else { format!(" (file names of {})", l.presets.join(", ")) };
        let gens = if l.generations.is_empty() {
            String::new()
        } else {
            format!(", generations {}", l.generations.iter().map(ToString::to_string).collect::<Vec<_>>().join(","))
        };
        let others = if l.other_files > 0 { format!(", {} other files", l.other_files) } else { String::new() };
        let sizes: Vec<String> =
            self.sizes.iter().map(|s| format!("{}x{} ({})", s.width, s.height, s.images)).collect();
        let read: usize = self.sizes.iter().map(|s| s.images).sum();
        let colour = self.bars.colour.map_or_else(String::new, |c| format!(", colour {c:?}"));
        let mut text = format!(
            "world root  {}\nlayout      <root>/{}{layout_of}\ncameras     {} ({} files{gens}{others})\nimage size  {} of {read} read\nbars        {}{colour} (in {} of {read})\n",
            self.root.display(),
            l.template,
            l.cameras.join(" "),
            l.files,
            sizes.join(", "),
            self.bars.padding.describe(),
            self.bars.images_with_bars,
        );
        if let Some(first) = self.unreadable.first() {
            let _ = writeln!(text, "unreadable  {} images, e.g. {}", self.unreadable.len(), first.display());
        }
        let _ = match self.preset {
            Some(p) => writeln!(text, "fits        --world {p}  (geometry {})", self.geometry),
            None => writeln!(text, "fits        {}  (no preset has these file names, size and bars)", self.flags),
        };
        text
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_names_give_the_layout_and_the_generation_index() {
        let stem = "n008-2018-08-01-15-16-36-0400__CAM_FRONT__1533151603512404";
        assert_eq!(split_name(&format!("{stem}_gen_0.jpg"), "CAM_FRONT"), Some("_gen_0.jpg"));
        assert_eq!(split_name(&format!("{stem}.png"), "CAM_FRONT"), Some(".png"));
        assert_eq!(split_name(&format!("{stem}.png"), "CAM_BACK"), None);
        assert_eq!(split_name("thumbs.db", "CAM_FRONT"), None);
        assert_eq!(suffix_template("_gen_12.jpg"), ("_gen_{gen}.jpg".to_owned(), Some(12)));
        assert_eq!(suffix_template("_gen0.jpg"), ("_gen{gen}.jpg".to_owned(), Some(0)));
        assert_eq!(suffix_template(".png"), (".png".to_owned(), None));
        assert_eq!(suffix_template("_generated.png"), ("_generated.png".to_owned(), None));
    }
}
