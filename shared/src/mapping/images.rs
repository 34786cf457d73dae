//! The first stages of mapping, per database image: read and decode it, then describe
//! it with every network (local features of each extractor, the label of each keypoint,
//! the depth at each keypoint, the global descriptor), each output from the cache when it holds it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use ::image::RgbImage;

use super::MappingModels;
use crate::camera::{camera_for_image, Camera, IntrinsicsSource};
use crate::features::FeatureSet;
use crate::model_runtime::sha256_hex;
use crate::network_cache::{ImageOutputs, NetworkOutputCache};
use crate::semantics::UNLABELED;
use crate::{Error, Result};

/// A decoded image with its name and content hash (the key of its cached outputs).
pub struct ReadImage {
    pub name: String,
    pub path: PathBuf,
    pub sha256: String,
    pub image: RgbImage,
}

/// Reads and decodes one image; [`Error::ImageRead`] for a file that is not a whole image
/// (callers leave those out and say so).
pub fn read_image(path: &Path) -> Result<ReadImage> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let image = crate::image::decode_rgb(&bytes).map_err(|reason| Error::ImageRead { path: path.to_path_buf(), reason })?;
    Ok(ReadImage { name: crate::image::file_name(path), path: path.to_path_buf(), sha256: sha256_hex(&bytes), image })
}

/// One database image as the networks see it.
#[derive(Clone, Debug)]
pub struct DescribedImage {
    pub name: String,
    pub sha256: String,
    pub camera: Camera,
    pub intrinsics_source: IntrinsicsSource,
    /// The camera as its EXIF names it, if it does.
    pub exif_camera: Option<String>,
    /// Per extractor (in the order of [`MappingModels::extractors`]): keypoints and
    /// descriptors, the label of each keypoint, and the colour under it. No descriptor
    /// patches: those stay in the cache ([`NetworkOutputCache::get_patches`]), read one
    /// image at a time by the featuremetric refinement.
    pub features: Vec<FeatureSet>,
    pub labels: Vec<Vec<u8>>,
    pub colours: Vec<Vec<[u8; 3]>>,
    /// Per extractor, the depth network's relative depth at each keypoint (empty without
    /// a depth model): what the map measures the network by ([`super::calibrate_networks`]).
    pub keypoint_depths: Vec<Vec<f32>>,
    /// The global descriptor model's output (empty when the map uses VLAD, filled in by
    /// [`super::global_descriptors`]).
    pub global: Vec<f32>,
    /// How many of the feature sets came from the cache.
    pub feature_sets_from_cache: usize,
}

/// Camera (intrinsics file, else EXIF, else the default focal), features, keypoint labels
/// and colours, and the global descriptor of one image.
pub fn describe_image(models: &MappingModels, cache: &NetworkOutputCache, read: &ReadImage, intrinsics: &BTreeMap<String, Camera>) -> Result<DescribedImage> {
    let image = &read.image;
    let (camera, intrinsics_source) = camera_for_image(&read.name, &read.path, image.width(), image.height(), intrinsics)?;
    let mut outputs = ImageOutputs::new(image, Some(cache), Some(&read.sha256));
    let (mut features, mut labels, mut colours) = (Vec::new(), Vec::new(), Vec::new());
    let depth = models.depth.as_ref().map(|d| outputs.depth(d)).transpose()?;
    for extractor in &models.extractors {
        let mut set = outputs.features(extractor.as_ref())?;
        // A map's patches would not fit in memory (9 descriptors per keypoint); the cache has them.
        set.patches = Vec::new();
        labels.push(match &models.segmenter {
            Some(segmenter) => outputs.keypoint_labels(segmenter, &extractor.fingerprint(), &set)?,
            None => vec![UNLABELED; set.len()],
        });
        colours.push(set.keypoints.iter().map(|k| crate::image::pixel_colour(image, k.x, k.y)).collect());
        features.push(set);
    }
    let global = match &models.global {
        Some(g) => outputs.global_descriptor(g)?,
        None => Vec::new(),
    };
    let keypoint_depths = match &depth {
        Some(d) => features.iter().map(|set| set.keypoints.iter().map(|k| d.depth_at(k.x, k.y)).collect()).collect(),
        None => Vec::new(),
    };
    Ok(DescribedImage {
        name: read.name.clone(),
        sha256: read.sha256.clone(),
        camera,
        intrinsics_source,
        exif_camera: crate::camera::exif_camera_key(&read.path, image.width(), image.height()),
        features,
        labels,
        colours,
        keypoint_depths,
        global,
        feature_sets_from_cache: outputs.feature_sets_from_cache,
    })
}

/// Every image of `paths` read and described (stages 1 and 2), in order. Files that are
/// not whole images are left out, by name in [`DescribedImages::unreadable`]; any other
/// failure ends the build. `on_image` hears of each file when it is done, with the read
/// error of a file left out.
pub fn describe_images(
    models: &MappingModels,
    cache: &NetworkOutputCache,
    paths: &[PathBuf],
    intrinsics: &BTreeMap<String, Camera>,
    on_image: &mut dyn FnMut(&Path, Option<&Error>),
) -> Result<DescribedImages> {
    let mut out = DescribedImages { images: Vec::with_capacity(paths.len()), unreadable: Vec::new() };
    for path in paths {
        match read_image(path) {
            Err(e @ Error::ImageRead { .. }) => {
                on_image(path, Some(&e));
                out.unreadable.push(crate::image::file_name(path));
            }
            read => {
                let described = describe_image(models, cache, &read?, intrinsics).map_err(|e| Error::Invalid(format!("cannot describe {}: {e}", path.display())))?;
                out.images.push(described);
                on_image(path, None);
            }
        }
    }
    Ok(out)
}

/// The images of a map as the networks see them, and the files left out.
pub struct DescribedImages {
    pub images: Vec<DescribedImage>,
    pub unreadable: Vec<String>,
}

impl DescribedImages {
    /// Keypoints of every extractor on every image.
    pub fn keypoints(&self) -> usize {
        self.images.iter().flat_map(|im| im.features.iter().map(|s| s.len())).sum()
    }

    /// Feature sets that came from the cache.
    pub fn feature_sets_from_cache(&self) -> usize {
        self.images.iter().map(|im| im.feature_sets_from_cache).sum()
    }
}
