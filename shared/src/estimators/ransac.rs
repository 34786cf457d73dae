//! A generic RANSAC loop (COLMAP's split: a minimal solver and a non-minimal estimator
//! behind the [`Estimator`] trait, the loop here) with adaptive stopping, a fixed seed,
//! local optimisation (LO-RANSAC) and pluggable scoring:
//!
//! - [`Scoring::Inliers`]: the paper's Eq. 5 indicator, `T(p, M) = 1` if `e_p < e_t`; a
//!   hypothesis scores its inlier count, ties broken by the smaller sum of squared errors
//!   of its inliers.
//! - [`Scoring::Weighted`]: the paper's Eq. 6 weighted indicator, with a reduction ratio
//!   `mu_p` in (0, 1] per correspondence: `1 - (e_p / (mu_p e_t))^2` if `e_p < mu_p e_t`,
//!   else 0; a hypothesis scores the sum, and its inliers are the `p` with `e_p < mu_p e_t`.
//!
//! The loop: draw a minimal sample uniformly (ChaCha8 seeded with [`RansacOptions::seed`],
//! so a run is reproducible), solve it, score every model it gives (scoring stops early
//! once the hypothesis cannot reach the best score: each correspondence adds at most 1).
//! On a new best model, local optimisation (Chum et al. 2003; Lebeda et al. 2012, "LO+")
//! re-estimates it non-minimally: first on its inliers at `e_t`, repeated while the score
//! improves and the inlier set changes, then by iterated re-estimation with the threshold shrinking from
//! `3 e_t` to `e_t` in four steps; a re-estimate is kept only if it scores better at `e_t`.
//! The number of iterations adapts to the best inlier ratio `w`: it stops after
//! `log(1 - confidence) / log(1 - w^s)` iterations (`s` the sample size), but never before
//! `min_iterations` nor after `max_iterations`. Finally the best model is refined on its
//! inliers ([`Estimator::refine_final`]) and re-scored, twice if its inlier set changes.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};


/// RANSAC settings. `max_error_px` is the threshold `e_t` of Eqs. 5 and 6, in the unit of
/// the estimator's error (pixels for the estimators of this module).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RansacOptions {
    pub max_error_px: f64,
    pub confidence: f64,
    pub min_iterations: usize,
    pub max_iterations: usize,
    pub seed: u64,
    pub local_optimization: bool,
    /// With [`Scoring::Weighted`], draw minimal samples with probability proportional to
    /// mu (the paper's "bias sampling"). Off by default for the estimator; the localizer
    /// sets it from `LocalizerConfig::weighted_sampling`.
    #[serde(default)]
    pub weighted_sampling: bool,
}

impl Default for RansacOptions {
    fn default() -> Self {
        RansacOptions { max_error_px: 8.0, confidence: 0.9999, min_iterations: 100, max_iterations: 10_000, seed: 0, local_optimization: true, weighted_sampling: false }
    }
}

/// How a hypothesis is scored (see the module documentation).
#[derive(Clone, Debug, PartialEq)]
pub enum Scoring {
    /// Eq. 5: the number of correspondences with `e_p < e_t`.
    Inliers,
    /// Eq. 6: one reduction ratio `mu_p` per correspondence. Values above 1 count as 1;
    /// zero, negative or non-finite values make a correspondence never an inlier.
    Weighted(Vec<f64>),
}

/// The result of a RANSAC run.
#[derive(Clone, Debug, PartialEq)]
pub struct RansacReport<M> {
    pub model: M,
    /// Per correspondence: `e_p < e_t` (Inliers) or `e_p < mu_p e_t` (Weighted).
    pub inliers: Vec<bool>,
    pub num_inliers: usize,
    /// The inlier count (Inliers) or the sum of Eq. 6 (Weighted), of the returned model.
    pub score: f64,
    /// Hypothesis-generating iterations run (minimal samples drawn).
    pub iterations: usize,
}

/// A model estimator for [`ransac`]: minimal solver, non-minimal re-estimation and the
/// per-correspondence error.
pub trait Estimator {
    type Model: Clone;
    /// Correspondences in a minimal sample.
    const SAMPLE_SIZE: usize;
    /// The number of correspondences.
    fn num_data(&self) -> usize;
    /// Appends the models solving the minimal sample (indices into the data) to `models`
    /// (which the caller has cleared); degenerate samples append nothing.
    fn estimate_minimal(&self, sample: &[usize], models: &mut Vec<Self::Model>);
    /// Re-estimates a model from more than a minimal set of correspondences (local
    /// optimisation), starting from `initial`.
    fn estimate_nonminimal(&self, inliers: &[usize], initial: &Self::Model) -> Option<Self::Model>;
    /// The final refinement of the best model on its inliers; by default the non-minimal
    /// estimator.
    fn refine_final(&self, inliers: &[usize], initial: &Self::Model) -> Option<Self::Model> {
        self.estimate_nonminimal(inliers, initial)
    }
    /// Squared error of correspondence `i` under `model`; infinite when the model cannot
    /// explain it at all (say, a point behind the camera).
    fn error_sq(&self, model: &Self::Model, i: usize) -> f64;
    /// The squared errors of correspondences `first..first + out.len()`, the same values
    /// as [`Estimator::error_sq`]. Scoring hypotheses is most of RANSAC's time, so
    /// estimators override this with a loop the compiler can vectorise; by default it
    /// calls `error_sq` one by one.
    fn errors_sq(&self, model: &Self::Model, first: usize, out: &mut [f64]) {
        for (k, e) in out.iter_mut().enumerate() {
            *e = self.error_sq(model, first + k);
        }
    }
}

/// Correspondences scored per [`Estimator::errors_sq`] call; the early exit of scoring is
/// checked once per block.
const SCORE_BLOCK: usize = 64;

/// Thresholds from [`LO_THRESHOLD_MULTIPLIER`] `* e_t` down to `e_t` in this many steps.
const LO_STEPS: usize = 4;
const LO_THRESHOLD_MULTIPLIER: f64 = 3.0;
/// Repeated re-estimations at `e_t` while the score improves and the inlier set changes.
const LO_REPEATS: usize = 4;

#[derive(Clone, Copy, Debug, PartialEq)]
struct Score {
    value: f64,
    sse: f64,
    count: usize,
}

/// Strictly better: a higher score, or the same score with a smaller error sum.
fn better(a: &Score, b: &Score) -> bool {
    a.value > b.value || (a.value == b.value && a.sse < b.sse)
}

/// Squared thresholds, uniform (Eq. 5) or per correspondence `(mu_p e_t)^2` (Eq. 6).
struct Criterion {
    thr_sq: f64,
    weighted: Option<Vec<f64>>,
}

impl Criterion {
    fn new(opts: &RansacOptions, scoring: &Scoring, n: usize) -> Option<Criterion> {
        let et = opts.max_error_px;
        if !(et > 0.0 && et.is_finite()) {
            return None;
        }
        let weighted = match scoring {
            Scoring::Inliers => None,
            Scoring::Weighted(mu) => {
                if mu.len() != n {
                    return None;
                }
                Some(mu.iter().map(|&m| if m > 0.0 && m.is_finite() { (m.min(1.0) * et).powi(2) } else { 0.0 }).collect())
            }
        };
        Some(Criterion { thr_sq: et * et, weighted })
    }

    /// Scores a model with thresholds scaled by `sqrt(scale_sq)`; `None` as soon as it
    /// cannot reach `bound`'s score (then it is not better than `bound`). Errors come in
    /// blocks of [`SCORE_BLOCK`] from [`Estimator::errors_sq`]; the sums run in index
    /// order, so the result does not depend on the block size.
    #[inline]
    fn score<E: Estimator>(&self, est: &E, model: &E::Model, scale_sq: f64, bound: Option<&Score>) -> Option<Score> {
        let n = est.num_data();
        let mut count = 0usize;
        let mut sse = 0.0;
        let mut value = 0.0;
        let mut errors = [0.0f64; SCORE_BLOCK];
        let mut first = 0;
        while first < n {
            let end = (first + SCORE_BLOCK).min(n);
            let block = &mut errors[..end - first];
            est.errors_sq(model, first, block);
            match &self.weighted {
                None => {
                    let thr = self.thr_sq * scale_sq;
                    for &e in block.iter() {
                        if e < thr {
                            count += 1;
                            sse += e;
                        }
                    }
                    if count + (n - end) < bound.map_or(0, |b| b.count) {
                        return None;
                    }
                }
                Some(thr) => {
                    for (&e, &t) in block.iter().zip(&thr[first..end]) {
                        let t = t * scale_sq;
                        if e < t {
                            count += 1;
                            sse += e;
                            value += 1.0 - e / t;
                        }
                    }
                    if value + ((n - end) as f64) < bound.map_or(f64::NEG_INFINITY, |b| b.value) {
                        return None;
                    }
                }
            }
            first = end;
        }
        if self.weighted.is_none() {
            value = count as f64;
        }
        Some(Score { value, sse, count })
    }

    #[inline]
    fn is_inlier(&self, i: usize, e: f64, scale_sq: f64) -> bool {
        match &self.weighted {
            None => e < self.thr_sq * scale_sq,
            Some(thr) => e < thr[i] * scale_sq,
        }
    }

    fn collect_inliers<E: Estimator>(&self, est: &E, model: &E::Model, scale_sq: f64, out: &mut Vec<usize>) {
        out.clear();
        for i in 0..est.num_data() {
            if self.is_inlier(i, est.error_sq(model, i), scale_sq) {
                out.push(i);
            }
        }
    }
}

/// The iterations needed to draw one all-inlier sample of size `s` with probability
/// `confidence` when a fraction `w` of the data are inliers.
pub fn required_iterations(w: f64, s: usize, confidence: f64) -> usize {
    if !(confidence > 0.0) {
        return 0;
    }
    if !(confidence < 1.0) || !(w > 0.0) {
        return usize::MAX;
    }
    let p = w.min(1.0).powi(s as i32);
    if p >= 1.0 {
        return 1;
    }
    let denom = (-p).ln_1p();
    if !(denom < 0.0) {
        return usize::MAX;
    }
    let n = ((1.0 - confidence).ln() / denom).ceil();
    if n >= usize::MAX as f64 {
        usize::MAX
    } else {
        n.max(1.0) as usize
    }
}

/// Sampling weights for weighted RANSAC: the paper draws samples biased by the
/// consistency weights ("all matching relations are weighted with consistency scores for
/// bias sampling"), so a correspondence is drawn with probability proportional to its mu
/// (clamped to [0, 1]). `None` (uniform sampling) when all weights are equal or fewer than
/// `k` are positive, so that mu = 1 everywhere is exactly standard RANSAC sampling.
fn sampling_cdf(scoring: &Scoring, k: usize) -> Option<Vec<f64>> {
    let Scoring::Weighted(mu) = scoring else { return None };
    let w: Vec<f64> = mu.iter().map(|&m| if m > 0.0 && m.is_finite() { m.min(1.0) } else { 0.0 }).collect();
    let first = *w.first()?;
    if w.iter().all(|&x| x == first) || w.iter().filter(|&&x| x > 0.0).count() < k {
        return None;
    }
    let mut acc = 0.0;
    Some(w.iter().map(|x| {
        acc += x;
        acc
    }).collect())
}

/// `k` distinct indices drawn with probability proportional to the weights whose running
/// sums are `cdf` (at least `k` positive weights).
#[inline]
fn draw_weighted_sample(rng: &mut ChaCha8Rng, cdf: &[f64], out: &mut [usize]) {
    let total = cdf[cdf.len() - 1];
    for k in 0..out.len() {
        loop {
            let u = rng.random_range(0.0..total);
            let i = cdf.partition_point(|&c| c <= u).min(cdf.len() - 1);
            if !out[..k].contains(&i) {
                out[k] = i;
                break;
            }
        }
    }
}

/// `k` distinct indices in `0..n` (uniform; `n >= k`).
#[inline]
fn draw_sample(rng: &mut ChaCha8Rng, n: usize, out: &mut [usize]) {
    for k in 0..out.len() {
        loop {
            let i = rng.random_range(0..n);
            if !out[..k].contains(&i) {
                out[k] = i;
                break;
            }
        }
    }
}

fn local_optimize<E: Estimator>(est: &E, crit: &Criterion, model: E::Model, score: Score, buf: &mut Vec<usize>) -> (E::Model, Score) {
    let s = E::SAMPLE_SIZE;
    let (mut best_m, mut best_s) = (model, score);
    // Re-estimation on the inliers, while it improves and the inlier set changes.
    let mut previous: Vec<usize> = Vec::new();
    for _ in 0..LO_REPEATS {
        crit.collect_inliers(est, &best_m, 1.0, buf);
        if buf.len() <= s || *buf == previous {
            break;
        }
        previous.clone_from(buf);
        let Some(m) = est.estimate_nonminimal(buf, &best_m) else { break };
        match crit.score(est, &m, 1.0, None) {
            Some(sc) if better(&sc, &best_s) => (best_m, best_s) = (m, sc),
            _ => break,
        }
    }
    // Iterated re-estimation with a threshold shrinking from 3 e_t to e_t.
    let mut cur = best_m.clone();
    for step in 0..LO_STEPS {
        let k = LO_THRESHOLD_MULTIPLIER - (LO_THRESHOLD_MULTIPLIER - 1.0) * step as f64 / (LO_STEPS - 1) as f64;
        crit.collect_inliers(est, &cur, k * k, buf);
        if buf.len() <= s {
            break;
        }
        let Some(m) = est.estimate_nonminimal(buf, &cur) else { break };
        if let Some(sc) = crit.score(est, &m, 1.0, None) {
            if better(&sc, &best_s) {
                (best_m, best_s) = (m.clone(), sc);
            }
        }
        cur = m;
    }
    (best_m, best_s)
}

/// Runs RANSAC. `None` when there are fewer correspondences than a minimal sample, the
/// options or weights are invalid (`max_error_px` not positive, a weight vector of the
/// wrong length), or no sample gave a model.
pub fn ransac<E: Estimator>(est: &E, opts: &RansacOptions, scoring: &Scoring) -> Option<RansacReport<E::Model>> {
    let n = est.num_data();
    let s = E::SAMPLE_SIZE;
    if n < s || s == 0 {
        return None;
    }
    let crit = Criterion::new(opts, scoring, n)?;
    let cdf = if opts.weighted_sampling { sampling_cdf(scoring, s) } else { None };
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let max_iterations = opts.max_iterations.max(1);
    let min_iterations = opts.min_iterations.min(max_iterations);
    let mut sample = vec![0usize; s];
    let mut models: Vec<E::Model> = Vec::with_capacity(8);
    let mut buf: Vec<usize> = Vec::with_capacity(n);
    let mut best: Option<(E::Model, Score)> = None;
    let mut required = usize::MAX;
    let mut iterations = 0;
    while iterations < max_iterations {
        if iterations >= min_iterations && iterations >= required {
            break;
        }
        // With exactly a minimal set there is only one sample to draw.
        if n == s && iterations >= 1 {
            break;
        }
        iterations += 1;
        match &cdf {
            Some(c) => draw_weighted_sample(&mut rng, c, &mut sample),
            None => draw_sample(&mut rng, n, &mut sample),
        }
        models.clear();
        est.estimate_minimal(&sample, &mut models);
        for m in &models {
            let Some(sc) = crit.score(est, m, 1.0, best.as_ref().map(|b| &b.1)) else { continue };
            if best.as_ref().is_some_and(|b| !better(&sc, &b.1)) {
                continue;
            }
            let (m, sc) = if opts.local_optimization && sc.count > s { local_optimize(est, &crit, m.clone(), sc, &mut buf) } else { (m.clone(), sc) };
            required = required_iterations(sc.count as f64 / n as f64, s, opts.confidence);
            best = Some((m, sc));
        }
    }
    let (mut model, mut score) = best?;

    // Final refinement on the inliers, repeated once if the inlier set changes.
    crit.collect_inliers(est, &model, 1.0, &mut buf);
    for _ in 0..2 {
        if buf.len() < s {
            break;
        }
        let Some(refined) = est.refine_final(&buf, &model) else { break };
        let Some(rs) = crit.score(est, &refined, 1.0, None) else { break };
        // Least squares on the inliers may trade a boundary inlier for accuracy; only a
        // clearly worse score (a failed refinement) is refused.
        if !(rs.value >= 0.95 * score.value) || rs.count < s {
            break;
        }
        let before = std::mem::take(&mut buf);
        crit.collect_inliers(est, &refined, 1.0, &mut buf);
        model = refined;
        score = rs;
        if before == buf {
            break;
        }
    }

    let mut inliers = vec![false; n];
    let mut num_inliers = 0;
    for (i, flag) in inliers.iter_mut().enumerate() {
        if crit.is_inlier(i, est.error_sq(&model, i), 1.0) {
            *flag = true;
            num_inliers += 1;
        }
    }
    Some(RansacReport { model, inliers, num_inliers, score: score.value, iterations })
}

/// Scores one model as [`ransac`] does: (inlier mask, inlier count, score).
pub fn evaluate_model<E: Estimator>(est: &E, model: &E::Model, opts: &RansacOptions, scoring: &Scoring) -> Option<(Vec<bool>, usize, f64)> {
    let n = est.num_data();
    let crit = Criterion::new(opts, scoring, n)?;
    let score = crit.score(est, model, 1.0, None)?;
    let mask: Vec<bool> = (0..n).map(|i| crit.is_inlier(i, est.error_sq(model, i), 1.0)).collect();
    Some((mask, score.count, score.value))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_distr::{Distribution, Normal};

    /// 2D line fitting y = a x + b: a minimal estimator to test the loop alone.
    struct Line<'a> {
        pts: &'a [(f64, f64)],
    }

    fn fit(pts: &[(f64, f64)], idx: &[usize]) -> Option<(f64, f64)> {
        let n = idx.len() as f64;
        let (mut sx, mut sy, mut sxx, mut sxy) = (0.0, 0.0, 0.0, 0.0);
        for &i in idx {
            let (x, y) = pts[i];
            sx += x;
            sy += y;
            sxx += x * x;
            sxy += x * y;
        }
        let den = n * sxx - sx * sx;
        (den.abs() > 1e-12).then(|| {
            let a = (n * sxy - sx * sy) / den;
            (a, (sy - a * sx) / n)
        })
    }

    impl Estimator for Line<'_> {
        type Model = (f64, f64);
        const SAMPLE_SIZE: usize = 2;
        fn num_data(&self) -> usize {
            self.pts.len()
        }
        fn estimate_minimal(&self, sample: &[usize], models: &mut Vec<(f64, f64)>) {
            models.extend(fit(self.pts, sample));
        }
        fn estimate_nonminimal(&self, inliers: &[usize], _: &(f64, f64)) -> Option<(f64, f64)> {
            fit(self.pts, inliers)
        }
        fn error_sq(&self, m: &(f64, f64), i: usize) -> f64 {
            let (x, y) = self.pts[i];
            (y - m.0 * x - m.1).powi(2)
        }
    }

    /// Points on y = 0.5 x + 2 with noise, then `outliers` uniform in the box.
    fn line_data(seed: u64, inliers: usize, outliers: usize) -> Vec<(f64, f64)> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0, 0.5).unwrap();
        let mut pts: Vec<(f64, f64)> = (0..inliers)
            .map(|_| {
                let x = rng.random_range(0.0..100.0);
                (x, 0.5 * x + 2.0 + noise.sample(&mut rng))
            })
            .collect();
        pts.extend((0..outliers).map(|_| (rng.random_range(0.0..100.0), rng.random_range(-100.0..150.0))));
        pts
    }

    #[test]
    fn finds_line_adaptively_and_deterministically() {
        let pts = line_data(1, 300, 700);
        let est = Line { pts: &pts };
        let opts = RansacOptions { max_error_px: 2.0, ..Default::default() };
        let r = ransac(&est, &opts, &Scoring::Inliers).unwrap();
        assert!((r.model.0 - 0.5).abs() < 0.01 && (r.model.1 - 2.0).abs() < 0.5, "{:?}", r.model);
        assert!(r.num_inliers >= 290 && r.num_inliers < 320, "{}", r.num_inliers);
        assert_eq!(r.score, r.num_inliers as f64);
        assert_eq!(r.inliers.iter().filter(|&&b| b).count(), r.num_inliers);
        // Adaptive: w ~ 0.3 needs ~ 98 iterations at 0.9999; never fewer than the minimum.
        assert!(r.iterations >= 100 && r.iterations < 300, "{}", r.iterations);
        let again = ransac(&est, &opts, &Scoring::Inliers).unwrap();
        assert_eq!(r, again);
        let other_seed = ransac(&est, &RansacOptions { seed: 9, ..opts }, &Scoring::Inliers).unwrap();
        assert!((other_seed.model.0 - 0.5).abs() < 0.01);
        // Max iterations caps the loop; min iterations forces it.
        let capped = ransac(&est, &RansacOptions { max_iterations: 5, min_iterations: 0, ..opts }, &Scoring::Inliers).unwrap();
        assert_eq!(capped.iterations, 5);
        let forced = ransac(&est, &RansacOptions { min_iterations: 2000, ..opts }, &Scoring::Inliers).unwrap();
        assert_eq!(forced.iterations, 2000);
    }

    #[test]
    fn local_optimisation_helps_without_changing_the_answer() {
        let pts = line_data(2, 100, 100);
        let est = Line { pts: &pts };
        let base = RansacOptions { max_error_px: 1.5, min_iterations: 10, ..Default::default() };
        let with = ransac(&est, &base, &Scoring::Inliers).unwrap();
        let without = ransac(&est, &RansacOptions { local_optimization: false, ..base }, &Scoring::Inliers).unwrap();
        assert!((with.model.0 - without.model.0).abs() < 0.01);
        assert!(with.num_inliers + 2 >= without.num_inliers);
    }

    #[test]
    fn weighted_scoring_follows_eq6() {
        // Two lines: 60 points on y = 0.5 x + 2 with mu = 1, 100 points on y = -x + 80 with
        // mu = 0.05 (their threshold, 0.05 e_t, is below their noise). Plain counting picks
        // the larger, low-weight line; weighted scoring the high-weight one.
        let mut pts = line_data(3, 60, 0);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let noise = Normal::new(0.0, 0.5).unwrap();
        pts.extend((0..100).map(|_| {
            let x = rng.random_range(0.0..100.0);
            (x, -x + 80.0 + noise.sample(&mut rng))
        }));
        let mu: Vec<f64> = (0..pts.len()).map(|i| if i < 60 { 1.0 } else { 0.05 }).collect();
        let est = Line { pts: &pts };
        let opts = RansacOptions { max_error_px: 2.0, ..Default::default() };
        let plain = ransac(&est, &opts, &Scoring::Inliers).unwrap();
        assert!((plain.model.0 + 1.0).abs() < 0.02, "{:?}", plain.model);
        let weighted = ransac(&est, &opts, &Scoring::Weighted(mu.clone())).unwrap();
        assert!((weighted.model.0 - 0.5).abs() < 0.02, "{:?}", weighted.model);
        // The score is the sum of Eq. 6 and the inliers are e < mu e_t.
        let mut expect = 0.0;
        for (i, m) in mu.iter().enumerate() {
            let e = est.error_sq(&weighted.model, i).sqrt();
            let t = m * opts.max_error_px;
            assert_eq!(weighted.inliers[i], e < t);
            if e < t {
                expect += 1.0 - (e / t).powi(2);
            }
        }
        assert!((weighted.score - expect).abs() < 1e-9);
        let (mask, count, score) = evaluate_model(&est, &weighted.model, &opts, &Scoring::Weighted(mu)).unwrap();
        assert_eq!((mask, count, score), (weighted.inliers.clone(), weighted.num_inliers, weighted.score));
        // All weights 1: Eq. 6 prefers the same line as the count.
        let ones = ransac(&est, &opts, &Scoring::Weighted(vec![1.0; pts.len()])).unwrap();
        assert!((ones.model.0 - plain.model.0).abs() < 0.02);
    }

    #[test]
    fn weighted_mode_samples_by_weight() {
        // 20 inliers among 980 outliers: a uniform 2-point sample is clean once in ~2,500
        // draws. With mu = 1 on the inliers and 0.01 on the outliers, two thirds of the
        // draws are inliers, and 100 iterations suffice.
        let pts = line_data(9, 20, 980);
        let est = Line { pts: &pts };
        let opts = RansacOptions { max_error_px: 2.0, min_iterations: 100, max_iterations: 100, local_optimization: false, weighted_sampling: true, ..Default::default() };
        let mu: Vec<f64> = (0..pts.len()).map(|i| if i < 20 { 1.0 } else { 0.01 }).collect();
        let weighted = ransac(&est, &opts, &Scoring::Weighted(mu)).unwrap();
        assert!((weighted.model.0 - 0.5).abs() < 0.05, "{:?}", weighted.model);
        assert!(weighted.inliers[..20].iter().filter(|&&b| b).count() >= 18);
        // Equal weights sample uniformly: the same draws as plain RANSAC.
        assert!(sampling_cdf(&Scoring::Weighted(vec![0.7; 10]), 3).is_none());
        assert!(sampling_cdf(&Scoring::Weighted(vec![1.0, 0.0, 0.0, 0.0]), 2).is_none());
        let cdf = sampling_cdf(&Scoring::Weighted(vec![1.0, 0.0, 0.5]), 2).unwrap();
        assert_eq!(cdf, vec![1.0, 1.0, 1.5]);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut sample = [0usize; 2];
        for _ in 0..50 {
            draw_weighted_sample(&mut rng, &cdf, &mut sample);
            assert!(!sample.contains(&1), "a zero weight is never drawn");
        }
    }

    #[test]
    fn invalid_input_gives_none() {
        let pts = line_data(5, 10, 0);
        let est = Line { pts: &pts };
        let opts = RansacOptions::default();
        assert!(ransac(&est, &opts, &Scoring::Weighted(vec![1.0; 3])).is_none());
        assert!(ransac(&est, &RansacOptions { max_error_px: 0.0, ..opts }, &Scoring::Inliers).is_none());
        assert!(ransac(&Line { pts: &pts[..1] }, &opts, &Scoring::Inliers).is_none());
        let two = ransac(&Line { pts: &pts[..2] }, &opts, &Scoring::Inliers).unwrap();
        assert_eq!((two.iterations, two.num_inliers), (1, 2));
    }

    #[test]
    fn required_iterations_formula() {
        assert_eq!(required_iterations(0.5, 3, 0.99), 35);
        assert_eq!(required_iterations(1.0, 3, 0.99), 1);
        assert_eq!(required_iterations(0.0, 3, 0.99), usize::MAX);
        assert_eq!(required_iterations(0.5, 3, 1.0), usize::MAX);
        assert_eq!(required_iterations(0.5, 3, 0.0), 0);
        assert!(required_iterations(0.1, 3, 0.9999) > 9000);
    }
}
