//! Rigid transforms and camera models in the nuScenes conventions.
//!
//! Quaternions arrive as `[w, x, y, z]` (nuScenes order, which is also the argument order of
//! nalgebra's `Quaternion::new`, not its storage order `[x, y, z, w]`); a record's rotation and
//! translation map the child frame into the parent frame (sensor -> ego, ego -> global, box ->
//! global).

pub mod camera;

use nalgebra::{Isometry3, Point2, Quaternion, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3};

/// A rigid transform `p_parent = rotation * p_child + translation`: compose with `*`
/// (`ego_to_global * sensor_to_ego` = sensor -> global) and map points with `pose * point`.
pub type Pose = Isometry3<f64>;

/// The rotation of a nuScenes record's `rotation` field (`[w, x, y, z]`), normalised (records
/// carry rounded unit quaternions).
pub fn rotation_from_record(rotation: [f64; 4]) -> UnitQuaternion<f64> {
    let [w, x, y, z] = rotation;
    UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z))
}

/// A pose from a nuScenes record's `rotation` (`[w, x, y, z]`) and `translation`.
///
/// ```
/// use nalgebra::Point3;
/// use pgcm::geometry::pose_from_record;
/// // 90 degrees about z: the child's x axis points along the parent's y axis.
/// let h = std::f64::consts::FRAC_1_SQRT_2;
/// let p = pose_from_record([h, 0.0, 0.0, h], [1.0, 2.0, 0.0]);
/// let q = p * Point3::new(1.0, 0.0, 0.0);
/// assert!((q - Point3::new(1.0, 3.0, 0.0)).norm() < 1e-12);
/// ```
pub fn pose_from_record(rotation: [f64; 4], translation: [f64; 3]) -> Pose {
    Pose::from_parts(Translation3::from(translation), rotation_from_record(rotation))
}

/// A yaw-only pose on the ground plane: the BEV frame of a sample (LSS / NRSeg convention,
/// FACTS.md section 2), which ignores the ego's pitch and roll and height.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundPose {
    /// Heading of the frame's x axis, radians, counter-clockwise from global x.
    pub yaw: f64,
    /// Origin in the global x-y plane.
    pub origin: Point2<f64>,
}

impl GroundPose {
    /// The yaw-only part of an ego pose: the heading of its x axis in the parent's x-y plane.
    pub fn from_pose(pose: &Pose) -> Self {
        let x = pose.rotation * Vector3::x();
        GroundPose { yaw: x.y.atan2(x.x), origin: pose.translation.vector.xy().into() }
    }

    /// Global x-y to frame x-y.
    ///
    /// ```
    /// use nalgebra::Point2;
    /// use pgcm::geometry::GroundPose;
    /// let f = GroundPose { yaw: std::f64::consts::FRAC_PI_2, origin: Point2::new(10.0, 0.0) };
    /// // A point 3 m north of the origin is 3 m ahead when facing north.
    /// assert!((f.to_local(Point2::new(10.0, 3.0)) - Point2::new(3.0, 0.0)).norm() < 1e-12);
    /// ```
    pub fn to_local(&self, p: Point2<f64>) -> Point2<f64> {
        let (s, c) = self.yaw.sin_cos();
        let d = p - self.origin;
        Point2::new(c * d.x + s * d.y, -s * d.x + c * d.y)
    }

    /// Frame x-y to global x-y.
    pub fn to_global(&self, p: Point2<f64>) -> Point2<f64> {
        let (s, c) = self.yaw.sin_cos();
        self.origin + Vector2::new(c * p.x - s * p.y, s * p.x + c * p.y)
    }

    /// The global-to-frame rotation about z (height is unchanged).
    pub fn global_to_local_rotation(&self) -> Rotation3<f64> {
        Rotation3::from_axis_angle(&Vector3::z_axis(), -self.yaw)
    }

    /// The frame-to-global transform in 3D (heights unchanged): also any motion on the ground
    /// plane, a rotation by `yaw` about the vertical axis followed by a translation by `origin`.
    ///
    /// ```
    /// use nalgebra::{Point2, Point3};
    /// use pgcm::geometry::GroundPose;
    /// let p = GroundPose { yaw: std::f64::consts::FRAC_PI_2, origin: Point2::new(1.0, 0.0) }.pose();
    /// assert!((p * Point3::new(1.0, 0.0, 5.0) - Point3::new(1.0, 1.0, 5.0)).norm() < 1e-12);
    /// ```
    pub fn pose(&self) -> Pose {
        Pose::from_parts(
            Translation3::new(self.origin.x, self.origin.y, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw),
        )
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Point3;

    use super::*;

    #[test]
    fn inverse_undoes_and_then_composes() {
        let a = pose_from_record([0.9, 0.1, -0.3, 0.2], [1.0, -2.0, 0.5]);
        let b = pose_from_record([0.5, 0.5, 0.5, 0.5], [0.3, 0.0, 1.5]);
        let p = Point3::new(0.7, -1.1, 2.0);
        assert!((a.inverse() * (a * p) - p).norm() < 1e-12);
        assert!(((a * b) * p - a * (b * p)).norm() < 1e-12);
    }

    #[test]
    fn yaw_of_a_heading_quaternion() {
        // Rotation of 30 degrees about z: w = cos 15°, z = sin 15°.
        let half = 15f64.to_radians();
        let p = pose_from_record([half.cos(), 0.0, 0.0, half.sin()], [0.0; 3]);
        assert!((GroundPose::from_pose(&p).yaw - 30f64.to_radians()).abs() < 1e-12);
    }

    #[test]
    fn ground_pose_round_trips() {
        let f = GroundPose { yaw: 1.234, origin: Point2::new(500.0, -20.0) };
        let p = Point2::new(512.5, -3.25);
        assert!((f.to_global(f.to_local(p)) - p).norm() < 1e-9);
    }
}
