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

/// One line of a poses file.
pub fn format_pose_line(name: &str, pose: &Pose) -> String {
    let q = pose.qvec();
    let t = pose.tvec();
    format!("{name} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}", q[0], q[1], q[2], q[3], t[0], t[1], t[2])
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
    fn pose_centre_inverse_and_file_round_trip() {
        let rot = UnitQuaternion::from_euler_angles(0.1, -0.4, 0.7);
        let centre = Vector3::new(1.0, 2.0, -3.0);
        let pose = Pose { rotation: rot, translation: -(rot * centre) };
        assert!((pose.center() - centre).norm() < 1e-12);
        let p = Vector3::new(0.3, 0.2, 5.0);
        assert!((pose.inverse().transform(&pose.transform(&p)) - p).norm() < 1e-12);
        let dir = std::env::temp_dir().join(format!("semloc-poses-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("poses.txt");
        std::fs::write(&f, format!("{}\n", format_pose_line("a b.jpg", &pose).replacen("a b.jpg", "ab.jpg", 1))).unwrap();
        let back = read_poses(&f).unwrap();
        assert!(back["ab.jpg"].rotation_error_deg(&pose) < 1e-6 && back["ab.jpg"].position_error(&pose) < 1e-6);
        std::fs::write(&f, "x.jpg 1 0 0 0 1 2\n").unwrap();
        assert!(read_poses(&f).unwrap_err().to_string().contains("poses.txt:1"));
        std::fs::remove_dir_all(&dir).ok();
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
