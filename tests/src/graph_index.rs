//! USearch's HNSW graph over a map's global descriptors (their signs, or 8-bit and 16-bit
//! scalar quantizations), measured by `scale-bench index` against the product's sign-code
//! scan (`shared::retrieval::index`); not used by the product (docs/city-scale.md).

use anyhow::Result;
use shared::retrieval::index::sign_words;
use usearch::ffi::{IndexOptions, MetricKind, ScalarKind};

/// How the index stores each descriptor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum IndexCoding {
    /// One bit per dimension (its sign), Hamming distance.
    Signs,
    /// 8-bit integers, cosine.
    I8,
    /// 16-bit floats, cosine.
    F16,
}

impl IndexCoding {
    pub fn as_str(self) -> &'static str {
        match self {
            IndexCoding::Signs => "signs",
            IndexCoding::I8 => "i8",
            IndexCoding::F16 => "f16",
        }
    }

    pub fn parse(text: &str) -> Result<Self> {
        match text {
            "signs" => Ok(IndexCoding::Signs),
            "i8" => Ok(IndexCoding::I8),
            "f16" => Ok(IndexCoding::F16),
            other => Err(anyhow::anyhow!("unknown index coding '{other}' (signs, i8 or f16)")),
        }
    }
}

/// The graph's settings (USearch's names): links per node, and the candidate lists kept
/// while adding and while searching.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IndexSettings {
    pub coding: IndexCoding,
    pub connectivity: usize,
    pub expansion_add: usize,
    pub expansion_search: usize,
}

impl Default for IndexSettings {
    fn default() -> Self {
        IndexSettings { coding: IndexCoding::Signs, connectivity: 16, expansion_add: 128, expansion_search: 256 }
    }
}

/// The graph index over a map's global descriptors (rows in the map's image order).
pub struct DescriptorIndex {
    index: usearch::Index,
    dim: usize,
    pub settings: IndexSettings,
}

fn usearch_error(doing: &str, e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("the graph index: {doing}: {e}")
}

/// The descriptor's signs as USearch's bit vectors: the product's codes
/// ([`sign_words`]) as bytes, so that both indexes compare the same bits.
fn sign_bytes(descriptor: &[f32]) -> Vec<u8> {
    sign_words(descriptor).iter().flat_map(|w| w.to_le_bytes()).collect()
}

impl DescriptorIndex {
    fn options(dim: usize, settings: &IndexSettings) -> IndexOptions {
        let (metric, quantization) = match settings.coding {
            IndexCoding::Signs => (MetricKind::Hamming, ScalarKind::B1),
            IndexCoding::I8 => (MetricKind::Cos, ScalarKind::I8),
            IndexCoding::F16 => (MetricKind::Cos, ScalarKind::F16),
        };
        IndexOptions {
            dimensions: dim,
            metric,
            quantization,
            connectivity: settings.connectivity,
            expansion_add: settings.expansion_add,
            expansion_search: settings.expansion_search,
            multi: false,
        }
    }

    /// An empty index for descriptors of `dim`, with room for `capacity` of them.
    pub fn new(dim: usize, capacity: usize, settings: IndexSettings) -> Result<Self> {
        if dim == 0 || (settings.coding == IndexCoding::Signs && !dim.is_multiple_of(64)) {
            return Err(anyhow::anyhow!("the graph index: descriptors of {dim} dimensions (need a positive multiple of 64)"));
        }
        let index = usearch::Index::new(&Self::options(dim, &settings)).map_err(|e| usearch_error("cannot create it", e))?;
        index.reserve(capacity).map_err(|e| usearch_error("cannot reserve room", e))?;
        Ok(DescriptorIndex { index, dim, settings })
    }

    /// Adds row `row`'s descriptor (L2-normalised, of the index's dimension).
    pub fn add(&self, row: usize, descriptor: &[f32]) -> Result<()> {
        if descriptor.len() != self.dim {
            return Err(anyhow::anyhow!("the graph index: a descriptor of {} values in an index of {}", descriptor.len(), self.dim));
        }
        let key = row as u64;
        match self.settings.coding {
            IndexCoding::Signs => self.index.add(key, usearch::b1x8::from_u8s(&sign_bytes(descriptor))),
            IndexCoding::I8 | IndexCoding::F16 => self.index.add(key, descriptor),
        }
        .map_err(|e| usearch_error("cannot add a descriptor", e))
    }

    /// The index over `descriptors` (rows of `dim`), added on every core.
    pub fn build(descriptors: &[f32], dim: usize, settings: IndexSettings) -> Result<Self> {
        use rayon::prelude::*;
        let rows = descriptors.len() / dim.max(1);
        let index = Self::new(dim, rows, settings)?;
        index.index.reserve_capacity_and_threads(rows, rayon::current_num_threads()).map_err(|e| usearch_error("cannot reserve room", e))?;
        descriptors.par_chunks_exact(dim).enumerate().try_for_each(|(row, d)| index.add(row, d))?;
        Ok(index)
    }

    pub fn len(&self) -> usize {
        self.index.size()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Bytes the index holds in memory (graph and codes).
    pub fn memory_bytes(&self) -> usize {
        self.index.memory_usage()
    }

    /// The rows of the `count` nearest descriptors by the index's coding, nearest first.
    pub fn shortlist(&self, query: &[f32], count: usize) -> Result<Vec<usize>> {
        if query.len() != self.dim {
            return Err(anyhow::anyhow!("the graph index: a query of {} values in an index of {}", query.len(), self.dim));
        }
        let found = match self.settings.coding {
            IndexCoding::Signs => self.index.search(usearch::b1x8::from_u8s(&sign_bytes(query)), count),
            IndexCoding::I8 | IndexCoding::F16 => self.index.search(query, count),
        }
        .map_err(|e| usearch_error("search failed", e))?;
        Ok(found.keys.into_iter().map(|k| k as usize).collect())
    }

    /// The serialized index, to store in a bundle.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut buffer = vec![0u8; self.index.serialized_length()];
        self.index.save_to_buffer(&mut buffer).map_err(|e| usearch_error("cannot serialize it", e))?;
        Ok(buffer)
    }

    /// An index serialized by [`DescriptorIndex::to_bytes`] with these settings.
    pub fn from_bytes(bytes: &[u8], dim: usize, settings: IndexSettings) -> Result<Self> {
        let index = usearch::Index::new(&Self::options(dim, &settings)).map_err(|e| usearch_error("cannot create it", e))?;
        index.load_from_buffer(bytes).map_err(|e| usearch_error("cannot read it (damaged, or written by another USearch format)", e))?;
        if index.dimensions() != dim {
            return Err(usearch_error("cannot read it", format!("it holds {} dimensions, the map's descriptors {dim}", index.dimensions())));
        }
        Ok(DescriptorIndex { index, dim, settings })
    }
}


#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use shared::retrieval::index::rerank;

    fn unit_rows(n: usize, dim: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut v: Vec<f32> = (0..n * dim).map(|_| rng.random::<f32>() - 0.5).collect();
        shared::features::l2_normalize_rows(&mut v, dim);
        v
    }

    #[test]
    fn every_coding_finds_near_copies_and_survives_serialization() {
        let (n, dim) = (2000, 256);
        let data = unit_rows(n, dim, 1);
        let noise = unit_rows(n, dim, 2);
        for coding in [IndexCoding::Signs, IndexCoding::I8, IndexCoding::F16] {
            let settings = IndexSettings { coding, ..Default::default() };
            let index = DescriptorIndex::build(&data, dim, settings).unwrap();
            assert_eq!(index.len(), n);
            let index = DescriptorIndex::from_bytes(&index.to_bytes().unwrap(), dim, settings).unwrap();
            let mut found = 0;
            for row in (0..n).step_by(97) {
                // A descriptor moved by a tenth of a random unit vector.
                let mut q: Vec<f32> = (0..dim).map(|t| data[row * dim + t] + 0.1 * noise[row * dim + t]).collect();
                shared::features::l2_normalize_rows(&mut q, dim);
                let list = index.shortlist(&q, 10).unwrap();
                let shortlisted: Vec<(usize, Vec<f32>)> = list.iter().map(|&r| (r, data[r * dim..(r + 1) * dim].to_vec())).collect();
                found += (rerank(&q, &shortlisted, 1).first().map(|x| x.0) == Some(row)) as usize;
            }
            assert_eq!(found, n.div_ceil(97), "{coding:?}");
        }
    }

    #[test]
    fn bad_dimensions_and_damaged_bytes_are_refused() {
        assert!(DescriptorIndex::new(12, 10, IndexSettings::default()).is_err());
        let index = DescriptorIndex::build(&unit_rows(50, 64, 3), 64, IndexSettings::default()).unwrap();
        assert!(index.shortlist(&[0.0; 32], 5).is_err());
        let bytes = index.to_bytes().unwrap();
        assert!(DescriptorIndex::from_bytes(&bytes[..bytes.len() / 2], 64, IndexSettings::default()).is_err());
        assert!(DescriptorIndex::from_bytes(&bytes, 128, IndexSettings::default()).is_err());
    }
}
