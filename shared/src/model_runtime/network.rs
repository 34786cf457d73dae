//! A network loaded for one of the single-network tasks (semantic segmentation, monocular
//! depth, global descriptor): chosen from the catalog by task and name, its output count
//! checked, and the image prepared the way the manifest says the network takes it.

use std::sync::Arc;

use ndarray::Array4;

use super::manifest::{ModelCatalog, ModelSpec, Precision, Task};
use super::session::OnnxModel;
use crate::image::{to_network_input, ImageSizes, Resized};
use crate::Result;

pub struct TaskNetwork {
    pub model: OnnxModel,
    /// Longest image side the network sees (for networks without a fixed input size).
    pub max_image_size: u32,
}

impl TaskNetwork {
    /// The model of `task` named `name`, else the manifest's first model of that task, in
    /// its variant of `precision` when the manifest has one; `None` when no name is given
    /// and the manifest has none. The graph must have exactly `outputs` outputs.
    pub fn from_catalog(catalog: &ModelCatalog, task: Task, name: Option<&str>, max_image_size: u32, precision: Precision, outputs: usize) -> Result<Option<Self>> {
        catalog.select(task, name, precision)?.map(|spec| Self::load(catalog, spec, max_image_size, outputs)).transpose()
    }

    pub fn load(catalog: &ModelCatalog, spec: &ModelSpec, max_image_size: u32, outputs: usize) -> Result<Self> {
        let model = OnnxModel::load(catalog, spec)?;
        if model.outputs.len() != outputs {
            return Err(model.contract(format!("a {} model has {outputs} output(s), found {}", spec.task.as_str(), model.outputs.len())));
        }
        Ok(TaskNetwork { model, max_image_size })
    }

    /// The name the map knows the network by (a variant's float model's).
    pub fn name(&self) -> &str {
        self.model.spec.family_name()
    }

    pub fn sha256(&self) -> &str {
        &self.model.sha256
    }

    /// What the network's output depends on besides the image: the model and the input
    /// size, prefixed by `kind` (the key of cached outputs).
    pub fn fingerprint(&self, kind: &str) -> String {
        format!("{kind}:{}:{}", self.model.sha256, self.max_image_size)
    }

    /// The image resized as the network takes it (to its fixed size, aspect not kept, or
    /// to the longest side), and the network input padded to the manifest's multiple.
    pub fn prepare(&self, image: &ImageSizes) -> (Arc<Resized>, Array4<f32>) {
        let resized = match self.model.spec.fixed_size {
            Some([h, w]) => image.exact(w, h),
            None => image.longest_side(self.max_image_size),
        };
        let input = to_network_input(&resized.image, self.model.spec.size_multiple.unwrap_or(1));
        (resized, input)
    }
}
