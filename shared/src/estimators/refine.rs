//! Non-linear refinement of an absolute pose: Levenberg-Marquardt on the 6-DoF pose
//! minimising pixel reprojection error through the full camera model (distortion
//! included), optionally with a robust loss.
//!
//! Parametrisation: a local update `(omega, dt)` applied as `R <- exp([omega]_x) R`,
//! `t <- t + dt`, so that `x_cam <- x_cam + omega x (R X) + dt` to first order; its
//! Jacobian is analytic (`[-[R X]_x | I]`). The Jacobian of the pixel with respect to the
//! camera-frame point is analytic for the pinhole models and, for distorted models, the
//! analytic perspective division chained with a forward difference of the distortion in
//! normalised coordinates (the distortion is smooth and the step small, so it is accurate
//! to about 1e-7 relative, which only affects the convergence rate: the residuals
//! themselves are always exact).
//!
//! Correspondences whose point is behind the camera at the initial pose take no part; a
//! step that would put a participating point behind the camera is refused.

use nalgebra::{Matrix2, Matrix2x3, Matrix3, Matrix6, UnitQuaternion, Vector2, Vector3, Vector6};

use crate::camera::{Camera, CameraModel};
use crate::geometry::Pose;

/// Robust loss on the squared residual `s` (pixels^2): `rho(s)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RobustLoss {
    /// Plain least squares, `rho(s) = s`.
    Trivial,
    /// Huber with scale `c` px: `s` for `s <= c^2`, else `2 c sqrt(s) - c^2`.
    Huber(f64),
    /// Cauchy with scale `c` px: `c^2 ln(1 + s / c^2)`.
    Cauchy(f64),
}

impl RobustLoss {
    #[inline]
    fn rho(self, s: f64) -> f64 {
        match self {
            RobustLoss::Trivial => s,
            RobustLoss::Huber(c) => {
                if s <= c * c {
                    s
                } else {
                    2.0 * c * s.sqrt() - c * c
                }
            }
            RobustLoss::Cauchy(c) => c * c * (s / (c * c)).ln_1p(),
        }
    }

    /// `rho'(s)`: the weight of the residual in iteratively re-weighted least squares.
    #[inline]
    fn weight(self, s: f64) -> f64 {
        match self {
            RobustLoss::Trivial => 1.0,
            RobustLoss::Huber(c) => {
                if s <= c * c {
                    1.0
                } else {
                    c / s.sqrt()
                }
            }
            RobustLoss::Cauchy(c) => 1.0 / (1.0 + s / (c * c)),
        }
    }
}

/// Settings of [`refine_pose_with`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RefineOptions {
    pub max_iterations: usize,
    pub loss: RobustLoss,
}

impl Default for RefineOptions {
    fn default() -> Self {
        RefineOptions { max_iterations: 100, loss: RobustLoss::Trivial }
    }
}

/// Levenberg-Marquardt refinement of `initial` minimising the sum of squared pixel
/// reprojection errors (plain least squares: meant for inliers; see [`refine_pose_with`]
/// for a robust loss). Pairs beyond the shorter of `pixels`, `points` are ignored. With
/// fewer than three usable correspondences the initial pose is returned unchanged.
pub fn refine_pose(camera: &Camera, pixels: &[(f64, f64)], points: &[Vector3<f64>], initial: &Pose, max_iterations: usize) -> Pose {
    refine_pose_with(camera, pixels, points, initial, &RefineOptions { max_iterations, loss: RobustLoss::Trivial })
}

/// [`refine_pose`] with a choice of robust loss.
pub fn refine_pose_with(camera: &Camera, pixels: &[(f64, f64)], points: &[Vector3<f64>], initial: &Pose, opts: &RefineOptions) -> Pose {
    let n = pixels.len().min(points.len());
    let all: Vec<usize> = (0..n).collect();
    refine_pose_indexed(camera, pixels, points, &all, initial, opts)
}

/// Mean Euclidean pixel reprojection error of `pose` over the correspondences; infinite if
/// a point is behind the camera, NaN when there are none.
pub fn mean_reprojection_error(camera: &Camera, pixels: &[(f64, f64)], points: &[Vector3<f64>], pose: &Pose) -> f64 {
    let n = pixels.len().min(points.len());
    if n == 0 {
        return f64::NAN;
    }
    let r = pose.rotation.to_rotation_matrix().into_inner();
    let mut sum = 0.0;
    for i in 0..n {
        match camera.project(&(r * points[i] + pose.translation)) {
            Some(p) => sum += ((p.x - pixels[i].0).powi(2) + (p.y - pixels[i].1).powi(2)).sqrt(),
            None => return f64::INFINITY,
        }
    }
    sum / n as f64
}

/// The pixel of a camera-frame point and its Jacobian with respect to that point.
#[inline]
fn project_with_jacobian(camera: &Camera, xc: &Vector3<f64>) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
    let p = camera.project(xc)?;
    let zi = 1.0 / xc.z;
    let (u, v) = (xc.x * zi, xc.y * zi);
    let duv = Matrix2x3::new(zi, 0.0, -u * zi, 0.0, zi, -v * zi);
    let dpix = match camera.model {
        CameraModel::SimplePinhole | CameraModel::Pinhole => {
            let (fx, fy, _, _) = camera.focal_and_centre();
            Matrix2::new(fx, 0.0, 0.0, fy)
        }
        _ => {
            // Forward differences at the projection already computed: (p = project(u, v, 1)).
            let h = 1e-7 * (1.0 + u.abs().max(v.abs()));
            let cu = (camera.project(&Vector3::new(u + h, v, 1.0))? - p) / h;
            let cv = (camera.project(&Vector3::new(u, v + h, 1.0))? - p) / h;
            Matrix2::new(cu.x, cv.x, cu.y, cv.y)
        }
    };
    Some((p, dpix * duv))
}

/// Total robust cost; infinite if a participating point is behind the camera.
fn total_cost(camera: &Camera, pixels: &[(f64, f64)], points: &[Vector3<f64>], idx: &[usize], r: &Matrix3<f64>, t: &Vector3<f64>, loss: RobustLoss) -> f64 {
    let mut cost = 0.0;
    for &i in idx {
        match camera.project(&(r * points[i] + t)) {
            Some(p) => cost += loss.rho((p.x - pixels[i].0).powi(2) + (p.y - pixels[i].1).powi(2)),
            None => return f64::INFINITY,
        }
    }
    cost
}

/// The refinement on the correspondences `indices` (each below both lengths).
pub(crate) fn refine_pose_indexed(
    camera: &Camera,
    pixels: &[(f64, f64)],
    points: &[Vector3<f64>],
    indices: &[usize],
    initial: &Pose,
    opts: &RefineOptions,
) -> Pose {
    let mut q = initial.rotation;
    let mut t = initial.translation;
    let mut r = q.to_rotation_matrix().into_inner();
    // Only points in front at the start, with finite data, take part.
    let idx: Vec<usize> = indices
        .iter()
        .copied()
        .filter(|&i| {
            pixels[i].0.is_finite() && pixels[i].1.is_finite() && camera.project(&(r * points[i] + t)).is_some_and(|p| p.x.is_finite() && p.y.is_finite())
        })
        .collect();
    if idx.len() < 3 || !(r.iter().all(|v| v.is_finite()) && t.iter().all(|v| v.is_finite())) {
        return *initial;
    }
    let loss = opts.loss;
    let mut cost = total_cost(camera, pixels, points, &idx, &r, &t, loss);
    if !cost.is_finite() {
        return *initial;
    }
    let mut lambda = 1e-4;
    for _ in 0..opts.max_iterations {
        if cost == 0.0 {
            break;
        }
        // Normal equations at the current pose.
        // Upper triangle of J^T W J and J^T W r, accumulated by hand (two rows per point).
        let mut hu = [[0.0f64; 6]; 6];
        let mut gv = [0.0f64; 6];
        for &i in &idx {
            let xr = r * points[i];
            let xc = xr + t;
            let Some((p, jp)) = project_with_jacobian(camera, &xc) else { continue };
            let (r0, r1) = (p.x - pixels[i].0, p.y - pixels[i].1);
            let w = loss.weight(r0 * r0 + r1 * r1);
            // d x_cam / d(omega, dt) = [-[xr]_x | I].
            let jr = jp * Matrix3::new(0.0, xr.z, -xr.y, -xr.z, 0.0, xr.x, xr.y, -xr.x, 0.0);
            let j0 = [jr[(0, 0)], jr[(0, 1)], jr[(0, 2)], jp[(0, 0)], jp[(0, 1)], jp[(0, 2)]];
            let j1 = [jr[(1, 0)], jr[(1, 1)], jr[(1, 2)], jp[(1, 0)], jp[(1, 1)], jp[(1, 2)]];
            for a in 0..6 {
                let (wa0, wa1) = (w * j0[a], w * j1[a]);
                for b in a..6 {
                    hu[a][b] += wa0 * j0[b] + wa1 * j1[b];
                }
                gv[a] += wa0 * r0 + wa1 * r1;
            }
        }
        let h = Matrix6::from_fn(|a, b| if a <= b { hu[a][b] } else { hu[b][a] });
        let g = Vector6::from_column_slice(&gv);
        if !(h.iter().all(|v| v.is_finite()) && g.iter().all(|v| v.is_finite())) {
            break;
        }
        let mut accepted = false;
        let mut converged = false;
        for _ in 0..12 {
            let mut a = h;
            for k in 0..6 {
                a[(k, k)] += lambda * h[(k, k)].max(1e-9);
            }
            let Some(chol) = a.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let delta = chol.solve(&(-g));
            let omega = Vector3::new(delta[0], delta[1], delta[2]);
            let dt = Vector3::new(delta[3], delta[4], delta[5]);
            let q_new = UnitQuaternion::new_normalize((UnitQuaternion::from_scaled_axis(omega) * q).into_inner());
            let r_new = q_new.to_rotation_matrix().into_inner();
            let t_new = t + dt;
            let new_cost = total_cost(camera, pixels, points, &idx, &r_new, &t_new, loss);
            if new_cost < cost {
                converged = cost - new_cost <= 1e-10 * cost || (omega.norm() < 1e-14 && dt.norm() <= 1e-14 * (1.0 + t.norm()));
                q = q_new;
                r = r_new;
                t = t_new;
                cost = new_cost;
                lambda = (lambda * 0.1).max(1e-12);
                accepted = true;
                break;
            }
            lambda *= 10.0;
            if lambda > 1e12 {
                break;
            }
        }
        if !accepted || converged {
            break;
        }
    }
    Pose { rotation: q, translation: t }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::synthetic::{cameras, scene};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn perturb(rng: &mut ChaCha8Rng, pose: &Pose, rot_deg: f64, trans: f64) -> Pose {
        let axis = Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)).normalize();
        let dq = UnitQuaternion::from_scaled_axis(axis * rot_deg.to_radians());
        let dt = Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)) * trans;
        Pose { rotation: dq * pose.rotation, translation: pose.translation + dt }
    }

    #[test]
    fn converges_to_the_exact_pose_for_every_camera_model() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        for cam in cameras() {
            for _ in 0..5 {
                let s = scene(&mut rng, &cam, 60, 0.0, 0.0);
                let start = perturb(&mut rng, &s.pose, 3.0, 0.3);
                let refined = refine_pose(&cam, &s.pixels, &s.points, &start, 100);
                assert!(refined.rotation_error_deg(&s.pose) < 1e-7, "{:?} {}", cam.model, refined.rotation_error_deg(&s.pose));
                assert!(refined.position_error(&s.pose) < 1e-7 * s.mean_depth, "{:?}", cam.model);
                assert!(mean_reprojection_error(&cam, &s.pixels, &s.points, &refined) < 1e-6);
            }
        }
    }

    #[test]
    fn noisy_refinement_reaches_the_noise_floor() {
        let mut rng = ChaCha8Rng::seed_from_u64(22);
        for cam in cameras() {
            let s = scene(&mut rng, &cam, 300, 0.0, 1.0);
            let start = perturb(&mut rng, &s.pose, 2.0, 0.2);
            let before = mean_reprojection_error(&cam, &s.pixels, &s.points, &start);
            let refined = refine_pose(&cam, &s.pixels, &s.points, &start, 50);
            let after = mean_reprojection_error(&cam, &s.pixels, &s.points, &refined);
            let at_truth = mean_reprojection_error(&cam, &s.pixels, &s.points, &s.pose);
            assert!(after < before && after <= at_truth + 1e-9, "{:?}: {before} {after} {at_truth}", cam.model);
            // The mean of a 2D unit Gaussian's norm is sqrt(pi/2) ~ 1.25.
            assert!((after - 1.25).abs() < 0.15, "{after}");
            assert!(refined.rotation_error_deg(&s.pose) < 0.1 && refined.position_error(&s.pose) < 0.002 * s.mean_depth);
        }
    }

    #[test]
    fn robust_losses_resist_outliers() {
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        let cam = &cameras()[2];
        let s = scene(&mut rng, cam, 300, 0.15, 1.0);
        let start = perturb(&mut rng, &s.pose, 0.5, 0.05);
        let plain = refine_pose(cam, &s.pixels, &s.points, &start, 50);
        let cauchy = refine_pose_with(cam, &s.pixels, &s.points, &start, &RefineOptions { max_iterations: 50, loss: RobustLoss::Cauchy(2.0) });
        let huber = refine_pose_with(cam, &s.pixels, &s.points, &start, &RefineOptions { max_iterations: 50, loss: RobustLoss::Huber(2.0) });
        assert!(cauchy.rotation_error_deg(&s.pose) < plain.rotation_error_deg(&s.pose));
        assert!(cauchy.rotation_error_deg(&s.pose) < 0.1, "{}", cauchy.rotation_error_deg(&s.pose));
        assert!(huber.rotation_error_deg(&s.pose) < plain.rotation_error_deg(&s.pose));
    }

    #[test]
    fn degenerate_and_edge_inputs() {
        let cam = &cameras()[0];
        let mut rng = ChaCha8Rng::seed_from_u64(24);
        let s = scene(&mut rng, cam, 2, 0.0, 0.0);
        let start = perturb(&mut rng, &s.pose, 1.0, 0.1);
        // Too few correspondences: unchanged.
        assert_eq!(refine_pose(cam, &s.pixels, &s.points, &start, 10), start);
        assert!(mean_reprojection_error(cam, &[], &[], &start).is_nan());
        // A point behind the camera: infinite mean error, and it does not take part.
        let mut s = scene(&mut rng, cam, 50, 0.0, 0.0);
        let behind = s.pose.inverse().transform(&Vector3::new(0.1, 0.1, -3.0));
        s.points.push(behind);
        s.pixels.push((320.0, 240.0));
        assert_eq!(mean_reprojection_error(cam, &s.pixels, &s.points, &s.pose), f64::INFINITY);
        let refined = refine_pose(cam, &s.pixels, &s.points, &perturb(&mut rng, &s.pose, 0.5, 0.05), 50);
        assert!(refined.rotation_error_deg(&s.pose) < 1e-6);
    }
}
