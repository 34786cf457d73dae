//! Semantic segmentation: a per-pixel class label for an image, with the label names and
//! the dynamic classes (people, vehicles) from the model manifest. The paper uses
//! DeepLabv3+; any segmentation network that honours the manifest contract plugs in.


use crate::image::ImageSizes;
use crate::model_runtime::{ModelCatalog, ModelSpec, Precision, Task, TaskNetwork};
use crate::Result;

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

    /// The colour `label` is drawn in ([`label_colour`]); grey for none.
    pub fn colour(&self, label: u8) -> [u8; 3] {
        self.names.get(label as usize).map_or([160, 160, 160], |n| label_colour(n))
    }
}

/// The colour a class is drawn in: the Cityscapes palette for its class names (those of
/// the toolkit's segmentation model), so that pictures read like the benchmark's; for any
/// other name a colour of its own, derived from the name so that it never changes.
pub fn label_colour(name: &str) -> [u8; 3] {
    const CITYSCAPES: [(&str, [u8; 3]); 19] = [
        ("road", [128, 64, 128]),
        ("sidewalk", [244, 35, 232]),
        ("building", [70, 70, 70]),
        ("wall", [102, 102, 156]),
        ("fence", [190, 153, 153]),
        ("pole", [153, 153, 153]),
        ("traffic light", [250, 170, 30]),
        ("traffic sign", [220, 220, 0]),
        ("vegetation", [107, 142, 35]),
        ("terrain", [152, 251, 152]),
        ("sky", [70, 130, 180]),
        ("person", [220, 20, 60]),
        ("rider", [255, 0, 0]),
        ("car", [0, 0, 142]),
        ("truck", [0, 0, 70]),
        ("bus", [0, 60, 100]),
        ("train", [0, 80, 100]),
        ("motorcycle", [0, 0, 230]),
        ("bicycle", [119, 11, 32]),
    ];
    if let Some((_, c)) = CITYSCAPES.iter().find(|(n, _)| *n == name) {
        return *c;
    }
    let hash = name.bytes().fold(0x811c_9dc5_u32, |h, b| (h ^ b as u32).wrapping_mul(0x0100_0193));
    [64 + (hash & 0x7f) as u8, 64 + ((hash >> 8) & 0x7f) as u8, 64 + ((hash >> 16) & 0x7f) as u8]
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
    network: TaskNetwork,
    pub labels: LabelSet,
}

impl Segmenter {
    /// The semantic segmentation model named `name`, else the manifest's first one.
    pub fn from_catalog(catalog: &ModelCatalog, name: Option<&str>, max_image_size: u32, precision: Precision) -> Result<Option<Self>> {
        TaskNetwork::from_catalog(catalog, Task::SemanticSegmentation, name, max_image_size, precision, 1)?.map(Self::new).transpose()
    }

    fn new(network: TaskNetwork) -> Result<Self> {
        let (model, spec) = (&network.model, &network.model.spec);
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
        Ok(Segmenter { labels: LabelSet::from_spec(spec), network })
    }

    pub fn network(&self) -> &TaskNetwork {
        &self.network
    }

    /// Per-pixel labels (argmax over the class logits).
    pub fn segment(&self, image: &ImageSizes) -> Result<LabelMap> {
        let (resized, input) = self.network.prepare(image);
        let (w, h) = (resized.image.width() as usize, resized.image.height() as usize);
        let model = &self.network.model;
        let labels = model.run(&input, |out| {
            let logits = out.single()?;
            let s = logits.shape();
            if s.len() != 4 || s[1] != self.labels.names.len() || s[2] < h || s[3] < w {
                return Err(model.contract(format!("logits of shape {s:?} do not cover the {h}x{w} input")));
            }
            let data = logits.as_slice().ok_or_else(|| model.contract("logits are not a contiguous tensor".into()))?;
            Ok(argmax_labels(data, s[1], s[2], s[3], w, h))
        })?;
        Ok(LabelMap { width: w, height: h, labels, scale_x: resized.scale_x, scale_y: resized.scale_y })
    }
}

/// The argmax class of each pixel of the `w` x `h` top-left window of `c` logit planes of
/// `mh` x `mw`.
fn argmax_labels(data: &[f32], c: usize, mh: usize, mw: usize, w: usize, h: usize) -> Vec<u8> {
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
    labels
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
