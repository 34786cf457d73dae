//! A plan view of a map: the map seen from above, for a person who wants to know where a
//! photo was taken. Pure geometry on poses and points; the server ([`crate::bundle`]'s
//! readers at the edge) feeds it.
//!
//! "Up" is what gravity would say. A map from SfM has an arbitrary frame, so up is the
//! mean of its registered cameras' up directions (image rows run top to bottom, so a
//! camera's up is its -y axis in the world): people hold cameras roughly level. A map in
//! surveyed coordinates (built at known poses, or aligned with `mapper align`) has a
//! vertical axis already, the survey's z, and that is used instead; only its sign comes
//! from the cameras, because surveys differ on it (strecha's z points down: its cameras'
//! mean up is -z to within 8 degrees; the synthetic street's points up).

use nalgebra::Vector3;

use crate::geometry::Pose;

/// Where the up direction of a plan came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum UpSource {
    /// The mean up direction of the map's registered cameras.
    Cameras,
    /// The z axis of surveyed coordinates, signed by the cameras.
    SurveyZ,
}

/// A right-handed frame whose third axis is up: plan coordinates are the first two.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlanFrame {
    pub up: Vector3<f64>,
    /// The plan's first axis (drawn to the right).
    pub right: Vector3<f64>,
    /// The plan's second axis (drawn upwards on the page): `up x right`.
    pub forward: Vector3<f64>,
    pub up_source: UpSource,
}

/// A camera's up direction in the world: minus its image's y axis.
pub fn camera_up(pose: &Pose) -> Vector3<f64> {
    pose.rotation.inverse() * Vector3::new(0.0, -1.0, 0.0)
}

/// A camera's viewing direction in the world: its z axis.
pub fn camera_viewing_direction(pose: &Pose) -> Vector3<f64> {
    pose.rotation.inverse() * Vector3::z()
}

impl PlanFrame {
    /// The plan frame of a map with these registered cameras. `surveyed`: the map's
    /// coordinates are a survey's, whose z is vertical. Without cameras, up is +z.
    pub fn of_cameras<'a>(poses: impl IntoIterator<Item = &'a Pose>, surveyed: bool) -> PlanFrame {
        let sum: Vector3<f64> = poses.into_iter().map(camera_up).sum();
        let mean_up = sum.try_normalize(1e-9);
        let (up, up_source) = match (surveyed, mean_up) {
            (true, Some(m)) => (Vector3::z() * m.z.signum(), UpSource::SurveyZ),
            (true, None) => (Vector3::z(), UpSource::SurveyZ),
            (false, Some(m)) => (m, UpSource::Cameras),
            (false, None) => (Vector3::z(), UpSource::SurveyZ),
        };
        // The world axis least aligned with up, made horizontal, is the plan's right: a
        // choice that depends on the up direction only, so the same map always gives the
        // same picture.
        let seed = [Vector3::x(), Vector3::y(), Vector3::z()].into_iter().min_by(|a, b| a.dot(&up).abs().total_cmp(&b.dot(&up).abs())).unwrap_or_else(Vector3::x);
        let right = (seed - up * seed.dot(&up)).normalize();
        let forward = up.cross(&right);
        PlanFrame { up, right, forward, up_source }
    }

    /// A world point's plan coordinates (right, forward).
    pub fn project(&self, p: &Vector3<f64>) -> [f64; 2] {
        [p.dot(&self.right), p.dot(&self.forward)]
    }

    /// A point's height above the plan (along up).
    pub fn height(&self, p: &Vector3<f64>) -> f64 {
        p.dot(&self.up)
    }

    /// Where a camera stands on the plan and which way it looks: its centre's plan
    /// coordinates and the heading of its viewing direction, in degrees counter-clockwise
    /// from the plan's right axis (`None` for a camera looking straight up or down).
    pub fn camera(&self, pose: &Pose) -> ([f64; 2], Option<f64>) {
        let d = camera_viewing_direction(pose);
        let [x, y] = [d.dot(&self.right), d.dot(&self.forward)];
        let heading = (x.hypot(y) > 1e-6).then(|| y.atan2(x).to_degrees());
        (self.project(&pose.center()), heading)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, UnitQuaternion};

    /// A level camera at `center` looking along the horizontal direction `heading`
    /// (radians from +x, counter-clockwise about +z), in a z-up world, then carried into
    /// another frame by `world`.
    fn level_camera(center: Vector3<f64>, heading: f64, world: &Rotation3<f64>) -> Pose {
        let look = Vector3::new(heading.cos(), heading.sin(), 0.0);
        let down = -Vector3::z();
        let right = down.cross(&look);
        // Rows of the world-to-camera rotation: the camera's x (right), y (down), z (look).
        let r = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_rows(&[right.transpose(), down.transpose(), look.transpose()]));
        let r = r * world.inverse();
        let c = world * center;
        let rotation = UnitQuaternion::from_rotation_matrix(&r);
        Pose { rotation, translation: -(rotation * c) }
    }

    #[test]
    fn level_cameras_give_their_world_up_and_headings() {
        let world = Rotation3::from_euler_angles(0.7, -0.4, 1.9);
        let cams: Vec<Pose> = (0..6).map(|i| level_camera(Vector3::new(i as f64, 2.0 * i as f64, 1.5), 0.3 * i as f64, &world)).collect();
        let frame = PlanFrame::of_cameras(&cams, false);
        assert_eq!(frame.up_source, UpSource::Cameras);
        assert!((frame.up - world * Vector3::z()).norm() < 1e-9, "up {:?}", frame.up);
        // The plan is a rotation of the world's horizontal plane: distances and turns between
        // cameras are kept.
        let (p0, h0) = frame.camera(&cams[0]);
        for (i, cam) in cams.iter().enumerate().skip(1) {
            let (p, h) = frame.camera(cam);
            let d = ((p[0] - p0[0]).powi(2) + (p[1] - p0[1]).powi(2)).sqrt();
            assert!((d - (5.0 * (i * i) as f64).sqrt()).abs() < 1e-9);
            let turn = (h.unwrap() - h0.unwrap()).rem_euclid(360.0);
            assert!((turn - (0.3 * i as f64).to_degrees()).abs() < 1e-6, "camera {i}: turn {turn}");
            assert!((frame.height(&cam.center()) - 1.5).abs() < 1e-9);
        }
    }

    #[test]
    fn a_survey_keeps_its_z_with_the_cameras_sign() {
        // Cameras tilted 10 degrees: the survey's axis wins over their mean.
        let tilt = Rotation3::from_euler_angles(0.17, 0.0, 0.0);
        let cams: Vec<Pose> = (0..3).map(|i| level_camera(Vector3::new(i as f64, 0.0, 0.0), 1.0, &tilt)).collect();
        let frame = PlanFrame::of_cameras(&cams, true);
        assert_eq!((frame.up, frame.up_source), (Vector3::z(), UpSource::SurveyZ));
        // A survey whose z points down (as strecha's): up is -z.
        let flip = Rotation3::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
        let cams: Vec<Pose> = (0..3).map(|i| level_camera(Vector3::new(i as f64, 0.0, 0.0), 1.0, &flip)).collect();
        let frame = PlanFrame::of_cameras(&cams, true);
        assert_eq!(frame.up, -Vector3::z());
        // Either way the frame is right-handed, so the plan is not a mirror image.
        assert!((frame.right.cross(&frame.forward) - frame.up).norm() < 1e-12);
    }

    #[test]
    fn a_map_without_cameras_is_seen_along_z() {
        let frame = PlanFrame::of_cameras(&[], false);
        assert_eq!(frame.up, Vector3::z());
        assert_eq!(frame.project(&Vector3::new(1.0, 2.0, 3.0)), [1.0, 2.0]);
        // A camera looking straight down has a place on the plan but no heading.
        let rows = nalgebra::Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
        let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rows));
        let c = Vector3::new(4.0, 5.0, 10.0);
        let (p, heading) = frame.camera(&Pose { rotation, translation: -(rotation * c) });
        assert!((p[0] - 4.0).abs() < 1e-12 && (p[1] - 5.0).abs() < 1e-12);
        assert_eq!(heading, None);
    }
}
