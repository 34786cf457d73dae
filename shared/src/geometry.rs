//! Plain geometry on nalgebra types: rigid poses (world-to-camera, COLMAP's and
//! visuallocalization.net's convention), the poses file format, homographies.

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// A world-to-camera rigid transform: x_cam = R x_world + t.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub rotation: UnitQuaternion<f64>,
    pub translation: Vector3<f64>,
}

impl Pose {
    pub fn identity() -> Self {
        Pose { rotation: UnitQuaternion::identity(), translation: Vector3::zeros() }
    }

    /// From COLMAP's (qw, qx, qy, qz) and (tx, ty, tz).
    pub fn from_qt(q: [f64; 4], t: [f64; 3]) -> Self {
        Pose {
            rotation: UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3])),
            translation: Vector3::new(t[0], t[1], t[2]),
        }
    }

    /// (qw, qx, qy, qz), with qw >= 0.
    pub fn qvec(&self) -> [f64; 4] {
        let q = self.rotation.quaternion();
        let s = if q.w < 0.0 { -1.0 } else { 1.0 };
        [s * q.w, s * q.i, s * q.j, s * q.k]
    }

    pub fn tvec(&self) -> [f64; 3] {
        [self.translation.x, self.translation.y, self.translation.z]
    }

    pub fn transform(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p + self.translation
    }

    /// The camera centre in world coordinates: -R^T t.
    pub fn center(&self) -> Vector3<f64> {
        -(self.rotation.inverse() * self.translation)
    }

    pub fn inverse(&self) -> Pose {
        let r = self.rotation.inverse();
        Pose { rotation: r, translation: -(r * self.translation) }
    }

    /// Angle of the relative rotation, in degrees.
    pub fn rotation_error_deg(&self, other: &Pose) -> f64 {
        self.rotation.angle_to(&other.rotation).to_degrees()
    }

    /// Distance between the camera centres.
    pub fn position_error(&self, other: &Pose) -> f64 {
        (self.center() - other.center()).norm()
    }
}

/// A 7-DoF similarity x' = s R x + t.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Similarity {
    pub scale: f64,
    pub rotation: UnitQuaternion<f64>,
    pub translation: Vector3<f64>,
}

impl Similarity {
    pub fn apply(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.scale * (self.rotation * p) + self.translation
    }

    /// A world-to-camera pose of the source frame expressed in the target frame (the
    /// camera's own frame is rescaled with the world, so depths are in target units).
    pub fn transform_pose(&self, pose: &Pose) -> Pose {
        let rotation = pose.rotation * self.rotation.inverse();
        Pose { rotation, translation: self.scale * pose.translation - rotation * self.translation }
    }
}

/// The least-squares similarity mapping `from[i]` to `to[i]` (Umeyama 1991); needs at
/// least three non-collinear points.
pub fn fit_similarity(from: &[Vector3<f64>], to: &[Vector3<f64>]) -> Option<Similarity> {
    let n = from.len();
    if n < 3 || to.len() != n {
        return None;
    }
    let mean = |v: &[Vector3<f64>]| v.iter().fold(Vector3::zeros(), |a, b| a + b) / n as f64;
    let (mf, mt) = (mean(from), mean(to));
    let mut cov = Matrix3::zeros();
    let mut var = 0.0;
    for (a, b) in from.iter().zip(to) {
        let (da, db) = (a - mf, b - mt);
        cov += db * da.transpose();
        var += da.norm_squared();
    }
    cov /= n as f64;
    var /= n as f64;
    let svd = cov.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = u * d * vt;
    let sv = svd.singular_values;
    if var <= 1e-18 || sv[1] <= 1e-12 * sv[0].max(1e-300) {
        return None;
    }
    let scale = (sv[0] * d[(0, 0)] + sv[1] * d[(1, 1)] + sv[2] * d[(2, 2)]) / var;
    let rotation = UnitQuaternion::from_matrix(&r);
    Some(Similarity { scale, rotation, translation: mt - scale * (rotation * mf) })
}

/// The 3D point seen at normalised image coordinates `views[k].1` by the camera with
/// world-to-camera pose `views[k].0`: the linear least-squares (DLT) triangulation of
/// x ~ [R | t] X over all views (Hartley and Zisserman, Sec. 12.2). `None` for fewer than
/// two views, rays that do not constrain a point (no baseline), or a point behind a camera.
pub fn triangulate(views: &[(Pose, nalgebra::Vector2<f64>)]) -> Option<Vector3<f64>> {
    if views.len() < 2 {
        return None;
    }
    let mut ata = nalgebra::Matrix4::<f64>::zeros();
    for (pose, x) in views {
        let r = pose.rotation.to_rotation_matrix();
        let p = nalgebra::Matrix3x4::from_columns(&[r.matrix().column(0).into(), r.matrix().column(1).into(), r.matrix().column(2).into(), pose.translation]);
        for row in [p.row(0) - x.x * p.row(2), p.row(1) - x.y * p.row(2)] {
            let row = row.transpose();
            ata += row * row.transpose();
        }
    }
    let eigen = nalgebra::SymmetricEigen::new(ata);
    let mut order: Vec<usize> = (0..4).collect();
    order.sort_by(|&a, &b| eigen.eigenvalues[a].total_cmp(&eigen.eigenvalues[b]));
    // A second null direction means the rays meet along a line (no baseline).
    if eigen.eigenvalues[order[1]] <= 1e-12 * eigen.eigenvalues[order[3]].max(1e-300) {
        return None;
    }
    let h = eigen.eigenvectors.column(order[0]);
    if h[3].abs() < 1e-15 {
        return None;
    }
    let point = Vector3::new(h[0] / h[3], h[1] / h[3], h[2] / h[3]);
    views.iter().all(|(pose, _)| pose.transform(&point).z > 0.0).then_some(point)
}

/// Reads a poses file: `name qw qx qy qz tx ty tz` per line (world-to-camera); `#` comments.
pub fn read_poses(path: &Path) -> Result<BTreeMap<String, Pose>> {
    let mut out = BTreeMap::new();
    for (lineno, fields) in crate::files::read_records(path)? {
        let bad = |why: &str| Error::Invalid(format!("{}:{lineno}: {why} (expected `name qw qx qy qz tx ty tz`)", path.display()));
        if fields.len() != 8 {
            return Err(bad(&format!("{} fields", fields.len())));
        }
        let v: Vec<f64> = fields[1..].iter().map(|f| f.parse::<f64>()).collect::<std::result::Result<_, _>>().map_err(|_| bad("a value is not a number"))?;
        if v.iter().any(|x| !x.is_finite()) || v[..4].iter().map(|x| x * x).sum::<f64>() < 1e-12 {
            return Err(bad("the quaternion must be non-zero and all values finite"));
        }
        out.insert(fields[0].clone(), Pose::from_qt([v[0], v[1], v[2], v[3]], [v[4], v[5], v[6]]));
    }
    Ok(out)
}

/// One line of a poses file. Values are written exactly (the shortest decimal that reads
/// back as the same f64): with survey coordinates of millions of metres (UTM), nine
/// decimals of the quaternion would move a camera centre by millimetres.
pub fn format_pose_line(name: &str, pose: &Pose) -> String {
    let q = pose.qvec();
    let t = pose.tvec();
    format!("{name} {} {} {} {} {} {} {}", q[0], q[1], q[2], q[3], t[0], t[1], t[2])
}

/// Applies a 3x3 homography to a point; `None` when it maps to infinity.
pub fn apply_homography(h: &Matrix3<f64>, x: f64, y: f64) -> Option<(f64, f64)> {
    let p = h * Vector3::new(x, y, 1.0);
    (p.z.abs() > 1e-12).then(|| (p.x / p.z, p.y / p.z))
}

/// A similarity about a centre: rotate by `angle_deg`, scale by `scale`, in pixel coordinates.
pub fn similarity_about(cx: f64, cy: f64, angle_deg: f64, scale: f64) -> Matrix3<f64> {
    let (s, c) = angle_deg.to_radians().sin_cos();
    let to_origin = Matrix3::new(1.0, 0.0, -cx, 0.0, 1.0, -cy, 0.0, 0.0, 1.0);
    let back = Matrix3::new(1.0, 0.0, cx, 0.0, 1.0, cy, 0.0, 0.0, 1.0);
    let rs = Matrix3::new(scale * c, -scale * s, 0.0, scale * s, scale * c, 0.0, 0.0, 0.0, 1.0);
    back * rs * to_origin
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn triangulation_recovers_a_point_seen_from_several_cameras() {
        let point = Vector3::new(0.4, -0.3, 6.0);
        let views: Vec<(Pose, nalgebra::Vector2<f64>)> = (0..4)
            .map(|k| {
                let centre = Vector3::new(k as f64 - 1.5, 0.2 * k as f64, 0.0);
                let rotation = UnitQuaternion::from_euler_angles(0.02 * k as f64, -0.1 * k as f64, 0.05);
                let pose = Pose { rotation, translation: -(rotation * centre) };
                let c = pose.transform(&point);
                (pose, nalgebra::Vector2::new(c.x / c.z, c.y / c.z))
            })
            .collect();
        assert!((triangulate(&views).unwrap() - point).norm() < 1e-9);
        assert!(triangulate(&views[..1]).is_none());
        // The same camera twice: no baseline.
        assert!(triangulate(&[views[0], views[0]]).is_none());
        // Rays that meet behind the cameras give no point.
        let behind = Vector3::new(0.4, -0.3, -6.0);
        let views_behind: Vec<_> = views.iter().map(|(pose, _)| {
            let c = pose.transform(&behind);
            (*pose, nalgebra::Vector2::new(c.x / c.z, c.y / c.z))
        }).collect();
        assert!(triangulate(&views_behind).is_none());
    }

    #[test]
    fn pose_centre_inverse_and_file_round_trip() {
        let rot = UnitQuaternion::from_euler_angles(0.1, -0.4, 0.7);
        let centre = Vector3::new(1.0, 2.0, -3.0);
        let pose = Pose { rotation: rot, translation: -(rot * centre) };
        assert!((pose.center() - centre).norm() < 1e-12);
        let p = Vector3::new(0.3, 0.2, 5.0);
        assert!((pose.inverse().transform(&pose.transform(&p)) - p).norm() < 1e-12);
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("poses.txt");
        std::fs::write(&f, format!("{}\n", format_pose_line("a b.jpg", &pose).replacen("a b.jpg", "ab.jpg", 1))).unwrap();
        let back = read_poses(&f).unwrap();
        assert!(back["ab.jpg"].rotation_error_deg(&pose) < 1e-6 && back["ab.jpg"].position_error(&pose) < 1e-6);
        // A camera in UTM coordinates keeps its centre to well under a millimetre.
        let utm = Pose { rotation: rot, translation: -(rot * Vector3::new(451_234.567, 5_401_234.891, 212.3)) };
        std::fs::write(&f, format!("{}\n", format_pose_line("utm.jpg", &utm))).unwrap();
        let back = read_poses(&f).unwrap();
        assert!(back["utm.jpg"].position_error(&utm) < 1e-6, "{} m", back["utm.jpg"].position_error(&utm));
        std::fs::write(&f, "x.jpg 1 0 0 0 1 2\n").unwrap();
        assert!(read_poses(&f).unwrap_err().to_string().contains("poses.txt:1"));
    }

    #[test]
    fn similarity_fit_recovers_a_known_transform_and_moves_poses_with_it() {
        let truth = Similarity { scale: 2.5, rotation: UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1), translation: Vector3::new(1.0, -4.0, 0.5) };
        let from: Vec<Vector3<f64>> = (0..9).map(|i| Vector3::new(i as f64, (i * i) as f64 * 0.1, (i % 3) as f64)).collect();
        let to: Vec<Vector3<f64>> = from.iter().map(|p| truth.apply(p)).collect();
        let fit = fit_similarity(&from, &to).unwrap();
        assert!((fit.scale - 2.5).abs() < 1e-9 && fit.rotation.angle_to(&truth.rotation) < 1e-9 && (fit.translation - truth.translation).norm() < 1e-9);
        let rot = UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3);
        let pose = Pose { rotation: rot, translation: -(rot * Vector3::new(3.0, 1.0, -2.0)) };
        let moved = fit.transform_pose(&pose);
        assert!((moved.center() - truth.apply(&pose.center())).norm() < 1e-9);
        // A world point keeps its image: same direction in the camera, depth scaled.
        let p = Vector3::new(0.5, 0.7, 4.0);
        let (a, b) = (pose.transform(&p), moved.transform(&truth.apply(&p)));
        assert!((b - 2.5 * a).norm() < 1e-9);
        assert!(fit_similarity(&from[..2], &to[..2]).is_none());
    }

    #[test]
    fn similarity_keeps_centre_and_rotates() {
        let h = similarity_about(100.0, 50.0, 90.0, 2.0);
        let (x, y) = apply_homography(&h, 100.0, 50.0).unwrap();
        assert!((x - 100.0).abs() < 1e-9 && (y - 50.0).abs() < 1e-9);
        let (x, y) = apply_homography(&h, 101.0, 50.0).unwrap();
        assert!((x - 100.0).abs() < 1e-9 && (y - 52.0).abs() < 1e-9, "{x} {y}");
    }
}
