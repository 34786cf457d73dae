//! Absolute pose (PnP) RANSAC against COLMAP's: our `estimate_absolute_pose`, plain
//! (Eq. 5, `Scoring::Inliers`) and weighted with every `mu_p = 1` (Eq. 6), against
//! pycolmap's `estimate_and_refine_absolute_pose` (what hloc calls), on identical
//! synthetic 2D-3D correspondence sets.
//!
//! The sets are a grid of camera models x match counts x outlier ratios x pixel noise, with
//! `PNP_TRIALS` (default 10) sets per setting, each from its own seed: a random camera pose,
//! points at random pixels with depths 2 to 20 m and Gaussian pixel noise, outliers the
//! same 3D points matched to uniformly random pixels. Both sides get the same threshold
//! (`PNP_MAX_ERROR`, default 4 px); everything else is each side's default. Every call is
//! single-threaded and timed alone. Success: rotation error below 1 degree and position
//! error below 1% of the mean depth.
//!
//! `cargo bench -p shared --bench pnp` prints a table per setting and a summary per outlier
//! ratio, and writes target/pnp/pnp.csv (PNP_OUT=DIR to choose). With PNP_LO_ABLATION=1 it
//! also compares our RANSAC with and without local optimisation. It runs
//! scripts/colmap_pnp.py with `PNP_PYTHON` (default: the checkout's .venv/bin/python, else
//! python3), which needs pycolmap and numpy.

use std::fmt::Write as _;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use shared::camera::{Camera, CameraModel, COLMAP_PIXEL_OFFSET};
use shared::estimators::{estimate_absolute_pose, RansacOptions, Scoring};
use shared::geometry::Pose;

const MATCH_COUNTS: [usize; 4] = [50, 200, 1000, 2000];
const OUTLIER_RATIOS: [f64; 5] = [0.2, 0.5, 0.7, 0.8, 0.9];
const NOISES_PX: [f64; 2] = [0.5, 2.0];
/// Values per set header in the sets file (see scripts/colmap_pnp.py).
const HEADER_LEN: usize = 12;
/// Values per set in the results file (see scripts/colmap_pnp.py).
const RESULT_LEN: usize = 10;
/// Seed of COLMAP's RANSAC (ours uses `RansacOptions::default().seed`).
const COLMAP_SEED: u64 = 0;

fn cameras() -> Result<Vec<Camera>> {
    Ok(vec![
        Camera::new(CameraModel::Pinhole, 800, 600, vec![700.0, 690.0, 405.0, 295.0])?,
        Camera::new(CameraModel::SimpleRadial, 1024, 768, vec![900.0, 512.0, 384.0, -0.08])?,
        Camera::new(CameraModel::OpenCv, 640, 480, vec![500.0, 505.0, 320.0, 240.0, -0.1, 0.02, 0.001, -0.002])?,
    ])
}

#[derive(Clone, Copy, Debug)]
struct Setting {
    camera: usize,
    n: usize,
    outlier_ratio: f64,
    noise_px: f64,
}

struct Set {
    setting: usize,
    pose: Pose,
    pixels: Vec<(f64, f64)>,
    points: Vec<Vector3<f64>>,
    mean_depth: f64,
}

/// One estimate: the pose (None on failure) and the seconds the call took.
#[derive(Clone, Copy)]
struct Outcome {
    pose: Option<Pose>,
    seconds: f64,
}

struct Errors {
    ok: bool,
    rot_deg: f64,
    pos_m: f64,
}

fn errors(o: &Outcome, set: &Set) -> Errors {
    match &o.pose {
        Some(p) => {
            let rot_deg = p.rotation_error_deg(&set.pose);
            let pos_m = p.position_error(&set.pose);
            Errors { ok: rot_deg < 1.0 && pos_m < 0.01 * set.mean_depth, rot_deg, pos_m }
        }
        None => Errors { ok: false, rot_deg: f64::INFINITY, pos_m: f64::INFINITY },
    }
}

fn random_pose(rng: &mut ChaCha8Rng, normal: &Normal<f64>) -> Pose {
    let rotation = UnitQuaternion::from_quaternion(Quaternion::new(normal.sample(rng), normal.sample(rng), normal.sample(rng), normal.sample(rng)));
    let centre = Vector3::new(rng.random_range(-10.0..10.0), rng.random_range(-10.0..10.0), rng.random_range(-10.0..10.0));
    Pose { rotation, translation: -(rotation * centre) }
}

fn random_pixel(rng: &mut ChaCha8Rng, camera: &Camera) -> (f64, f64) {
    (rng.random_range(0.0..camera.width as f64 - 1.0), rng.random_range(0.0..camera.height as f64 - 1.0))
}

/// A correspondence set: `n` points at random pixels, depths 2 to 20 m, the rounded
/// fraction `outlier_ratio` of them matched to random pixels, the rest with Gaussian noise.
fn make_set(setting_index: usize, s: &Setting, camera: &Camera, seed: u64) -> Result<Set> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let unit = Normal::new(0.0, 1.0).context("unit normal")?;
    let noise = Normal::new(0.0, s.noise_px).context("pixel noise")?;
    let pose = random_pose(&mut rng, &unit);
    let to_world = pose.inverse();
    let num_out = (s.outlier_ratio * s.n as f64).round() as usize;
    let mut is_outlier: Vec<bool> = (0..s.n).map(|i| i < num_out).collect();
    for i in (1..s.n).rev() {
        let j = rng.random_range(0..=i);
        is_outlier.swap(i, j);
    }
    let (mut pixels, mut points, mut depth_sum) = (Vec::with_capacity(s.n), Vec::with_capacity(s.n), 0.0);
    for &outlier in &is_outlier {
        let px = random_pixel(&mut rng, camera);
        let nrm = camera.unproject(px.0, px.1);
        let depth = rng.random_range(2.0..20.0);
        let xc = Vector3::new(nrm.x, nrm.y, 1.0) * depth;
        let exact = camera.project(&xc).context("a point in front of the camera projects")?;
        depth_sum += depth;
        points.push(to_world.transform(&xc));
        pixels.push(if outlier { random_pixel(&mut rng, camera) } else { (exact.x + noise.sample(&mut rng), exact.y + noise.sample(&mut rng)) });
    }
    Ok(Set { setting: setting_index, pose, pixels, points, mean_depth: depth_sum / s.n as f64 })
}

fn write_sets(path: &Path, sets: &[Set], settings: &[Setting], cams: &[Camera]) -> Result<()> {
    let file = std::fs::File::create(path).with_context(|| format!("create {}", path.display()))?;
    let mut w = BufWriter::new(file);
    let put = |w: &mut BufWriter<std::fs::File>, v: f64| w.write_all(&v.to_le_bytes());
    for set in sets {
        let cam = &cams[settings[set.setting].camera];
        let mut header = [0.0; HEADER_LEN];
        header[0] = set.pixels.len() as f64;
        header[1] = cam.model.colmap_id() as f64;
        header[2] = cam.width as f64;
        header[3] = cam.height as f64;
        header[4..4 + cam.params.len()].copy_from_slice(&cam.params);
        for v in header {
            put(&mut w, v)?;
        }
        for &(x, y) in &set.pixels {
            put(&mut w, x + COLMAP_PIXEL_OFFSET)?;
            put(&mut w, y + COLMAP_PIXEL_OFFSET)?;
        }
        for p in &set.points {
            for v in [p.x, p.y, p.z] {
                put(&mut w, v)?;
            }
        }
    }
    w.flush().with_context(|| format!("write {}", path.display()))
}

fn read_results(path: &Path, num_sets: usize) -> Result<Vec<Outcome>> {
    let bytes = std::fs::read(path).with_context(|| format!("read {}", path.display()))?;
    ensure!(bytes.len() == num_sets * RESULT_LEN * 8, "{}: {} bytes, expected {} sets of {} f64", path.display(), bytes.len(), num_sets, RESULT_LEN);
    let values: Vec<f64> = bytes.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8-byte chunk"))).collect();
    Ok(values
        .chunks_exact(RESULT_LEN)
        .map(|r| {
            let pose = (r[0] == 1.0).then(|| Pose::from_qt([r[1], r[2], r[3], r[4]], [r[5], r[6], r[7]]));
            Outcome { pose, seconds: r[8] }
        })
        .collect())
}

fn run_ours(set: &Set, camera: &Camera, opts: &RansacOptions, scoring: &Scoring) -> Outcome {
    let t0 = Instant::now();
    let report = estimate_absolute_pose(camera, &set.pixels, &set.points, opts, scoring);
    let seconds = t0.elapsed().as_secs_f64();
    Outcome { pose: report.map(|r| r.model), seconds }
}

use shared::evaluation::median;

const METHODS: [&str; 3] = ["plain", "weighted", "colmap"];

/// Per method, over a group of sets: success rate, median rotation error (deg), median
/// position error (cm), median and total milliseconds.
struct Stats {
    success: f64,
    rot_deg: f64,
    pos_cm: f64,
    ms: f64,
    total_ms: f64,
}

fn stats(sets: &[&Set], outcomes: &[&[Outcome]], method: usize, indices: &[usize]) -> Stats {
    let errs: Vec<Errors> = indices.iter().map(|&i| errors(&outcomes[method][i], sets[i])).collect();
    let ms: Vec<f64> = indices.iter().map(|&i| 1e3 * outcomes[method][i].seconds).collect();
    Stats {
        success: errs.iter().filter(|e| e.ok).count() as f64 / errs.len().max(1) as f64,
        rot_deg: median(errs.iter().map(|e| e.rot_deg).collect()),
        pos_cm: median(errs.iter().map(|e| 100.0 * e.pos_m).collect()),
        total_ms: ms.iter().sum(),
        ms: median(ms),
    }
}

fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("PNP_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python");
    if venv.exists() {
        venv
    } else {
        PathBuf::from("python3")
    }
}

fn env_parse<T: std::str::FromStr>(name: &str, default: T) -> Result<T> {
    match std::env::var(name) {
        Ok(v) => v.parse().ok().with_context(|| format!("{name}={v:?} is not valid")),
        Err(_) => Ok(default),
    }
}

fn fmt_err(v: f64, digits: usize) -> String {
    if v.is_finite() {
        format!("{v:.digits$}")
    } else {
        "fail".into()
    }
}

/// Every setting of the grid, and `trials` sets of each.
fn settings_and_sets(cams: &[Camera], trials: usize) -> Result<(Vec<Setting>, Vec<Set>)> {
    let mut settings = Vec::new();
    for camera in 0..cams.len() {
        for &n in &MATCH_COUNTS {
            for &outlier_ratio in &OUTLIER_RATIOS {
                for &noise_px in &NOISES_PX {
                    settings.push(Setting { camera, n, outlier_ratio, noise_px });
                }
            }
        }
    }
    let mut sets = Vec::with_capacity(settings.len() * trials);
    for (si, s) in settings.iter().enumerate() {
        for k in 0..trials {
            sets.push(make_set(si, s, &cams[s.camera], 1_000_003 * si as u64 + k as u64)?);
        }
    }
    Ok((settings, sets))
}

/// pycolmap's `estimate_and_refine_absolute_pose` on every set, through scripts/colmap_pnp.py.
fn run_colmap_all(sets: &[Set], settings: &[Setting], cams: &[Camera], max_error: f64) -> Result<Vec<Outcome>> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/colmap_pnp.py");
    ensure!(script.exists(), "{} not found", script.display());
    let tmp = tempfile::Builder::new().prefix("pnp-bench-").tempdir().context("create a temporary folder")?;
    let sets_path = tmp.path().join("sets.f64");
    let results_path = tmp.path().join("colmap.f64");
    write_sets(&sets_path, sets, settings, cams)?;
    let py = python();
    let status = Command::new(&py)
        .arg(&script)
        .arg(&sets_path)
        .arg(&results_path)
        .arg(max_error.to_string())
        .arg(COLMAP_SEED.to_string())
        .env("OMP_NUM_THREADS", "1")
        .status()
        .with_context(|| format!("run {} {}", py.display(), script.display()))?;
    if !status.success() {
        bail!("{} {} failed ({status}); it needs pycolmap and numpy (PNP_PYTHON=... to choose the interpreter)", py.display(), script.display());
    }
    read_results(&results_path, sets.len())
}

/// One table row per setting (and the CSV), then a summary per outlier ratio.
fn report(settings: &[Setting], sets: &[Set], cams: &[Camera], outcomes: [&[Outcome]; 3]) -> Result<String> {
    let set_refs: Vec<&Set> = sets.iter().collect();
    let mut csv = String::from("camera,matches,outlier_ratio,noise_px,trials,method,success_rate,median_rot_deg,median_pos_cm,median_ms,total_ms\n");
    println!();
    println!(
        "{:<13} {:>5} {:>4} {:>5} | {:^17} | {:^20} | {:^20} | {:^23} | {:>6}",
        "camera", "n", "outl", "noise", "success % P/W/C", "rot err deg P/W/C", "pos err cm P/W/C", "median ms P/W/C", "P/C t"
    );
    let mut by_ratio: Vec<Vec<usize>> = vec![Vec::new(); OUTLIER_RATIOS.len()];
    let mut by_setting: Vec<Vec<usize>> = vec![Vec::new(); settings.len()];
    for (i, set) in sets.iter().enumerate() {
        by_setting[set.setting].push(i);
        let r = OUTLIER_RATIOS.iter().position(|&r| r == settings[set.setting].outlier_ratio).context("outlier ratio")?;
        by_ratio[r].push(i);
    }
    let three = |st: &[Stats], f: &dyn Fn(&Stats) -> String| -> String { st.iter().map(f).collect::<Vec<_>>().join(" ") };
    for (si, s) in settings.iter().enumerate() {
        let st: Vec<Stats> = (0..3).map(|m| stats(&set_refs, &outcomes, m, &by_setting[si])).collect();
        let name = cams[s.camera].model.name();
        println!(
            "{:<13} {:>5} {:>4.1} {:>5.1} | {} | {} | {} | {} | {:>6.2}",
            name,
            s.n,
            s.outlier_ratio,
            s.noise_px,
            three(&st, &|x| format!("{:>5.0}", 100.0 * x.success)),
            three(&st, &|x| format!("{:>6}", fmt_err(x.rot_deg, 3))),
            three(&st, &|x| format!("{:>6}", fmt_err(x.pos_cm, 2))),
            three(&st, &|x| format!("{:>7.2}", x.ms)),
            st[0].ms / st[2].ms,
        );
        for (m, x) in st.iter().enumerate() {
            let _ = writeln!(
                csv,
                "{},{},{},{},{},{},{:.4},{},{},{:.4},{:.4}",
                name, s.n, s.outlier_ratio, s.noise_px, by_setting[si].len(), METHODS[m], x.success, x.rot_deg, x.pos_cm, x.ms, x.total_ms
            );
        }
    }
    println!();
    println!("summary per outlier ratio (all cameras, match counts and noise levels):");
    for (ri, &ratio) in OUTLIER_RATIOS.iter().enumerate() {
        let st: Vec<Stats> = (0..3).map(|m| stats(&set_refs, &outcomes, m, &by_ratio[ri])).collect();
        let slash = |f: &dyn Fn(&Stats) -> String| st.iter().map(f).collect::<Vec<_>>().join(" / ");
        println!(
            "outliers {:.1}: success {} (plain/weighted/colmap); median rot {} deg; median pos {} cm; total {} ms; plain/colmap time {:.2}",
            ratio,
            slash(&|x| format!("{:.1}%", 100.0 * x.success)),
            slash(&|x| fmt_err(x.rot_deg, 3)),
            slash(&|x| fmt_err(x.pos_cm, 2)),
            slash(&|x| format!("{:.0}", x.total_ms)),
            st[0].total_ms / st[2].total_ms,
        );
    }
    Ok(csv)
}

/// With PNP_LO_ABLATION=1: our RANSAC with and without local optimisation on the sets
/// of 1,000 matches, success and median time per outlier ratio.
fn local_optimisation_ablation(settings: &[Setting], sets: &[Set], cams: &[Camera], max_error: f64) {
    println!();
    println!("local optimisation (LO-RANSAC) on and off, sets of 1000 matches:");
    for &ratio in &OUTLIER_RATIOS {
        let chosen: Vec<&Set> = sets.iter().filter(|s| settings[s.setting].n == 1000 && settings[s.setting].outlier_ratio == ratio).collect();
        let row: Vec<String> = [true, false]
            .into_iter()
            .map(|lo| {
                let opts = RansacOptions { max_error_px: max_error, local_optimization: lo, ..RansacOptions::default() };
                let outcomes: Vec<Outcome> = chosen.iter().map(|s| run_ours(s, &cams[settings[s.setting].camera], &opts, &Scoring::Inliers)).collect();
                let ok = outcomes.iter().zip(&chosen).filter(|(o, s)| errors(o, s).ok).count();
                let ms = median(outcomes.iter().map(|o| 1e3 * o.seconds).collect());
                format!("LO {}: success {ok}/{}, median {ms:.2} ms", if lo { "on" } else { "off" }, chosen.len())
            })
            .collect();
        println!("outliers {ratio:.1}: {}", row.join("; "));
    }
}

fn main() -> Result<()> {
    let trials: usize = env_parse("PNP_TRIALS", 10)?;
    let max_error: f64 = env_parse("PNP_MAX_ERROR", 4.0)?;
    ensure!(trials > 0, "PNP_TRIALS must be positive");
    ensure!(max_error > 0.0 && max_error.is_finite(), "PNP_MAX_ERROR must be positive");
    let out_dir = std::env::var_os("PNP_OUT").map(PathBuf::from).unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/pnp"));
    std::fs::create_dir_all(&out_dir).with_context(|| format!("create {}", out_dir.display()))?;
    let cams = cameras()?;
    let (settings, sets) = settings_and_sets(&cams, trials)?;
    println!("{} settings x {} trials = {} sets; threshold {} px for both", settings.len(), trials, sets.len(), max_error);

    // Ours, plain and weighted (mu = 1), one call at a time on this thread.
    let opts = RansacOptions { max_error_px: max_error, ..RansacOptions::default() };
    let ones: Vec<Scoring> = MATCH_COUNTS.iter().map(|&n| Scoring::Weighted(vec![1.0; n])).collect();
    let _ = run_ours(&sets[0], &cams[settings[0].camera], &opts, &Scoring::Inliers); // warm-up
    let t0 = Instant::now();
    let mut plain = Vec::with_capacity(sets.len());
    let mut weighted = Vec::with_capacity(sets.len());
    for set in &sets {
        let s = &settings[set.setting];
        let cam = &cams[s.camera];
        plain.push(run_ours(set, cam, &opts, &Scoring::Inliers));
        let w = MATCH_COUNTS.iter().position(|&n| n == s.n).map(|i| &ones[i]).context("weights for the match count")?;
        weighted.push(run_ours(set, cam, &opts, w));
    }
    println!("ours: {:.1} s for both modes", t0.elapsed().as_secs_f64());
    let t0 = Instant::now();
    let colmap = run_colmap_all(&sets, &settings, &cams, max_error)?;
    println!("colmap: {:.1} s (including the Python start)", t0.elapsed().as_secs_f64());

    let csv = report(&settings, &sets, &cams, [&plain, &weighted, &colmap])?;
    if std::env::var("PNP_LO_ABLATION").is_ok_and(|v| v == "1") {
        local_optimisation_ablation(&settings, &sets, &cams, max_error);
    }
    let out_dir = out_dir.canonicalize().unwrap_or(out_dir);
    let csv_path = out_dir.join("pnp.csv");
    std::fs::write(&csv_path, csv).with_context(|| format!("write {}", csv_path.display()))?;
    println!("wrote {}", csv_path.display());
    Ok(())
}
