//! Non-maximum suppression on dense score maps.

/// Pixels that are the maximum of their (2r+1)x(2r+1) window and at least `threshold`,
/// as (x, y, value). `valid_width`/`valid_height` limit the search to the unpadded part
/// of a map of row length `width`.
pub fn local_maxima(
    map: &[f32],
    width: usize,
    valid_width: usize,
    valid_height: usize,
    radius: usize,
    threshold: f32,
) -> Vec<(usize, usize, f32)> {
    let w = valid_width;
    let h = valid_height;
    if w == 0 || h == 0 {
        return Vec::new();
    }
    // Separable max filter: rows, then columns.
    let mut row_max = vec![f32::NEG_INFINITY; w * h];
    for y in 0..h {
        let row = &map[y * width..y * width + w];
        for x in 0..w {
            let lo = x.saturating_sub(radius);
            let hi = (x + radius + 1).min(w);
            row_max[y * w + x] = row[lo..hi].iter().copied().fold(f32::NEG_INFINITY, f32::max);
        }
    }
    let mut out = Vec::new();
    for y in 0..h {
        let lo = y.saturating_sub(radius);
        let hi = (y + radius + 1).min(h);
        for x in 0..w {
            let v = map[y * width + x];
            if v < threshold || !v.is_finite() {
                continue;
            }
            let window_max = (lo..hi).map(|yy| row_max[yy * w + x]).fold(f32::NEG_INFINITY, f32::max);
            if v >= window_max {
                out.push((x, y, v));
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_isolated_peaks_and_suppresses_neighbours() {
        let (w, h) = (10, 8);
        let mut map = vec![0.0f32; w * h];
        map[2 * w + 3] = 1.0;
        map[2 * w + 4] = 0.9; // inside the 3x3 window of the first peak
        map[6 * w + 8] = 0.8;
        let peaks = local_maxima(&map, w, w, h, 1, 0.5);
        assert_eq!(peaks, vec![(3, 2, 1.0), (8, 6, 0.8)]);
        // a larger radius keeps only the global peak of the neighbourhood
        let mut map2 = map.clone();
        map2[2 * w + 6] = 0.95;
        let peaks = local_maxima(&map2, w, w, h, 2, 0.5);
        assert_eq!(peaks, vec![(3, 2, 1.0), (6, 2, 0.95), (8, 6, 0.8)]);
        // radius 3 lets the stronger peak suppress the one three pixels away
        let peaks = local_maxima(&map2, w, w, h, 3, 0.5);
        assert_eq!(peaks, vec![(3, 2, 1.0), (8, 6, 0.8)]);
    }

    #[test]
    fn respects_valid_region() {
        let (w, h) = (6, 6);
        let mut map = vec![0.0f32; w * h];
        map[5 * w + 5] = 1.0;
        assert!(local_maxima(&map, w, 4, 4, 1, 0.5).is_empty());
    }
}
