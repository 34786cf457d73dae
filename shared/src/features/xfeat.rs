//! XFeat (Potje et al., CVPR 2024, "XFeat: Accelerated Features for Lightweight Image
//! Matching"): a keypoint heatmap at full resolution beside a coarse descriptor grid and
//! a reliability grid of stride 8, decoded as the reference code's `detectAndCompute`:
//!
//! 1. keypoints are the 5x5 local maxima of the heatmap above 0.05;
//! 2. each is scored by its heatmap value times the reliability grid sampled bilinearly
//!    at it, and the best `max_keypoints` are kept;
//! 3. its descriptor is the descriptor grid sampled bicubically at it, L2-normalised.
//!
//! Both grids are read as the reference reads them: PyTorch's `grid_sample` with
//! `align_corners = false` at the normalised position (2x / (W - 1) - 1, 2y / (H - 1) - 1)
//! of full-resolution pixel (x, y), where W and H are the network input's size, and zeros
//! outside the grid. That puts pixel x at grid column x W_8 / (W - 1) - 1/2, not at the
//! cell centre (x + 1/2) / 8 - 1/2: the network was trained with the reference's reading,
//! so it is kept.

use super::Keypoint;

/// The descriptor and reliability grids have one cell per `STRIDE` x `STRIDE` pixels.
pub const STRIDE: usize = 8;
/// Its backbone pools to 1/32 of the input: height and width are padded to multiples of this.
pub const SIZE_MULTIPLE: u32 = 32;
/// Heatmap values a keypoint must exceed (the reference's `detection_threshold`).
pub const DETECTION_THRESHOLD: f32 = 0.05;
/// Non-maximum suppression window: 5x5.
pub const NMS_RADIUS: usize = 2;
/// Mutual nearest neighbours match only when their cosine similarity exceeds this (the
/// reference's `match` threshold).
pub const MIN_MATCH_COSINE: f32 = 0.82;

/// A `channels x height x width` grid (row-major planes, as the network writes it).
#[derive(Clone, Copy, Debug)]
pub struct Grid<'a> {
    pub data: &'a [f32],
    pub channels: usize,
    pub height: usize,
    pub width: usize,
}

impl Grid<'_> {
    /// Column and row of this grid that full-resolution pixel (x, y) of a `full_width` x
    /// `full_height` input falls on, as `grid_sample` reads the normalised position.
    fn position(&self, x: f32, y: f32, full_width: usize, full_height: usize) -> (f32, f32) {
        let along = |v: f32, full: usize, cells: usize| v * cells as f32 / (full.max(2) - 1) as f32 - 0.5;
        (along(x, full_width, self.width), along(y, full_height, self.height))
    }

    /// The grid transposed to one `channels`-long row per cell, so that a sample reads
    /// contiguous memory.
    fn cell_rows(&self) -> Vec<f32> {
        let cells = self.height * self.width;
        let mut rows = vec![0f32; cells * self.channels];
        for (c, plane) in self.data.chunks_exact(cells).enumerate() {
            for (i, &v) in plane.iter().enumerate() {
                rows[i * self.channels + c] = v;
            }
        }
        rows
    }
}

/// The weights of grid_sample's bilinear taps at offsets 0 and 1 from floor(t).
fn linear_weights(t: f32) -> [f32; 2] {
    [1.0 - t, t]
}

/// The weights of grid_sample's bicubic taps at offsets -1..=2 from floor(t) (cubic
/// convolution with A = -0.75, as PyTorch's).
fn cubic_weights(t: f32) -> [f32; 4] {
    const A: f32 = -0.75;
    let near = |x: f32| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let far = |x: f32| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)]
}

/// Adds `weight` x the row of cell (cx, cy) of `rows` to `out`; cells outside the grid
/// read zero.
fn add_tap(rows: &[f32], grid: &Grid, cx: i64, cy: i64, weight: f32, out: &mut [f32]) {
    if cx < 0 || cy < 0 || cx >= grid.width as i64 || cy >= grid.height as i64 || weight == 0.0 {
        return;
    }
    let start = (cy as usize * grid.width + cx as usize) * grid.channels;
    for (o, v) in out.iter_mut().zip(&rows[start..start + grid.channels]) {
        *o += weight * v;
    }
}

/// Samples every channel of `grid` at grid position (gx, gy) with separable tap weights
/// `weights` starting at offset `first` from the floor.
fn sample<const N: usize>(rows: &[f32], grid: &Grid, gx: f32, gy: f32, weights: fn(f32) -> [f32; N], first: i64) -> Vec<f32> {
    let (fx, fy) = (gx.floor(), gy.floor());
    let (wx, wy) = (weights(gx - fx), weights(gy - fy));
    let (x0, y0) = (fx as i64 + first, fy as i64 + first);
    let mut out = vec![0f32; grid.channels];
    for (j, wyj) in wy.iter().enumerate() {
        for (i, wxi) in wx.iter().enumerate() {
            add_tap(rows, grid, x0 + i as i64, y0 + j as i64, wxi * wyj, &mut out);
        }
    }
    out
}

/// Decodes one XFeat output into at most `max_keypoints` keypoints (in network-input
/// pixels, best score first) with their descriptors (not yet normalised). `heatmap` is a
/// one-channel grid of the network input's size; only its top-left `valid` = (width,
/// height) (the image without padding) holds keypoints. The keypoint's `repeatability` is
/// its heatmap value, its `reliability` the sampled reliability, its score their product.
/// With `subpixel`, each peak is moved to the vertex of the heatmap's parabola through it
/// ([`super::nms::refine_peak`]) and the grids are sampled there.
pub fn decode(heatmap: Grid, valid: (usize, usize), descriptors: Grid, reliability: Grid, max_keypoints: usize, subpixel: bool) -> Vec<(Keypoint, Vec<f32>)> {
    let (input_width, input_height) = (heatmap.width, heatmap.height);
    let peaks = super::nms::local_maxima(heatmap.data, input_width, valid.0, valid.1, NMS_RADIUS, DETECTION_THRESHOLD);
    let reliability_rows = reliability.cell_rows();
    let mut scored: Vec<(f32, f32, f32, f32, f32)> = peaks
        .into_iter()
        .filter(|p| p.2 > DETECTION_THRESHOLD)
        .map(|(x, y, heat)| {
            let (dx, dy) = if subpixel { super::nms::refine_peak(heatmap.data, input_width, valid.0, valid.1, x, y) } else { (0.0, 0.0) };
            let (x, y) = (x as f32 + dx, y as f32 + dy);
            let (gx, gy) = reliability.position(x, y, input_width, input_height);
            let r = sample(&reliability_rows, &reliability, gx, gy, linear_weights, 0)[0];
            (x, y, heat * r, r, heat)
        })
        .filter(|p| p.2 > 0.0)
        .collect();
    super::top_k_by(&mut scored, max_keypoints, |p| p.2);
    let descriptor_rows = descriptors.cell_rows();
    scored
        .into_iter()
        .map(|(x, y, score, r, heat)| {
            let (gx, gy) = descriptors.position(x, y, input_width, input_height);
            let d = sample(&descriptor_rows, &descriptors, gx, gy, cubic_weights, -1);
            (Keypoint { x, y, scale: 1.0, score, reliability: r, repeatability: heat }, d)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cubic_weights_sum_to_one_and_interpolate_the_taps() {
        for t in [0.0f32, 0.25, 0.5, 0.9] {
            let w = cubic_weights(t);
            assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6, "{t}: {w:?}");
        }
        assert_eq!(cubic_weights(0.0), [0.0, 1.0, 0.0, 0.0]);
    }

    /// A grid whose channel 0 is the column index and channel 1 the row index.
    fn ramp(width: usize, height: usize) -> Vec<f32> {
        let mut data = Vec::new();
        data.extend((0..height).flat_map(|_| (0..width).map(|x| x as f32)));
        data.extend((0..height).flat_map(|y| (0..width).map(move |_| y as f32)));
        data
    }

    #[test]
    fn a_pixel_is_read_where_grid_sample_puts_it() {
        // A 256 x 128 input with a 32 x 16 grid: pixel x sits at column x * 32 / 255 - 0.5.
        let data = ramp(32, 16);
        let grid = Grid { data: &data, channels: 2, height: 16, width: 32 };
        let (gx, gy) = grid.position(100.0, 60.0, 256, 128);
        assert!((gx - (100.0 * 32.0 / 255.0 - 0.5)).abs() < 1e-5 && (gy - (60.0 * 16.0 / 127.0 - 0.5)).abs() < 1e-5, "({gx}, {gy})");
        let rows = grid.cell_rows();
        // Bilinear sampling reproduces the ramp; bicubic (A = -0.75) meets it on the cells
        // and half-way between them, and stays within a few hundredths elsewhere.
        let v = sample(&rows, &grid, gx, gy, linear_weights, 0);
        assert!((v[0] - gx).abs() < 1e-4 && (v[1] - gy).abs() < 1e-4, "{v:?}");
        for (x, y) in [(5.0f32, 7.0f32), (5.5, 7.5)] {
            let v = sample(&rows, &grid, x, y, cubic_weights, -1);
            assert!((v[0] - x).abs() < 1e-5 && (v[1] - y).abs() < 1e-5, "{v:?} at ({x}, {y})");
        }
        let v = sample(&rows, &grid, gx, gy, cubic_weights, -1);
        assert!((v[0] - gx).abs() < 0.05 && (v[0] - gx).abs() > 1e-3, "A = -0.75 does not reproduce a ramp exactly: {v:?}");
        // Outside the grid the taps read zero (grid_sample's zero padding).
        let v = sample(&rows, &grid, -0.5, 3.0, linear_weights, 0);
        assert!((v[1] - 1.5).abs() < 1e-6, "half of row 3 from the one tap inside: {v:?}");
    }

    #[test]
    fn keypoints_are_heatmap_peaks_ranked_by_heat_times_reliability() {
        let (w, h) = (64, 48);
        let mut heat = vec![0.0f32; w * h];
        heat[10 * w + 12] = 0.9; // a strong peak on an unreliable cell
        heat[10 * w + 13] = 0.5; // its neighbour: suppressed
        heat[20 * w + 40] = 0.3;
        heat[5 * w + 50] = 0.04; // under the detection threshold
        heat[46 * w + 60] = 0.8; // in the padding: not a keypoint
        let (gw, gh) = (w / STRIDE, h / STRIDE);
        let mut reliability = vec![1.0f32; gw * gh];
        for (i, r) in reliability.iter_mut().enumerate() {
            if i % gw < 3 {
                *r = 0.1; // the left columns of cells
            }
        }
        let descriptors = ramp(gw, gh);
        let heatmap = Grid { data: &heat, channels: 1, height: h, width: w };
        let out = decode(heatmap, (56, 44), Grid { data: &descriptors, channels: 2, height: gh, width: gw }, Grid { data: &reliability, channels: 1, height: gh, width: gw }, 10, false);
        let at: Vec<(f32, f32)> = out.iter().map(|(k, _)| (k.x, k.y)).collect();
        assert_eq!(at, vec![(40.0, 20.0), (12.0, 10.0)], "the reliable peak first, the suppressed and padded ones gone");
        let (k, d) = &out[0];
        assert!((k.repeatability - 0.3).abs() < 1e-6 && (k.reliability - 1.0).abs() < 1e-6 && (k.score - 0.3).abs() < 1e-6, "{k:?}");
        let grid = Grid { data: &descriptors, channels: 2, height: gh, width: gw };
        let expected = sample(&grid.cell_rows(), &grid, 40.0 * 8.0 / 63.0 - 0.5, 20.0 * 6.0 / 47.0 - 0.5, cubic_weights, -1);
        assert_eq!(d, &expected, "the descriptor grid read bicubically where grid_sample puts the keypoint");
        assert_eq!(decode(heatmap, (56, 44), Grid { data: &descriptors, channels: 2, height: gh, width: gw }, Grid { data: &reliability, channels: 1, height: gh, width: gw }, 1, false).len(), 1);
    }
}
