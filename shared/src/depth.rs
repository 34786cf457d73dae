//! Monocular depth prediction: a relative depth map of unknown scale and offset, used by
//! the depth consistency verification (DCV, paper Sec. 2.4) for ordering only.


use crate::image::sample_bilinear;
use crate::image::ImageSizes;
use crate::model_runtime::{ModelCatalog, Precision, Task, TaskNetwork};
use crate::Result;

/// Relative depth at the network's resolution, sampled in original-image coordinates.
#[derive(Clone, Debug)]
pub struct DepthMap {
    pub width: usize,
    pub height: usize,
    pub values: Vec<f32>,
    scale_x: f32,
    scale_y: f32,
}

impl DepthMap {
    /// The map as numbers (width, height, the two scales, then the values), for a cache.
    pub fn to_f32s(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(4 + self.values.len());
        out.extend([self.width as f32, self.height as f32, self.scale_x, self.scale_y]);
        out.extend_from_slice(&self.values);
        out
    }

    /// The inverse of [`DepthMap::to_f32s`]; `None` for numbers that are not such a map.
    pub fn from_f32s(v: &[f32]) -> Option<DepthMap> {
        let &[w, h, scale_x, scale_y] = v.first_chunk::<4>()?;
        let values = &v[4..];
        let (width, height) = (w as usize, h as usize);
        let ok = width > 0 && height > 0 && values.len() == width * height && scale_x > 0.0 && scale_y > 0.0;
        ok.then(|| DepthMap { width, height, values: values.to_vec(), scale_x, scale_y })
    }

    /// Bilinear relative depth at original-image pixel (x, y).
    pub fn depth_at(&self, x: f32, y: f32) -> f32 {
        let mx = (x + 0.5) / self.scale_x - 0.5;
        let my = (y + 0.5) / self.scale_y - 0.5;
        sample_bilinear(&self.values, self.width, self.height, mx, my)
    }

    /// The depth resampled to the original image size, row-major ("resize the output back").
    pub fn at_image_resolution(&self, width: u32, height: u32) -> Vec<f32> {
        let mut out = Vec::with_capacity((width * height) as usize);
        for y in 0..height {
            for x in 0..width {
                out.push(self.depth_at(x as f32, y as f32));
            }
        }
        out
    }

    /// Mean depth over the band of rows [y0, y1) given as fractions of the height.
    pub fn band_mean(&self, y0: f32, y1: f32) -> f32 {
        let (a, b) = ((y0 * self.height as f32) as usize, ((y1 * self.height as f32) as usize).min(self.height));
        let rows = &self.values[a * self.width..b * self.width];
        rows.iter().sum::<f32>() / rows.len().max(1) as f32
    }
}

pub struct DepthPredictor {
    network: TaskNetwork,
}

impl DepthPredictor {
    /// The monocular depth model named `name`, else the manifest's first one.
    pub fn from_catalog(catalog: &ModelCatalog, name: Option<&str>, max_image_size: u32, precision: Precision) -> Result<Option<Self>> {
        TaskNetwork::from_catalog(catalog, Task::MonocularDepth, name, max_image_size, precision, 1)?.map(Self::new).transpose()
    }

    fn new(network: TaskNetwork) -> Result<Self> {
        let model = &network.model;
        let s = &model.outputs[0].shape;
        let ok = match s.len() {
            4 => s[1] == 1 || s[1] == -1,
            3 => true,
            _ => false,
        };
        if !ok {
            return Err(model.contract(format!("depth output has shape {s:?}; expected [1, 1, H, W] or [1, H, W]")));
        }
        Ok(DepthPredictor { network })
    }

    pub fn network(&self) -> &TaskNetwork {
        &self.network
    }

    /// What the output depends on besides the image: the model and the input size.
    pub fn fingerprint(&self) -> String {
        self.network.fingerprint("depth")
    }

    /// Relative depth of an image. Fixed-size models get the image resized to their size
    /// (aspect not kept); the map is sampled back in original coordinates.
    pub fn predict(&self, image: &ImageSizes) -> Result<DepthMap> {
        let (resized, input) = self.network.prepare(image);
        let (w, h) = (resized.image.width() as usize, resized.image.height() as usize);
        let model = &self.network.model;
        let values = model.run(&input, |out| {
            let d = out.single()?;
            let s = d.shape().to_vec();
            let (mh, mw) = (s[s.len() - 2], s[s.len() - 1]);
            if d.len() != mh * mw || mh < h || mw < w {
                return Err(model.contract(format!("depth output {s:?} does not cover the {h}x{w} input")));
            }
            let data: Vec<f32> = d.iter().copied().collect();
            let mut values = Vec::with_capacity(w * h);
            for y in 0..h {
                values.extend_from_slice(&data[y * mw..y * mw + w]);
            }
            if values.iter().any(|v| !v.is_finite()) {
                return Err(model.contract("depth output contains non-finite values".into()));
            }
            Ok(values)
        })?;
        Ok(DepthMap { width: w, height: h, values, scale_x: resized.scale_x, scale_y: resized.scale_y })
    }
}

/// Ranks (0 = smallest) of the values, ties by index.
fn ranks(v: &[f64]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&a, &b| v[a].total_cmp(&v[b]).then(a.cmp(&b)));
    let mut r = vec![0; v.len()];
    for (rank, &i) in order.iter().enumerate() {
        r[i] = rank;
    }
    r
}

/// The adaptive ordinal cost of DCV (Eq. 4), divided by its mean: for match k with
/// estimated depth EDV_k (Eq. 3, from the pose) and predicted depth PDV_k (from the depth
/// network), `C_k = |D[i] - D[j]|` where D holds the PDVs sorted ascending, i is the rank of
/// EDV_k among the EDVs and j the rank of PDV_k among the PDVs. Unlike a plain rank
/// difference, the cost is measured in the predicted depth's own spacing, so a swap of
/// two nearly equal depths costs little. All zeros when every cost is zero.
pub fn adaptive_ordinal_cost(estimated_depths: &[f64], predicted_depths: &[f64]) -> Vec<f64> {
    let n = estimated_depths.len().min(predicted_depths.len());
    if n == 0 {
        return Vec::new();
    }
    let (edv, pdv) = (&estimated_depths[..n], &predicted_depths[..n]);
    let mut sorted = pdv.to_vec();
    sorted.sort_by(f64::total_cmp);
    let (ri, rj) = (ranks(edv), ranks(pdv));
    let cost: Vec<f64> = (0..n).map(|k| (sorted[ri[k]] - sorted[rj[k]]).abs()).collect();
    let mean = cost.iter().sum::<f64>() / n as f64;
    if mean <= 0.0 {
        return vec![0.0; n];
    }
    cost.iter().map(|c| c / mean).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ordinal_cost_flags_the_match_whose_depth_order_is_wrong() {
        // Predicted depth is a monotone (non-linear) function of the true depth, except
        // for match 3, whose 3D point is far although the network sees it near.
        let edv = [1.0, 2.0, 3.0, 40.0, 5.0, 6.0, 7.0, 8.0];
        let pdv = [0.10, 0.18, 0.25, 0.05, 0.36, 0.40, 0.43, 0.45];
        let c = adaptive_ordinal_cost(&edv, &pdv);
        // By hand: D = sorted PDVs = [.05 .10 .18 .25 .36 .40 .43 .45]; EDV ranks
        // [0 1 2 7 3 4 5 6], PDV ranks [1 2 3 0 4 5 6 7]; |D[i] - D[j]| =
        // [.05 .08 .07 .40 .11 .04 .03 .02], mean 0.1.
        let by_hand = [0.5, 0.8, 0.7, 4.0, 1.1, 0.4, 0.3, 0.2];
        assert!(c.iter().zip(by_hand).all(|(a, b)| (a - b).abs() < 1e-9), "{c:?}");
        // A consistent ordering costs nothing, whatever the scale of the prediction.
        assert!(adaptive_ordinal_cost(&[1.0, 2.0, 3.0], &[10.0, 200.0, 3000.0]).iter().all(|&x| x == 0.0));
    }

    /// Two swaps of neighbouring ranks: the ordinary ordinal cost |i - j| cannot tell them
    /// apart; the adaptive one measures each in the predicted depth's own spacing, so the
    /// swap of two nearly equal depths costs little and the one across a gap costs much.
    #[test]
    fn the_adaptive_cost_differs_from_the_ordinary_one_where_depths_are_unevenly_spaced() {
        let pdv = [1.0, 1.01, 1.02, 5.0, 9.0];
        let edv = [2.0, 1.0, 3.0, 5.0, 4.0];
        let c = adaptive_ordinal_cost(&edv, &pdv);
        // D[i] - D[j]: 0.01, 0.01, 0, 4, 4 (mean 1.604).
        let mean = 8.02 / 5.0;
        let by_hand = [0.01 / mean, 0.01 / mean, 0.0, 4.0 / mean, 4.0 / mean];
        assert!(c.iter().zip(by_hand).all(|(a, b)| (a - b).abs() < 1e-9), "{c:?}");
        // The ordinary cost: ranks differ by one for all four swapped matches.
        let ordinary = [1.0, 1.0, 0.0, 1.0, 1.0];
        assert!(c[0] < 0.01 && c[3] > 2.4, "the two swaps cost differently: {c:?}, ordinary {ordinary:?}");
    }
}
