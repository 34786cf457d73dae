//! Learned extractors that are ONNX networks: most give a score map and a descriptor map
//! per image (dense), ALIKED the keypoints themselves.
//!
//! Five decoders cover the common exports:
//! - R2D2: `descriptors [1,D,H,W]`, `reliability [1,1,H,W]`, `repeatability [1,1,H,W]` at full
//!   resolution, run on an image pyramid (factor 2^(1/4)), 3x3 NMS on repeatability.
//! - DISK: `descriptors [1,D,H,W]`, `heatmap [1,1,H,W]`, 5x5 NMS, logits > 0.
//! - XFeat: `descriptors [1,D,H/8,W/8]`, `heatmap [1,1,H,W]`, `reliability [1,1,H/8,W/8]`
//!   ([`super::xfeat`]).
//! - SuperPoint: `logits [1,65,H/8,W/8]` (64 cell positions + dustbin) and a coarse
//!   `descriptors [1,D,H/8,W/8]` map, 9x9 NMS on the softmaxed heatmap.
//! - ALIKED: `keypoints [K,2]`, `scores [K]`, `descriptors [K,D]`, ranked, sub-pixel
//!   ([`super::aliked`]).
//!
//! Graph shapes are mostly symbolic, so a model is also run once on a small probe image
//! when it loads ([`DenseExtractor::load`]): an output that does not fit the decoder (a
//! missing name, another channel count, another resolution against the input) is refused
//! then, naming the model, the output and both shapes, before any image is processed.

use ndarray::ArrayViewD;

use super::featuremetric::sample_patch;
use super::nms::{local_maxima, refine_peak};
use super::{aliked, xfeat};
use super::{l2_normalize_rows, top_k_by, ExtractionConfig, FeatureSet, Keypoint, LocalFeatureExtractor, ENHANCED_SUFFIX};
use crate::image::{fit_longest_side, sample_bilinear, to_network_input, ImageSizes, Resized};
use crate::model_runtime::{ModelCatalog, ModelSpec, OnnxModel};
use crate::{Error, Result};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DenseDecoder {
    R2d2,
    Disk,
    XFeat,
    SuperPoint,
    Aliked,
}

impl DenseDecoder {
    pub fn as_str(self) -> &'static str {
        match self {
            DenseDecoder::R2d2 => "r2d2",
            DenseDecoder::Disk => "disk",
            DenseDecoder::XFeat => "xfeat",
            DenseDecoder::SuperPoint => "superpoint",
            DenseDecoder::Aliked => "aliked",
        }
    }

    /// The input size a network of this decoder needs at least a multiple of.
    fn natural_multiple(self) -> u32 {
        match self {
            DenseDecoder::SuperPoint => SUPERPOINT_CELL as u32,
            DenseDecoder::XFeat => xfeat::SIZE_MULTIPLE,
            DenseDecoder::Aliked => aliked::SIZE_MULTIPLE,
            _ => 1,
        }
    }
}

/// The probe image's size before rounding up to the model's multiple: small, and not
/// square, so that exchanged height and width show.
const PROBE_WIDTH: u32 = 96;
const PROBE_HEIGHT: u32 = 64;

/// An output dimension the graph decides ([`DenseExtractor::expected_outputs`]).
const ANY: usize = usize::MAX;

/// SuperPoint's cell size and detection settings (as in the reference implementation).
const SUPERPOINT_CELL: usize = 8;
const SUPERPOINT_NMS_RADIUS: usize = 4;
const SUPERPOINT_THRESHOLD: f32 = 0.005;
const SUPERPOINT_BORDER: usize = 4;

/// The decoder a manifest entry asks for, or, when it names none, the one its name implies.
/// (The graph's outputs decide for unnamed models in [`DenseExtractor::load`].)
pub fn decoder_of(spec: &ModelSpec) -> Option<DenseDecoder> {
    let key = spec.decoder.as_deref().unwrap_or(&spec.name).to_ascii_lowercase();
    if key.starts_with("r2d2") {
        Some(DenseDecoder::R2d2)
    } else if key.starts_with("disk") {
        Some(DenseDecoder::Disk)
    } else if key.starts_with("xfeat") {
        Some(DenseDecoder::XFeat)
    } else if key.starts_with("superpoint") {
        Some(DenseDecoder::SuperPoint)
    } else if key.starts_with("aliked") {
        Some(DenseDecoder::Aliked)
    } else {
        None
    }
}

fn decoder_from_outputs(model: &OnnxModel) -> Option<DenseDecoder> {
    let has = |role: &str| model.output_info(role).is_some();
    if has("keypoints") && has("scores") && has("descriptors") {
        Some(DenseDecoder::Aliked)
    } else if has("descriptors") && has("reliability") && has("repeatability") {
        Some(DenseDecoder::R2d2)
    } else if has("descriptors") && has("heatmap") && has("reliability") {
        Some(DenseDecoder::XFeat)
    } else if has("descriptors") && has("heatmap") {
        Some(DenseDecoder::Disk)
    } else if model.outputs.iter().any(|o| o.shape.len() == 4 && o.shape[1] == 65) {
        Some(DenseDecoder::SuperPoint)
    } else {
        None
    }
}

pub struct DenseExtractor {
    name: String,
    model: OnnxModel,
    decoder: DenseDecoder,
    /// Paper Eq. 2: multiply each descriptor by its keypoint score.
    enhanced: bool,
    config: ExtractionConfig,
    dim: usize,
    /// SuperPoint graph output names (logits, descriptors), resolved at load.
    superpoint_outputs: Option<(String, String)>,
}

impl DenseExtractor {
    pub fn load(catalog: &ModelCatalog, spec: &ModelSpec, enhanced: bool, config: ExtractionConfig) -> Result<Self> {
        let model = OnnxModel::load(catalog, spec)?;
        let decoder = match spec.decoder.as_deref() {
            Some(_) => decoder_of(spec).ok_or_else(|| {
                model.contract(format!("unknown decoder '{}' (use r2d2, disk, xfeat, superpoint or aliked)", spec.decoder.as_deref().unwrap_or("")))
            })?,
            None => decoder_from_outputs(&model).or_else(|| decoder_of(spec)).ok_or_else(|| {
                let outs: Vec<String> = model.outputs.iter().map(|o| format!("{} {:?}", o.name, o.shape)).collect();
                model.contract(format!(
                    "outputs {outs:?} fit no local-feature decoder: R2D2 needs descriptors+reliability+repeatability, DISK descriptors+heatmap, XFeat descriptors+heatmap+reliability, SuperPoint a 65-channel logits map and a descriptor map, ALIKED keypoints+scores+descriptors"
                ))
            })?,
        };
        if enhanced && decoder != DenseDecoder::R2d2 {
            return Err(model.contract("the enhanced descriptor (Eq. 2) is defined for R2D2-type models only".into()));
        }
        let mut superpoint_outputs = None;
        let dim = match decoder {
            DenseDecoder::R2d2 => {
                let d = model.require_output("descriptors", 4)?.shape[1];
                for role in ["reliability", "repeatability"] {
                    let s = &model.require_output(role, 4)?.shape;
                    if s[1] != 1 && s[1] != -1 {
                        return Err(model.contract(format!("output '{role}' must have one channel, has shape {s:?}")));
                    }
                }
                d
            }
            DenseDecoder::Disk => {
                let d = model.require_output("descriptors", 4)?.shape[1];
                model.require_output("heatmap", 4)?;
                d
            }
            DenseDecoder::XFeat => {
                let d = model.require_output("descriptors", 4)?.shape[1];
                model.require_output("heatmap", 4)?;
                model.require_output("reliability", 4)?;
                d
            }
            DenseDecoder::SuperPoint => {
                let logits = match spec.outputs.get("logits") {
                    Some(n) => model.require_output(n, 4)?.clone(),
                    None => model
                        .outputs
                        .iter()
                        .find(|o| o.shape.len() == 4 && o.shape[1] == 65)
                        .cloned()
                        .ok_or_else(|| model.contract("no 65-channel cell-logits output".into()))?,
                };
                if logits.shape[1] != 65 {
                    return Err(model.contract(format!("SuperPoint logits '{}' must have 65 channels, has {:?}", logits.name, logits.shape)));
                }
                let desc = match spec.outputs.get("descriptors") {
                    Some(n) => model.require_output(n, 4)?.clone(),
                    None => model
                        .outputs
                        .iter()
                        .find(|o| o.name != logits.name && o.shape.len() == 4)
                        .cloned()
                        .ok_or_else(|| model.contract("no coarse descriptor output beside the logits".into()))?,
                };
                superpoint_outputs = Some((logits.name.clone(), desc.name.clone()));
                desc.shape[1]
            }
            DenseDecoder::Aliked => {
                model.require_output("keypoints", 2)?;
                model.require_output("scores", 1)?;
                model.require_output("descriptors", 2)?.shape[1]
            }
        };
        if dim <= 0 {
            return Err(model.contract("descriptor dimension must be fixed in the graph".into()));
        }
        let family = spec.family_name();
        let name = if enhanced { format!("{family}{ENHANCED_SUFFIX}") } else { family.to_string() };
        let extractor = DenseExtractor { name, model, decoder, enhanced, config, dim: dim as usize, superpoint_outputs };
        extractor.check_output_layout()?;
        Ok(extractor)
    }

    /// The outputs' layout as the decoder reads it, as (role, graph output name, shape)
    /// for an `h` x `w` input; `D` is the descriptor dimension. ALIKED's keypoint count K
    /// is the graph's, whatever it is ([`ANY`]), and the same in its three outputs.
    fn expected_outputs(&self, h: usize, w: usize) -> Vec<(&'static str, String, Vec<usize>)> {
        let name = |role: &str| self.model.spec.output_name(role).to_string();
        let (d, c) = (self.dim, SUPERPOINT_CELL);
        debug_assert_eq!(c, xfeat::STRIDE);
        let shapes = match self.decoder {
            DenseDecoder::R2d2 => vec![
                ("descriptors", name("descriptors"), [1, d, h, w]),
                ("reliability", name("reliability"), [1, 1, h, w]),
                ("repeatability", name("repeatability"), [1, 1, h, w]),
            ],
            DenseDecoder::Disk => vec![("descriptors", name("descriptors"), [1, d, h, w]), ("heatmap", name("heatmap"), [1, 1, h, w])],
            DenseDecoder::XFeat => vec![
                ("descriptors", name("descriptors"), [1, d, h / c, w / c]),
                ("heatmap", name("heatmap"), [1, 1, h, w]),
                ("reliability", name("reliability"), [1, 1, h / c, w / c]),
            ],
            DenseDecoder::SuperPoint => {
                let (logits, desc) = self.superpoint_outputs.clone().unwrap_or_default();
                vec![("logits", logits, [1, 65, h / c, w / c]), ("descriptors", desc, [1, d, h / c, w / c])]
            }
            DenseDecoder::Aliked => {
                return vec![
                    ("keypoints", name("keypoints"), vec![ANY, 2]),
                    ("scores", name("scores"), vec![ANY]),
                    ("descriptors", name("descriptors"), vec![ANY, d]),
                ]
            }
        };
        shapes.into_iter().map(|(role, output, shape)| (role, output, shape.to_vec())).collect()
    }

    /// Runs the network once on a small grey probe image and checks every output the
    /// decoder reads against the shape it needs (see the module documentation).
    fn check_output_layout(&self) -> Result<()> {
        let m = self.size_multiple().max(1);
        let (w, h) = (PROBE_WIDTH.div_ceil(m) * m, PROBE_HEIGHT.div_ceil(m) * m);
        let probe = ::image::RgbImage::from_pixel(w, h, ::image::Rgb([128, 128, 128]));
        let input = to_network_input(&probe, m);
        let (_, _, ph, pw) = input.dim();
        let decoder = self.decoder.as_str();
        self.model.run(&input, |out| {
            let mut count = None;
            for (role, output, mut want) in self.expected_outputs(ph, pw) {
                let got = out.get(&output).map_err(|_| {
                    let names: Vec<&str> = self.model.outputs.iter().map(|o| o.name.as_str()).collect();
                    self.model.contract(format!("the {decoder} decoder reads an output '{output}' ({role}), but the graph has {names:?}"))
                })?;
                if want.first() == Some(&ANY) {
                    want[0] = *count.get_or_insert(got.shape().first().copied().unwrap_or(0));
                }
                if got.shape() != want {
                    return Err(self.model.contract(format!(
                        "output '{output}' has shape {:?} for a {ph}x{pw} probe input; the {decoder} decoder needs {want:?}{} (is `decoder` in the manifest right?)",
                        got.shape(),
                        match self.decoder {
                            DenseDecoder::XFeat | DenseDecoder::SuperPoint if role != "heatmap" => " (a grid of stride 8)",
                            DenseDecoder::Aliked => " (one row per keypoint, as many rows in each output)",
                            _ => " (at the input's resolution)",
                        }
                    )));
                }
            }
            Ok(())
        })
    }

    /// The reading of s in d' = d x s (Eq. 2), for enhanced extractors: it changes the descriptors.
    fn enhancement(&self) -> String {
        if !self.enhanced {
            return String::new();
        }
        let c = &self.config;
        format!(":{:?}{}", c.descriptor_score, if c.descriptor_score_rescaled { ":rescaled" } else { "" })
    }

    pub fn decoder(&self) -> DenseDecoder {
        self.decoder
    }

    /// Whether it keeps descriptor patches: when [`ExtractionConfig::descriptor_patches`]
    /// asks, for R2D2 and DISK, whose descriptor maps are at the resolution they detect at
    /// (XFeat's and SuperPoint's grids are 8 pixels apart, too coarse for a patch one
    /// pixel across; ALIKED gives no map). The fingerprint and the sampling both ask here, so they agree.
    fn keeps_patches(&self) -> bool {
        self.config.descriptor_patches && matches!(self.decoder, DenseDecoder::R2d2 | DenseDecoder::Disk)
    }

    fn size_multiple(&self) -> u32 {
        self.model.spec.size_multiple.unwrap_or(self.decoder.natural_multiple())
    }

    /// Pyramid of scales for R2D2: 1, 1 / step, 1 / step^2, ... down to `min_pyramid_scale`.
    fn pyramid_scales(&self) -> Vec<f32> {
        let factor = self.config.pyramid_step.max(1.01);
        let mut scales = vec![];
        let mut s = 1.0f32;
        while s + 1e-3 >= self.config.min_pyramid_scale {
            scales.push(s);
            s /= factor;
        }
        scales
    }

    fn extract_r2d2(&self, image: &ImageSizes) -> Result<FeatureSet> {
        let original = image.original();
        let (bw, bh) = fit_longest_side(original.width(), original.height(), self.config.max_image_size);
        let mut candidates: Vec<Candidate> = Vec::new();
        for s in self.pyramid_scales() {
            let lw = ((bw as f32 * s).round() as u32).max(16);
            let lh = ((bh as f32 * s).round() as u32).max(16);
            let level = image.exact(lw, lh);
            let input = to_network_input(&level.image, self.size_multiple());
            let found = self.model.run(&input, |out| {
                let desc = out.get("descriptors")?;
                let patches = self.patch_sampler(&desc);
                let rel = out.get("reliability")?;
                let rep = out.get("repeatability")?;
                let (rel, rep) = (plane(&rel, &self.model)?, plane(&rep, &self.model)?);
                let width = rep.1;
                let peaks = local_maxima(rep.0, width, lw as usize, lh as usize, 1, self.config.repeatability_threshold);
                let mut found = Vec::with_capacity(peaks.len());
                for (x, y, repeatability) in peaks {
                    let reliability = rel.0[y * width + x];
                    if reliability < self.config.reliability_threshold {
                        continue;
                    }
                    let (dx, dy) = if self.config.subpixel { refine_peak(rep.0, width, lw as usize, lh as usize, x, y) } else { (0.0, 0.0) };
                    let (ox, oy) = level.to_original(x as f32 + dx, y as f32 + dy);
                    let kp = Keypoint {
                        x: ox,
                        y: oy,
                        scale: level.scale_x,
                        score: reliability * repeatability,
                        reliability,
                        repeatability,
                    };
                    let patch = patches.as_ref().map_or_else(Vec::new, |p| p.around(x as f32 + dx, y as f32 + dy));
                    found.push((kp, descriptor_at(&desc, x, y), patch));
                }
                Ok(found)
            })?;
            candidates.extend(found);
        }
        top_k_by(&mut candidates, self.config.max_keypoints, |c| c.0.score);
        Ok(self.finish(candidates))
    }

    fn extract_disk(&self, image: &ImageSizes) -> Result<FeatureSet> {
        let base = image.longest_side(self.config.max_image_size);
        let (bw, bh) = base.image.dimensions();
        let input = to_network_input(&base.image, self.size_multiple());
        let mut candidates = self.model.run(&input, |out| {
            let desc = out.get("descriptors")?;
            let patches = self.patch_sampler(&desc);
            let heat = out.get("heatmap")?;
            let (heat, width) = plane(&heat, &self.model)?;
            let peaks = local_maxima(heat, width, bw as usize, bh as usize, 2, f32::MIN_POSITIVE);
            let mut peaks: Vec<_> = peaks.into_iter().filter(|p| p.2 > 0.0).collect();
            top_k_by(&mut peaks, self.config.max_keypoints, |p| p.2);
            Ok(peaks
                .into_iter()
                .map(|(x, y, v)| {
                    let (dx, dy) = if self.config.subpixel { refine_peak(heat, width, bw as usize, bh as usize, x, y) } else { (0.0, 0.0) };
                    let patch = patches.as_ref().map_or_else(Vec::new, |p| p.around(x as f32 + dx, y as f32 + dy));
                    (keypoint(&base, x as f32 + dx, y as f32 + dy, v), descriptor_at(&desc, x, y), patch)
                })
                .collect::<Vec<_>>())
        })?;
        top_k_by(&mut candidates, self.config.max_keypoints, |c| c.0.score);
        Ok(self.finish(candidates))
    }

    fn extract_xfeat(&self, image: &ImageSizes) -> Result<FeatureSet> {
        // XFeat describes every image at a longest side of `max_image_size`, enlarging
        // smaller ones (bilinear, as `classic` doubles small images): its stride-8
        // descriptor grid is coarse on a small image. On the synthetic street (640x480,
        // fast profile, one seed): at 640 px 62.5 / 87.5 % of the queries within
        // (0.05 m, 0.5 deg) / (0.25 m, 2 deg), median 0.076 m; enlarged 1.5x 87.5 / 87.5 %,
        // 0.021 m; 2x 87.5 / 100 %, 0.0097 m (r2d2+disk at 640 px: 87.5 / 100 %, 0.018 m).
        let base = image.scaled_longest_side(self.config.max_image_size);
        let (bw, bh) = (base.image.width() as usize, base.image.height() as usize);
        let input = to_network_input(&base.image, self.size_multiple());
        let (_, _, ph, pw) = input.dim();
        let candidates = self.model.run(&input, |out| {
            let (desc, heat, rel) = (out.get("descriptors")?, out.get("heatmap")?, out.get("reliability")?);
            let (desc_data, rel_data): (Vec<f32>, Vec<f32>) = (desc.iter().copied().collect(), rel.iter().copied().collect());
            let (heat, width) = plane(&heat, &self.model)?;
            let (dd, dh, dw) = (desc.shape()[1], desc.shape()[2], desc.shape()[3]);
            let (rh, rw) = (rel.shape()[2], rel.shape()[3]);
            if width != pw || dh * xfeat::STRIDE != ph || dw * xfeat::STRIDE != pw || (rh, rw) != (dh, dw) {
                return Err(self.model.contract(format!(
                    "for a {ph}x{pw} input, heatmap is {:?}, descriptors {:?} and reliability {:?}; XFeat needs the heatmap at the input's resolution and both grids at 1/8 of it",
                    out.get("heatmap")?.shape(),
                    desc.shape(),
                    rel.shape()
                )));
            }
            let found = xfeat::decode(
                xfeat::Grid { data: heat, channels: 1, height: ph, width: pw },
                (bw, bh),
                xfeat::Grid { data: &desc_data, channels: dd, height: dh, width: dw },
                xfeat::Grid { data: &rel_data, channels: 1, height: rh, width: rw },
                self.config.max_keypoints,
                self.config.subpixel,
            );
            Ok(found
                .into_iter()
                .map(|(k, d)| {
                    let (x, y) = base.to_original(k.x, k.y);
                    (Keypoint { x, y, scale: base.scale_x, ..k }, d, Vec::new())
                })
                .collect::<Vec<_>>())
        })?;
        Ok(self.finish(candidates))
    }

    fn extract_superpoint(&self, image: &ImageSizes) -> Result<FeatureSet> {
        let (logits_name, desc_name) = self.superpoint_outputs.clone().unwrap_or_default();
        let base = image.longest_side(self.config.max_image_size);
        let (bw, bh) = (base.image.width() as usize, base.image.height() as usize);
        let input = to_network_input(&base.image, self.size_multiple());
        let (_, _, ph, pw) = input.dim();
        let candidates = self.model.run(&input, |out| {
            let logits = out.get(&logits_name)?;
            let desc = out.get(&desc_name)?;
            let (hc, wc) = (logits.shape()[2], logits.shape()[3]);
            if hc * SUPERPOINT_CELL != ph || wc * SUPERPOINT_CELL != pw {
                return Err(self.model.contract(format!(
                    "SuperPoint logits are {hc}x{wc} cells for a {ph}x{pw} input; expected cells of {SUPERPOINT_CELL} pixels"
                )));
            }
            // Softmax over the 65 channels of each cell, dustbin dropped, cells unfolded to pixels.
            let mut heat = vec![0f32; ph * pw];
            for cy in 0..hc {
                for cx in 0..wc {
                    let maxv = (0..65).map(|c| logits[[0, c, cy, cx]]).fold(f32::NEG_INFINITY, f32::max);
                    let denom: f32 = (0..65).map(|c| (logits[[0, c, cy, cx]] - maxv).exp()).sum();
                    for c in 0..64 {
                        let (dy, dx) = (c / SUPERPOINT_CELL, c % SUPERPOINT_CELL);
                        heat[(cy * SUPERPOINT_CELL + dy) * pw + cx * SUPERPOINT_CELL + dx] =
                            (logits[[0, c, cy, cx]] - maxv).exp() / denom;
                    }
                }
            }
            let mut peaks: Vec<_> = local_maxima(&heat, pw, bw, bh, SUPERPOINT_NMS_RADIUS, SUPERPOINT_THRESHOLD)
                .into_iter()
                .filter(|&(x, y, _)| {
                    x >= SUPERPOINT_BORDER && y >= SUPERPOINT_BORDER && x + SUPERPOINT_BORDER < bw && y + SUPERPOINT_BORDER < bh
                })
                .collect();
            top_k_by(&mut peaks, self.config.max_keypoints, |p| p.2);
            let (dd, dh, dw) = (desc.shape()[1], desc.shape()[2], desc.shape()[3]);
            let planes: Vec<Vec<f32>> =
                (0..dd).map(|c| desc.slice(ndarray::s![0, c, .., ..]).iter().copied().collect()).collect();
            Ok(peaks
                .into_iter()
                .map(|(x, y, v)| {
                    // Descriptor cells are centred on 8x8 pixel blocks.
                    let (fx, fy) = ((x as f32 + 0.5) / SUPERPOINT_CELL as f32 - 0.5, (y as f32 + 0.5) / SUPERPOINT_CELL as f32 - 0.5);
                    let d: Vec<f32> = planes.iter().map(|p| sample_bilinear(p, dw, dh, fx, fy)).collect();
                    (keypoint(&base, x as f32, y as f32, v), d, Vec::new())
                })
                .collect::<Vec<_>>())
        })?;
        Ok(self.finish(candidates))
    }

    fn extract_aliked(&self, image: &ImageSizes) -> Result<FeatureSet> {
        // ALIKED describes every image at a longest side of `max_image_size`, enlarging
        // smaller ones as XFeat does: on the synthetic street (640x480, 8 queries, 3 seeds,
        // aliked-n16 at 1024) as they are 87.5 % of the queries within (0.05 m, 0.5 deg),
        // median 0.0149 [0.0145-0.0152] m; enlarged to 1024 px 100 %, 0.0079 [0.0078-0.0079] m
        // (1280 px: 100 %, 0.0081 m). Its 5x5 peaks and soft-argmax are in input pixels, so
        // a small image has few keypoints and coarse ones.
        let base = image.scaled_longest_side(self.config.max_image_size);
        let (bw, bh) = (base.image.width() as usize, base.image.height() as usize);
        let input = to_network_input(&base.image, self.size_multiple());
        let candidates = self.model.run(&input, |out| {
            let (kp, scores, desc) = (out.get("keypoints")?, out.get("scores")?, out.get("descriptors")?);
            let count = scores.len();
            if kp.shape() != [count, 2] || desc.shape() != [count, self.dim] {
                return Err(self.model.contract(format!(
                    "keypoints {:?}, scores {:?} and descriptors {:?}: ALIKED needs [K,2], [K] and [K,{}]",
                    kp.shape(),
                    scores.shape(),
                    desc.shape(),
                    self.dim
                )));
            }
            let contiguous = |t: &ArrayViewD<'_, f32>| t.as_standard_layout().iter().copied().collect::<Vec<f32>>();
            let found = aliked::decode(&contiguous(&kp), &contiguous(&scores), &contiguous(&desc), self.dim, (bw, bh), self.config.max_keypoints);
            Ok(found.into_iter().map(|(k, d)| (keypoint(&base, k.x, k.y, k.score), d, Vec::new())).collect::<Vec<_>>())
        })?;
        Ok(self.finish(candidates))
    }

    /// The sampler of descriptor patches on a [1,D,H,W] descriptor map, when it keeps
    /// them ([`Self::keeps_patches`]).
    fn patch_sampler<'a>(&self, desc: &'a ArrayViewD<'a, f32>) -> Option<PatchSampler<'a>> {
        self.keeps_patches().then(|| PatchSampler { map: desc.as_standard_layout(), dim: desc.shape()[1], height: desc.shape()[2], width: desc.shape()[3] })
    }

    /// Normalises descriptors and, for the enhanced descriptor, applies d' = d x s (Eq. 2).
    /// Patches stay as the network gave them: the refinement compares directions.
    fn finish(&self, candidates: Vec<Candidate>) -> FeatureSet {
        let mut set = FeatureSet::new(&self.name, self.dim);
        set.keypoints.reserve(candidates.len());
        set.descriptors.reserve(candidates.len() * self.dim);
        let with_patches = candidates.iter().all(|c| !c.2.is_empty()) && !candidates.is_empty();
        for (k, d, patch) in candidates {
            set.keypoints.push(k);
            set.descriptors.extend_from_slice(&d);
            if with_patches {
                set.patches.extend_from_slice(&patch);
            }
        }
        l2_normalize_rows(&mut set.descriptors, self.dim);
        if self.enhanced {
            super::enhance_descriptors(&mut set, &self.config);
        }
        set
    }
}

/// A detection before the keypoint budget: the keypoint, its descriptor and its
/// descriptor patch (empty unless asked for).
type Candidate = (Keypoint, Vec<f32>, Vec<f32>);

/// Bilinear samples of a [1,D,H,W] descriptor map, for descriptor patches.
struct PatchSampler<'a> {
    map: ndarray::CowArray<'a, f32, ndarray::IxDyn>,
    dim: usize,
    height: usize,
    width: usize,
}

impl PatchSampler<'_> {
    /// The patch around (x, y), in the map's pixels ([`FeatureSet::patches`]).
    fn around(&self, x: f32, y: f32) -> Vec<f32> {
        let data = self.map.as_slice().unwrap_or(&[]);
        let plane = self.height * self.width;
        sample_patch(self.dim, x, y, |sx, sy, out| {
            for (c, v) in out.iter_mut().enumerate() {
                *v = data.get(c * plane..(c + 1) * plane).map_or(0.0, |p| sample_bilinear(p, self.width, self.height, sx, sy));
            }
        })
    }
}

fn keypoint(base: &Resized, x: f32, y: f32, score: f32) -> Keypoint {
    let (ox, oy) = base.to_original(x, y);
    Keypoint { x: ox, y: oy, scale: base.scale_x, score, reliability: 1.0, repeatability: score }
}

/// The single channel of a [1,1,H,W] output as a row-major slice and its width.
fn plane<'a>(t: &'a ArrayViewD<'_, f32>, model: &OnnxModel) -> Result<(&'a [f32], usize)> {
    let s = t.shape();
    if s.len() != 4 || s[0] != 1 || s[1] != 1 {
        return Err(model.contract(format!("expected a [1,1,H,W] map, got {s:?}")));
    }
    let width = s[3];
    let slice = t.as_slice().ok_or_else(|| Error::Invalid(format!("model '{}': output is not contiguous", model.name())))?;
    Ok((slice, width))
}

/// The descriptor column at pixel (x, y) of a [1,D,H,W] map.
fn descriptor_at(desc: &ArrayViewD<'_, f32>, x: usize, y: usize) -> Vec<f32> {
    let d = desc.shape()[1];
    (0..d).map(|c| desc[[0, c, y, x]]).collect()
}

impl LocalFeatureExtractor for DenseExtractor {
    fn name(&self) -> &str {
        &self.name
    }

    fn descriptor_dim(&self) -> usize {
        self.dim
    }

    fn fingerprint(&self) -> String {
        let c = &self.config;
        let mut f = format!("{}:{}:{}:{}", self.name, self.model.sha256, c.max_image_size, c.max_keypoints);
        if self.decoder == DenseDecoder::R2d2 {
            f += &format!(":{}:{}:{}", c.reliability_threshold, c.repeatability_threshold, c.min_pyramid_scale);
            // Only a step other than R2D2's own is spelled out, so that features cached
            // before the step could be chosen keep their key.
            if c.pyramid_step != super::R2D2_PYRAMID_STEP {
                f += &format!(":step{}", c.pyramid_step);
            }
        }
        if matches!(self.decoder, DenseDecoder::XFeat | DenseDecoder::Aliked) {
            f += ":enlarged";
        }
        // Spelled out only when on, so that features cached without it keep their key.
        if c.subpixel && matches!(self.decoder, DenseDecoder::R2d2 | DenseDecoder::Disk | DenseDecoder::XFeat) {
            f += ":subpixel";
        }
        if self.keeps_patches() {
            f += ":patches";
        }
        f + &self.enhancement()
    }

    fn descriptor_space(&self) -> String {
        format!("{}:{}:{}{}", self.name, self.model.spec.lineage_sha256(), self.dim, self.enhancement())
    }

    fn network(&self) -> Option<&OnnxModel> {
        Some(&self.model)
    }

    fn detects_at_full_resolution(&self) -> bool {
        matches!(self.decoder, DenseDecoder::R2d2 | DenseDecoder::Disk | DenseDecoder::Aliked)
    }

    fn keeps_descriptor_patches(&self) -> bool {
        self.keeps_patches()
    }

    fn min_match_similarity(&self) -> Option<f32> {
        match self.decoder {
            DenseDecoder::XFeat => Some(xfeat::MIN_MATCH_COSINE),
            DenseDecoder::Aliked => aliked::MIN_MATCH_COSINE,
            _ => None,
        }
    }

    fn extract_from(&self, image: &ImageSizes) -> Result<FeatureSet> {
        match self.decoder {
            DenseDecoder::R2d2 => self.extract_r2d2(image),
            DenseDecoder::Disk => self.extract_disk(image),
            DenseDecoder::XFeat => self.extract_xfeat(image),
            DenseDecoder::SuperPoint => self.extract_superpoint(image),
            DenseDecoder::Aliked => self.extract_aliked(image),
        }
    }
}
