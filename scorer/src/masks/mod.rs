//! The reference masks of PGCM (paper, section "Perspective-Geometry Consistency Metric"):
//! M_o, the BEV road labels projected into a camera; M_c, the 3D boxes projected; and
//! M_r = M_o AND NOT M_c.
//!
//! M_o is computed exactly per pixel: the ray through the pixel centre is intersected with the
//! ground plane z = 0 (global frame, where the map lies) and the point is looked up in the
//! labels, so there are no holes or aliasing from splatting cells forward. Pixels whose ray
//! does not reach the ground (above the horizon) or lands outside the label range are not road.
//! The labels are the road polygons themselves when the map is at hand ([`road_vector`]), or a
//! label raster for precomputed labels ([`road_raster`]).

pub mod boxes;
pub mod road_raster;
pub mod road_vector;

use crate::bev::vector::RoadPolygons;
use crate::bev::{BevClass, BevLabels};
use crate::frame::Box3;
use crate::geometry::GroundPose;
use crate::geometry::camera::Camera;

/// What M_o is computed from.
#[derive(Debug, Clone, PartialEq)]
pub enum RoadLabels {
    /// The road polygons of the sample in its BEV frame (exact).
    Vector(RoadPolygons),
    /// A label raster; the road is the cells with any of `road_bits`.
    Raster {
        /// The labels.
        labels: BevLabels,
        /// Bits of the road classes.
        road_bits: u8,
    },
}

/// A binary image mask, one byte (0 or 1) per pixel, row-major.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mask {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// 0/1 per pixel.
    pub data: Vec<u8>,
}

impl Mask {
    /// An all-zero mask.
    pub fn empty(width: u32, height: u32) -> Self {
        Mask { width, height, data: vec![0; width as usize * height as usize] }
    }

    /// The pixels of a trainId map (`train_ids`, one per pixel, row-major) whose id is one of
    /// `classes`: M_s is the road's, the object consistency uses the vehicles', persons' and
    /// sidewalk's.
    ///
    /// ```
    /// use pgcm::masks::Mask;
    /// assert_eq!(Mask::from_train_ids(3, 1, &[0, 13, 1], &[13, 14]).data, vec![0, 1, 0]);
    /// ```
    pub fn from_train_ids(width: u32, height: u32, train_ids: &[u8], classes: &[u8]) -> Self {
        Mask { width, height, data: train_ids.iter().map(|t| u8::from(classes.contains(t))).collect() }
    }

    /// Number of set pixels.
    pub fn count(&self) -> u64 {
        self.data.iter().map(|&b| u64::from(b)).sum()
    }

    /// The mask with every pixel outside `region` cleared (a world's padding is in no mask).
    ///
    /// ```
    /// use pgcm::masks::Mask;
    /// let m = Mask { width: 3, height: 2, data: vec![1; 6] };
    /// assert_eq!(m.clipped((1, 3, 1, 2)).data, vec![0, 0, 0, 0, 1, 1]);
    /// ```
    pub fn clipped(mut self, region: Region) -> Self {
        for (i, px) in self.data.iter_mut().enumerate() {
            if !region_contains(region, self.width, i) {
                *px = 0;
            }
        }
        self
    }

    /// The mask as a grey image, 255 where set.
    pub fn to_image(&self) -> image::GrayImage {
        image::GrayImage::from_raw(self.width, self.height, self.data.iter().map(|&b| b * 255).collect())
            .expect("mask size")
    }
}

/// Which pixels of the camera image show the real frame; pixels outside (padding) are in no
/// mask. `(u0, u1, v0, v1)`, half-open.
pub type Region = (u32, u32, u32, u32);

/// Whether pixel `i` of a row-major image `width` pixels wide lies in `region`.
///
/// ```
/// assert!(pgcm::masks::region_contains((1, 3, 0, 1), 4, 2) && !pgcm::masks::region_contains((1, 3, 0, 1), 4, 4));
/// ```
pub fn region_contains((u0, u1, v0, v1): Region, width: u32, i: usize) -> bool {
    let (u, v) = ((i % width as usize) as u32, (i / width as usize) as u32);
    (u0..u1).contains(&u) && (v0..v1).contains(&v)
}

/// The three reference masks of one camera.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CameraMasks {
    /// Projected road labels.
    pub mo: Mask,
    /// Projected boxes.
    pub mc: Mask,
    /// `M_o AND NOT M_c`.
    pub mr: Mask,
}

/// Settings of the reference masks, recorded with every output.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MaskSettings {
    /// BEV classes that count as road in M_o (default: drivable).
    pub road_classes: Vec<BevClass>,
    /// Box corners closer to the image plane than this (metres of depth) are clipped.
    pub near_m: f64,
}

impl Default for MaskSettings {
    fn default() -> Self {
        MaskSettings { road_classes: vec![BevClass::Drivable], near_m: 0.1 }
    }
}

/// Farthest near plane a recorded setting may put the box clipping at, metres.
pub const MAX_NEAR_M: f64 = 10.0;

impl MaskSettings {
    /// Checks settings read back from a file: at least one road class, a near plane of more
    /// than 0 and at most [`MAX_NEAR_M`] metres.
    pub fn check(&self) -> Result<(), String> {
        if self.road_classes.is_empty() {
            return Err("no road class: M_o would be empty in every camera".to_owned());
        }
        let n = self.near_m;
        if !(n > 0.0 && n <= MAX_NEAR_M) {
            return Err(format!("near plane {n} m: must be more than 0 and at most {MAX_NEAR_M} m"));
        }
        Ok(())
    }

    /// The label bits of the road classes.
    pub fn road_bits(&self) -> u8 {
        self.road_classes.iter().fold(0, |b, c| b | c.bit())
    }
}

/// M_o, M_c and M_r of one camera.
pub fn camera_masks(
    camera: &Camera,
    bev: &GroundPose,
    road: &RoadLabels,
    boxes: &[Box3],
    settings: &MaskSettings,
    region: Region,
) -> CameraMasks {
    let mo = road_mask(camera, bev, road, region);
    let mc = boxes::box_mask(camera, boxes, settings.near_m, region);
    let mr = without(&mo, &mc);
    CameraMasks { mo, mc, mr }
}

/// M_o of one camera from either form of the labels.
pub fn road_mask(camera: &Camera, bev: &GroundPose, road: &RoadLabels, region: Region) -> Mask {
    match road {
        RoadLabels::Vector(p) => road_vector::road_mask_vector(camera, bev, p, region),
        RoadLabels::Raster { labels, road_bits } => road_raster::road_mask(camera, bev, labels, *road_bits, region),
    }
}

/// `a AND NOT b` (M_r from M_o and M_c).
pub fn without(a: &Mask, b: &Mask) -> Mask {
    Mask { width: a.width, height: a.height, data: a.data.iter().zip(&b.data).map(|(&x, &y)| x & (1 - y)).collect() }
}
