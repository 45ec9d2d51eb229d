//! Rigid transforms and camera models in the nuScenes conventions.
//!
//! Quaternions arrive as `[w, x, y, z]` (nuScenes order, not glam's `xyzw`); a record's
//! rotation and translation map the child frame into the parent frame (sensor -> ego,
//! ego -> global, box -> global).

pub mod camera;

use glam::{DMat3, DQuat, DVec2, DVec3};

/// A rigid transform `p_parent = rotation * p_child + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Child-to-parent rotation.
    pub rotation: DMat3,
    /// Child origin in the parent frame.
    pub translation: DVec3,
}

impl Pose {
    /// The identity transform.
    pub const IDENTITY: Pose = Pose { rotation: DMat3::IDENTITY, translation: DVec3::ZERO };

    /// A pose from a nuScenes record's `rotation` (`[w, x, y, z]`) and `translation`.
    ///
    /// ```
    /// use pgcm::geometry::Pose;
    /// // 90 degrees about z: the child's x axis points along the parent's y axis.
    /// let h = std::f64::consts::FRAC_1_SQRT_2;
    /// let p = Pose::from_record([h, 0.0, 0.0, h], [1.0, 2.0, 0.0]);
    /// let q = p.apply(glam::DVec3::new(1.0, 0.0, 0.0));
    /// assert!((q - glam::DVec3::new(1.0, 3.0, 0.0)).length() < 1e-12);
    /// ```
    pub fn from_record(rotation: [f64; 4], translation: [f64; 3]) -> Self {
        let [w, x, y, z] = rotation;
        Pose {
            rotation: DMat3::from_quat(DQuat::from_xyzw(x, y, z, w).normalize()),
            translation: DVec3::from_array(translation),
        }
    }

    /// A motion on the ground plane: a rotation by `yaw` (radians, counter-clockwise seen from
    /// above) about the vertical axis, then a translation by (`x`, `y`).
    ///
    /// ```
    /// use pgcm::geometry::Pose;
    /// let p = Pose::ground(std::f64::consts::FRAC_PI_2, 1.0, 0.0);
    /// assert!((p.apply(glam::DVec3::new(1.0, 0.0, 5.0)) - glam::DVec3::new(1.0, 1.0, 5.0)).length() < 1e-12);
    /// ```
    pub fn ground(yaw: f64, x: f64, y: f64) -> Self {
        Pose { rotation: DMat3::from_rotation_z(yaw), translation: DVec3::new(x, y, 0.0) }
    }

    /// Maps a child-frame point into the parent frame.
    pub fn apply(&self, p: DVec3) -> DVec3 {
        self.rotation * p + self.translation
    }

    /// The parent-to-child transform.
    pub fn inverse(&self) -> Pose {
        let rt = self.rotation.transpose();
        Pose { rotation: rt, translation: -(rt * self.translation) }
    }

    /// `self ∘ child`: first `child`, then `self` (e.g. ego->global ∘ sensor->ego = sensor->global).
    pub fn then(&self, child: &Pose) -> Pose {
        Pose {
            rotation: self.rotation * child.rotation,
            translation: self.rotation * child.translation + self.translation,
        }
    }

    /// Heading of the child's x axis in the parent's x-y plane, radians.
    pub fn yaw(&self) -> f64 {
        let x = self.rotation.x_axis;
        x.y.atan2(x.x)
    }
}

/// A yaw-only pose on the ground plane: the BEV frame of a sample (LSS / NRSeg convention,
/// FACTS.md section 2), which ignores the ego's pitch and roll and height.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundPose {
    /// Heading of the frame's x axis, radians, counter-clockwise from global x.
    pub yaw: f64,
    /// Origin in the global x-y plane.
    pub origin: DVec2,
}

impl GroundPose {
    /// The yaw-only part of an ego pose.
    pub fn from_pose(pose: &Pose) -> Self {
        GroundPose { yaw: pose.yaw(), origin: pose.translation.truncate() }
    }

    /// Global x-y to frame x-y.
    ///
    /// ```
    /// use pgcm::geometry::GroundPose;
    /// use glam::DVec2;
    /// let f = GroundPose { yaw: std::f64::consts::FRAC_PI_2, origin: DVec2::new(10.0, 0.0) };
    /// // A point 3 m north of the origin is 3 m ahead when facing north.
    /// assert!((f.to_local(DVec2::new(10.0, 3.0)) - DVec2::new(3.0, 0.0)).length() < 1e-12);
    /// ```
    pub fn to_local(&self, p: DVec2) -> DVec2 {
        let (s, c) = self.yaw.sin_cos();
        let d = p - self.origin;
        DVec2::new(c * d.x + s * d.y, -s * d.x + c * d.y)
    }

    /// Frame x-y to global x-y.
    pub fn to_global(&self, p: DVec2) -> DVec2 {
        let (s, c) = self.yaw.sin_cos();
        self.origin + DVec2::new(c * p.x - s * p.y, s * p.x + c * p.y)
    }

    /// The global-to-frame rotation as a 3x3 matrix about z (height is unchanged).
    pub fn global_to_local_rotation(&self) -> DMat3 {
        DMat3::from_rotation_z(-self.yaw)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_undoes_and_then_composes() {
        let a = Pose::from_record([0.9, 0.1, -0.3, 0.2], [1.0, -2.0, 0.5]);
        let b = Pose::from_record([0.5, 0.5, 0.5, 0.5], [0.3, 0.0, 1.5]);
        let p = DVec3::new(0.7, -1.1, 2.0);
        assert!((a.inverse().apply(a.apply(p)) - p).length() < 1e-12);
        assert!((a.then(&b).apply(p) - a.apply(b.apply(p))).length() < 1e-12);
    }

    #[test]
    fn yaw_of_a_heading_quaternion() {
        // Rotation of 30 degrees about z: w = cos 15°, z = sin 15°.
        let half = 15f64.to_radians();
        let p = Pose::from_record([half.cos(), 0.0, 0.0, half.sin()], [0.0; 3]);
        assert!((p.yaw() - 30f64.to_radians()).abs() < 1e-12);
    }

    #[test]
    fn ground_pose_round_trips() {
        let f = GroundPose { yaw: 1.234, origin: DVec2::new(500.0, -20.0) };
        let p = DVec2::new(512.5, -3.25);
        assert!((f.to_global(f.to_local(p)) - p).length() < 1e-9);
    }
}
