//! Pinhole cameras in the COLMAP / visuallocalization.net convention.
//!
//! World frame of the scene: X along the street, Y across it (to the left when looking
//! down +X), Z up, metres, ground at Z = 0. Camera frame: x right, y down, z forward.
//! Pose: `x_cam = R x_world + t`. Pixel convention: the centre of the top-left pixel is
//! (0.5, 0.5), so pixel (i, j) (column, row) is sampled at (i + 0.5, j + 0.5).

use crate::geom::V3;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion};
use serde::Serialize;

#[derive(Clone, Debug)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// World-to-camera rotation.
    pub rotation: Rotation3<f64>,
    /// World-to-camera translation.
    pub translation: V3,
}

/// How a camera was placed (for scene.json and tests).
#[derive(Clone, Debug, Serialize)]
pub struct Placement {
    pub name: String,
    pub position: [f64; 3],
    pub yaw_deg: f64,
    pub pitch_deg: f64,
    pub roll_deg: f64,
}

impl Camera {
    /// The toolkit's default intrinsics: f = 0.9 * width, principal point at the centre.
    pub fn default_intrinsics(width: u32, height: u32) -> (f64, f64, f64, f64) {
        let f = 0.9 * width as f64;
        (f, f, width as f64 / 2.0, height as f64 / 2.0)
    }

    /// Camera at `position` looking along yaw (about +Z, 0 = +X, positive turns left
    /// towards +Y), pitch (positive looks up) and roll (about the viewing direction).
    pub fn look(width: u32, height: u32, position: V3, yaw_deg: f64, pitch_deg: f64, roll_deg: f64) -> Camera {
        let (fx, fy, cx, cy) = Self::default_intrinsics(width, height);
        let (y, p, r) = (yaw_deg.to_radians(), pitch_deg.to_radians(), roll_deg.to_radians());
        let fwd = V3::new(p.cos() * y.cos(), p.cos() * y.sin(), p.sin());
        let right0 = fwd.cross(&V3::z()).normalize();
        let down0 = fwd.cross(&right0);
        // Roll: rotate right/down about the forward axis.
        let right = right0 * r.cos() + down0 * r.sin();
        let down = fwd.cross(&right);
        let cam_to_world = Matrix3::from_columns(&[right, down, fwd]);
        let rotation = Rotation3::from_matrix_unchecked(cam_to_world.transpose());
        let translation = -(rotation * position);
        Camera { width, height, fx, fy, cx, cy, rotation, translation }
    }

    pub fn from_pose(width: u32, height: u32, fx: f64, fy: f64, cx: f64, cy: f64, q: [f64; 4], t: [f64; 3]) -> Camera {
        let uq = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
        Camera { width, height, fx, fy, cx, cy, rotation: uq.to_rotation_matrix(), translation: V3::from(t) }
    }

    /// The same camera in a frame whose origin is at `-offset` of this one's
    /// (`x' = x + offset`): `x_cam = R x + t = R x' + (t - R offset)`. A street rendered
    /// in its own frame is placed in a district this way.
    pub fn moved_by(&self, offset: V3) -> Camera {
        Camera { translation: self.translation - self.rotation * offset, ..self.clone() }
    }

    /// Camera centre in world coordinates.
    pub fn centre(&self) -> V3 {
        -(self.rotation.inverse() * self.translation)
    }

    /// Viewing direction (camera +z) in world coordinates.
    pub fn forward(&self) -> V3 {
        self.rotation.inverse() * V3::z()
    }

    /// (qw, qx, qy, qz) of the world-to-camera rotation, qw >= 0.
    pub fn quaternion(&self) -> [f64; 4] {
        let q = UnitQuaternion::from_rotation_matrix(&self.rotation);
        let q = q.quaternion();
        let s = if q.w < 0.0 { -1.0 } else { 1.0 };
        [s * q.w, s * q.i, s * q.j, s * q.k]
    }

    /// World ray direction through continuous pixel coordinates (u, v), scaled so that its
    /// camera-frame z component is 1 (the ray parameter is the z-depth).
    #[inline]
    pub fn ray_dir(&self, u: f64, v: f64) -> V3 {
        let dc = V3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0);
        self.rotation.inverse() * dc
    }

    /// Projects a world point: (u, v, z) with (u, v) continuous pixel coordinates.
    pub fn project(&self, x: &V3) -> Option<(f64, f64, f64)> {
        let pc = self.rotation * x + self.translation;
        if pc.z <= 1e-9 {
            return None;
        }
        Some((self.fx * pc.x / pc.z + self.cx, self.fy * pc.y / pc.z + self.cy, pc.z))
    }

    /// World point at z-depth `z` through continuous pixel coordinates (u, v).
    pub fn backproject(&self, u: f64, v: f64, z: f64) -> V3 {
        let pc = V3::new((u - self.cx) / self.fx * z, (v - self.cy) / self.fy * z, z);
        self.rotation.inverse() * (pc - self.translation)
    }
}
