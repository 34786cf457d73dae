//! The trade-offs between speed and accuracy the tools name (`--profile`), chosen by
//! measurement (docs/accuracy.md, "The standard profile"; docs/speed.md, "Profiles and speed"):
//! - `standard` (the default) describes images with ALIKED n16 at 1024 px (smaller ones
//!   enlarged), whose keypoints are sub-pixel as found, and the segmentation network on a
//!   copy of 512 px: as precise as `accurate` on strecha's fountain-P11 and the synthetic
//!   street in a fraction of its time;
//! - `accurate` describes images with R2D2 and DISK in float, R2D2 on its whole pyramid
//!   (the default before issue 39): still the better for maps of photos of unknown
//!   cameras (sacre_coeur's leave-one-out 10/10 against 7/10) and on Herz-Jesus-P25;
//! - `fast` with XFeat, a network made for CPUs, at up to 1280 px, and the segmentation
//!   network on a copy of 512 px;
//! - `int8` with R2D2 and DISK as `accurate`, in their INT8 variants where the models
//!   directory has them (`scripts/quantize_models.py`) and on a shorter R2D2 pyramid
//!   (the `fast` profile before XFeat: it pays on CPUs with INT8 instructions only).
//!
//! A map built with several profiles' extractors (`--features xfeat,r2d2,disk`) serves the
//! queries of each: a query runs its profile's extractors that the map holds. INT8
//! variants describe images in their float models' descriptor spaces, so `int8` queries
//! run against `accurate` maps and the other way round.

use serde::{Deserialize, Serialize};

use crate::features::{available_extractors, ExtractionConfig, CLASSIC};
use crate::localization::LocalizerConfig;
use crate::model_runtime::{ModelCatalog, Precision};
use crate::{Error, Result};

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum Profile {
    /// ALIKED (n16, sub-pixel keypoints by construction), the segmentation network on a smaller copy of the image.
    #[default]
    Standard,
    /// R2D2 and DISK in float, R2D2's whole pyramid at map and query time.
    Accurate,
    /// XFeat, the segmentation network on a smaller copy of the image.
    Fast,
    /// R2D2 and DISK in INT8 where the models directory has the variants, fewer pyramid levels.
    Int8,
}

/// R2D2's pyramid in the int8 profile: levels a factor 2^(1/2) apart, down to 0.35, at
/// map time ...
pub const INT8_MAP_PYRAMID_STEP: f32 = std::f32::consts::SQRT_2;
pub const INT8_MAP_MIN_PYRAMID_SCALE: f32 = 0.35;
/// ... and for queries R2D2's own step down to 0.7 (levels 1, 0.84, 0.71): on strecha
/// at 1024 px (INT8 r2d2, 3 seeds) fountain-P11 0.0030 m and Herz-Jesus-P25 0.0032 m
/// median, as the float pipeline's 0.0030 and 0.0035; one scale (1.0) gave 0.0026 and
/// 0.0041, the whole pyramid 0.0033 and 0.0037. R2D2 then takes 3.9 s of a query
/// instead of 8.4 s (one scale: 1.7 s) on an AVX-512 VNNI CPU.
pub const INT8_QUERY_MIN_PYRAMID_SCALE: f32 = 0.7;

/// The fast profile's longest image side for XFeat: on strecha (both scenes, the
/// protocol's queries and the second split's, 23 queries, 3 seeds) its median position
/// error was 0.0039 / 0.0068 m (fountain-P11 / Herz-Jesus-P25) at 1024, 0.0024 / 0.0060
/// at 1280 and 0.0028 / 0.0068 at 1536, against 0.0025 / 0.0049 for `accurate`; the
/// synthetic street (640 px) and sacre_coeur (about 1,070 px) are smaller than either.
pub const FAST_MAX_IMAGE_SIZE: u32 = 1280;
/// The longest side of the copy the segmentation network labels in the fast profile:
/// SCC and DCV decided the same at 512, 768 and 1280 on strecha (SCC removed under 1 %
/// of the 2D-3D matches at each; DCV removed 87-100 and 210-216), in a quarter of the
/// time at 1280.
pub const FAST_SEGMENTATION_MAX_IMAGE_SIZE: u32 = 512;

/// The local feature extractors each profile describes images with (`--features`
/// overrides): named, so that adding a model to a models directory changes no map.
pub const ACCURATE_EXTRACTORS: [&str; 2] = ["r2d2", "disk"];
pub const FAST_EXTRACTORS: [&str; 1] = ["xfeat"];
pub const STANDARD_EXTRACTORS: [&str; 1] = crate::features::DEFAULT_EXTRACTORS;
/// The standard profile's longest image side for ALIKED.
pub const STANDARD_MAX_IMAGE_SIZE: u32 = 1024;

/// Every profile, for help texts and benchmarks.
pub const PROFILES: [Profile; 4] = [Profile::Standard, Profile::Accurate, Profile::Fast, Profile::Int8];

impl Profile {
    pub fn as_str(self) -> &'static str {
        match self {
            Profile::Standard => "standard",
            Profile::Accurate => "accurate",
            Profile::Fast => "fast",
            Profile::Int8 => "int8",
        }
    }

    /// The extractors of this profile, in the order maps store them.
    pub fn extractors(self) -> Vec<String> {
        let names: &[&str] = match self {
            Profile::Standard => &STANDARD_EXTRACTORS,
            Profile::Accurate | Profile::Int8 => &ACCURATE_EXTRACTORS,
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

    /// How `mapper build` describes the map's images under this profile (before its flags).
    pub fn extraction(self) -> ExtractionConfig {
        let base = ExtractionConfig::default();
        match self {
            // ALIKED's keypoints are sub-pixel as it finds them: the map records so, and
            // keypoint rays follow ([`LocalizerConfig::keypoint_ray_refinement`]).
            Profile::Standard => ExtractionConfig {
                max_image_size: STANDARD_MAX_IMAGE_SIZE,
                segmentation_max_image_size: Some(FAST_SEGMENTATION_MAX_IMAGE_SIZE),
                subpixel: true,
                ..base
            },
            // Sub-pixel keypoints (issue 25, docs/accuracy.md "Sub-pixel keypoints"): with
            // r2d2 + disk closer to the truth on the sacre_coeur leave-one-out, the
            // synthetic street and strecha fountain-P11, Herz-Jesus-P25's median 1.1 mm
            // further at the same root mean square. XFeat's heatmap gains 0.03 px from
            // them and its sacre_coeur maps lost a fold, so `fast` keeps integer
            // keypoints; `int8` too (not measured with them).
            Profile::Accurate => ExtractionConfig { subpixel: true, ..base },
            Profile::Fast => ExtractionConfig { max_image_size: FAST_MAX_IMAGE_SIZE, segmentation_max_image_size: Some(FAST_SEGMENTATION_MAX_IMAGE_SIZE), ..base },
            Profile::Int8 => ExtractionConfig {
                precision: Precision::Int8,
                pyramid_step: INT8_MAP_PYRAMID_STEP,
                min_pyramid_scale: INT8_MAP_MIN_PYRAMID_SCALE,
                ..base
            },
        }
    }

    /// The query pipeline's settings under this profile (before `--config` and `--set`).
    pub fn localizer_config(self) -> LocalizerConfig {
        let base = LocalizerConfig { extractors: self.extractors(), ..LocalizerConfig::default() };
        match self {
            Profile::Accurate => base,
            Profile::Standard | Profile::Fast => LocalizerConfig { query_segmentation_max_image_size: Some(FAST_SEGMENTATION_MAX_IMAGE_SIZE), ..base },
            Profile::Int8 => LocalizerConfig {
                network_precision: Precision::Int8,
                query_min_pyramid_scale: Some(INT8_QUERY_MIN_PYRAMID_SCALE),
                ..base
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn catalog_of(names: &[&str]) -> (tempfile::TempDir, ModelCatalog) {
        let dir = tempfile::tempdir().unwrap();
        let entries: String = names.iter().map(|n| format!("[[model]]\nname = \"{n}\"\nfile = \"{n}.onnx\"\nsha256 = \"00\"\ntask = \"local_features\"\n\n")).collect();
        std::fs::write(dir.path().join("models.toml"), entries).unwrap();
        let catalog = ModelCatalog::load(dir.path()).unwrap();
        (dir, catalog)
    }

    #[test]
    fn a_map_is_described_by_its_profile_s_extractors_not_by_what_the_catalog_holds() {
        let (_dir, catalog) = catalog_of(&["r2d2", "disk", "xfeat", "aliked-n16", "superpoint"]);
        assert_eq!(Profile::Standard.extractor_names(&[], Some(&catalog)).unwrap(), ["aliked-n16"]);
        assert_eq!(Profile::Accurate.extractor_names(&[], Some(&catalog)).unwrap(), ["r2d2", "disk"]);
        assert_eq!(Profile::Int8.extractor_names(&[], Some(&catalog)).unwrap(), ["r2d2", "disk"]);
        assert_eq!(Profile::Fast.extractor_names(&[], Some(&catalog)).unwrap(), ["xfeat"]);
        assert_eq!(Profile::Fast.extractor_names(&["superpoint".into()], Some(&catalog)).unwrap(), ["superpoint"], "--features wins");
        assert_eq!(Profile::Accurate.extractor_names(&[], None).unwrap(), [CLASSIC], "no models directory: the model-free extractor");
        let (_dir, without_xfeat) = catalog_of(&["r2d2", "disk"]);
        let err = Profile::Fast.extractor_names(&[], Some(&without_xfeat)).unwrap_err().to_string();
        assert!(err.contains("fast profile") && err.contains("no xfeat model") && err.contains("--features") && err.contains("r2d2, r2d2-enhanced, disk, classic"), "{err}");
    }

    #[test]
    fn each_profile_s_query_settings_name_its_extractors() {
        for profile in PROFILES {
            let config = profile.localizer_config();
            assert_eq!(config.extractors, profile.extractors());
            assert_eq!(config.network_precision, profile.extraction().precision);
        }
        assert_eq!(Profile::Fast.localizer_config().query_segmentation_max_image_size, Profile::Fast.extraction().segmentation_max_image_size);
        assert_eq!(Profile::Accurate.extraction().max_image_size, ExtractionConfig::default().max_image_size, "accurate is the pipeline as before");
        let subpixel: Vec<bool> = PROFILES.iter().map(|p| p.extraction().subpixel).collect();
        assert_eq!(subpixel, [true, true, false, false], "sub-pixel keypoints where they were measured to help (ALIKED's are as found)");
        assert_eq!(Profile::default(), Profile::Standard);
        assert_eq!(LocalizerConfig::default().extractors, Profile::default().extractors(), "a query's settings default to the default profile's extractors");
    }
}
