//! Featuremetric keypoint refinement, after Lindenberger et al., "Pixel-Perfect
//! Structure-from-Motion with Featuremetric Refinement" (ICCV 2021): a query keypoint moves
//! to where the query's dense descriptor map agrees best with the descriptor of the map
//! keypoint it was matched to, within one network pixel of where it was detected. The
//! detector's peak says where the image has a corner; the descriptors say where the
//! query sees the same thing as the map.
//!
//! The extractor keeps a 3x3 patch of its descriptor map around each keypoint
//! ([`super::FeatureSet::patches`]); the descriptor between the samples is their bilinear
//! interpolation, and the offset maximises its cosine with the reference.

use nalgebra::Vector3;

use super::Keypoint;
use crate::camera::Camera;
use crate::geometry::Pose;

/// Samples per side of a descriptor patch, one network pixel apart, the keypoint in the middle.
pub const PATCH_SIDE: usize = 3;
/// Samples per patch.
pub const PATCH_LEN: usize = PATCH_SIDE * PATCH_SIDE;
/// The farthest a keypoint moves, in network pixels at its detection level (the patch's
/// half-width: beyond it the descriptor map is not kept).
pub const MAX_SHIFT: f32 = 1.0;

/// The patch around (x, y): `sample(x, y, out)` writes the `dim` values of the descriptor
/// map at (x, y) into `out`; the samples are at offsets -1, 0, +1 in x and y, row-major.
pub fn sample_patch(dim: usize, x: f32, y: f32, sample: impl Fn(f32, f32, &mut [f32])) -> Vec<f32> {
    let mut patch = vec![0f32; PATCH_LEN * dim];
    let half = (PATCH_SIDE / 2) as f32;
    for (k, out) in patch.chunks_mut(dim).enumerate() {
        let (i, j) = ((k % PATCH_SIDE) as f32 - half, (k / PATCH_SIDE) as f32 - half);
        sample(x + i, y + j, out);
    }
    patch
}

/// Keypoint `i`'s patch in `patches`, the patches of a set of `len` keypoints of `dim`
/// values ([`super::FeatureSet::patches`]); `None` when `patches` is not that (empty: the
/// set has none).
pub fn patch_of(patches: &[f32], dim: usize, len: usize, i: usize) -> Option<&[f32]> {
    let patch_len = PATCH_LEN * dim;
    if i >= len || patches.len() != len * patch_len {
        return None;
    }
    patches.get(i * patch_len..(i + 1) * patch_len)
}

/// Where the descriptor of keypoint `k` of an extractor that keeps patches (R2D2, DISK)
/// was sampled, in original pixels from the keypoint: those sample their descriptor maps
/// at the detector's integer peak and move only the keypoint to its sub-pixel position
/// (within half a network pixel), so the peak is the keypoint's nearest network pixel.
/// Zero for integer keypoints.
pub fn descriptor_sampling_offset(k: &Keypoint) -> (f64, f64) {
    let scale = k.scale as f64;
    if scale <= 0.0 {
        return (0.0, 0.0);
    }
    // Network pixel u sits at original (u + 0.5) * scale - 0.5 (crate::image::Resized::to_original).
    let offset = |x: f32| {
        let u = (x as f64 + 0.5) / scale - 0.5;
        (u.round() - u) * scale
    };
    (offset(k.x), offset(k.y))
}

/// Where the image that holds `keypoint` (the reference view, with `reference_camera` at
/// `reference_pose`) sampled its descriptor, relative to the projection of its 3D point
/// `point`, carried into the original pixels of another view (`camera` at `pose`: the
/// query, or another image of the point's track); `None` when the point is behind either
/// camera.
///
/// Two things put the descriptor away from the point's projection. Dense extractors
/// sample it at the detector's integer peak and refine only the keypoint
/// ([`descriptor_sampling_offset`]), up to half a network pixel. And the keypoint itself
/// is off the projection by its reprojection error: its detection noise, which the
/// triangulation from several views averaged out. Without both, a keypoint refined
/// against this descriptor would move to the reference keypoint's detection, noise
/// included, rather than to the point.
///
/// The offset is carried through the scene ([`pixel_offset_in_view`]), so that the other
/// view's distance, rotation about its axis and lens are accounted for.
pub fn reference_offset_in_view(reference_camera: &Camera, reference_pose: &Pose, keypoint: &Keypoint, point: &Vector3<f64>, camera: &Camera, pose: &Pose) -> Option<(f64, f64)> {
    let (sx, sy) = descriptor_sampling_offset(keypoint);
    pixel_offset_in_view(reference_camera, reference_pose, (keypoint.x as f64 + sx, keypoint.y as f64 + sy), point, camera, pose)
}

/// The offset of `pixel` of a reference view (`reference_camera` at `reference_pose`)
/// from the projection of `point` there, carried into another view (`camera` at `pose`):
/// `pixel` cast back to the point's depth in the reference camera (a surface facing that
/// camera, which offsets of a few pixels make a small assumption) and projected into the
/// other view, less the point's projection there. `None` when the point is behind either
/// camera.
pub fn pixel_offset_in_view(reference_camera: &Camera, reference_pose: &Pose, pixel: (f64, f64), point: &Vector3<f64>, camera: &Camera, pose: &Pose) -> Option<(f64, f64)> {
    let in_reference = reference_pose.transform(point);
    if in_reference.z <= 0.0 {
        return None;
    }
    let projected = camera.project(&pose.transform(point))?;
    let ray = reference_camera.unproject(pixel.0, pixel.1);
    let cast = reference_pose.inverse().transform(&(Vector3::new(ray.x, ray.y, 1.0) * in_reference.z));
    let seen = camera.project(&pose.transform(&cast))?;
    Some((seen.x - projected.x, seen.y - projected.y))
}

/// The four patch samples around offset (dx, dy) and their bilinear weights.
fn corners(dx: f64, dy: f64) -> [(usize, f64); 4] {
    let half = (PATCH_SIDE / 2) as f64;
    let cell = |d: f64| {
        let u = (d + half).clamp(0.0, (PATCH_SIDE - 1) as f64);
        let i = (u.floor() as usize).min(PATCH_SIDE - 2);
        (i, u - i as f64)
    };
    let ((i, fx), (j, fy)) = (cell(dx), cell(dy));
    let at = |i: usize, j: usize| j * PATCH_SIDE + i;
    [(at(i, j), (1.0 - fx) * (1.0 - fy)), (at(i + 1, j), fx * (1.0 - fy)), (at(i, j + 1), (1.0 - fx) * fy), (at(i + 1, j + 1), fx * fy)]
}

/// Grid steps of the coarse-to-fine search, in network pixels: each searches +-2 steps of
/// the level above around its best, down to 0.01 px.
const SEARCH_STEPS: [f64; 4] = [0.25, 0.05, 0.01, 0.002];

/// The offset (dx, dy), within [`MAX_SHIFT`] network pixels of the keypoint, at which the
/// patch's interpolated descriptor f has the largest cosine with `reference`, and that
/// cosine; `None` for an empty or zero patch or reference, and where the best offset is
/// on the patch's border.
///
/// f is a bilinear combination of four samples c_k with weights w_k, so <f, r> = sum w_k
/// <c_k, r> and |f|^2 = sum w_k w_l <c_k, c_l>: the dot products are computed once and
/// every offset tried costs a few multiplications. The search is a grid of 0.25 px, then
/// finer grids around the best down to 0.002 px.
pub fn featuremetric_offset(patch: &[f32], dim: usize, reference: &[f32]) -> Option<((f32, f32), f64)> {
    if dim == 0 || patch.len() != PATCH_LEN * dim || reference.len() != dim {
        return None;
    }
    let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum::<f64>();
    let sample = |k: usize| &patch[k * dim..(k + 1) * dim];
    let reference_norm = dot(reference, reference).sqrt();
    let with_reference: Vec<f64> = (0..PATCH_LEN).map(|k| dot(sample(k), reference)).collect();
    let gram: [[f64; PATCH_LEN]; PATCH_LEN] = std::array::from_fn(|k| std::array::from_fn(|l| dot(sample(k), sample(l))));
    if reference_norm <= 0.0 || gram.iter().enumerate().all(|(k, row)| row[k] <= 0.0) {
        return None;
    }
    let cosine = |dx: f64, dy: f64| {
        let c = corners(dx, dy);
        let along: f64 = c.iter().map(|&(k, w)| w * with_reference[k]).sum();
        let norm2: f64 = c.iter().map(|&(k, wk)| c.iter().map(|&(l, wl)| wk * wl * gram[k][l]).sum::<f64>()).sum();
        if norm2 > 0.0 {
            along / (norm2.sqrt() * reference_norm)
        } else {
            f64::NEG_INFINITY
        }
    };
    let limit = MAX_SHIFT as f64;
    let (mut best, mut best_cos) = ((0.0, 0.0), cosine(0.0, 0.0));
    let mut span = limit;
    for step in SEARCH_STEPS {
        let (cx, cy) = best;
        let n = (span / step).round() as i64;
        for j in -n..=n {
            for i in -n..=n {
                let (x, y) = ((cx + i as f64 * step).clamp(-limit, limit), (cy + j as f64 * step).clamp(-limit, limit));
                let c = cosine(x, y);
                if c > best_cos {
                    (best, best_cos) = ((x, y), c);
                }
            }
        }
        span = 2.0 * step;
    }
    // A best offset on the patch's border is no maximum: the cosine may go on rising
    // beyond it, where the patch does not reach.
    if best.0.abs() >= limit || best.1.abs() >= limit {
        return None;
    }
    Some(((best.0 as f32, best.1 as f32), best_cos))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A descriptor map that changes linearly with position (bilinear interpolation of
    /// it is exact): f(x, y) = base + x gx + y gy.
    fn linear_field(x: f32, y: f32, out: &mut [f32]) {
        for (c, v) in out.iter_mut().enumerate() {
            let c = c as f32;
            *v = (0.3 * c).sin() + 0.5 + x * (0.7 * c + 0.2).cos() * 0.4 + y * (1.3 * c + 0.5).sin() * 0.4;
        }
    }

    #[test]
    fn the_offset_is_where_the_map_shows_the_reference_descriptor() {
        let dim = 8;
        // The reference descriptor is the map's at a known offset from the keypoint.
        for (dx, dy) in [(0.3, -0.4), (-0.77, 0.12), (0.0, 0.0), (0.98, -0.97)] {
            let patch = sample_patch(dim, 0.0, 0.0, linear_field);
            let mut reference = vec![0.0; dim];
            linear_field(dx, dy, &mut reference);
            let ((fx, fy), cos) = featuremetric_offset(&patch, dim, &reference).unwrap();
            assert!((fx - dx).abs() < 0.005 && (fy - dy).abs() < 0.005, "found ({fx}, {fy}), true ({dx}, {dy})");
            assert!(cos > 0.999_999, "{cos}");
        }
    }

    #[test]
    fn the_search_stays_within_the_patch_and_refuses_what_it_cannot_use() {
        let dim = 8;
        let patch = sample_patch(dim, 0.0, 0.0, linear_field);
        let mut far = vec![0.0; dim];
        linear_field(2.5, -3.0, &mut far);
        // The reference is beyond the patch: its best offset is on the border, which is no maximum.
        assert!(featuremetric_offset(&patch, dim, &far).is_none(), "a reference beyond the patch");
        let mut near = vec![0.0; dim];
        linear_field(0.9, -0.6, &mut near);
        let ((fx, fy), _) = featuremetric_offset(&patch, dim, &near).unwrap();
        assert!(fx.abs() < MAX_SHIFT && fy.abs() < MAX_SHIFT && (fx - 0.9).abs() < 0.01 && (fy + 0.6).abs() < 0.01, "({fx}, {fy})");
        assert!(featuremetric_offset(&patch, dim, &vec![0.0; dim]).is_none(), "a zero reference");
        assert!(featuremetric_offset(&patch[..dim], dim, &far).is_none(), "a short patch");
        assert!(featuremetric_offset(&vec![0.0; PATCH_LEN * dim], dim, &far).is_none(), "a zero patch");
    }

    #[test]
    fn patches_are_sampled_row_major_around_the_keypoint() {
        let patch = sample_patch(2, 5.0, 7.0, |x, y, out| out.copy_from_slice(&[x, y]));
        let expected: Vec<f32> = [(4., 6.), (5., 6.), (6., 6.), (4., 7.), (5., 7.), (6., 7.), (4., 8.), (5., 8.), (6., 8.)].iter().flat_map(|&(x, y)| [x, y]).collect();
        assert_eq!(patch, expected);
        let two: Vec<f32> = patch.iter().chain(&patch).map(|v| v + 1.0).collect();
        assert_eq!(patch_of(&two, 2, 2, 1), Some(&two[18..]));
        assert_eq!(patch_of(&two, 2, 2, 2), None, "past the last keypoint");
        assert_eq!(patch_of(&two, 2, 3, 0), None, "patches that are not the set's");
        assert_eq!(patch_of(&[], 2, 2, 0), None, "a set without patches");
    }

    #[test]
    fn the_descriptor_of_a_sub_pixel_keypoint_was_sampled_at_its_nearest_network_pixel() {
        use super::super::Keypoint;
        let at = |x: f32, y: f32| Keypoint { x, y, scale: 2.0, score: 1.0, reliability: 1.0, repeatability: 1.0 };
        // Network pixel 10 is original pixel 20.5; 10.25 is 21.0 and 9.75 is 20.0.
        let (dx, dy) = descriptor_sampling_offset(&at(21.0, 20.0));
        assert!((dx + 0.5).abs() < 1e-9 && (dy - 0.5).abs() < 1e-9, "{dx} {dy}");
        let (dx, dy) = descriptor_sampling_offset(&at(20.5, 4.5));
        assert!(dx.abs() < 1e-9 && dy.abs() < 1e-9, "integer keypoints: {dx} {dy}");
    }

    /// A map keypoint detected 0.4 px right of its point's projection, its descriptor read
    /// at its nearest network pixel (0.25 px left of it at scale 2: network pixel u sits
    /// at (u + 0.5) * 2 - 0.5): the descriptor is 0.15 px right of the point in the map
    /// image, the same from the same pose, half that in a query twice as far away, turned
    /// with a query turned about its axis, and nothing behind the query.
    #[test]
    fn the_reference_offset_is_measured_from_the_point_and_carried_through_the_scene() {
        use crate::camera::{Camera, CameraModel};
        use crate::geometry::Pose;
        use nalgebra::Vector3;
        use nalgebra::UnitQuaternion;
        let camera = Camera { model: CameraModel::SimplePinhole, width: 640, height: 480, params: vec![500.0, 320.0, 240.0] };
        let point = Vector3::new(0.3, -0.2, 0.0);
        let at = |z: f64, roll: f64| {
            let rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll);
            Pose { rotation, translation: rotation * Vector3::new(0.0, 0.0, z) }
        };
        let map_pose = at(4.0, 0.0);
        let projected = camera.project(&map_pose.transform(&point)).unwrap();
        let peak = ((projected.x + 0.4 + 0.5) / 2.0 - 0.5).round();
        // Choose the keypoint so that its nearest network pixel is 0.25 px left of it.
        let x = (peak + 0.5) * 2.0 - 0.5 + 0.25;
        let y = (((projected.y + 0.5) / 2.0 - 0.5).round() + 0.5) * 2.0 - 0.5;
        let keypoint = Keypoint { x: x as f32, y: y as f32, scale: 2.0, score: 1.0, reliability: 1.0, repeatability: 1.0 };
        let (dx_map, dy_map) = (x - 0.25 - projected.x, y - projected.y);
        let offset = |query_pose: &Pose| reference_offset_in_view(&camera, &map_pose, &keypoint, &point, &camera, query_pose);
        let close = |(ox, oy): (f64, f64), (ex, ey): (f64, f64)| (ox - ex).abs() < 1e-4 && (oy - ey).abs() < 1e-4;
        assert!(close(offset(&map_pose).unwrap(), (dx_map, dy_map)), "{:?} against ({dx_map}, {dy_map})", offset(&map_pose));
        assert!(close(offset(&at(8.0, 0.0)).unwrap(), (dx_map / 2.0, dy_map / 2.0)), "{:?}", offset(&at(8.0, 0.0)));
        // World-to-camera turned by +90 deg about z: the map's +x is the query's +y.
        let turned = offset(&at(4.0, std::f64::consts::FRAC_PI_2)).unwrap();
        assert!(close(turned, (-dy_map, dx_map)), "{turned:?} against ({dx_map}, {dy_map})");
        assert!(offset(&at(-1.0, 0.0)).is_none());
    }
}
