//! ALIKED (Zhao et al., IEEE TIM 2023, "ALIKED: A Lighter Keypoint and Descriptor
//! Extraction Network via Deformable Transformation"): a graph that gives the keypoints
//! themselves rather than dense maps. Its detector (DKD) keeps the 5x5 non-maximum-
//! suppressed peaks of a full-resolution score map, drops a border of 2 pixels, ranks
//! them and moves each by the soft-argmax of the 5x5 scores around it, so that keypoints
//! come out sub-pixel by construction; its descriptor head (SDDH) reads each keypoint's
//! descriptor at learned offsets around it. The graph's outputs are ranked by score:
//!
//! - `keypoints [K,2]` (x, y) in input pixels;
//! - `scores [K]` the score map at each keypoint's integer peak, in [0, 1], descending,
//!   0 on padding rows (an image with fewer than K peaks);
//! - `descriptors [K,D]` L2-normalised.
//!
//! Decoding is the reference code's: keep the keypoints above its detection threshold,
//! the first `max_keypoints` of them. The input is padded to a multiple of 32 with its
//! edge pixels ([`crate::image::to_network_input`]); keypoints the graph found in the
//! padding are dropped.

use super::Keypoint;

/// Its backbone pools to 1/32 of the input: height and width are padded to multiples of this.
pub const SIZE_MULTIPLE: u32 = 32;
/// Scores a keypoint must exceed: the reference code's default `detection_threshold`.
/// Kept by measurement: every keypoint of the graph's 4,096 instead (threshold 0) moved
/// strecha's medians (every image a query once, aliked-n16 at 1024 px, 3 seeds) from
/// 0.0014 / 0.0075 m (fountain-P11 / Herz-Jesus-P25) to 0.0018 / 0.0071 m, and without
/// keypoint rays from 0.0029 / 0.0059 m to 0.0033 / 0.0063 m.
pub const DETECTION_THRESHOLD: f32 = 0.2;
/// Plain mutual nearest neighbours, no threshold on the cosine. Measured: on strecha's
/// neighbouring pairs (1024 px, against the survey's epipolar geometry) a cosine above
/// 0.7 drops most wrong matches (Herz-Jesus-P25: 16.5 % of them beyond 4 px, 2.9 % with
/// it) but also 3-6 % of the right ones (within 1 px); RANSAC removes the wrong ones
/// anyway, and the poses were worse with it (the same runs: 0.0018 / 0.0076 m against
/// 0.0014 / 0.0075 m).
pub const MIN_MATCH_COSINE: Option<f32> = None;

/// The first `max_keypoints` keypoints of one ALIKED output (rows of `keypoints`, `scores`
/// and `descriptors`, ranked as the graph gives them) whose score is above
/// [`DETECTION_THRESHOLD`] and whose position lies in the top-left `valid` = (width,
/// height) of the input (the image without its padding), in network-input pixels, with
/// their descriptors. The keypoint's `repeatability` is its score and its `reliability` 1.
pub fn decode(keypoints: &[f32], scores: &[f32], descriptors: &[f32], dim: usize, valid: (usize, usize), max_keypoints: usize) -> Vec<(Keypoint, Vec<f32>)> {
    let inside = |x: f32, y: f32| x >= -0.5 && y >= -0.5 && x < valid.0 as f32 - 0.5 && y < valid.1 as f32 - 0.5;
    keypoints
        .chunks_exact(2)
        .zip(scores)
        .zip(descriptors.chunks_exact(dim))
        .filter(|((xy, &score), _)| score > DETECTION_THRESHOLD && inside(xy[0], xy[1]))
        .take(max_keypoints)
        .map(|((xy, &score), d)| (Keypoint { x: xy[0], y: xy[1], scale: 1.0, score, reliability: 1.0, repeatability: score }, d.to_vec()))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_ranked_keypoints_above_the_threshold_and_inside_the_image() {
        // Rows: a strong keypoint, one in the padding (x past the 100-pixel-wide image),
        // one at the threshold, a weaker one, and a padding row of score 0.
        let keypoints = [10.25, 20.5, 101.0, 5.0, 30.0, 40.0, 50.75, 60.0, 0.0, 0.0];
        let scores = [0.9, 0.8, DETECTION_THRESHOLD, 0.1, 0.0];
        let descriptors: Vec<f32> = (0..10).map(|v| v as f32).collect();
        let out = decode(&keypoints, &scores, &descriptors, 2, (100, 80), 10);
        assert_eq!(out.len(), 1, "only the first is above the threshold and inside: {out:?}");
        let (k, d) = &out[0];
        assert_eq!((k.x, k.y, k.score, k.reliability, k.repeatability), (10.25, 20.5, 0.9, 1.0, 0.9));
        assert_eq!(d, &[0.0, 1.0]);
        let scores = [0.9, 0.8, 0.7, 0.6, 0.0];
        let kept: Vec<f32> = decode(&keypoints, &scores, &descriptors, 2, (100, 80), 2).iter().map(|(k, _)| k.x).collect();
        assert_eq!(kept, [10.25, 30.0], "the budget takes the best, the padded one skipped");
        assert_eq!(decode(&keypoints, &scores, &descriptors, 2, (120, 80), 10).len(), 4, "inside a wider image");
    }
}
