//! Labels as a segmentation model with a known confusion would give them: each true
//! label replaced by one drawn from its row of a confusion matrix. A map built on labels
//! corrupted this way has a known truth to measure the mapper's estimate of the model's
//! confusion against (`shared::network_calibration`).

use rand::{Rng, SeedableRng};

/// `rows[t]`: for true label t, the labels it is seen as, with their probabilities (a
/// label without a row is seen as itself).
#[derive(Clone, Debug, Default)]
pub struct LabelConfusion {
    pub rows: std::collections::BTreeMap<u8, Vec<(u8, f64)>>,
}

impl LabelConfusion {
    /// The probability that true label `t` is seen as `seen`.
    pub fn probability(&self, t: u8, seen: u8) -> f64 {
        match self.rows.get(&t) {
            Some(row) => row.iter().filter(|(l, _)| *l == seen).map(|(_, p)| p).sum(),
            None => (t == seen) as u8 as f64,
        }
    }

    /// `labels` with each entry drawn from its row, deterministically from `seed`.
    pub fn corrupt(&self, labels: &[u8], seed: u64) -> Vec<u8> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        labels
            .iter()
            .map(|&t| {
                let Some(row) = self.rows.get(&t) else { return t };
                let mut u: f64 = rng.random::<f64>() * row.iter().map(|(_, p)| p).sum::<f64>();
                for &(l, p) in row {
                    if u < p {
                        return l;
                    }
                    u -= p;
                }
                row.last().map(|r| r.0).unwrap_or(t)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn corrupted_labels_follow_the_confusion() {
        let confusion = LabelConfusion { rows: [(2, vec![(2, 0.7), (13, 0.3)])].into() };
        let labels = vec![2u8; 20_000].into_iter().chain(vec![0u8; 100]).collect::<Vec<_>>();
        let seen = confusion.corrupt(&labels, 5);
        let as_car = seen[..20_000].iter().filter(|&&l| l == 13).count() as f64 / 20_000.0;
        assert!((as_car - 0.3).abs() < 0.015, "{as_car}");
        assert!(seen[20_000..].iter().all(|&l| l == 0), "a label without a row stays");
        assert_eq!(confusion.corrupt(&labels, 5), seen);
        assert_eq!((confusion.probability(2, 13), confusion.probability(0, 0), confusion.probability(0, 2)), (0.3, 1.0, 0.0));
    }
}
