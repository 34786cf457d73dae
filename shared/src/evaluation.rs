//! Evaluation measures. Matching accuracy against a known homography, as in HPatches
//! (the paper's Fig. 3); pose errors join with the localizer.

use nalgebra::Matrix3;

use crate::features::Keypoint;
use crate::geometry::apply_homography;
use crate::matching::Match;

/// Reprojection error, in pixels of the second image, of each match under the true
/// homography `h` from the first image to the second.
pub fn match_errors(first: &[Keypoint], second: &[Keypoint], matches: &[Match], h: &Matrix3<f64>) -> Vec<f64> {
    matches
        .iter()
        .map(|m| {
            let a = &first[m.query as usize];
            let b = &second[m.train as usize];
            match apply_homography(h, a.x as f64, a.y as f64) {
                Some((x, y)) => ((x - b.x as f64).powi(2) + (y - b.y as f64).powi(2)).sqrt(),
                None => f64::INFINITY,
            }
        })
        .collect()
}

/// Fraction of errors at most each threshold (0 when there are no matches).
pub fn accuracy_at(errors: &[f64], thresholds: &[f64]) -> Vec<f64> {
    thresholds
        .iter()
        .map(|&t| if errors.is_empty() { 0.0 } else { errors.iter().filter(|&&e| e <= t).count() as f64 / errors.len() as f64 })
        .collect()
}

/// Keeps the keypoints of `set` whose image under `h` falls inside a `width` x `height`
/// image (the covisible part), returning their indices.
pub fn covisible(keypoints: &[Keypoint], h: &Matrix3<f64>, width: u32, height: u32) -> Vec<usize> {
    keypoints
        .iter()
        .enumerate()
        .filter(|(_, k)| {
            apply_homography(h, k.x as f64, k.y as f64)
                .is_some_and(|(x, y)| x >= 0.0 && y >= 0.0 && x <= width as f64 - 1.0 && y <= height as f64 - 1.0)
        })
        .map(|(i, _)| i)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kp(x: f32, y: f32) -> Keypoint {
        Keypoint { x, y, scale: 1.0, score: 1.0, reliability: 1.0, repeatability: 1.0 }
    }

    #[test]
    fn errors_and_accuracy_under_a_translation() {
        let h = Matrix3::new(1.0, 0.0, 10.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
        let a = [kp(0.0, 0.0), kp(5.0, 5.0)];
        let b = [kp(10.0, 0.0), kp(15.0, 9.0)];
        let m = [Match { query: 0, train: 0, similarity: 1.0 }, Match { query: 1, train: 1, similarity: 1.0 }];
        let e = match_errors(&a, &b, &m, &h);
        assert_eq!(e, vec![0.0, 4.0]);
        assert_eq!(accuracy_at(&e, &[1.0, 4.0]), vec![0.5, 1.0]);
        assert_eq!(covisible(&a, &h, 12, 12), vec![0]);
    }
}
