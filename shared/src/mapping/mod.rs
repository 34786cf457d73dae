//! The mapping pipeline (paper module i): database images to one map bundle. The stages,
//! in the order data flows, each a function with typed inputs and outputs:
//!
//! 1. [`read_image`]: decode an image and hash its content;
//! 2. [`describe_image`]: its camera, local features of every extractor, the label of
//!    each keypoint and the colour under it, its global descriptor (network outputs
//!    from the cache when it holds them); [`describe_images`] does both for a folder,
//!    leaving out the files that are not whole images;
//! 3. [`global_descriptors`]: the global descriptor model's, else VLAD with a codebook
//!    learned from the map's own descriptors;
//! 4. [`select_pairs`] and [`match_images`]: the image pairs to match, and their matches;
//! 5. [`reconstruct`]: COLMAP through the pycolmap bridge, incremental SfM or
//!    triangulation at known poses;
//! 6. [`attach_points`]: the 3D points with their tracks, majority-vote labels and colours;
//! 7. [`calibrate_networks`]: how far the segmentation and depth networks can be trusted
//!    on this scene, measured on the tracks and the true depths of the points;
//! 8. [`assemble_bundle`]: everything the localizer needs, in one [`MapBundle`] (it runs
//!    stage 7 on what it assembled).
//!
//! [`build_map`] runs them in that order for `mapper build`, and [`update_map`] the
//! update's for `mapper update`, each telling a [`MappingObserver`] how far it is.
//!
//! [`to_colmap`] turns a bundle back into a COLMAP model, with the same
//! [`KeypointLayout`] as the build. [`fit_alignment`] and [`apply_alignment`] bring a
//! finished map into a surveyed frame (`mapper align`); [`plan_update`], [`check_same_models`], [`kept_model`],
//! [`new_pairs`], [`settle_registration`] and [`updated_bundle`] (module `update`) update a map without moving it (`mapper update`); [`scene_changes`] finds
//! what changed between two maps of one place (`mapper changes`).

mod align;
mod calibrate;
mod changes;
mod featuremetric;
mod images;
mod keypoint_layout;
mod pairs;
mod pipeline;
mod points;
mod reconstruct;
mod update;

pub use align::{
    apply_alignment, camera_references, control_point_references, fit_alignment, gps_references, read_control_observations, read_control_points, Alignment, AlignmentReferences, ControlObservation, GpsReferences,
    DEFAULT_INLIER_FRACTION, MIN_ALIGNMENT_REFERENCES,
};
pub use calibrate::calibrate_networks;
pub use changes::{scene_changes, ChangeReport, ChangeSettings, ChangedArea, PointFate, ViewChange};
pub use featuremetric::{refine_track_keypoints, KeypointMove, TrackKeypointMoves};
pub use images::{describe_image, describe_images, read_image, DescribedImage, DescribedImages, ReadImage};
pub use keypoint_layout::KeypointLayout;
pub use pairs::{global_descriptors, match_images, select_pairs, GlobalDescriptors, PairMatches, PairSelection, Share, DEFAULT_RETRIEVAL_PAIRS, EXHAUSTIVE_PAIRS_MAX_IMAGES};
pub use pipeline::{build_map, describe_observed, global_descriptors_and_pairs, match_observed, reconstruct_observed, update_map, BuildRequest, MappingObserver, StageClock, Unobserved, UpdateRequest, UpdatedMap};
pub use points::{attach_points, MapPoints};
pub use reconstruct::{group_cameras, reconstruct, KnownPoses, MapCameras, Reconstruction, SfmStart};
pub use update::{
    carry_over_kept, check_same_models, hold_unchanged, keep_anchored, kept_image_paths, kept_model, new_pairs, plan_update, poses_of_new_images, settle_registration, update_cameras,
    update_settings, updated_bundle, HeldMap, Registration, UpdatePlan, UpdateReport, UpdateStep, MIN_SHARED_POINTS,
};

use crate::bundle::{BuildConfig, ExtractorRecord, ImageFeatures, LineageEntry, LineageOperation, MapBundle, MapCatalog, MapImage, ModelRecord};
use crate::camera::COLMAP_PIXEL_OFFSET;
use crate::colmap::{ColmapImage, ColmapModel, ColmapPoint, INVALID_POINT3D_ID};
use crate::depth::DepthPredictor;
use crate::features::{build_extractors, ExtractionConfig, LocalFeatureExtractor};
use crate::model_runtime::ModelCatalog;
use crate::retrieval::GlobalDescriptorModel;
use crate::semantics::Segmenter;
use crate::{Error, Result};

/// The networks of a map, loaded once: the local feature extractors, the segmentation,
/// depth and global descriptor models (each optional but the extractors). The depth
/// model does not describe the map: the map measures it on its own points, so that the
/// localizer knows how far to trust it ([`calibrate_networks`]).
pub struct MappingModels {
    pub extractors: Vec<Box<dyn LocalFeatureExtractor>>,
    pub segmenter: Option<Segmenter>,
    pub depth: Option<DepthPredictor>,
    pub global: Option<GlobalDescriptorModel>,
    /// The networks in use: extractors, segmentation, global descriptor, depth (for the bundle).
    pub records: Vec<ModelRecord>,
}

impl MappingModels {
    /// The named extractors, and the catalog's first segmentation, depth and global
    /// descriptor models (none without a catalog).
    pub fn load(catalog: Option<&ModelCatalog>, extractor_names: &[String], extraction: &ExtractionConfig) -> Result<Self> {
        if extractor_names.is_empty() || extractor_names.iter().any(|n| n.trim().is_empty()) {
            return Err(Error::Invalid("no local feature extractor named (an empty name in the list)".into()));
        }
        let extractors = build_extractors(extractor_names, catalog, extraction)?;
        let (size, precision) = (extraction.max_image_size, extraction.precision);
        let segmenter = catalog.map(|c| Segmenter::from_catalog(c, None, extraction.segmentation_image_size(), precision)).transpose()?.flatten();
        let global = catalog.map(|c| GlobalDescriptorModel::from_catalog(c, None, size, precision)).transpose()?.flatten();
        let depth = catalog.map(|c| DepthPredictor::from_catalog(c, None, size, precision)).transpose()?.flatten();
        let networks = extractors
            .iter()
            .filter_map(|e| e.network())
            .chain(segmenter.as_ref().map(|s| &s.network().model))
            .chain(global.as_ref().map(|g| &g.network().model))
            .chain(depth.as_ref().map(|d| &d.network().model));
        let mut records: Vec<ModelRecord> = Vec::new();
        for record in networks.map(ModelRecord::of) {
            if !records.contains(&record) {
                records.push(record);
            }
        }
        Ok(MappingModels { extractors, segmenter, depth, global, records })
    }
}

impl std::fmt::Display for MappingModels {
    /// `r2d2+disk (segmentation espnet, global NAME)`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let names: Vec<&str> = self.extractors.iter().map(|e| e.name()).collect();
        write!(f, "{} (", names.join("+"))?;
        match &self.segmenter {
            Some(s) => write!(f, "segmentation {}", s.network().name())?,
            None => write!(f, "no segmentation model")?,
        }
        if let Some(d) = &self.depth {
            write!(f, ", depth {}", d.network().name())?;
        }
        if let Some(g) = &self.global {
            write!(f, ", global {}", g.network().name())?;
        }
        let variants: Vec<String> = self.records.iter().filter(|r| r.variant.is_some()).map(ModelRecord::describe).collect();
        if !variants.is_empty() {
            write!(f, "; variants {}", variants.join(", "))?;
        }
        write!(f, ")")
    }
}

/// What a build made, for people (`Display`) and for tools (the JSON of `--report`).
#[derive(Clone, Debug, serde::Serialize)]
pub struct BuildReport {
    pub bundle: std::path::PathBuf,
    pub images: usize,
    pub registered_images: usize,
    pub points3d: usize,
    pub verified_pairs: usize,
    pub mean_reprojection_error_px: f64,
    /// What the map measured of its networks: how often two views of one 3D point get the
    /// same label, and the depth network's median rank correlation with the true depths.
    pub segmentation_agreement: Option<f64>,
    pub depth_rank_correlation: Option<f64>,
    /// Files left out because they are not whole images.
    pub unreadable_images: Vec<String>,
    /// What came from the network-output cache instead of being computed.
    pub from_cache: CacheUse,
    /// What the check of every camera after SfM from scratch did.
    pub camera_audit: Option<crate::sfm::CameraAudit>,
    pub stage_seconds: std::collections::BTreeMap<String, f64>,
    pub total_seconds: f64,
}

/// How much of a build's network outputs and matches the cache held.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct CacheUse {
    pub feature_sets: usize,
    pub feature_sets_from_cache: usize,
    pub pairs: usize,
    pub pairs_from_cache: usize,
}

impl BuildReport {
    pub fn new(
        path: &std::path::Path,
        bundle: &MapBundle,
        reconstruction: &Reconstruction,
        unreadable_images: Vec<String>,
        from_cache: CacheUse,
        stage_seconds: &[(&str, f64)],
        total_seconds: f64,
    ) -> Self {
        BuildReport {
            bundle: path.to_path_buf(),
            images: bundle.images.len(),
            registered_images: bundle.images.iter().filter(|i| i.pose.is_some()).count(),
            points3d: bundle.points.len(),
            verified_pairs: reconstruction.summary.verified_pairs,
            mean_reprojection_error_px: reconstruction.summary.mean_reprojection_error,
            segmentation_agreement: bundle.network_calibration.segmentation.as_ref().map(|s| s.agreement_rate),
            depth_rank_correlation: bundle.network_calibration.depth.as_ref().map(|d| d.median_rank_correlation),
            unreadable_images,
            from_cache,
            camera_audit: reconstruction.summary.camera_audit.clone(),
            stage_seconds: stage_seconds.iter().map(|(n, t)| (n.to_string(), *t)).collect(),
            total_seconds,
        }
    }
}

impl std::fmt::Display for BuildReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "wrote {}: {}/{} images registered, {} 3D points, mean reprojection error {:.2} px ({} verified pairs)",
            self.bundle.display(),
            self.registered_images,
            self.images,
            self.points3d,
            self.mean_reprojection_error_px,
            self.verified_pairs
        )?;
        if let Some(a) = self.segmentation_agreement {
            write!(f, "; segmentation: two views of a point agree {:.0}%", 100.0 * a)?;
        }
        if let Some(r) = self.depth_rank_correlation {
            write!(f, "; depth: rank correlation {r:.2} with the points' depths")?;
        }
        Ok(())
    }
}

/// What the user chose for a map; the bundle records it with what the build found.
#[derive(Clone, Debug)]
pub struct MapSettings {
    pub images_folder: std::path::PathBuf,
    pub extraction: ExtractionConfig,
    pub pairs: PairSelection,
    /// Words of the VLAD codebook (when no global descriptor model is configured).
    pub vlad_words: usize,
    /// Whether the track keypoints were refined featuremetrically before the points were
    /// triangulated again ([`refine_track_keypoints`]).
    pub featuremetric_keypoints: bool,
}

/// The bundle of a reconstructed map, built with `settings` from `pairs` image pairs.
pub fn assemble_bundle(
    images: Vec<DescribedImage>,
    reconstruction: &Reconstruction,
    points: MapPoints,
    global: GlobalDescriptors,
    models: &MappingModels,
    settings: &MapSettings,
    pairs: usize,
) -> Result<MapBundle> {
    let config = BuildConfig {
        extractors: models.extractors.iter().map(|e| e.name().to_string()).collect(),
        max_image_size: settings.extraction.max_image_size,
        segmentation_max_image_size: settings.extraction.segmentation_max_image_size,
        max_keypoints: settings.extraction.max_keypoints,
        descriptor_score: settings.extraction.descriptor_score,
        descriptor_score_rescaled: settings.extraction.descriptor_score_rescaled,
        min_pyramid_scale: settings.extraction.min_pyramid_scale,
        pyramid_step: settings.extraction.pyramid_step,
        precision: settings.extraction.precision,
        subpixel: settings.extraction.subpixel,
        featuremetric_keypoints: settings.featuremetric_keypoints,
        pairs: settings.pairs.to_string(),
        num_pairs: pairs,
        sfm_mode: reconstruction.mode,
        vlad_words: settings.vlad_words,
        images_folder: settings.images_folder.canonicalize().unwrap_or_else(|_| settings.images_folder.clone()),
    };
    let mut poses = vec![None; images.len()];
    for (id, im) in &reconstruction.model.images {
        let slot = (*id as usize).checked_sub(1).and_then(|i| poses.get_mut(i)).ok_or_else(|| Error::Invalid(format!("COLMAP returned an unknown image id {id}")))?;
        *slot = Some(im.pose);
    }
    let global_descriptor_dim = images.first().map(|im| im.global.len()).unwrap_or(0);
    let mut keypoint_depths = Vec::with_capacity(images.len());
    let mut global_descriptors = Vec::with_capacity(images.len());
    let mut map_images = Vec::with_capacity(images.len());
    let mut features = Vec::with_capacity(images.len());
    for ((i, im), point_ids) in images.into_iter().enumerate().zip(points.point_ids) {
        keypoint_depths.push(im.keypoint_depths);
        features.push(im.features.into_iter().zip(im.labels).zip(point_ids).map(|((features, labels), point_ids)| ImageFeatures { features, labels, point_ids }).collect());
        map_images.push(MapImage {
            name: im.name,
            camera_id: reconstruction.cameras.of_image[i],
            pose: poses[i],
            content_sha256: im.sha256,
            intrinsics_source: im.intrinsics_source,
            exif_camera: im.exif_camera,
        });
        global_descriptors.push(im.global);
    }
    let catalog = MapCatalog {
        tool_version: env!("CARGO_PKG_VERSION").to_string(),
        created_at: chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Secs, true),
        config,
        models: models.records.clone(),
        labels: models.segmenter.as_ref().map(|s| s.labels.clone()).unwrap_or_default(),
        cameras: reconstruction.refined_cameras(),
        extractors: models.extractors.iter().map(|e| ExtractorRecord { name: e.name().into(), dim: e.descriptor_dim(), fingerprint: e.fingerprint(), descriptor_space: e.descriptor_space() }).collect(),
        images: map_images,
        global_descriptor_kind: global.kind,
        global_descriptor_dim,
        global_descriptors,
        retrieval_codes: None,
        codebook: global.codebook,
        network_calibration: Default::default(),
        lineage: Vec::new(),
    };
    let mut bundle = MapBundle { catalog, features, points: points.points, observations: points.observations };
    let mut build = LineageEntry::now(LineageOperation::Build, None);
    build.images_added = bundle.images.iter().map(|im| im.name.clone()).collect();
    build.images_folder = Some(bundle.config.images_folder.clone());
    bundle.lineage.push(build);
    bundle.network_calibration = calibrate_networks(&bundle, &keypoint_depths);
    Ok(bundle)
}

/// The bundle as a COLMAP model: every extractor's keypoints concatenated per image, as
/// the build gave them to COLMAP (image ids are indices + 1).
pub fn to_colmap(bundle: &MapBundle) -> ColmapModel {
    let layout = KeypointLayout::new(bundle.features.iter().map(|sets| sets.iter().map(|f| f.features.len()).collect()).collect());
    let mut model = ColmapModel { cameras: bundle.cameras.clone(), ..Default::default() };
    for (i, im) in bundle.images.iter().enumerate() {
        let Some(pose) = im.pose else { continue };
        let points2d = bundle.features[i]
            .iter()
            .flat_map(|f| f.features.keypoints.iter().zip(&f.point_ids))
            .map(|(k, &p)| (k.x as f64 + COLMAP_PIXEL_OFFSET, k.y as f64 + COLMAP_PIXEL_OFFSET, if p >= 0 { p as u64 } else { INVALID_POINT3D_ID }))
            .collect();
        model.images.insert(i as u32 + 1, ColmapImage { name: im.name.clone(), camera_id: im.camera_id, pose, points2d });
    }
    for (id, p) in bundle.points.iter().enumerate() {
        model.points.insert(id as u64, ColmapPoint { xyz: p.xyz, rgb: p.rgb, error: p.reprojection_error, track: Vec::new() });
    }
    for o in &bundle.observations {
        if let Some(p) = model.points.get_mut(&(o.point_id as u64)) {
            p.track.push((o.image + 1, layout.index(o.image as usize, o.extractor as usize, o.keypoint as usize) as u32));
        }
    }
    model
}
