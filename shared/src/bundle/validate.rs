//! What the tables of a bundle say about each other: every id points at a row that
//! exists, and the two records of each 2D-3D relation (a keypoint's point id, and the
//! observation) agree. The catalog's checks run whenever a map is opened; one image's
//! when its rows are read ([`super::FeatureStore`]); the rest when a whole bundle is.

use super::{ImageFeatures, MapBundle, MapCatalog, MapPoint};
use crate::retrieval::VLAD_KIND;
use crate::semantics::UNLABELED;

/// A failed check: where (table and row) and what.
pub(super) type Failure = (String, String);

impl MapCatalog {
    pub(super) fn validate(&self) -> Result<(), Failure> {
        let fail = |place: String, reason: String| Err((place, reason));
        if self.extractors.is_empty() || self.images.is_empty() {
            return fail("tables extractors and images".into(), "a map has at least one extractor and one image".into());
        }
        // Bundles hold exactly the cameras of their images.
        if let Some(id) = self.cameras.keys().find(|id| !self.images.iter().any(|im| im.camera_id == **id)) {
            return fail(format!("table cameras, camera {id}"), "no image uses it".into());
        }
        if let Some((i, im)) = self.images.iter().enumerate().find(|(_, im)| !self.cameras.contains_key(&im.camera_id)) {
            return fail(format!("table images, image {i}"), format!("camera {} does not exist", im.camera_id));
        }
        self.validate_global_descriptors()
    }

    /// The global descriptors are of one kind: a model's, or VLAD with its codebook.
    fn validate_global_descriptors(&self) -> Result<(), Failure> {
        let kind = &self.global_descriptor_kind;
        if kind == VLAD_KIND {
            let Some(cb) = &self.codebook else {
                return Err(("table codebook".into(), "VLAD descriptors need their codebook".into()));
            };
            let extractor = self.extractors.iter().find(|e| e.name == cb.extractor);
            if extractor.map(|e| e.dim) != Some(cb.dim) || cb.centroids.len() != self.global_descriptor_dim {
                return Err(("table codebook".into(), format!("a codebook of {} x {} for extractor '{}' does not fit descriptors of {}", cb.centroids.len() / cb.dim.max(1), cb.dim, cb.extractor, self.global_descriptor_dim)));
            }
        } else if kind.strip_prefix("onnx:").is_none_or(str::is_empty) {
            return Err(("table metadata, key global_descriptor_kind".into(), format!("unknown kind '{kind}'")));
        }
        Ok(())
    }
}

/// Whether `label` is one of `labels` labels, or none.
fn valid_label(label: u8, labels: usize) -> bool {
    label == UNLABELED || (label as usize) < labels
}

/// One image's feature sets: one per extractor (of `extractors`), labels of a set of
/// `labels`, point ids of a map of `points`.
pub(super) fn validate_image_features(image: usize, features: &[ImageFeatures], extractors: usize, labels: usize, points: usize) -> Result<(), Failure> {
    if features.len() != extractors {
        return Err((format!("table keypoints, image {image}"), format!("{} feature sets for {extractors} extractors", features.len())));
    }
    for (x, f) in features.iter().enumerate() {
        let place = || format!("table keypoints, image {image}, extractor {x}");
        if let Some(l) = f.labels.iter().find(|&&l| !valid_label(l, labels)) {
            return Err((place(), format!("label {l} is not one of the {labels} labels")));
        }
        if let Some(p) = f.point_ids.iter().find(|&&p| p < -1 || p >= points as i64) {
            return Err((place(), format!("point id {p} (the map has {points} points)")));
        }
    }
    Ok(())
}

/// One 3D point: a label of a set of `labels`, and observed.
pub(super) fn validate_point(id: usize, point: &MapPoint, labels: usize) -> Result<(), Failure> {
    if !valid_label(point.label, labels) || point.num_observations == 0 {
        return Err((format!("table points3d, point {id}"), format!("label {} with {} observations", point.label, point.num_observations)));
    }
    Ok(())
}

impl MapBundle {
    /// Everything: the catalog, every image's features, every point, every observation.
    pub(super) fn validate(&self) -> Result<(), Failure> {
        self.catalog.validate()?;
        if self.features.len() != self.images.len() {
            return Err(("table keypoints".into(), format!("features of {} images for {} images", self.features.len(), self.images.len())));
        }
        let labels = self.labels.names.len();
        for (i, features) in self.features.iter().enumerate() {
            validate_image_features(i, features, self.extractors.len(), labels, self.points.len())?;
        }
        for (id, p) in self.points.iter().enumerate() {
            validate_point(id, p, labels)?;
        }
        self.validate_observations()
    }

    /// Each observation names a real keypoint that carries its point, as many per point
    /// as the point says, and every keypoint with a point has its observation.
    fn validate_observations(&self) -> Result<(), Failure> {
        let mut per_point = vec![0u32; self.points.len()];
        for (row, o) in self.observations.iter().enumerate() {
            let place = || format!("table observations, row {}", row + 1);
            let set = self.features.get(o.image as usize).and_then(|f| f.get(o.extractor as usize));
            let Some(set) = set else {
                return Err((place(), format!("image {} or extractor {} does not exist", o.image, o.extractor)));
            };
            let Some(slot) = per_point.get_mut(o.point_id as usize) else {
                return Err((place(), format!("point {} does not exist", o.point_id)));
            };
            if set.point_ids.get(o.keypoint as usize) != Some(&(o.point_id as i64)) {
                return Err((place(), format!("keypoint {} of image {}, extractor {} does not carry point {}", o.keypoint, o.image, o.extractor, o.point_id)));
            }
            *slot += 1;
        }
        if let Some((id, n)) = per_point.iter().enumerate().find(|(id, n)| **n != self.points[*id].num_observations) {
            return Err(("table observations".into(), format!("point {id} has {n} observations but says {}", self.points[id].num_observations)));
        }
        let with_point: usize = self.features.iter().flatten().map(|f| f.point_ids.iter().filter(|&&p| p >= 0).count()).sum();
        if with_point != self.observations.len() {
            return Err(("table observations".into(), format!("{} observations for {with_point} keypoints with a 3D point", self.observations.len())));
        }
        Ok(())
    }
}
