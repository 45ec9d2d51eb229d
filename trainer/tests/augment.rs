//! Augmentation moves image content and intrinsics together: a 3D point drawn as a dot in the
//! stored image appears, after resize / crop / flip / rotation, at its projection by `K' = A K`.

use nalgebra::{Matrix3, Point2, Point3, Vector2, Vector3};
use nrseg::data::augment::{Affine2, AugmentSettings};
use nrseg::data::rng::Rng;
use pgcm::geometry::camera::ImageTransform;

/// The nuScenes CAM_FRONT intrinsics.
fn k() -> Matrix3<f64> {
    Matrix3::new(1266.4, 0.0, 816.3, 0.0, 1266.4, 491.5, 0.0, 0.0, 1.0)
}

/// A black image with a white disc of `radius` pixels around continuous position `c`.
fn dot_image(width: u32, height: u32, c: Point2<f64>, radius: f64) -> image::RgbImage {
    image::RgbImage::from_fn(width, height, |x, y| {
        let d = Point2::new(f64::from(x) + 0.5, f64::from(y) + 0.5) - c;
        if d.norm() <= radius { image::Rgb([255, 255, 255]) } else { image::Rgb([0, 0, 0]) }
    })
}

/// The intensity-weighted centroid of channel 0 of a planar `[3, H, W]` image, in continuous
/// pixel coordinates.
fn centroid(planar: &[f32], width: usize, height: usize) -> Option<Point2<f64>> {
    let (mut sum, mut acc) = (0.0, Vector2::zeros());
    for r in 0..height {
        for c in 0..width {
            let v = f64::from(planar[r * width + c]);
            sum += v;
            acc += v * Vector2::new(c as f64 + 0.5, r as f64 + 0.5);
        }
    }
    (sum > 1.0).then(|| Point2::from(acc / sum))
}

/// Projects a camera-frame point with intrinsics `k`.
fn project(k: &Matrix3<f64>, p: Point3<f64>) -> Point2<f64> {
    let q = k * p.coords;
    Point2::new(q.x / q.z, q.y / q.z)
}

#[test]
fn affine_maps_compose_and_invert() {
    let a = Affine2::scale(0.2, 0.3).then(&Affine2::translate(-5.0, 7.0)).then(&Affine2::flip_horizontal(352.0));
    let b = a.then(&Affine2::rotation_about(0.1, Point2::new(176.0, 64.0)));
    let p = Point2::new(812.0, 433.0);
    // By hand: scale, translate, mirror.
    let expected = Point2::new(352.0 - (0.2 * 812.0 - 5.0), 0.3 * 433.0 + 7.0);
    assert!((a.apply(p) - expected).norm() < 1e-12);
    assert!((b.inverse().apply(b.apply(p)) - p).norm() < 1e-9);
    // The matrix acts on homogeneous coordinates like the map.
    let h = b.matrix() * Vector3::new(p.x, p.y, 1.0);
    assert!((h.xy() - b.apply(p).coords).norm() < 1e-9 && h.z == 1.0);
}

#[test]
fn a_projected_point_stays_on_its_image_content_under_every_augmentation() {
    let settings = AugmentSettings::default();
    let input = (352, 128);
    // Points in front of the camera, all visible in the (cropped) input under the default view.
    let points = [Point3::new(0.0, 1.0, 20.0), Point3::new(-3.0, 1.5, 15.0), Point3::new(4.0, 0.8, 25.0)];
    // A real 1600 x 900 image, and a PerLDiff-style 384 x 256 rendering of the same frame.
    let geometries = [ImageTransform::identity(1600, 900), ImageTransform::resize(1600, 900, 384, 256)];
    let (mut flips, mut checked) = (0, 0);
    for m_w in geometries {
        let real_to_stored = Affine2::from_image_transform(&m_w);
        for seed in 0..12_u64 {
            let mut rng = Rng::derive(seed, &[9]);
            let view = settings.view((1600, 900), input, Some(&mut rng));
            flips += usize::from(view.affine.rows[0][0] < 0.0);
            let k_aug = view.affine.matrix() * k();
            for p in points {
                // The dot is drawn in the stored image where the stored image shows p.
                let stored_px = real_to_stored.apply(project(&k(), p));
                let radius = 6.0 * m_w.sx.max(m_w.sy) / 0.22;
                let stored = dot_image(m_w.width, m_w.height, stored_px, radius);
                let warped = nrseg::data::augment::warp(&stored, &real_to_stored, &view.affine, input);
                let expected = project(&k_aug, p);
                let inside = expected.x > 8.0 && expected.x < 344.0 && expected.y > 8.0 && expected.y < 120.0;
                if !inside {
                    continue;
                }
                checked += 1;
                let found = centroid(&warped, 352, 128).expect("the dot is in the input");
                assert!(
                    (found - expected).norm() < 0.75,
                    "seed {seed}, {m_w:?}: dot at {found}, K' projects to {expected} ({view:?})"
                );
            }
        }
    }
    assert!(flips > 0 && flips < 24, "flips: {flips} of 24");
    assert!(checked >= 48, "only {checked} of 72 dots fell inside the input");
}

#[test]
fn the_evaluation_view_is_lss_resize_and_crop() {
    // LSS at 128 x 352: s = max(128 / 900, 352 / 1600) = 0.22, resized to 352 x 198, the crop
    // starts at row floor((1 - 0.11) 198) - 128 = 48, centred horizontally (0).
    let view = AugmentSettings::default().view((1600, 900), (352, 128), None);
    let expected = Affine2::scale(0.22, 198.0 / 900.0).then(&Affine2::translate(0.0, -48.0));
    for (a, e) in view.affine.rows.iter().flatten().zip(expected.rows.iter().flatten()) {
        assert!((a - e).abs() < 1e-12, "{view:?}");
    }
    assert!(view.color.is_none());
}

#[test]
fn colour_jitter_keeps_gray_and_shifts_hue() {
    let params = nrseg::data::augment::ColorParams { brightness: 1.0, contrast: 1.0, saturation: 1.0, hue: 1.0 / 3.0 };
    // A pure red pixel turns green under a third of a turn; a gray one stays gray.
    let mut img = vec![1.0_f32, 0.5, 0.0, 0.5, 0.0, 0.5];
    params.apply(&mut img);
    let expected = [0.0_f32, 0.5, 1.0, 0.5, 0.0, 0.5];
    for (a, e) in img.iter().zip(expected) {
        assert!((a - e).abs() < 1e-6, "{img:?}");
    }
}
