//! Local features: keypoints with descriptors, from one or several extractors at once.
//!
//! Every extractor implements [`LocalFeatureExtractor`] and is chosen by name
//! ([`build_extractors`]). Learned extractors are ONNX networks described by the model
//! manifest (`r2d2`, `disk`, SuperPoint-style exports: [`dense`]); the `classic`
//! extractor ([`classic`]) needs no model file so that the tools run anywhere.
//! Keypoints are always returned in original-image pixel coordinates.

pub mod aliked;
pub mod classic;
pub mod dense;
pub mod featuremetric;
pub mod nms;
pub mod xfeat;

use ::image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::image::ImageSizes;
use crate::model_runtime::{ModelCatalog, OnnxModel, Precision, Task};
use crate::{Error, Result};

/// Name of the extractor that needs no model file.
pub const CLASSIC: &str = "classic";
/// The extractors a query runs unless told otherwise: the default profile's
/// ([`crate::profile::STANDARD_EXTRACTORS`]), named here so that the query's settings need
/// not know the profiles that are made of them.
pub const DEFAULT_EXTRACTORS: [&str; 1] = ["aliked-n16"];
/// Suffix that turns an R2D2-type extractor into the paper's enhanced descriptor (Eq. 2).
pub const ENHANCED_SUFFIX: &str = "-enhanced";
/// R2D2's pyramid: each level 2^(1/4) smaller than the one above.
pub const R2D2_PYRAMID_STEP: f32 = 1.189_207_1;

/// One detected keypoint, in original-image pixels (centre of the top-left pixel at 0, 0).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Keypoint {
    pub x: f32,
    pub y: f32,
    /// Size of one network pixel at the detection level, in original pixels.
    pub scale: f32,
    /// The detector's ranking score (R2D2: reliability x repeatability; DISK: heatmap logit).
    pub score: f32,
    /// R2D2 reliability (descriptor confidence); 1 for extractors without one.
    pub reliability: f32,
    /// R2D2 repeatability (detector response); the score for other extractors.
    pub repeatability: f32,
}

/// The keypoints and descriptors of one extractor on one image.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FeatureSet {
    pub extractor: String,
    pub dim: usize,
    pub keypoints: Vec<Keypoint>,
    /// Row-major, `keypoints.len() x dim`.
    pub descriptors: Vec<f32>,
    /// With [`ExtractionConfig::descriptor_patches`]: per keypoint, the descriptor map
    /// around it, [`featuremetric::PATCH_LEN`] samples of `dim` values (row-major offsets
    /// -1, 0, +1 network pixels at its detection level, the keypoint in the middle),
    /// for the featuremetric refinement of the final pose. Empty otherwise.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub patches: Vec<f32>,
}

impl FeatureSet {
    pub fn new(extractor: &str, dim: usize) -> Self {
        FeatureSet { extractor: extractor.to_string(), dim, keypoints: Vec::new(), descriptors: Vec::new(), patches: Vec::new() }
    }

    /// The descriptor patch of keypoint `i` ([`Self::patches`]), if the set has patches.
    pub fn patch(&self, i: usize) -> Option<&[f32]> {
        featuremetric::patch_of(&self.patches, self.dim, self.len(), i)
    }

    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    pub fn descriptor(&self, i: usize) -> &[f32] {
        &self.descriptors[i * self.dim..(i + 1) * self.dim]
    }

    /// The keypoints at `indices`, in that order, with their descriptors.
    pub fn subset(&self, indices: &[usize]) -> FeatureSet {
        let mut out = FeatureSet::new(&self.extractor, self.dim);
        for &i in indices {
            out.keypoints.push(self.keypoints[i]);
            out.descriptors.extend_from_slice(self.descriptor(i));
            if let Some(p) = self.patch(i) {
                out.patches.extend_from_slice(p);
            }
        }
        out
    }
}

/// Which keypoint score `s` multiplies the R2D2 descriptor in the enhanced descriptor d' = d x s (Eq. 2).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum DescriptorScore {
    #[default]
    Reliability,
    Repeatability,
    Product,
}

impl DescriptorScore {
    pub fn of(self, k: &Keypoint) -> f32 {
        match self {
            DescriptorScore::Reliability => k.reliability,
            DescriptorScore::Repeatability => k.repeatability,
            DescriptorScore::Product => k.reliability * k.repeatability,
        }
    }

    /// The smallest score a kept keypoint can have: the detection thresholds of `config`.
    pub fn floor(self, config: &ExtractionConfig) -> f32 {
        match self {
            DescriptorScore::Reliability => config.reliability_threshold,
            DescriptorScore::Repeatability => config.repeatability_threshold,
            DescriptorScore::Product => config.reliability_threshold * config.repeatability_threshold,
        }
    }

    /// The weight s of Eq. 2 for keypoint `k`: the score itself, or with `rescaled` the
    /// score above its floor as a fraction of what lies above it, (s - floor) / (1 - floor),
    /// so that the weights span [0, 1] instead of [floor, 1].
    pub fn weight(self, k: &Keypoint, config: &ExtractionConfig) -> f32 {
        let s = self.of(k);
        if !config.descriptor_score_rescaled {
            return s;
        }
        let floor = self.floor(config);
        ((s - floor) / (1.0 - floor).max(f32::EPSILON)).clamp(0.0, 1.0)
    }
}

/// Settings shared by all extractors.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct ExtractionConfig {
    /// Longest image side the networks see (default 1024) ...
    pub max_image_size: u32,
    /// ... but the segmentation network, when this is set (the labels of keypoints are
    /// read from its label map at their positions, whatever its size).
    pub segmentation_max_image_size: Option<u32>,
    /// Keypoints kept per extractor and image.
    pub max_keypoints: usize,
    /// R2D2: keep keypoints with reliability at least this.
    pub reliability_threshold: f32,
    /// R2D2: keep keypoints with repeatability at least this.
    pub repeatability_threshold: f32,
    /// R2D2: smallest pyramid level, as a fraction of the largest (1 for one scale).
    pub min_pyramid_scale: f32,
    /// R2D2: the factor between pyramid levels (2^(1/4), R2D2's own).
    pub pyramid_step: f32,
    /// The precision of the networks run: float32, or their INT8 variants where the
    /// models directory has them (`scripts/quantize_models.py`).
    pub precision: Precision,
    /// R2D2-enhanced: which score multiplies the descriptor ...
    pub descriptor_score: DescriptorScore,
    /// ... and whether it is rescaled from [floor, 1] to [0, 1] ([`DescriptorScore::weight`]).
    /// The default reading, reliability rescaled, matched best of the six (MMA@3 0.951
    /// against 0.950 raw and 0.949 for plain R2D2; repeatability and the product 0.941 to
    /// 0.943); raw, the reliability of kept keypoints is so close to 1 that d' = d x s
    /// changed no pose on strecha. Localization with it equals plain R2D2's within the
    /// seeds' spread on strecha and the synthetic scene.
    pub descriptor_score_rescaled: bool,
    /// Refine each detection of the dense extractors (R2D2, DISK, XFeat) to sub-pixel
    /// position on the detector's own score map ([`nms::refine_peak`]); descriptors are
    /// read where they were (XFeat samples its grid at the refined position). Off here;
    /// the `standard` and `accurate` profiles turn it on ([`crate::profile::Profile::extraction`];
    /// ALIKED's keypoints are sub-pixel as found, so for it the setting only records that).
    pub subpixel: bool,
    /// R2D2 and DISK: keep the descriptor map around each keypoint
    /// ([`FeatureSet::patches`]) for the featuremetric refinement of queries
    /// ([`crate::localization::LocalizerConfig::featuremetric_refinement`]); the
    /// keypoints and descriptors are the same with or without.
    pub descriptor_patches: bool,
}

impl ExtractionConfig {
    /// The longest side of the copy the segmentation network labels.
    pub fn segmentation_image_size(&self) -> u32 {
        self.segmentation_max_image_size.unwrap_or(self.max_image_size)
    }
}

impl Default for ExtractionConfig {
    fn default() -> Self {
        ExtractionConfig {
            max_image_size: 1024,
            segmentation_max_image_size: None,
            max_keypoints: 4096,
            reliability_threshold: 0.7,
            repeatability_threshold: 0.7,
            min_pyramid_scale: 0.3,
            pyramid_step: R2D2_PYRAMID_STEP,
            precision: Precision::Float32,
            descriptor_score: DescriptorScore::Reliability,
            descriptor_score_rescaled: true,
            subpixel: false,
            descriptor_patches: false,
        }
    }
}

/// A local feature extractor. Implementations are `Sync` and keep their sessions, so
/// one instance serves every image.
pub trait LocalFeatureExtractor: Send + Sync {
    /// The name it was chosen by (`r2d2`, `r2d2-enhanced`, `disk`, `classic`, ...).
    fn name(&self) -> &str;
    fn descriptor_dim(&self) -> usize;
    /// sha256 of the model file, with the settings that change its output, for feature
    /// caches.
    fn fingerprint(&self) -> String;
    /// What two feature sets must share for their descriptors to be matched: the
    /// extractor, the lineage of its model (a variant's float model's sha256) and the
    /// settings that change descriptors. Query-time settings (the pyramid, thresholds,
    /// the keypoint budget, the precision) are not part of it.
    fn descriptor_space(&self) -> String;
    /// The network it runs, for the records of maps and reports (none for `classic`).
    fn network(&self) -> Option<&OnnxModel> {
        None
    }
    /// The least cosine similarity a match of its descriptors needs, if any (XFeat's
    /// own threshold; mutual nearest neighbours alone for the others), wherever they are
    /// matched: map pairs, SCW and the query's 2D-3D matches
    /// ([`crate::matching::MatchOptions::for_extractor`]).
    fn min_match_similarity(&self) -> Option<f32> {
        None
    }
    /// Whether its score and descriptor maps are at the resolution it detects at (R2D2,
    /// DISK), so that a keypoint can be placed between pixels, rather than on a coarser
    /// grid (XFeat's 8-pixel cells, whose keypoints stay where the cells put them).
    fn detects_at_full_resolution(&self) -> bool {
        false
    }
    /// Whether it hands back a descriptor patch around each keypoint when
    /// [`ExtractionConfig::descriptor_patches`] asks (the featuremetric refinement's input).
    fn keeps_descriptor_patches(&self) -> bool {
        false
    }
    /// Keypoints and descriptors of one image (original resolution; the extractor takes
    /// the sizes it needs from `image`, which keeps them for the other networks).
    fn extract_from(&self, image: &ImageSizes) -> Result<FeatureSet>;

    /// [`Self::extract_from`] for an image no other network sees.
    fn extract(&self, image: &RgbImage) -> Result<FeatureSet> {
        self.extract_from(&ImageSizes::new(image))
    }
}

/// The extractor names a catalog offers: every local-feature model, `-enhanced` for
/// R2D2-type ones, and `classic`.
pub fn available_extractors(catalog: Option<&ModelCatalog>) -> Vec<String> {
    let mut names = Vec::new();
    if let Some(c) = catalog {
        for m in c.by_task(Task::LocalFeatures) {
            names.push(m.name.clone());
            if dense::decoder_of(m) == Some(dense::DenseDecoder::R2d2) {
                names.push(format!("{}{ENHANCED_SUFFIX}", m.name));
            }
        }
    }
    names.push(CLASSIC.to_string());
    names
}

/// Builds the named extractors (several may share one network: each keeps its own session).
pub fn build_extractors(
    names: &[String],
    catalog: Option<&ModelCatalog>,
    config: &ExtractionConfig,
) -> Result<Vec<Box<dyn LocalFeatureExtractor>>> {
    let mut out: Vec<Box<dyn LocalFeatureExtractor>> = Vec::new();
    for name in names {
        let name = name.trim();
        if name == CLASSIC {
            out.push(Box::new(classic::ClassicExtractor::new(config.clone())));
            continue;
        }
        let (model_name, enhanced) = match name.strip_suffix(ENHANCED_SUFFIX) {
            Some(base) => (base, true),
            None => (name, false),
        };
        let spec = catalog.and_then(|c| {
            c.get(model_name).filter(|m| m.task == Task::LocalFeatures && !m.is_variant()).map(|m| (c, c.with_precision(m, config.precision)))
        });
        let Some((catalog, spec)) = spec else {
            return Err(Error::UnknownExtractor {
                name: name.to_string(),
                available: available_extractors(catalog).join(", "),
            });
        };
        out.push(Box::new(dense::DenseExtractor::load(catalog, spec, enhanced, config.clone())?));
    }
    Ok(out)
}

/// Runs several extractors on one image; each keeps its own keypoint set.
pub fn extract_all(extractors: &[Box<dyn LocalFeatureExtractor>], image: &RgbImage) -> Result<Vec<FeatureSet>> {
    extractors.iter().map(|e| e.extract(image)).collect()
}

/// The paper's enhanced R2D2 descriptor (Eq. 2): d' = d x s, with s the keypoint's
/// descriptor score as `config` reads it ([`DescriptorScore::weight`]), applied in place
/// to unit descriptors.
pub fn enhance_descriptors(set: &mut FeatureSet, config: &ExtractionConfig) {
    let dim = set.dim;
    for (k, row) in set.keypoints.iter().zip(set.descriptors.chunks_mut(dim)) {
        let s = config.descriptor_score.weight(k, config);
        row.iter_mut().for_each(|v| *v *= s);
    }
    set.extractor = format!("{}{ENHANCED_SUFFIX}", set.extractor.trim_end_matches(ENHANCED_SUFFIX));
}

/// Keeps the `k` entries with the highest score (stable for equal scores).
pub(crate) fn top_k_by<T>(items: &mut Vec<T>, k: usize, score: impl Fn(&T) -> f32) {
    items.sort_by(|a, b| score(b).total_cmp(&score(a)));
    items.truncate(k);
}

/// L2-normalises each `dim`-long row in place (rows of zeros stay zero).
pub fn l2_normalize_rows(data: &mut [f32], dim: usize) {
    for row in data.chunks_mut(dim) {
        let n = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        if n > 0.0 {
            row.iter_mut().for_each(|v| *v /= n);
        }
    }
}
