//! Image retrieval: one global descriptor per image, and cosine top-K against the map's
//! database images (paper module ii). The paper uses DELF; any network that maps an
//! image to one D-vector plugs in through the manifest (`task = "global_descriptor"`).


pub mod index;

use crate::image::ImageSizes;
use crate::model_runtime::{ModelCatalog, Precision, Task, TaskNetwork};
use crate::{Error, Result};

pub struct GlobalDescriptorModel {
    network: TaskNetwork,
    dim: usize,
}

impl GlobalDescriptorModel {
    /// The global descriptor model named `name`, else the manifest's first one.
    pub fn from_catalog(catalog: &ModelCatalog, name: Option<&str>, max_image_size: u32, precision: Precision) -> Result<Option<Self>> {
        TaskNetwork::from_catalog(catalog, Task::GlobalDescriptor, name, max_image_size, precision, 1)?.map(Self::new).transpose()
    }

    fn new(network: TaskNetwork) -> Result<Self> {
        let s = &network.model.outputs[0].shape;
        if s.len() != 2 || s[1] <= 0 {
            return Err(network.model.contract(format!("global descriptor output has shape {s:?}; expected [1, D] with D fixed")));
        }
        Ok(GlobalDescriptorModel { dim: s[1] as usize, network })
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn network(&self) -> &TaskNetwork {
        &self.network
    }

    /// What the output depends on besides the image: the model and the input size.
    pub fn fingerprint(&self) -> String {
        self.network.fingerprint("global")
    }

    /// The L2-normalised global descriptor of an image.
    pub fn describe(&self, image: &ImageSizes) -> Result<Vec<f32>> {
        let (_, input) = self.network.prepare(image);
        let model = &self.network.model;
        let mut v: Vec<f32> = model.run(&input, |out| Ok(out.single()?.iter().copied().collect()))?;
        if v.len() != self.dim || v.iter().any(|x| !x.is_finite()) {
            return Err(model.contract(format!("descriptor has {} values (expected {}) or non-finite values", v.len(), self.dim)));
        }
        crate::features::l2_normalize_rows(&mut v, self.dim);
        Ok(v)
    }
}

/// Kind names stored in bundles.
pub const VLAD_KIND: &str = "vlad";

/// A VLAD codebook: k-means centroids of local descriptors (unit rows of `dim`).
#[derive(Clone, Debug, PartialEq)]
pub struct VladCodebook {
    pub dim: usize,
    pub centroids: Vec<f32>,
}

impl VladCodebook {
    pub fn clusters(&self) -> usize {
        self.centroids.len() / self.dim.max(1)
    }

    /// Descriptor length: clusters x dim.
    pub fn vlad_dim(&self) -> usize {
        self.centroids.len()
    }

    /// Learns `k` centroids by k-means (Lloyd, assignments through the GEMM nearest-neighbour
    /// kernel) on at most `max_samples` descriptors sampled deterministically from `seed`.
    /// Descriptors are L2-normalised first (enhanced descriptors carry their score in the norm).
    pub fn train(descriptors: &[f32], dim: usize, k: usize, iterations: usize, max_samples: usize, seed: u64) -> Result<Self> {
        use rand::seq::SliceRandom;
        use rand::SeedableRng;
        let n = descriptors.len() / dim.max(1);
        if n < k || k == 0 {
            return Err(Error::Invalid(format!("cannot learn a {k}-word VLAD codebook from {n} descriptors")));
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut order: Vec<usize> = (0..n).collect();
        order.shuffle(&mut rng);
        order.truncate(max_samples.max(k));
        let mut data: Vec<f32> = order.iter().flat_map(|&i| descriptors[i * dim..(i + 1) * dim].iter().copied()).collect();
        crate::features::l2_normalize_rows(&mut data, dim);
        let m = data.len() / dim;
        let mut centroids: Vec<f32> = data[..k * dim].to_vec();
        for _ in 0..iterations {
            let assign = crate::matching::nearest_neighbours(&data, &centroids, dim);
            let mut sums = vec![0f32; k * dim];
            let mut counts = vec![0usize; k];
            for (i, &(c, _)) in assign.iter().enumerate() {
                counts[c as usize] += 1;
                for t in 0..dim {
                    sums[c as usize * dim + t] += data[i * dim + t];
                }
            }
            for c in 0..k {
                if counts[c] == 0 {
                    // Re-seed an empty cluster with a sample chosen by the (seeded) generator.
                    let i = rand::Rng::random_range(&mut rng, 0..m);
                    sums[c * dim..(c + 1) * dim].copy_from_slice(&data[i * dim..(i + 1) * dim]);
                } else {
                    sums[c * dim..(c + 1) * dim].iter_mut().for_each(|v| *v /= counts[c] as f32);
                }
            }
            centroids = sums;
        }
        Ok(VladCodebook { dim, centroids })
    }

    /// VLAD of one image's local descriptors: residuals to the nearest centroid summed per
    /// cluster, intra-normalised per cluster, signed square root (power normalisation), then
    /// L2-normalised.
    pub fn describe(&self, descriptors: &[f32]) -> Vec<f32> {
        let dim = self.dim;
        let mut v = vec![0f32; self.vlad_dim()];
        if descriptors.len() < dim {
            return v;
        }
        let mut data = descriptors.to_vec();
        crate::features::l2_normalize_rows(&mut data, dim);
        for (i, (c, _)) in crate::matching::nearest_neighbours(&data, &self.centroids, dim).into_iter().enumerate() {
            let c = c as usize;
            for t in 0..dim {
                v[c * dim + t] += data[i * dim + t] - self.centroids[c * dim + t];
            }
        }
        crate::features::l2_normalize_rows(&mut v, dim);
        v.iter_mut().for_each(|x| *x = x.signum() * x.abs().sqrt());
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        if n > 0.0 {
            v.iter_mut().for_each(|x| *x /= n);
        }
        v
    }
}

/// Indices and cosine similarities of the `k` database descriptors most similar to `query`
/// (all descriptors L2-normalised, `database` row-major with rows of `query.len()`).
pub fn top_k_cosine(query: &[f32], database: &[f32], k: usize) -> Vec<(usize, f32)> {
    let dim = query.len();
    if dim == 0 {
        return Vec::new();
    }
    best_k(database.chunks_exact(dim).enumerate().map(|(i, row)| (i, dot(row, query))).collect(), k)
}

/// [`top_k_cosine`] among the database rows `rows` only (a position prior's images).
pub fn top_k_cosine_among(query: &[f32], database: &[f32], rows: &[usize], k: usize) -> Vec<(usize, f32)> {
    let dim = query.len();
    if dim == 0 {
        return Vec::new();
    }
    best_k(rows.iter().filter_map(|&i| Some((i, dot(database.get(i * dim..(i + 1) * dim)?, query)))).collect(), k)
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// The `k` highest scores, ties by index.
fn best_k(mut scored: Vec<(usize, f32)>, k: usize) -> Vec<(usize, f32)> {
    scored.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    scored.truncate(k);
    scored
}

/// Where a query is known to have been taken, in the map's frame (`--near X,Y[,Z],R`):
/// retrieval keeps only the database images whose camera centre lies within `radius` of
/// `centre`. Given as X,Y,R the distance is horizontal, in the map's X-Y plane (the
/// ground of a georeferenced east-north-up frame); given as X,Y,Z,R it is in 3D.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct PositionPrior {
    pub centre: [f64; 3],
    pub radius: f64,
    /// Only X and Y were given: Z is ignored.
    pub horizontal: bool,
}

impl PositionPrior {
    /// Whether a camera centre lies within the prior.
    pub fn contains(&self, point: [f64; 3]) -> bool {
        let axes = if self.horizontal { 2 } else { 3 };
        (0..axes).map(|k| (point[k] - self.centre[k]).powi(2)).sum::<f64>() <= self.radius * self.radius
    }
}

impl std::fmt::Display for PositionPrior {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let [x, y, z] = self.centre;
        if self.horizontal {
            write!(f, "{x},{y},{}", self.radius)
        } else {
            write!(f, "{x},{y},{z},{}", self.radius)
        }
    }
}

impl std::str::FromStr for PositionPrior {
    type Err = Error;

    /// `X,Y,R` or `X,Y,Z,R`, in the map's units.
    fn from_str(text: &str) -> Result<Self> {
        let bad = |why: &str| Error::Invalid(format!("position prior '{text}': {why}; give X,Y,R or X,Y,Z,R in the map's frame and units (e.g. 12.5,-3,20)"));
        let values: Vec<f64> = text.split(',').map(|v| v.trim().parse::<f64>()).collect::<std::result::Result<_, _>>().map_err(|_| bad("not a list of numbers"))?;
        if values.iter().any(|v| !v.is_finite()) {
            return Err(bad("a value is not finite"));
        }
        let (centre, radius, horizontal) = match values[..] {
            [x, y, r] => ([x, y, 0.0], r, true),
            [x, y, z, r] => ([x, y, z], r, false),
            _ => return Err(bad(&format!("{} values", values.len()))),
        };
        if radius <= 0.0 {
            return Err(bad("the radius must be positive"));
        }
        Ok(PositionPrior { centre, radius, horizontal })
    }
}

/// Every unordered pair of `n` images.
pub fn exhaustive_pairs(n: usize) -> Vec<(usize, usize)> {
    (0..n).flat_map(|i| (i + 1..n).map(move |j| (i, j))).collect()
}

/// Each image paired with its `k` most similar others by global descriptor (rows of
/// `dim`), as unordered pairs without duplicates.
pub fn retrieval_pairs(descriptors: &[Vec<f32>], k: usize) -> Vec<(usize, usize)> {
    let dim = descriptors.iter().map(Vec::len).max().unwrap_or(0);
    let flat: Vec<f32> = descriptors.iter().flat_map(|d| if d.len() == dim { d.clone() } else { vec![0.0; dim] }).collect();
    let mut pairs = std::collections::BTreeSet::new();
    for (i, d) in descriptors.iter().enumerate() {
        if d.len() != dim {
            continue;
        }
        for (j, _) in top_k_cosine(d, &flat, k + 1) {
            if j != i {
                pairs.insert((i.min(j), i.max(j)));
            }
        }
    }
    pairs.into_iter().collect()
}

/// Each camera paired with its `k` nearest others (by camera centre) among those that
/// look into the same half-space (viewing directions less than 90 degrees apart), as
/// unordered pairs without duplicates: at known poses, the cameras that can see the same
/// scene, which global descriptors only guess at. Two cameras of look-alike streets
/// retrieve each other; they are never near each other (docs/city-scale.md, "Look-alike
/// streets").
pub fn pose_pairs(centres: &[[f64; 3]], directions: &[[f64; 3]], k: usize) -> Vec<(usize, usize)> {
    let dot = |a: &[f64; 3], b: &[f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let mut pairs = std::collections::BTreeSet::new();
    for i in 0..centres.len() {
        let mut near: Vec<(f64, usize)> = (0..centres.len())
            .filter(|&j| j != i && dot(&directions[i], &directions[j]) > 0.0)
            .map(|j| ((0..3).map(|a| (centres[i][a] - centres[j][a]).powi(2)).sum::<f64>(), j))
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        for &(_, j) in near.iter().take(k) {
            pairs.insert((i.min(j), i.max(j)));
        }
    }
    pairs.into_iter().collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_pairs_join_near_cameras_that_look_the_same_way() {
        // Two parallel walks 70 m apart, looking along +x, and one camera on the first
        // walk turned round.
        let mut centres: Vec<[f64; 3]> = (0..5).map(|i| [i as f64, 0.0, 1.6]).chain((0..5).map(|i| [i as f64, 70.0, 1.6])).collect();
        let mut directions = vec![[1.0, 0.0, 0.0]; 10];
        centres.push([2.0, 0.5, 1.6]);
        directions.push([-1.0, 0.0, 0.0]);
        let pairs = pose_pairs(&centres, &directions, 2);
        assert!(pairs.iter().all(|&(i, j)| (i < 5) == (j < 5) && i != 10 && j != 10), "{pairs:?}");
        assert!(pairs.contains(&(0, 1)) && pairs.contains(&(0, 2)) && pairs.contains(&(5, 6)) && !pairs.contains(&(0, 3)), "{pairs:?}");
    }

    #[test]
    fn vlad_finds_the_image_with_the_same_descriptors() {
        use rand::{Rng, SeedableRng};
        let dim = 8;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        // Three "images", each with descriptors around its own set of modes.
        let modes: Vec<Vec<f32>> = (0..12).map(|_| (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect()).collect();
        let image = |rng: &mut rand_chacha::ChaCha8Rng, which: usize, n: usize| -> Vec<f32> {
            (0..n).flat_map(|k| {
                let m = &modes[which * 4 + k % 4];
                m.iter().map(|v| v + rng.random_range(-0.1..0.1)).collect::<Vec<_>>()
            }).collect()
        };
        let db: Vec<Vec<f32>> = (0..3).map(|w| image(&mut rng, w, 200)).collect();
        let all: Vec<f32> = db.concat();
        // Fewer words than modes, as with real descriptors: images differ by their residuals.
        let cb = VladCodebook::train(&all, dim, 4, 10, 10_000, 3).unwrap();
        assert_eq!(cb.vlad_dim(), 32);
        let descs: Vec<f32> = db.iter().flat_map(|d| cb.describe(d)).collect();
        for w in 0..3 {
            let q = cb.describe(&image(&mut rng, w, 150));
            assert!((q.iter().map(|x| x * x).sum::<f32>() - 1.0).abs() < 1e-4);
            assert_eq!(top_k_cosine(&q, &descs, 1)[0].0, w);
        }
    }

    #[test]
    fn pairs_exhaustive_and_by_retrieval() {
        assert_eq!(exhaustive_pairs(3), vec![(0, 1), (0, 2), (1, 2)]);
        let d = vec![vec![1.0, 0.0], vec![0.9, 0.436], vec![0.0, 1.0], vec![0.1, 0.995]];
        assert_eq!(retrieval_pairs(&d, 1), vec![(0, 1), (2, 3)]);
    }

    #[test]
    fn top_k_among_scores_only_the_rows_given() {
        let db = [1.0, 0.0, 0.0, 1.0, 0.6, 0.8];
        let r = top_k_cosine_among(&[0.0, 1.0], &db, &[0, 2, 7], 5);
        assert_eq!(r.iter().map(|x| x.0).collect::<Vec<_>>(), vec![2, 0]);
        assert!(top_k_cosine_among(&[0.0, 1.0], &db, &[], 5).is_empty());
    }

    #[test]
    fn position_prior_parses_and_measures_horizontally_or_in_3d() {
        let flat: PositionPrior = "10, -2, 5".parse().unwrap();
        assert!(flat.horizontal && flat.contains([13.0, 2.0, 100.0]) && !flat.contains([14.0, 2.0, 0.0]));
        let full: PositionPrior = "10,-2,1,5".parse().unwrap();
        assert!(!full.horizontal && full.contains([13.0, 2.0, 1.0]) && !full.contains([13.0, 2.0, 3.0]));
        assert_eq!(full.to_string().parse::<PositionPrior>().unwrap(), full);
        for bad in ["1,2", "1,2,3,4,5", "a,b,c", "1,2,0", "1,2,-3", "1,2,inf"] {
            assert!(bad.parse::<PositionPrior>().is_err(), "{bad}");
        }
    }

    #[test]
    fn top_k_orders_by_cosine() {
        let db = [1.0, 0.0, 0.0, 1.0, 0.6, 0.8];
        let r = top_k_cosine(&[0.0, 1.0], &db, 2);
        assert_eq!(r.iter().map(|x| x.0).collect::<Vec<_>>(), vec![1, 2]);
        assert!((r[1].1 - 0.8).abs() < 1e-6);
    }
}
