//! `worlds/<world>/drift.json`: the ground truth of the fixture world's synthetic frames.
//!
//! The fixture generator renders every world-model frame from a *perturbed* copy of the static
//! world (the map layers and the scenery built along them; annotated boxes and the ego stay where
//! the tables put them). This file records the perturbation per frame, so tests can check that a
//! consistency score falls as the geometric error grows, without trusting the scorer to measure
//! the error itself.
//!
//! The perturbation of a frame is applied to static geometry in the global frame, in this order:
//! 1. the gross error edit (see [`GrossError`]), on the true map;
//! 2. the rigid motion [`DriftFrame::apply`]: a rotation by `rotation_deg` (counter-clockwise
//!    seen from above, i.e. about global +z) about `pivot`, then a translation by `shift_m`.
//!
//! `pivot` is the x, y of the sample's LIDAR_TOP key-frame ego pose (the BEV frame origin), so a
//! pure rotation leaves the road under the ego in place and swings the far road, as a world
//! model's orientation error does.
//!
//! Independently of the map, a frame may get an **object drift**: annotated objects it does not
//! draw ([`DriftFrame::objects_removed`]) and objects it draws where no box is
//! ([`DriftFrame::objects_added`]), the two ways a world model breaks its box conditioning.

use serde::{Deserialize, Serialize};

use crate::token::Token;

/// One world model's (or one of its variants') synthetic frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DriftFile {
    /// `perldiff`, `magicdrive` or `bevcontrol`.
    pub world: String,
    /// `default`, or the text condition of a variant root such as `night`.
    pub variant: String,
    /// The root of this world's images relative to the dataroot, e.g. `worlds/perldiff-night`.
    pub root: String,
    /// Height of the stored images in pixels.
    pub image_height: u32,
    /// Width of the stored images in pixels.
    pub image_width: u32,
    /// Standard deviation of the per-pixel generation noise, 8-bit units at the generation
    /// resolution; larger for worse world models.
    pub noise_sigma: f64,
    /// One entry per synthetic frame (one sample: all six cameras share the perturbation).
    pub frames: Vec<DriftFrame>,
}

/// The perturbation one synthetic frame was rendered with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DriftFrame {
    /// The sample whose six camera images this frame is.
    pub sample_token: Token,
    /// `scene.name` of that sample.
    pub scene_name: String,
    /// Rotation centre: the sample's LIDAR_TOP ego position (x, y), global frame, metres.
    pub pivot: [f64; 2],
    /// Translation applied after the rotation, global frame, metres.
    pub shift_m: [f64; 2],
    /// Rotation about `pivot`, degrees, counter-clockwise seen from above.
    pub rotation_deg: f64,
    /// A structural error on top of the rigid motion.
    pub gross_error: GrossError,
    /// The region of the gross error edit (global frame, true map, a closed ring without the
    /// repeated first point); empty when `gross_error` is `none`. See [`GrossError`].
    #[serde(default)]
    pub gross_region: Vec<[f64; 2]>,
    /// `wrong_junction` only: the phantom road drawn instead (a closed ring, global x, y),
    /// empty otherwise.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub phantom_road: Vec<[f64; 2]>,
    /// Annotated objects this frame does not draw: their `sample_annotation` tokens (a car
    /// removed). Absent from files written before object drift existed, which read as none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub objects_removed: Vec<Token>,
    /// Objects this frame draws where no annotation is (a car added), as boxes in the
    /// annotations' own terms.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub objects_added: Vec<AddedObject>,
}

/// An object a synthetic frame draws without an annotation, in `sample_annotation`'s terms: a
/// box standing on the ground, global frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AddedObject {
    /// The category it would be annotated with, e.g. `vehicle.car`.
    pub category: String,
    /// Box centre, metres (z is half the height: it stands on z = 0).
    pub translation: [f64; 3],
    /// `[width, length, height]`, metres.
    pub size: [f64; 3],
    /// Box-to-global rotation as a quaternion `[w, x, y, z]` (a yaw about +z).
    pub rotation: [f64; 4],
}

/// A structural error that no rigid motion explains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GrossError {
    /// Only the rigid motion.
    None,
    /// The junction is drawn wrong: the road around the ego is missing as under `MissingRoad`
    /// and `phantom_road`, a straight road crossing the ego's path ahead, is drawn where the map
    /// has none, with no scenery standing on it.
    WrongJunction,
    /// Road surfaces (road segments, lanes and the markings on them) whose vertex centroid lies
    /// inside `gross_region` are not drawn: the road around the ego is missing.
    MissingRoad,
}

impl DriftFrame {
    /// Maps a true-map point (global x, y) to where this frame drew it.
    ///
    /// ```
    /// use nrseg_schemas::drift::{DriftFrame, GrossError};
    /// let f = DriftFrame {
    ///     sample_token: Default::default(),
    ///     scene_name: "scene-9001".into(),
    ///     pivot: [10.0, 0.0],
    ///     shift_m: [1.0, 0.0],
    ///     rotation_deg: 90.0,
    ///     gross_error: GrossError::None,
    ///     gross_region: vec![],
    ///     phantom_road: vec![],
    ///     objects_removed: vec![],
    ///     objects_added: vec![],
    /// };
    /// let p = f.apply([20.0, 0.0]);
    /// assert!((p[0] - 11.0).abs() < 1e-9 && (p[1] - 10.0).abs() < 1e-9);
    /// ```
    pub fn apply(&self, p: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.rotation_deg.to_radians().sin_cos();
        let d = [p[0] - self.pivot[0], p[1] - self.pivot[1]];
        [self.pivot[0] + c * d[0] - s * d[1] + self.shift_m[0], self.pivot[1] + s * d[0] + c * d[1] + self.shift_m[1]]
    }

    /// Whether the frame was rendered from the true map with every annotated object and no other
    /// (noise and resolution are its only differences from the real images).
    pub fn is_exact(&self) -> bool {
        self.is_map_exact() && !self.has_object_drift()
    }

    /// Whether the map (and the scenery along it) is drawn where it is: no rigid motion and no
    /// gross error, whatever happened to the objects.
    pub fn is_map_exact(&self) -> bool {
        self.shift_m == [0.0, 0.0] && self.rotation_deg == 0.0 && self.gross_error == GrossError::None
    }

    /// Whether an annotated object is missing or an unannotated one is drawn.
    pub fn has_object_drift(&self) -> bool {
        !self.objects_removed.is_empty() || !self.objects_added.is_empty()
    }

    /// Length of the translation, metres.
    pub fn shift_norm(&self) -> f64 {
        self.shift_m[0].hypot(self.shift_m[1])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gross_errors_are_snake_case_on_disk() {
        assert_eq!(serde_json::to_string(&GrossError::WrongJunction).unwrap(), "\"wrong_junction\"");
        let g: GrossError = serde_json::from_str("\"missing_road\"").unwrap();
        assert_eq!(g, GrossError::MissingRoad);
    }

    #[test]
    fn the_pivot_is_a_fixed_point_of_a_pure_rotation() {
        let f = DriftFrame {
            sample_token: Token(1),
            scene_name: "scene-9002".into(),
            pivot: [3.0, -4.0],
            shift_m: [0.0, 0.0],
            rotation_deg: 37.0,
            gross_error: GrossError::None,
            gross_region: vec![],
            phantom_road: vec![],
            objects_removed: vec![],
            objects_added: vec![],
        };
        let p = f.apply(f.pivot);
        assert!((p[0] - 3.0).abs() < 1e-12 && (p[1] + 4.0).abs() < 1e-12);
        assert!(!f.is_exact());
    }

    #[test]
    fn an_object_drift_makes_a_frame_inexact_but_leaves_its_map_exact_and_older_files_have_none() {
        let old = r#"{"sample_token": "0000000000000000000000000000000a", "scene_name": "scene-9002",
            "pivot": [0.0, 0.0], "shift_m": [0.0, 0.0], "rotation_deg": 0.0, "gross_error": "none"}"#;
        let mut f: DriftFrame = serde_json::from_str(old).unwrap();
        assert!(f.is_exact() && !f.has_object_drift());
        f.objects_removed.push(Token(7));
        assert!(!f.is_exact() && f.is_map_exact() && f.has_object_drift());
        // Frames without object drift write no object fields, as before.
        f.objects_removed.clear();
        assert!(!serde_json::to_string(&f).unwrap().contains("objects_"));
    }
}
