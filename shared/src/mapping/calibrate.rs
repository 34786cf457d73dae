//! The map measures its networks (stage 7): the segmentation model on the labels of
//! each track's views, the depth network on the true depths of the points in the images
//! that see them ([`crate::network_calibration`] holds the statistics).

use crate::bundle::MapBundle;
use crate::network_calibration::{measure_depth, measure_segmentation, ImageKeypointLabels, NetworkCalibration};
use crate::semantics::UNLABELED;

/// The calibration of the networks of `bundle` (its points, tracks and keypoint labels
/// assembled): `keypoint_depths` holds, per image and extractor, the depth network's value
/// at each keypoint (an image without them has an empty list). Segmentation without a
/// label set and depth without depths are `None`.
pub fn calibrate_networks(bundle: &MapBundle, keypoint_depths: &[Vec<Vec<f32>>]) -> NetworkCalibration {
    let segmentation = (!bundle.labels.names.is_empty()).then(|| {
        let mut tracks = vec![Vec::new(); bundle.points.len()];
        for o in &bundle.observations {
            let label = bundle.features[o.image as usize][o.extractor as usize].labels[o.keypoint as usize];
            if label != UNLABELED {
                tracks[o.point_id as usize].push(label);
            }
        }
        let images: Vec<ImageKeypointLabels> = bundle
            .images
            .iter()
            .zip(&bundle.features)
            .filter(|(im, _)| im.pose.is_some())
            .flat_map(|(_, features)| features.iter().map(|f| ImageKeypointLabels { labels: &f.labels, on_point: f.point_ids.iter().map(|&p| p >= 0).collect() }))
            .collect();
        measure_segmentation(&bundle.labels, &tracks, &images)
    });
    let mut per_image: Vec<(String, Vec<f64>, Vec<f64>)> = bundle.images.iter().map(|im| (im.name.clone(), Vec::new(), Vec::new())).collect();
    for o in &bundle.observations {
        let (i, x, k) = (o.image as usize, o.extractor as usize, o.keypoint as usize);
        let (Some(pose), Some(predicted)) = (bundle.images[i].pose, keypoint_depths.get(i).and_then(|d| d.get(x)).and_then(|d| d.get(k))) else { continue };
        let z = pose.transform(&bundle.points[o.point_id as usize].xyz).z;
        if z > 0.0 {
            per_image[i].1.push(z);
            per_image[i].2.push(*predicted as f64);
        }
    }
    NetworkCalibration { segmentation, depth: measure_depth(&per_image) }
}
