//! World-model adapters: where a world model writes the image of each camera of each sample,
//! and how that image's pixels relate to the real camera's (FACTS.md section 3).
//!
//! A world is a root directory, a file-name template and an image geometry. Presets cover the
//! published layouts; any other model is a template with the placeholders `{root}`,
//! `{camera}`, `{basename}` (the real sample_data file name without extension) and `{gen}`
//! (the generation index).

use std::path::{Path, PathBuf};

use crate::geometry::camera::ImageTransform;

/// Native size of nuScenes camera images.
pub const REAL_WIDTH: u32 = 1600;
/// Native size of nuScenes camera images.
pub const REAL_HEIGHT: u32 = 900;

/// Errors building a world adapter.
#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    /// The name is no preset and no layout was given.
    #[error("unknown world `{0}`: use perldiff, magicdrive or bevcontrol, or give --layout TEMPLATE for another model")]
    Unknown(String),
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
    /// The world's root directory does not exist.
    #[error("world `{world}`: root directory {root} does not exist")]
    MissingRoot {
        /// The world name.
        world: String,
        /// The directory.
        root: PathBuf,
    },
}

/// How a world's image geometry relates to the real 1600x900 frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ImageGeometry {
    /// A fixed transform; images of any other size are errors.
    Fixed(ImageTransform),
    /// The whole frame resized to whatever size the file has.
    ResizeToFile,
}

impl ImageGeometry {
    /// The transform for an image of `width` x `height`, or `None` if the size is wrong.
    pub fn transform_for(&self, width: u32, height: u32) -> Option<ImageTransform> {
        match self {
            ImageGeometry::Fixed(t) => (t.width == width && t.height == height).then_some(*t),
            ImageGeometry::ResizeToFile => Some(ImageTransform::resize(REAL_WIDTH, REAL_HEIGHT, width, height)),
        }
    }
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

const PLACEHOLDERS: [&str; 4] = ["root", "camera", "basename", "gen"];

impl World {
    /// A preset world (`perldiff`, `magicdrive`, `bevcontrol`) or, with `layout`, a custom one.
    ///
    /// ```
    /// use pgcm::world::World;
    /// let w = World::new("magicdrive", "", "/data/md".into(), None, None).unwrap();
    /// assert_eq!(
    ///     w.image_path("CAM_FRONT", "n008__CAM_FRONT__1533151603512404"),
    ///     std::path::PathBuf::from("/data/md/samples/CAM_FRONT/n008__CAM_FRONT__1533151603512404_gen_0.jpg"),
    /// );
    /// assert!(World::new("sora", "", "/x".into(), None, None).is_err());
    /// ```
    pub fn new(
        name: &str,
        variant: &str,
        root: PathBuf,
        layout: Option<&str>,
        geometry: Option<ImageGeometry>,
    ) -> Result<Self, WorldError> {
        let (template, preset_geometry) = match (name, layout) {
            (_, Some(t)) => (t.to_owned(), ImageGeometry::ResizeToFile),
            ("perldiff", None) => (
                "samples/{camera}/{basename}.png".to_owned(),
                ImageGeometry::Fixed(ImageTransform::resize(REAL_WIDTH, REAL_HEIGHT, 384, 256)),
            ),
            ("magicdrive", None) => (
                "samples/{camera}/{basename}_gen_{gen}.jpg".to_owned(),
                ImageGeometry::Fixed(ImageTransform::resize_pad(REAL_WIDTH, REAL_HEIGHT, 1600, 896, 0, 4, 1600, 900)),
            ),
            ("bevcontrol", None) => ("samples/{camera}/{basename}.png".to_owned(), ImageGeometry::ResizeToFile),
            (other, None) => return Err(WorldError::Unknown(other.to_owned())),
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

    /// The default root of a world under a dataroot: `<dataroot>/worlds/<name>[-<variant>]`
    /// (variants live in sibling roots, as PerLDiff's text-conditioned generations do).
    pub fn default_root(dataroot: &Path, name: &str, variant: &str) -> PathBuf {
        let dir = if variant.is_empty() { name.to_owned() } else { format!("{name}-{variant}") };
        dataroot.join("worlds").join(dir)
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
    Ok(())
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
    }

    #[test]
    fn preset_geometries_check_the_image_size() {
        let p = World::new("perldiff", "", "/p".into(), None, None).unwrap();
        assert!(p.geometry.transform_for(384, 256).is_some());
        assert!(p.geometry.transform_for(400, 224).is_none());
        let b = World::new("bevcontrol", "", "/b".into(), None, None).unwrap();
        assert_eq!(b.geometry.transform_for(800, 450).unwrap().sx, 0.5);
        assert_eq!(
            World::default_root(Path::new("/d"), "perldiff", "night"),
            PathBuf::from("/d/worlds/perldiff-night")
        );
    }
}
