//! EXPERIMENT: keypoints refined on the image itself (original pixels), after detection.

use image::RgbImage;

use super::Keypoint;

fn gray(image: &RgbImage) -> Vec<f32> {
    image.pixels().map(|p| 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32).collect()
}

/// (moved, median move px)
pub fn refine_keypoints(image: &RgbImage, keypoints: &mut [Keypoint], mode: &str, window: f32) -> (usize, f32) {
    let (w, h) = (image.width() as i32, image.height() as i32);
    let g = gray(image);
    let at = |x: i32, y: i32| g[(y * w + x) as usize];
    let mut moves = Vec::new();
    for kp in keypoints.iter_mut() {
        let scale = kp.scale.max(1.0);
        let found = match mode {
            "forstner" => forstner(&at, w, h, (kp.x, kp.y), scale, window),
            "log" => log_peak(&at, w, h, (kp.x, kp.y), scale, window),
            _ => None,
        };
        if let Some((x, y)) = found {
            let d = ((x - kp.x).powi(2) + (y - kp.y).powi(2)).sqrt();
            let cap: f32 = std::env::var("SEMLOC_KP_CAP").ok().and_then(|v| v.parse().ok()).unwrap_or(0.75);
            if d <= cap * scale {
                kp.x = x;
                kp.y = y;
                moves.push(d);
            }
        }
    }
    moves.sort_by(|a, b| a.total_cmp(b));
    let median = if moves.is_empty() { 0.0 } else { moves[moves.len() / 2] };
    (moves.len(), median)
}

/// Förstner's point (OpenCV's cornerSubPix): the point where every gradient in the window
/// is orthogonal to the vector from it, iterated.
fn forstner(at: &impl Fn(i32, i32) -> f32, w: i32, h: i32, start: (f32, f32), scale: f32, window: f32) -> Option<(f32, f32)> {
    let half = (window * scale).round().max(2.0) as i32;
    let sigma = half as f32 / 1.5;
    let mut q = start;
    for _ in 0..10 {
        let (cx, cy) = (q.0.round() as i32, q.1.round() as i32);
        if cx - half - 1 < 0 || cy - half - 1 < 0 || cx + half + 1 >= w || cy + half + 1 >= h {
            return None;
        }
        let (mut a11, mut a12, mut a22, mut b1, mut b2) = (0f64, 0f64, 0f64, 0f64, 0f64);
        for y in cy - half..=cy + half {
            for x in cx - half..=cx + half {
                let gx = 0.5 * (at(x + 1, y) - at(x - 1, y)) as f64;
                let gy = 0.5 * (at(x, y + 1) - at(x, y - 1)) as f64;
                let r2 = (x as f32 - q.0).powi(2) + (y as f32 - q.1).powi(2);
                let wt = (-r2 / (2.0 * sigma * sigma)).exp() as f64;
                a11 += wt * gx * gx;
                a12 += wt * gx * gy;
                a22 += wt * gy * gy;
                b1 += wt * (gx * gx * x as f64 + gx * gy * y as f64);
                b2 += wt * (gx * gy * x as f64 + gy * gy * y as f64);
            }
        }
        let tr = a11 + a22;
        let disc = ((a11 - a22).powi(2) / 4.0 + a12 * a12).sqrt();
        let (l1, l2) = (tr / 2.0 + disc, tr / 2.0 - disc);
        if !(l1 > 0.0) || l2 < 0.2 * l1 {
            return None;
        }
        let det = a11 * a22 - a12 * a12;
        let n = (((a22 * b1 - a12 * b2) / det) as f32, ((a11 * b2 - a12 * b1) / det) as f32);
        let step = ((n.0 - q.0).powi(2) + (n.1 - q.1).powi(2)).sqrt();
        q = n;
        if step < 0.01 {
            break;
        }
    }
    Some(q)
}

/// The Laplacian-of-Gaussian response at sigma = window x scale, its extremum of the sign
/// at the keypoint found within a pixel, then a 2D quadratic fit (SIFT's localisation in
/// the image plane).
fn log_peak(at: &impl Fn(i32, i32) -> f32, w: i32, h: i32, start: (f32, f32), scale: f32, window: f32) -> Option<(f32, f32)> {
    let sigma = window * scale;
    let r = (3.0 * sigma).ceil() as i32 + 1;
    let kernel: Vec<f32> = (-r..=r).map(|i| (-(i * i) as f32 / (2.0 * sigma * sigma)).exp()).collect();
    let ksum: f32 = kernel.iter().sum();
    let kernel: Vec<f32> = kernel.iter().map(|k| k / ksum).collect();
    let blur = |x: i32, y: i32| -> Option<f32> {
        if x - r < 0 || y - r < 0 || x + r >= w || y + r >= h {
            return None;
        }
        let mut s = 0.0;
        for (j, kj) in kernel.iter().enumerate() {
            let yy = y - r + j as i32;
            let mut row = 0.0;
            for (i, ki) in kernel.iter().enumerate() {
                row += ki * at(x - r + i as i32, yy);
            }
            s += kj * row;
        }
        Some(s)
    };
    let (mut cx, mut cy) = (start.0.round() as i32, start.1.round() as i32);
    let response = |x: i32, y: i32| -> Option<f32> {
        let c = blur(x, y)?;
        Some(blur(x - 1, y)? + blur(x + 1, y)? + blur(x, y - 1)? + blur(x, y + 1)? - 4.0 * c)
    };
    let sign = response(cx, cy)?.signum();
    for _ in 0..3 {
        let mut best = (cx, cy, sign * response(cx, cy)?);
        for dy in -1..=1 {
            for dx in -1..=1 {
                let v = sign * response(cx + dx, cy + dy)?;
                if v > best.2 {
                    best = (cx + dx, cy + dy, v);
                }
            }
        }
        if (best.0, best.1) == (cx, cy) {
            break;
        }
        (cx, cy) = (best.0, best.1);
    }
    let v = |dx: i32, dy: i32| -> Option<f32> { Some(sign * response(cx + dx, cy + dy)?) };
    let c = v(0, 0)?;
    let (gx, gy) = (0.5 * (v(1, 0)? - v(-1, 0)?), 0.5 * (v(0, 1)? - v(0, -1)?));
    let hxx = v(1, 0)? - 2.0 * c + v(-1, 0)?;
    let hyy = v(0, 1)? - 2.0 * c + v(0, -1)?;
    let hxy = 0.25 * (v(1, 1)? - v(1, -1)? - v(-1, 1)? + v(-1, -1)?);
    let det = hxx * hyy - hxy * hxy;
    if !(det > 0.0 && hxx < 0.0) {
        return None;
    }
    let ox = -(hyy * gx - hxy * gy) / det;
    let oy = -(hxx * gy - hxy * gx) / det;
    if ox.abs() > 0.6 || oy.abs() > 0.6 {
        return None;
    }
    Some((cx as f32 + ox, cy as f32 + oy))
}
