//! Pinhole cameras and the image geometry of world-model outputs.
//!
//! Pixel coordinates are continuous with (0, 0) at the top-left corner of the top-left pixel, so
//! pixel (u, v) is the square [u, u+1) x [v, v+1) and its centre is (u + 0.5, v + 0.5): the
//! convention in which nuScenes' `camera_intrinsic` maps a camera-frame point to pixels, and in
//! which resizing an image by s scales the intrinsics by s.

use nalgebra::{Matrix3, Point2, Point3};

use super::Pose;

/// How a synthetic image's pixels relate to the real camera's: `u' = sx * u + ox`,
/// `v' = sy * v + oy`, with the output `width` x `height`. Cropping is a negative offset,
/// padding a positive one.
///
/// ```
/// use pgcm::geometry::camera::ImageTransform;
/// // The full 1600x900 frame resized to 1600x896 and padded with 4 rows on top. (Not
/// // MagicDrive's geometry, which is the identity with 4 padding rows: `world_geometry`.)
/// let t = ImageTransform::resize_pad(1600, 900, 1600, 896, 0, 4, 1600, 900);
/// assert_eq!(t.sy, 896.0 / 900.0);
/// assert_eq!(t.oy, 4.0);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ImageTransform {
    /// Horizontal scale.
    pub sx: f64,
    /// Vertical scale.
    pub sy: f64,
    /// Horizontal offset, output pixels.
    pub ox: f64,
    /// Vertical offset, output pixels.
    pub oy: f64,
    /// Output width, pixels.
    pub width: u32,
    /// Output height, pixels.
    pub height: u32,
}

impl ImageTransform {
    /// The identity on a `width` x `height` image.
    pub fn identity(width: u32, height: u32) -> Self {
        ImageTransform { sx: 1.0, sy: 1.0, ox: 0.0, oy: 0.0, width, height }
    }

    /// The whole `w` x `h` frame resized (without crop) to `width` x `height`.
    pub fn resize(w: u32, h: u32, width: u32, height: u32) -> Self {
        ImageTransform {
            sx: f64::from(width) / f64::from(w),
            sy: f64::from(height) / f64::from(h),
            ox: 0.0,
            oy: 0.0,
            width,
            height,
        }
    }

    /// The `w` x `h` frame resized to `rw` x `rh`, placed at (`left`, `top`) in a `width` x
    /// `height` canvas.
    pub fn resize_pad(w: u32, h: u32, rw: u32, rh: u32, left: u32, top: u32, width: u32, height: u32) -> Self {
        ImageTransform {
            sx: f64::from(rw) / f64::from(w),
            sy: f64::from(rh) / f64::from(h),
            ox: f64::from(left),
            oy: f64::from(top),
            width,
            height,
        }
    }

    /// This transform followed by a plain resize of its output to `width` x `height`.
    pub fn then_resize(&self, width: u32, height: u32) -> Self {
        let kx = f64::from(width) / f64::from(self.width);
        let ky = f64::from(height) / f64::from(self.height);
        ImageTransform { sx: self.sx * kx, sy: self.sy * ky, ox: self.ox * kx, oy: self.oy * ky, width, height }
    }

    /// The matrix form, applied to homogeneous pixel coordinates.
    pub fn matrix(&self) -> Matrix3<f64> {
        // Row by row.
        Matrix3::new(self.sx, 0.0, self.ox, 0.0, self.sy, self.oy, 0.0, 0.0, 1.0)
    }

    /// Output pixel range `[u0, u1) x [v0, v1)` whose centres show the real frame `w` x `h`:
    /// padding outside it belongs to no mask.
    pub fn valid_region(&self, w: u32, h: u32) -> (u32, u32, u32, u32) {
        let lo = |o: f64, n: u32| ((o - 0.5).ceil().max(0.0) as u32).min(n);
        let hi = |o: f64, s: f64, len: u32, n: u32| ((o + s * f64::from(len) - 0.5).ceil().max(0.0) as u32).min(n);
        (
            lo(self.ox, self.width),
            hi(self.ox, self.sx, w, self.width),
            lo(self.oy, self.height),
            hi(self.oy, self.sy, h, self.height),
        )
    }
}

/// A calibrated pinhole camera placed in the global frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    /// Intrinsics for this camera's `width` x `height` image.
    pub k: Matrix3<f64>,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Camera-to-global transform (ego pose at the camera's timestamp ∘ calibration).
    pub to_global: Pose,
}

impl Camera {
    /// The camera seen through an image transform (a world model's resolution and padding).
    pub fn transformed(&self, t: &ImageTransform) -> Camera {
        Camera { k: t.matrix() * self.k, width: t.width, height: t.height, to_global: self.to_global }
    }

    /// Projects a global point; `None` if it is not in front of the camera (depth <= `near`).
    ///
    /// ```
    /// use nalgebra::{Matrix3, Point3};
    /// use pgcm::geometry::{Pose, camera::Camera};
    /// let cam = Camera {
    ///     k: Matrix3::new(1000.0, 0.0, 800.0, 0.0, 1000.0, 450.0, 0.0, 0.0, 1.0),
    ///     width: 1600, height: 900, to_global: Pose::identity(),
    /// };
    /// // 1 m right, 0.5 m down, 10 m ahead: u = 800 + 1000 * 0.1, v = 450 + 1000 * 0.05.
    /// let (px, depth) = cam.project(Point3::new(1.0, 0.5, 10.0), 0.1).unwrap();
    /// assert_eq!((px.x, px.y, depth), (900.0, 500.0, 10.0));
    /// ```
    pub fn project(&self, global: Point3<f64>, near: f64) -> Option<(Point2<f64>, f64)> {
        let p = self.to_global.inverse_transform_point(&global);
        (p.z > near).then(|| {
            let q = self.k * p.coords;
            (Point2::new(q.x / q.z, q.y / q.z), p.z)
        })
    }
}
