//! The two trade-offs between speed and accuracy the tools name (`--profile`), chosen by
//! measurement (README, "Speed"): `accurate` is the pipeline as it has always run,
//! `fast` runs the networks' INT8 variants and a shorter R2D2 pyramid.
//! Queries of either profile run against maps of either: the variants describe images
//! in their float models' descriptor spaces.

use serde::{Deserialize, Serialize};

use crate::features::{available_extractors, ExtractionConfig, CLASSIC};
use crate::model_runtime::ModelCatalog;
use crate::{Error, Result};
use crate::localization::LocalizerConfig;
use crate::model_runtime::Precision;

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum Profile {
    /// Float networks, R2D2's full pyramid at map and query time.
    #[default]
    Accurate,
    /// INT8 variants where the models directory has them, fewer pyramid levels.
    Fast,
}

/// R2D2's pyramid in the fast profile: levels a factor 2^(1/2) apart, down to 0.35, at
/// map time ...
pub const FAST_MAP_PYRAMID_STEP: f32 = std::f32::consts::SQRT_2;
pub const FAST_MAP_MIN_PYRAMID_SCALE: f32 = 0.35;
/// ... and for queries R2D2's own step down to 0.7 (levels 1, 0.84, 0.71): on strecha
/// at 1024 px (INT8 r2d2, 3 seeds) fountain-P11 0.0030 m and Herz-Jesus-P25 0.0032 m
/// median, as the float pipeline's 0.0030 and 0.0035; one scale (1.0) gave 0.0026 and
/// 0.0041, the whole pyramid 0.0033 and 0.0037. R2D2 then takes 3.9 s of a query
/// instead of 8.4 s (one scale: 1.7 s).
pub const FAST_QUERY_MIN_PYRAMID_SCALE: f32 = 0.7;

/// The local feature extractors each profile describes images with (`--features`
/// overrides): named, so that adding a model to a models directory changes no map.
pub const ACCURATE_EXTRACTORS: [&str; 2] = ["r2d2", "disk"];
pub const FAST_EXTRACTORS: [&str; 1] = ["xfeat"];

impl Profile {
    pub fn as_str(self) -> &'static str {
        match self {
            Profile::Accurate => "accurate",
            Profile::Fast => "fast",
        }
    }

    /// The extractors of this profile, in the order maps store them.
    pub fn extractors(self) -> Vec<String> {
        let names: &[&str] = match self {
            Profile::Accurate => &ACCURATE_EXTRACTORS,
            Profile::Fast => &FAST_EXTRACTORS,
        };
        names.iter().map(|n| n.to_string()).collect()
    }

    /// The extractors `mapper build` describes images with: `features` when given, else
    /// the profile's, which the catalog must have (an error names what is missing and
    /// what it has); without a catalog, the model-free `classic`.
    pub fn extractor_names(self, features: &[String], catalog: Option<&ModelCatalog>) -> Result<Vec<String>> {
        if !features.is_empty() {
            return Ok(features.to_vec());
        }
        let Some(catalog) = catalog else { return Ok(vec![CLASSIC.to_string()]) };
        let wanted = self.extractors();
        let available = available_extractors(Some(catalog));
        let missing: Vec<&str> = wanted.iter().filter(|n| !available.contains(n)).map(String::as_str).collect();
        if !missing.is_empty() {
            return Err(Error::Manifest {
                path: catalog.manifest_path.clone(),
                reason: format!(
                    "the {} profile describes images with {}, but this catalog has no {} model: name the extractors with --features (available: {}), or use a models directory that has them",
                    self.as_str(),
                    wanted.join(" and "),
                    missing.join(" or "),
                    available.join(", ")
                ),
            });
        }
        Ok(wanted)
    }

    pub fn precision(self) -> Precision {
        match self {
            Profile::Accurate => Precision::Float32,
            Profile::Fast => Precision::Int8,
        }
    }

    /// How `mapper build` describes the map's images under this profile.
    pub fn extraction(self, base: ExtractionConfig) -> ExtractionConfig {
        match self {
            Profile::Accurate => base,
            Profile::Fast => ExtractionConfig {
                precision: Precision::Int8,
                pyramid_step: FAST_MAP_PYRAMID_STEP,
                min_pyramid_scale: FAST_MAP_MIN_PYRAMID_SCALE,
                ..base
            },
        }
    }

    /// The query pipeline's settings under this profile (before `--config` and `--set`).
    pub fn localizer_config(self) -> LocalizerConfig {
        let base = LocalizerConfig::default();
        match self {
            Profile::Accurate => base,
            Profile::Fast => LocalizerConfig {
                extractors: self.extractors(),
                network_precision: Precision::Int8,
                query_min_pyramid_scale: Some(FAST_QUERY_MIN_PYRAMID_SCALE),
                ..base
            },
        }
    }
}
