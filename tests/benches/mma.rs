//! Matching accuracy in the spirit of HPatches (which cannot be downloaded here): image
//! pairs made from the photos in ../shared/data by random homographies (viewpoint) and
//! photometric changes (gamma, gain, blur, noise: illumination); mean matching accuracy
//! (MMA) of mutual nearest-neighbour matches at 1 to 10 px, as in the paper's Fig. 3.
//!
//! `cargo bench -p integration-tests --bench mma` writes target/mma/{mma.csv, mma.md, mma.png}
//! (MMA_OUT=DIR to choose; MMA_SIZE=longest side, default 640). MMA_SUBPIXEL=1 adds
//! XFeat (../shared/models-xfeat) and each dense extractor again with its keypoints
//! refined to sub-pixel positions (`--subpixel`), on the same pairs, named "... subpixel".

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::Matrix3;
use rand::{Rng, SeedableRng};
use shared::evaluation::{accuracy_at, covisible, match_errors};
use shared::features::{build_extractors, enhance_descriptors, DescriptorScore, ExtractionConfig, FeatureSet};
use shared::image::{apply_photometric, resize_to_longest_side, warp_homography, Photometric};
use shared::model_runtime::ModelCatalog;
use integration_tests::plot::{line_panels, Panel, Series};

const THRESHOLDS: [f64; 10] = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0];

fn random_viewpoint(w: f64, h: f64, rng: &mut impl Rng) -> Matrix3<f64> {
    let angle = rng.random_range(-25.0..25.0);
    let scale = rng.random_range(0.75..1.1);
    let sim = shared::geometry::similarity_about(w / 2.0, h / 2.0, angle, scale);
    // Perspective part about the centre, as a camera turning out of the image plane.
    let (p1, p2): (f64, f64) = (rng.random_range(-3e-4..3e-4), rng.random_range(-3e-4..3e-4));
    let c = Matrix3::new(1.0, 0.0, -w / 2.0, 0.0, 1.0, -h / 2.0, 0.0, 0.0, 1.0);
    let persp = Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, p1, p2, 1.0);
    let back = c.try_inverse().unwrap();
    let shift = Matrix3::new(1.0, 0.0, rng.random_range(-0.05..0.05) * w, 0.0, 1.0, rng.random_range(-0.05..0.05) * h, 0.0, 0.0, 1.0);
    let hm = shift * sim * back * persp * c;
    hm / hm[(2, 2)]
}

fn random_illumination(rng: &mut impl Rng) -> Photometric {
    Photometric {
        gamma: 2f32.powf(rng.random_range(-1.0..1.0)),
        gain: rng.random_range(0.6..1.4),
        blur_sigma: rng.random_range(0.0..1.5),
        noise_sigma: rng.random_range(2.0..8.0),
    }
}

struct Pair {
    category: &'static str,
    source: usize,
    image: image::RgbImage,
    h: Matrix3<f64>,
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared");
    let out_dir = std::env::var_os("MMA_OUT").map(PathBuf::from).unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/mma"));
    let size: u32 = std::env::var("MMA_SIZE").ok().and_then(|v| v.parse().ok()).unwrap_or(640);
    std::fs::create_dir_all(&out_dir).expect("create output directory");
    let mut paths: Vec<PathBuf> = ["data/sacre_coeur", "data/cityscapes_frankfurt"]
        .iter()
        .flat_map(|d| std::fs::read_dir(root.join(d)).expect("../shared/data beside the checkout").map(|e| e.unwrap().path()))
        .filter(|p| shared::image::has_image_extension(p))
        .collect();
    paths.sort();
    let images: Vec<image::RgbImage> =
        paths.iter().map(|p| resize_to_longest_side(&shared::image::load_rgb(p).expect("readable image"), size).image).collect();

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2020);
    let mut pairs = Vec::new();
    for (i, img) in images.iter().enumerate() {
        let (w, h) = (img.width(), img.height());
        let hv = random_viewpoint(w as f64, h as f64, &mut rng);
        pairs.push(Pair { category: "viewpoint", source: i, image: warp_homography(img, &hv, w, h), h: hv });
        let change = random_illumination(&mut rng);
        pairs.push(Pair { category: "illumination", source: i, image: apply_photometric(img, &change, rng.random()), h: Matrix3::identity() });
    }

    let subpixel = std::env::var_os("MMA_SUBPIXEL").is_some();
    let catalog = ModelCatalog::load(&root.join(if subpixel { "models-xfeat" } else { "models" })).expect("../shared/models");
    let config = ExtractionConfig { max_image_size: size, max_keypoints: 4096, ..Default::default() };
    let mut extractors = build_extractors(&["r2d2".into(), "disk".into(), "classic".into()], Some(&catalog), &config).expect("extractors");
    // The refined ones after the others: extractors 3.. are r2d2, disk, xfeat with
    // sub-pixel keypoints, then xfeat as it is.
    let refined = ExtractionConfig { subpixel: true, ..config.clone() };
    if subpixel {
        extractors.extend(build_extractors(&["r2d2".into(), "disk".into(), "xfeat".into()], Some(&catalog), &refined).expect("extractors"));
        extractors.extend(build_extractors(&["xfeat".into()], Some(&catalog), &config).expect("extractors"));
    }
    let t0 = Instant::now();
    // features[e][k]: extractor e on source image k (k < n) or pair image k - n.
    let n = images.len();
    let all_images: Vec<&image::RgbImage> = images.iter().chain(pairs.iter().map(|p| &p.image)).collect();
    let features: Vec<Vec<FeatureSet>> = extractors
        .iter()
        .map(|e| {
            let t = Instant::now();
            let f: Vec<FeatureSet> = all_images.iter().map(|img| e.extract(img).expect("extraction")).collect();
            println!("extracted {} on {} images in {:.1} s", e.name(), all_images.len(), t.elapsed().as_secs_f64());
            f
        })
        .collect();
    // The enhanced descriptor (Eq. 2) on the same keypoints, exactly what `r2d2-enhanced`
    // extracts, in each reading of s: reliability, repeatability or their product, as they
    // are (in [floor, 1], the floor being the detection threshold) or rescaled to [0, 1].
    let readings: Vec<(String, Vec<FeatureSet>)> = [DescriptorScore::Reliability, DescriptorScore::Repeatability, DescriptorScore::Product]
        .into_iter()
        .flat_map(|score| [false, true].map(|rescaled| (score, rescaled)))
        .map(|(score, rescaled)| {
            let reading = ExtractionConfig { descriptor_score: score, descriptor_score_rescaled: rescaled, ..config.clone() };
            let name = format!("r2d2-enhanced ({score:?}{})", if rescaled { ", rescaled" } else { "" }).to_lowercase();
            let sets = features[0]
                .iter()
                .map(|f| {
                    let mut e = f.clone();
                    enhance_descriptors(&mut e, &reading);
                    e
                })
                .collect();
            (name, sets)
        })
        .collect();

    let mut methods: Vec<(&str, Vec<&Vec<FeatureSet>>)> = vec![("r2d2", vec![&features[0]])];
    methods.extend(readings.iter().map(|(name, sets)| (name.as_str(), vec![sets])));
    methods.extend([("disk", vec![&features[1]]), ("r2d2+disk", vec![&features[0], &features[1]]), ("classic", vec![&features[2]])]);
    if subpixel {
        methods.extend([("r2d2 subpixel", vec![&features[3]]), ("disk subpixel", vec![&features[4]]), ("xfeat", vec![&features[6]]), ("xfeat subpixel", vec![&features[5]])]);
    }
    // mma[method][category] = (sum of per-pair accuracies per threshold, pairs, matches)
    let mut mma: BTreeMap<(String, String), (Vec<f64>, usize, usize)> = BTreeMap::new();
    for (name, sets) in &methods {
        for (k, pair) in pairs.iter().enumerate() {
            let (w, h) = (pair.image.width(), pair.image.height());
            let inv = pair.h.try_inverse().unwrap();
            let mut errors = Vec::new();
            for set in sets {
                let a = &set[pair.source];
                let b = &set[n + k];
                let a = a.subset(&covisible(&a.keypoints, &pair.h, w, h));
                let b = b.subset(&covisible(&b.keypoints, &inv, w, h));
                let m = shared::matching::match_feature_sets(&a, &b, &Default::default());
                errors.extend(match_errors(&a.keypoints, &b.keypoints, &m, &pair.h));
            }
            let acc = accuracy_at(&errors, &THRESHOLDS);
            for cat in [pair.category, "overall"] {
                let e = mma.entry((name.to_string(), cat.to_string())).or_insert((vec![0.0; THRESHOLDS.len()], 0, 0));
                e.0.iter_mut().zip(&acc).for_each(|(s, a)| *s += a);
                e.1 += 1;
                e.2 += errors.len();
            }
        }
    }

    let categories = ["illumination", "viewpoint", "overall"];
    let mut csv = String::from("method,category,threshold_px,mma,mean_matches\n");
    let mut md = format!(
        "MMA on {} pairs ({} viewpoint, {} illumination) from {} images of ../shared/data at longest side {size}; mutual NN, covisible keypoints.\n\n| method | category | mean matches | MMA@1 | MMA@2 | MMA@3 | MMA@5 | MMA@10 |\n|---|---|---|---|---|---|---|---|\n",
        pairs.len(),
        n,
        n,
        n
    );
    let mut panels: Vec<Panel> = categories.iter().map(|c| Panel { title: c.to_string(), series: vec![] }).collect();
    for (name, _) in &methods {
        for (ci, cat) in categories.iter().enumerate() {
            let (sum, count, matches) = &mma[&(name.to_string(), cat.to_string())];
            let values: Vec<f64> = sum.iter().map(|s| s / *count as f64).collect();
            let mean_matches = *matches as f64 / *count as f64;
            for (t, v) in THRESHOLDS.iter().zip(&values) {
                csv += &format!("{name},{cat},{t},{v:.4},{mean_matches:.1}\n");
            }
            md += &format!(
                "| {name} | {cat} | {mean_matches:.0} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |\n",
                values[0], values[1], values[2], values[4], values[9]
            );
            panels[ci].series.push(Series { name: name.to_string(), points: THRESHOLDS.iter().copied().zip(values).collect() });
        }
    }
    std::fs::write(out_dir.join("mma.csv"), csv).expect("write csv");
    std::fs::write(out_dir.join("mma.md"), &md).expect("write table");
    line_panels(&out_dir.join("mma.png"), &panels, "threshold [px]", "MMA", (1.0, 10.0), (0.0, 1.0)).expect("plot");
    println!("{md}");
    println!("wrote {}/mma.csv, mma.md, mma.png in {:.0} s", out_dir.display(), t0.elapsed().as_secs_f64());
}
