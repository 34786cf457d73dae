//! Robust 7-DoF similarity between two sets of corresponding 3D points (a map's frame to
//! a surveyed one): Umeyama's least squares ([`fit_similarity`]) on minimal samples of
//! three points inside the RANSAC loop, then on the inliers. The error of a pair is the
//! distance, in target units, between the transformed source point and its target.

use nalgebra::Vector3;

use super::ransac::{ransac, Estimator, RansacOptions, RansacReport, Scoring};
use crate::geometry::{fit_similarity, Similarity};

/// The [`Estimator`] for similarities from `from[i]` to `to[i]`.
pub struct SimilarityEstimator<'a> {
    pub from: &'a [Vector3<f64>],
    pub to: &'a [Vector3<f64>],
}

impl SimilarityEstimator<'_> {
    fn fit(&self, indices: &[usize]) -> Option<Similarity> {
        let from: Vec<Vector3<f64>> = indices.iter().map(|&i| self.from[i]).collect();
        let to: Vec<Vector3<f64>> = indices.iter().map(|&i| self.to[i]).collect();
        fit_similarity(&from, &to).filter(|s| s.scale.is_finite() && s.scale > 0.0)
    }
}

impl Estimator for SimilarityEstimator<'_> {
    type Model = Similarity;
    const SAMPLE_SIZE: usize = 3;

    fn num_data(&self) -> usize {
        self.from.len().min(self.to.len())
    }

    fn estimate_minimal(&self, sample: &[usize], models: &mut Vec<Similarity>) {
        models.extend(self.fit(sample));
    }

    fn estimate_nonminimal(&self, inliers: &[usize], _initial: &Similarity) -> Option<Similarity> {
        self.fit(inliers)
    }

    fn error_sq(&self, model: &Similarity, i: usize) -> f64 {
        (model.apply(&self.from[i]) - self.to[i]).norm_squared()
    }
}

/// RANSAC similarity from `from` to `to` with inliers within `opts.max_error_px` (here a
/// distance in target units), refined on its inliers. `None` for fewer than three pairs,
/// mismatched lengths, or only degenerate (collinear) samples.
pub fn estimate_similarity(from: &[Vector3<f64>], to: &[Vector3<f64>], opts: &RansacOptions) -> Option<RansacReport<Similarity>> {
    if from.len() != to.len() {
        return None;
    }
    ransac(&SimilarityEstimator { from, to }, opts, &Scoring::Inliers)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;
    use rand::{Rng, SeedableRng};

    fn truth() -> Similarity {
        Similarity { scale: 3.7, rotation: UnitQuaternion::from_euler_angles(-0.4, 0.9, 2.1), translation: Vector3::new(10.0, -2.0, 5.5) }
    }

    #[test]
    fn recovers_a_known_similarity_despite_gross_outliers() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let sim = truth();
        let from: Vec<Vector3<f64>> = (0..20).map(|_| Vector3::new(rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0), rng.random_range(-1.0..1.0))).collect();
        let mut to: Vec<Vector3<f64>> = from.iter().map(|p| sim.apply(p) + Vector3::new(rng.random_range(-0.01..0.01), rng.random_range(-0.01..0.01), rng.random_range(-0.01..0.01))).collect();
        // Six of twenty targets are wrong by metres (mislabelled cameras, a bad survey line).
        for (k, t) in to.iter_mut().enumerate().filter(|(k, _)| k % 3 == 0) {
            *t += Vector3::new(4.0 + k as f64, -3.0, 2.0);
        }
        let opts = RansacOptions { max_error_px: 0.1, ..Default::default() };
        let report = estimate_similarity(&from, &to, &opts).unwrap();
        assert_eq!(report.num_inliers, 13);
        for (k, &inlier) in report.inliers.iter().enumerate() {
            assert_eq!(inlier, k % 3 != 0, "pair {k}");
        }
        let fit = report.model;
        assert!((fit.scale - sim.scale).abs() < 1e-2 * sim.scale, "scale {}", fit.scale);
        assert!(fit.rotation.angle_to(&sim.rotation) < 1e-2);
        for p in &from {
            assert!((fit.apply(p) - sim.apply(p)).norm() < 0.05);
        }
        // Without RANSAC, the least-squares fit on everything is pulled metres away.
        let plain = fit_similarity(&from, &to).unwrap();
        assert!(from.iter().any(|p| (plain.apply(p) - sim.apply(p)).norm() > 0.5));
    }

    #[test]
    fn collinear_or_too_few_points_give_no_model() {
        let sim = truth();
        let line: Vec<Vector3<f64>> = (0..6).map(|k| Vector3::new(k as f64, 2.0 * k as f64, 0.5 * k as f64)).collect();
        let to: Vec<Vector3<f64>> = line.iter().map(|p| sim.apply(p)).collect();
        assert!(estimate_similarity(&line, &to, &RansacOptions { max_error_px: 0.1, ..Default::default() }).is_none());
        assert!(estimate_similarity(&line[..2], &to[..2], &RansacOptions::default()).is_none());
        assert!(estimate_similarity(&line[..3], &to[..2], &RansacOptions::default()).is_none());
    }
}
