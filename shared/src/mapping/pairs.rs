//! Global descriptors of the database images, the image pairs they choose, and the
//! matches of those pairs.

use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;

use super::{DescribedImage, MappingModels};
use crate::bundle::Codebook;
use crate::features::FeatureSet;
use crate::matching::{match_pairs, Match, MatchOptions};
use crate::network_cache::{matches_fingerprint, NetworkOutputCache};
use crate::geometry::Pose;
use crate::plan::camera_viewing_direction;
use crate::retrieval::{exhaustive_pairs, pose_pairs, retrieval_pairs, VladCodebook, VLAD_KIND};
use crate::{Error, Result};

/// Above this many images, `auto` pairs by retrieval instead of exhaustively.
pub const EXHAUSTIVE_PAIRS_MAX_IMAGES: usize = 40;
/// Neighbours per image of `auto` pairs by retrieval, or by pose at known poses.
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
    /// Exhaustive up to [`EXHAUSTIVE_PAIRS_MAX_IMAGES`] images, else
    /// [`DEFAULT_RETRIEVAL_PAIRS`] neighbours: by pose when every image's pose is known,
    /// else by retrieval.
    Auto,
    Exhaustive,
    /// Each image with its K most similar by global descriptor.
    Retrieval(usize),
    /// Each image with its K nearest cameras looking the same way (known poses only).
    Poses(usize),
}

impl FromStr for PairSelection {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "auto" => Ok(PairSelection::Auto),
            "exhaustive" => Ok(PairSelection::Exhaustive),
            other => {
                let count = |prefix: &str| other.strip_prefix(prefix).and_then(|k| k.parse::<usize>().ok()).filter(|k| *k > 0);
                match (count("retrieval:"), count("poses:")) {
                    (Some(k), _) => Ok(PairSelection::Retrieval(k)),
                    (_, Some(k)) => Ok(PairSelection::Poses(k)),
                    _ => Err(format!("expected exhaustive, auto, retrieval:K or poses:K (K > 0), not '{other}'")),
                }
            }
        }
    }
}

impl fmt::Display for PairSelection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PairSelection::Auto => write!(f, "auto"),
            PairSelection::Exhaustive => write!(f, "exhaustive"),
            PairSelection::Retrieval(k) => write!(f, "retrieval:{k}"),
            PairSelection::Poses(k) => write!(f, "poses:{k}"),
        }
    }
}

/// The image pairs to match, as (i, j) with i < j. `poses`: the images' known poses, by
/// name, when the map is built at them.
pub fn select_pairs(selection: PairSelection, images: &[DescribedImage], poses: Option<&BTreeMap<String, Pose>>) -> Result<Vec<(usize, usize)>> {
    let by_retrieval = |k: usize| retrieval_pairs(&images.iter().map(|im| im.global.clone()).collect::<Vec<_>>(), k);
    let known: Option<Vec<&Pose>> = poses.and_then(|p| images.iter().map(|im| p.get(&im.name)).collect());
    let by_poses = |k: usize, known: &[&Pose]| {
        let centres: Vec<[f64; 3]> = known.iter().map(|p| p.center().into()).collect();
        let directions: Vec<[f64; 3]> = known.iter().map(|p| camera_viewing_direction(p).into()).collect();
        pose_pairs(&centres, &directions, k)
    };
    Ok(match (selection, &known) {
        (PairSelection::Exhaustive, _) => exhaustive_pairs(images.len()),
        (PairSelection::Auto, _) if images.len() <= EXHAUSTIVE_PAIRS_MAX_IMAGES => exhaustive_pairs(images.len()),
        (PairSelection::Auto, Some(known)) => by_poses(DEFAULT_RETRIEVAL_PAIRS, known),
        (PairSelection::Auto, None) => by_retrieval(DEFAULT_RETRIEVAL_PAIRS),
        (PairSelection::Retrieval(k), _) => by_retrieval(k),
        (PairSelection::Poses(k), Some(known)) => by_poses(k, known),
        (PairSelection::Poses(_), None) => {
            let missing: Vec<&str> = images.iter().filter(|im| !poses.is_some_and(|p| p.contains_key(&im.name))).map(|im| im.name.as_str()).take(5).collect();
            return Err(Error::Invalid(format!("pairs by poses need every image's pose (--poses or --from-colmap); none for {}", missing.join(", "))));
        }
    })
}

/// One of `count` shares of a list of work (the `match` tasks of a distributed build):
/// `index/count`, `index` from 0.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Share {
    pub index: usize,
    pub count: usize,
}

impl Share {
    pub const WHOLE: Share = Share { index: 0, count: 1 };

    /// The items of this share: every `count`-th from `index`, so that shares of pairs
    /// ordered by image get work of the same size.
    pub fn of<T: Clone>(&self, items: &[T]) -> Vec<T> {
        items.iter().skip(self.index).step_by(self.count.max(1)).cloned().collect()
    }
}

impl FromStr for Share {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let parsed = s.split_once('/').and_then(|(i, n)| Some((i.trim().parse::<usize>().ok()?, n.trim().parse::<usize>().ok()?)));
        match parsed {
            Some((index, count)) if count > 0 && index < count => Ok(Share { index, count }),
            _ => Err(format!("expected K/N with 0 <= K < N (the K-th of N shares, from 0), not '{s}'")),
        }
    }
}

impl fmt::Display for Share {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// The matches of image pairs: per pair, one list per extractor.
pub struct PairMatches {
    pub matches: Vec<Vec<Vec<Match>>>,
    /// How many pairs' matches came from the cache.
    pub from_cache: usize,
}

/// Mutual nearest-neighbour matches of each pair, per extractor (each matched as its
/// extractor says, [`MatchOptions::for_extractor`]): from the
/// cache when it holds a pair's matches of every extractor, else matched and stored there.
pub fn match_images(images: &[DescribedImage], pairs: &[(usize, usize)], models: &MappingModels, cache: Option<&NetworkOutputCache>) -> Result<PairMatches> {
    let options: Vec<MatchOptions> = models.extractors.iter().map(|e| MatchOptions::for_extractor(e.as_ref())).collect();
    let fingerprints: Vec<String> = models.extractors.iter().zip(&options).map(|(e, o)| matches_fingerprint(&e.fingerprint(), o)).collect();
    // Looked up first (the cache's connection belongs to one thread), then the missing
    // pairs matched in parallel, then stored in one transaction.
    let lookup = |&(i, j): &(usize, usize)| -> Result<Option<Vec<Vec<Match>>>> {
        let Some(cache) = cache else { return Ok(None) };
        let (a, b) = (&images[i], &images[j]);
        let mut lists = Vec::with_capacity(fingerprints.len());
        for (e, fingerprint) in fingerprints.iter().enumerate() {
            match cache.get_matches(&a.sha256, &b.sha256, fingerprint, a.features[e].len(), b.features[e].len())? {
                Some(m) => lists.push(m),
                None => return Ok(None),
            }
        }
        Ok(Some(lists))
    };
    let mut found: Vec<Option<Vec<Vec<Match>>>> = pairs.iter().map(lookup).collect::<Result<_>>()?;
    let from_cache = found.iter().filter(|f| f.is_some()).count();
    let missing: Vec<usize> = (0..pairs.len()).filter(|&p| found[p].is_none()).collect();
    if let Some(cache) = cache.filter(|c| c.is_read_only() && !missing.is_empty()) {
        return Err(Error::Invalid(format!("the network-output cache {} holds no matches of {} of the {} pairs, and it is opened read-only", cache.path().display(), missing.len(), pairs.len())));
    }
    // Borrowed, not copied: the descriptor sets of a map are tens of megabytes.
    let features: Vec<&[FeatureSet]> = images.iter().map(|im| im.features.as_slice()).collect();
    let missing_pairs: Vec<(usize, usize)> = missing.iter().map(|&p| pairs[p]).collect();
    let matched = match_pairs(&features, &missing_pairs, &options);
    if let Some(cache) = cache {
        let mut rows = Vec::with_capacity(matched.len() * fingerprints.len());
        for (&(i, j), lists) in missing_pairs.iter().zip(&matched) {
            for (fingerprint, list) in fingerprints.iter().zip(lists) {
                rows.push((images[i].sha256.as_str(), images[j].sha256.as_str(), fingerprint.as_str(), list.as_slice()));
            }
        }
        cache.put_matches(&rows)?;
    }
    for (p, lists) in missing.into_iter().zip(matched) {
        found[p] = Some(lists);
    }
    Ok(PairMatches { matches: found.into_iter().map(Option::unwrap_or_default).collect(), from_cache })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shares_split_the_work_without_overlap() {
        let items: Vec<usize> = (0..10).collect();
        let shares: Vec<Vec<usize>> = (0..3).map(|k| Share { index: k, count: 3 }.of(&items)).collect();
        assert_eq!(shares, vec![vec![0, 3, 6, 9], vec![1, 4, 7], vec![2, 5, 8]]);
        assert_eq!(Share::WHOLE.of(&items), items);
        assert_eq!("1/3".parse::<Share>().unwrap(), Share { index: 1, count: 3 });
        assert_eq!(Share { index: 1, count: 3 }.to_string(), "1/3");
        for bad in ["3/3", "1/0", "1", "a/b", "-1/2"] {
            assert!(bad.parse::<Share>().is_err(), "{bad}");
        }
    }

    #[test]
    fn pair_selection_parses_what_it_prints() {
        for s in ["auto", "exhaustive", "retrieval:7", "poses:3"] {
            assert_eq!(s.parse::<PairSelection>().unwrap().to_string(), s);
        }
        for bad in ["retrieval:0", "retrieval:", "poses:0", "poses:x", "all", ""] {
            assert!(bad.parse::<PairSelection>().is_err(), "{bad}");
        }
    }
}
