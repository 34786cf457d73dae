//! An approximate index over a map's global descriptors, for maps too large to scan:
//! the descriptors' signs, one bit per dimension (32x smaller than their floats), scanned
//! whole by Hamming distance, which for unit vectors ranks roughly as the angle does
//! (Charikar's sign-random-projection argument, along the descriptor's own axes); the
//! shortlist it gives is re-ranked by exact cosine on the descriptors themselves, read from
//! the bundle for the shortlisted images only. Brute force ([`super::top_k_cosine`]) stays
//! the answer for small maps: it is exact, and at a few thousand images already fast.
//!
//! Chosen by measurement against USearch's HNSW graph over the same signs and over 8-bit
//! quantized descriptors (`scale-bench index`; docs/city-scale.md, "An index for 100,000
//! images"): at 10,000 images the graph found fewer of brute force's neighbours in more
//! time, and took minutes to build where the codes take a second.

use crate::{Error, Result};

/// The descriptors' signs, one bit per dimension, scanned whole by Hamming distance: an
/// exact search over the codes, with no graph to build (FAISS's `IndexBinaryFlat`).
#[derive(Clone, Debug, PartialEq)]
pub struct SignCodes {
    words: Vec<u64>,
    words_per_row: usize,
    dim: usize,
}

/// A descriptor's code for [`SignCodes`]: its signs, 64 to a word, the first component in
/// the lowest bit.
pub fn sign_words(descriptor: &[f32]) -> Vec<u64> {
    descriptor.chunks(64).map(|c| c.iter().enumerate().fold(0u64, |w, (i, &v)| if v > 0.0 { w | (1u64 << i) } else { w })).collect()
}

impl SignCodes {
    /// The codes of `descriptors` (rows of `dim`).
    pub fn build(descriptors: &[f32], dim: usize) -> Result<Self> {
        use rayon::prelude::*;
        if dim == 0 || !dim.is_multiple_of(64) {
            return Err(Error::Invalid(format!("sign codes: descriptors of {dim} dimensions (need a positive multiple of 64)")));
        }
        let words = descriptors.par_chunks_exact(dim).flat_map_iter(sign_words).collect();
        Ok(SignCodes { words, words_per_row: dim / 64, dim })
    }

    /// Codes made by [`sign_words`], one row of `dim / 64` words per image.
    pub fn from_words(words: Vec<u64>, dim: usize) -> Result<Self> {
        if dim == 0 || !dim.is_multiple_of(64) || !words.len().is_multiple_of(dim / 64) {
            return Err(Error::Invalid(format!("sign codes: {} words do not make rows of {dim} dimensions", words.len())));
        }
        Ok(SignCodes { words, words_per_row: dim / 64, dim })
    }

    pub fn len(&self) -> usize {
        self.words.len() / self.words_per_row.max(1)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The codes, `dim / 64` words per image.
    pub fn words(&self) -> &[u64] {
        &self.words
    }

    pub fn memory_bytes(&self) -> usize {
        self.words.len() * 8
    }

    /// The rows of the `count` codes nearest the query's by Hamming distance (ties by
    /// row), nearest first; `among` restricts them to those rows.
    pub fn shortlist(&self, query: &[f32], count: usize, among: Option<&[usize]>) -> Result<Vec<usize>> {
        use rayon::prelude::*;
        if query.len() != self.dim {
            return Err(Error::Invalid(format!("sign codes: a query of {} values for codes of {}", query.len(), self.dim)));
        }
        let q = sign_words(query);
        let hamming = hamming_kernel();
        let distance = |row: usize| -> (u32, usize) { (hamming(&self.words[row * self.words_per_row..(row + 1) * self.words_per_row], &q), row) };
        let mut scored: Vec<(u32, usize)> = match among {
            Some(rows) => rows.iter().copied().filter(|&r| r < self.len()).map(distance).collect(),
            None => (0..self.len()).into_par_iter().with_min_len(4096).map(distance).collect(),
        };
        if scored.len() > count && count > 0 {
            scored.select_nth_unstable(count - 1);
        }
        scored.truncate(count);
        scored.sort_unstable();
        Ok(scored.into_iter().map(|(_, row)| row).collect())
    }
}

/// The Hamming distance between two codes: with the CPU's population count instruction
/// where it has one (x86-64's baseline lacks it, and without it `count_ones` is a dozen
/// instructions a word).
fn hamming_kernel() -> fn(&[u64], &[u64]) -> u32 {
    fn portable(a: &[u64], b: &[u64]) -> u32 {
        a.iter().zip(b).map(|(x, y)| (x ^ y).count_ones()).sum()
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("popcnt") {
        #[target_feature(enable = "popcnt")]
        fn with_popcnt(a: &[u64], b: &[u64]) -> u32 {
            a.iter().zip(b).map(|(x, y)| (x ^ y).count_ones()).sum()
        }
        // SAFETY: the CPU has the instruction, checked just above.
        return |a, b| unsafe { with_popcnt(a, b) };
    }
    portable
}

/// The `k` of `shortlisted` (row, descriptor) most similar to `query` by exact cosine.
pub fn rerank(query: &[f32], shortlisted: &[(usize, Vec<f32>)], k: usize) -> Vec<(usize, f32)> {
    super::best_k(shortlisted.iter().map(|(row, d)| (*row, super::dot(d, query))).collect(), k)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn unit_rows(n: usize, dim: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut v: Vec<f32> = (0..n * dim).map(|_| rng.random::<f32>() - 0.5).collect();
        crate::features::l2_normalize_rows(&mut v, dim);
        v
    }

    #[test]
    fn sign_words_put_the_first_component_in_the_lowest_bit() {
        let mut d = vec![-1.0f32; 128];
        for &t in &[0usize, 3, 5, 6, 64] {
            d[t] = 0.5;
        }
        d[1] = 0.0;
        assert_eq!(sign_words(&d), vec![0b0110_1001, 0b1]);
    }

    #[test]
    fn sign_codes_rank_by_hamming_distance() {
        let dim = 128;
        let data = unit_rows(500, dim, 4);
        let codes = SignCodes::build(&data, dim).unwrap();
        assert_eq!((codes.len(), codes.memory_bytes()), (500, 500 * 16));
        let q = &data[37 * dim..38 * dim];
        let list = codes.shortlist(q, 5, None).unwrap();
        assert_eq!(list[0], 37);
        let hamming = |r: usize| (0..dim).filter(|&t| (data[r * dim + t] > 0.0) != (q[t] > 0.0)).count();
        assert!(list.windows(2).all(|w| hamming(w[0]) <= hamming(w[1])));
        let worst_kept = hamming(list[4]);
        assert!((0..500).filter(|r| !list.contains(r)).all(|r| hamming(r) >= worst_kept));
        assert_eq!(codes.shortlist(q, 3, Some(&[1, 37, 2, 9999])).unwrap()[0], 37);
        assert!(SignCodes::build(&data[..100], 100).is_err());
    }

}
