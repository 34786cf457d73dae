//! The `classic` extractor: model-free SIFT-like local features, so that the tools run
//! on a machine without any learned model.
//!
//! Pipeline (after Lowe 2004, with the RootSIFT descriptor of Arandjelović & Zisserman 2012):
//!
//! 1. grayscale in [0, 1], resized (never enlarged) so the longest side is at most
//!    `max_image_size`, then doubled (bilinear) when that side is at most 1280 px, as in
//!    Lowe §3.3, for about three times as many stable keypoints;
//! 2. a Gaussian scale space with 3 scales per octave (factor 2^(1/3)), built with
//!    separable blurs; each octave halves the previous one, down to 1/16 of the resized
//!    image or until the shorter side would drop below 48 px;
//! 3. Difference-of-Gaussians extrema over 26 neighbours (non-maximum suppression in space
//!    and scale), refined to sub-pixel / sub-scale by a quadratic fit, then filtered by a
//!    contrast threshold and the Hessian edge-response test;
//! 4. the strongest `max_keypoints` by |DoG| response get one or more dominant orientations
//!    (36-bin gradient histogram, peaks within 80% of the maximum);
//! 5. a 4 x 4 x 8 gradient histogram over a patch rotated to that orientation and sized
//!    by the detection scale, Gaussian-weighted, trilinearly interpolated, clipped at 0.2,
//!    then RootSIFT (L1 normalise, square root) and L2 normalisation.
//!
//! Keypoints are in original-image pixels (centre of the top-left pixel at 0, 0); the
//! scale is the detection sigma in original pixels.

use ::image::RgbImage;
use rayon::prelude::*;

use super::{ExtractionConfig, FeatureSet, Keypoint, LocalFeatureExtractor, l2_normalize_rows, CLASSIC};
use crate::image::ImageSizes;
use crate::Result;

/// Bumped whenever the algorithm's output changes (part of the fingerprint).
const VERSION: &str = "classic-v1";
/// Descriptor length: 4 x 4 cells x 8 orientation bins.
const DIM: usize = DESCR_WIDTH * DESCR_WIDTH * DESCR_BINS;
/// Scales per octave at which extrema are searched (scale factor 2^(1/3)).
const SCALES_PER_OCTAVE: usize = 3;
/// Blur of the first scale of every octave, in that octave's pixels.
const SIGMA0: f32 = 1.6;
/// Blur assumed to be present in the input image.
const INIT_SIGMA: f32 = 0.5;
/// Most octaves at or below the resized image's resolution (the last one at 1/16).
const MAX_OCTAVES: usize = 5;
/// An octave is only built if its shorter side has at least this many pixels.
const MIN_OCTAVE_SIDE: usize = 48;
/// Images (after resizing) whose longest side is at most this are doubled first (Lowe §3.3),
/// which roughly triples the number of stable keypoints; larger ones are not, to bound
/// time and memory.
const UPSAMPLE_MAX_SIDE: usize = 1280;
/// Smallest shorter side (resized pixels) for which anything is detected.
const MIN_IMAGE_SIDE: usize = 2 * BORDER + 8;
/// |DoG| contrast threshold (for intensities in [0, 1]), divided by the scales per octave.
const CONTRAST_THRESHOLD: f32 = 0.02;
/// Largest ratio of principal curvatures kept (edge-response test).
const EDGE_THRESHOLD: f32 = 10.0;
/// Pixels at the border of each octave where no extremum is searched.
const BORDER: usize = 5;
/// Iterations of the quadratic sub-pixel refinement.
const REFINE_STEPS: usize = 5;
/// Orientation histogram.
const ORI_BINS: usize = 36;
const ORI_PEAK_RATIO: f32 = 0.8;
const ORI_SIGMA_FACTOR: f32 = 1.5;
const ORI_RADIUS_FACTOR: f32 = 3.0;
/// Descriptor: cells per side, orientation bins, cell width in detection sigmas, clip.
const DESCR_WIDTH: usize = 4;
const DESCR_BINS: usize = 8;
const DESCR_SCALE_FACTOR: f32 = 3.0;
const DESCR_MAG_CLIP: f32 = 0.2;

/// SIFT-like DoG keypoints with RootSIFT descriptors (128 floats, unit L2 norm).
#[derive(Clone, Debug)]
pub struct ClassicExtractor {
    config: ExtractionConfig,
}

impl ClassicExtractor {
    pub fn new(config: ExtractionConfig) -> Self {
        ClassicExtractor { config }
    }
}

impl LocalFeatureExtractor for ClassicExtractor {
    fn name(&self) -> &str {
        CLASSIC
    }

    fn descriptor_dim(&self) -> usize {
        DIM
    }

    /// Only the longest image side and the keypoint budget change the output.
    fn fingerprint(&self) -> String {
        format!("{VERSION}:{}:{}", self.config.max_image_size, self.config.max_keypoints)
    }

    /// The algorithm's version: its descriptors do not depend on the settings.
    fn descriptor_space(&self) -> String {
        format!("{VERSION}:{DIM}")
    }

    fn extract_from(&self, image: &ImageSizes) -> Result<FeatureSet> {
        let image = image.original();
        let mut set = FeatureSet::new(CLASSIC, DIM);
        let (orig_w, orig_h) = image.dimensions();
        if orig_w == 0 || orig_h == 0 || self.config.max_keypoints == 0 {
            return Ok(set);
        }
        let gray = to_gray_resized(image, self.config.max_image_size.max(1));
        if gray.w.min(gray.h) < MIN_IMAGE_SIDE {
            return Ok(set);
        }
        let sx = orig_w as f32 / gray.w as f32;
        let sy = orig_h as f32 / gray.h as f32;

        let pyramid = ScaleSpace::build(&gray);
        let mut candidates = pyramid.detect();
        // Strongest first; ties keep detection order (deterministic).
        candidates.sort_by(|a, b| b.response.total_cmp(&a.response));
        candidates.truncate(self.config.max_keypoints);

        let mut oriented: Vec<(Candidate, f32)> = candidates
            .par_iter()
            .flat_map_iter(|c| {
                let g = pyramid.gauss(c.octave, c.layer);
                orientations(g, c).into_iter().map(move |a| (*c, a))
            })
            .collect();
        oriented.truncate(self.config.max_keypoints);

        let described: Vec<(Keypoint, [f32; DIM])> = oriented
            .par_iter()
            .filter_map(|(c, angle)| {
                let g = pyramid.gauss(c.octave, c.layer);
                let desc = descriptor(g, c, *angle)?;
                let f = (1usize << c.octave) as f32 * pyramid.base_step;
                let kp = Keypoint {
                    x: (c.x * f + 0.5) * sx - 0.5,
                    y: (c.y * f + 0.5) * sy - 0.5,
                    scale: c.sigma * f * 0.5 * (sx + sy),
                    score: c.response,
                    reliability: 1.0,
                    repeatability: c.response,
                };
                Some((kp, desc))
            })
            .collect();

        set.keypoints.reserve(described.len());
        set.descriptors.reserve(described.len() * DIM);
        for (kp, desc) in described {
            set.keypoints.push(kp);
            set.descriptors.extend_from_slice(&desc);
        }
        l2_normalize_rows(&mut set.descriptors, DIM);
        Ok(set)
    }
}

/// A single-channel f32 image, row-major.
#[derive(Clone, Debug, Default)]
struct Plane {
    w: usize,
    h: usize,
    data: Vec<f32>,
}

impl Plane {
    #[inline]
    fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.w + x]
    }

    /// Central-difference gradient (dx, dy) and its magnitude at an interior pixel.
    #[inline]
    fn gradient(&self, x: usize, y: usize) -> (f32, f32, f32) {
        let dx = self.at(x + 1, y) - self.at(x - 1, y);
        let dy = self.at(x, y + 1) - self.at(x, y - 1);
        (dx, dy, (dx * dx + dy * dy).sqrt())
    }

    /// Every other pixel (pixel (x, y) of the result is pixel (2x, 2y) of `self`).
    fn decimate(&self) -> Plane {
        let (w, h) = (self.w / 2, self.h / 2);
        let mut data = vec![0f32; w * h];
        data.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            let src = &self.data[2 * y * self.w..];
            for (x, v) in row.iter_mut().enumerate() {
                *v = src[2 * x];
            }
        });
        Plane { w, h, data }
    }

    fn minus(&self, other: &Plane) -> Plane {
        const CHUNK: usize = 1 << 14;
        let mut data = vec![0f32; self.data.len()];
        data.par_chunks_mut(CHUNK)
            .zip(self.data.par_chunks(CHUNK).zip(other.data.par_chunks(CHUNK)))
            .for_each(|(d, (a, b))| {
                for ((d, a), b) in d.iter_mut().zip(a).zip(b) {
                    *d = a - b;
                }
            });
        Plane { w: self.w, h: self.h, data }
    }
}

/// Luma (Rec. 601) in [0, 1], downscaled with a triangle filter so that the longest side
/// is at most `max_side`.
fn to_gray_resized(image: &RgbImage, max_side: u32) -> Plane {
    let (w, h) = image.dimensions();
    let raw = image.as_raw();
    let mut gray = vec![0f32; (w as usize) * (h as usize)];
    gray.par_chunks_mut(w as usize).enumerate().for_each(|(y, row)| {
        let src = &raw[y * 3 * w as usize..(y + 1) * 3 * w as usize];
        for (v, p) in row.iter_mut().zip(src.chunks_exact(3)) {
            *v = (0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32) * (1.0 / 255.0);
        }
    });
    let longest = w.max(h);
    if longest <= max_side {
        return Plane { w: w as usize, h: h as usize, data: gray };
    }
    let ratio = max_side as f64 / longest as f64;
    let nw = ((w as f64 * ratio).round() as u32).clamp(1, max_side);
    let nh = ((h as f64 * ratio).round() as u32).clamp(1, max_side);
    let buf = ::image::ImageBuffer::<::image::Luma<f32>, Vec<f32>>::from_raw(w, h, gray)
        .expect("buffer size matches the image");
    let small = ::image::imageops::resize(&buf, nw, nh, ::image::imageops::FilterType::Triangle);
    Plane { w: nw as usize, h: nh as usize, data: small.into_raw() }
}

/// Twice the size, bilinear: pixel (2x, 2y) of the result is pixel (x, y) of `src`.
fn upsample(src: &Plane) -> Plane {
    let (w, h) = (src.w * 2, src.h * 2);
    let mut data = vec![0f32; w * h];
    data.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let y0 = (y / 2).min(src.h - 1);
        let y1 = y.div_ceil(2).min(src.h - 1);
        for (x, v) in row.iter_mut().enumerate() {
            let x0 = (x / 2).min(src.w - 1);
            let x1 = x.div_ceil(2).min(src.w - 1);
            *v = 0.25 * (src.at(x0, y0) + src.at(x1, y0) + src.at(x0, y1) + src.at(x1, y1));
        }
    });
    Plane { w, h, data }
}

/// Normalised 1-D Gaussian, radius ceil(3 sigma).
fn gaussian_kernel(sigma: f32) -> Vec<f32> {
    let r = ((3.0 * sigma).ceil() as usize).max(1);
    let mut k: Vec<f32> = (0..=2 * r)
        .map(|i| {
            let d = i as f32 - r as f32;
            (-d * d / (2.0 * sigma * sigma)).exp()
        })
        .collect();
    let s: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= s);
    k
}

/// Columns convolved at once: the accumulators stay in registers across the taps.
const BLUR_BLOCK: usize = 32;

/// `out[x] = sum_i k[i] * rows[i][x]` for `x < out.len()`, where `rows(i)` gives tap
/// `i`'s source slice (at least `out.len()` long, aligned with `out`).
#[inline]
fn convolve_block<'a>(out: &mut [f32], k: &[f32], rows: impl Fn(usize) -> &'a [f32]) {
    let n = out.len();
    let mut x0 = 0;
    while x0 + BLUR_BLOCK <= n {
        let mut acc = [0f32; BLUR_BLOCK];
        for (i, &kv) in k.iter().enumerate() {
            let src: &[f32; BLUR_BLOCK] = rows(i)[x0..x0 + BLUR_BLOCK].try_into().expect("block");
            for l in 0..BLUR_BLOCK {
                acc[l] += kv * src[l];
            }
        }
        out[x0..x0 + BLUR_BLOCK].copy_from_slice(&acc);
        x0 += BLUR_BLOCK;
    }
    if x0 < n {
        let tail = &mut out[x0..];
        tail.fill(0.0);
        for (i, &kv) in k.iter().enumerate() {
            for (o, &p) in tail.iter_mut().zip(&rows(i)[x0..]) {
                *o += kv * p;
            }
        }
    }
}

/// Separable Gaussian blur with replicated borders.
fn blur(src: &Plane, sigma: f32) -> Plane {
    let k = gaussian_kernel(sigma);
    let r = k.len() / 2;
    let (w, h) = (src.w, src.h);
    let mut tmp = vec![0f32; w * h];
    tmp.par_chunks_mut(w).enumerate().for_each_init(
        || vec![0f32; w + 2 * r],
        |pad, (y, out)| {
            let row = &src.data[y * w..(y + 1) * w];
            pad[..r].fill(row[0]);
            pad[r..r + w].copy_from_slice(row);
            pad[r + w..].fill(row[w - 1]);
            let pad: &[f32] = pad;
            convolve_block(out, &k, |i| &pad[i..i + w]);
        },
    );
    let mut data = vec![0f32; w * h];
    data.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
        let tmp = &tmp;
        convolve_block(out, &k, |i| {
            let sy = (y as isize + i as isize - r as isize).clamp(0, h as isize - 1) as usize;
            &tmp[sy * w..(sy + 1) * w]
        });
    });
    Plane { w, h, data }
}

/// A refined DoG extremum, in the coordinates of its octave.
#[derive(Clone, Copy, Debug)]
struct Candidate {
    octave: usize,
    /// Gaussian / DoG layer the extremum was found at (1..=SCALES_PER_OCTAVE).
    layer: usize,
    /// Integer location after refinement.
    ix: usize,
    iy: usize,
    /// Sub-pixel location.
    x: f32,
    y: f32,
    /// Detection sigma in octave pixels.
    sigma: f32,
    /// |DoG| at the refined extremum.
    response: f32,
}

/// A Gaussian scale space: per octave the DoG layers `0..SCALES_PER_OCTAVE + 2` and the
/// Gaussian layers `1..=SCALES_PER_OCTAVE` that orientations and descriptors read.
struct ScaleSpace {
    gauss: Vec<Vec<Plane>>,
    dog: Vec<Vec<Plane>>,
    /// Size of one octave-0 pixel in resized-image pixels (0.5 when the image was doubled).
    base_step: f32,
}

impl ScaleSpace {
    fn build(gray: &Plane) -> ScaleSpace {
        let n_layers = SCALES_PER_OCTAVE + 3;
        let k = 2f32.powf(1.0 / SCALES_PER_OCTAVE as f32);
        // Incremental blur from layer i - 1 to layer i.
        let steps: Vec<f32> = (1..n_layers)
            .map(|i| {
                let prev = SIGMA0 * k.powi(i as i32 - 1);
                let total = prev * k;
                (total * total - prev * prev).sqrt()
            })
            .collect();
        let doubled = gray.w.max(gray.h) <= UPSAMPLE_MAX_SIDE;
        let (first, present_sigma, base_step) = if doubled {
            (upsample(gray), 2.0 * INIT_SIGMA, 0.5)
        } else {
            (gray.clone(), INIT_SIGMA, 1.0)
        };
        let max_octaves = MAX_OCTAVES + usize::from(doubled);
        let mut n_octaves = 1;
        while n_octaves < max_octaves && (first.w.min(first.h) >> n_octaves) >= MIN_OCTAVE_SIDE {
            n_octaves += 1;
        }
        let mut gauss = Vec::with_capacity(n_octaves);
        let mut dog = Vec::with_capacity(n_octaves);
        let mut base = blur(&first, (SIGMA0 * SIGMA0 - present_sigma * present_sigma).max(0.01).sqrt());
        drop(first);
        for o in 0..n_octaves {
            let mut layers = Vec::with_capacity(n_layers);
            layers.push(base);
            for s in &steps {
                let next = blur(layers.last().expect("non-empty"), *s);
                layers.push(next);
            }
            dog.push(layers.par_windows(2).map(|p| p[1].minus(&p[0])).collect::<Vec<_>>());
            // Twice the base blur: the next octave's first layer, at half resolution.
            base = if o + 1 < n_octaves { layers[SCALES_PER_OCTAVE].decimate() } else { Plane::default() };
            layers.truncate(SCALES_PER_OCTAVE + 1);
            layers.remove(0);
            gauss.push(layers);
        }
        ScaleSpace { gauss, dog, base_step }
    }

    /// Gaussian layer `layer` (1..=SCALES_PER_OCTAVE) of octave `octave`.
    fn gauss(&self, octave: usize, layer: usize) -> &Plane {
        &self.gauss[octave][layer - 1]
    }

    /// All refined extrema of every octave.
    fn detect(&self) -> Vec<Candidate> {
        let mut tasks = Vec::new();
        for (o, d) in self.dog.iter().enumerate() {
            let h = d[0].h;
            if h < 2 * BORDER + 1 || d[0].w < 2 * BORDER + 1 {
                continue;
            }
            for layer in 1..=SCALES_PER_OCTAVE {
                for y in BORDER..h - BORDER {
                    tasks.push((o, layer, y));
                }
            }
        }
        let mut found: Vec<Candidate> = tasks
            .par_iter()
            .flat_map_iter(|&(o, layer, y)| detect_row(&self.dog[o], o, layer, y))
            .collect();
        // Several starting points may converge on the same extremum.
        found.sort_by_key(|c| (c.octave, c.layer, c.iy, c.ix));
        found.dedup_by_key(|c| (c.octave, c.layer, c.iy, c.ix));
        found
    }
}

/// Extrema of DoG layer `layer` on row `y`, refined.
fn detect_row(dogs: &[Plane], octave: usize, layer: usize, y: usize) -> Vec<Candidate> {
    let threshold = 0.5 * CONTRAST_THRESHOLD / SCALES_PER_OCTAVE as f32;
    let (prev, cur, next) = (&dogs[layer - 1], &dogs[layer], &dogs[layer + 1]);
    let w = cur.w;
    let mut out = Vec::new();
    let row = &cur.data[y * w..(y + 1) * w];
    for (x, &v) in row.iter().enumerate().take(w - BORDER).skip(BORDER) {
        if v.abs() <= threshold {
            continue;
        }
        if is_extremum(prev, cur, next, x, y, v) {
            if let Some(c) = refine(dogs, octave, layer, x, y) {
                out.push(c);
            }
        }
    }
    out
}

#[inline]
fn is_extremum(prev: &Plane, cur: &Plane, next: &Plane, x: usize, y: usize, v: f32) -> bool {
    let w = cur.w;
    let c = y * w + x;
    let offsets = [c - w - 1, c - w, c - w + 1, c - 1, c, c + 1, c + w - 1, c + w, c + w + 1];
    if v > 0.0 {
        for &i in &offsets {
            if prev.data[i] > v || next.data[i] > v || (i != c && cur.data[i] >= v) {
                return false;
            }
        }
    } else {
        for &i in &offsets {
            if prev.data[i] < v || next.data[i] < v || (i != c && cur.data[i] <= v) {
                return false;
            }
        }
    }
    true
}

/// Gradient and Hessian of the DoG at (x, y, layer), in (x, y, scale) order, and the value.
fn derivatives(dogs: &[Plane], layer: usize, x: usize, y: usize) -> (f32, [f32; 3], [[f32; 3]; 3]) {
    let (p, c, n) = (&dogs[layer - 1], &dogs[layer], &dogs[layer + 1]);
    let v = c.at(x, y);
    let dx = 0.5 * (c.at(x + 1, y) - c.at(x - 1, y));
    let dy = 0.5 * (c.at(x, y + 1) - c.at(x, y - 1));
    let ds = 0.5 * (n.at(x, y) - p.at(x, y));
    let dxx = c.at(x + 1, y) + c.at(x - 1, y) - 2.0 * v;
    let dyy = c.at(x, y + 1) + c.at(x, y - 1) - 2.0 * v;
    let dss = n.at(x, y) + p.at(x, y) - 2.0 * v;
    let dxy = 0.25 * (c.at(x + 1, y + 1) - c.at(x - 1, y + 1) - c.at(x + 1, y - 1) + c.at(x - 1, y - 1));
    let dxs = 0.25 * (n.at(x + 1, y) - n.at(x - 1, y) - p.at(x + 1, y) + p.at(x - 1, y));
    let dys = 0.25 * (n.at(x, y + 1) - n.at(x, y - 1) - p.at(x, y + 1) + p.at(x, y - 1));
    (v, [dx, dy, ds], [[dxx, dxy, dxs], [dxy, dyy, dys], [dxs, dys, dss]])
}

/// Solves `m x = b` (Cramer's rule); `None` if `m` is (nearly) singular.
fn solve3(m: &[[f32; 3]; 3], b: &[f32; 3]) -> Option<[f32; 3]> {
    let det3 = |a: &[[f32; 3]; 3]| {
        a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1]) - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
            + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
    };
    let d = det3(m);
    let scale = m.iter().flatten().fold(0f32, |s, v| s.max(v.abs()));
    if !d.is_finite() || d.abs() <= 1e-9 * scale * scale * scale || scale == 0.0 {
        return None;
    }
    let mut x = [0f32; 3];
    for (col, xi) in x.iter_mut().enumerate() {
        let mut a = *m;
        for row in 0..3 {
            a[row][col] = b[row];
        }
        *xi = det3(&a) / d;
    }
    Some(x)
}

/// Quadratic sub-pixel / sub-scale refinement with contrast and edge tests (Lowe §4).
fn refine(dogs: &[Plane], octave: usize, layer: usize, x: usize, y: usize) -> Option<Candidate> {
    let (w, h) = (dogs[0].w as isize, dogs[0].h as isize);
    let (mut layer, mut x, mut y) = (layer as isize, x as isize, y as isize);
    for _ in 0..REFINE_STEPS {
        let (v, g, hm) = derivatives(dogs, layer as usize, x as usize, y as usize);
        let s = solve3(&hm, &g)?;
        let off = [-s[0], -s[1], -s[2]];
        if off.iter().all(|o| o.abs() < 0.5) {
            let contrast = v + 0.5 * (g[0] * off[0] + g[1] * off[1] + g[2] * off[2]);
            if !contrast.is_finite() || contrast.abs() * (SCALES_PER_OCTAVE as f32) < CONTRAST_THRESHOLD {
                return None;
            }
            let (dxx, dyy, dxy) = (hm[0][0], hm[1][1], hm[0][1]);
            let tr = dxx + dyy;
            let det = dxx * dyy - dxy * dxy;
            if det <= 0.0 || tr * tr * EDGE_THRESHOLD >= (EDGE_THRESHOLD + 1.0).powi(2) * det {
                return None;
            }
            let sigma = SIGMA0 * 2f32.powf((layer as f32 + off[2]) / SCALES_PER_OCTAVE as f32);
            return Some(Candidate {
                octave,
                layer: layer as usize,
                ix: x as usize,
                iy: y as usize,
                x: x as f32 + off[0],
                y: y as f32 + off[1],
                sigma,
                response: contrast.abs(),
            });
        }
        if off.iter().any(|o| !o.is_finite() || o.abs() > 8.0) {
            return None;
        }
        x += off[0].round() as isize;
        y += off[1].round() as isize;
        layer += off[2].round() as isize;
        let b = BORDER as isize;
        if layer < 1 || layer > SCALES_PER_OCTAVE as isize || x < b || x >= w - b || y < b || y >= h - b {
            return None;
        }
    }
    None
}

/// atan2 with about 1e-5 rad error, in (-pi, pi].
#[inline]
fn fast_atan2(y: f32, x: f32) -> f32 {
    use std::f32::consts::{FRAC_PI_2, PI};
    let (ax, ay) = (x.abs(), y.abs());
    let (mn, mx) = if ax < ay { (ax, ay) } else { (ay, ax) };
    if mx == 0.0 {
        return 0.0;
    }
    let a = mn / mx;
    let s = a * a;
    let mut r = ((-0.046_496_475 * s + 0.159_314_22) * s - 0.327_622_76) * s * a + a;
    if ay > ax {
        r = FRAC_PI_2 - r;
    }
    if x < 0.0 {
        r = PI - r;
    }
    if y < 0.0 {
        r = -r;
    }
    r
}

/// Dominant gradient orientations (radians, image axes: x right, y down) around a keypoint.
fn orientations(g: &Plane, c: &Candidate) -> Vec<f32> {
    use std::f32::consts::TAU;
    let sigma_w = ORI_SIGMA_FACTOR * c.sigma;
    let radius = (ORI_RADIUS_FACTOR * sigma_w).round() as isize;
    let inv = -1.0 / (2.0 * sigma_w * sigma_w);
    let (cx, cy) = (c.ix as isize, c.iy as isize);
    let (w, h) = (g.w as isize, g.h as isize);
    let mut hist = [0f32; ORI_BINS];
    for i in -radius..=radius {
        let y = cy + i;
        if y <= 0 || y >= h - 1 {
            continue;
        }
        for j in -radius..=radius {
            let x = cx + j;
            if x <= 0 || x >= w - 1 {
                continue;
            }
            let (dx, dy, mag) = g.gradient(x as usize, y as usize);
            if mag == 0.0 {
                continue;
            }
            let weight = (((i * i + j * j) as f32) * inv).exp();
            let mut a = fast_atan2(dy, dx);
            if a < 0.0 {
                a += TAU;
            }
            let bin = ((a * ORI_BINS as f32 / TAU).round() as usize) % ORI_BINS;
            hist[bin] += weight * mag;
        }
    }
    // Circular smoothing [1 4 6 4 1] / 16.
    let n = ORI_BINS;
    let smooth: Vec<f32> = (0..n)
        .map(|b| {
            (hist[(b + n - 2) % n] + hist[(b + 2) % n]) * (1.0 / 16.0)
                + (hist[(b + n - 1) % n] + hist[(b + 1) % n]) * (4.0 / 16.0)
                + hist[b] * (6.0 / 16.0)
        })
        .collect();
    let max = smooth.iter().cloned().fold(0f32, f32::max);
    if max <= 0.0 {
        return Vec::new();
    }
    let mut out = Vec::new();
    for b in 0..n {
        let (l, r, v) = (smooth[(b + n - 1) % n], smooth[(b + 1) % n], smooth[b]);
        if v > l && v > r && v >= ORI_PEAK_RATIO * max {
            let denom = l - 2.0 * v + r;
            let shift = if denom != 0.0 { 0.5 * (l - r) / denom } else { 0.0 };
            let mut a = (b as f32 + shift) * TAU / n as f32;
            if a < 0.0 {
                a += TAU;
            }
            if a >= TAU {
                a -= TAU;
            }
            out.push(a);
        }
    }
    out
}

/// The 4 x 4 x 8 gradient histogram (RootSIFT-normalised, not yet L2-normalised) of
/// the patch rotated to `angle`; `None` for a patch without gradient.
fn descriptor(g: &Plane, c: &Candidate, angle: f32) -> Option<[f32; DIM]> {
    use std::f32::consts::TAU;
    const D: usize = DESCR_WIDTH;
    const N: usize = DESCR_BINS;
    const DP: usize = D + 2;
    let hist_width = DESCR_SCALE_FACTOR * c.sigma;
    let (w, h) = (g.w as isize, g.h as isize);
    let max_r = ((w * w + h * h) as f32).sqrt();
    let radius = (hist_width * std::f32::consts::SQRT_2 * (D as f32 + 1.0) * 0.5).round().min(max_r) as isize;
    let (cos_t, sin_t) = (angle.cos() / hist_width, angle.sin() / hist_width);
    let exp_scale = -1.0 / (D as f32 * D as f32 * 0.5);
    let bins_per_rad = N as f32 / TAU;
    let half = D as f32 / 2.0 - 0.5;
    let (cx, cy) = (c.x.round() as isize, c.y.round() as isize);
    let (fx, fy) = (c.x - cx as f32, c.y - cy as f32);
    // The Gaussian weight is rotation invariant, hence separable in the image axes.
    let weight_scale = exp_scale / (hist_width * hist_width);
    let wx: Vec<f32> = (-radius..=radius)
        .map(|j| {
            let ox = j as f32 - fx;
            (ox * ox * weight_scale).exp()
        })
        .collect();
    let mut hist = [0f32; DP * DP * N];
    for i in -radius..=radius {
        let y = cy + i;
        if y <= 0 || y >= h - 1 {
            continue;
        }
        let oy = i as f32 - fy;
        let wy = (oy * oy * weight_scale).exp();
        for j in -radius..=radius {
            let x = cx + j;
            if x <= 0 || x >= w - 1 {
                continue;
            }
            let ox = j as f32 - fx;
            // Patch frame: the keypoint orientation is the +x axis.
            let c_rot = ox * cos_t + oy * sin_t;
            let r_rot = -ox * sin_t + oy * cos_t;
            let rbin = r_rot + half;
            let cbin = c_rot + half;
            if rbin <= -1.0 || rbin >= D as f32 || cbin <= -1.0 || cbin >= D as f32 {
                continue;
            }
            let (dx, dy, mag) = g.gradient(x as usize, y as usize);
            if mag == 0.0 {
                continue;
            }
            let weight = wy * wx[(j + radius) as usize];
            let mut rel = fast_atan2(dy, dx) - angle;
            while rel < 0.0 {
                rel += TAU;
            }
            while rel >= TAU {
                rel -= TAU;
            }
            let obin = rel * bins_per_rad;
            let (r0, c0, o0) = (rbin.floor(), cbin.floor(), obin.floor());
            let (dr, dc, d_o) = (rbin - r0, cbin - c0, obin - o0);
            let (r0, c0) = ((r0 as isize + 1) as usize, (c0 as isize + 1) as usize);
            let o0 = (o0 as usize) % N;
            let o1 = (o0 + 1) % N;
            let v = mag * weight;
            let v_r1 = v * dr;
            let v_r0 = v - v_r1;
            for (rr, vr) in [(r0, v_r0), (r0 + 1, v_r1)] {
                let v_c1 = vr * dc;
                let v_c0 = vr - v_c1;
                for (cc, vc) in [(c0, v_c0), (c0 + 1, v_c1)] {
                    let v_o1 = vc * d_o;
                    let base = (rr * DP + cc) * N;
                    hist[base + o0] += vc - v_o1;
                    hist[base + o1] += v_o1;
                }
            }
        }
    }
    let mut desc = [0f32; DIM];
    for r in 0..D {
        for cc in 0..D {
            let src = ((r + 1) * DP + cc + 1) * N;
            desc[(r * D + cc) * N..(r * D + cc + 1) * N].copy_from_slice(&hist[src..src + N]);
        }
    }
    // SIFT clipping, then RootSIFT.
    let norm = desc.iter().map(|v| v * v).sum::<f32>().sqrt();
    if !(norm > 0.0 && norm.is_finite()) {
        return None;
    }
    let clip = DESCR_MAG_CLIP * norm;
    desc.iter_mut().for_each(|v| *v = v.min(clip));
    let l1: f32 = desc.iter().sum();
    if !(l1 > 0.0 && l1.is_finite()) {
        return None;
    }
    desc.iter_mut().for_each(|v| *v = (*v / l1).sqrt());
    Some(desc)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A simple seeded LCG (Numerical Recipes constants), uniform in [0, 1).
    struct Lcg(u64);

    impl Lcg {
        fn next(&mut self) -> f32 {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((self.0 >> 40) as f32) / (1u64 << 24) as f32
        }
        fn range(&mut self, lo: f32, hi: f32) -> f32 {
            lo + (hi - lo) * self.next()
        }
    }

    /// Random discs, ellipses and rotated rectangles over a smooth background.
    pub(crate) fn synthetic_image(w: u32, h: u32, seed: u64) -> RgbImage {
        let mut rng = Lcg(seed);
        let mut buf = vec![0f32; (w * h * 3) as usize];
        for y in 0..h {
            for x in 0..w {
                let i = ((y * w + x) * 3) as usize;
                let base = 90.0 + 60.0 * ((x as f32) / w as f32) + 40.0 * ((y as f32) / h as f32);
                buf[i..i + 3].copy_from_slice(&[base, base * 0.9, base * 1.1]);
            }
        }
        for _ in 0..400 {
            let cx = rng.range(0.0, w as f32);
            let cy = rng.range(0.0, h as f32);
            let a = rng.range(3.0, 28.0);
            let b = a * rng.range(0.4, 1.0);
            let theta = rng.range(0.0, std::f32::consts::PI);
            let rect = rng.next() < 0.5;
            let color = [rng.range(0.0, 255.0), rng.range(0.0, 255.0), rng.range(0.0, 255.0)];
            let (ct, st) = (theta.cos(), theta.sin());
            let ext = a.ceil() as i64 + 1;
            for y in (cy as i64 - ext).max(0)..(cy as i64 + ext).min(h as i64) {
                for x in (cx as i64 - ext).max(0)..(cx as i64 + ext).min(w as i64) {
                    let (dx, dy) = (x as f32 - cx, y as f32 - cy);
                    let u = (dx * ct + dy * st) / a;
                    let v = (-dx * st + dy * ct) / b;
                    let inside = if rect { u.abs() <= 1.0 && v.abs() <= 1.0 } else { u * u + v * v <= 1.0 };
                    if inside {
                        let i = ((y as u32 * w + x as u32) * 3) as usize;
                        buf[i..i + 3].copy_from_slice(&color);
                    }
                }
            }
        }
        RgbImage::from_raw(w, h, buf.iter().map(|v| v.clamp(0.0, 255.0).round() as u8).collect()).unwrap()
    }

    /// Forward similarity about the image centre: rotation `deg`, scale `s`.
    fn forward(w: u32, h: u32, deg: f32, s: f32, x: f32, y: f32) -> (f32, f32) {
        let (cx, cy) = ((w as f32 - 1.0) / 2.0, (h as f32 - 1.0) / 2.0);
        let (c, sn) = (deg.to_radians().cos(), deg.to_radians().sin());
        let (dx, dy) = (x - cx, y - cy);
        (cx + s * (c * dx - sn * dy), cy + s * (sn * dx + c * dy))
    }

    /// The image warped by [`forward`], bilinear, gray outside.
    fn warp(img: &RgbImage, deg: f32, s: f32) -> RgbImage {
        let (w, h) = img.dimensions();
        let (cx, cy) = ((w as f32 - 1.0) / 2.0, (h as f32 - 1.0) / 2.0);
        let (c, sn) = (deg.to_radians().cos(), deg.to_radians().sin());
        let mut out = RgbImage::new(w, h);
        for (x, y, p) in out.enumerate_pixels_mut() {
            let (dx, dy) = ((x as f32 - cx) / s, (y as f32 - cy) / s);
            let sx = cx + c * dx + sn * dy;
            let sy = cy - sn * dx + c * dy;
            if sx < 0.0 || sy < 0.0 || sx > (w - 1) as f32 || sy > (h - 1) as f32 {
                *p = ::image::Rgb([128, 128, 128]);
                continue;
            }
            let (x0, y0) = (sx.floor() as u32, sy.floor() as u32);
            let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
            let (fx, fy) = (sx - x0 as f32, sy - y0 as f32);
            let mut v = [0u8; 3];
            for (ch, vc) in v.iter_mut().enumerate() {
                let g = |xx: u32, yy: u32| img.get_pixel(xx, yy)[ch] as f32;
                let top = g(x0, y0) * (1.0 - fx) + g(x1, y0) * fx;
                let bot = g(x0, y1) * (1.0 - fx) + g(x1, y1) * fx;
                *vc = (top * (1.0 - fy) + bot * fy).round().clamp(0.0, 255.0) as u8;
            }
            *p = ::image::Rgb(v);
        }
        out
    }

    /// Brute-force mutual nearest neighbours (largest dot product).
    fn mutual_matches(a: &FeatureSet, b: &FeatureSet) -> Vec<(usize, usize)> {
        let best = |p: &FeatureSet, q: &FeatureSet| -> Vec<usize> {
            (0..p.len())
                .into_par_iter()
                .map(|i| {
                    let da = p.descriptor(i);
                    let mut best = (f32::MIN, 0);
                    for j in 0..q.len() {
                        let d: f32 = da.iter().zip(q.descriptor(j)).map(|(x, y)| x * y).sum();
                        if d > best.0 {
                            best = (d, j);
                        }
                    }
                    best.1
                })
                .collect()
        };
        let ab = best(a, b);
        let ba = best(b, a);
        ab.iter().enumerate().filter(|&(i, &j)| ba[j] == i).map(|(i, &j)| (i, j)).collect()
    }

    fn check_sane(set: &FeatureSet, w: u32, h: u32) {
        assert_eq!(set.extractor, CLASSIC);
        assert_eq!(set.dim, 128);
        assert_eq!(set.descriptors.len(), set.len() * 128);
        for (i, k) in set.keypoints.iter().enumerate() {
            assert!(k.x >= -0.5 && k.x <= w as f32 - 0.5 && k.y >= -0.5 && k.y <= h as f32 - 0.5, "{k:?}");
            assert!(k.scale > 0.0 && k.scale.is_finite() && k.score > 0.0 && k.score.is_finite());
            assert_eq!(k.reliability, 1.0);
            assert_eq!(k.repeatability, k.score);
            let d = set.descriptor(i);
            assert!(d.iter().all(|v| v.is_finite() && *v >= 0.0));
            let n = d.iter().map(|v| v * v).sum::<f32>().sqrt();
            assert!((n - 1.0).abs() < 1e-3, "descriptor {i} has norm {n}");
        }
    }

    #[test]
    fn finds_sane_keypoints_on_synthetic_texture() {
        let img = synthetic_image(640, 480, 7);
        let ex = ClassicExtractor::new(ExtractionConfig::default());
        assert_eq!(ex.name(), "classic");
        assert_eq!(ex.descriptor_dim(), 128);
        let set = ex.extract(&img).unwrap();
        assert!(set.len() > 100, "only {} keypoints", set.len());
        assert!(set.len() <= 4096);
        check_sane(&set, 640, 480);
        // Sorted by score, strongest first.
        assert!(set.keypoints.windows(2).all(|p| p[0].score >= p[1].score));
        // Deterministic.
        assert_eq!(ex.extract(&img).unwrap(), set);
    }

    #[test]
    fn respects_settings() {
        let img = synthetic_image(640, 480, 11);
        let mut config = ExtractionConfig { max_keypoints: 50, ..ExtractionConfig::default() };
        let few = ClassicExtractor::new(config.clone()).extract(&img).unwrap();
        assert_eq!(few.len(), 50);
        config.max_image_size = 320;
        let small_ex = ClassicExtractor::new(config.clone());
        let small = small_ex.extract(&img).unwrap();
        assert!(!small.is_empty());
        check_sane(&small, 640, 480);
        assert_ne!(small_ex.fingerprint(), ClassicExtractor::new(ExtractionConfig::default()).fingerprint());
        assert!(small_ex.fingerprint().starts_with("classic-v1:320:50"));
        // Tiny and empty images give no keypoints and no error.
        assert!(ClassicExtractor::new(config).extract(&RgbImage::new(8, 8)).unwrap().is_empty());
        assert!(ClassicExtractor::new(ExtractionConfig::default()).extract(&RgbImage::new(0, 0)).unwrap().is_empty());
        // A flat image has no extrema.
        let flat = RgbImage::from_pixel(200, 100, ::image::Rgb([90, 90, 90]));
        assert!(ClassicExtractor::new(ExtractionConfig::default()).extract(&flat).unwrap().is_empty());
    }

    #[test]
    fn resized_keypoints_map_to_original_pixels() {
        // The same content at two resolutions must give matching locations.
        let img = synthetic_image(800, 600, 3);
        let big = ClassicExtractor::new(ExtractionConfig { max_image_size: 800, ..Default::default() });
        let small = ClassicExtractor::new(ExtractionConfig { max_image_size: 400, ..Default::default() });
        let a = big.extract(&img).unwrap();
        let b = small.extract(&img).unwrap();
        let m = mutual_matches(&a, &b);
        assert!(m.len() > 50, "{} matches", m.len());
        let good = m
            .iter()
            .filter(|&&(i, j)| {
                let (p, q) = (a.keypoints[i], b.keypoints[j]);
                (p.x - q.x).hypot(p.y - q.y) < 3.0
            })
            .count();
        assert!(good * 2 >= m.len(), "{good} of {} matches within 3 px", m.len());
    }

    #[test]
    fn matches_rotated_and_scaled_copy() {
        let (w, h) = (640, 480);
        let img = synthetic_image(w, h, 7);
        let warped = warp(&img, 20.0, 0.8);
        let ex = ClassicExtractor::new(ExtractionConfig::default());
        let a = ex.extract(&img).unwrap();
        let b = ex.extract(&warped).unwrap();
        check_sane(&b, w, h);
        let m = mutual_matches(&a, &b);
        assert!(m.len() > 50, "{} mutual matches", m.len());
        let good = m
            .iter()
            .filter(|&&(i, j)| {
                let (p, q) = (a.keypoints[i], b.keypoints[j]);
                let (tx, ty) = forward(w, h, 20.0, 0.8, p.x, p.y);
                (tx - q.x).hypot(ty - q.y) < 3.0
            })
            .count();
        let frac = good as f32 / m.len() as f32;
        eprintln!("{} / {} keypoints, {good} of {} mutual matches within 3 px ({frac:.3})", a.len(), b.len(), m.len());
        assert!(frac >= 0.5, "{good} of {} mutual matches within 3 px", m.len());
    }
}
