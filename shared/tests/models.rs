//! The real networks of ../shared/models on real images, and test-built graphs for the
//! slots that have no weights here (SuperPoint, global descriptor).

mod support;

use shared::depth::DepthPredictor;
use shared::features::{build_extractors, ExtractionConfig, FeatureSet};
use shared::image::ImageSizes;
use shared::model_runtime::{ModelCatalog, OnnxModel, Precision};
use shared::retrieval::GlobalDescriptorModel;
use shared::semantics::Segmenter;
use support::*;

fn catalog() -> ModelCatalog {
    ModelCatalog::load(&models_dir()).expect("the shared manifest loads")
}

fn small(max: u32) -> ExtractionConfig {
    ExtractionConfig { max_image_size: max, max_keypoints: 2000, ..Default::default() }
}

fn assert_unit_norm(set: &FeatureSet) {
    for i in 0..set.len() {
        let d = set.descriptor(i);
        assert!(d.iter().all(|v| v.is_finite()), "{}: non-finite descriptor", set.extractor);
        let n = d.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((n - 1.0).abs() < 1e-3, "{}: descriptor {i} has norm {n}", set.extractor);
    }
}

#[test]
fn r2d2_and_disk_give_sane_keypoints_and_unit_descriptors() {
    let cat = catalog();
    let img = shared::image::load_rgb(&sacre_coeur_images()[0]).unwrap();
    let extractors = build_extractors(&["r2d2".into(), "disk".into()], Some(&cat), &small(512)).unwrap();
    for e in &extractors {
        let set = e.extract(&img).unwrap();
        assert_eq!(set.dim, 128);
        assert!((300..=2000).contains(&set.len()), "{}: {} keypoints", e.name(), set.len());
        assert_unit_norm(&set);
        for k in &set.keypoints {
            assert!(k.x >= -0.5 && k.y >= -0.5 && k.x < img.width() as f32 && k.y < img.height() as f32, "{k:?}");
        }
        // keypoints are spread over the image, not piled in one corner
        let mean_x = set.keypoints.iter().map(|k| k.x).sum::<f32>() / set.len() as f32;
        assert!(mean_x > 0.2 * img.width() as f32 && mean_x < 0.8 * img.width() as f32);
    }
}

#[test]
fn enhanced_r2d2_scales_descriptors_by_reliability() {
    let cat = catalog();
    let img = shared::image::load_rgb(&sacre_coeur_images()[1]).unwrap();
    let config = small(384);
    let ex = build_extractors(&["r2d2".into(), "r2d2-enhanced".into()], Some(&cat), &config).unwrap();
    let plain = ex[0].extract(&img).unwrap();
    let enhanced = ex[1].extract(&img).unwrap();
    assert_eq!(plain.keypoints, enhanced.keypoints);
    // The default reading: reliability rescaled from [floor, 1] to [0, 1].
    assert!(config.descriptor_score_rescaled);
    assert_eq!(config.descriptor_score, shared::features::DescriptorScore::Reliability);
    let floor = config.reliability_threshold;
    let mut spread = (f32::MAX, f32::MIN);
    for i in 0..plain.len() {
        let s = ((plain.keypoints[i].reliability - floor) / (1.0 - floor)).clamp(0.0, 1.0);
        spread = (spread.0.min(s), spread.1.max(s));
        for (a, b) in plain.descriptor(i).iter().zip(enhanced.descriptor(i)) {
            assert!((a * s - b).abs() < 1e-5);
        }
    }
    assert!(spread.1 - spread.0 > 0.5, "the weights span most of [0, 1]: {spread:?}");
}

#[test]
fn espnet_finds_road_at_the_bottom_and_cars_at_the_sides() {
    let cat = catalog();
    let seg = Segmenter::from_catalog(&cat, None, 1024, Precision::Float32).unwrap().expect("espnet is in the manifest");
    let road = seg.labels.index_of("road").unwrap();
    let car = seg.labels.index_of("car").unwrap();
    assert!(seg.labels.is_dynamic(car) && !seg.labels.is_dynamic(road));
    let mut best_car_side = 0f32;
    for path in cityscapes_images() {
        let img = shared::image::load_rgb(&path).unwrap();
        let map = seg.segment(&ImageSizes::new(&img)).unwrap();
        // Cityscapes frames end in the ego car's bonnet (void) in the last ~12% of rows:
        // the road in front of it is the band from 60% to 80% of the height.
        let bottom_centre = map.fraction_in(road, 0.35, 0.65, 0.6, 0.8);
        assert!(bottom_centre > 0.6, "{}: road covers {bottom_centre} of the bottom centre", path.display());
        // Parked vehicles on the left or right third. ESPNet labels the yellow van of
        // frame 000294 "bus" (82% of its pixels), so vehicles are counted over the
        // vehicle classes; plain "car" must still be found at the sides of some frame.
        let vehicles: Vec<u8> = ["car", "truck", "bus"].iter().map(|n| seg.labels.index_of(n).unwrap()).collect();
        let side = |label: u8| map.fraction_in(label, 0.0, 0.35, 0.3, 0.7).max(map.fraction_in(label, 0.65, 1.0, 0.3, 0.7));
        let vehicle_side: f32 = vehicles.iter().map(|&v| side(v)).sum();
        assert!(vehicle_side > 0.05, "{}: vehicles cover {vehicle_side} of the sides", path.display());
        best_car_side = best_car_side.max(side(car));
        // labels sampled in original coordinates agree with the map
        assert_eq!(map.label_at(img.width() as f32 / 2.0, img.height() as f32 * 0.7), road);
    }
    assert!(best_car_side > 0.1, "label 'car' covers at most {best_car_side} of a side");
}

#[test]
fn pydnet_depth_grows_towards_the_top_of_street_images() {
    let cat = catalog();
    let depth = DepthPredictor::from_catalog(&cat, None, 640, Precision::Float32).unwrap().expect("pydnet is in the manifest");
    for path in cityscapes_images() {
        let img = shared::image::load_rgb(&path).unwrap();
        let d = depth.predict(&ImageSizes::new(&img)).unwrap();
        let (top, bottom) = (d.band_mean(0.0, 0.25), d.band_mean(0.75, 1.0));
        assert!(top > bottom, "{}: top band {top} not above bottom band {bottom}", path.display());
        let full = d.at_image_resolution(img.width(), img.height());
        assert_eq!(full.len(), (img.width() * img.height()) as usize);
    }
}

#[test]
fn superpoint_export_loads_through_the_manifest() {
    // No SuperPoint weights can be obtained here: this is a randomly initialised graph
    // with the common export's layout (65 cell logits + coarse 256-d descriptors).
    let dir = model_dir_with("sp", "superpoint.onnx", &onnx::superpoint_like(1), "name = \"superpoint\"\ntask = \"local_features\"\nsize_multiple = 8");
    let cat = ModelCatalog::load(dir.path()).unwrap();
    let ex = build_extractors(&["superpoint".into()], Some(&cat), &small(320)).unwrap();
    assert_eq!(ex[0].descriptor_dim(), 256);
    let img = shared::image::load_rgb(&sacre_coeur_images()[2]).unwrap();
    let set = ex[0].extract(&img).unwrap();
    assert!(set.len() > 50, "{} keypoints", set.len());
    assert_unit_norm(&set);
    let again = ex[0].extract(&img).unwrap();
    assert_eq!(set, again, "extraction is deterministic");
}

#[test]
fn global_descriptor_slot_runs_a_test_built_graph() {
    let dir = model_dir_with("gd", "global.onnx", &onnx::global_descriptor_like(2, 64), "name = \"toy-global\"\ntask = \"global_descriptor\"");
    let cat = ModelCatalog::load(dir.path()).unwrap();
    let g = GlobalDescriptorModel::from_catalog(&cat, None, 256, Precision::Float32).unwrap().unwrap();
    assert_eq!(g.dim(), 64);
    let imgs = sacre_coeur_images();
    let a = g.describe(&ImageSizes::new(&shared::image::load_rgb(&imgs[0]).unwrap())).unwrap();
    let b = g.describe(&ImageSizes::new(&shared::image::load_rgb(&imgs[3]).unwrap())).unwrap();
    let norm = a.iter().map(|v| v * v).sum::<f32>().sqrt();
    assert!((norm - 1.0).abs() < 1e-4);
    assert_ne!(a, b);
}

#[test]
fn model_with_wrong_hash_is_refused_by_name() {
    let bytes = onnx::global_descriptor_like(3, 8);
    let dir = temp_dir("hash");
    std::fs::write(dir.path().join("g.onnx"), &bytes).unwrap();
    std::fs::write(
        dir.path().join("models.toml"),
        format!("[[model]]\nname = \"g\"\nfile = \"g.onnx\"\nsha256 = \"{}\"\ntask = \"global_descriptor\"\n", "0".repeat(64)),
    )
    .unwrap();
    let cat = ModelCatalog::load(dir.path()).unwrap();
    let err = OnnxModel::load(&cat, cat.get("g").unwrap()).unwrap_err().to_string();
    assert!(err.contains("sha256") && err.contains("g.onnx"), "{err}");
}

#[test]
fn model_whose_outputs_do_not_fit_its_task_is_refused() {
    // A global-descriptor graph declared as segmentation, then as local features.
    let bytes = onnx::global_descriptor_like(4, 20);
    let labels: Vec<String> = (0..20).map(|i| format!("\"c{i}\"")).collect();
    let dir = model_dir_with("contract", "m.onnx", &bytes, &format!("name = \"seg\"\ntask = \"semantic_segmentation\"\nlabels = [{}]", labels.join(",")));
    let cat = ModelCatalog::load(dir.path()).unwrap();
    let err = Segmenter::from_catalog(&cat, None, 256, Precision::Float32).err().expect("refused").to_string();
    assert!(err.contains("'seg'") && err.contains("[1, classes, H, W]"), "{err}");

    let dir = model_dir_with("contract2", "m.onnx", &bytes, "name = \"feat\"\ntask = \"local_features\"");
    let cat = ModelCatalog::load(dir.path()).unwrap();
    let err = build_extractors(&["feat".into()], Some(&cat), &small(256)).err().expect("refused").to_string();
    assert!(err.contains("fit no local-feature decoder"), "{err}");
}

#[test]
fn unknown_extractor_lists_the_available_ones() {
    let cat = catalog();
    let err = build_extractors(&["sift9000".into()], Some(&cat), &small(256)).err().unwrap().to_string();
    assert!(err.contains("sift9000") && err.contains("r2d2-enhanced") && err.contains("classic"), "{err}");
}

#[test]
fn missing_manifest_names_the_directory() {
    let dir = temp_dir("nomanifest");
    let err = ModelCatalog::load(dir.path()).unwrap_err().to_string();
    assert!(err.contains("models.toml"), "{err}");
}

/// Mutual matches between an image and its warp by `h`, restricted to keypoints that are
/// visible in both, and the fraction within 3 px of where `h` puts them.
fn warp_accuracy(extractor: &dyn shared::features::LocalFeatureExtractor, img: &image::RgbImage, h: &nalgebra::Matrix3<f64>) -> (usize, f64) {
    use shared::evaluation::{accuracy_at, covisible, match_errors};
    let warped = shared::image::warp_homography(img, h, img.width(), img.height());
    let a = extractor.extract(img).unwrap();
    let b = extractor.extract(&warped).unwrap();
    let inv = h.try_inverse().unwrap();
    let a = a.subset(&covisible(&a.keypoints, h, img.width(), img.height()));
    let b = b.subset(&covisible(&b.keypoints, &inv, img.width(), img.height()));
    let m = shared::matching::match_feature_sets(&a, &b, &Default::default());
    let errors = match_errors(&a.keypoints, &b.keypoints, &m, h);
    (m.len(), accuracy_at(&errors, &[3.0])[0])
}

#[test]
fn r2d2_matches_a_rotated_and_scaled_real_image_within_3px() {
    let cat = catalog();
    let full = shared::image::load_rgb(&sacre_coeur_images()[0]).unwrap();
    // Work at the network's resolution, so that 3 px are 3 network pixels.
    let img = shared::image::resize_to_longest_side(&full, 640).image;
    let h = shared::geometry::similarity_about(img.width() as f64 / 2.0, img.height() as f64 / 2.0, 20.0, 0.8);
    let ex = build_extractors(&["r2d2".into()], Some(&cat), &small(640)).unwrap();
    let (n, within) = warp_accuracy(ex[0].as_ref(), &img, &h);
    assert!(n >= 200, "only {n} mutual matches");
    assert!(within >= 0.8, "{:.1}% of {n} mutual matches within 3 px", 100.0 * within);
}

#[test]
fn classic_extractor_matches_the_same_warp() {
    let full = shared::image::load_rgb(&sacre_coeur_images()[0]).unwrap();
    let img = shared::image::resize_to_longest_side(&full, 640).image;
    let h = shared::geometry::similarity_about(img.width() as f64 / 2.0, img.height() as f64 / 2.0, 20.0, 0.8);
    let ex = build_extractors(&["classic".into()], None, &small(640)).unwrap();
    let (n, within) = warp_accuracy(ex[0].as_ref(), &img, &h);
    assert!(n >= 200 && within >= 0.6, "{:.1}% of {n} mutual matches within 3 px", 100.0 * within);
}

/// XFeat's keypoints on `image` compared with the reference code's on the same photo:
/// the share of reference keypoints found at the same pixel, and for those the
/// descriptor cosines (sorted) and the scores' relative errors (sorted).
fn xfeat_against_reference(image: &image::RgbImage) -> (f64, Vec<f32>, Vec<f32>) {
    use ndarray::Array2;
    let dir = xfeat_models_dir();
    let cat = ModelCatalog::load(&dir).expect("the XFeat catalog loads");
    let reference_keypoints: Array2<f32> = ndarray_npy::read_npy(dir.join("reference/fountain_0005_xfeat_keypoints.npy")).unwrap();
    let reference_descriptors: Array2<f32> = ndarray_npy::read_npy(dir.join("reference/fountain_0005_xfeat_descriptors.npy")).unwrap();
    let config = ExtractionConfig { max_image_size: 1536, max_keypoints: 4096, ..Default::default() };
    let ex = build_extractors(&["xfeat".into()], Some(&cat), &config).unwrap();
    assert_eq!(ex[0].descriptor_dim(), 64);
    assert_eq!(ex[0].min_match_similarity(), Some(0.82), "XFeat's own matching threshold");
    let set = ex[0].extract(image).unwrap();
    assert_unit_norm(&set);
    let ours: std::collections::HashMap<(i64, i64), usize> = set.keypoints.iter().enumerate().map(|(i, k)| ((k.x.round() as i64, k.y.round() as i64), i)).collect();
    let (mut found, mut cosines, mut score_errors) = (0usize, Vec::new(), Vec::new());
    for (r, row) in reference_keypoints.rows().into_iter().enumerate() {
        let Some(&i) = ours.get(&(row[0].round() as i64, row[1].round() as i64)) else { continue };
        found += 1;
        cosines.push(set.descriptor(i).iter().zip(reference_descriptors.row(r)).map(|(a, b)| a * b).sum::<f32>());
        score_errors.push((set.keypoints[i].score - row[2]).abs() / row[2]);
    }
    cosines.sort_by(f32::total_cmp);
    score_errors.sort_by(f32::total_cmp);
    let share = found as f64 / reference_keypoints.nrows() as f64;
    println!(
        "{found} of {} reference keypoints at the same pixel ({:.2} %); descriptor cosine min {:.5}, 1st percentile {:.5}, median {:.6}; score relative error median {:.1e}, max {:.1e}",
        reference_keypoints.nrows(),
        100.0 * share,
        cosines[0],
        cosines[cosines.len() / 100],
        cosines[cosines.len() / 2],
        score_errors[score_errors.len() / 2],
        score_errors[score_errors.len() - 1]
    );
    (share, cosines, score_errors)
}

/// The XFeat extractor against the reference code's output on a fountain-P11 photo
/// (`../shared/models-xfeat/reference`: `detectAndCompute`, top 4,096, at the photo's
/// 1536x1024, decoded by Pillow). The reference's scores tie to float precision between
/// neighbours, so keypoints are compared as sets.
#[test]
fn xfeat_finds_the_reference_keypoints_and_descriptors() {
    let photo = shared_dir().join("data/strecha/fountain-P11/images/0005.jpg");
    // The reference's input, pixel for pixel: the photo as Pillow decodes it (this
    // toolkit's JPEG decoder differs from libjpeg's in the last bit of 13 % of the values).
    let dir = temp_dir("xfeat-reference");
    let png = dir.path().join("0005.png");
    let python = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python");
    let decoded = std::process::Command::new(&python)
        .args(["-c", "import sys; from PIL import Image; Image.open(sys.argv[1]).convert('RGB').save(sys.argv[2])"])
        .args([&photo, &png])
        .status()
        .expect("the project's .venv (scripts/setup.sh) runs Pillow");
    assert!(decoded.success());
    print!("xfeat on the reference's input: ");
    let (share, cosines, score_errors) = xfeat_against_reference(&shared::image::load_rgb(&png).unwrap());
    // Thresholds checked by breaking the decoder in turn (found / 1st-percentile cosine):
    // scores without the reliability 59.6 % / 1.0; bilinear instead of bicubic
    // descriptors 100 % / 0.9913; the cell centre (x + 1/2) / 8 - 1/2 instead of
    // grid_sample's position 99.07 % / 0.9989; a stride of 4 or 16 23 % / 0.06 and 47 % / 0.04.
    assert!(share >= 0.995, "only {:.2} % of the reference keypoints found", 100.0 * share);
    assert!(cosines[cosines.len() / 100] >= 0.9999, "descriptors differ: 1st percentile cosine {}", cosines[cosines.len() / 100]);
    assert!(score_errors[score_errors.len() / 2] < 1e-3, "scores differ: median relative error {}", score_errors[score_errors.len() / 2]);
    // Through this toolkit's own JPEG decoder the input differs a little, and so do the
    // scores near the 4,096th; the descriptors still agree.
    print!("xfeat on the photo as the tools decode it: ");
    let (share, cosines, _) = xfeat_against_reference(&shared::image::load_rgb(&photo).unwrap());
    assert!(share >= 0.9 && cosines[cosines.len() / 100] >= 0.999, "{share} {}", cosines[cosines.len() / 100]);
}

/// ALIKED's keypoints on `image` against the reference code's on `reference/input.png`
/// (`../shared/models-aliked/reference`, top 4,096, no threshold, ranked by the score of
/// their peaks): of the reference's first N keypoints, N being how many this toolkit keeps
/// above the detection threshold, the share it finds within 0.01 px; of its own
/// keypoints, the share the reference has; the descriptor cosines of the pairs (sorted).
fn aliked_against_reference(catalog: &std::path::Path, model: &str, image: &image::RgbImage, max_image_size: u32) -> (f64, f64, Vec<f32>) {
    use ndarray::Array2;
    let cat = ModelCatalog::load(catalog).expect("the catalog loads (scripts/setup.sh writes target/models)");
    let reference = aliked_models_dir().join("reference");
    let reference_keypoints: Array2<f32> = ndarray_npy::read_npy(reference.join(format!("{model}_keypoints.npy"))).unwrap();
    let reference_descriptors: Array2<f32> = ndarray_npy::read_npy(reference.join(format!("{model}_descriptors.npy"))).unwrap();
    let config = ExtractionConfig { max_image_size, max_keypoints: 4096, ..Default::default() };
    let ex = build_extractors(&[model.into()], Some(&cat), &config).unwrap();
    assert_eq!(ex[0].descriptor_dim(), reference_descriptors.ncols());
    let graph = &ex[0].network().expect("a network").spec.name;
    let set = ex[0].extract(image).unwrap();
    assert_unit_norm(&set);
    assert!(set.len() >= 1000, "{model}: only {} keypoints above the detection threshold", set.len());
    let nearest = |x: f32, y: f32, among: &mut dyn Iterator<Item = (usize, f32, f32)>| {
        among.map(|(i, kx, ky)| (i, (kx - x).hypot(ky - y))).min_by(|a, b| a.1.total_cmp(&b.1))
    };
    let asked = set.len().min(reference_keypoints.nrows());
    let (mut found, mut cosines) = (0usize, Vec::new());
    for (r, row) in reference_keypoints.rows().into_iter().enumerate().take(asked) {
        let Some((i, d)) = nearest(row[0], row[1], &mut set.keypoints.iter().enumerate().map(|(i, k)| (i, k.x, k.y))) else { continue };
        if d <= 0.01 {
            found += 1;
            cosines.push(set.descriptor(i).iter().zip(reference_descriptors.row(r)).map(|(a, b)| a * b).sum::<f32>());
        }
    }
    let ours_in_reference = set
        .keypoints
        .iter()
        .filter(|k| nearest(k.x, k.y, &mut reference_keypoints.rows().into_iter().enumerate().map(|(i, r)| (i, r[0], r[1]))).is_some_and(|(_, d)| d <= 0.01))
        .count();
    cosines.sort_by(f32::total_cmp);
    let (share, own_share) = (found as f64 / asked.max(1) as f64, ours_in_reference as f64 / set.len().max(1) as f64);
    println!(
        "{graph}: {found} of the reference's first {asked} keypoints found within 0.01 px ({:.2} %); {ours_in_reference} of its own {} in the reference ({:.2} %); descriptor cosine min {:.5}, 1st percentile {:.5}, median {:.6}",
        100.0 * share,
        set.len(),
        100.0 * own_share,
        cosines.first().copied().unwrap_or(f32::NAN),
        cosines.get(cosines.len() / 100).copied().unwrap_or(f32::NAN),
        cosines.get(cosines.len() / 2).copied().unwrap_or(f32::NAN),
    );
    (share, own_share, cosines)
}

/// Both ALIKED graphs against the reference code's output (`../shared/models-aliked/
/// reference`: a fountain-P11 photo at 1024x672, a multiple of 32, so no padding), as
/// exported and as rewritten into the project's models directory (which the toolkit
/// runs in their stead).
#[test]
fn aliked_finds_the_reference_keypoints_and_descriptors() {
    let png = aliked_models_dir().join("reference/input.png");
    let image = shared::image::load_rgb(&png).unwrap();
    for (catalog, model) in [aliked_models_dir(), project_models_dir()].iter().flat_map(|c| ["aliked-n16", "aliked-t16"].map(|m| (c, m))) {
        let (share, own_share, cosines) = aliked_against_reference(catalog, model, &image, 1024);
        // Thresholds checked by breaking the input in turn (n16 / t16, reference found):
        // BGR instead of RGB 3.5 / 10.5 %; resized to 992 px and the keypoints scaled
        // back 0.1 / 0.3 %; shifted one pixel right, as padding on the left would, 0 %.
        // Right, both find 100 % at cosine 1.00000.
        assert!(share >= 0.99 && own_share >= 0.99, "{model}: {:.2} % of the reference found, {:.2} % of its own in it", 100.0 * share, 100.0 * own_share);
        assert!(cosines[cosines.len() / 100] >= 0.9999, "{model}: 1st percentile cosine {}", cosines[cosines.len() / 100]);
    }
    let project = ModelCatalog::load(&project_models_dir()).unwrap();
    let ex = build_extractors(&["aliked-n16".into()], Some(&project), &ExtractionConfig::default()).unwrap();
    assert_eq!(ex[0].network().unwrap().spec.name, "aliked-n16-sparse", "the project's catalog runs the rewrite");
    assert_eq!(ex[0].name(), "aliked-n16", "under its model's name");
}
