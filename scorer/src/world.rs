//! World-model adapters: where a world model writes the image of each camera of each sample,
//! and how that image's pixels relate to the real camera's (FACTS.md section 3).
//!
//! A world is a root directory, a file-name template and an image geometry. [`PRESETS`] cover
//! the published layouts and resolutions (each citing the code it follows, docs/scoring.md); any
//! other model is a template with the placeholders `{root}`, `{camera}`, `{basename}` (the real
//! sample_data file name without extension) and `{gen}` (the generation index).

use std::path::{Path, PathBuf};

pub use crate::world_geometry::{ImageGeometry, REAL_HEIGHT, REAL_WIDTH};

/// Errors building a world adapter.
#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    /// The name is no preset and no layout was given.
    #[error("unknown world `{0}`: use one of {known}, or give --layout TEMPLATE for another model", known = preset_names())]
    Unknown(String),
    /// The template has no `{basename}`, so every sample of a camera would read one file.
    #[error(
        "layout template `{0}` has no {{basename}}: every sample would read the same file (the real image's file stem \
         names the sample and its camera; {{camera}} is optional)"
    )]
    NoBasename(String),
    /// The template names a placeholder that does not exist.
    #[error(
        "layout template `{template}` has unknown placeholder `{{{placeholder}}}` (known: root, camera, basename, gen)"
    )]
    BadTemplate {
        /// The template.
        template: String,
        /// The placeholder found.
        placeholder: String,
    },
    /// The template leads out of its root: a `..` part, an absolute path, or `{root}` glued to
    /// a name (a sibling of the root).
    #[error("layout template `{template}` leads out of the world root ({reason}): keep every file below the root")]
    EscapingTemplate {
        /// The template.
        template: String,
        /// How it leads out.
        reason: &'static str,
    },
    /// A world read back from a manifest is not one the flags can describe.
    #[error("world `{world}`: {reason}")]
    Recorded {
        /// The world name.
        world: String,
        /// What is wrong.
        reason: String,
    },
    /// `--variant all` found no root of the world.
    #[error("--variant all: neither {base} nor any `<that name>-<variant>` directory beside it exists")]
    NoVariants {
        /// The default variant's root.
        base: PathBuf,
    },
    /// The world's root directory does not exist.
    #[error("world `{world}`: root directory {root} does not exist")]
    MissingRoot {
        /// The world name.
        world: String,
        /// The directory.
        root: PathBuf,
    },
}

/// One world model's output on disk.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct World {
    /// Name recorded in manifests, e.g. `perldiff`.
    pub name: String,
    /// Variant such as `night` or `rain`; empty for the default generation.
    pub variant: String,
    /// Directory the template is relative to.
    pub root: PathBuf,
    /// File-name template.
    pub template: String,
    /// Generation index substituted for `{gen}`.
    pub generation: u32,
    /// Image geometry.
    pub geometry: ImageGeometry,
}

/// A published world model's output as its own code writes it: the `--world` presets.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Preset {
    /// The `--world` name.
    pub name: &'static str,
    /// Where its generation code writes each camera's image, under the root.
    pub template: &'static str,
    /// Where the images are when `<root>/samples/` exists: MagicDrive's pre-generated download
    /// and NRSeg's copy have that level, its own script does not.
    pub samples_template: Option<&'static str>,
    /// The layout in words, for the log and the manifest's `pgcm.world_layout`.
    pub layout: &'static str,
    /// The image geometry (docs/scoring.md cites the config lines of each).
    pub geometry: ImageGeometry,
    /// The colour its saving code pads with, where it pads: black for MagicDrive (PIL images
    /// padded with 0), mid grey for MagicDrive-V2 (the [-1, 1] tensor padded with 0 and saved by
    /// torchvision's `save_image`, 0 -> 128).
    pub bar_colour: Option<[u8; 3]>,
    /// Where NRSeg's release keeps its Mask2Former trainId maps (FACTS.md section 4), as a
    /// `--masks` template.
    pub nrseg_masks: Option<&'static str>,
}

/// MagicDrive's generation script's file names (`val_set_gen.py`: `<CAM>/<stem>_gen_<k>.jpg`).
const MAGICDRIVE_FILES: &str = "{camera}/{basename}_gen_{gen}.jpg";
/// The same one `samples/` level down.
const MAGICDRIVE_SAMPLES: &str = "samples/{camera}/{basename}_gen_{gen}.jpg";
const MAGICDRIVE_LAYOUT: &str =
    "<root>/<CAM>/ (MagicDrive's generation script, perception/data_prepare/val_set_gen.py)";
const MAGICDRIVE_MASKS: &str = "{root}/new_semantic_mask_mask2former/{camera}/{basename}_gen_{gen}.jpg";
const BLACK: [u8; 3] = [0, 0, 0];

/// Every preset, in the order `--world` lists them.
pub const PRESETS: [Preset; 7] = [
    Preset {
        name: "perldiff",
        template: "samples/{camera}/{basename}.png",
        samples_template: None,
        layout: "<root>/samples/<CAM>/",
        geometry: ImageGeometry::PERLDIFF,
        bar_colour: None,
        nrseg_masks: Some("{root}/new_nuscenes_semanti_mask_mask2former/{camera}/{basename}.png"),
    },
    Preset {
        name: "magicdrive",
        template: MAGICDRIVE_FILES,
        samples_template: Some(MAGICDRIVE_SAMPLES),
        layout: MAGICDRIVE_LAYOUT,
        geometry: ImageGeometry::MAGICDRIVE,
        bar_colour: Some(BLACK),
        nrseg_masks: Some(MAGICDRIVE_MASKS),
    },
    Preset {
        name: "magicdrive-272x736",
        template: MAGICDRIVE_FILES,
        samples_template: Some(MAGICDRIVE_SAMPLES),
        layout: MAGICDRIVE_LAYOUT,
        geometry: ImageGeometry::MAGICDRIVE_272X736,
        bar_colour: Some(BLACK),
        nrseg_masks: None,
    },
    Preset {
        name: "magicdrive-424x800",
        template: MAGICDRIVE_FILES,
        samples_template: Some(MAGICDRIVE_SAMPLES),
        layout: MAGICDRIVE_LAYOUT,
        geometry: ImageGeometry::MAGICDRIVE_424X800,
        bar_colour: Some(BLACK),
        nrseg_masks: None,
    },
    Preset {
        name: "magicdrive-v2",
        template: "{camera}/{basename}_gen{gen}.jpg",
        samples_template: None,
        layout: "<root>/<CAM>/<stem>_gen<k>.jpg (MagicDrive-V2's scripts/test_magicdrive.py, save_mode image_filename; \
                 the root is <exp_dir>/generation/gen_video)",
        geometry: ImageGeometry::MAGICDRIVE_424X800,
        bar_colour: Some([128, 128, 128]),
        nrseg_masks: None,
    },
    Preset {
        name: "syntheocc",
        template: "{camera}/{basename}.jpg",
        samples_template: None,
        layout: "<root>/<CAM>/<stem>.jpg (SyntheOcc's infer.py, the root its --save_img_path)",
        geometry: ImageGeometry::REAL_SIZE,
        bar_colour: None,
        nrseg_masks: None,
    },
    Preset {
        name: "bevcontrol",
        template: "samples/{camera}/{basename}.png",
        samples_template: None,
        layout: "<root>/samples/<CAM>/",
        geometry: ImageGeometry::PERLDIFF,
        bar_colour: None,
        nrseg_masks: Some("{root}/nuscenes_semanti_mask_mask2former/{camera}/{basename}.png"),
    },
];

/// The preset called `name`.
pub fn preset(name: &str) -> Option<&'static Preset> {
    PRESETS.iter().find(|p| p.name == name)
}

/// The preset names, comma-separated (for messages).
pub fn preset_names() -> String {
    PRESETS.iter().map(|p| p.name).chain([REAL_WORLD]).collect::<Vec<_>>().join(", ")
}

const PLACEHOLDERS: [&str; 4] = ["root", "camera", "basename", "gen"];

/// The `--variant` naming every variant of a world (no variant directory may be called that).
const ALL: &str = "all";
/// The world of the real nuScenes images themselves (`--world real`): every figure of a world
/// model has its real-image baseline by scoring it. Its root defaults to the dataroot.
pub const REAL_WORLD: &str = "real";
/// Where nuScenes keeps the camera images: `sample_data.filename` under the dataroot.
const REAL_TEMPLATE: &str = "samples/{camera}/{basename}.jpg";

impl World {
    /// A preset world ([`PRESETS`]) or, with `layout`, a custom one.
    ///
    /// A preset keeps its geometry under `layout` (only the file names change); a custom world
    /// has [`ImageGeometry::UNSTATED`] unless `geometry` states one. MagicDrive's files are
    /// looked for where its generation script writes them, `<root>/<CAM>/` (no `samples/`),
    /// unless `<root>/samples/` exists, as in its pre-generated download and NRSeg's copy: the
    /// only place this constructor looks at the disk.
    ///
    /// ```
    /// use pgcm::world::World;
    /// let w = World::new("magicdrive", "", "/data/md".into(), None, None).unwrap();
    /// assert_eq!(
    ///     w.image_path("CAM_FRONT", "n008__CAM_FRONT__1533151603512404"),
    ///     std::path::PathBuf::from("/data/md/CAM_FRONT/n008__CAM_FRONT__1533151603512404_gen_0.jpg"),
    /// );
    /// let v2 = World::new("magicdrive-v2", "", "/out/generation/gen_video".into(), None, None).unwrap();
    /// assert!(v2.image_path("CAM_BACK", "b").ends_with("gen_video/CAM_BACK/b_gen0.jpg"));
    /// assert!(World::new("sora", "", "/x".into(), None, None).is_err());
    /// ```
    pub fn new(
        name: &str,
        variant: &str,
        root: PathBuf,
        layout: Option<&str>,
        geometry: Option<ImageGeometry>,
    ) -> Result<Self, WorldError> {
        let preset = if name == REAL_WORLD {
            Some((REAL_TEMPLATE.to_owned(), ImageGeometry::UNSTATED))
        } else {
            preset(name).map(|p| {
                let template = match p.samples_template {
                    Some(t) if root.join("samples").is_dir() => t,
                    _ => p.template,
                };
                (template.to_owned(), p.geometry)
            })
        };
        let (template, preset_geometry) = match (preset, layout) {
            (Some((_, g)), Some(t)) => (t.to_owned(), g),
            (None, Some(t)) => (t.to_owned(), ImageGeometry::UNSTATED),
            (Some(p), None) => p,
            (None, None) => return Err(WorldError::Unknown(name.to_owned())),
        };
        check_template(&template)?;
        Ok(World {
            name: name.to_owned(),
            variant: variant.to_owned(),
            root,
            template,
            generation: 0,
            geometry: geometry.unwrap_or(preset_geometry),
        })
    }

    /// This world's preset, if its name is one.
    pub fn preset(&self) -> Option<&'static Preset> {
        preset(&self.name)
    }

    /// Which of a preset's layouts the template is, in words, for the log and the manifest's
    /// `pgcm.world_layout`; `None` for a custom layout.
    pub fn layout_source(&self) -> Option<&'static str> {
        if (self.name.as_str(), self.template.as_str()) == (REAL_WORLD, REAL_TEMPLATE) {
            return Some("<root>/samples/<CAM>/<basename>.jpg (the real nuScenes images)");
        }
        let p = self.preset()?;
        if self.template == p.template {
            Some(p.layout)
        } else if p.samples_template == Some(self.template.as_str()) {
            Some("<root>/samples/<CAM>/ (MagicDrive's pre-generated download or NRSeg's copy)")
        } else {
            None
        }
    }

    /// Where NRSeg's release keeps this world's Mask2Former trainId maps (FACTS.md section 4),
    /// as a `--masks` template; `None` for a world NRSeg did not use.
    ///
    /// ```
    /// use pgcm::world::World;
    /// let b = World::new("bevcontrol", "", "/b".into(), None, None).unwrap();
    /// assert_eq!(b.nrseg_masks().unwrap(), "{root}/nuscenes_semanti_mask_mask2former/{camera}/{basename}.png");
    /// ```
    pub fn nrseg_masks(&self) -> Option<&'static str> {
        self.preset()?.nrseg_masks
    }

    /// The default root of a world under a dataroot: `<dataroot>/worlds/<name>[-<variant>]`
    /// (variants live in sibling roots, as PerLDiff's text-conditioned generations do); the
    /// dataroot itself for [`REAL_WORLD`].
    pub fn default_root(dataroot: &Path, name: &str, variant: &str) -> PathBuf {
        if (name, variant) == (REAL_WORLD, "") {
            return dataroot.to_path_buf();
        }
        let dir = if variant.is_empty() { name.to_owned() } else { format!("{name}-{variant}") };
        dataroot.join("worlds").join(dir)
    }

    /// Every variant root beside `base` (a world's default-variant root, which need not exist
    /// itself): `base` and its siblings named `<base>-<variant>`, as `(variant, root)` with the
    /// default variant (`""`) first and the others by name. What `--variant all` scores. A
    /// sibling named as a preset (`magicdrive-272x736` beside `magicdrive`) is that preset's
    /// root, not a variant.
    ///
    /// ```
    /// use pgcm::world::World;
    /// let d = tempfile::tempdir().unwrap();
    /// for v in ["perldiff", "perldiff-rain", "perldiff-night", "magicdrive", "magicdrive-272x736", "magicdrive-dusk"] {
    ///     std::fs::create_dir(d.path().join(v)).unwrap();
    /// }
    /// let found = World::variant_roots(&d.path().join("perldiff")).unwrap();
    /// let variants: Vec<&str> = found.iter().map(|(v, _)| v.as_str()).collect();
    /// assert_eq!(variants, ["", "night", "rain"]);
    /// let found = World::variant_roots(&d.path().join("magicdrive")).unwrap();
    /// assert_eq!(found.iter().map(|(v, _)| v.as_str()).collect::<Vec<_>>(), ["", "dusk"]);
    /// ```
    pub fn variant_roots(base: &Path) -> Result<Vec<(String, PathBuf)>, WorldError> {
        let missing = || WorldError::NoVariants { base: base.to_path_buf() };
        let (Some(parent), Some(stem)) = (base.parent(), base.file_name().and_then(|n| n.to_str())) else {
            return Err(missing());
        };
        let parent = if parent.as_os_str().is_empty() { Path::new(".") } else { parent };
        let prefix = format!("{stem}-");
        let entries = std::fs::read_dir(parent).map_err(|_| missing())?;
        let mut found: Vec<(String, PathBuf)> = Vec::new();
        for e in entries.filter_map(Result::ok).filter(|e| e.path().is_dir()) {
            let name = match e.file_name().into_string() {
                Ok(name) => name,
                Err(raw) => {
                    if raw.to_string_lossy().starts_with(&prefix) {
                        tracing::warn!(
                            "--variant all: skipping {}: its name is not UTF-8, which a manifest's variant column \
                             cannot hold",
                            e.path().display()
                        );
                    }
                    continue;
                }
            };
            if name == stem {
                found.push((String::new(), base.with_file_name(&name)));
                continue;
            }
            // `magicdrive-272x736` beside `magicdrive` is another preset's root, not a variant.
            if preset(&name).is_some() {
                continue;
            }
            let Some(variant) = name.strip_prefix(&prefix) else { continue };
            // Names that would read as another variant, or as the default one.
            let why = match variant {
                "" => Some("it names no variant after the `-`"),
                ALL => Some("its variant `all` is what --variant all itself is called"),
                _ => None,
            };
            if let Some(why) = why {
                tracing::warn!("--variant all: skipping {}: {why}", e.path().display());
                continue;
            }
            found.push((variant.to_owned(), base.with_file_name(&name)));
        }
        found.sort();
        if found.is_empty() {
            return Err(missing());
        }
        Ok(found)
    }

    /// Checks a world read back from a manifest (`pgcm.world`) as the flags that make one are
    /// checked: its template ([`World::new`]'s rules) and its geometry (one `--geometry` can
    /// state, [`ImageGeometry::check_recorded`]).
    ///
    /// ```
    /// use pgcm::world::World;
    /// let mut w = World::new("perldiff", "", "/w/perldiff".into(), None, None).unwrap();
    /// assert!(w.check_recorded().is_ok());
    /// w.template = "{root}/../../{basename}.jpg".into();
    /// assert!(w.check_recorded().unwrap_err().to_string().contains("leads out of the world root"));
    /// let mut v = World::new("perldiff", "night", "/w/perldiff-night".into(), None, None).unwrap();
    /// v.variant = "../evil".into();
    /// assert!(v.check_recorded().unwrap_err().to_string().contains("no plain directory name"));
    /// ```
    pub fn check_recorded(&self) -> Result<(), WorldError> {
        check_template(&self.template)?;
        let recorded = |reason: String| WorldError::Recorded { world: self.name.clone(), reason };
        for name in [&self.name, &self.variant] {
            nrseg_schemas::output::check_set_name(name).map_err(&recorded)?;
        }
        self.geometry.check_recorded().map_err(|e| recorded(e.to_string()))
    }

    /// Checks that the root exists.
    pub fn check_root(&self) -> Result<(), WorldError> {
        if self.root.is_dir() {
            Ok(())
        } else {
            Err(WorldError::MissingRoot { world: self.name.clone(), root: self.root.clone() })
        }
    }

    /// The synthetic image of `camera` for the real file stem `basename`.
    pub fn image_path(&self, camera: &str, basename: &str) -> PathBuf {
        let rel = self
            .template
            .replace("{camera}", camera)
            .replace("{basename}", basename)
            .replace("{gen}", &self.generation.to_string());
        match rel.strip_prefix("{root}") {
            Some(rest) => PathBuf::from(format!("{}{rest}", self.root.display())),
            None => self.root.join(rel),
        }
    }
}

/// The `pgcm.world` metadata of a run's worlds: the world itself (a JSON object) when the run
/// scored one, as every manifest before `--variant all` has it, and an array of the worlds when
/// it scored several variants.
///
/// ```
/// use pgcm::world::{World, worlds_from_metadata, worlds_metadata};
/// let p = World::new("perldiff", "", "/w/perldiff".into(), None, None).unwrap();
/// let n = World::new("perldiff", "night", "/w/perldiff-night".into(), None, None).unwrap();
/// assert!(worlds_metadata(std::slice::from_ref(&p)).starts_with('{'));
/// let both = worlds_metadata(&[p.clone(), n.clone()]);
/// assert_eq!(worlds_from_metadata(&both).unwrap(), [p, n]);
/// ```
pub fn worlds_metadata(worlds: &[World]) -> String {
    match worlds {
        [one] => serde_json::to_string(one),
        many => serde_json::to_string(many),
    }
    .expect("a world serializes")
}

/// Reads `pgcm.world` metadata in either of [`worlds_metadata`]'s forms.
pub fn worlds_from_metadata(value: &str) -> Result<Vec<World>, serde_json::Error> {
    // Told apart by the first character rather than an untagged enum, which would hide why a
    // world does not parse.
    if value.trim_start().starts_with('[') {
        serde_json::from_str(value)
    } else {
        serde_json::from_str(value).map(|w| vec![w])
    }
}

fn check_template(template: &str) -> Result<(), WorldError> {
    let mut rest = template;
    while let Some(start) = rest.find('{') {
        let Some(len) = rest[start..].find('}') else { break };
        let name = &rest[start + 1..start + len];
        if !PLACEHOLDERS.contains(&name) {
            return Err(WorldError::BadTemplate { template: template.to_owned(), placeholder: name.to_owned() });
        }
        rest = &rest[start + len + 1..];
    }
    if !template.contains("{basename}") {
        return Err(WorldError::NoBasename(template.to_owned()));
    }
    // Every file is read below the root: `{root}/../x` or `/etc/{basename}` would read where
    // the root does not say (the report copies what it reads into its page).
    let below = template.strip_prefix("{root}");
    let rel =
        PLACEHOLDERS.iter().fold(below.unwrap_or(template).to_owned(), |t, p| t.replace(&format!("{{{p}}}"), "x"));
    let path = Path::new(&rel);
    let reason = if below.is_some_and(|rest| !rest.is_empty() && !rest.starts_with('/')) {
        Some("`{root}` joined to a name is a sibling of the root; put a `/` after it")
    } else if path.components().any(|c| c == std::path::Component::ParentDir) {
        Some("a `..` part")
    } else if below.is_none() && path.has_root() {
        Some("an absolute path; start it with `{root}/` or make it relative")
    } else {
        None
    };
    match reason {
        Some(reason) => Err(WorldError::EscapingTemplate { template: template.to_owned(), reason }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn custom_layouts_expand_every_placeholder() {
        let mut w =
            World::new("mine", "rain", "/out".into(), Some("{root}/gen{gen}/{camera}-{basename}.webp"), None).unwrap();
        w.generation = 3;
        assert_eq!(w.image_path("CAM_BACK", "abc"), PathBuf::from("/out/gen3/CAM_BACK-abc.webp"));
        let err = World::new("mine", "", "/out".into(), Some("{root}/{cam}/{basename}.png"), None).unwrap_err();
        assert!(err.to_string().contains("{cam}"), "{err}");
        // Templates that read outside the root, each refused naming how.
        for (template, how) in [
            ("{root}/../x/{basename}.png", "`..`"),
            ("{camera}/../../{basename}.png", "`..`"),
            ("/etc/{basename}", "absolute"),
            ("{root}_x/{basename}.png", "sibling"),
        ] {
            let err = World::new("mine", "", "/out".into(), Some(template), None).unwrap_err().to_string();
            assert!(err.contains("leads out of the world root") && err.contains(how), "{template}: {err}");
        }
        for fine in ["{root}/a..b/{basename}.png", "{root}/{basename}", "samples/{camera}/{basename}.jpg"] {
            assert!(World::new("mine", "", "/out".into(), Some(fine), None).is_ok(), "{fine}");
        }
    }

    #[test]
    fn preset_geometries_check_the_image_size() {
        let p = World::new("perldiff", "", "/p".into(), None, None).unwrap();
        assert!(p.geometry.transform_for(384, 256).is_some());
        assert!(p.geometry.transform_for(400, 224).is_none());
        // A custom layout of a preset keeps the preset's geometry.
        let m = World::new("magicdrive", "", "/m".into(), Some("{camera}/{basename}.png"), None).unwrap();
        assert_eq!(m.geometry, ImageGeometry::MAGICDRIVE);
        // A custom world without a stated geometry takes the whole frame at the real aspect.
        let c = World::new("mine", "", "/c".into(), Some("{camera}/{basename}.png"), None).unwrap();
        assert_eq!(c.geometry.transform_for(800, 450).unwrap().sx, 0.5);
        assert!(c.geometry.transform_for(800, 440).is_none());
        assert_eq!(
            World::default_root(Path::new("/d"), "perldiff", "night"),
            PathBuf::from("/d/worlds/perldiff-night")
        );
        // The real images: the dataroot's own files, any size of the full frame.
        let real =
            World::new(REAL_WORLD, "", World::default_root(Path::new("/d"), REAL_WORLD, ""), None, None).unwrap();
        assert_eq!(
            real.image_path("CAM_BACK", "n__CAM_BACK__1"),
            PathBuf::from("/d/samples/CAM_BACK/n__CAM_BACK__1.jpg")
        );
        assert!(real.geometry.transform_for(1600, 900).is_some());
    }

    #[test]
    fn every_preset_geometry_is_a_string_a_user_could_have_written() {
        let mut names = Vec::new();
        for p in &PRESETS {
            assert_eq!(ImageGeometry::parse(&p.geometry.spec()).unwrap(), p.geometry, "{}", p.name);
            // A manifest recording the preset is read back by `report` and the trainer.
            p.geometry.check_recorded().unwrap();
            World::new(p.name, "", "/w".into(), None, None).unwrap().check_recorded().unwrap();
            if let Some(t) = p.samples_template {
                check_template(t).unwrap();
            }
            assert!(!names.contains(&p.name), "{} twice", p.name);
            World::new(REAL_WORLD, "", "/d".into(), None, None).unwrap().check_recorded().unwrap();
            names.push(p.name);
            check_template(p.template).unwrap();
            // Bars have a colour exactly where the geometry pads.
            assert_eq!(
                p.bar_colour.is_some(),
                p.geometry.padding() != crate::world_geometry::Padding::NONE,
                "{}",
                p.name
            );
        }
        let e = World::new("magicdrive-300x500", "", "/x".into(), None, None).unwrap_err().to_string();
        assert!(e.contains("magicdrive-272x736") && e.contains("syntheocc"), "{e}");
    }

    #[test]
    fn magicdrive_reads_the_samples_level_only_where_it_exists() {
        let dir = tempfile::tempdir().unwrap();
        let own = World::new("magicdrive", "", dir.path().to_owned(), None, None).unwrap();
        assert_eq!(own.image_path("CAM_BACK", "b"), dir.path().join("CAM_BACK/b_gen_0.jpg"));
        assert!(own.layout_source().unwrap().contains("val_set_gen.py"));
        std::fs::create_dir(dir.path().join("samples")).unwrap();
        let copy = World::new("magicdrive", "", dir.path().to_owned(), None, None).unwrap();
        assert_eq!(copy.image_path("CAM_BACK", "b"), dir.path().join("samples/CAM_BACK/b_gen_0.jpg"));
        assert!(copy.layout_source().unwrap().contains("NRSeg"));
    }
}
