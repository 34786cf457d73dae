//! Plain geometry on nalgebra types: homographies for now (poses and cameras join them
//! with the mapper and localizer).

use nalgebra::{Matrix3, Vector3};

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
    fn similarity_keeps_centre_and_rotates() {
        let h = similarity_about(100.0, 50.0, 90.0, 2.0);
        let (x, y) = apply_homography(&h, 100.0, 50.0).unwrap();
        assert!((x - 100.0).abs() < 1e-9 && (y - 50.0).abs() < 1e-9);
        let (x, y) = apply_homography(&h, 101.0, 50.0).unwrap();
        assert!((x - 100.0).abs() < 1e-9 && (y - 52.0).abs() < 1e-9, "{x} {y}");
    }
}
