//! Semantic segmentation: a per-pixel class label for an image, with the label names and
//! the dynamic classes (people, vehicles) from the model manifest. The paper uses
//! DeepLabv3+; any segmentation network that honours the manifest contract plugs in.

use ::image::RgbImage;

use crate::image::{resize_to_longest_side, to_network_input, Resized};
use crate::model_runtime::{ModelCatalog, ModelSpec, OnnxModel, Task};
use crate::{Error, Result};

/// Label value for "no label" (outside the image, or no segmentation model).
pub const UNLABELED: u8 = u8::MAX;

/// Class names and which of them move.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LabelSet {
    pub names: Vec<String>,
    pub dynamic: Vec<bool>,
}

impl LabelSet {
    pub fn from_spec(spec: &ModelSpec) -> Self {
        let dynamic = spec.labels.iter().map(|l| spec.dynamic.contains(l)).collect();
        LabelSet { names: spec.labels.clone(), dynamic }
    }

    pub fn name(&self, label: u8) -> &str {
        self.names.get(label as usize).map(String::as_str).unwrap_or("unlabeled")
    }

    pub fn is_dynamic(&self, label: u8) -> bool {
        self.dynamic.get(label as usize).copied().unwrap_or(false)
    }

    pub fn index_of(&self, name: &str) -> Option<u8> {
        self.names.iter().position(|n| n == name).map(|i| i as u8)
    }
}

/// The majority label of a 3D point's track and its vote share (fraction of the track's
/// observations with that label). Unlabeled observations vote for nothing but count in
/// the share; ties go to the smaller label id. `UNLABELED` with share 0 for no votes.
pub fn majority_label(labels: impl IntoIterator<Item = u8>) -> (u8, f32) {
    let mut counts = [0u32; 256];
    let mut total = 0u32;
    for l in labels {
        counts[l as usize] += 1;
        total += 1;
    }
    let (best, votes) = counts[..UNLABELED as usize]
        .iter()
        .enumerate()
        .fold((UNLABELED as usize, 0u32), |acc, (l, &c)| if c > acc.1 { (l, c) } else { acc });
    if votes == 0 {
        (UNLABELED, 0.0)
    } else {
        (best as u8, votes as f32 / total as f32)
    }
}

/// Labels at the network's resolution, sampled in original-image coordinates.
#[derive(Clone, Debug)]
pub struct LabelMap {
    pub width: usize,
    pub height: usize,
    pub labels: Vec<u8>,
    /// Original pixels per label-map pixel.
    scale_x: f32,
    scale_y: f32,
}

impl LabelMap {
    /// The label at original-image pixel (x, y) (nearest neighbour).
    pub fn label_at(&self, x: f32, y: f32) -> u8 {
        let mx = ((x + 0.5) / self.scale_x - 0.5).round();
        let my = ((y + 0.5) / self.scale_y - 0.5).round();
        if !(mx >= 0.0 && my >= 0.0) {
            return UNLABELED;
        }
        let (mx, my) = (mx as usize, my as usize);
        if mx >= self.width || my >= self.height {
            return UNLABELED;
        }
        self.labels[my * self.width + mx]
    }

    /// The labels resampled to the original image size (nearest neighbour), row-major.
    pub fn at_image_resolution(&self, width: u32, height: u32) -> Vec<u8> {
        let mut out = Vec::with_capacity((width * height) as usize);
        for y in 0..height {
            for x in 0..width {
                out.push(self.label_at(x as f32, y as f32));
            }
        }
        out
    }

    /// Fraction of the original-image rectangle [x0,x1) x [y0,y1) (fractions of width and
    /// height) that carries `label`.
    pub fn fraction_in(&self, label: u8, x0: f32, x1: f32, y0: f32, y1: f32) -> f32 {
        let (xa, xb) = ((x0 * self.width as f32) as usize, (x1 * self.width as f32) as usize);
        let (ya, yb) = ((y0 * self.height as f32) as usize, (y1 * self.height as f32) as usize);
        let mut hits = 0usize;
        let mut total = 0usize;
        for y in ya..yb.min(self.height) {
            for x in xa..xb.min(self.width) {
                total += 1;
                hits += (self.labels[y * self.width + x] == label) as usize;
            }
        }
        if total == 0 {
            0.0
        } else {
            hits as f32 / total as f32
        }
    }
}

pub struct Segmenter {
    model: OnnxModel,
    pub labels: LabelSet,
    max_image_size: u32,
}

impl Segmenter {
    /// The first segmentation model of the catalog, or the one named.
    pub fn from_catalog(catalog: &ModelCatalog, name: Option<&str>, max_image_size: u32) -> Result<Option<Self>> {
        let spec = match name {
            Some(n) => Some(catalog.get(n).filter(|m| m.task == Task::SemanticSegmentation).ok_or_else(|| {
                Error::Invalid(format!("no semantic_segmentation model named '{n}' in {}", catalog.manifest_path.display()))
            })?),
            None => catalog.by_task(Task::SemanticSegmentation).next(),
        };
        spec.map(|s| Self::load(catalog, s, max_image_size)).transpose()
    }

    pub fn load(catalog: &ModelCatalog, spec: &ModelSpec, max_image_size: u32) -> Result<Self> {
        let model = OnnxModel::load(catalog, spec)?;
        if model.outputs.len() != 1 {
            return Err(model.contract(format!("a segmentation model has one output (logits), found {}", model.outputs.len())));
        }
        let out = &model.outputs[0];
        if out.shape.len() != 4 {
            return Err(model.contract(format!("logits '{}' have shape {:?}; expected [1, classes, H, W]", out.name, out.shape)));
        }
        if out.shape[1] != -1 && out.shape[1] as usize != spec.labels.len() {
            return Err(model.contract(format!(
                "logits have {} channels but the manifest lists {} labels",
                out.shape[1],
                spec.labels.len()
            )));
        }
        if spec.labels.len() >= UNLABELED as usize {
            return Err(model.contract("at most 254 labels are supported".into()));
        }
        Ok(Segmenter { labels: LabelSet::from_spec(spec), model, max_image_size })
    }

    pub fn sha256(&self) -> &str {
        &self.model.sha256
    }

    pub fn name(&self) -> &str {
        self.model.name()
    }

    /// Per-pixel labels (argmax over the class logits).
    pub fn segment(&self, image: &RgbImage) -> Result<LabelMap> {
        let resized: Resized = match self.model.spec.fixed_size {
            Some([h, w]) => crate::image::resize_exact(image, w, h),
            None => resize_to_longest_side(image, self.max_image_size),
        };
        let (w, h) = (resized.image.width() as usize, resized.image.height() as usize);
        let input = to_network_input(&resized.image, self.model.spec.size_multiple.unwrap_or(1));
        let labels = self.model.run(&input, |out| {
            let logits = out.single()?;
            let s = logits.shape();
            if s.len() != 4 || s[1] != self.labels.names.len() || s[2] < h || s[3] < w {
                return Err(self.model.contract(format!("logits of shape {s:?} do not cover the {h}x{w} input")));
            }
            let (c, mh, mw) = (s[1], s[2], s[3]);
            let data = logits
                .as_slice()
                .ok_or_else(|| self.model.contract("logits are not a contiguous tensor".into()))?;
            let plane = mh * mw;
            let mut best_v = vec![f32::NEG_INFINITY; w * h];
            let mut labels = vec![0u8; w * h];
            // Channel-outer loop: each pass streams one contiguous logit plane.
            for k in 0..c {
                let channel = &data[k * plane..(k + 1) * plane];
                for y in 0..h {
                    let row = &channel[y * mw..y * mw + w];
                    for (x, &v) in row.iter().enumerate() {
                        let i = y * w + x;
                        if v > best_v[i] {
                            best_v[i] = v;
                            labels[i] = k as u8;
                        }
                    }
                }
            }
            Ok(labels)
        })?;
        Ok(LabelMap { width: w, height: h, labels, scale_x: resized.scale_x, scale_y: resized.scale_y })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn majority_vote_counts_shares_and_ties() {
        assert_eq!(majority_label([2, 2, 5, UNLABELED]), (2, 0.5));
        assert_eq!(majority_label([7, 3]), (3, 0.5));
        assert_eq!(majority_label([UNLABELED, UNLABELED]), (UNLABELED, 0.0));
        assert_eq!(majority_label(std::iter::empty()), (UNLABELED, 0.0));
    }
}
