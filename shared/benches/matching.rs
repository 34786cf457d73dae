//! Matching benchmark: mutual nearest neighbours of 8,000 x 8,000 128-d descriptors, and
//! the GEMM kernel's peak on a compute-bound square product, both measured in this run.
//!
//! `cargo bench -p shared --bench matching` (prints figures; medians of several runs).

use std::time::Instant;

use rand::{Rng, SeedableRng};
use shared::matching::{mutual_nearest_neighbours, MatchOptions};

use shared::evaluation::median;

fn time_runs(runs: usize, mut f: impl FnMut()) -> Vec<f64> {
    f(); // warm-up
    (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .collect()
}

fn main() {
    let runs: usize = std::env::var("BENCH_RUNS").ok().and_then(|v| v.parse().ok()).unwrap_or(9);
    let (n, dim) = (8000usize, 128usize);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut a: Vec<f32> = (0..n * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
    shared::features::l2_normalize_rows(&mut a, dim);
    // b: a noisy, shuffled copy of a, so that most mutual matches are true ones.
    let mut b = vec![0f32; n * dim];
    for i in 0..n {
        let p = (i * 7919 + 13) % n;
        for k in 0..dim {
            b[p * dim + k] = a[i * dim + k] + rng.random_range(-0.05..0.05);
        }
    }
    shared::features::l2_normalize_rows(&mut b, dim);

    let threads = rayon::current_num_threads();
    println!("mutual-NN benchmark: {n} x {n} descriptors of {dim} floats, {threads} rayon threads, {runs} runs");
    let mut found = 0;
    let times = time_runs(runs, || {
        found = mutual_nearest_neighbours(&a, &b, dim, &MatchOptions::default()).len();
    });
    let t = median(times.clone());
    let flops = 2.0 * (n * n * dim) as f64;
    println!(
        "mutual NN: median {:.1} ms (min {:.1}, max {:.1}), {found} mutual matches, {:.1} GFLOP/s achieved",
        t * 1e3,
        times.iter().cloned().fold(f64::INFINITY, f64::min) * 1e3,
        times.iter().cloned().fold(0.0, f64::max) * 1e3,
        flops / t / 1e9
    );
    let t_ratio = median(time_runs(runs, || {
        std::hint::black_box(mutual_nearest_neighbours(&a, &b, dim, &MatchOptions { ratio: Some(0.8), min_similarity: None }).len());
    }));
    println!("mutual NN + ratio test 0.8: median {:.1} ms", t_ratio * 1e3);

    // Peak of the same GEMM kernel on a compute-bound square product, all threads.
    let m = 2048usize;
    let x: Vec<f32> = (0..m * m).map(|_| rng.random_range(-1.0..1.0)).collect();
    let y: Vec<f32> = (0..m * m).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut z = vec![0f32; m * m];
    let peak_t = median(time_runs(runs, || unsafe {
        gemm::gemm(m, m, m, z.as_mut_ptr(), 1, m as isize, false, x.as_ptr(), 1, m as isize, y.as_ptr(), 1, m as isize, 0.0, 1.0, false, false, false, gemm::Parallelism::Rayon(threads));
    }));
    let peak = 2.0 * (m * m * m) as f64 / peak_t / 1e9;
    // The same shape as the matcher (n x n x 128) in one call, output fully written.
    let mut full = vec![0f32; n * n];
    let full_t = median(time_runs(runs.min(5), || unsafe {
        gemm::gemm(n, n, dim, full.as_mut_ptr(), 1, n as isize, false, a.as_ptr(), 1, dim as isize, b.as_ptr(), dim as isize, 1, 0.0, 1.0, false, false, false, gemm::Parallelism::Rayon(threads));
    }));
    println!("gemm peak (2048^3, {threads} threads): {peak:.1} GFLOP/s; gemm alone at 8000x8000x128: {:.1} ms, {:.1} GFLOP/s", full_t * 1e3, flops / full_t / 1e9);
    println!("mutual NN reaches {:.0}% of the GEMM peak; target: <= 150 ms -> {}", 100.0 * flops / t / 1e9 / peak, if t <= 0.150 { "met" } else { "NOT met" });
}
