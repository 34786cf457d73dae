//! Minimal absolute pose solver: Lambda Twist P3P (Persson and Nordberg, "Lambda Twist:
//! An Accurate Fast Robust Perspective Three Point (P3P) Solver", ECCV 2018).
//!
//! Given three bearings `y_i` (unit vectors in the camera frame) and their world points
//! `x_i`, find the depths `lambda_i > 0` with `lambda_i y_i = R x_i + t`. The three
//! distance constraints `|lambda_i y_i - lambda_j y_j|^2 = |x_i - x_j|^2` are two
//! homogeneous quadrics in the depths; Lambda Twist finds the degenerate member of their
//! pencil (one real root of a cubic), factors it into two planes through the origin, and
//! intersects each plane with one quadric (a quadratic in a depth ratio). Every depth
//! triple is polished by a few Gauss-Newton steps on the three constraints before the
//! rotation is recovered from the two difference vectors and their cross product.
//!
//! Implementation notes (beyond the paper): the eigenvectors of the rank-2 matrix are
//! taken as the best-conditioned cross product of two rows of `D0 - sigma I` (robust when an
//! eigenvector has a small last component, where the paper's closed form divides by almost
//! zero); the cubic root is polished by Newton steps; nothing non-finite is ever returned.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use crate::geometry::Pose;

/// Lambda Twist P3P. `bearings` are directions in the camera frame (normalised here, so
/// any positive scale is accepted), `points` the matching world points. Returns up to four
/// world-to-camera poses with all three points in front of the camera (positive depths);
/// none for degenerate input (collinear or coincident points, non-finite values).
pub fn p3p(bearings: &[Vector3<f64>; 3], points: &[Vector3<f64>; 3]) -> Vec<Pose> {
    let mut out = [(Matrix3::zeros(), Vector3::zeros()); 4];
    let n = p3p_raw(bearings, points, &mut out);
    out[..n].iter().map(|(r, t)| pose_from_rt(r, t)).collect()
}

/// A pose from a (near-)orthonormal rotation matrix and a translation.
pub(crate) fn pose_from_rt(r: &Matrix3<f64>, t: &Vector3<f64>) -> Pose {
    Pose { rotation: UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r)), translation: *t }
}

/// The allocation-free core: writes up to four (R, t) solutions into `out` and returns how
/// many. R is orthonormal to about machine precision.
pub(crate) fn p3p_raw(bearings: &[Vector3<f64>; 3], points: &[Vector3<f64>; 3], out: &mut [(Matrix3<f64>, Vector3<f64>); 4]) -> usize {
    let mut y = [Vector3::zeros(); 3];
    for k in 0..3 {
        let norm = bearings[k].norm();
        if !(norm > 0.0 && norm.is_finite()) {
            return 0;
        }
        y[k] = bearings[k] / norm;
    }
    let x = points;
    if x.iter().any(|p| !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite())) {
        return 0;
    }

    let dx12 = x[0] - x[1];
    let dx13 = x[0] - x[2];
    let dx23 = x[1] - x[2];
    let a12 = dx12.norm_squared();
    let a13 = dx13.norm_squared();
    let a23 = dx23.norm_squared();
    let b12 = y[0].dot(&y[1]);
    let b13 = y[0].dot(&y[2]);
    let b23 = y[1].dot(&y[2]);

    // The world triangle; collinear or coincident points have no (unique) pose.
    let cross_x = dx12.cross(&dx13);
    let scale = a12.max(a13).max(a23);
    if !(scale > 0.0) || cross_x.norm_squared() <= 1e-20 * scale * scale {
        return 0;
    }
    let xx = Matrix3::from_columns(&[dx12, dx13, cross_x]);
    let Some(xx_inv) = xx.try_inverse() else { return 0 };

    // The two homogeneous quadrics lambda^T D1 lambda = 0 and lambda^T D2 lambda = 0:
    // D1 from a23 * E12 - a12 * E23, D2 from a23 * E13 - a13 * E23.
    let d1 = Matrix3::new(a23, -a23 * b12, 0.0, -a23 * b12, a23 - a12, a12 * b23, 0.0, a12 * b23, -a12);
    let d2 = Matrix3::new(a23, 0.0, -a23 * b13, 0.0, -a13, a13 * b23, -a23 * b13, a13 * b23, a23 - a13);

    // det(D1 + gamma D2) = c3 gamma^3 + c2 gamma^2 + c1 gamma + c0, from the cofactors.
    let cof1 = cofactors(&d1);
    let cof2 = cofactors(&d2);
    let c3 = d2.column(0).dot(&cof2.column(0));
    let c2 = d1.component_mul(&cof2).sum();
    let c1 = d2.component_mul(&cof1).sum();
    let c0 = d1.column(0).dot(&cof1.column(0));
    if !(c3.abs() > 0.0) || !c3.is_finite() {
        return 0;
    }
    let Some(gamma) = cubic_real_root(c2 / c3, c1 / c3, c0 / c3) else { return 0 };

    let d0 = d1 + d2 * gamma;
    let Some((e1, e2, sig1, sig2)) = eig3x3_known0(&d0) else { return 0 };
    let ratio = -sig2 / sig1;
    if !(ratio >= 0.0) || !ratio.is_finite() {
        return 0;
    }
    let mut s = ratio.sqrt();

    let mut n = 0;
    for _ in 0..2 {
        // lambda lies on the plane u . lambda = 0.
        let u = e1 - e2 * s;
        s = -s;
        let (u1, u2, u3) = (u.x, u.y, u.z);
        // Solve for whichever of lambda1, lambda2 has the larger coefficient.
        let switch = u1.abs() < u2.abs();
        let (w0, w1, qa, qb, qc);
        if !switch {
            // lambda1 = w0 lambda2 + w1 lambda3, tau = lambda3 / lambda2, quadric a13 E12 - a12 E13.
            if u1 == 0.0 {
                continue;
            }
            w0 = -u2 / u1;
            w1 = -u3 / u1;
            qa = (a13 - a12) * w1 * w1 + 2.0 * a12 * b13 * w1 - a12;
            qb = 2.0 * (a13 - a12) * w0 * w1 - 2.0 * a13 * b12 * w1 + 2.0 * a12 * b13 * w0;
            qc = (a13 - a12) * w0 * w0 - 2.0 * a13 * b12 * w0 + a13;
        } else {
            // lambda2 = w0 lambda1 + w1 lambda3, tau = lambda3 / lambda1, quadric a13 E23 - a23 E13.
            w0 = -u1 / u2;
            w1 = -u3 / u2;
            qa = a13 * w1 * w1 + a13 - 2.0 * a13 * b23 * w1 - a23;
            qb = 2.0 * a13 * w0 * w1 - 2.0 * a13 * b23 * w0 + 2.0 * a23 * b13;
            qc = a13 * w0 * w0 - a23;
        }
        let Some((taus, count)) = quadratic_roots(qa, qb, qc) else { continue };
        for &tau in &taus[..count] {
            if !(tau > 0.0) {
                continue;
            }
            let (mut l1, mut l2, mut l3);
            if !switch {
                let den = tau * (tau - 2.0 * b23) + 1.0;
                if !(den > 0.0) {
                    continue;
                }
                l2 = (a23 / den).sqrt();
                l3 = tau * l2;
                l1 = w0 * l2 + w1 * l3;
            } else {
                let den = tau * (tau - 2.0 * b13) + 1.0;
                if !(den > 0.0) {
                    continue;
                }
                l1 = (a13 / den).sqrt();
                l3 = tau * l1;
                l2 = w0 * l1 + w1 * l3;
            }
            if !(l1 > 0.0 && l2 > 0.0 && l3 > 0.0) {
                continue;
            }
            refine_depths(&mut l1, &mut l2, &mut l3, [a12, a13, a23], [b12, b13, b23]);
            if !(l1 > 0.0 && l2 > 0.0 && l3 > 0.0 && l1.is_finite() && l2.is_finite() && l3.is_finite()) {
                continue;
            }
            let v1 = y[0] * l1 - y[1] * l2;
            let v2 = y[0] * l1 - y[2] * l3;
            let yy = Matrix3::from_columns(&[v1, v2, v1.cross(&v2)]);
            let r = orthonormalize(&(yy * xx_inv));
            let t = ((y[0] * l1 - r * x[0]) + (y[1] * l2 - r * x[1]) + (y[2] * l3 - r * x[2])) / 3.0;
            if !(r.iter().all(|v| v.is_finite()) && t.iter().all(|v| v.is_finite())) {
                continue;
            }
            // The same solution can come twice from a double root.
            if out[..n].iter().any(|(r0, t0)| (r0 - r).abs().max() < 1e-12 && (t0 - t).norm() <= 1e-12 * (1.0 + t.norm())) {
                continue;
            }
            if n < 4 {
                out[n] = (r, t);
                n += 1;
            }
        }
    }
    n
}

/// The cofactor matrix (columns are cross products of the other two columns).
fn cofactors(m: &Matrix3<f64>) -> Matrix3<f64> {
    let (c0, c1, c2) = (m.column(0).into_owned(), m.column(1).into_owned(), m.column(2).into_owned());
    Matrix3::from_columns(&[c1.cross(&c2), c2.cross(&c0), c0.cross(&c1)])
}

/// One real root of x^3 + b x^2 + c x + d, polished by Newton steps.
fn cubic_real_root(b: f64, c: f64, d: f64) -> Option<f64> {
    if !(b.is_finite() && c.is_finite() && d.is_finite()) {
        return None;
    }
    let p = c - b * b / 3.0;
    let q = (2.0 * b * b * b - 9.0 * b * c) / 27.0 + d;
    let disc = q * q / 4.0 + p * p * p / 27.0;
    let mut x = if disc > 0.0 {
        let sq = disc.sqrt();
        (-0.5 * q + sq).cbrt() + (-0.5 * q - sq).cbrt() - b / 3.0
    } else if p < 0.0 {
        // Three real roots: the largest, by the trigonometric formula.
        let arg = (3.0 * q / (2.0 * p) * (-3.0 / p).sqrt()).clamp(-1.0, 1.0);
        2.0 * (-p / 3.0).sqrt() * (arg.acos() / 3.0).cos() - b / 3.0
    } else {
        // p == 0 and q == 0: a triple root.
        -b / 3.0
    };
    for _ in 0..4 {
        let f = ((x + b) * x + c) * x + d;
        let df = (3.0 * x + 2.0 * b) * x + c;
        if df == 0.0 || f == 0.0 {
            break;
        }
        let step = f / df;
        if !step.is_finite() {
            break;
        }
        x -= step;
        if step.abs() <= 1e-16 * x.abs().max(1.0) {
            break;
        }
    }
    x.is_finite().then_some(x)
}

/// Real roots of a x^2 + b x + c (numerically stable form); tolerates a slightly negative
/// discriminant (a double root) and a vanishing leading coefficient.
fn quadratic_roots(a: f64, b: f64, c: f64) -> Option<([f64; 2], usize)> {
    let scale = a.abs().max(b.abs()).max(c.abs());
    if !(scale > 0.0) || !scale.is_finite() {
        return None;
    }
    let (a, b, c) = (a / scale, b / scale, c / scale);
    if a.abs() < 1e-14 {
        return (b.abs() > 1e-14).then(|| ([-c / b, 0.0], 1));
    }
    let disc = b * b - 4.0 * a * c;
    if disc < -1e-12 {
        return None;
    }
    let sq = disc.max(0.0).sqrt();
    let q = -0.5 * (b + if b >= 0.0 { sq } else { -sq });
    if q == 0.0 {
        return Some(([0.0, 0.0], 1));
    }
    let r1 = q / a;
    let r2 = c / q;
    if disc <= 1e-12 {
        Some(([0.5 * (r1 + r2), 0.0], 1))
    } else {
        Some(([r1, r2], 2))
    }
}

/// Eigenvectors and eigenvalues of a symmetric 3x3 matrix with one zero eigenvalue: the
/// two non-zero ones, ordered |sig1| >= |sig2|.
fn eig3x3_known0(m: &Matrix3<f64>) -> Option<(Vector3<f64>, Vector3<f64>, f64, f64)> {
    // Characteristic polynomial sigma (sigma^2 + p1 sigma + p0).
    let p1 = -m.trace();
    let p0 = m[(0, 0)] * m[(1, 1)] + m[(0, 0)] * m[(2, 2)] + m[(1, 1)] * m[(2, 2)]
        - m[(0, 1)] * m[(0, 1)]
        - m[(0, 2)] * m[(0, 2)]
        - m[(1, 2)] * m[(1, 2)];
    let disc = (p1 * p1 / 4.0 - p0).max(0.0).sqrt();
    let mut sig1 = -p1 / 2.0 + disc;
    let mut sig2 = -p1 / 2.0 - disc;
    if sig1.abs() < sig2.abs() {
        std::mem::swap(&mut sig1, &mut sig2);
    }
    if !(sig1.abs() > 0.0) {
        return None;
    }
    let e1 = null_vector(&(m - Matrix3::identity() * sig1))?;
    let mut e2 = null_vector(&(m - Matrix3::identity() * sig2))?;
    // Keep them orthogonal (they are in exact arithmetic).
    e2 -= e1 * e1.dot(&e2);
    let n2 = e2.norm();
    if !(n2 > 0.0) {
        return None;
    }
    Some((e1, e2 / n2, sig1, sig2))
}

/// Unit null vector of a rank-2 3x3 matrix: the largest cross product of two of its rows.
fn null_vector(a: &Matrix3<f64>) -> Option<Vector3<f64>> {
    let r0 = a.row(0).transpose();
    let r1 = a.row(1).transpose();
    let r2 = a.row(2).transpose();
    let cands = [r0.cross(&r1), r0.cross(&r2), r1.cross(&r2)];
    let best = cands.iter().max_by(|p, q| p.norm_squared().total_cmp(&q.norm_squared()))?;
    let n = best.norm();
    (n > 0.0 && n.is_finite()).then(|| best / n)
}

/// Gauss-Newton on the three distance constraints
/// `lambda_i^2 + lambda_j^2 - 2 b_ij lambda_i lambda_j = a_ij`.
fn refine_depths(l1: &mut f64, l2: &mut f64, l3: &mut f64, a: [f64; 3], b: [f64; 3]) {
    let [a12, a13, a23] = a;
    let [b12, b13, b23] = b;
    let tol = 1e-15 * (a12 + a13 + a23);
    for _ in 0..5 {
        let r = Vector3::new(
            *l1 * *l1 + *l2 * *l2 - 2.0 * b12 * *l1 * *l2 - a12,
            *l1 * *l1 + *l3 * *l3 - 2.0 * b13 * *l1 * *l3 - a13,
            *l2 * *l2 + *l3 * *l3 - 2.0 * b23 * *l2 * *l3 - a23,
        );
        if r.abs().sum() <= tol {
            return;
        }
        let j = Matrix3::new(
            2.0 * (*l1 - b12 * *l2),
            2.0 * (*l2 - b12 * *l1),
            0.0,
            2.0 * (*l1 - b13 * *l3),
            0.0,
            2.0 * (*l3 - b13 * *l1),
            0.0,
            2.0 * (*l2 - b23 * *l3),
            2.0 * (*l3 - b23 * *l2),
        );
        let Some(step) = j.lu().solve(&r) else { return };
        if !step.iter().all(|v| v.is_finite()) {
            return;
        }
        *l1 -= step.x;
        *l2 -= step.y;
        *l3 -= step.z;
    }
}

/// An exactly orthonormal rotation from an almost-orthonormal matrix (through a unit
/// quaternion).
fn orthonormalize(r: &Matrix3<f64>) -> Matrix3<f64> {
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r));
    q.to_rotation_matrix().into_inner()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_rotation(rng: &mut ChaCha8Rng) -> UnitQuaternion<f64> {
        let q = nalgebra::Quaternion::new(
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
        );
        UnitQuaternion::from_quaternion(q)
    }

    /// A random pose and three points in front of it (within a 60 degree half-angle cone,
    /// depths 0.5 to 10), as (pose, bearings, world points).
    fn random_instance(rng: &mut ChaCha8Rng) -> (Pose, [Vector3<f64>; 3], [Vector3<f64>; 3]) {
        let rotation = random_rotation(rng);
        let centre = Vector3::new(rng.random_range(-10.0..10.0), rng.random_range(-10.0..10.0), rng.random_range(-10.0..10.0));
        let pose = Pose { rotation, translation: -(rotation * centre) };
        let inv = pose.inverse();
        let mut bearings = [Vector3::zeros(); 3];
        let mut points = [Vector3::zeros(); 3];
        for k in 0..3 {
            let tan = 60f64.to_radians().tan();
            let b = loop {
                let b = Vector3::new(rng.random_range(-tan..tan), rng.random_range(-tan..tan), 1.0);
                if (b.x * b.x + b.y * b.y).sqrt() <= tan {
                    break b.normalize();
                }
            };
            let depth = rng.random_range(0.5..10.0);
            bearings[k] = b;
            points[k] = inv.transform(&(b * depth));
        }
        (pose, bearings, points)
    }

    fn best_match(sols: &[Pose], truth: &Pose) -> Option<(f64, f64)> {
        sols.iter()
            .map(|s| (s.rotation_error_deg(truth), (s.translation - truth.translation).norm() / truth.translation.norm().max(1e-12)))
            .min_by(|a, b| a.0.total_cmp(&b.0))
    }

    #[test]
    fn true_pose_is_among_solutions_in_random_trials() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let trials = 10_000;
        let mut ok = 0;
        let mut max_solutions = 0;
        let mut elapsed = std::time::Duration::ZERO;
        for _ in 0..trials {
            let (pose, bearings, points) = random_instance(&mut rng);
            let t0 = std::time::Instant::now();
            let sols = p3p(&bearings, &points);
            elapsed += t0.elapsed();
            max_solutions = max_solutions.max(sols.len());
            for s in &sols {
                // Every solution explains the three points exactly and puts them in front.
                for k in 0..3 {
                    let pc = s.transform(&points[k]);
                    assert!(pc.z > 0.0);
                    assert!((pc.normalize() - bearings[k]).norm() < 1e-6, "{:?}", pc.normalize() - bearings[k]);
                }
            }
            if let Some((rot, trans)) = best_match(&sols, &pose) {
                if rot < 1e-6 && trans < 1e-6 {
                    ok += 1;
                }
            }
        }
        assert!(max_solutions <= 4);
        let rate = ok as f64 / trials as f64;
        println!("P3P: true pose found in {ok}/{trials} trials; {:.3} us per call", elapsed.as_secs_f64() * 1e6 / trials as f64);
        assert!(rate > 0.99, "success rate {rate}");
    }

    #[test]
    fn bearing_scale_does_not_matter_and_a_known_case_solves() {
        let rotation = UnitQuaternion::from_euler_angles(0.2, -0.3, 0.5);
        let pose = Pose { rotation, translation: Vector3::new(0.1, -0.4, 3.0) };
        let points = [Vector3::new(1.0, 0.0, 2.0), Vector3::new(-1.0, 0.5, 1.0), Vector3::new(0.2, -0.7, 0.3)];
        let bearings = points.map(|p| pose.transform(&p) * 3.7);
        let sols = p3p(&bearings, &points);
        let (rot, trans) = best_match(&sols, &pose).unwrap();
        assert!(rot < 1e-8 && trans < 1e-8, "{rot} {trans}");
    }

    #[test]
    fn degenerate_inputs_give_no_nan_poses() {
        let bearings = [Vector3::new(0.0, 0.0, 1.0), Vector3::new(0.1, 0.0, 1.0).normalize(), Vector3::new(0.2, 0.0, 1.0).normalize()];
        let collinear = [Vector3::new(0.0, 0.0, 5.0), Vector3::new(1.0, 0.0, 5.0), Vector3::new(2.0, 0.0, 5.0)];
        assert!(p3p(&bearings, &collinear).is_empty());
        let coincident = [Vector3::new(1.0, 2.0, 3.0); 3];
        assert!(p3p(&bearings, &coincident).is_empty());
        let nan = [Vector3::new(f64::NAN, 0.0, 1.0), Vector3::new(1.0, 0.0, 5.0), Vector3::new(2.0, 1.0, 5.0)];
        assert!(p3p(&bearings, &nan).is_empty());
        let zero_bearing = [Vector3::zeros(), bearings[1], bearings[2]];
        assert!(p3p(&zero_bearing, &[Vector3::new(0.0, 0.0, 5.0), Vector3::new(1.0, 0.0, 5.0), Vector3::new(0.0, 1.0, 5.0)]).is_empty());
        // Identical bearings and nearly collinear points: whatever comes back is finite.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..2000 {
            let (_, mut b, mut p) = random_instance(&mut rng);
            match rng.random_range(0..3) {
                0 => b[2] = b[1],
                1 => p[2] = p[0] + (p[1] - p[0]) * rng.random_range(-2.0..2.0) + Vector3::new(1e-9, 0.0, 0.0),
                _ => {
                    b = [b[0]; 3];
                }
            }
            for s in p3p(&b, &p) {
                assert!(s.translation.iter().all(|v| v.is_finite()));
                assert!(s.rotation.coords.iter().all(|v| v.is_finite()));
            }
        }
    }
}
