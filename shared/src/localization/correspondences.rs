//! 2D-3D correspondences of the kept candidates through the map's tracks, filtered by the
//! semantic consistency check (SCC), and pooled over the candidates that are used.

use std::collections::{BTreeMap, BTreeSet};

use nalgebra::Vector3;

use super::candidates::CandidateMatches;
use super::networks::NetworkOutputs;
use super::rules::{SccVerdict, SemanticRules};
use crate::semantics::{LabelSet, UNLABELED};

/// One 2D-3D correspondence and where it came from.
#[derive(Clone, Copy, Debug)]
pub struct Correspondence {
    pub pixel: (f64, f64),
    pub point: Vector3<f64>,
    pub point_id: u32,
    pub extractor: usize,
    pub query_keypoint: usize,
    /// The database keypoint it was matched to (in the candidate's features of the map's
    /// extractor that the query's `extractor` was matched against).
    pub map_keypoint: usize,
    /// Index of the candidate (into the retrieved candidates) it came through.
    pub candidate: usize,
}

/// The correspondences of each candidate, and what SCC did.
#[derive(Clone, Debug, Default)]
pub struct Correspondences {
    /// Per candidate (all retrieved; empty for those not kept), the matches SCC kept.
    pub per_candidate: Vec<Vec<Correspondence>>,
    /// 2D-3D matches per extractor name, before SCC.
    pub per_extractor: BTreeMap<String, usize>,
    pub before_scc: usize,
    pub scc_dynamic: usize,
    pub scc_label_mismatch: usize,
    /// Kept by calibrated rules where the plain ones would remove: query keypoints on a
    /// dynamic class the map sees on its 3D points, and label pairs the map shows go
    /// together.
    pub scc_dynamic_kept: usize,
    pub scc_compatible_kept: usize,
    /// The 2D-2D matches of the best kept candidate with SCC's verdict (for pictures):
    /// (query keypoint, database keypoint, extractor, verdict).
    pub best_matches: Vec<(usize, usize, usize, SccVerdict)>,
}

/// The 2D-3D matches of the `kept` candidates: each 2D-2D match whose database keypoint
/// belongs to a 3D point, checked by SCC with `rules` (none: SCC is off). The query's
/// extractor x was matched against the map's extractor `map_extractors[x]`.
pub fn correspondences(labels: &LabelSet, map_extractors: &[usize], outputs: &NetworkOutputs, candidates: &[CandidateMatches], kept: &[usize], rules: Option<&SemanticRules>) -> Correspondences {
    let mut out = Correspondences { per_candidate: vec![Vec::new(); candidates.len()], ..Default::default() };
    let best_image = kept.first().map(|&c| candidates[c].image);
    for &c in kept {
        let db = &candidates[c].data;
        for (x, matches) in candidates[c].per_extractor.iter().enumerate() {
            for m in matches {
                let (qk, dk) = (m.query as usize, m.train as usize);
                let pid = db.features[map_extractors[x]].point_ids[dk];
                let point = db.point(pid);
                let (query_label, point_label) = (outputs.labels[x][qk], point.map_or(UNLABELED, |p| p.label));
                let verdict = match rules {
                    Some(rules) if point.is_some() => rules.check(query_label, point_label),
                    _ => SccVerdict::Keep,
                };
                if Some(candidates[c].image) == best_image {
                    out.best_matches.push((qk, dk, x, verdict));
                }
                let Some(point) = point else { continue };
                *out.per_extractor.entry(outputs.features[x].extractor.clone()).or_default() += 1;
                out.before_scc += 1;
                match verdict {
                    SccVerdict::Dynamic => out.scc_dynamic += 1,
                    SccVerdict::LabelMismatch => out.scc_label_mismatch += 1,
                    SccVerdict::Keep | SccVerdict::KeptByMap => {
                        if verdict == SccVerdict::KeptByMap {
                            out.scc_dynamic_kept += labels.is_dynamic(query_label) as usize;
                            out.scc_compatible_kept += (point_label != UNLABELED && point_label != query_label) as usize;
                        }
                        let k = outputs.features[x].keypoints[qk];
                        out.per_candidate[c].push(Correspondence {
                            pixel: (k.x as f64, k.y as f64),
                            point: point.xyz,
                            point_id: pid as u32,
                            extractor: x,
                            query_keypoint: qk,
                            map_keypoint: dk,
                            candidate: c,
                        });
                    }
                }
            }
        }
    }
    out
}

/// The correspondences of the `used` candidates, in their order, each (extractor, query
/// keypoint, 3D point) once.
pub fn pool_correspondences(per_candidate: &[Vec<Correspondence>], used: &[usize]) -> Vec<Correspondence> {
    let mut seen = BTreeSet::new();
    used.iter().flat_map(|&c| &per_candidate[c]).filter(|m| seen.insert((m.extractor, m.query_keypoint, m.point_id))).copied().collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pooling_keeps_the_first_of_each_query_keypoint_and_point() {
        let at = |candidate: usize, query_keypoint: usize, point_id: u32| Correspondence { pixel: (0.0, 0.0), point: Vector3::zeros(), point_id, extractor: 0, query_keypoint, map_keypoint: 0, candidate };
        let per_candidate = vec![vec![at(0, 1, 7), at(0, 2, 8)], vec![], vec![at(2, 1, 7), at(2, 1, 9)]];
        let pooled = pool_correspondences(&per_candidate, &[2, 0]);
        let keys: Vec<(usize, usize, u32)> = pooled.iter().map(|m| (m.candidate, m.query_keypoint, m.point_id)).collect();
        assert_eq!(keys, vec![(2, 1, 7), (2, 1, 9), (0, 2, 8)]);
    }
}
