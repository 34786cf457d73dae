//! The camera of a query: the user's calibration when given, else the map's calibration
//! of the camera its EXIF names (distortion included), else a guess (the EXIF focal, or
//! the default focal) that the pose search refines ([`crate::estimators::focal`]).

use std::collections::BTreeMap;
use std::path::Path;

use crate::bundle::MapCatalog;
use crate::camera::{camera_for_image, exif_camera_key, Camera, IntrinsicsSource};
use crate::Result;

/// The camera of query `name` (file `path`, `width` x `height`) and where it came from.
pub fn query_camera(bundle: &MapCatalog, name: &str, path: &Path, width: u32, height: u32, intrinsics: &BTreeMap<String, Camera>) -> Result<(Camera, IntrinsicsSource)> {
    if !intrinsics.contains_key(name) {
        if let Some(camera) = exif_camera_key(path, width, height).and_then(|key| map_camera(bundle, &key, width, height)) {
            return Ok((camera.clone(), IntrinsicsSource::Map));
        }
    }
    camera_for_image(name, path, width, height, intrinsics)
}

/// The camera of a registered map image taken with the camera `exif_key` names, at this size.
pub fn map_camera<'b>(bundle: &'b MapCatalog, exif_key: &str, width: u32, height: u32) -> Option<&'b Camera> {
    bundle
        .images
        .iter()
        .filter(|im| im.pose.is_some() && im.exif_camera.as_deref() == Some(exif_key))
        .filter_map(|im| bundle.cameras.get(&im.camera_id))
        .find(|c| c.fits_image(width, height))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bundle::{BuildConfig, MapImage};
    use crate::camera::tests::jpeg_with_exif;
    use crate::geometry::Pose;

    /// A bundle of two registered images, one from a camera with distortion the EXIF names.
    fn bundle_with(exif_key: Option<String>, camera: Camera) -> MapCatalog {
        let image = |name: &str, camera_id: u32, exif_camera: Option<String>| MapImage {
            name: name.into(),
            camera_id,
            pose: Some(Pose::identity()),
            content_sha256: String::new(),
            intrinsics_source: IntrinsicsSource::Exif,
            exif_camera,
        };
        MapCatalog {
            tool_version: String::new(),
            created_at: String::new(),
            config: BuildConfig {
                extractors: Vec::new(),
                max_image_size: 1024,
                segmentation_max_image_size: None,
                max_keypoints: 1,
                descriptor_score: Default::default(),
                descriptor_score_rescaled: false,
                min_pyramid_scale: 0.3,
                pyramid_step: crate::features::R2D2_PYRAMID_STEP,
                precision: Default::default(),
                subpixel: false,
                featuremetric_keypoints: false,
                pairs: "auto".into(),
                num_pairs: 0,
                sfm_mode: crate::sfm::SfmMode::Incremental,
                vlad_words: 1,
                images_folder: ".".into(),
            },
            models: Vec::new(),
            labels: Default::default(),
            cameras: [(1, Camera::simple_radial(64, 48, 70.0)), (2, camera)].into(),
            extractors: Vec::new(),
            images: vec![image("other.jpg", 1, None), image("same.jpg", 2, exif_key)],
            global_descriptor_kind: String::new(),
            global_descriptor_dim: 0,
            global_descriptors: Vec::new(),
            retrieval_codes: None,
            codebook: None,
            network_calibration: Default::default(),
            lineage: Vec::new(),
        }
    }

    #[test]
    fn a_query_from_a_camera_of_the_map_gets_its_calibration_unless_one_is_given() {
        let dir = tempfile::tempdir().unwrap();
        let query = dir.path().join("q.jpg");
        jpeg_with_exif(&query, 64, 48, "Phone", "P9", 4);
        let calibrated = Camera::new(crate::camera::CameraModel::SimpleRadial, 64, 48, vec![51.5, 32.2, 23.9, -0.165]).unwrap();
        let bundle = bundle_with(exif_camera_key(&query, 64, 48), calibrated.clone());
        let none = BTreeMap::new();
        let (camera, source) = query_camera(&bundle, "q.jpg", &query, 64, 48, &none).unwrap();
        assert_eq!((camera, source), (calibrated, IntrinsicsSource::Map), "distortion included");
        // A line of the intrinsics file wins.
        let given: BTreeMap<String, Camera> = [("q.jpg".to_string(), Camera::simple_radial(64, 48, 60.0))].into();
        assert_eq!(query_camera(&bundle, "q.jpg", &query, 64, 48, &given).unwrap().1, IntrinsicsSource::File);
        // Another camera of the same make: a guess.
        let other = dir.path().join("o.jpg");
        jpeg_with_exif(&other, 64, 48, "Phone", "P10", 4);
        assert_eq!(query_camera(&bundle, "o.jpg", &other, 64, 48, &none).unwrap().1, IntrinsicsSource::Default);
    }
}
