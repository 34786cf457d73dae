//! Homographies: the normalised direct linear transform (Hartley and Zisserman, Alg. 4.2)
//! as minimal (4 points) and non-minimal solver, the transfer error, and RANSAC estimation
//! of the homography between two images (as used for the paper's SCW inlier count `S_c`).

use nalgebra::{DMatrix, Matrix3, SMatrix};

use super::ransac::{ransac, Estimator, RansacOptions, RansacReport, Scoring};
use crate::geometry::apply_homography;

/// The homography `H` with `dst ~ H src`, by the normalised DLT (Hartley normalisation of
/// each point set, the null vector of the 2n x 9 system by SVD, de-normalisation), scaled
/// so that `H[(2, 2)] = 1` when that is not (near) zero, else to unit Frobenius norm.
/// `None` with fewer than 4 points, mismatched lengths, non-finite input, or a degenerate
/// configuration (three of four points collinear, all points collinear, a rank-deficient
/// system or a singular result).
pub fn homography_dlt(src: &[(f64, f64)], dst: &[(f64, f64)]) -> Option<Matrix3<f64>> {
    if src.len() != dst.len() {
        return None;
    }
    dlt_indexed(src, dst, &Indices::All(src.len()))
}

/// Squared distance in the destination image between `H src` and `dst`; infinite when
/// `src` maps to infinity.
#[inline]
pub fn transfer_error_sq(h: &Matrix3<f64>, src: (f64, f64), dst: (f64, f64)) -> f64 {
    match apply_homography(h, src.0, src.1) {
        Some((x, y)) => (x - dst.0).powi(2) + (y - dst.1).powi(2),
        None => f64::INFINITY,
    }
}

/// RANSAC homography from `src` to `dst` (Eq. 5 inlier counting), the error being the
/// transfer error in pixels in the destination image. `None` for fewer than four
/// correspondences, mismatched lengths, or no model.
pub fn estimate_homography(src: &[(f64, f64)], dst: &[(f64, f64)], opts: &RansacOptions) -> Option<RansacReport<Matrix3<f64>>> {
    estimate_homography_scored(src, dst, opts, &Scoring::Inliers)
}

/// [`estimate_homography`] with a choice of scoring (Eq. 5 or the weighted Eq. 6).
pub fn estimate_homography_scored(
    src: &[(f64, f64)],
    dst: &[(f64, f64)],
    opts: &RansacOptions,
    scoring: &Scoring,
) -> Option<RansacReport<Matrix3<f64>>> {
    if src.len() != dst.len() {
        return None;
    }
    ransac(&HomographyEstimator { src, dst }, opts, scoring)
}

/// The [`Estimator`] for homographies: 4-point DLT, DLT on the inliers, transfer error.
pub struct HomographyEstimator<'a> {
    pub src: &'a [(f64, f64)],
    pub dst: &'a [(f64, f64)],
}

impl Estimator for HomographyEstimator<'_> {
    type Model = Matrix3<f64>;
    const SAMPLE_SIZE: usize = 4;

    fn num_data(&self) -> usize {
        self.src.len().min(self.dst.len())
    }

    fn estimate_minimal(&self, sample: &[usize], models: &mut Vec<Matrix3<f64>>) {
        models.extend(dlt_indexed(self.src, self.dst, &Indices::Some(sample)));
    }

    fn estimate_nonminimal(&self, inliers: &[usize], _initial: &Matrix3<f64>) -> Option<Matrix3<f64>> {
        dlt_indexed(self.src, self.dst, &Indices::Some(inliers))
    }

    #[inline]
    fn error_sq(&self, h: &Matrix3<f64>, i: usize) -> f64 {
        transfer_error_sq(h, self.src[i], self.dst[i])
    }
}

enum Indices<'a> {
    All(usize),
    Some(&'a [usize]),
}

impl Indices<'_> {
    fn len(&self) -> usize {
        match self {
            Indices::All(n) => *n,
            Indices::Some(s) => s.len(),
        }
    }
    #[inline]
    fn get(&self, k: usize) -> usize {
        match self {
            Indices::All(_) => k,
            Indices::Some(s) => s[k],
        }
    }
}

/// Hartley normalisation: (centroid x, centroid y, scale) bringing the mean distance to
/// the centroid to sqrt(2).
fn normalisation(pts: &[(f64, f64)], idx: &Indices) -> Option<(f64, f64, f64)> {
    let n = idx.len() as f64;
    let (mut cx, mut cy) = (0.0, 0.0);
    for k in 0..idx.len() {
        let (x, y) = pts[idx.get(k)];
        cx += x;
        cy += y;
    }
    cx /= n;
    cy /= n;
    let mut d = 0.0;
    for k in 0..idx.len() {
        let (x, y) = pts[idx.get(k)];
        d += ((x - cx).powi(2) + (y - cy).powi(2)).sqrt();
    }
    d /= n;
    (d > 0.0 && d.is_finite()).then(|| (cx, cy, std::f64::consts::SQRT_2 / d))
}

/// Twice the signed area of a triangle.
fn area2(a: (f64, f64), b: (f64, f64), c: (f64, f64)) -> f64 {
    (b.0 - a.0) * (c.1 - a.1) - (b.1 - a.1) * (c.0 - a.0)
}

fn dlt_indexed(src: &[(f64, f64)], dst: &[(f64, f64)], idx: &Indices) -> Option<Matrix3<f64>> {
    let n = idx.len();
    if n < 4 {
        return None;
    }
    let (sx, sy, ss) = normalisation(src, idx)?;
    let (dx, dy, ds) = normalisation(dst, idx)?;
    let norm = |k: usize| {
        let i = idx.get(k);
        (((src[i].0 - sx) * ss, (src[i].1 - sy) * ss), ((dst[i].0 - dx) * ds, (dst[i].1 - dy) * ds))
    };
    let rows = |k: usize| {
        let ((x, y), (u, v)) = norm(k);
        ([0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v], [x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y, -u])
    };
    let (h, sv) = if n == 4 {
        // Minimal case: no three points collinear in either image.
        let p: [((f64, f64), (f64, f64)); 4] = std::array::from_fn(norm);
        for (a, b, c) in [(0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)] {
            if area2(p[a].0, p[b].0, p[c].0).abs() < 1e-8 || area2(p[a].1, p[b].1, p[c].1).abs() < 1e-8 {
                return None;
            }
        }
        // 8 x 9, padded with a zero row to a square, allocation-free SVD.
        let mut a = SMatrix::<f64, 9, 9>::zeros();
        for k in 0..4 {
            let (r1, r2) = rows(k);
            for j in 0..9 {
                a[(2 * k, j)] = r1[j];
                a[(2 * k + 1, j)] = r2[j];
            }
        }
        let svd = a.svd(false, true);
        let vt = svd.v_t?;
        let sv: [f64; 9] = std::array::from_fn(|j| svd.singular_values[j]);
        let k = argmin(&sv);
        (std::array::from_fn::<f64, 9, _>(|j| vt[(k, j)]), sv)
    } else {
        let mut a = DMatrix::<f64>::zeros(2 * n, 9);
        for k in 0..n {
            let (r1, r2) = rows(k);
            for j in 0..9 {
                a[(2 * k, j)] = r1[j];
                a[(2 * k + 1, j)] = r2[j];
            }
        }
        if !a.iter().all(|v| v.is_finite()) {
            return None;
        }
        let svd = a.svd(false, true);
        let vt = svd.v_t?;
        let sv: [f64; 9] = std::array::from_fn(|j| svd.singular_values[j]);
        let k = argmin(&sv);
        (std::array::from_fn::<f64, 9, _>(|j| vt[(k, j)]), sv)
    };
    // A second (near-)null vector means the points do not determine H.
    let mut sorted = sv;
    sorted.sort_by(|a, b| a.total_cmp(b));
    if !(sorted[1] > 1e-9 * sorted[8]) {
        return None;
    }
    let hn = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
    let t_src = Matrix3::new(ss, 0.0, -ss * sx, 0.0, ss, -ss * sy, 0.0, 0.0, 1.0);
    let t_dst_inv = Matrix3::new(1.0 / ds, 0.0, dx, 0.0, 1.0 / ds, dy, 0.0, 0.0, 1.0);
    let mut hm = t_dst_inv * hn * t_src;
    let fro = hm.norm();
    if !(fro > 0.0 && fro.is_finite()) {
        return None;
    }
    hm /= fro;
    if hm.determinant().abs() < 1e-12 || !(hn.determinant().abs() > 1e-10) {
        return None;
    }
    if hm[(2, 2)].abs() > 1e-9 {
        hm /= hm[(2, 2)];
    }
    hm.iter().all(|v| v.is_finite()).then_some(hm)
}

fn argmin(v: &[f64]) -> usize {
    let mut k = 0;
    for (i, x) in v.iter().enumerate() {
        if *x < v[k] {
            k = i;
        }
    }
    k
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::similarity_about;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    fn random_h(rng: &mut ChaCha8Rng) -> Matrix3<f64> {
        let mut h = similarity_about(320.0, 240.0, rng.random_range(-30.0..30.0), rng.random_range(0.7..1.4));
        h[(0, 2)] += rng.random_range(-40.0..40.0);
        h[(1, 2)] += rng.random_range(-40.0..40.0);
        h[(2, 0)] = rng.random_range(-4e-4..4e-4);
        h[(2, 1)] = rng.random_range(-4e-4..4e-4);
        h / h[(2, 2)]
    }

    fn max_transfer(h: &Matrix3<f64>, truth: &Matrix3<f64>) -> f64 {
        let mut worst: f64 = 0.0;
        for x in (0..=640).step_by(80) {
            for y in (0..=480).step_by(80) {
                let p = apply_homography(truth, x as f64, y as f64).unwrap();
                worst = worst.max(transfer_error_sq(h, (x as f64, y as f64), p).sqrt());
            }
        }
        worst
    }

    #[test]
    fn dlt_is_exact_on_four_and_many_points() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for _ in 0..200 {
            let h = random_h(&mut rng);
            let src: Vec<(f64, f64)> = (0..4).map(|_| (rng.random_range(0.0..640.0), rng.random_range(0.0..480.0))).collect();
            let dst: Vec<(f64, f64)> = src.iter().map(|&(x, y)| apply_homography(&h, x, y).unwrap()).collect();
            let Some(est) = homography_dlt(&src, &dst) else {
                // Only (near-)degenerate random quadruples may fail.
                continue;
            };
            for k in 0..4 {
                assert!(transfer_error_sq(&est, src[k], dst[k]) < 1e-12);
            }
        }
        let h = random_h(&mut rng);
        let noise = Normal::new(0.0, 1.0).unwrap();
        let src: Vec<(f64, f64)> = (0..200).map(|_| (rng.random_range(0.0..640.0), rng.random_range(0.0..480.0))).collect();
        let exact: Vec<(f64, f64)> = src.iter().map(|&(x, y)| apply_homography(&h, x, y).unwrap()).collect();
        assert!(max_transfer(&homography_dlt(&src, &exact).unwrap(), &h) < 1e-6);
        let noisy: Vec<(f64, f64)> = exact.iter().map(|&(x, y)| (x + noise.sample(&mut rng), y + noise.sample(&mut rng))).collect();
        let est = homography_dlt(&src, &noisy).unwrap();
        assert!(max_transfer(&est, &h) < 1.5, "{}", max_transfer(&est, &h));
        assert!((est[(2, 2)] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn degenerate_dlt_inputs() {
        let sq = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)];
        assert!(homography_dlt(&sq[..3], &sq[..3]).is_none());
        assert!(homography_dlt(&sq, &sq[..3]).is_none());
        let collinear = [(0.0, 0.0), (1.0, 0.0), (2.0, 0.0), (0.0, 1.0)];
        assert!(homography_dlt(&collinear, &sq).is_none());
        assert!(homography_dlt(&sq, &collinear).is_none());
        let all_on_line: Vec<(f64, f64)> = (0..10).map(|i| (i as f64, 2.0 * i as f64)).collect();
        assert!(homography_dlt(&all_on_line, &all_on_line).is_none());
        let nan = [(f64::NAN, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)];
        assert!(homography_dlt(&nan, &sq).is_none());
        let id = homography_dlt(&sq, &sq).unwrap();
        assert!((id - Matrix3::identity()).norm() < 1e-12);
        assert_eq!(transfer_error_sq(&Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0), (0.0, 5.0), (0.0, 0.0)), f64::INFINITY);
    }

    #[test]
    fn ransac_homography_with_outliers() {
        let noise = Normal::new(0.0, 1.0).unwrap();
        for (trial, ratio) in [0.2, 0.5, 0.7].into_iter().enumerate() {
            let mut rng = ChaCha8Rng::seed_from_u64(100 + trial as u64);
            let h = random_h(&mut rng);
            let n = 300;
            let mut src = Vec::new();
            let mut dst = Vec::new();
            let mut truth = Vec::new();
            for _ in 0..n {
                let (x, y) = (rng.random_range(0.0..640.0), rng.random_range(0.0..480.0));
                src.push((x, y));
                if rng.random::<f64>() < ratio {
                    dst.push((rng.random_range(0.0..640.0), rng.random_range(0.0..480.0)));
                    truth.push(false);
                } else {
                    let (u, v) = apply_homography(&h, x, y).unwrap();
                    dst.push((u + noise.sample(&mut rng), v + noise.sample(&mut rng)));
                    truth.push(true);
                }
            }
            let opts = RansacOptions { max_error_px: 4.0, ..Default::default() };
            let r = estimate_homography(&src, &dst, &opts).unwrap();
            assert!(max_transfer(&r.model, &h) < 2.0, "ratio {ratio}: {}", max_transfer(&r.model, &h));
            let true_inliers = truth.iter().filter(|&&t| t).count();
            let found_true = r.inliers.iter().zip(&truth).filter(|(a, b)| **a && **b).count();
            assert!(found_true as f64 >= 0.98 * true_inliers as f64, "ratio {ratio}: {found_true}/{true_inliers}");
            assert!(r.num_inliers <= true_inliers + 5);
            // Weighted with all weights 1 agrees.
            let w = estimate_homography_scored(&src, &dst, &opts, &Scoring::Weighted(vec![1.0; n])).unwrap();
            assert!(max_transfer(&w.model, &r.model) < 1.0);
        }
        assert!(estimate_homography(&[(0.0, 0.0); 3], &[(0.0, 0.0); 3], &RansacOptions::default()).is_none());
    }
}
