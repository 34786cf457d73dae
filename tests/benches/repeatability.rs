//! Keypoint repeatability and its error where the true correspondence is known: the
//! synthetic street (data_samples, seed 7, 640x480) is rendered from its 12 mapping
//! cameras and its 8 query cameras (cars moved, light changed), and every keypoint of one
//! view is carried into another by the scene's exact geometry: the ray through it is cast
//! into the scene (`World::probe`), the hit is projected into the other camera, and it
//! counts only where the other camera sees that same surface (its own ray there hits it
//! within 1 % of the depth). The distance from the projection to the nearest keypoint of
//! the other view is the keypoint's error; repeatability at e px is the share of
//! covisible keypoints whose error is at most e; the localization error is the mean error
//! of those repeated within 3 px.
//!
//! Pairs: each mapping view with the next (viewpoint), and each query with its nearest
//! mapping view (viewpoint, light and cars). Each extractor runs with integer keypoints
//! and with them refined to sub-pixel positions (`mapper build --subpixel`), on the same
//! images, in one run.
//!
//! `cargo bench -p integration-tests --bench repeatability` writes
//! target/repeatability/repeatability.md (REPEATABILITY_OUT=DIR to choose).

use std::path::{Path, PathBuf};
use std::time::Instant;

use data_samples::{build_scene, render_ss, CarSet, Lighting, Options, World};
use nalgebra::Vector3;
use shared::evaluation::accuracy_at;
use shared::features::{build_extractors, ExtractionConfig, FeatureSet};
use shared::model_runtime::ModelCatalog;

const THRESHOLDS: [f64; 3] = [1.0, 2.0, 3.0];

/// One view: its camera, which cars it saw, and its rendered image.
struct View {
    camera: data_samples::Camera,
    cars: CarSet,
    image: image::RgbImage,
}

/// Errors (px) of the covisible keypoints of `a` carried into `b`: the distance to the
/// nearest keypoint of `b` (infinite when none lies within 8 px).
fn carried_errors(a: &View, fa: &FeatureSet, b: &View, fb: &FeatureSet, worlds: &(World, World)) -> Vec<f64> {
    let world = |cars: CarSet| if matches!(cars, CarSet::Mapping) { &worlds.0 } else { &worlds.1 };
    // b's keypoints sorted by x, for a window search.
    let mut sorted: Vec<(f64, f64)> = fb.keypoints.iter().map(|k| (k.x as f64, k.y as f64)).collect();
    sorted.sort_by(|p, q| p.0.total_cmp(&q.0));
    let (w, h) = (b.camera.width as f64, b.camera.height as f64);
    let mut errors = Vec::new();
    for k in &fa.keypoints {
        // Keypoints sit at pixel centres' coordinates (pixel i spans [i - 0.5, i + 0.5]);
        // the renderer's continuous coordinates put pixel i's centre at i + 0.5.
        let (u, v) = (k.x as f64 + 0.5, k.y as f64 + 0.5);
        let (_, z) = world(a.cars).probe(&a.camera, u, v);
        if !z.is_finite() {
            continue;
        }
        let point: Vector3<f64> = a.camera.backproject(u, v, z as f64);
        let Some((ub, vb, zb)) = b.camera.project(&point) else { continue };
        if ub < 0.0 || vb < 0.0 || ub >= w || vb >= h {
            continue;
        }
        let (_, seen) = world(b.cars).probe(&b.camera, ub, vb);
        if !seen.is_finite() || (seen as f64 - zb).abs() > 0.01 * zb {
            continue;
        }
        let (x, y) = (ub - 0.5, vb - 0.5);
        let from = sorted.partition_point(|p| p.0 < x - 8.0);
        let nearest = sorted[from..].iter().take_while(|p| p.0 <= x + 8.0).map(|p| ((p.0 - x).powi(2) + (p.1 - y).powi(2)).sqrt()).fold(f64::INFINITY, f64::min);
        errors.push(nearest);
    }
    errors
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared");
    let out_dir = std::env::var_os("REPEATABILITY_OUT").map(PathBuf::from).unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/repeatability"));
    std::fs::create_dir_all(&out_dir).expect("create output directory");
    let t0 = Instant::now();

    let opts = Options::default();
    let scene = build_scene(opts.seed);
    let (mapping, queries) = data_samples::cameras(&scene, &opts);
    let render = |camera: &data_samples::Camera, light: &Lighting, cars: CarSet| {
        let r = render_ss(&scene, camera, light, cars, opts.supersample);
        View { camera: camera.clone(), cars, image: image::RgbImage::from_raw(r.width, r.height, r.rgb).expect("rendered image") }
    };
    let map_views: Vec<View> = mapping.iter().map(|(_, c)| render(c, &Lighting::mapping(), CarSet::Mapping)).collect();
    let query_views: Vec<View> = queries.iter().map(|(_, c)| render(c, &Lighting::query(), CarSet::Query)).collect();
    println!("rendered {} views in {:.1} s", map_views.len() + query_views.len(), t0.elapsed().as_secs_f64());
    let worlds = (World::new(&scene, CarSet::Mapping), World::new(&scene, CarSet::Query));

    // (category, a, b): a and b index map_views then query_views.
    let n = map_views.len();
    let mut pairs: Vec<(&str, usize, usize)> = (0..n - 1).map(|i| ("map to next map view", i, i + 1)).collect();
    for (q, view) in query_views.iter().enumerate() {
        let nearest = (0..n).min_by(|&i, &j| (map_views[i].camera.centre() - view.camera.centre()).norm().total_cmp(&(map_views[j].camera.centre() - view.camera.centre()).norm())).expect("mapping views");
        pairs.push(("query to nearest map view", n + q, nearest));
    }
    let views: Vec<&View> = map_views.iter().chain(&query_views).collect();

    let catalog = ModelCatalog::load(&root.join("models-xfeat")).expect("../shared/models-xfeat");
    let base = ExtractionConfig { max_image_size: 1024, max_keypoints: 4096, ..Default::default() };
    let mut md = format!(
        "Keypoint repeatability on the synthetic street (seed 7, 640x480): {} map-to-next-map pairs and {} query-to-nearest-map pairs, both directions, true correspondences from the scene's geometry.\n\n| extractor | keypoints | pairs | covisible keypoints | repeatability@1 | @2 | @3 | localization error px (repeated within 3 px) |\n|---|---|---|---|---|---|---|---|\n",
        n - 1,
        query_views.len()
    );
    for name in ["r2d2", "disk", "xfeat"] {
        for subpixel in [false, true] {
            let config = ExtractionConfig { subpixel, ..base.clone() };
            let extractor = build_extractors(&[name.into()], Some(&catalog), &config).expect("extractor").remove(0);
            let t = Instant::now();
            let features: Vec<FeatureSet> = views.iter().map(|v| extractor.extract(&v.image).expect("extraction")).collect();
            let label = format!("{name}{}", if subpixel { " subpixel" } else { "" });
            println!("extracted {label} on {} views in {:.1} s", views.len(), t.elapsed().as_secs_f64());
            let keypoints = features.iter().map(|f| f.keypoints.len()).sum::<usize>() as f64 / features.len() as f64;
            // Each pair's errors (both directions), computed once for its category and "all".
            let per_pair: Vec<(&str, Vec<f64>)> = pairs
                .iter()
                .map(|&(c, a, b)| {
                    let mut e = carried_errors(views[a], &features[a], views[b], &features[b], &worlds);
                    e.extend(carried_errors(views[b], &features[b], views[a], &features[a], &worlds));
                    (c, e)
                })
                .collect();
            for category in ["map to next map view", "query to nearest map view", "all"] {
                let chosen: Vec<&Vec<f64>> = per_pair.iter().filter(|(c, _)| category == "all" || *c == category).map(|(_, e)| e).collect();
                let errors: Vec<f64> = chosen.iter().flat_map(|e| e.iter().copied()).collect();
                let repeated: Vec<f64> = errors.iter().copied().filter(|&d| d <= 3.0).collect();
                let mean = repeated.iter().sum::<f64>() / repeated.len().max(1) as f64;
                let shares: Vec<String> = accuracy_at(&errors, &THRESHOLDS).iter().map(|s| format!("{s:.3}")).collect();
                md += &format!("| {label} ({category}) | {keypoints:.0} | {} | {} | {} | {mean:.3} |\n", chosen.len(), errors.len(), shares.join(" | "));
            }
        }
    }
    std::fs::write(out_dir.join("repeatability.md"), &md).expect("write table");
    println!("{md}");
    println!("wrote {}/repeatability.md in {:.0} s", out_dir.display(), t0.elapsed().as_secs_f64());
}
