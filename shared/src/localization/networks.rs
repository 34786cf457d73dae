//! The networks a query needs, run once per query (or their outputs found in the cache),
//! each timed for the report.

use std::time::Instant;

use ::image::RgbImage;

use super::{ms, QueryReport};
use super::LocalizerConfig;
use crate::bundle::{ExtractorRecord, MapCatalog, ModelRecord};
use crate::depth::{DepthMap, DepthPredictor};
use crate::features::{build_extractors, ExtractionConfig, FeatureSet, LocalFeatureExtractor};
use crate::matching::MatchOptions;
use crate::model_runtime::{ModelCatalog, OnnxModel, Precision, Task};
use crate::network_cache::{ImageOutputs, NetworkOutputCache};
use crate::retrieval::GlobalDescriptorModel;
use crate::semantics::{Segmenter, UNLABELED};
use crate::{Error, Result};

/// The networks a query needs, loaded once, and an optional cache of their outputs.
pub struct QueryModels {
    /// The extractors whose features are matched against the map, in the map's order ...
    pub extractors: Vec<Box<dyn LocalFeatureExtractor>>,
    /// ... and the map's extractor (index into [`MapBundle::extractors`]) each of them is
    /// matched against.
    pub map_extractors: Vec<usize>,
    /// The extractor of the map's VLAD codebook when it is not among `extractors`: run
    /// for retrieval only (a map built with several profiles' extractors has one codebook).
    pub retrieval_extractor: Option<Box<dyn LocalFeatureExtractor>>,
    /// Why the query runs other extractors than `config.extractors` asked for, if it does.
    pub extractor_note: Option<String>,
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

/// The map's extractors a query runs (indices into the map's `extractors`, in the map's
/// order): those of `wanted` the map holds; when it holds none of them, all of its own,
/// with the reason. So a map built with several profiles' extractors serves each
/// profile with its own, and a map of other extractors still serves every profile.
pub fn select_map_extractors(map_extractors: &[ExtractorRecord], wanted: &[String]) -> (Vec<usize>, Option<String>) {
    let held: Vec<usize> = (0..map_extractors.len()).filter(|&x| wanted.contains(&map_extractors[x].name)).collect();
    if !held.is_empty() {
        return (held, None);
    }
    let names: Vec<&str> = map_extractors.iter().map(|e| e.name.as_str()).collect();
    (
        (0..map_extractors.len()).collect(),
        Some(format!("the map holds none of the extractors {} asked for; the query runs the map's own ({})", wanted.join(", "), names.join(", "))),
    )
}

impl QueryModels {
    /// The networks that describe queries in the map's descriptor spaces: the map's
    /// extractors that `config.extractors` names ([`select_map_extractors`]: the same
    /// models, or their variants), its segmentation and global descriptor models, and
    /// with `with_depth` the depth model the map measured (else the catalog's first),
    /// each in `config.network_precision` where the catalog has that variant, and R2D2's
    /// pyramid as `config` asks (else the map's).
    pub fn for_map(bundle: &MapCatalog, catalog: Option<&ModelCatalog>, config: &LocalizerConfig, with_depth: bool, cache: Option<NetworkOutputCache>) -> Result<Self> {
        let c = &bundle.config;
        let extraction = ExtractionConfig {
            min_pyramid_scale: config.query_min_pyramid_scale.unwrap_or(c.min_pyramid_scale),
            pyramid_step: config.query_pyramid_step.unwrap_or(c.pyramid_step),
            precision: config.network_precision,
            segmentation_max_image_size: config.query_segmentation_max_image_size.or(c.segmentation_max_image_size),
            descriptor_patches: config.featuremetric_refinement,
            ..c.extraction()
        };
        let (map_extractors, extractor_note) = select_map_extractors(&bundle.extractors, &config.extractors);
        let build = |x: usize| -> Result<Box<dyn LocalFeatureExtractor>> {
            let rec = &bundle.extractors[x];
            let e = build_extractors(std::slice::from_ref(&rec.name), catalog, &extraction)?.remove(0);
            if e.descriptor_space() != rec.descriptor_space {
                return Err(Error::Invalid(format!(
                    "extractor {} describes images differently from the one the map was built with (another model, or other descriptor settings): rebuild the map or use the models it was built with",
                    rec.name
                )));
            }
            Ok(e)
        };
        let extractors = map_extractors.iter().map(|&x| build(x)).collect::<Result<Vec<_>>>()?;
        if config.featuremetric_refinement && !extractors.iter().any(|e| e.keeps_descriptor_patches()) {
            let names: Vec<&str> = extractors.iter().map(|e| e.name()).collect();
            return Err(Error::Invalid(format!(
                "the featuremetric refinement reads descriptor maps, which only r2d2 and disk keep, and this query runs {}: run one of them (--features, --profile accurate) on a map that holds it, or leave featuremetric_refinement off",
                names.join(", ")
            )));
        }
        // VLAD retrieval reads the codebook's extractor (a global descriptor model needs none).
        let retrieval_extractor = match (&bundle.codebook, bundle.global_descriptor_kind.starts_with("onnx:")) {
            (Some(cb), false) if !map_extractors.iter().any(|&x| bundle.extractors[x].name == cb.extractor) => {
                let x = bundle.extractors.iter().position(|e| e.name == cb.extractor).ok_or_else(|| Error::Invalid(format!("the map's VLAD codebook is over extractor {}, which the map does not hold", cb.extractor)))?;
                Some(build(x)?)
            }
            _ => None,
        };
        let (size, precision) = (extraction.max_image_size, extraction.precision);
        let recorded = |task: Task| bundle.models.iter().find(|m| m.task == task.as_str());
        let segmenter = match (catalog, recorded(Task::SemanticSegmentation)) {
            (Some(c), Some(m)) => Segmenter::from_catalog(c, Some(&m.name), extraction.segmentation_image_size(), precision)?,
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
            .chain(&retrieval_extractor)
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
        Ok(QueryModels { extractors, map_extractors, retrieval_extractor, extractor_note, segmenter, depth, global, cache, records })
    }

    /// How each extractor's descriptors are matched, in the order of `extractors`.
    pub fn match_options(&self) -> Vec<MatchOptions> {
        self.extractors.iter().map(|e| MatchOptions::for_extractor(e.as_ref())).collect()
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
    /// Where the query is known to have been taken: retrieval keeps the images within it.
    pub prior: Option<&'a super::prior::QueryPrior>,
}

/// What the networks say about a query.
pub struct NetworkOutputs {
    /// Per extractor of [`QueryModels::extractors`], its keypoints and descriptors.
    pub features: Vec<FeatureSet>,
    /// The features of [`QueryModels::retrieval_extractor`], for VLAD only.
    pub retrieval_features: Option<FeatureSet>,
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
    let mut retrieval_features = None;
    if let Some(ex) = &models.retrieval_extractor {
        let t1 = Instant::now();
        retrieval_features = Some(outputs.features(ex.as_ref())?);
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
    report.extractors = models.extractors.iter().map(|e| e.name().to_string()).collect();
    report.extractor_note = models.extractor_note.clone();
    Ok(NetworkOutputs { features, retrieval_features, labels, depth, global, global_ms })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn records(names: &[&str]) -> Vec<ExtractorRecord> {
        names.iter().map(|n| ExtractorRecord { name: n.to_string(), dim: 64, fingerprint: String::new(), descriptor_space: String::new() }).collect()
    }

    #[test]
    fn a_query_runs_the_extractors_it_asks_for_that_the_map_holds_in_the_map_order() {
        let map = records(&["xfeat", "r2d2", "disk"]);
        let wanted = |names: &[&str]| names.iter().map(|n| n.to_string()).collect::<Vec<_>>();
        assert_eq!(select_map_extractors(&map, &wanted(&["disk", "r2d2"])), (vec![1, 2], None));
        assert_eq!(select_map_extractors(&map, &wanted(&["xfeat"])), (vec![0], None));
        assert_eq!(select_map_extractors(&map, &wanted(&["r2d2", "superpoint"])), (vec![1], None), "those it holds");
        let (all, note) = select_map_extractors(&records(&["classic"]), &wanted(&["r2d2", "disk"]));
        assert_eq!(all, vec![0], "a map of none of them is queried with its own");
        let note = note.expect("with the reason");
        assert!(note.contains("r2d2, disk") && note.contains("(classic)"), "{note}");
    }
}
