//! Lift and splat against hand-computed geometry: a frustum point lands in the BEV cell the
//! labels use for its ego position.

use nalgebra::{Matrix3, Point2, Point3, Vector3};
use nrseg::data::augment::Affine2;
use nrseg::data::sample::CameraInput;
use nrseg::model::lss::{DepthBins, Frustum, VoxelGrid, voxel_pool};
use pgcm::bev::BevGrid;
use pgcm::frame::CameraView;
use pgcm::geometry::camera::Camera;
use pgcm::geometry::{GroundPose, pose_from_record};
use tch::{Device, Kind, Tensor};

/// `[1, 1, 3, 3]` f32 from row-major values.
fn mat(rows: [f64; 9]) -> Tensor {
    Tensor::from_slice(&rows.map(|v| v as f32)).view([1, 1, 3, 3])
}

/// The only non-zero cell of a pooled `[1, C, X, Y]` map, with its channel.
fn nonzero_cells(pooled: &Tensor) -> Vec<Vec<i64>> {
    let idx = pooled.ne(0.0).nonzero();
    (0..idx.size()[0]).map(|i| Vec::<i64>::try_from(idx.get(i)).unwrap()).collect()
}

#[test]
fn a_frustum_point_lands_in_the_hand_computed_cell() {
    // A 160 x 64 input, stride 16: a 10 x 4 feature map. Camera at ego (1.5, 0, 1.6) looking
    // along ego +x: camera z -> ego x, camera x -> ego -y, camera y -> ego -z.
    let k = mat([100.0, 0.0, 80.0, 0.0, 100.0, 32.0, 0.0, 0.0, 1.0]);
    let rotation = mat([0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0]);
    let translation = Tensor::from_slice(&[1.5_f32, 0.0, 1.6]).view([1, 1, 3]);
    let frustum = Frustum::new((64, 160), 16, DepthBins::LSS, Device::Cpu);
    assert_eq!(frustum.size(), [41, 4, 10, 3]);
    let points = frustum.points(&k, &rotation, &translation);
    assert_eq!(points.size(), [1, 1, 41, 4, 10, 3]);
    // Feature cell (row 2, column 7) is centred at pixel (7.5 * 16, 2.5 * 16) = (120, 40); depth
    // bin 6 is 10 m. Camera point: ((120 - 80) 10 / 100, (40 - 32) 10 / 100, 10) = (4, 0.8, 10);
    // ego: (1.5 + 10, -4, 1.6 - 0.8) = (11.5, -4, 0.8).
    let p = Vec::<f32>::try_from(points.get(0).get(0).get(6).get(2).get(7)).unwrap();
    for (a, e) in p.iter().zip([11.5_f32, -4.0, 0.8]) {
        assert!((a - e).abs() < 1e-5, "{p:?}");
    }
    // Cell round((11.5 + 50) / 0.5) = 123, round((-4 + 50) / 0.5) = 92. One feature (channel 1)
    // on that frustum point only.
    let features = Tensor::zeros([1, 1, 41, 4, 10, 2], (Kind::Float, Device::Cpu));
    let _ = features.get(0).get(0).get(6).get(2).get(7).get(1).fill_(3.0);
    let pooled = voxel_pool(&features, &points, &VoxelGrid::default());
    assert_eq!(pooled.size(), [1, 2, 200, 200]);
    assert_eq!(nonzero_cells(&pooled), [vec![0, 1, 123, 92]]);
    assert_eq!(pooled.double_value(&[0, 1, 123, 92]), 3.0);
    assert_eq!(BevGrid::default().cell(Point2::new(11.5, -4.0)), Some((123, 92)));
}

#[test]
fn pooling_sums_points_of_a_cell_and_drops_points_outside_the_grid_or_height() {
    // Three points by hand: two in cell (100, 100) (ego (0.1, -0.2) and (-0.2, 0.2)), one in
    // the grid but at z = 12 m (dropped), one at x = 60 m (dropped); batch of 2, the second
    // sample's point at (-49.9, 49.7): cell (0, 199).
    let points = Tensor::from_slice(&[
        0.1_f32, -0.2, 0.0, -0.2, 0.2, 0.0, 5.0, 5.0, 12.0, 60.0, 0.0, 0.0, // sample 0
        -49.9, 49.7, -9.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, // sample 1
    ])
    .view([2, 1, 1, 1, 4, 3]);
    let features = Tensor::from_slice(&[1.0_f32, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0]).view([2, 1, 1, 1, 4, 1]);
    let pooled = voxel_pool(&features, &points, &VoxelGrid::default());
    assert_eq!(pooled.double_value(&[0, 0, 100, 100]), 3.0);
    assert_eq!(pooled.double_value(&[1, 0, 0, 199]), 16.0);
    // Sample 1's last two points sit at the origin: 64 + 128 (the z = 10 point is dropped).
    assert_eq!(pooled.double_value(&[1, 0, 100, 100]), 192.0);
    assert_eq!(pooled.sum(Kind::Double).double_value(&[]), 3.0 + 16.0 + 192.0);
}

#[test]
fn the_camera_to_bev_pose_puts_a_projected_global_point_in_its_label_cell() {
    // A camera of a yawed ego in a global frame; the BEV frame yaws 30 degrees at (500, 200).
    let bev = GroundPose { yaw: 30_f64.to_radians(), origin: Point2::new(500.0, 200.0) };
    let ego = pose_from_record(
        [(32_f64.to_radians() / 2.0).cos(), 0.0, 0.0, (32_f64.to_radians() / 2.0).sin()],
        [500.4, 200.3, 0.0],
    );
    let calibration = pose_from_record([0.4998, -0.5031, 0.4998, -0.4970], [1.70, 0.016, 1.51]);
    let k = Matrix3::new(1266.4, 0.0, 816.3, 0.0, 1266.4, 491.5, 0.0, 0.0, 1.0);
    let camera = Camera { k, width: 1600, height: 900, to_global: ego * calibration };
    let view = CameraView {
        channel: "CAM_FRONT",
        sample_data: nrseg_schemas::token::Token::default(),
        filename: String::new(),
        camera,
    };
    // The network sees the image resized to 352 x 198 and cropped 48 rows from the top.
    let affine = Affine2::scale(352.0 / 1600.0, 198.0 / 900.0).then(&Affine2::translate(0.0, -48.0));
    let input = CameraInput::new(&view, &bev, &affine);
    let global = Point3::new(500.0 + 20.0 * 30_f64.to_radians().cos(), 200.0 + 20.0 * 30_f64.to_radians().sin(), 0.0)
        + Vector3::new(-1.2, 2.5, 0.0);
    // The scorer's projection of the point into the real image, then through the augmentation.
    let (pixel, depth) = view.camera.project(global, 0.1).unwrap();
    let u = affine.apply(pixel);
    // Lift: K'^-1 [u z, v z, z], then R, t.
    let k_inv = input.intrinsics.try_inverse().unwrap();
    let lifted =
        input.rotation * Point3::from(k_inv * Vector3::new(u.x * depth, u.y * depth, depth)) + input.translation;
    let expected = bev.to_local(global.xy());
    assert!((lifted.xy() - expected).norm() < 1e-9, "{lifted} vs {expected}");
    assert!(lifted.z.abs() < 1e-9);
    // And through the tensor code: a frustum with that single (u, v, depth).
    let packed = input.packed();
    let k_t = Tensor::from_slice(&packed[0..9]).view([1, 1, 3, 3]);
    let r_t = Tensor::from_slice(&packed[9..18]).view([1, 1, 3, 3]);
    let t_t = Tensor::from_slice(&packed[18..21]).view([1, 1, 3]);
    let uvz = Tensor::from_slice(&[(u.x * depth) as f32, (u.y * depth) as f32, depth as f32]).view([1, 1, 3]);
    let p = uvz.matmul(&r_t.matmul(&Tensor::linalg_inv(&k_t)).transpose(-1, -2)) + t_t.unsqueeze(2);
    let features = Tensor::ones([1, 1, 1, 1, 1, 1], (Kind::Float, Device::Cpu));
    let pooled = voxel_pool(&features, &p.view([1, 1, 1, 1, 1, 3]), &VoxelGrid::default());
    let (row, col) = BevGrid::default().cell(expected).unwrap();
    assert_eq!(nonzero_cells(&pooled), [vec![0, 0, row as i64, col as i64]]);
}
