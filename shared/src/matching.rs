//! Descriptor matching: mutual nearest neighbours by Euclidean distance, with an optional
//! ratio test and a minimum similarity.
//!
//! All pairwise inner products come from a blocked matrix multiply (the `gemm` crate);
//! each tile of the product is reduced to row and column nearest neighbours while it is
//! still in cache, so the full `n x m` matrix is never stored. Row blocks run in parallel
//! on rayon, and so do image pairs in [`match_pairs`].
//!
//! Distances are Euclidean: ||a - b||^2 = |a|^2 + |b|^2 - 2 a.b. For unit descriptors this
//! is the usual cosine matching; for the enhanced R2D2 descriptor d' = d x s (Eq. 2) the
//! norms differ and pairs with similar scores are preferred, which is the paper's point.
//! The reported similarity is 1 - d^2 / 2 (the cosine for unit descriptors).

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::features::{FeatureSet, LocalFeatureExtractor};

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MatchOptions {
    /// Lowe's ratio test on distances: keep a match when best / second best < ratio.
    pub ratio: Option<f32>,
    /// Keep matches whose similarity (1 - d^2/2) is at least this.
    pub min_similarity: Option<f32>,
}

impl MatchOptions {
    /// How `extractor`'s descriptors are matched: mutual nearest neighbours, with the
    /// similarity threshold the extractor asks for.
    pub fn for_extractor(extractor: &dyn LocalFeatureExtractor) -> Self {
        Self { min_similarity: extractor.min_match_similarity(), ..Default::default() }
    }
}


/// A correspondence between row `query` of the first set and row `train` of the second.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Match {
    pub query: u32,
    pub train: u32,
    pub similarity: f32,
}

/// Rows of the first matrix per tile, and columns of the second. A tile of products is
/// 512 x 1024 floats = 2 MiB, which stays in L2 while it is reduced.
const ROW_BLOCK: usize = 512;
const COL_BLOCK: usize = 1024;

/// Squared norms of the rows of a row-major matrix.
fn squared_norms(m: &[f32], dim: usize) -> Vec<f32> {
    m.chunks_exact(dim).map(|r| r.iter().map(|v| v * v).sum()).collect()
}

/// `out[r][c] = sum_k a[r][k] * b[c][k]` for an `ra x dim` block of `a` and a `cb x dim`
/// block of `b`, both row-major; `out` is row-major `ra x cb`. Single-threaded: callers
/// parallelise over blocks.
fn inner_products(a: &[f32], b: &[f32], dim: usize, out: &mut [f32]) {
    let ra = a.len() / dim;
    let cb = b.len() / dim;
    debug_assert_eq!(out.len(), ra * cb);
    // SAFETY: the pointers cover exactly ra x dim, cb x dim and ra x cb elements with the
    // strides given; gemm reads a and b and writes only out.
    unsafe {
        gemm::gemm(
            ra,
            cb,
            dim,
            out.as_mut_ptr(),
            1,
            cb as isize,
            false,
            a.as_ptr(),
            1,
            dim as isize,
            b.as_ptr(),
            dim as isize,
            1,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Per row of the first set: best and second-best score and the best index; per column
/// of the second set: best score and index (scores are -d^2/2 up to a per-row or
/// per-column constant, larger is closer).
struct BlockResult {
    row_best: Vec<f32>,
    row_second: Vec<f32>,
    row_index: Vec<u32>,
    col_best: Vec<f32>,
    col_index: Vec<u32>,
}

/// The tile reduction is memory- and compare-bound; it is compiled three times and the
/// widest instruction set the CPU has is picked at run time (the binary stays portable).
fn reduce_row_block(a: &[f32], a_norms: &[f32], row0: usize, b: &[f32], b_half_norms: &[f32], dim: usize, need_second: bool) -> BlockResult {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports the enabled features (checked just above).
            return unsafe { reduce_row_block_avx512(a, a_norms, row0, b, b_half_norms, dim, need_second) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: as above.
            return unsafe { reduce_row_block_avx2(a, a_norms, row0, b, b_half_norms, dim, need_second) };
        }
    }
    reduce_row_block_generic(a, a_norms, row0, b, b_half_norms, dim, need_second)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
unsafe fn reduce_row_block_avx512(a: &[f32], a_norms: &[f32], row0: usize, b: &[f32], b_half_norms: &[f32], dim: usize, need_second: bool) -> BlockResult {
    reduce_row_block_generic(a, a_norms, row0, b, b_half_norms, dim, need_second)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn reduce_row_block_avx2(a: &[f32], a_norms: &[f32], row0: usize, b: &[f32], b_half_norms: &[f32], dim: usize, need_second: bool) -> BlockResult {
    reduce_row_block_generic(a, a_norms, row0, b, b_half_norms, dim, need_second)
}

#[inline(always)]
fn reduce_row_block_generic(a: &[f32], a_norms: &[f32], row0: usize, b: &[f32], b_half_norms: &[f32], dim: usize, need_second: bool) -> BlockResult {
    let ra = a.len() / dim;
    let nb = b.len() / dim;
    let mut res = BlockResult {
        row_best: vec![f32::NEG_INFINITY; ra],
        row_second: vec![f32::NEG_INFINITY; ra],
        row_index: vec![0; ra],
        col_best: vec![f32::NEG_INFINITY; nb],
        col_index: vec![0; nb],
    };
    let mut tile = vec![0f32; ra * COL_BLOCK.min(nb)];
    let a_half: Vec<f32> = a_norms.iter().map(|n| 0.5 * n).collect();
    for c0 in (0..nb).step_by(COL_BLOCK) {
        let cb = COL_BLOCK.min(nb - c0);
        let tile = &mut tile[..ra * cb];
        inner_products(a, &b[c0 * dim..(c0 + cb) * dim], dim, tile);
        let bh = &b_half_norms[c0..c0 + cb];
        let col_best = &mut res.col_best[c0..c0 + cb];
        let col_index = &mut res.col_index[c0..c0 + cb];
        for r in 0..ra {
            let row = &tile[r * cb..(r + 1) * cb];
            let ri = (row0 + r) as u32;
            update_columns(row, a_half[r], ri, col_best, col_index);
            // Rows: nearest column is argmax of a.b - |b|^2/2. Take the tile maximum first
            // (vectorised) and look for its index only when it can change the result.
            let best = res.row_best[r];
            if need_second {
                let (tile_max, tile_second) = top_two_of_difference(row, bh);
                if tile_max > best {
                    res.row_second[r] = best.max(tile_second);
                    res.row_best[r] = tile_max;
                    res.row_index[r] = (c0 + position_of(row, bh, tile_max)) as u32;
                } else {
                    res.row_second[r] = res.row_second[r].max(tile_max);
                }
            } else {
                let tile_max = max_of_difference(row, bh);
                if tile_max > best {
                    res.row_best[r] = tile_max;
                    res.row_index[r] = (c0 + position_of(row, bh, tile_max)) as u32;
                }
            }
        }
    }
    res
}

/// Lanes for the hand-unrolled reductions below: wide enough for one AVX-512 register,
/// written so that the compiler emits plain vector max/select instructions.
const LANES: usize = 16;

/// max_j (row[j] - sub[j]).
#[inline(always)]
fn max_of_difference(row: &[f32], sub: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let mut rc = row.chunks_exact(LANES);
    let mut sc = sub.chunks_exact(LANES);
    for (r, s) in (&mut rc).zip(&mut sc) {
        for l in 0..LANES {
            let v = r[l] - s[l];
            acc[l] = if v > acc[l] { v } else { acc[l] };
        }
    }
    let mut m = rc.remainder().iter().zip(sc.remainder()).map(|(r, s)| r - s).fold(f32::NEG_INFINITY, f32::max);

    for v in acc {
        m = m.max(v);
    }
    m
}

/// The largest and second-largest of row[j] - sub[j] (equal when the maximum is tied).
#[inline(always)]
fn top_two_of_difference(row: &[f32], sub: &[f32]) -> (f32, f32) {
    let mut first = [f32::NEG_INFINITY; LANES];
    let mut second = [f32::NEG_INFINITY; LANES];
    let mut rc = row.chunks_exact(LANES);
    let mut sc = sub.chunks_exact(LANES);
    for (r, s) in (&mut rc).zip(&mut sc) {
        for l in 0..LANES {
            let v = r[l] - s[l];
            let lower = if v < first[l] { v } else { first[l] };
            second[l] = if lower > second[l] { lower } else { second[l] };
            first[l] = if v > first[l] { v } else { first[l] };
        }
    }
    let (mut m1, mut m2) = (f32::NEG_INFINITY, f32::NEG_INFINITY);
    let mut push = |v: f32| {
        if v > m1 {
            m2 = m1;
            m1 = v;
        } else if v > m2 {
            m2 = v;
        }
    };
    for l in 0..LANES {
        push(first[l]);
        push(second[l]);
    }
    for (r, s) in rc.remainder().iter().zip(sc.remainder()) {
        push(r - s);
    }
    (m1, m2)
}

/// Index of the first j with row[j] - sub[j] == value.
#[inline(always)]
fn position_of(row: &[f32], sub: &[f32], value: f32) -> usize {
    row.iter().zip(sub).position(|(s, h)| s - h == value).unwrap_or(0)
}

/// Column update for one row of products: best[j], index[j] = (row[j] - sub, i) where larger.
#[inline(always)]
fn update_columns(row: &[f32], sub: f32, i: u32, best: &mut [f32], index: &mut [u32]) {
    for ((s, b), idx) in row.iter().zip(best.iter_mut()).zip(index.iter_mut()) {
        let v = s - sub;
        let gt = v > *b;
        *b = if gt { v } else { *b };
        *idx = if gt { i } else { *idx };
    }
}

/// Mutual nearest neighbours between two row-major descriptor matrices with rows of `dim`.
pub fn mutual_nearest_neighbours(a: &[f32], b: &[f32], dim: usize, options: &MatchOptions) -> Vec<Match> {
    if dim == 0 || a.len() < dim || b.len() < dim {
        return Vec::new();
    }
    let na = a.len() / dim;
    let nb = b.len() / dim;
    let a_norms = squared_norms(a, dim);
    let b_half: Vec<f32> = squared_norms(b, dim).iter().map(|n| 0.5 * n).collect();
    let need_second = options.ratio.is_some();
    let blocks: Vec<(usize, BlockResult)> = (0..na)
        .step_by(ROW_BLOCK)
        .collect::<Vec<_>>()
        .into_par_iter()
        .map(|r0| {
            let r1 = (r0 + ROW_BLOCK).min(na);
            (r0, reduce_row_block(&a[r0 * dim..r1 * dim], &a_norms[r0..r1], r0, b, &b_half, dim, need_second))
        })
        .collect();
    // Merge the column results of all row blocks.
    let mut col_best = vec![f32::NEG_INFINITY; nb];
    let mut col_index = vec![0u32; nb];
    for (_, blk) in &blocks {
        for j in 0..nb {
            if blk.col_best[j] > col_best[j] {
                col_best[j] = blk.col_best[j];
                col_index[j] = blk.col_index[j];
            }
        }
    }
    let mut matches = Vec::new();
    for (r0, blk) in &blocks {
        for (r, (&score, &j)) in blk.row_best.iter().zip(&blk.row_index).enumerate() {
            let i = r0 + r;
            if col_index[j as usize] as usize != i {
                continue;
            }
            // score = a.b - |b|^2/2, so d^2 = |a|^2 - 2 score.
            let d2 = (a_norms[i] - 2.0 * score).max(0.0);
            let similarity = 1.0 - 0.5 * d2;
            if let Some(min) = options.min_similarity {
                if similarity < min {
                    continue;
                }
            }
            if let Some(ratio) = options.ratio {
                let d2_second = (a_norms[i] - 2.0 * blk.row_second[r]).max(0.0);
                if d2_second.is_finite() && d2 >= ratio * ratio * d2_second {
                    continue;
                }
            }
            matches.push(Match { query: i as u32, train: j, similarity });
        }
    }
    matches
}

/// For each row of `a`, the index of its nearest row of `b` and the squared distance.
pub fn nearest_neighbours(a: &[f32], b: &[f32], dim: usize) -> Vec<(u32, f32)> {
    if dim == 0 || a.len() < dim || b.len() < dim {
        return Vec::new();
    }
    let na = a.len() / dim;
    let a_norms = squared_norms(a, dim);
    let b_half: Vec<f32> = squared_norms(b, dim).iter().map(|n| 0.5 * n).collect();
    let blocks: Vec<BlockResult> = (0..na)
        .step_by(ROW_BLOCK)
        .collect::<Vec<_>>()
        .into_par_iter()
        .map(|r0| {
            let r1 = (r0 + ROW_BLOCK).min(na);
            reduce_row_block(&a[r0 * dim..r1 * dim], &a_norms[r0..r1], r0, b, &b_half, dim, false)
        })
        .collect();
    blocks
        .iter()
        .flat_map(|blk| blk.row_index.iter().zip(&blk.row_best).map(|(&j, &s)| (j, s)))
        .zip(&a_norms)
        .map(|((j, s), n)| (j, (n - 2.0 * s).max(0.0)))
        .collect()
}

/// Mutual nearest neighbours between two feature sets of the same extractor.
pub fn match_feature_sets(a: &FeatureSet, b: &FeatureSet, options: &MatchOptions) -> Vec<Match> {
    if a.dim != b.dim {
        return Vec::new();
    }
    mutual_nearest_neighbours(&a.descriptors, &b.descriptors, a.dim, options)
}

/// Matches many image pairs in parallel. `features[i]` holds the feature sets of image
/// `i`, one per extractor in the same order for every image, and `options` how each
/// extractor's descriptors are matched; the result holds, per pair, one match list per
/// extractor (extractors are never matched across).
pub fn match_pairs(features: &[&[FeatureSet]], pairs: &[(usize, usize)], options: &[MatchOptions]) -> Vec<Vec<Vec<Match>>> {
    pairs
        .par_iter()
        .map(|&(i, j)| {
            features[i]
                .iter()
                .zip(features[j])
                .zip(options)
                .map(|((a, b), o)| match_feature_sets(a, b, o))
                .collect()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random_unit(n: usize, dim: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut m: Vec<f32> = (0..n * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        crate::features::l2_normalize_rows(&mut m, dim);
        m
    }

    /// Reference: scalar brute force on distances.
    fn brute_force(a: &[f32], b: &[f32], dim: usize) -> Vec<(u32, u32)> {
        let d2 = |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(p, q)| (p - q) * (p - q)).sum::<f32>();
        let na = a.len() / dim;
        let nb = b.len() / dim;
        let nn = |i: usize, from: &[f32], to: &[f32], n: usize| {
            (0..n).min_by(|&x, &y| d2(&from[i * dim..(i + 1) * dim], &to[x * dim..(x + 1) * dim]).total_cmp(&d2(&from[i * dim..(i + 1) * dim], &to[y * dim..(y + 1) * dim]))).unwrap()
        };
        (0..na)
            .filter_map(|i| {
                let j = nn(i, a, b, nb);
                (nn(j, b, a, na) == i).then_some((i as u32, j as u32))
            })
            .collect()
    }

    #[test]
    fn equals_brute_force_across_tiles() {
        // Sizes that are not multiples of the tile sizes, unit and non-unit rows.
        let dim = 24;
        let a = random_unit(600, dim, 1);
        let mut b = random_unit(1300, dim, 2);
        for (k, v) in b.iter_mut().enumerate() {
            *v *= 0.5 + ((k / dim) % 7) as f32 * 0.1;
        }
        let got: Vec<(u32, u32)> = mutual_nearest_neighbours(&a, &b, dim, &MatchOptions::default())
            .into_iter()
            .map(|m| (m.query, m.train))
            .collect();
        assert_eq!(got, brute_force(&a, &b, dim));
        assert!(!got.is_empty());
    }

    #[test]
    fn recovers_a_permutation_of_noisy_copies() {
        let dim = 128;
        let n = 700;
        let a = random_unit(n, dim, 3);
        let perm: Vec<usize> = (0..n).map(|i| (i * 11 + 3) % n).collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let mut b = vec![0f32; n * dim];
        for (i, &p) in perm.iter().enumerate() {
            for k in 0..dim {
                b[p * dim + k] = a[i * dim + k] + rng.random_range(-0.02..0.02);
            }
        }
        let m = mutual_nearest_neighbours(&a, &b, dim, &MatchOptions { ratio: Some(0.9), min_similarity: Some(0.9) });
        assert_eq!(m.len(), n);
        assert!(m.iter().all(|x| perm[x.query as usize] == x.train as usize));
        assert!(m.iter().all(|x| x.similarity > 0.98 && x.similarity <= 1.0 + 1e-4));
    }

    #[test]
    fn nearest_neighbours_equal_brute_force() {
        let dim = 16;
        let a = random_unit(900, dim, 5);
        let b = random_unit(70, dim, 6);
        let got = nearest_neighbours(&a, &b, dim);
        for (i, (j, d2)) in got.iter().enumerate() {
            let dist = |k: usize| (0..dim).map(|t| (a[i * dim + t] - b[k * dim + t]).powi(2)).sum::<f32>();
            let best = (0..70).min_by(|&x, &y| dist(x).total_cmp(&dist(y))).unwrap();
            assert_eq!(*j as usize, best);
            assert!((d2 - dist(best)).abs() < 1e-4);
        }
    }

    #[test]
    fn ratio_test_rejects_ambiguous_matches() {
        // Query 0 has two nearly equal candidates; query 1 has one clear one.
        let a = vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        let b = vec![0.99, 0.141, 0.0, 0.99, -0.141, 0.0, 0.0, 0.0, 1.0, 0.0, 0.995, 0.0998];
        let all = mutual_nearest_neighbours(&a, &b, 3, &MatchOptions::default());
        assert_eq!(all.len(), 2);
        let strict = mutual_nearest_neighbours(&a, &b, 3, &MatchOptions { ratio: Some(0.8), min_similarity: None });
        assert_eq!(strict.iter().map(|m| (m.query, m.train)).collect::<Vec<_>>(), vec![(1, 3)]);
        let high = mutual_nearest_neighbours(&a, &b, 3, &MatchOptions { ratio: None, min_similarity: Some(0.999) });
        assert!(high.is_empty());
    }
}
