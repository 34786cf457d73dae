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

/// The sub-pixel offset of the peak at integer `(x, y)` of a score map (row length
/// `width`, valid region `valid_width` x `valid_height`): on each axis, the vertex of the
/// parabola through the peak and its two neighbours,
/// `(s[-1] - s[+1]) / (2 (s[-1] - 2 s[0] + s[+1]))`, clamped to half a pixel. An axis on
/// the map's border, or where the three values do not curve down (a plateau), keeps the
/// integer position.
pub fn refine_peak(map: &[f32], width: usize, valid_width: usize, valid_height: usize, x: usize, y: usize) -> (f32, f32) {
    let at = |xx: usize, yy: usize| map[yy * width + xx];
    let vertex = |before: f32, peak: f32, after: f32| {
        let curvature = before - 2.0 * peak + after;
        if curvature < -f32::EPSILON && before.is_finite() && after.is_finite() {
            (0.5 * (before - after) / curvature).clamp(-0.5, 0.5)
        } else {
            0.0
        }
    };
    let peak = at(x, y);
    let dx = if x > 0 && x + 1 < valid_width { vertex(at(x - 1, y), peak, at(x + 1, y)) } else { 0.0 };
    let dy = if y > 0 && y + 1 < valid_height { vertex(at(x, y - 1), peak, at(x, y + 1)) } else { 0.0 };
    (dx, dy)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sampled_peak_is_found_between_the_pixels() {
        // A paraboloid (exact for the fit) and a Gaussian blob (as a detector's response),
        // each centred at known sub-pixel positions.
        let (w, h) = (16, 12);
        for (cx, cy) in [(6.3f32, 5.0f32), (7.0, 4.75), (8.45, 6.55), (9.6, 3.4)] {
            let paraboloid: Vec<f32> = (0..h).flat_map(|y| (0..w).map(move |x| 10.0 - (x as f32 - cx).powi(2) - 2.0 * (y as f32 - cy).powi(2))).collect();
            let (x, y) = (cx.round() as usize, cy.round() as usize);
            let (dx, dy) = refine_peak(&paraboloid, w, w, h, x, y);
            assert!((x as f32 + dx - cx).abs() < 1e-4 && (y as f32 + dy - cy).abs() < 1e-4, "paraboloid at ({cx}, {cy}): ({}, {})", x as f32 + dx, y as f32 + dy);
            let blob: Vec<f32> = (0..h).flat_map(|y| (0..w).map(move |x| (-((x as f32 - cx).powi(2) + (y as f32 - cy).powi(2)) / (2.0 * 1.2f32.powi(2))).exp())).collect();
            let (dx, dy) = refine_peak(&blob, w, w, h, x, y);
            let (ex, ey) = ((x as f32 + dx - cx).abs(), (y as f32 + dy - cy).abs());
            let (ix, iy) = ((x as f32 - cx).abs(), (y as f32 - cy).abs());
            assert!(ex < 0.1 && ey < 0.1 && ex <= ix + 1e-6 && ey <= iy + 1e-6, "Gaussian at ({cx}, {cy}): error ({ex}, {ey}) against ({ix}, {iy}) at the pixel");
        }
    }

    #[test]
    fn borders_and_plateaus_keep_the_pixel() {
        let (w, h) = (5, 4);
        let mut map = vec![0.0f32; w * h];
        map[0] = 1.0; // a corner peak
        map[w + 1] = 1.0; // 2 x 1 plateau: the parabola does not curve on x
        map[w + 2] = 1.0;
        assert_eq!(refine_peak(&map, w, w, h, 0, 0), (0.0, 0.0));
        let (dx, dy) = refine_peak(&map, w, w, h, 1, 1);
        assert_eq!(dx, 0.5, "between two equal pixels: half-way, the clamp");
        assert_eq!(dy, 0.0, "zero on both sides in y: a symmetric peak");
        // At the edge of the valid region (the padding beyond is not read).
        map[2 * w + 3] = 2.0;
        map[2 * w + 4] = 5.0;
        assert_eq!(refine_peak(&map, w, 4, h, 3, 2).0, 0.0);
    }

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
