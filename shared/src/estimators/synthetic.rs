//! Synthetic absolute-pose problems with known answers, for the tests of this module.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::camera::{Camera, CameraModel};
use crate::geometry::Pose;

/// One camera of every model, the distorted ones with realistic distortion.
pub(crate) fn cameras() -> Vec<Camera> {
    vec![
        Camera::new(CameraModel::SimplePinhole, 640, 480, vec![520.0, 320.0, 240.0]).unwrap(),
        Camera::new(CameraModel::Pinhole, 800, 600, vec![700.0, 690.0, 405.0, 295.0]).unwrap(),
        Camera::new(CameraModel::SimpleRadial, 1024, 768, vec![900.0, 512.0, 384.0, -0.08]).unwrap(),
        Camera::new(CameraModel::Radial, 640, 480, vec![500.0, 320.0, 240.0, -0.05, 0.01]).unwrap(),
        Camera::new(CameraModel::OpenCv, 640, 480, vec![500.0, 505.0, 320.0, 240.0, -0.1, 0.02, 0.001, -0.002]).unwrap(),
    ]
}

pub(crate) fn random_rotation(rng: &mut ChaCha8Rng) -> UnitQuaternion<f64> {
    let n = Normal::new(0.0, 1.0).unwrap();
    UnitQuaternion::from_quaternion(Quaternion::new(n.sample(rng), n.sample(rng), n.sample(rng), n.sample(rng)))
}

/// A random world-to-camera pose with its centre in a 20 m cube.
pub(crate) fn random_pose(rng: &mut ChaCha8Rng) -> Pose {
    let rotation = random_rotation(rng);
    let centre = Vector3::new(rng.random_range(-10.0..10.0), rng.random_range(-10.0..10.0), rng.random_range(-10.0..10.0));
    Pose { rotation, translation: -(rotation * centre) }
}

pub(crate) struct Scene {
    pub pose: Pose,
    pub pixels: Vec<(f64, f64)>,
    pub points: Vec<Vector3<f64>>,
    pub is_inlier: Vec<bool>,
    pub mean_depth: f64,
}

/// A world point seen by `camera` at `pose` at a uniformly random pixel, depth 2 to 12,
/// and its exact pixel.
pub(crate) fn visible_point(rng: &mut ChaCha8Rng, camera: &Camera, pose: &Pose) -> (Vector3<f64>, (f64, f64), f64) {
    let px = (rng.random_range(0.0..camera.width as f64 - 1.0), rng.random_range(0.0..camera.height as f64 - 1.0));
    let nrm = camera.unproject(px.0, px.1);
    let depth = rng.random_range(2.0..12.0);
    let xc = Vector3::new(nrm.x, nrm.y, 1.0) * depth;
    let exact = camera.project(&xc).unwrap();
    (pose.inverse().transform(&xc), (exact.x, exact.y), depth)
}

/// `n` correspondences, a fraction `outlier_ratio` of them (rounded) outliers: a visible
/// 3D point matched to a uniformly random pixel. Inliers carry Gaussian pixel noise.
pub(crate) fn scene(rng: &mut ChaCha8Rng, camera: &Camera, n: usize, outlier_ratio: f64, noise_px: f64) -> Scene {
    let pose = random_pose(rng);
    let noise = Normal::new(0.0, noise_px.max(1e-300)).unwrap();
    let num_out = (outlier_ratio * n as f64).round() as usize;
    let mut is_inlier: Vec<bool> = (0..n).map(|i| i >= num_out).collect();
    // Shuffle the roles.
    for i in (1..n).rev() {
        let j = rng.random_range(0..=i);
        is_inlier.swap(i, j);
    }
    let (mut pixels, mut points) = (Vec::with_capacity(n), Vec::with_capacity(n));
    let mut depth_sum = 0.0;
    for &inl in &is_inlier {
        let (x, px, depth) = visible_point(rng, camera, &pose);
        depth_sum += depth;
        points.push(x);
        if inl {
            let (dx, dy) = if noise_px > 0.0 { (noise.sample(rng), noise.sample(rng)) } else { (0.0, 0.0) };
            pixels.push((px.0 + dx, px.1 + dy));
        } else {
            pixels.push((rng.random_range(0.0..camera.width as f64 - 1.0), rng.random_range(0.0..camera.height as f64 - 1.0)));
        }
    }
    Scene { pose, pixels, points, is_inlier, mean_depth: depth_sum / n.max(1) as f64 }
}

/// Success as the tests define it: rotation error below 1 degree and position error below
/// 1% of the mean depth.
pub(crate) fn success(est: &Pose, scene: &Scene) -> bool {
    est.rotation_error_deg(&scene.pose) < 1.0 && est.position_error(&scene.pose) < 0.01 * scene.mean_depth
}
