//! Pictures a person reads like the paper's figures: a query beside a database image with
//! matches drawn (Fig. 2: kept in cyan, rejected by SCC in red; yellow for matches the
//! map's calibration keeps where the paper's plain rule would reject them), and a depth map in a jet
//! colour map beside the query with its inliers coloured by DCV (Fig. 4).

use ::image::{imageops, Rgb, RgbImage};
use imageproc::drawing::{draw_filled_circle_mut, draw_line_segment_mut};

use crate::depth::DepthMap;

pub const CYAN: Rgb<u8> = Rgb([0, 255, 255]);
pub const RED: Rgb<u8> = Rgb([255, 40, 40]);
pub const YELLOW: Rgb<u8> = Rgb([255, 220, 0]);

/// The jet colour map on [0, 1] (blue, cyan, yellow, red).
pub fn jet(v: f32) -> Rgb<u8> {
    let v = v.clamp(0.0, 1.0);
    let channel = |offset: f32| ((1.5 - (4.0 * v - offset).abs()).clamp(0.0, 1.0) * 255.0) as u8;
    Rgb([channel(3.0), channel(2.0), channel(1.0)])
}

/// Two images side by side at a common height; returns the canvas and, per image, its
/// scale and horizontal offset, to place original-image points on the canvas.
fn side_by_side(left: &RgbImage, right: &RgbImage, height: u32) -> (RgbImage, [(f32, f32); 2]) {
    let scale_of = |img: &RgbImage| height as f32 / img.height() as f32;
    let (sl, sr) = (scale_of(left), scale_of(right));
    let lw = (left.width() as f32 * sl).round() as u32;
    let rw = (right.width() as f32 * sr).round() as u32;
    let mut canvas = RgbImage::new(lw + rw, height);
    imageops::replace(&mut canvas, &imageops::resize(left, lw, height, imageops::FilterType::Triangle), 0, 0);
    imageops::replace(&mut canvas, &imageops::resize(right, rw, height, imageops::FilterType::Triangle), lw as i64, 0);
    (canvas, [(sl, 0.0), (sr, lw as f32)])
}

fn place(p: (f32, f32), t: (f32, f32)) -> (f32, f32) {
    ((p.0 + 0.5) * t.0 - 0.5 + t.1, (p.1 + 0.5) * t.0 - 0.5)
}

/// One match to draw: query point, database point (pixels of each image), colour.
pub type MatchLine = ((f32, f32), (f32, f32), Rgb<u8>);

/// The query (left) beside a database image (right), with one line per match from the
/// query point to the database point, in the given colour; rejected lines are drawn first
/// so that kept ones stay visible.
pub fn matches_figure(query: &RgbImage, database: &RgbImage, matches: &[MatchLine], height: u32) -> RgbImage {
    let (mut canvas, t) = side_by_side(query, database, height);
    let mut ordered: Vec<&MatchLine> = matches.iter().collect();
    ordered.sort_by_key(|m| m.2 == CYAN);
    for (a, b, colour) in ordered {
        let (pa, pb) = (place(*a, t[0]), place(*b, t[1]));
        draw_line_segment_mut(&mut canvas, pa, pb, *colour);
        draw_filled_circle_mut(&mut canvas, (pa.0 as i32, pa.1 as i32), 2, *colour);
        draw_filled_circle_mut(&mut canvas, (pb.0 as i32, pb.1 as i32), 2, *colour);
    }
    canvas
}

/// The predicted depth in jet colours (left, near blue, far red, normalised between its
/// 2nd and 98th percentiles) beside the query (right) with each point in its colour.
pub fn depth_figure(query: &RgbImage, depth: &DepthMap, points: &[((f32, f32), Rgb<u8>)], height: u32) -> RgbImage {
    let (w, h) = (query.width(), query.height());
    let values = depth.at_image_resolution(w, h);
    let mut sorted: Vec<f32> = values.iter().copied().filter(|v| v.is_finite()).collect();
    sorted.sort_by(f32::total_cmp);
    let (lo, hi) = match sorted.len() {
        0 => (0.0, 1.0),
        n => (sorted[n / 50], sorted[n - 1 - n / 50].max(sorted[n / 50] + 1e-6)),
    };
    let coloured = RgbImage::from_fn(w, h, |x, y| jet((values[(y * w + x) as usize] - lo) / (hi - lo)));
    let (mut canvas, t) = side_by_side(&coloured, query, height);
    for (p, colour) in points {
        let q = place(*p, t[1]);
        draw_filled_circle_mut(&mut canvas, (q.0 as i32, q.1 as i32), 3, *colour);
    }
    canvas
}

/// An image with points drawn on it in their colours (as a map image with the points
/// that vanished in red and the kept ones in cyan, `mapper changes`), red drawn last
/// so that the change stands out.
pub fn points_figure(image: &RgbImage, points: &[((f32, f32), Rgb<u8>)]) -> RgbImage {
    let mut canvas = image.clone();
    let radius = (image.width().max(image.height()) / 320).max(2) as i32;
    let mut ordered: Vec<&((f32, f32), Rgb<u8>)> = points.iter().collect();
    ordered.sort_by_key(|p| p.1 == RED);
    for ((x, y), colour) in ordered {
        draw_filled_circle_mut(&mut canvas, (x.round() as i32, y.round() as i32), radius, *colour);
    }
    canvas
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jet_runs_from_blue_to_red() {
        assert_eq!(jet(0.0), Rgb([0, 0, 127]));
        assert_eq!(jet(1.0), Rgb([127, 0, 0]));
        assert_eq!(jet(0.5).0[1], 255);
    }

    #[test]
    fn matches_are_drawn_at_their_places() {
        let q = RgbImage::new(100, 50);
        let d = RgbImage::new(200, 100);
        let fig = matches_figure(&q, &d, &[((10.0, 10.0), (100.0, 50.0), CYAN)], 50);
        assert_eq!(fig.dimensions(), (200, 50));
        assert_eq!(*fig.get_pixel(10, 10), CYAN);
        assert_eq!(*fig.get_pixel(150, 25), CYAN);
    }
}
