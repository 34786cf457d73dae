//! Featuremetric refinement of the map's track keypoints (issue 25, item 4), after the
//! keypoint adjustment of Lindenberger et al., "Pixel-Perfect Structure-from-Motion with
//! Featuremetric Refinement" (ICCV 2021): each keypoint of a triangulated track moves to
//! where its descriptor patch agrees best with the descriptors of the track's other
//! keypoints, and the points are triangulated again from the moved keypoints. A
//! detector's peak carries its own noise into every point it observes; the descriptors
//! say where the images see the same thing.
//!
//! Each other keypoint's descriptor is measured from the point as the query side does
//! ([`reference_offset_in_view`]: where that image sampled it, relative to the point's
//! projection, carried into this image), and the keypoint moves by the mean over the
//! track's other keypoints of the same extractor.

use rayon::prelude::*;

use super::{DescribedImage, KeypointLayout};
use crate::camera::Camera;
use crate::colmap::ColmapModel;
use crate::features::featuremetric::{featuremetric_offset, patch_of, reference_offset_in_view};
use crate::geometry::Pose;
use crate::Result;

/// One keypoint's move: image (index into the images), extractor, keypoint, and its
/// position before and after, in original pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KeypointMove {
    pub image: usize,
    pub extractor: usize,
    pub keypoint: usize,
    pub from: (f32, f32),
    pub to: (f32, f32),
}

/// The moves of [`refine_track_keypoints`], and how many track keypoints it looked at.
#[derive(Clone, Debug, Default)]
pub struct TrackKeypointMoves {
    pub moves: Vec<KeypointMove>,
    pub track_keypoints: usize,
}

impl TrackKeypointMoves {
    /// The median move in original pixels (0 with none).
    pub fn median_shift_px(&self) -> f64 {
        if self.moves.is_empty() {
            return 0.0;
        }
        crate::evaluation::median(self.moves.iter().map(|m| ((m.to.0 - m.from.0) as f64).hypot((m.to.1 - m.from.1) as f64)).collect())
    }

    /// Every moved keypoint of `images` at its new position.
    pub fn apply(&self, images: &mut [DescribedImage]) {
        self.set(images, |m| m.to);
    }

    /// Every moved keypoint of `images` back where it was detected.
    pub fn undo(&self, images: &mut [DescribedImage]) {
        self.set(images, |m| m.from);
    }

    fn set(&self, images: &mut [DescribedImage], at: impl Fn(&KeypointMove) -> (f32, f32)) {
        for m in &self.moves {
            if let Some(k) = images.get_mut(m.image).and_then(|im| im.features.get_mut(m.extractor)).and_then(|s| s.keypoints.get_mut(m.keypoint)) {
                (k.x, k.y) = at(m);
            }
        }
    }
}

/// The featuremetric moves of the keypoints of `model`'s tracks (image ids are indices + 1
/// into `images`). A keypoint moves by the mean, over the track's keypoints of the same
/// extractor in other images, of the offset at which its descriptor patch shows that
/// keypoint's descriptor ([`featuremetric_offset`], within one network pixel, none from
/// an optimum on the patch's border) less where that image sampled the descriptor from
/// the point ([`reference_offset_in_view`]).
///
/// Only the keypoint that moves needs its patch; the others give their descriptors. So
/// the images are refined one at a time, and `patches_of(image, extractor)` gives that
/// image's patches of that extractor ([`crate::features::FeatureSet::patches`]'s layout;
/// empty, or any other length than the set's, for none: its keypoints stay) only while
/// its keypoints are refined: a map's patches, 9 descriptors per keypoint, never sit in
/// memory all at once.
pub fn refine_track_keypoints(images: &[DescribedImage], model: &ColmapModel, mut patches_of: impl FnMut(usize, usize) -> Result<Vec<f32>>) -> Result<TrackKeypointMoves> {
    let layout = KeypointLayout::new(images.iter().map(|im| im.features.iter().map(|f| f.len()).collect()).collect());
    let view = |image: usize| -> Option<(&Camera, &Pose)> {
        let im = model.images.get(&(image as u32 + 1))?;
        Some((model.cameras.get(&im.camera_id)?, &im.pose))
    };
    let tracks: Vec<_> = model.points.values().map(|p| (p, layout.locate_track(&p.track))).collect();
    // Per image, its track keypoints as (track, position in the track).
    let mut in_image: Vec<Vec<(usize, usize)>> = vec![Vec::new(); images.len()];
    for (t, (_, track)) in tracks.iter().enumerate() {
        for (position, &(image, _, _)) in track.iter().enumerate() {
            if let Some(list) = in_image.get_mut(image) {
                list.push((t, position));
            }
        }
    }
    let mut moves = Vec::new();
    for (image, keypoints) in in_image.iter().enumerate() {
        let Some((camera, pose)) = view(image).filter(|_| !keypoints.is_empty()) else { continue };
        let sets = &images[image].features;
        let patches = (0..sets.len()).map(|x| patches_of(image, x)).collect::<Result<Vec<_>>>()?;
        let moved: Vec<KeypointMove> = keypoints
            .par_iter()
            .filter_map(|&(t, position)| {
                let (point, track) = &tracks[t];
                let (_, x, k) = track[position];
                let set = &sets[x];
                let patch = patch_of(&patches[x], set.dim, set.len(), k)?;
                let keypoint = set.keypoints[k];
                let scale = keypoint.scale as f64;
                let (mut sum, mut n) = ((0.0, 0.0), 0usize);
                for &(other, xo, ko) in track {
                    if other == image || xo != x {
                        continue;
                    }
                    let reference = &images[other].features[xo];
                    let Some((other_camera, other_pose)) = view(other) else { continue };
                    let Some(((dx, dy), _)) = featuremetric_offset(patch, set.dim, reference.descriptor(ko)) else { continue };
                    let Some((ox, oy)) = reference_offset_in_view(other_camera, other_pose, &reference.keypoints[ko], &point.xyz, camera, pose) else { continue };
                    sum = (sum.0 + dx as f64 * scale - ox, sum.1 + dy as f64 * scale - oy);
                    n += 1;
                }
                (n > 0).then(|| {
                    let to = ((keypoint.x as f64 + sum.0 / n as f64) as f32, (keypoint.y as f64 + sum.1 / n as f64) as f32);
                    KeypointMove { image, extractor: x, keypoint: k, from: (keypoint.x, keypoint.y), to }
                })
            })
            .collect();
        moves.extend(moved);
    }
    let track_keypoints = tracks.iter().map(|(_, track)| track.len()).sum();
    Ok(TrackKeypointMoves { moves, track_keypoints })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{CameraModel, IntrinsicsSource};
    use crate::colmap::{ColmapImage, ColmapPoint};
    use crate::features::featuremetric::{descriptor_sampling_offset, sample_patch};
    use crate::features::{FeatureSet, Keypoint};
    use nalgebra::{UnitQuaternion, Vector3};
    use rand::{Rng, SeedableRng};

    /// Three views of 60 points, each keypoint detected up to 0.3 px from its point's
    /// exact projection at a network scale of 2; around each point every view's
    /// descriptor map is the same linear function of the pixel offset from the exact
    /// projection, and each descriptor was read at the keypoint's nearest network pixel.
    /// The views differ by a translation across their axes, so that offsets carry between
    /// them unchanged. The keypoints of the first two views (with patches) move to the
    /// exact projections; the third view's (no patches) serve as references and stay.
    /// The patches are given image by image, not held by the images.
    #[test]
    fn track_keypoints_move_to_where_the_views_see_the_same_thing() {
        let camera = Camera { model: CameraModel::SimplePinhole, width: 640, height: 480, params: vec![500.0, 320.0, 240.0] };
        let poses: Vec<Pose> = [-0.4, 0.0, 0.5].iter().map(|&x| Pose { rotation: UnitQuaternion::identity(), translation: Vector3::new(x, 0.1 * x, 0.0) }).collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let (dim, scale) = (8, 2.0f32);
        let mut sets: Vec<FeatureSet> = (0..3).map(|_| FeatureSet::new("r2d2", dim)).collect();
        let mut model = ColmapModel::default();
        model.cameras.insert(1, camera.clone());
        for (v, pose) in poses.iter().enumerate() {
            model.images.insert(v as u32 + 1, ColmapImage { name: format!("{v}.png"), camera_id: 1, pose: *pose, points2d: Vec::new() });
        }
        let mut exact = vec![Vec::new(); 3];
        for id in 0..60u64 {
            let point = Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-0.8..0.8), rng.random_range(4.0..7.0));
            let base: Vec<f32> = (0..dim).map(|_| rng.random_range(0.2..1.0)).collect();
            let gradients: Vec<(f32, f32)> = (0..dim).map(|_| (rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3))).collect();
            let field = |dx: f32, dy: f32, out: &mut [f32]| {
                for (c, v) in out.iter_mut().enumerate() {
                    *v = base[c] + dx * gradients[c].0 + dy * gradients[c].1;
                }
            };
            let mut track = Vec::new();
            for (v, pose) in poses.iter().enumerate() {
                let p = camera.project(&pose.transform(&point)).unwrap();
                let (ex, ey) = (p.x as f32, p.y as f32);
                let keypoint = Keypoint { x: ex + rng.random_range(-0.3..0.3), y: ey + rng.random_range(-0.3..0.3), scale, score: 1.0, reliability: 1.0, repeatability: 1.0 };
                let (sx, sy) = descriptor_sampling_offset(&keypoint);
                let mut descriptor = vec![0f32; dim];
                field(keypoint.x + sx as f32 - ex, keypoint.y + sy as f32 - ey, &mut descriptor);
                let set = &mut sets[v];
                if v < 2 {
                    let (kx, ky) = (keypoint.x - ex, keypoint.y - ey);
                    set.patches.extend(sample_patch(dim, 0.0, 0.0, |i, j, out| field(kx + i * scale, ky + j * scale, out)));
                }
                track.push((v as u32 + 1, set.keypoints.len() as u32));
                set.keypoints.push(keypoint);
                set.descriptors.extend(&descriptor);
                exact[v].push((ex, ey));
            }
            model.points.insert(id, ColmapPoint { xyz: point, rgb: [0; 3], error: 0.0, track });
        }
        // The patches stay outside the images, as the mapper keeps them in its cache.
        let patches: Vec<Vec<f32>> = sets.iter_mut().map(|set| std::mem::take(&mut set.patches)).collect();
        let mut images: Vec<DescribedImage> = sets
            .into_iter()
            .enumerate()
            .map(|(v, set)| DescribedImage {
                name: format!("{v}.png"),
                sha256: String::new(),
                camera: camera.clone(),
                intrinsics_source: IntrinsicsSource::File,
                exif_camera: None,
                labels: vec![vec![0; set.len()]],
                colours: vec![vec![[0; 3]; set.len()]],
                features: vec![set],
                keypoint_depths: Vec::new(),
                global: Vec::new(),
                feature_sets_from_cache: 0,
            })
            .collect();
        let detected: Vec<Vec<(f32, f32)>> = images.iter().map(|im| im.features[0].keypoints.iter().map(|k| (k.x, k.y)).collect()).collect();
        let mut asked = Vec::new();
        let moves = refine_track_keypoints(&images, &model, |image, extractor| {
            asked.push((image, extractor));
            Ok(patches[image].clone())
        })
        .unwrap();
        assert_eq!(asked, [(0, 0), (1, 0), (2, 0)], "each image's patches are asked for once");
        assert_eq!((moves.moves.len(), moves.track_keypoints), (120, 180), "the two views with patches move, every keypoint is in a track");
        assert!((0.1..0.5).contains(&moves.median_shift_px()), "{}", moves.median_shift_px());
        moves.apply(&mut images);
        let error = |v: usize, im: &DescribedImage| -> f32 {
            im.features[0].keypoints.iter().zip(&exact[v]).map(|(k, e)| (k.x - e.0).hypot(k.y - e.1)).fold(0.0, f32::max)
        };
        for (v, im) in images.iter().enumerate().take(2) {
            assert!(error(v, im) < 0.01, "view {v}: {}", error(v, im));
        }
        assert!(error(2, &images[2]) > 0.1, "the view without patches stays");
        moves.undo(&mut images);
        let back: Vec<Vec<(f32, f32)>> = images.iter().map(|im| im.features[0].keypoints.iter().map(|k| (k.x, k.y)).collect()).collect();
        assert_eq!(back, detected);
    }
}
