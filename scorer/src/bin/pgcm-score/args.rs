//! Argument groups shared by the subcommands.

use std::path::PathBuf;

use clap::Args;
use pgcm::bev::{BevClass, BevGrid, DrivableSource, LabelSettings, RasterRule, grid};
use pgcm::frame::CategoryFilter;
use pgcm::pipeline::stages::ScoreSettings;
use pgcm::reference::ReferenceSettings;
use pgcm::segment::{CITYSCAPES_CLASSES, CITYSCAPES_ROAD_IDS, Device, Postprocess, Preprocess, SegmenterOptions};
use pgcm::world::{ImageGeometry, World};

/// Which dataset to read.
#[derive(Debug, Args)]
pub struct DatasetArgs {
    /// nuScenes dataroot (holds `<version>/`, `samples/`, `maps/`).
    #[arg(long, env = "NUSCENES_DATAROOT", value_name = "DIR")]
    pub dataroot: PathBuf,
    /// Table directory under the dataroot.
    #[arg(long, default_value = "v1.0-trainval")]
    pub version: String,
}

/// How the reference masks are built.
#[derive(Debug, Args)]
pub struct ReferenceArgs {
    /// Half-width of the BEV label grid, metres (5 to 200).
    #[arg(long, default_value_t = 50.0, value_name = "M", value_parser = bev_range)]
    pub bev_range: f64,
    /// Cell size of the training label grid, metres (0.05 to 5).
    #[arg(long, default_value_t = 0.5, value_name = "M", value_parser = bev_resolution)]
    pub bev_resolution: f64,
    /// Map layers that make up the drivable class.
    #[arg(long, value_enum, default_value_t = DrivableSource::RoadSegmentLane)]
    pub drivable: DrivableSource,
    /// Which cells a map polygon or line fills in the BEV labels: `devkit` = nuscenes-devkit's
    /// `get_map_mask` (boundary cells included, 2-pixel dividers; what published BEV mIoU uses),
    /// `centre` = cells whose centre is inside.
    #[arg(long, value_enum, default_value_t = RasterRule::default())]
    pub raster: RasterRule,
    /// BEV classes counted as road in M_o (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "drivable", value_parser = parse_class)]
    pub road_classes: Vec<BevClass>,
    /// Annotation category prefixes that occlude in M_c (comma-separated; default: all).
    #[arg(long, value_delimiter = ',', value_name = "PREFIX")]
    pub box_categories: Vec<String>,
    /// Read labels from `<DIR>/<sample_token>.npy|png` instead of rasterizing the map.
    #[arg(long, value_name = "DIR")]
    pub labels: Option<PathBuf>,
}

/// Metres in `lo..=hi` (finite); the bounds ([`pgcm::bev::grid`]) keep the label grid between 2
/// and 8000 cells a side (0 or NaN scored every frame R 0, a range of 1e9 asked for an endless
/// grid).
fn metres(s: &str, lo: f64, hi: f64) -> Result<f64, String> {
    let v: f64 = s.trim().parse().map_err(|_| format!("`{s}` is not a number of metres"))?;
    if (lo..=hi).contains(&v) { Ok(v) } else { Err(format!("{v} m: must lie in {lo} to {hi} m")) }
}

fn bev_range(s: &str) -> Result<f64, String> {
    metres(s, grid::MIN_RANGE_M, grid::MAX_RANGE_M)
}

fn bev_resolution(s: &str) -> Result<f64, String> {
    metres(s, grid::MIN_RESOLUTION_M, grid::MAX_RESOLUTION_M)
}

fn parse_class(s: &str) -> Result<BevClass, String> {
    BevClass::from_name(s).ok_or_else(|| {
        let names: Vec<_> = BevClass::ALL.iter().map(|c| c.name()).collect();
        format!("unknown BEV class `{s}` (known: {})", names.join(", "))
    })
}

impl ReferenceArgs {
    /// The settings these flags describe.
    pub fn settings(&self) -> ReferenceSettings {
        let base = ReferenceSettings::default();
        let bev = LabelSettings {
            grid: BevGrid::square(self.bev_range, self.bev_resolution),
            drivable: self.drivable,
            raster: self.raster,
            ..base.bev
        };
        ReferenceSettings {
            bev,
            masks: pgcm::masks::MaskSettings { road_classes: self.road_classes.clone(), ..base.masks },
            boxes: CategoryFilter { prefixes: self.box_categories.clone() },
            labels_dir: self.labels.clone(),
        }
    }
}

/// Which world model's output to read.
#[derive(Debug, Args)]
pub struct WorldArgs {
    /// World model: perldiff, magicdrive, bevcontrol, or any name with --layout.
    #[arg(long, value_name = "NAME", value_parser = set_name)]
    pub world: Option<String>,
    /// Generation variant (e.g. night, rain); its default root is `<dataroot>/worlds/<world>-<variant>`.
    /// `all` scores every variant into one manifest: the root and each `<root>-<variant>`
    /// directory beside it.
    #[arg(long, default_value = "", value_parser = set_name)]
    pub variant: String,
    /// Root of the world's output (default `<dataroot>/worlds/<world>[-<variant>]`; with
    /// `--variant all`, the default variant's root, whose siblings are the other variants).
    #[arg(long, value_name = "DIR")]
    pub world_root: Option<PathBuf>,
    /// File template under the root for a custom world: {root}, {camera}, {basename}, {gen}.
    #[arg(long, value_name = "TEMPLATE")]
    pub layout: Option<String>,
    /// Generation index for `{gen}`.
    #[arg(long, default_value_t = 0)]
    pub generation: u32,
    /// How the files relate to the real 1600x900 frame: `full` (whole frame resized to any
    /// size), `pad-top=N` (N rows of padding on top), `crop=x,y,w,h` (the part of the real frame
    /// shown, real pixels), joined by `,` or `+` [default: the preset's; for a custom world the
    /// whole frame, its aspect ratio checked within 1 %].
    #[arg(long, value_name = "SPEC", value_parser = parse_geometry)]
    pub geometry: Option<ImageGeometry>,
}

/// A world or variant name ([`nrseg_schemas::output::check_set_name`]).
fn set_name(s: &str) -> Result<String, String> {
    nrseg_schemas::output::check_set_name(s).map(|()| s.to_owned())
}

fn parse_geometry(s: &str) -> Result<ImageGeometry, String> {
    ImageGeometry::parse(s).map_err(|e| e.to_string())
}

/// The `--variant` that scores every variant root of a world.
pub const ALL_VARIANTS: &str = "all";

impl WorldArgs {
    /// The worlds these flags name (one, or every variant with `--variant all`), if any.
    pub fn worlds(&self, dataroot: &std::path::Path) -> anyhow::Result<Option<Vec<World>>> {
        let Some(name) = &self.world else { return Ok(None) };
        let roots = if self.variant == ALL_VARIANTS {
            let base = self.world_root.clone().unwrap_or_else(|| World::default_root(dataroot, name, ""));
            World::variant_roots(&base)?
        } else {
            let root = self.world_root.clone().unwrap_or_else(|| World::default_root(dataroot, name, &self.variant));
            vec![(self.variant.clone(), root)]
        };
        let mut worlds = Vec::with_capacity(roots.len());
        for (variant, root) in roots {
            let mut w = World::new(name, &variant, root, self.layout.as_deref(), self.geometry)?;
            w.generation = self.generation;
            w.check_root()?;
            worlds.push(w);
        }
        Ok(Some(worlds))
    }

    /// The one world these flags name, if any, for commands that draw one world.
    pub fn world(&self, dataroot: &std::path::Path) -> anyhow::Result<Option<World>> {
        if self.variant == ALL_VARIANTS {
            anyhow::bail!("--variant all names every variant of a world; this command takes one (--variant NAME)");
        }
        Ok(self.worlds(dataroot)?.and_then(|ws| ws.into_iter().next()))
    }
}

/// `--preprocess`: which resizes turn an image into the network input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum PreprocessMode {
    /// NRSeg's: Pillow BICUBIC to 384x256, then detectron2's shortest edge 1024 (1536x1024).
    #[default]
    Nrseg,
    /// One Pillow-BILINEAR resize to --input-size.
    Direct,
}

/// How M_s is computed from a Mask2Former model (docs/segmentation.md).
#[derive(Debug, Args)]
pub struct SegmentationArgs {
    /// Image -> network input: `nrseg` (384x256 bicubic, then x4 bilinear: the network runs at
    /// 1536x1024, as NRSeg's did) or `direct` (one resize to --input-size).
    #[arg(long, value_enum, default_value_t = PreprocessMode::default())]
    pub preprocess: PreprocessMode,
    /// Network input WIDTHxHEIGHT with `--preprocess direct`.
    #[arg(long, value_parser = crate::parse_size, value_name = "WxH")]
    pub input_size: Option<(u32, u32)>,
    /// Query logits -> trainIds: `detectron2` (mask logits upsampled to the network input before
    /// the sigmoid, as NRSeg's detectron2 did) or `hf` (to 384x384 first, as HF transformers does).
    #[arg(long, value_enum, default_value_t = Postprocess::default())]
    pub postprocess: Postprocess,
    /// Classes of a non-Cityscapes model (needs --road-ids); without it the model must have the
    /// 19 Cityscapes trainIds.
    #[arg(long, value_name = "K")]
    pub num_classes: Option<usize>,
    /// Class ids that count as road in M_s (comma-separated; default: Cityscapes road, 0).
    #[arg(long, value_delimiter = ',', value_name = "IDS")]
    pub road_ids: Option<Vec<u8>>,
}

/// [`SegmentationArgs`], checked.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SegmentationSettings {
    /// Image -> network input.
    pub preprocess: Preprocess,
    /// Query logits -> trainIds.
    pub postprocess: Postprocess,
    /// The class count the model must have.
    pub classes: usize,
    /// Road class ids.
    pub road_ids: Vec<u8>,
}

impl SegmentationArgs {
    /// Checks the combination of flags (usage errors, exit 2).
    pub fn resolve(&self) -> anyhow::Result<SegmentationSettings> {
        let SegmentationArgs { preprocess, input_size, postprocess, num_classes, road_ids } = self;
        let preprocess = match (preprocess, input_size) {
            (PreprocessMode::Nrseg, None) => Preprocess::Nrseg,
            (PreprocessMode::Direct, Some(size)) => {
                ScoreSettings::check_input_size(*size).map_err(|e| anyhow::anyhow!(e))?;
                Preprocess::Direct { input_size: *size }
            }
            (PreprocessMode::Nrseg, Some(_)) => {
                anyhow::bail!("--input-size applies to --preprocess direct (nrseg always feeds the network 1536x1024)")
            }
            (PreprocessMode::Direct, None) => anyhow::bail!("--preprocess direct needs --input-size WIDTHxHEIGHT"),
        };
        let classes = match (num_classes, road_ids) {
            (Some(_), None) => anyhow::bail!(
                "--num-classes needs --road-ids: which classes of that label set are road (trainId 0 is road only in \
                 Cityscapes)"
            ),
            (Some(k), Some(_)) => *k,
            (None, _) => CITYSCAPES_CLASSES,
        };
        let road_ids = road_ids.clone().unwrap_or_else(|| CITYSCAPES_ROAD_IDS.to_vec());
        if let Some(bad) = road_ids.iter().find(|&&id| usize::from(id) >= classes) {
            anyhow::bail!("--road-ids {bad} is not a class of a {classes}-class model");
        }
        Ok(SegmentationSettings { preprocess, postprocess: *postprocess, classes, road_ids })
    }
}

impl SegmentationSettings {
    /// The segmenter options of these settings on `device` with `threads`.
    pub fn options(&self, device: Device, threads: usize) -> SegmenterOptions {
        SegmenterOptions { device, threads, preprocess: self.preprocess, classes: self.classes }
    }
}
