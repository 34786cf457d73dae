//! The map bundle: one SQLite file holding everything the localizer needs.
//!
//! Schema (version [`SCHEMA_VERSION`]); blobs are little-endian arrays ([`crate::blob`]).
//!
//! | table | columns |
//! |---|---|
//! | `metadata` | `key` TEXT PRIMARY KEY, `value` TEXT: `schema_version`, `tool_version`, `created_at` (RFC 3339, UTC), `config` (JSON, [`BuildConfig`]), `models` (JSON list of {name, task, sha256, precision, variant}: each network by the name and sha256 of its float model, with the variant that ran when it was not that model), `global_descriptor_kind`, `table_rows` (JSON: the row count of every table when written), `network_calibration` (JSON, [`NetworkCalibration`]: how far the segmentation and depth networks can be trusted on this map, measured on its tracks and points), `lineage` (JSON list of [`LineageEntry`], oldest first: how the map was built, aligned and updated; absent in bundles written before it existed), `scene_scale` ([`MapBundle::scene_scale`], so that opening a map need not read its observations; absent in bundles written before it was recorded, whose scale is then sampled from the observations table) |
//! | `labels` | `label_id` INTEGER PRIMARY KEY, `name`, `dynamic` (0/1): the segmentation model's classes |
//! | `cameras` | `camera_id` INTEGER PRIMARY KEY, `model` (COLMAP name), `width`, `height`, `params` (f64 blob, COLMAP order and pixel convention) |
//! | `extractors` | `extractor_id` INTEGER PRIMARY KEY, `name`, `dim`, `fingerprint` (sha256 of the model file that ran and the settings), `descriptor_space` (what a query's extractor must share to be matched against the map: the float model's sha256 and the descriptor settings) |
//! | `images` | `image_id` INTEGER PRIMARY KEY, `name` (relative to the image folder), `camera_id`, `registered` (0/1), `qw qx qy qz tx ty tz` (world-to-camera; NULL when not registered), `content_sha256`, `intrinsics_source` (file/exif/default), `exif_camera` (make, model, focal and size from EXIF; NULL without) |
//! | `keypoints` | (`image_id`, `extractor_id`) PRIMARY KEY, `count`, `xy` (f32 x,y pairs, toolkit pixel convention: centre of the top-left pixel at 0,0), `scale` (f32), `scores` (f32 triples: score, reliability, repeatability), `labels` (u8, 255 = none), `point_ids` (i64, -1 = not in a 3D point) |
//! | `descriptors` | (`image_id`, `extractor_id`) PRIMARY KEY, `dim`, `data` (f16 rows) |
//! | `points3d` | `point_id` INTEGER PRIMARY KEY, `x y z`, `r g b`, `reprojection_error` (px), `label` (majority over the track, 255 = none), `vote_share` (fraction of the track with that label), `num_observations` |
//! | `observations` | `point_id`, `image_id`, `extractor_id`, `keypoint_index`: the 2D-3D relations of SfM |
//! | `global_descriptors` | `image_id` INTEGER PRIMARY KEY, `data` (f32 blob, L2-normalised) |
//! | `codebook` | `kind` TEXT PRIMARY KEY, `rows`, `dim`, `extractor` , `data` (f32 blob): the VLAD centroids |
//! | `retrieval_codes` | `image_id` INTEGER PRIMARY KEY, `data` (u64 blob): each global descriptor's signs, 64 to a word ([`crate::retrieval::index::sign_words`]), which a large map's queries scan instead of the descriptors; written when the descriptors' length is a multiple of 64 (absent in bundles written before it existed) |
//!
//! Bundles are written to a temporary file beside the target and renamed into place when
//! complete, so an interrupted write never leaves a partial bundle or damages an old one.
//! Reading checks every index and blob length (and each table's row count against
//! `table_rows`), so that a damaged bundle is an error that names the table and row,
//! never a panic or a wrong answer later.
//!
//! A map is opened whole ([`MapBundle::open`], for mapping, which rewrites it) or for
//! queries ([`MapCatalog::open`]): then only the catalog is read, and each image's rows
//! are read and checked when a query retrieves the image ([`FeatureStore`]). The rows of
//! one image are found through the primary keys of `keypoints` and `descriptors`, its
//! points through `points3d`'s, so a query's reads do not grow with the map.

use std::collections::BTreeMap;
use std::path::PathBuf;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::camera::{Camera, IntrinsicsSource};
use crate::features::FeatureSet;
use crate::geometry::Pose;
use crate::network_calibration::NetworkCalibration;
use crate::semantics::LabelSet;
use crate::model_runtime::{ModelRef, OnnxModel, Precision};
use crate::sfm::SfmMode;

mod read;
mod store;
mod validate;
mod write;

pub use store::{BulkStatistics, FeatureStore, ImageData, OpenedMap, DEFAULT_CACHE_BYTES};

pub const SCHEMA_VERSION: u32 = 4;

/// How a map opened for queries retrieves: by its global descriptors held in memory, or,
/// for a map of at least `min_images` images that stores them, by the descriptors' sign
/// codes, the descriptors themselves read for each query's shortlist only.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Retrieval {
    Exact,
    Codes { min_images: usize },
}

impl Retrieval {
    /// The localizer's default: codes from 10,000 images, where brute force holds 160-320
    /// MiB of descriptors and takes 40-120 ms a query, and the codes a thirtieth of the
    /// memory and 10-30 ms with the recall of brute force (docs/city-scale.md).
    pub const AUTO: Retrieval = Retrieval::Codes { min_images: 10_000 };
}

/// How the map was built (the `config` metadata): what the localizer must do the same way.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BuildConfig {
    /// Local feature extractors, in bundle order.
    pub extractors: Vec<String>,
    /// Longest image side the networks saw ...
    pub max_image_size: u32,
    /// ... but the segmentation network, when it saw another (absent: the same).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub segmentation_max_image_size: Option<u32>,
    pub max_keypoints: usize,
    /// The reading of s in the enhanced R2D2 descriptor (Eq. 2), for `-enhanced` extractors.
    pub descriptor_score: crate::features::DescriptorScore,
    pub descriptor_score_rescaled: bool,
    /// The R2D2 pyramid the map's images were described with (queries choose their own).
    #[serde(default = "default_min_pyramid_scale")]
    pub min_pyramid_scale: f32,
    #[serde(default = "default_pyramid_step")]
    pub pyramid_step: f32,
    /// The precision the networks ran in (see `models` for each network's variant).
    #[serde(default)]
    pub precision: Precision,
    /// Whether the keypoints were refined to sub-pixel positions (the queries' are then
    /// too). Absent when off, so that maps without it read and hash as before.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub subpixel: bool,
    /// Whether the track keypoints were refined featuremetrically and the points
    /// triangulated again from them (`mapper build --featuremetric`; the points an update
    /// adds are not). Absent when off.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub featuremetric_keypoints: bool,
    /// The pair selection (`auto`, `exhaustive`, `retrieval:K`) and the pairs it gave.
    pub pairs: String,
    pub num_pairs: usize,
    pub sfm_mode: SfmMode,
    pub vlad_words: usize,
    /// The folder of the database images, absolute when it could be resolved.
    pub images_folder: PathBuf,
}

impl BuildConfig {
    /// The extraction settings the map's images were described with (thresholds the
    /// bundle does not record are the defaults; the extractors' fingerprints say whether
    /// an extractor built from these describes images as the map's did).
    pub fn extraction(&self) -> crate::features::ExtractionConfig {
        crate::features::ExtractionConfig {
            max_image_size: self.max_image_size,
            segmentation_max_image_size: self.segmentation_max_image_size,
            max_keypoints: self.max_keypoints,
            descriptor_score: self.descriptor_score,
            descriptor_score_rescaled: self.descriptor_score_rescaled,
            min_pyramid_scale: self.min_pyramid_scale,
            pyramid_step: self.pyramid_step,
            precision: self.precision,
            subpixel: self.subpixel,
            ..Default::default()
        }
    }
}

fn default_min_pyramid_scale() -> f32 {
    crate::features::ExtractionConfig::default().min_pyramid_scale
}

fn default_pyramid_step() -> f32 {
    crate::features::R2D2_PYRAMID_STEP
}

/// A network that built a map or described a query.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelRecord {
    /// The float model's name and sha256, whichever variant ran.
    pub name: String,
    pub task: String,
    pub sha256: String,
    #[serde(default)]
    pub precision: Precision,
    /// The variant that ran, when it was not the float model itself.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub variant: Option<ModelRef>,
}

impl ModelRecord {
    pub fn of(model: &OnnxModel) -> Self {
        let spec = &model.spec;
        ModelRecord {
            name: spec.family_name().to_string(),
            task: spec.task.as_str().into(),
            sha256: spec.lineage_sha256(),
            precision: spec.precision,
            variant: spec.is_variant().then(|| ModelRef { name: spec.name.clone(), sha256: model.sha256.to_ascii_lowercase() }),
        }
    }

    /// The names of the networks among `records` that did not run in `precision` (the
    /// models directory has no such variant of them).
    pub fn without_variant(records: &[ModelRecord], precision: Precision) -> Vec<String> {
        records.iter().filter(|r| r.precision != precision).map(|r| r.name.clone()).collect()
    }

    /// `r2d2`, or `r2d2 (int8, r2d2-int8)` for a variant.
    pub fn describe(&self) -> String {
        match &self.variant {
            Some(v) => format!("{} ({}, {})", self.name, self.precision.as_str(), v.name),
            None => self.name.clone(),
        }
    }
}

/// One step of a bundle's history (the `lineage` metadata), oldest first: the build, then
/// each alignment or update, each with the content hash of the bundle it started from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LineageEntry {
    pub operation: LineageOperation,
    /// RFC 3339, UTC.
    pub date: String,
    pub tool_version: String,
    /// sha256 of the bundle file this step started from (none for a build).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parent_sha256: Option<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub images_added: Vec<String>,
    /// Where the added images were (absolute when it could be resolved): a later update
    /// describes them again from there.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub images_folder: Option<PathBuf>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub images_removed: Vec<String>,
    /// For an alignment: the similarity and its residuals.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alignment: Option<AlignmentRecord>,
}

impl LineageEntry {
    /// A step made now by this tool version.
    pub fn now(operation: LineageOperation, parent_sha256: Option<String>) -> Self {
        LineageEntry {
            operation,
            date: chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Secs, true),
            tool_version: env!("CARGO_PKG_VERSION").to_string(),
            parent_sha256,
            images_added: Vec::new(),
            images_folder: None,
            images_removed: Vec::new(),
            alignment: None,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LineageOperation {
    Build,
    Align,
    Update,
}

/// A similarity applied to a whole map (`mapper align`): x_target = scale R x_map + t, the
/// references it was fitted on and how well each agrees after it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AlignmentRecord {
    pub reference: AlignmentReference,
    /// The file(s) the references came from.
    pub files: Vec<PathBuf>,
    pub scale: f64,
    /// (qw, qx, qy, qz).
    pub rotation: [f64; 4],
    pub translation: [f64; 3],
    /// RANSAC's inlier distance, target units.
    pub inlier_threshold: f64,
    /// The bounding-box diagonal of the references in the target frame.
    pub reference_extent: f64,
    pub residuals: Vec<AlignmentResidual>,
    /// The survey's frame is the local east-north-up frame at this WGS84 point (X east, Y
    /// north, Z up, metres): the map is georeferenced ([`MapCatalog::geodetic_origin`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub geodetic_origin: Option<crate::georeference::GeodeticPoint>,
}

/// What an alignment was fitted on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AlignmentReference {
    /// Surveyed camera poses (their centres).
    #[default]
    Cameras,
    /// Surveyed 3D points with their pixel observations.
    ControlPoints,
    /// The GPS fixes in the map photos' EXIF (the map's frame becomes east-north-up).
    GpsFixes,
}

impl std::fmt::Display for AlignmentReference {
    /// `cameras` or `control points`, for messages.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            AlignmentReference::Cameras => "cameras",
            AlignmentReference::ControlPoints => "control points",
            AlignmentReference::GpsFixes => "GPS fixes",
        })
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AlignmentResidual {
    pub name: String,
    /// Distance between the aligned map position and the surveyed one, target units.
    pub residual: f64,
    pub inlier: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExtractorRecord {
    pub name: String,
    pub dim: usize,
    pub fingerprint: String,
    pub descriptor_space: String,
}

/// One extractor's keypoints on one map image, with their labels and 3D points.
#[derive(Clone, Debug, PartialEq)]
pub struct ImageFeatures {
    pub features: FeatureSet,
    pub labels: Vec<u8>,
    /// Index into [`MapBundle::points`] per keypoint, -1 when none.
    pub point_ids: Vec<i64>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct MapImage {
    pub name: String,
    pub camera_id: u32,
    pub pose: Option<Pose>,
    pub content_sha256: String,
    pub intrinsics_source: IntrinsicsSource,
    /// The camera as its EXIF names it ([`crate::camera::exif_camera_key`]), so that a
    /// query from the same camera can use the map's calibration of it.
    pub exif_camera: Option<String>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct MapPoint {
    pub xyz: Vector3<f64>,
    pub rgb: [u8; 3],
    pub reprojection_error: f64,
    pub label: u8,
    pub vote_share: f32,
    pub num_observations: u32,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Observation {
    pub point_id: u32,
    pub image: u32,
    pub extractor: u32,
    pub keypoint: u32,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Codebook {
    pub kind: String,
    pub extractor: String,
    pub dim: usize,
    pub centroids: Vec<f32>,
}

/// What every query needs of a map, read whole when the map is opened: its settings,
/// networks, cameras, images with their poses, and the retrieval index. The per-image
/// keypoints and the 3D points stay in the file ([`FeatureStore`] reads them on demand),
/// so that opening a map costs the same whatever the size of its images' features.
#[derive(Clone, Debug, PartialEq)]
pub struct MapCatalog {
    pub tool_version: String,
    pub created_at: String,
    pub config: BuildConfig,
    pub models: Vec<ModelRecord>,
    pub labels: LabelSet,
    pub cameras: BTreeMap<u32, Camera>,
    pub extractors: Vec<ExtractorRecord>,
    /// Image ids are indices into this list.
    pub images: Vec<MapImage>,
    pub global_descriptor_kind: String,
    pub global_descriptor_dim: usize,
    /// One row per image; empty when the map was opened to retrieve by its codes.
    pub global_descriptors: Vec<Vec<f32>>,
    /// The descriptors' sign codes, when the map was opened to retrieve by them
    /// ([`MapCatalog::open_with`]); the descriptors are then read for the shortlist only.
    pub retrieval_codes: Option<crate::retrieval::index::SignCodes>,
    pub codebook: Option<Codebook>,
    /// What the map measured of its networks (SCC and DCV decide with it).
    pub network_calibration: NetworkCalibration,
    /// How the map came to be, oldest step first.
    pub lineage: Vec<LineageEntry>,
}

/// A whole map in memory: the catalog with every image's features, the 3D points and
/// their observations. Mapping (build, update, align, change detection) works on this;
/// the localizer opens the catalog and reads features on demand instead.
#[derive(Clone, Debug, PartialEq)]
pub struct MapBundle {
    pub catalog: MapCatalog,
    /// One entry per image (parallel to the catalog's images), each with one entry per
    /// extractor in the order of [`MapCatalog::extractors`].
    pub features: Vec<Vec<ImageFeatures>>,
    /// Point ids are indices into this list.
    pub points: Vec<MapPoint>,
    pub observations: Vec<Observation>,
}

/// A bundle is its catalog plus the bulk data: everything that reads the catalog reads a
/// whole bundle the same way.
impl std::ops::Deref for MapBundle {
    type Target = MapCatalog;
    fn deref(&self) -> &MapCatalog {
        &self.catalog
    }
}

impl std::ops::DerefMut for MapBundle {
    fn deref_mut(&mut self) -> &mut MapCatalog {
        &mut self.catalog
    }
}

impl MapCatalog {
    /// Where the map's frame is on the Earth: the WGS84 origin of its east-north-up frame,
    /// set by the latest alignment (a later alignment into another frame unsets it; an
    /// update keeps the frame), or `None` when the map is not georeferenced.
    pub fn geodetic_origin(&self) -> Option<crate::georeference::GeodeticPoint> {
        self.lineage.iter().rev().find(|step| step.operation == LineageOperation::Align).and_then(|step| step.alignment.as_ref()?.geodetic_origin)
    }

    /// Where each image of the map is, by name: in the folder of the step that added it
    /// (the build's, else the latest update's), else in the build's images folder.
    pub fn image_paths(&self) -> BTreeMap<String, PathBuf> {
        let mut folder_of: BTreeMap<&str, &std::path::Path> = BTreeMap::new();
        for step in &self.lineage {
            if let Some(folder) = &step.images_folder {
                for name in &step.images_added {
                    folder_of.insert(name, folder);
                }
            }
        }
        self.images.iter().map(|im| (im.name.clone(), folder_of.get(im.name.as_str()).copied().unwrap_or(&self.config.images_folder).join(&im.name))).collect()
    }
}

impl MapBundle {
    /// The scene scale: median distance from a registered camera to the 3D points it
    /// observes (sampled over at most ~20,000 observations). 1 for an empty map. The
    /// bundle records it (metadata `scene_scale`), so that the localizer need not read
    /// the observations.
    pub fn scene_scale(&self) -> f64 {
        let samples = self.observations.iter().step_by(scene_scale_step(self.observations.len()));
        median_camera_distance(samples.filter_map(|o| Some((self.images.get(o.image as usize)?.pose?, self.points.get(o.point_id as usize)?.xyz))))
    }

    /// Whether the bundle writes the sign codes of its global descriptors (they pack 64
    /// components to a word).
    fn has_retrieval_codes(&self) -> bool {
        self.global_descriptor_dim > 0 && self.global_descriptor_dim.is_multiple_of(64)
    }

    /// The row count of each table this bundle writes (the `table_rows` metadata).
    fn table_rows(&self) -> BTreeMap<String, usize> {
        let per_image = self.images.len() * self.extractors.len();
        let described = self.global_descriptors.iter().filter(|g| !g.is_empty()).count();
        [
            ("labels", self.labels.names.len()),
            ("cameras", self.cameras.len()),
            ("extractors", self.extractors.len()),
            ("images", self.images.len()),
            ("keypoints", per_image),
            ("descriptors", per_image),
            ("points3d", self.points.len()),
            ("observations", self.observations.len()),
            ("global_descriptors", described),
            ("codebook", self.codebook.is_some() as usize),
            ("retrieval_codes", if self.has_retrieval_codes() { described } else { 0 }),
        ]
        .into_iter()
        .map(|(t, n)| (t.to_string(), n))
        .collect()
    }
}

/// Every how many observations [`MapBundle::scene_scale`] samples one.
fn scene_scale_step(observations: usize) -> usize {
    (observations / 20_000).max(1)
}

/// The median distance between each camera and a point it observes; 1 when there is none.
fn median_camera_distance(pairs: impl Iterator<Item = (Pose, Vector3<f64>)>) -> f64 {
    let mut distances: Vec<f64> = pairs.map(|(pose, xyz)| (xyz - pose.center()).norm()).collect();
    distances.sort_by(f64::total_cmp);
    distances.get(distances.len() / 2).copied().unwrap_or(1.0).max(1e-9)
}
