//! Global descriptors of the database images, the image pairs they choose, and the
//! matches of those pairs.

use std::fmt;
use std::str::FromStr;

use super::{DescribedImage, MappingModels};
use crate::bundle::Codebook;
use crate::features::FeatureSet;
use crate::matching::{match_pairs, Match, MatchOptions};
use crate::retrieval::{exhaustive_pairs, retrieval_pairs, VladCodebook, VLAD_KIND};
use crate::{Error, Result};

/// Above this many images, `auto` pairs by retrieval instead of exhaustively.
pub const EXHAUSTIVE_PAIRS_MAX_IMAGES: usize = 40;
/// Neighbours per image of `auto` pairs by retrieval.
pub const DEFAULT_RETRIEVAL_PAIRS: usize = 20;
/// k-means iterations and samples of the VLAD codebook.
const VLAD_ITERATIONS: usize = 15;
const VLAD_MAX_SAMPLES: usize = 100_000;

/// What the map's global descriptors are: a model's (`onnx:NAME`) or VLAD, with its codebook.
pub struct GlobalDescriptors {
    pub kind: String,
    pub codebook: Option<Codebook>,
}

/// The global descriptor of every image: the configured model's (computed with the
/// features), else VLAD over the first extractor's descriptors with a codebook learned
/// from all the images, or with `keep_codebook` (an update keeps its map's, so that the
/// descriptors of images it does not touch stay valid).
pub fn global_descriptors(images: &mut [DescribedImage], models: &MappingModels, vlad_words: usize, keep_codebook: Option<&Codebook>) -> Result<GlobalDescriptors> {
    if let Some(g) = &models.global {
        return Ok(GlobalDescriptors { kind: format!("onnx:{}", g.network().name()), codebook: None });
    }
    let extractor = models.extractors.first().ok_or_else(|| Error::Invalid("no local feature extractor to describe images by".into()))?;
    let dim = extractor.descriptor_dim();
    let codebook = match keep_codebook {
        Some(c) if c.dim == dim && c.extractor == extractor.name() => VladCodebook { dim, centroids: c.centroids.clone() },
        Some(c) => return Err(Error::Invalid(format!("the map's VLAD codebook is over {} ({}-d) but the first extractor is {} ({dim}-d)", c.extractor, c.dim, extractor.name()))),
        None => {
            let all: Vec<f32> = images.iter().flat_map(|im| im.features[0].descriptors.iter().copied()).collect();
            let words = vlad_words.min(all.len() / dim.max(1)).max(1);
            VladCodebook::train(&all, dim, words, VLAD_ITERATIONS, VLAD_MAX_SAMPLES, 0)?
        }
    };
    for im in images.iter_mut() {
        im.global = codebook.describe(&im.features[0].descriptors);
    }
    Ok(GlobalDescriptors {
        kind: VLAD_KIND.to_string(),
        codebook: Some(Codebook { kind: VLAD_KIND.into(), extractor: extractor.name().to_string(), dim, centroids: codebook.centroids }),
    })
}

/// Which image pairs are matched.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PairSelection {
    /// Exhaustive up to [`EXHAUSTIVE_PAIRS_MAX_IMAGES`] images, else retrieval with
    /// [`DEFAULT_RETRIEVAL_PAIRS`] neighbours.
    Auto,
    Exhaustive,
    /// Each image with its K most similar by global descriptor.
    Retrieval(usize),
}

impl FromStr for PairSelection {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "auto" => Ok(PairSelection::Auto),
            "exhaustive" => Ok(PairSelection::Exhaustive),
            other => match other.strip_prefix("retrieval:").and_then(|k| k.parse::<usize>().ok()) {
                Some(k) if k > 0 => Ok(PairSelection::Retrieval(k)),
                _ => Err(format!("expected exhaustive, auto or retrieval:K (K > 0), not '{other}'")),
            },
        }
    }
}

impl fmt::Display for PairSelection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PairSelection::Auto => write!(f, "auto"),
            PairSelection::Exhaustive => write!(f, "exhaustive"),
            PairSelection::Retrieval(k) => write!(f, "retrieval:{k}"),
        }
    }
}

/// The image pairs to match, as (i, j) with i < j.
pub fn select_pairs(selection: PairSelection, images: &[DescribedImage]) -> Vec<(usize, usize)> {
    let by_retrieval = |k: usize| retrieval_pairs(&images.iter().map(|im| im.global.clone()).collect::<Vec<_>>(), k);
    match selection {
        PairSelection::Exhaustive => exhaustive_pairs(images.len()),
        PairSelection::Auto if images.len() <= EXHAUSTIVE_PAIRS_MAX_IMAGES => exhaustive_pairs(images.len()),
        PairSelection::Auto => by_retrieval(DEFAULT_RETRIEVAL_PAIRS),
        PairSelection::Retrieval(k) => by_retrieval(k),
    }
}

/// Mutual nearest-neighbour matches of each pair, per extractor (each matched as its
/// extractor says, [`crate::features::LocalFeatureExtractor::match_options`]).
pub fn match_images(images: &[DescribedImage], pairs: &[(usize, usize)], models: &MappingModels) -> Vec<Vec<Vec<Match>>> {
    // Borrowed, not copied: the descriptor sets of a map are tens of megabytes.
    let features: Vec<&[FeatureSet]> = images.iter().map(|im| im.features.as_slice()).collect();
    let options: Vec<MatchOptions> = models.extractors.iter().map(|e| e.match_options()).collect();
    match_pairs(&features, pairs, &options)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pair_selection_parses_what_it_prints() {
        for s in ["auto", "exhaustive", "retrieval:7"] {
            assert_eq!(s.parse::<PairSelection>().unwrap().to_string(), s);
        }
        for bad in ["retrieval:0", "retrieval:", "all", ""] {
            assert!(bad.parse::<PairSelection>().is_err(), "{bad}");
        }
    }
}
