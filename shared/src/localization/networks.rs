//! The networks a query needs, run once per query (or their outputs found in the cache),
//! each timed for the report.

use std::time::Instant;

use ::image::RgbImage;

use super::{ms, QueryReport};
use crate::bundle::MapBundle;
use crate::depth::{DepthMap, DepthPredictor};
use crate::features::{build_extractors, ExtractionConfig, FeatureSet, LocalFeatureExtractor};
use crate::model_runtime::{ModelCatalog, Task};
use crate::network_cache::{ImageOutputs, NetworkOutputCache};
use crate::retrieval::GlobalDescriptorModel;
use crate::semantics::{Segmenter, UNLABELED};
use crate::{Error, Result};

/// The networks a query needs, loaded once, and an optional cache of their outputs.
pub struct QueryModels {
    pub extractors: Vec<Box<dyn LocalFeatureExtractor>>,
    pub segmenter: Option<Segmenter>,
    pub depth: Option<DepthPredictor>,
    pub global: Option<GlobalDescriptorModel>,
    /// Network outputs are looked up here first (by the query's content hash and each
    /// model's fingerprint) and stored after they are computed; their timings then say
    /// how long the lookup took.
    pub cache: Option<NetworkOutputCache>,
}

impl QueryModels {
    /// The networks that describe queries as the map's images were described: the map's
    /// extractors (same fingerprints), its segmentation and global descriptor models, and
    /// with `with_depth` the depth model the map measured (else the catalog's first).
    pub fn for_map(bundle: &MapBundle, catalog: Option<&ModelCatalog>, with_depth: bool, cache: Option<NetworkOutputCache>) -> Result<Self> {
        let c = &bundle.config;
        let extraction = ExtractionConfig {
            max_image_size: c.max_image_size,
            max_keypoints: c.max_keypoints,
            descriptor_score: c.descriptor_score,
            descriptor_score_rescaled: c.descriptor_score_rescaled,
            ..Default::default()
        };
        let names: Vec<String> = bundle.extractors.iter().map(|e| e.name.clone()).collect();
        let extractors = build_extractors(&names, catalog, &extraction)?;
        for (e, rec) in extractors.iter().zip(&bundle.extractors) {
            if e.fingerprint() != rec.fingerprint {
                return Err(Error::Invalid(format!(
                    "extractor {} differs from the one the map was built with (model or settings changed); rebuild the map or use the same models",
                    rec.name
                )));
            }
        }
        let segmentation = bundle.models.iter().find(|m| m.task == Task::SemanticSegmentation.as_str()).map(|m| m.name.as_str());
        let segmenter = match (catalog, segmentation) {
            (Some(c), Some(n)) => Segmenter::from_catalog(c, Some(n), extraction.max_image_size)?,
            _ => None,
        };
        let depth_model = bundle.models.iter().find(|m| m.task == Task::MonocularDepth.as_str()).map(|m| m.name.as_str());
        let depth = match catalog {
            Some(c) if with_depth => DepthPredictor::from_catalog(c, depth_model, extraction.max_image_size)?,
            _ => None,
        };
        let global = match (catalog, bundle.global_descriptor_kind.strip_prefix("onnx:")) {
            (Some(c), Some(n)) => GlobalDescriptorModel::from_catalog(c, Some(n), extraction.max_image_size)?,
            (None, Some(n)) => return Err(Error::Invalid(format!("the map's global descriptors come from model '{n}', which needs a models directory"))),
            _ => None,
        };
        Ok(QueryModels { extractors, segmenter, depth, global, cache })
    }
}

/// One query image.
pub struct QueryImage<'a> {
    pub name: &'a str,
    pub image: &'a RgbImage,
    /// SHA-256 of the image file, the key of [`QueryModels::cache`] (no caching without it).
    pub sha256: Option<String>,
}

/// What the networks say about a query.
pub struct NetworkOutputs {
    pub features: Vec<FeatureSet>,
    /// Per extractor, the label of each keypoint.
    pub labels: Vec<Vec<u8>>,
    pub depth: Option<DepthMap>,
    pub global: Option<Vec<f32>>,
    /// Milliseconds the global descriptor took (it counts as retrieval time).
    pub global_ms: f64,
}

/// Runs the query's networks (or finds their outputs in the cache), timing each in
/// `report` (`net_NAME`, and `networks` for all but the global descriptor).
pub fn run_networks(models: &QueryModels, query: &QueryImage, with_depth: bool, report: &mut QueryReport) -> Result<NetworkOutputs> {
    let mut outputs = ImageOutputs::new(query.image, models.cache.as_ref(), query.sha256.as_deref());
    let t = Instant::now();
    let mut features = Vec::new();
    for ex in &models.extractors {
        let t1 = Instant::now();
        features.push(outputs.features(ex.as_ref())?);
        report.timings_ms.insert(format!("net_{}", ex.name()), ms(t1));
    }
    let mut labels: Vec<Vec<u8>> = features.iter().map(|f| vec![UNLABELED; f.len()]).collect();
    if let Some(seg) = &models.segmenter {
        let t1 = Instant::now();
        for ((ex, set), kp_labels) in models.extractors.iter().zip(&features).zip(&mut labels) {
            *kp_labels = outputs.keypoint_labels(seg, &ex.fingerprint(), set)?;
        }
        report.timings_ms.insert(format!("net_{}", seg.network().name()), ms(t1));
    }
    let depth = match &models.depth {
        Some(d) if with_depth => {
            let t1 = Instant::now();
            let map = outputs.depth(d)?;
            report.timings_ms.insert(format!("net_{}", d.network().name()), ms(t1));
            Some(map)
        }
        _ => None,
    };
    report.timings_ms.insert("networks".into(), ms(t));
    let (mut global, mut global_ms) = (None, 0.0);
    if let Some(g) = &models.global {
        let t1 = Instant::now();
        global = Some(outputs.global_descriptor(g)?);
        global_ms = ms(t1);
        report.timings_ms.insert(format!("net_{}", g.network().name()), global_ms);
    }
    report.networks_cached = models.cache.is_some() && query.sha256.is_some() && outputs.computed == 0;
    Ok(NetworkOutputs { features, labels, depth, global, global_ms })
}
