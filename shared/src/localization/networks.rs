//! The networks a query needs, run once per query (or their outputs found in the cache),
//! each timed for the report.

use std::time::Instant;

use ::image::RgbImage;

use super::{ms, QueryReport};
use super::LocalizerConfig;
use crate::bundle::{MapBundle, ModelRecord};
use crate::depth::{DepthMap, DepthPredictor};
use crate::features::{build_extractors, ExtractionConfig, FeatureSet, LocalFeatureExtractor};
use crate::model_runtime::{ModelCatalog, OnnxModel, Precision, Task};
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
    /// The networks that run, with the variant of each (for reports).
    pub records: Vec<ModelRecord>,
}

impl QueryModels {
    /// The networks that describe queries in the map's descriptor spaces: the map's
    /// extractors (the same models, or their variants), its segmentation and global
    /// descriptor models, and with `with_depth` the depth model the map measured (else the
    /// catalog's first), each in `config.network_precision` where the catalog has that
    /// variant, and R2D2's pyramid as `config` asks (else the map's).
    pub fn for_map(bundle: &MapBundle, catalog: Option<&ModelCatalog>, config: &LocalizerConfig, with_depth: bool, cache: Option<NetworkOutputCache>) -> Result<Self> {
        let c = &bundle.config;
        let extraction = ExtractionConfig {
            min_pyramid_scale: config.query_min_pyramid_scale.unwrap_or(c.min_pyramid_scale),
            pyramid_step: config.query_pyramid_step.unwrap_or(c.pyramid_step),
            precision: config.network_precision,
            ..c.extraction()
        };
        let names: Vec<String> = bundle.extractors.iter().map(|e| e.name.clone()).collect();
        let extractors = build_extractors(&names, catalog, &extraction)?;
        for (e, rec) in extractors.iter().zip(&bundle.extractors) {
            if e.descriptor_space() != rec.descriptor_space {
                return Err(Error::Invalid(format!(
                    "extractor {} describes images differently from the one the map was built with (another model, or other descriptor settings): rebuild the map or use the models it was built with",
                    rec.name
                )));
            }
        }
        let (size, precision) = (extraction.max_image_size, extraction.precision);
        let recorded = |task: Task| bundle.models.iter().find(|m| m.task == task.as_str());
        let segmenter = match (catalog, recorded(Task::SemanticSegmentation)) {
            (Some(c), Some(m)) => Segmenter::from_catalog(c, Some(&m.name), size, precision)?,
            _ => None,
        };
        let depth = match catalog {
            Some(c) if with_depth => DepthPredictor::from_catalog(c, recorded(Task::MonocularDepth).map(|m| m.name.as_str()), size, precision)?,
            _ => None,
        };
        let global = match (catalog, bundle.global_descriptor_kind.strip_prefix("onnx:")) {
            (Some(c), Some(n)) => GlobalDescriptorModel::from_catalog(c, Some(n), size, precision)?,
            (None, Some(n)) => return Err(Error::Invalid(format!("the map's global descriptors come from model '{n}', which needs a models directory"))),
            _ => None,
        };
        let networks: Vec<&OnnxModel> = extractors
            .iter()
            .filter_map(|e| e.network())
            .chain(segmenter.as_ref().map(|s| &s.network().model))
            .chain(depth.as_ref().map(|d| &d.network().model))
            .chain(global.as_ref().map(|g| &g.network().model))
            .collect();
        let mut records: Vec<ModelRecord> = Vec::new();
        for (model, record) in networks.iter().map(|m| (m, ModelRecord::of(m))) {
            // The map's labels, calibration and global descriptors came from its own
            // models: another model (not a variant of the same file) is refused.
            if let Some(map_record) = bundle.models.iter().find(|r| r.name == record.name && r.task == record.task) {
                if map_record.sha256 != record.sha256 {
                    return Err(model.contract(format!(
                        "the map was built with {} '{}' of sha256 {}, but this models directory's is {} (neither is a variant of the other): use the models the map was built with, or rebuild the map",
                        record.task, record.name, map_record.sha256, record.sha256
                    )));
                }
            }
            if !records.contains(&record) {
                records.push(record);
            }
        }
        Ok(QueryModels { extractors, segmenter, depth, global, cache, records })
    }

    /// The networks that would run for `precision` but have no variant of it here.
    pub fn missing_variants(&self, precision: Precision) -> Vec<String> {
        ModelRecord::without_variant(&self.records, precision)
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
    report.networks = models.records.clone();
    Ok(NetworkOutputs { features, labels, depth, global, global_ms })
}
