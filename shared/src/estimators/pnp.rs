//! Absolute pose (PnP) RANSAC: P3P minimal samples on bearings, hypotheses scored by
//! pixel reprojection error (Eq. 5 or the weighted Eq. 6), local optimisation by a few
//! Levenberg-Marquardt steps on the inliers, and a final Levenberg-Marquardt refinement on
//! the final inliers.

use nalgebra::{Matrix3, Vector3};

use super::p3p::{p3p_raw, pose_from_rt};
use super::ransac::{ransac, Estimator, RansacOptions, RansacReport, Scoring};
use super::refine::{refine_pose_indexed, RefineOptions, RobustLoss};
use crate::camera::{Camera, Projection};
use crate::geometry::Pose;

/// Levenberg-Marquardt iterations of each local-optimisation re-estimate.
const LO_REFINE_ITERATIONS: usize = 4;
/// Levenberg-Marquardt iterations of the final refinement (it stops earlier on convergence).
const FINAL_REFINE_ITERATIONS: usize = 100;

/// RANSAC world-to-camera pose from 2D-3D correspondences: `pixels` in toolkit pixel
/// coordinates of `camera`, `points` in world coordinates. Minimal samples of three go
/// through Lambda Twist P3P on the bearings `normalise(unproject(pixel), 1)`; the error
/// of a correspondence is its reprojection error in pixels through `camera.project`
/// (points behind the camera are outliers); `opts.max_error_px` is `e_t`. `None` with
/// fewer than three correspondences, mismatched lengths, invalid options or weights, or
/// no pose.
pub fn estimate_absolute_pose(
    camera: &Camera,
    pixels: &[(f64, f64)],
    points: &[Vector3<f64>],
    opts: &RansacOptions,
    scoring: &Scoring,
) -> Option<RansacReport<Pose>> {
    if pixels.len() != points.len() || pixels.len() < 3 {
        return None;
    }
    let est = AbsolutePoseEstimator::new(camera, pixels, points);
    let r = ransac(&est, opts, scoring)?;
    Some(RansacReport { model: r.model.pose, inliers: r.inliers, num_inliers: r.num_inliers, score: r.score, iterations: r.iterations })
}

/// A pose hypothesis with its rotation matrix, for fast scoring.
#[derive(Clone, Debug)]
pub struct PoseHypothesis {
    pub pose: Pose,
    pub rotation: Matrix3<f64>,
}

impl PoseHypothesis {
    pub fn new(pose: Pose) -> Self {
        PoseHypothesis { rotation: pose.rotation.to_rotation_matrix().into_inner(), pose }
    }
}

/// The [`Estimator`] behind [`estimate_absolute_pose`].
pub struct AbsolutePoseEstimator<'a> {
    pub camera: &'a Camera,
    pub pixels: &'a [(f64, f64)],
    pub points: &'a [Vector3<f64>],
    /// Unit bearings of the pixels.
    pub bearings: Vec<Vector3<f64>>,
    /// The data again, one array per coordinate, for the vectorised scoring loop.
    columns: Columns,
    projection: Projection,
}

/// Pixels and world points one coordinate per array.
struct Columns {
    u: Vec<f64>,
    v: Vec<f64>,
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
}

impl<'a> AbsolutePoseEstimator<'a> {
    /// The estimator for these correspondences (bearings from `camera.unproject`); use it
    /// with [`super::ransac::evaluate_model`] to score a given pose as RANSAC does.
    pub fn new(camera: &'a Camera, pixels: &'a [(f64, f64)], points: &'a [Vector3<f64>]) -> Self {
        let bearings = pixels
            .iter()
            .map(|&(x, y)| {
                let n = camera.unproject(x, y);
                Vector3::new(n.x, n.y, 1.0).normalize()
            })
            .collect();
        let columns = Columns {
            u: pixels.iter().map(|p| p.0).collect(),
            v: pixels.iter().map(|p| p.1).collect(),
            x: points.iter().map(|p| p.x).collect(),
            y: points.iter().map(|p| p.y).collect(),
            z: points.iter().map(|p| p.z).collect(),
        };
        AbsolutePoseEstimator { camera, pixels, points, bearings, columns, projection: camera.projection() }
    }
}

/// Squared pixel reprojection error of world point `(x, y, z)` observed at `(u, v)`;
/// infinite behind the camera or when not a number. Branch-free, so that loops over it
/// vectorise.
#[inline(always)]
fn reprojection_error_sq(projection: &Projection, r: &Matrix3<f64>, t: &Vector3<f64>, (u, v): (f64, f64), (x, y, z): (f64, f64, f64)) -> f64 {
    let xc = r[(0, 0)] * x + r[(0, 1)] * y + r[(0, 2)] * z + t.x;
    let yc = r[(1, 0)] * x + r[(1, 1)] * y + r[(1, 2)] * z + t.y;
    let zc = r[(2, 0)] * x + r[(2, 1)] * y + r[(2, 2)] * z + t.z;
    let (pu, pv) = projection.pixel(xc, yc, zc);
    // `min` turns NaN into infinity; both selects compile to blends, not branches.
    let e = ((pu - u) * (pu - u) + (pv - v) * (pv - v)).min(f64::INFINITY);
    if zc > 1e-12 {
        e
    } else {
        f64::INFINITY
    }
}

impl Estimator for AbsolutePoseEstimator<'_> {
    type Model = PoseHypothesis;
    const SAMPLE_SIZE: usize = 3;

    fn num_data(&self) -> usize {
        self.pixels.len()
    }

    fn estimate_minimal(&self, sample: &[usize], models: &mut Vec<PoseHypothesis>) {
        let b = [self.bearings[sample[0]], self.bearings[sample[1]], self.bearings[sample[2]]];
        let x = [self.points[sample[0]], self.points[sample[1]], self.points[sample[2]]];
        let mut out = [(Matrix3::zeros(), Vector3::zeros()); 4];
        let n = p3p_raw(&b, &x, &mut out);
        for (r, t) in &out[..n] {
            models.push(PoseHypothesis { pose: pose_from_rt(r, t), rotation: *r });
        }
    }

    fn estimate_nonminimal(&self, inliers: &[usize], initial: &PoseHypothesis) -> Option<PoseHypothesis> {
        let opts = RefineOptions { max_iterations: LO_REFINE_ITERATIONS, loss: RobustLoss::Trivial };
        Some(PoseHypothesis::new(refine_pose_indexed(self.camera, self.pixels, self.points, inliers, &initial.pose, &opts)))
    }

    fn refine_final(&self, inliers: &[usize], initial: &PoseHypothesis) -> Option<PoseHypothesis> {
        let opts = RefineOptions { max_iterations: FINAL_REFINE_ITERATIONS, loss: RobustLoss::Trivial };
        Some(PoseHypothesis::new(refine_pose_indexed(self.camera, self.pixels, self.points, inliers, &initial.pose, &opts)))
    }

    #[inline]
    fn error_sq(&self, m: &PoseHypothesis, i: usize) -> f64 {
        let c = &self.columns;
        reprojection_error_sq(&self.projection, &m.rotation, &m.pose.translation, (c.u[i], c.v[i]), (c.x[i], c.y[i], c.z[i]))
    }

    fn errors_sq(&self, m: &PoseHypothesis, first: usize, out: &mut [f64]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above), all the function requires.
            return unsafe { self.errors_sq_avx2(m, first, out) };
        }
        self.errors_sq_portable(m, first, out)
    }
}

impl AbsolutePoseEstimator<'_> {
    /// [`Estimator::errors_sq`] compiled for AVX2: four points per instruction instead of
    /// two, with the same results (no fused multiply-add, so the same rounding).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn errors_sq_avx2(&self, m: &PoseHypothesis, first: usize, out: &mut [f64]) {
        self.errors_sq_portable(m, first, out)
    }

    #[inline(always)]
    fn errors_sq_portable(&self, m: &PoseHypothesis, first: usize, out: &mut [f64]) {
        let c = &self.columns;
        let n = out.len();
        let (u, v, x, y, z) = (&c.u[first..first + n], &c.v[first..first + n], &c.x[first..first + n], &c.y[first..first + n], &c.z[first..first + n]);
        let (r, t) = (m.rotation, m.pose.translation);
        // One loop per kind of projection, so that the loop body has no branch and vectorises
        // (setting the flag again in the second branch makes it a constant there).
        let mut projection = self.projection;
        if projection.distorted {
            for k in 0..n {
                out[k] = reprojection_error_sq(&projection, &r, &t, (u[k], v[k]), (x[k], y[k], z[k]));
            }
        } else {
            projection.distorted = false;
            for k in 0..n {
                out[k] = reprojection_error_sq(&projection, &r, &t, (u[k], v[k]), (x[k], y[k], z[k]));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::ransac::evaluate_model;
    use crate::estimators::synthetic::{cameras, scene, success, Scene};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rayon::prelude::*;

    struct Trial {
        ok: bool,
    }

    fn run_trial(seed: u64, cam_index: usize, n: usize, ratio: f64, noise: f64, opts: &RansacOptions) -> Trial {
        let cam = &cameras()[cam_index];
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let s = scene(&mut rng, cam, n, ratio, noise);
        let r = estimate_absolute_pose(cam, &s.pixels, &s.points, &RansacOptions { seed, ..*opts }, &Scoring::Inliers);
        Trial { ok: r.is_some_and(|r| success(&r.model, &s)) }
    }

    /// Success rate over every camera model, the given sizes and `reps` scenes each.
    fn success_rate(ratio: f64, sizes: &[usize], reps: usize, noise: f64, seed0: u64) -> f64 {
        let jobs: Vec<(u64, usize, usize)> = (0..cameras().len())
            .flat_map(|c| sizes.iter().flat_map(move |&n| (0..reps).map(move |k| (c, n, k))))
            .enumerate()
            .map(|(j, (c, n, _))| (seed0 + j as u64, c, n))
            .collect();
        let opts = RansacOptions::default();
        let ok = jobs.par_iter().filter(|&&(seed, c, n)| run_trial(seed, c, n, ratio, noise, &opts).ok).count();
        ok as f64 / jobs.len() as f64
    }

    #[test]
    fn success_at_low_and_moderate_outlier_ratios() {
        for (k, ratio) in [0.2, 0.5, 0.7].into_iter().enumerate() {
            let rate = success_rate(ratio, &[50, 200, 1000, 2000], 3, 1.0, 1000 * (k as u64 + 1));
            assert!(rate >= 0.98, "outlier ratio {ratio}: success {rate}");
        }
    }

    #[test]
    fn success_at_80_percent_outliers() {
        let rate = success_rate(0.8, &[50, 200, 1000, 2000], 3, 1.0, 5000);
        assert!(rate >= 0.95, "success {rate}");
    }

    #[test]
    fn majority_succeed_at_90_percent_outliers() {
        let rate = success_rate(0.9, &[50, 200, 1000], 2, 1.0, 7000);
        assert!(rate > 0.5, "success {rate}");
    }

    #[test]
    fn noise_levels_half_to_two_pixels() {
        for (k, noise) in [0.5, 2.0].into_iter().enumerate() {
            let rate = success_rate(0.5, &[100, 1000], 2, noise, 9000 + 100 * k as u64);
            assert!(rate >= 0.95, "noise {noise}: success {rate}");
        }
    }

    #[test]
    fn inliers_and_behind_camera_points() {
        let cam = &cameras()[4];
        let mut rng = ChaCha8Rng::seed_from_u64(31);
        let mut s = scene(&mut rng, cam, 300, 0.3, 1.0);
        // Points mirrored behind the camera project (through a naive pinhole) to their
        // pixel: they must be outliers.
        let behind_from = s.points.len();
        for k in 0..30 {
            let xc = s.pose.transform(&s.points[k]);
            s.points.push(s.pose.inverse().transform(&(-xc)));
            s.pixels.push(s.pixels[k]);
            s.is_inlier.push(false);
        }
        let r = estimate_absolute_pose(cam, &s.pixels, &s.points, &RansacOptions::default(), &Scoring::Inliers).unwrap();
        assert!(success(&r.model, &s));
        assert!(r.inliers[behind_from..].iter().all(|&b| !b));
        let true_inliers = s.is_inlier.iter().filter(|&&b| b).count();
        let recovered = r.inliers.iter().zip(&s.is_inlier).filter(|(a, b)| **a && **b).count();
        assert!(recovered as f64 >= 0.98 * true_inliers as f64);
        assert_eq!(r.num_inliers, r.inliers.iter().filter(|&&b| b).count());
        assert_eq!(r.score, r.num_inliers as f64);
        // Deterministic.
        let again = estimate_absolute_pose(cam, &s.pixels, &s.points, &RansacOptions::default(), &Scoring::Inliers).unwrap();
        assert_eq!(r, again);
        // Invalid input.
        assert!(estimate_absolute_pose(cam, &s.pixels[..2], &s.points[..2], &RansacOptions::default(), &Scoring::Inliers).is_none());
        assert!(estimate_absolute_pose(cam, &s.pixels[..5], &s.points[..4], &RansacOptions::default(), &Scoring::Inliers).is_none());
        assert!(estimate_absolute_pose(cam, &s.pixels, &s.points, &RansacOptions::default(), &Scoring::Weighted(vec![1.0; 3])).is_none());
    }

    #[test]
    fn block_errors_equal_single_errors_and_the_camera_projection() {
        for (k, cam) in cameras().iter().enumerate() {
            let mut rng = ChaCha8Rng::seed_from_u64(60 + k as u64);
            let mut s = scene(&mut rng, cam, 150, 0.3, 1.0);
            // A few points behind the camera and one that is not a number.
            for j in 0..5 {
                let xc = s.pose.transform(&s.points[j]);
                s.points.push(s.pose.inverse().transform(&(-xc)));
                s.pixels.push(s.pixels[j]);
            }
            s.points.push(Vector3::new(f64::NAN, 0.0, 1.0));
            s.pixels.push((1.0, 1.0));
            let est = AbsolutePoseEstimator::new(cam, &s.pixels, &s.points);
            let model = PoseHypothesis::new(s.pose);
            // An odd start and length, to cross the ends of the arrays.
            let mut block = vec![0.0; s.points.len() - 7];
            est.errors_sq(&model, 7, &mut block);
            for (j, &e) in block.iter().enumerate() {
                let i = 7 + j;
                assert_eq!(e.to_bits(), est.error_sq(&model, i).to_bits(), "camera {k}, point {i}");
                let expected = match cam.project(&s.pose.transform(&s.points[i])) {
                    Some(p) => (p.x - s.pixels[i].0).powi(2) + (p.y - s.pixels[i].1).powi(2),
                    None => f64::INFINITY,
                };
                let expected = if expected.is_nan() { f64::INFINITY } else { expected };
                assert!(e == expected || (e - expected).abs() <= 1e-9 * expected.max(1.0), "camera {k}, point {i}: {e} against {expected}");
            }
            assert!(block[block.len() - 6..].iter().all(|e| *e == f64::INFINITY));
        }
    }

    #[test]
    fn weighted_with_unit_weights_matches_standard() {
        for (k, cam) in cameras().iter().enumerate() {
            let mut rng = ChaCha8Rng::seed_from_u64(40 + k as u64);
            let s = scene(&mut rng, cam, 500, 0.5, 1.0);
            let opts = RansacOptions::default();
            let std_r = estimate_absolute_pose(cam, &s.pixels, &s.points, &opts, &Scoring::Inliers).unwrap();
            let w_r = estimate_absolute_pose(cam, &s.pixels, &s.points, &opts, &Scoring::Weighted(vec![1.0; s.pixels.len()])).unwrap();
            assert!(success(&std_r.model, &s) && success(&w_r.model, &s));
            assert!(std_r.model.rotation_error_deg(&w_r.model) < 0.02, "{}", std_r.model.rotation_error_deg(&w_r.model));
            assert!(std_r.model.position_error(&w_r.model) < 5e-4 * s.mean_depth);
            assert!((std_r.num_inliers as i64 - w_r.num_inliers as i64).abs() <= 2);
            assert!(w_r.score <= w_r.num_inliers as f64 && w_r.score > 0.9 * w_r.num_inliers as f64);
        }
    }

    #[test]
    fn weighted_scoring_prefers_high_weight_correspondences() {
        // Group A: 40 correspondences of the true pose, mu = 1, 1 px noise. Group B: 100
        // correspondences consistent with another pose, mu = 0.1 (threshold 0.8 px), 2 px
        // noise. Plus 60 random outliers with mu = 0.1. Counting inliers (Eq. 5) prefers
        // B; Eq. 6 prefers A.
        let cam = &cameras()[2];
        let mut rng = ChaCha8Rng::seed_from_u64(50);
        let a = scene(&mut rng, cam, 40, 0.0, 1.0);
        let b = scene(&mut rng, cam, 100, 0.0, 2.0);
        let c = scene(&mut rng, cam, 60, 1.0, 1.0);
        let mut pixels = a.pixels.clone();
        let mut points = a.points.clone();
        pixels.extend(&b.pixels);
        points.extend(&b.points);
        pixels.extend(&c.pixels);
        points.extend(&c.points);
        let mu: Vec<f64> = (0..pixels.len()).map(|i| if i < 40 { 1.0 } else { 0.1 }).collect();
        let opts = RansacOptions::default();
        let plain = estimate_absolute_pose(cam, &pixels, &points, &opts, &Scoring::Inliers).unwrap();
        assert!(success(&plain.model, &b), "Eq. 5 should find the larger group");
        let weighted = estimate_absolute_pose(cam, &pixels, &points, &opts, &Scoring::Weighted(mu.clone())).unwrap();
        assert!(success(&weighted.model, &a), "Eq. 6 should find the high-weight group");
        assert!(weighted.inliers[..40].iter().filter(|&&x| x).count() >= 38);
        // Weighted inliers are e < mu e_t.
        let est = AbsolutePoseEstimator::new(cam, &pixels, &points);
        let h = PoseHypothesis::new(weighted.model);
        for (i, m) in mu.iter().enumerate() {
            assert_eq!(weighted.inliers[i], est.error_sq(&h, i).sqrt() < m * opts.max_error_px);
        }
        let (mask, count, score) = evaluate_model(&est, &h, &opts, &Scoring::Weighted(mu)).unwrap();
        assert_eq!((&mask, count), (&weighted.inliers, weighted.num_inliers));
        assert!((score - weighted.score).abs() < 1e-9);
    }

    #[test]
    fn small_weights_on_outliers_keep_the_pose() {
        let cam = &cameras()[1];
        let mut rng = ChaCha8Rng::seed_from_u64(60);
        let s: Scene = scene(&mut rng, cam, 400, 0.7, 1.0);
        let mu: Vec<f64> = s.is_inlier.iter().map(|&b| if b { 1.0 } else { 0.2 }).collect();
        let r = estimate_absolute_pose(cam, &s.pixels, &s.points, &RansacOptions::default(), &Scoring::Weighted(mu)).unwrap();
        assert!(success(&r.model, &s));
        let false_inliers = r.inliers.iter().zip(&s.is_inlier).filter(|(a, b)| **a && !**b).count();
        assert!(false_inliers <= 2, "{false_inliers}");
    }

    /// Two groups of matches, each consistent with its own pose: 120 with small weights
    /// (mu = 0.05, a poorly ranked retrieval), 80 with mu = 1, and 50 outliers. Counting
    /// inliers (Eq. 5) picks the larger group's pose; the weighted indicator (Eq. 6), which
    /// shrinks the small-weight matches' threshold to 0.4 px, picks the other one.
    #[test]
    fn weights_change_which_pose_wins() {
        use crate::estimators::synthetic::{random_pose, visible_point};
        use rand::Rng;
        let cam = &cameras()[1];
        let mut rng = ChaCha8Rng::seed_from_u64(61);
        let (pose_a, pose_b) = (random_pose(&mut rng), random_pose(&mut rng));
        let noise = rand_distr::Normal::new(0.0, 0.3).unwrap();
        let (mut pixels, mut points, mut mu) = (Vec::new(), Vec::new(), Vec::new());
        for (pose, n, weight) in [(&pose_a, 120, 0.05), (&pose_b, 80, 1.0)] {
            for _ in 0..n {
                use rand_distr::Distribution;
                let (x, px, _) = visible_point(&mut rng, cam, pose);
                pixels.push((px.0 + noise.sample(&mut rng), px.1 + noise.sample(&mut rng)));
                points.push(x);
                mu.push(weight);
            }
        }
        for _ in 0..50 {
            let (x, _, _) = visible_point(&mut rng, cam, &pose_a);
            pixels.push((rng.random_range(0.0..799.0), rng.random_range(0.0..599.0)));
            points.push(x);
            mu.push(0.5);
        }
        let opts = RansacOptions::default();
        let plain = estimate_absolute_pose(cam, &pixels, &points, &opts, &Scoring::Inliers).unwrap();
        let weighted = estimate_absolute_pose(cam, &pixels, &points, &opts, &Scoring::Weighted(mu)).unwrap();
        assert!(plain.model.position_error(&pose_a) < 0.05 && plain.model.rotation_error_deg(&pose_a) < 0.2, "plain: {:?}", plain.model);
        assert!(weighted.model.position_error(&pose_b) < 0.05 && weighted.model.rotation_error_deg(&pose_b) < 0.2, "weighted: {:?}", weighted.model);
    }
}
