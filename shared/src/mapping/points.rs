//! The map's 3D points: each COLMAP track back to the keypoints it came from, labelled
//! by the majority vote of its observations (paper module i), coloured by their mean.

use nalgebra::Vector3;

use super::{DescribedImage, KeypointLayout};
use crate::bundle::{MapPoint, Observation};
use crate::colmap::ColmapModel;
use crate::semantics::majority_label;

pub struct MapPoints {
    pub points: Vec<MapPoint>,
    pub observations: Vec<Observation>,
    /// Per image and extractor, the point of each keypoint (-1 for none).
    pub point_ids: Vec<Vec<Vec<i64>>>,
}

/// The points of `model` (image ids are indices + 1 into `images`); a point none of whose
/// track elements is a keypoint of ours is dropped.
pub fn attach_points(model: &ColmapModel, images: &[DescribedImage]) -> MapPoints {
    let layout = KeypointLayout::new(images.iter().map(|im| im.features.iter().map(|f| f.len()).collect()).collect());
    let mut point_ids: Vec<Vec<Vec<i64>>> = images.iter().map(|im| im.features.iter().map(|f| vec![-1; f.len()]).collect()).collect();
    let mut points = Vec::with_capacity(model.points.len());
    let mut observations = Vec::new();
    for p in model.points.values() {
        let track = layout.locate_track(&p.track);
        if track.is_empty() {
            continue;
        }
        let pid = points.len() as u32;
        let (label, vote_share) = majority_label(track.iter().map(|&(i, x, k)| images[i].labels[x][k]));
        let mut rgb = [0u32; 3];
        for &(i, x, k) in &track {
            let c = images[i].colours[x][k];
            (0..3).for_each(|t| rgb[t] += c[t] as u32);
        }
        let m = track.len() as u32;
        points.push(MapPoint {
            xyz: Vector3::new(p.xyz.x, p.xyz.y, p.xyz.z),
            rgb: [(rgb[0] / m) as u8, (rgb[1] / m) as u8, (rgb[2] / m) as u8],
            reprojection_error: p.error,
            label,
            vote_share,
            num_observations: m,
        });
        for (i, x, k) in track {
            point_ids[i][x][k] = pid as i64;
            observations.push(Observation { point_id: pid, image: i as u32, extractor: x as u32, keypoint: k as u32 });
        }
    }
    MapPoints { points, observations, point_ids }
}
