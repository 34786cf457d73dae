//! Image retrieval: one global descriptor per image, and cosine top-K against the map's
//! database images (paper module ii). The paper uses DELF; any network that maps an
//! image to one D-vector plugs in through the manifest (`task = "global_descriptor"`).

use ::image::RgbImage;

use crate::image::{resize_exact, resize_to_longest_side, to_network_input};
use crate::model_runtime::{ModelCatalog, ModelSpec, OnnxModel, Task};
use crate::{Error, Result};

pub struct GlobalDescriptorModel {
    model: OnnxModel,
    dim: usize,
    max_image_size: u32,
}

impl GlobalDescriptorModel {
    pub fn from_catalog(catalog: &ModelCatalog, name: Option<&str>, max_image_size: u32) -> Result<Option<Self>> {
        let spec = match name {
            Some(n) => Some(catalog.get(n).filter(|m| m.task == Task::GlobalDescriptor).ok_or_else(|| {
                Error::Invalid(format!("no global_descriptor model named '{n}' in {}", catalog.manifest_path.display()))
            })?),
            None => catalog.by_task(Task::GlobalDescriptor).next(),
        };
        spec.map(|s| Self::load(catalog, s, max_image_size)).transpose()
    }

    pub fn load(catalog: &ModelCatalog, spec: &ModelSpec, max_image_size: u32) -> Result<Self> {
        let model = OnnxModel::load(catalog, spec)?;
        if model.outputs.len() != 1 {
            return Err(model.contract(format!("a global descriptor model has one output, found {}", model.outputs.len())));
        }
        let s = &model.outputs[0].shape;
        if s.len() != 2 || s[1] <= 0 {
            return Err(model.contract(format!("global descriptor output has shape {s:?}; expected [1, D] with D fixed")));
        }
        Ok(GlobalDescriptorModel { dim: s[1] as usize, model, max_image_size })
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn sha256(&self) -> &str {
        &self.model.sha256
    }

    pub fn name(&self) -> &str {
        self.model.name()
    }

    /// The L2-normalised global descriptor of an image.
    pub fn describe(&self, image: &RgbImage) -> Result<Vec<f32>> {
        let resized = match self.model.spec.fixed_size {
            Some([h, w]) => resize_exact(image, w, h),
            None => resize_to_longest_side(image, self.max_image_size),
        };
        let input = to_network_input(&resized.image, self.model.spec.size_multiple.unwrap_or(1));
        let mut v: Vec<f32> = self.model.run(&input, |out| Ok(out.single()?.iter().copied().collect()))?;
        if v.len() != self.dim || v.iter().any(|x| !x.is_finite()) {
            return Err(self.model.contract(format!("descriptor has {} values (expected {}) or non-finite values", v.len(), self.dim)));
        }
        crate::features::l2_normalize_rows(&mut v, self.dim);
        Ok(v)
    }
}

/// Indices and cosine similarities of the `k` database descriptors most similar to `query`
/// (all descriptors L2-normalised, `database` row-major with rows of `query.len()`).
pub fn top_k_cosine(query: &[f32], database: &[f32], k: usize) -> Vec<(usize, f32)> {
    let dim = query.len();
    if dim == 0 {
        return Vec::new();
    }
    let mut scored: Vec<(usize, f32)> = database
        .chunks_exact(dim)
        .enumerate()
        .map(|(i, row)| (i, row.iter().zip(query).map(|(a, b)| a * b).sum()))
        .collect();
    scored.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    scored.truncate(k);
    scored
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn top_k_orders_by_cosine() {
        let db = [1.0, 0.0, 0.0, 1.0, 0.6, 0.8];
        let r = top_k_cosine(&[0.0, 1.0], &db, 2);
        assert_eq!(r.iter().map(|x| x.0).collect::<Vec<_>>(), vec![1, 2]);
        assert!((r[1].1 - 0.8).abs() < 1e-6);
    }
}
