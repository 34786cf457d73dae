//! `bench-report OUT_DIR`: turns what `scripts/benchmark.sh` measured under OUT_DIR into
//! OUT_DIR/report.md with PNG plots beside it (PnP against COLMAP, MMA, keypoint
//! repeatability, per-stage query times, recall curves of the ablation, map scaling,
//! city-scale maps, and the `--viz` pictures).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use serde_json::Value;
use shared::evaluation::{evaluate_poses, median};
use shared::geometry::read_poses;
use integration_tests::plot::{line_panels, stacked_bars, Panel, Series};

/// Query stages in pipeline order, as the report's `timings_ms` names them.
const STAGES: [&str; 13] =
    ["decode", "net_r2d2", "net_disk", "net_xfeat", "net_aliked-n16", "net_espnet", "net_pydnet", "retrieval", "matching_scw", "matching_2d3d_scc", "cluster", "ransac", "dcv"];
/// The maps and query runs of scripts/profiles.sh, each with its label.
const PROFILE_RUNS: [(&str, &str); 5] = [("standard", "standard (ALIKED n16, 1024 px)"), ("accurate", "accurate"), ("int8", "int8"), ("fast", "fast (XFeat, 1280 px)"), ("fast_1024", "fast at 1024 px")];
const ABLATIONS: [(&str, &str); 7] = [
    ("full", "full pipeline"),
    ("scw", "without scw"),
    ("scc", "without scc"),
    ("multi", "without multi"),
    ("cluster", "without cluster"),
    ("wransac", "without wransac"),
    ("dcv", "without dcv"),
];

/// A PnP benchmark setting: camera model, matches, outlier ratio, noise (as in pnp.csv).
type PnpSetting = (String, usize, String, String);

/// One method's figures in a setting: success rate, median ms, total ms, trials.
type PnpFigures = (f64, f64, f64, f64);

/// Writes one section of the report from the results folder.
type Section = fn(&Path, &mut String) -> Result<()>;

fn read_json(path: &Path) -> Result<Value> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_slice(&bytes).with_context(|| format!("{} is not valid JSON", path.display()))
}

fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))
}

/// `/usr/bin/time -f "%M %e"` output: (peak resident MB, wall seconds).
fn read_peak(path: &Path) -> Result<(f64, f64)> {
    let text = read_text(path)?;
    let last = text.lines().last().unwrap_or_default();
    let v: Vec<f64> = last.split_whitespace().filter_map(|x| x.parse().ok()).collect();
    if v.len() != 2 {
        bail!("{}: expected `peak_kB seconds`, got '{last}'", path.display());
    }
    Ok((v[0] / 1024.0, v[1]))
}

fn fmt(v: f64, digits: usize) -> String {
    if v.is_finite() {
        format!("{v:.digits$}")
    } else {
        "-".into()
    }
}

/// Slope of log(y) against log(x) through the first and last points: 1 is linear growth, 2 quadratic.
fn growth_exponent(points: &[(f64, f64)]) -> f64 {
    match (points.first(), points.last()) {
        (Some(&(x0, y0)), Some(&(x1, y1))) if x1 > x0 && y0 > 0.0 && y1 > 0.0 => (y1 / y0).ln() / (x1 / x0).ln(),
        _ => f64::NAN,
    }
}

fn growth_words(exponent: f64) -> &'static str {
    match exponent {
        e if !e.is_finite() => "unknown",
        e if e < 0.3 => "about constant",
        e if e < 0.75 => "sublinear",
        e if e < 1.3 => "about linear",
        e if e < 1.75 => "between linear and quadratic",
        _ => "quadratic or worse",
    }
}

fn pnp_section(out: &Path, md: &mut String) -> Result<()> {
    let csv = read_text(&out.join("pnp/pnp.csv"))?;
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).with_context(|| format!("pnp.csv has no column {name}"));
    let (c_cam, c_n, c_out, c_noise, c_trials, c_method, c_success, c_ms, c_total) =
        (col("camera")?, col("matches")?, col("outlier_ratio")?, col("noise_px")?, col("trials")?, col("method")?, col("success_rate")?, col("median_ms")?, col("total_ms")?);
    // setting -> method -> (success, median ms, total ms, trials)
    let mut settings: BTreeMap<PnpSetting, BTreeMap<String, PnpFigures>> = BTreeMap::new();
    for line in lines.filter(|l| !l.trim().is_empty()) {
        let f: Vec<&str> = line.split(',').collect();
        let num = |i: usize| f.get(i).and_then(|x| x.parse::<f64>().ok()).unwrap_or(f64::NAN);
        let key = (f[c_out].to_string(), num(c_n) as usize, f[c_cam].to_string(), f[c_noise].to_string());
        settings.entry(key).or_default().insert(f[c_method].to_string(), (num(c_success), num(c_ms), num(c_total), num(c_trials)));
    }
    let _ = writeln!(md, "## PnP beside COLMAP's\n");
    let _ = writeln!(
        md,
        "Identical synthetic 2D-3D sets, `cargo bench -p shared --bench pnp` (our LO-RANSAC plain and weighted with mu = 1, against pycolmap's \
         `estimate_and_refine_absolute_pose`; success: rotation < 1 deg and position < 1 % of depth). Per outlier ratio, over all cameras, \
         match counts and noise levels:\n"
    );
    let _ = writeln!(md, "| outliers | sets | success % plain / weighted / COLMAP | total s plain / weighted / COLMAP | time plain / COLMAP |");
    let _ = writeln!(md, "|---|---|---|---|---|");
    let mut ratios: Vec<String> = settings.keys().map(|k| k.0.clone()).collect();
    ratios.sort_by(|a, b| a.parse::<f64>().unwrap_or(0.0).total_cmp(&b.parse::<f64>().unwrap_or(0.0)));
    ratios.dedup();
    for ratio in &ratios {
        let mut success = [0.0; 3];
        let mut total = [0.0; 3];
        let mut sets = 0.0;
        for (_, methods) in settings.iter().filter(|(k, _)| &k.0 == ratio) {
            for (m, name) in ["plain", "weighted", "colmap"].iter().enumerate() {
                if let Some(&(s, _, t, n)) = methods.get(*name) {
                    success[m] += s * n;
                    total[m] += t;
                    if m == 0 {
                        sets += n;
                    }
                }
            }
        }
        let _ = writeln!(
            md,
            "| {ratio} | {sets} | {:.1} / {:.1} / {:.1} | {:.1} / {:.1} / {:.1} | {:.2} |",
            100.0 * success[0] / sets,
            100.0 * success[1] / sets,
            100.0 * success[2] / sets,
            total[0] / 1e3,
            total[1] / 1e3,
            total[2] / 1e3,
            total[0] / total[2]
        );
    }
    let _ = writeln!(md, "\nSettings where plain LO-RANSAC is less successful than COLMAP, or slower (median time per set):\n");
    let _ = writeln!(md, "| camera | matches | outliers | noise px | success % plain / COLMAP | median ms plain / COLMAP |");
    let _ = writeln!(md, "|---|---|---|---|---|---|");
    let mut worse = 0;
    for ((ratio, n, cam, noise), methods) in &settings {
        let (Some(p), Some(c)) = (methods.get("plain"), methods.get("colmap")) else { continue };
        if p.0 < c.0 || p.1 > c.1 {
            worse += 1;
            let _ = writeln!(md, "| {cam} | {n} | {ratio} | {noise} | {:.0} / {:.0} | {:.2} / {:.2} |", 100.0 * p.0, 100.0 * c.0, p.1, c.1);
        }
    }
    if worse == 0 {
        let _ = writeln!(md, "| none | | | | | |");
    }
    let _ = writeln!(md, "\n{} settings in all; the full table is in `pnp/pnp.csv`.\n", settings.len());
    Ok(())
}

fn mma_section(out: &Path, md: &mut String) -> Result<()> {
    let table = read_text(&out.join("mma/mma.md"))?;
    let _ = writeln!(md, "## Mean matching accuracy\n\n`cargo bench -p integration-tests --bench mma`: image pairs from ../shared/data under random homographies and photometric changes, at 640 px.\n");
    let _ = writeln!(md, "![MMA](mma/mma.png)\n\n{table}\n");
    Ok(())
}

fn repeatability_section(out: &Path, md: &mut String) -> Result<()> {
    let table = read_text(&out.join("repeatability/repeatability.md"))?;
    let _ = writeln!(md, "## Keypoint repeatability\n\n`cargo bench -p integration-tests --bench repeatability`: each extractor's keypoints with integer and sub-pixel positions, carried between views of the synthetic street by its exact geometry.\n\n{table}\n");
    Ok(())
}

/// Median of each stage over the queries of one report file, and the localized count.
fn stage_medians(report: &Value) -> (BTreeMap<String, f64>, usize, usize) {
    let entries = report.as_array().cloned().unwrap_or_default();
    let mut per_stage: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for e in &entries {
        if let Some(t) = e["timings_ms"].as_object() {
            for (k, v) in t {
                per_stage.entry(k.clone()).or_default().extend(v.as_f64());
            }
        }
    }
    let localized = entries.iter().filter(|e| e["localized"] == true).count();
    (per_stage.into_iter().map(|(k, v)| (k, median(v))).collect(), localized, entries.len())
}

fn speed_section(out: &Path, md: &mut String) -> Result<()> {
    let dir = out.join("speed");
    let mut runs: Vec<(String, PathBuf)> = std::fs::read_dir(&dir)
        .with_context(|| format!("cannot list {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("map.db").exists())
        .map(|p| (p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(), p))
        .collect();
    runs.sort();
    let _ = writeln!(md, "## Query speed per stage\n");
    let _ = writeln!(
        md,
        "`localizer query` with r2d2+disk, espnet and pydnet on this machine; medians over the queries (ms). `networks` is the sum of the \
         network rows; `rest` is everything else (retrieval, matching, SCW, SCC, clustering, RANSAC, DCV). Top-K is capped by the map's \
         image count.\n"
    );
    let _ = writeln!(md, "| map | longest side | top-K | queries | localized | total | networks | rest | {} |", STAGES.join(" | "));
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|{}", "---|".repeat(STAGES.len()));
    let (mut categories, mut values) = (Vec::new(), vec![Vec::new(); STAGES.len()]);
    let mut builds = String::new();
    for (name, path) in &runs {
        let (dataset, size) = name.rsplit_once('_').unwrap_or((name, ""));
        if let Ok(build) = read_json(&path.join("build.json")) {
            let stages = build["stage_seconds"].as_object().map(|o| o.iter().map(|(k, v)| format!("{k} {:.1}", v.as_f64().unwrap_or(0.0))).collect::<Vec<_>>().join(", "));
            let _ = writeln!(
                builds,
                "| {dataset} | {size} | {} | {} | {:.1} | {} |",
                build["images"], build["points3d"], build["total_seconds"].as_f64().unwrap_or(f64::NAN), stages.unwrap_or_default()
            );
        }
        for k in [5, 10, 20] {
            let Ok(report) = read_json(&path.join(format!("report_k{k}.json"))) else { continue };
            let (m, localized, total) = stage_medians(&report);
            let get = |s: &str| m.get(s).copied().unwrap_or(0.0);
            let cells: Vec<String> = STAGES.iter().map(|s| fmt(get(s), 0)).collect();
            let total_ms = get("total");
            let _ = writeln!(
                md,
                "| {dataset} | {size} | {k} | {total} | {localized} | {} | {} | {} | {} |",
                fmt(total_ms, 0),
                fmt(get("networks"), 0),
                fmt(total_ms - get("networks") - get("decode"), 0),
                cells.join(" | ")
            );
            categories.push(format!("{dataset} {size} K{k}"));
            for (i, s) in STAGES.iter().enumerate() {
                values[i].push(get(s) / 1e3);
            }
        }
    }
    if !categories.is_empty() {
        let parts: Vec<String> = STAGES.iter().map(|s| s.trim_start_matches("net_").to_string()).collect();
        stacked_bars(&out.join("stages.png"), "median time per query, by stage", &categories, &parts, &values, "seconds")?;
        let _ = writeln!(md, "\n![stage times](stages.png)\n");
    }
    let _ = writeln!(md, "Map builds of these runs (seconds):\n\n| map | longest side | images | 3D points | total s | stages s |\n|---|---|---|---|---|---|\n{builds}");
    let pytorch = read_text(&out.join("pytorch.txt")).unwrap_or_else(|_| "not run".into());
    let _ = writeln!(md, "PyTorch comparison: {}\n", pytorch.trim());
    Ok(())
}

/// Float against INT8 per network, and the profiles end to end (scripts/profiles.sh).
fn profiles_section(out: &Path, md: &mut String) -> Result<()> {
    let dir = out.join("profiles");
    let quantization = read_json(&dir.join("models/quantization_report.json"))?;
    let _ = writeln!(md, "## Precision and profiles
");
    let _ = writeln!(
        md,
        "INT8 variants by `scripts/quantize_models.py` (calibrated on sacre_coeur), each network timed float and INT8 at the parity input \
         (median of 3, 2 threads); a variant is written only when its outputs keep parity and it takes at most 0.8x the float time.\n"
    );
    let _ = writeln!(md, "| network | input | float s | INT8 s | INT8 / float | float nodes | last pass | written |\n|---|---|---|---|---|---|---|---|");
    for (name, r) in quantization.as_object().into_iter().flatten() {
        let (f, q) = (r["float_seconds"].as_f64().unwrap_or(f64::NAN), r["int8_seconds"].as_f64().unwrap_or(f64::NAN));
        let last = r["passes"].as_array().and_then(|p| p.last()).cloned().unwrap_or_default();
        let figures: Vec<String> = last["figures"]
            .as_object()
            .into_iter()
            .flatten()
            .flat_map(|(o, f)| f.as_object().into_iter().flatten().map(move |(k, v)| format!("{o} {k} {}", fmt(v.as_f64().unwrap_or(f64::NAN), 3))))
            .collect();
        let _ = writeln!(
            md,
            "| {name} | {} | {} | {} | {} | {} | {} | {} |",
            r["input"].as_str().unwrap_or(""),
            fmt(f, 3),
            fmt(q, 3),
            fmt(q / f, 2),
            last["float_nodes"],
            figures.join("; "),
            r["written"].as_str().unwrap_or("")
        );
    }
    let _ = writeln!(md, "\nA 20-image map of Herz-Jesus-P25 (surveyed poses) built with each profile, from empty caches, seconds:\n");
    let _ = writeln!(md, "| profile | total | against accurate | stages |\n|---|---|---|---|");
    let accurate = read_json(&dir.join("build_accurate.json")).ok().and_then(|b| b["total_seconds"].as_f64());
    for (name, label) in PROFILE_RUNS {
        let Ok(b) = read_json(&dir.join(format!("build_{name}.json"))) else { continue };
        let stages: Vec<String> = b["stage_seconds"].as_object().into_iter().flatten().map(|(k, v)| format!("{k} {:.1}", v.as_f64().unwrap_or(0.0))).collect();
        let total = b["total_seconds"].as_f64().unwrap_or(f64::NAN);
        let speedup = match accurate {
            _ if name == "accurate" => "the baseline".to_string(),
            Some(a) => format!("{:.1}x faster", a / total),
            None => "-".to_string(),
        };
        let _ = writeln!(md, "| {label} | {} | {speedup} | {} |", fmt(total, 1), stages.join(", "));
    }
    let _ = writeln!(md, "\nIts 5 other photos as queries (no cache), medians over the queries (ms), and their accuracy against the survey:\n");
    let _ = writeln!(md, "| query | localized | (0.05 m, 0.5 deg) | (0.25 m, 2 deg) | median m | median deg | total | networks | {} |", STAGES.join(" | "));
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|{}", "---|".repeat(STAGES.len()));
    let (mut categories, mut values) = (Vec::new(), vec![Vec::new(); STAGES.len()]);
    for (name, label) in PROFILE_RUNS {
        let (Ok(report), Ok(eval)) = (read_json(&dir.join(format!("query_{name}.json"))), read_json(&dir.join(format!("query_{name}_eval.json")))) else { continue };
        let (m, localized, total) = stage_medians(&report);
        let get = |s: &str| m.get(s).copied().unwrap_or(0.0);
        let recall = |i: usize| fmt(100.0 * eval["recall"][i]["fraction"].as_f64().unwrap_or(f64::NAN), 0);
        let label = label.to_string();
        let cells: Vec<String> = STAGES.iter().map(|s| fmt(get(s), 0)).collect();
        let _ = writeln!(
            md,
            "| {label} | {localized}/{total} | {}% | {}% | {} | {} | {} | {} | {} |",
            recall(0),
            recall(1),
            fmt(eval["median_position_error_m"].as_f64().unwrap_or(f64::NAN), 4),
            fmt(eval["median_rotation_error_deg"].as_f64().unwrap_or(f64::NAN), 3),
            fmt(get("total"), 0),
            fmt(get("networks"), 0),
            cells.join(" | ")
        );
        categories.push(label);
        for (i, s) in STAGES.iter().enumerate() {
            values[i].push(get(s) / 1e3);
        }
    }
    if !categories.is_empty() {
        let parts: Vec<String> = STAGES.iter().map(|s| s.trim_start_matches("net_").to_string()).collect();
        stacked_bars(&dir.join("profiles.png"), "median time per query, by stage and profile", &categories, &parts, &values, "seconds")?;
        let _ = writeln!(md, "\n![per-stage time per profile](profiles/profiles.png)\n");
    }
    if let Ok(text) = read_text(&dir.join("serve_standard.txt")) {
        let requests = text.lines().filter(|l| l.split_whitespace().count() == 3).count();
        let p50 = text.lines().find_map(|l| l.strip_prefix("p50 ")).unwrap_or("-");
        let _ = writeln!(md, "`localizer serve` (the standard profile) on the standard map, the 5 photos posted one after the other (3 rounds, {requests} requests, nothing queued): p50 {p50} ms.\n");
    }
    Ok(())
}

fn ablation_section(out: &Path, md: &mut String) -> Result<()> {
    let dir = out.join("ablation");
    let gt = read_poses(&dir.join("gt.txt"))?;
    let _ = writeln!(md, "## Ablation on the synthetic scene (cars moved, lighting changed)\n");
    let _ = writeln!(md, "The speed run's map (8 images at their surveyed poses, r2d2+disk at 640 px, top-K 10) and its 5 queries; each stage disabled alone. \
         `scripts/ablation.sh` runs the same on a larger scene (12 mapping images, 8 queries).\n");
    let _ = writeln!(md, "| configuration | (0.25 m, 2 deg) % | (0.5 m, 5 deg) % | (5 m, 10 deg) % | median position error m | median rotation error deg | missing |");
    let _ = writeln!(md, "|---|---|---|---|---|---|---|");
    let mut series = Vec::new();
    for (tag, label) in ABLATIONS {
        let Ok(estimates) = read_poses(&dir.join(format!("poses_{tag}.txt"))) else { continue };
        let ev = evaluate_poses(&estimates, &gt, &[(0.25, 2.0), (0.5, 5.0), (5.0, 10.0)]);
        let cells: Vec<String> = ev.recall.iter().map(|r| format!("{:.1}", 100.0 * r.fraction)).collect();
        let _ = writeln!(
            md,
            "| {label} | {} | {} | {} | {} |",
            cells.join(" | "),
            fmt(ev.median_position_error_m, 3),
            fmt(ev.median_rotation_error_deg, 3),
            ev.missing
        );
        // Recall against the position threshold (rotation within 5 degrees).
        let points = (0..=50)
            .map(|i| {
                let t = 0.01 * i as f64;
                let within = ev.errors.values().filter(|(p, r)| *p <= t && *r <= 5.0).count();
                (t, within as f64 / ev.total.max(1) as f64)
            })
            .collect();
        series.push(Series { name: label.to_string(), points });
    }
    let panel = Panel { title: "synthetic scene: localized within the position threshold (and 5 deg)".into(), series };
    line_panels(&out.join("recall.png"), &[panel], "position threshold [m]", "fraction localized", (0.0, 0.5), (0.0, 1.05))?;
    let _ = writeln!(md, "\n![recall curves](recall.png)\n");
    Ok(())
}

fn scaling_section(out: &Path, md: &mut String) -> Result<()> {
    let dir = out.join("scaling");
    let mut sizes: Vec<(usize, PathBuf)> = std::fs::read_dir(&dir)
        .with_context(|| format!("cannot list {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter_map(|p| p.file_name()?.to_str()?.strip_prefix('n')?.parse().ok().map(|n| (n, p.clone())))
        .collect();
    sizes.sort();
    let _ = writeln!(md, "## Scaling with the map size\n");
    let _ = writeln!(
        md,
        "Synthetic street maps (320x240, `classic` features, espnet labels, triangulated at the surveyed poses, retrieval pairs past 40 images); \
         5 queries each with the full pipeline (classic, espnet, pydnet). Peak memory is the OS's maximum resident set (`/usr/bin/time`), \
         the COLMAP helper process included.\n"
    );
    let _ = writeln!(
        md,
        "| images | pairs verified | 3D points | build s | features s | matching s | COLMAP s | peak build MB | bundle MB | bytes / image | bytes / point | query ms | peak query MB | localized |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    let mut curves: BTreeMap<&str, Vec<(f64, f64)>> = BTreeMap::new();
    for (n, path) in &sizes {
        let build = read_json(&path.join("build.json"))?;
        let inspect = read_json(&path.join("inspect.json"))?;
        let (build_mb, _) = read_peak(&path.join("build_peak.txt"))?;
        let (query_mb, _) = read_peak(&path.join("query_peak.txt"))?;
        let (m, localized, total) = stage_medians(&read_json(&path.join("report.json"))?);
        let stage = |s: &str| build["stage_seconds"][s].as_f64().unwrap_or(f64::NAN);
        let bytes = inspect["bundle_bytes"].as_f64().unwrap_or(f64::NAN);
        let points = build["points3d"].as_f64().unwrap_or(f64::NAN);
        let total_s = build["total_seconds"].as_f64().unwrap_or(f64::NAN);
        let query_ms = m.get("total").copied().unwrap_or(f64::NAN);
        let _ = writeln!(
            md,
            "| {n} | {} | {points} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {localized}/{total} |",
            build["verified_pairs"],
            fmt(total_s, 1),
            fmt(stage("features"), 1),
            fmt(stage("matching"), 1),
            fmt(stage("COLMAP"), 1),
            fmt(build_mb, 0),
            fmt(bytes / 1e6, 1),
            fmt(bytes / *n as f64, 0),
            fmt(bytes / points, 0),
            fmt(query_ms, 0),
            fmt(query_mb, 0),
        );
        let x = *n as f64;
        for (name, y) in [
            ("build s", total_s),
            ("features s", stage("features")),
            ("matching s", stage("matching")),
            ("COLMAP s", stage("COLMAP")),
            ("peak build MB", build_mb),
            ("bundle MB", bytes / 1e6),
            ("query ms", query_ms),
            ("peak query MB", query_mb),
        ] {
            curves.entry(name).or_default().push((x, y));
        }
    }
    let _ = writeln!(md, "\nGrowth from the smallest to the largest map (exponent of a power law through the two ends; 1 is linear):\n");
    for (name, points) in &curves {
        let e = growth_exponent(points);
        let _ = writeln!(md, "- {name}: exponent {} ({})", fmt(e, 2), growth_words(e));
    }
    let plots: [(&str, &str, &[&str]); 3] = [
        ("scaling_build.png", "seconds", &["build s", "features s", "matching s", "COLMAP s"]),
        ("scaling_memory.png", "MB", &["peak build MB", "bundle MB", "peak query MB"]),
        ("scaling_query.png", "ms per query", &["query ms"]),
    ];
    plot_against_images(out, md, &curves, &plots, "database images")
}

/// One line plot per (file, unit, curve names) of `curves` against the map's images,
/// each linked in the report.
fn plot_against_images(out: &Path, md: &mut String, curves: &BTreeMap<&str, Vec<(f64, f64)>>, plots: &[(&str, &str, &[&str])], x_label: &str) -> Result<()> {
    let x_max = curves.values().flatten().map(|p| p.0).fold(1.0, f64::max) * 1.05;
    for (file, unit, names) in plots {
        let series: Vec<Series> = names.iter().filter_map(|n| curves.get(n).map(|p| Series { name: n.to_string(), points: p.clone() })).collect();
        let y_max = series.iter().flat_map(|s| s.points.iter().map(|p| p.1)).filter(|v| v.is_finite()).fold(0.0, f64::max) * 1.1;
        let panel = Panel { title: format!("{unit} against map images"), series };
        line_panels(&out.join(file), &[panel], x_label, unit, (0.0, x_max), (0.0, y_max.max(1e-6)))?;
        let _ = writeln!(md, "\n![{unit}]({file})");
    }
    let _ = writeln!(md);
    Ok(())
}

/// `scripts/scale_bench.sh`'s maps of growing size: opening, memory and query time.
fn city_scale_section(out: &Path, md: &mut String) -> Result<()> {
    let scale = read_json(&out.join("scale/scale.json"))?;
    let maps = scale["maps"].as_array().context("scale.json has no maps")?;
    let _ = writeln!(md, "## City-scale maps
");
    let _ = writeln!(
        md,
        "Maps tiled from one real map (`scale-bench tile`: the fast profile's Herz-Jesus-P25 map copied side by side, ids, poses and \
         points moved per copy, each copy's global descriptors keyed so that copies are unrelated): real rows and sizes, a synthetic \
         district. Opening as the localizer does (catalog only; features read per retrieved image), 5 runs in fresh processes, medians; \
         {} queries with the networks' outputs cached, so the map's share of a query is what is timed.\n",
        scale["queries"]
    );
    let _ = writeln!(md, "| images | file MB | open s | resident MiB after open | median query s | peak resident MiB over the queries | poses equal to the smallest map's |");
    let _ = writeln!(md, "|---|---|---|---|---|---|---|");
    let mut curves: BTreeMap<&str, Vec<(f64, f64)>> = BTreeMap::new();
    for m in maps {
        let f = |k: &str| m[k].as_f64().unwrap_or(f64::NAN);
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} |",
            m["images"],
            fmt(f("file_bytes") / 1e6, 1),
            fmt(f("open_s"), 3),
            fmt(f("rss_mib_after_open"), 0),
            fmt(f("median_query_s"), 3),
            fmt(f("peak_rss_mib_queries"), 0),
            m["poses_equal_smallest"].as_str().unwrap_or("?")
        );
        for (name, y) in [("open s", f("open_s")), ("median query s", f("median_query_s")), ("resident MiB after open", f("rss_mib_after_open")), ("peak resident MiB, queries", f("peak_rss_mib_queries"))] {
            curves.entry(name).or_default().push((f("images"), y));
        }
    }
    let r = &scale["retrieval"];
    let _ = writeln!(
        md,
        "\nBrute-force retrieval (`top_k_cosine`) over {} random {}-d descriptors: {} s per query, a matrix of {} MiB.\n",
        r["images"],
        r["dim"],
        fmt(r["median_query_s"].as_f64().unwrap_or(f64::NAN), 3),
        fmt(r["matrix_mib"].as_f64().unwrap_or(f64::NAN), 0)
    );
    let plots: [(&str, &str, &[&str]); 2] = [("scale_time.png", "seconds", &["open s", "median query s"]), ("scale_memory.png", "MiB", &["resident MiB after open", "peak resident MiB, queries"])];
    plot_against_images(out, md, &curves, &plots, "map images")
}

fn viz_section(out: &Path, md: &mut String) -> Result<()> {
    let dir = out.join("viz");
    let list = |d: &Path| -> Result<Vec<String>> {
        let mut names: Vec<String> = std::fs::read_dir(d)
            .with_context(|| format!("cannot list {}", d.display()))?
            .filter_map(|e| e.ok()?.file_name().into_string().ok())
            .collect();
        names.sort();
        Ok(names)
    };
    let _ = writeln!(
        md,
        "## What the localizer saw\n\n`localizer query --viz`: `_scc` shows the query beside its best candidate, matches kept by SCC in cyan and \
         rejected in red; `_dcv` shows the pydnet depth (jet) beside the inliers, cyan where DCV finds them consistent, red where not. \
         The first query of each dataset; the others are in `viz/`.\n"
    );
    for dataset in list(&dir)?.into_iter().filter(|d| dir.join(d).is_dir()) {
        let pictures: Vec<String> = list(&dir.join(&dataset))?.into_iter().filter(|n| n.ends_with(".png")).collect();
        let Some(first) = pictures.first().and_then(|p| p.rsplit_once('_')).map(|(stem, _)| stem.to_string()) else { continue };
        let _ = writeln!(md, "### {dataset}: {first}\n");
        for p in pictures.iter().filter(|p| p.rsplit_once('_').map(|(stem, _)| stem) == Some(first.as_str())) {
            let _ = writeln!(md, "![{p}](viz/{dataset}/{p})\n");
        }
    }
    Ok(())
}

/// The field page as the browser test saw it (tests/tests/field_page.rs with
/// FIELD_PAGE_SHOTS): a phone-sized and a desktop-sized page after localizing a photo.
fn field_page_section(out: &Path, md: &mut String) -> Result<()> {
    let dir = out.join("field_page");
    let shots = ["phone", "desktop", "bad_file"].map(|w| format!("field_page_{w}.png"));
    if let Some(missing) = shots.iter().find(|s| !dir.join(s).is_file()) {
        bail!("{} is missing (the browser test did not run: scripts/setup_browser.sh)", dir.join(missing).display());
    }
    let _ = writeln!(
        md,
        "## The field page\n\n`localizer serve`'s page at `/`, in headless Chromium (`tests/tests/field_page.rs`): the synthetic street's map, \
         one query photo uploaded through the form from a phone-sized (390 px) and a desktop-sized (1280 px) page at once, then a file \
         that is not an image.\n"
    );
    for (shot, what) in shots.iter().zip(["Phone, 390 px wide", "Desktop, 1280 px wide", "A file that is not an image"]) {
        let _ = writeln!(md, "### {what}\n\n![{what}](field_page/{shot})\n");
    }
    Ok(())
}

fn run(out: &Path) -> Result<()> {
    if !out.is_dir() {
        bail!("{} is not a folder of benchmark results; run scripts/benchmark.sh {} first", out.display(), out.display());
    }
    let mut md = String::from("# Benchmark report\n\n");
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|c| c.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string()))
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let _ = writeln!(md, "Written by `scripts/benchmark.sh` on {cores} cores of {cpu}, {}.\n", chrono::Utc::now().format("%Y-%m-%d %H:%M UTC"));
    if let Ok(times) = read_text(&out.join("suite_seconds.txt")) {
        let parts: Vec<String> = times.lines().map(|l| format!("{l} s")).collect();
        let _ = writeln!(md, "Suite sections: {}.\n", parts.join(", "));
    }
    let sections: [(&str, Section); 10] = [
        ("PnP", pnp_section),
        ("MMA", mma_section),
        ("repeatability", repeatability_section),
        ("speed", speed_section),
        ("precision and profiles", profiles_section),
        ("ablation", ablation_section),
        ("scaling", scaling_section),
        ("city scale", city_scale_section),
        ("pictures", viz_section),
        ("field page", field_page_section),
    ];
    let mut missing = Vec::new();
    for (name, section) in sections {
        if let Err(e) = section(out, &mut md) {
            let _ = writeln!(md, "## {name}\n\nnot available: {e:#}\n");
            missing.push(format!("{name} ({e:#})"));
        }
    }
    let path = out.join("report.md");
    shared::files::write_atomically(&path, md.as_bytes())?;
    println!("wrote {}", path.display());
    if !missing.is_empty() {
        bail!("the report lacks: {}", missing.join("; "));
    }
    Ok(())
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().collect();
    let [_, out] = args.as_slice() else {
        eprintln!("usage: bench-report OUT_DIR   (the folder scripts/benchmark.sh wrote)");
        return ExitCode::from(2);
    };
    match run(Path::new(out)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("bench-report: {e:#}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn growth_exponent_tells_linear_from_quadratic() {
        let linear: Vec<(f64, f64)> = [50.0, 200.0, 1000.0].iter().map(|&n| (n, 3.0 * n + 1.0)).collect();
        let quadratic: Vec<(f64, f64)> = [50.0, 200.0, 1000.0].iter().map(|&n| (n, 0.5 * n * n)).collect();
        assert!((growth_exponent(&linear) - 1.0).abs() < 0.01, "{}", growth_exponent(&linear));
        assert!((growth_exponent(&quadratic) - 2.0).abs() < 1e-9);
        assert_eq!(growth_words(growth_exponent(&linear)), "about linear");
        assert_eq!(growth_words(growth_exponent(&quadratic)), "quadratic or worse");
        assert!(growth_exponent(&[(10.0, 1.0)]).is_nan(), "one point has no growth");
    }

    #[test]
    fn stage_medians_take_the_median_per_stage_over_queries() {
        let report = serde_json::json!([
            {"localized": true, "timings_ms": {"total": 10.0, "dcv": 1.0}},
            {"localized": false, "timings_ms": {"total": 30.0}},
            {"localized": true, "timings_ms": {"total": 20.0, "dcv": 3.0}},
        ]);
        let (m, localized, total) = stage_medians(&report);
        assert_eq!((localized, total), (2, 3));
        assert_eq!(m["total"], 20.0);
        assert_eq!(m["dcv"], 2.0);
    }

    #[test]
    fn a_missing_results_folder_is_named() {
        let e = run(Path::new("/nonexistent/bench")).unwrap_err().to_string();
        assert!(e.contains("/nonexistent/bench") && e.contains("scripts/benchmark.sh"), "{e}");
    }
}
