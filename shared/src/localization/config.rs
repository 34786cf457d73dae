//! What the query pipeline can be told: the stages `--disable` switches off, and every
//! threshold, with its default ([`LocalizerConfig`], read from TOML).

use serde::{Deserialize, Serialize};

use super::rules::RuleSource;
use crate::estimators::RansacOptions;
use crate::model_runtime::Precision;
use crate::{Error, Result};

/// Stages that `--disable` can switch off (named in lower case: scw, scc, multi,
/// cluster, wransac, dcv).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum Stage {
    Scw,
    Scc,
    Multi,
    Cluster,
    Wransac,
    Dcv,
}

/// Thresholds of the pipeline (defaults tuned on the shared data and the synthetic scene).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LocalizerConfig {
    /// The local feature extractors a query runs, among the map's (the profile's; a map
    /// that holds none of them is queried with its own, see
    /// [`super::networks::select_map_extractors`]).
    pub extractors: Vec<String>,
    /// Database images retrieved by global descriptor.
    pub top_k: usize,
    /// A map retrieved from by its sign codes: the images their Hamming distance
    /// shortlists, whose descriptors are read and ranked by exact cosine for the top_k.
    pub retrieval_shortlist: usize,
    /// On a georeferenced map, a query's EXIF GPS fix keeps retrieval to the map images
    /// within [`LocalizerConfig::gps_prior_radius`] of it (unless a prior is given).
    pub use_exif_gps: bool,
    /// The radius (metres) of the region a GPS fix allows, or three times the error the
    /// fix reports when that is larger: a phone's fix in a street is usually within
    /// 5-10 m, and a few tens of metres in a deep urban canyon.
    pub gps_prior_radius: f64,
    /// Eq. 1 weights of homography inliers (S_c) and same-label matches (S_f).
    pub scw_alpha1: f64,
    pub scw_alpha2: f64,
    /// Candidates kept after SCW: at most this many ...
    pub scw_keep: usize,
    /// ... with S_R at least this fraction of the best.
    pub scw_min_ratio: f64,
    /// Homography RANSAC threshold, pixels at the resolution the features were found at
    /// (the map's `max_image_size`).
    pub homography_threshold_px: f64,
    /// PnP RANSAC threshold e_t, pixels at the resolution the features were found at
    /// (scaled by mu in weighted RANSAC, Eq. 6). Chosen over 4, 5.33 and 8 on strecha,
    /// the synthetic scene and the sacre_coeur leave-one-out together (5.33 is 8 px of
    /// the 1536 px strecha photos when features are found at 1024 px).
    pub pnp_threshold_px: f64,
    /// Pose clustering: centres within this fraction of the scene scale ...
    pub cluster_distance_fraction: f64,
    /// ... and orientations within this angle belong together.
    pub cluster_angle_deg: f64,
    /// A candidate's own pose needs this many inliers to take part in clustering.
    pub cluster_min_inliers: usize,
    /// SCC's rules: `calibrated` by the map's measurement of its segmentation model, or
    /// `plain` (the paper's: dynamic classes go, labels must agree). See [`super::rules`].
    pub semantic_rules: RuleSource,
    /// Calibrated SCC: a pair of different labels (map, query) is rejected when the query's
    /// label is less than this many times as likely on a new view of a point with the
    /// map's label as on a view of any point (the map's held-out views; a wrong match's
    /// label is about independent of its point).
    pub scc_min_likelihood_ratio: f64,
    /// Calibrated SCC: a dynamic class is removed only when its keypoints land on the
    /// map's 3D points at less than this rate relative to all keypoints (about 0 for
    /// things that move, about 1 for a class the model puts on static structure).
    pub scc_dynamic_max_relative_rate: f64,
    /// DCV's rules: `calibrated` by the map's measurement of its depth network, or `plain`
    /// (the fixed `dcv_threshold`).
    pub depth_rules: RuleSource,
    /// Plain DCV: matches whose normalised adaptive ordinal cost exceeds this are flagged
    /// (and removed unless the pose found without them reprojects them within e_t).
    pub dcv_threshold: f64,
    /// Calibrated DCV: the threshold is the cost this share of the map's true matches stay
    /// under ...
    pub dcv_true_match_quantile: f64,
    /// ... and DCV stands aside when the network's depth order agrees with the map's
    /// depths by a median rank correlation below this.
    pub dcv_min_rank_correlation: f64,
    /// A pose needs at least this many inliers.
    pub min_inliers: usize,
    pub ransac_max_iterations: usize,
    pub seed: u64,
    /// For queries without known intrinsics (no file line, no EXIF): search the focal
    /// length that minimises the inliers' reprojection error, from half to twice the guess,
    /// then twice more within 15 % of the estimate.
    pub estimate_unknown_focal: bool,
    /// For the same queries, after the focal: search the first radial coefficient too
    /// (SIMPLE_RADIAL k within +-0.3), then the focal once more within 5 %.
    pub estimate_unknown_distortion: bool,
    /// A camera given by the user (or the map's calibration of the query's camera) is used
    /// as given; with a tolerance above 0 its focal is refined within it. That is for a
    /// focal calibrated by another reconstruction, which agrees with the map only to a
    /// few percent (the sacre_coeur leave-one-out with the 10-image reconstruction's
    /// cameras: 6/10 held fixed, 10/10 refined within 5 %). With a camera calibrated for
    /// this map it costs accuracy (strecha Herz-Jesus-P25: median 0.005 m held fixed,
    /// 0.009 m refined within 5 %).
    pub focal_tolerance: f64,
    /// Weighted RANSAC also draws its samples with probability proportional to mu (the
    /// paper's "bias sampling"). Neutral on every data set measured (strecha, the
    /// synthetic scene, the sacre_coeur leave-one-out: the same figures within the seeds'
    /// spread), and on as the paper has it.
    pub weighted_sampling: bool,
    /// The precision of the query's networks: `float32`, or `int8` for the INT8 variants
    /// the models directory has (`scripts/quantize_models.py`; float where it has none).
    pub network_precision: Precision,
    /// R2D2's pyramid for queries: the smallest level (1 for one scale) and the factor
    /// between levels; unset, the map's.
    pub query_min_pyramid_scale: Option<f32>,
    pub query_pyramid_step: Option<f32>,
    /// The longest side of the copy of the query the segmentation network labels; unset,
    /// the map's.
    pub query_segmentation_max_image_size: Option<u32>,
    /// After the final pose, move each inlier's query keypoint (R2D2 and DISK) within one
    /// network pixel to where the query's descriptor map agrees best with the map
    /// keypoint it was matched to, and refine the pose on the moved keypoints
    /// ([`super::pose::featuremetric_pose`]).
    pub featuremetric_refinement: bool,
    /// After the final pose (when `featuremetric_refinement`, whose moves include it, is
    /// off), refine the pose against each inlier's map keypoint ray at its point's depth
    /// instead of the triangulated point: the query keypoint moves by minus the map
    /// keypoint's reprojection residual carried into the query
    /// ([`super::pose::keypoint_ray_pose`]). Unset: for the matches of R2D2 and DISK
    /// and ALIKED when the map's keypoints are sub-pixel (the `standard` and `accurate` profiles). A residual of
    /// integer keypoints is mostly their pixel grid, which does not repeat between
    /// views, and XFeat's keypoints stay on its 8-pixel cells even refined: with them it
    /// made Herz-Jesus-P25 and the synthetic street worse (docs/accuracy.md, "Keypoint
    /// rays"). `true` moves every extractor's keypoints, `false` none.
    pub keypoint_ray_refinement: Option<bool>,
}

impl Default for LocalizerConfig {
    fn default() -> Self {
        LocalizerConfig {
            extractors: crate::features::DEFAULT_EXTRACTORS.iter().map(|n| n.to_string()).collect(),
            top_k: 10,
            retrieval_shortlist: 400,
            use_exif_gps: true,
            gps_prior_radius: 30.0,
            scw_alpha1: 1.0,
            scw_alpha2: 1.0,
            scw_keep: 5,
            scw_min_ratio: 0.2,
            homography_threshold_px: 12.0,
            pnp_threshold_px: 5.33,
            cluster_distance_fraction: 0.1,
            cluster_angle_deg: 15.0,
            cluster_min_inliers: 12,
            semantic_rules: RuleSource::Calibrated,
            scc_min_likelihood_ratio: 0.1,
            scc_dynamic_max_relative_rate: 0.25,
            depth_rules: RuleSource::Calibrated,
            dcv_threshold: 3.0,
            dcv_true_match_quantile: 0.99,
            dcv_min_rank_correlation: 0.3,
            min_inliers: 12,
            ransac_max_iterations: 10_000,
            seed: 0,
            estimate_unknown_focal: true,
            estimate_unknown_distortion: true,
            focal_tolerance: 0.0,
            weighted_sampling: true,
            network_precision: Precision::Float32,
            query_min_pyramid_scale: None,
            query_pyramid_step: None,
            query_segmentation_max_image_size: None,
            featuremetric_refinement: false,
            keypoint_ray_refinement: None,
        }
    }
}

impl LocalizerConfig {
    /// The options of the PnP RANSACs for a query whose features were found at 1 /
    /// `feature_scale` of its resolution (the threshold is given at the features').
    pub fn pnp_ransac(&self, feature_scale: f64) -> RansacOptions {
        RansacOptions {
            max_error_px: self.pnp_threshold_px * feature_scale,
            seed: self.seed,
            max_iterations: self.ransac_max_iterations,
            weighted_sampling: self.weighted_sampling,
            ..Default::default()
        }
    }

    /// A configuration file (TOML, the field names of [`LocalizerConfig`]; fields left out
    /// keep their defaults).
    pub fn from_toml(text: &str) -> Result<Self> {
        toml::from_str(text).map_err(|e| Error::Invalid(e.to_string()))
    }

    /// Applies a configuration file (TOML, the field names of [`LocalizerConfig`]) on top
    /// of these settings: the fields it names change, the others stay.
    pub fn apply_toml(&mut self, text: &str) -> Result<()> {
        let given: toml::Table = toml::from_str(text).map_err(|e| Error::Invalid(e.to_string()))?;
        self.merge(given)
    }

    /// Applies `NAME=VALUE` overrides (`--set`), the values in TOML syntax (a bare word is
    /// taken as a string).
    pub fn set(&mut self, overrides: &[String]) -> Result<()> {
        let bad = |why: String| Error::Invalid(format!("bad --set: {why} (names are those of LocalizerConfig)"));
        let mut given = toml::Table::new();
        for o in overrides {
            let (key, value) = o.split_once('=').ok_or_else(|| bad(format!("--set takes NAME=VALUE, not '{o}'")))?;
            let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
                .ok()
                .and_then(|mut t| t.remove("v"))
                .unwrap_or_else(|| toml::Value::String(value.to_string()));
            given.insert(key.trim().to_string(), value);
        }
        self.merge(given).map_err(|e| bad(e.to_string()))
    }

    fn merge(&mut self, given: toml::Table) -> Result<()> {
        if given.is_empty() {
            return Ok(());
        }
        let mut table = toml::Table::try_from(&*self).map_err(|e| Error::Invalid(e.to_string()))?;
        table.extend(given);
        *self = table.try_into().map_err(|e: toml::de::Error| Error::Invalid(e.to_string()))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_change_one_field_and_refuse_unknown_names() {
        let mut c = LocalizerConfig::from_toml("top_k = 7").unwrap();
        assert_eq!((c.top_k, c.dcv_threshold), (7, LocalizerConfig::default().dcv_threshold));
        c.set(&["dcv_threshold=2.5".into(), "weighted_sampling = true".into()]).unwrap();
        assert_eq!((c.top_k, c.dcv_threshold, c.weighted_sampling), (7, 2.5, true));
        assert!(c.set(&["no_such_threshold=1".into()]).is_err());
        assert!(c.set(&["top_k".into()]).unwrap_err().to_string().contains("NAME=VALUE"));
        assert!(LocalizerConfig::from_toml("top_k = \"ten\"").is_err());
        c.set(&["semantic_rules=plain".into()]).unwrap();
        assert_eq!((c.semantic_rules, c.depth_rules), (RuleSource::Plain, RuleSource::Calibrated));
        assert!(c.set(&["depth_rules=sometimes".into()]).is_err());
    }

    #[test]
    fn a_config_file_changes_only_the_fields_it_names() {
        let mut c = LocalizerConfig { network_precision: Precision::Int8, query_min_pyramid_scale: Some(1.0), ..Default::default() };
        c.apply_toml("top_k = 3").unwrap();
        assert_eq!((c.top_k, c.network_precision, c.query_min_pyramid_scale), (3, Precision::Int8, Some(1.0)));
        c.set(&["network_precision=float32".into(), "query_min_pyramid_scale=0.5".into()]).unwrap();
        assert_eq!((c.network_precision, c.query_min_pyramid_scale), (Precision::Float32, Some(0.5)));
        assert!(c.apply_toml("no_such_field = 1").is_err());
    }
}
