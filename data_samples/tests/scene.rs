//! Correctness checks of the synthetic street-scene generator.

use data_samples::geom::V3;
use data_samples::scene::CarSet;
use data_samples::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A fresh temporary folder (removed when dropped) and a scene folder inside it that
/// does not exist yet.
fn tmpdir(tag: &str) -> (tempfile::TempDir, PathBuf) {
    let d = tempfile::Builder::new().prefix(&format!("data_samples_test_{tag}_")).tempdir().unwrap();
    let scene = d.path().join("scene");
    (d, scene)
}

fn small() -> Options {
    Options { width: 200, height: 150, mapping: 4, queries: 3, ..Options::default() }
}

fn all_files(root: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(p.strip_prefix(root).unwrap().to_string_lossy().into_owned(), std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

#[test]
fn same_seed_gives_identical_bytes() {
    let ((_ta, a), (_tb, b), (_tc, c)) = (tmpdir("det_a"), tmpdir("det_b"), tmpdir("det_c"));
    let o = small();
    generate(&a, &o).unwrap();
    generate(&b, &o).unwrap();
    generate(&c, &Options { seed: 8, ..o.clone() }).unwrap();
    let fa = all_files(&a);
    let fb = all_files(&b);
    let fc = all_files(&c);
    // Complete layout.
    for name in [
        "mapping/map_000.png",
        "mapping/map_003.png",
        "queries/query_002.png",
        "labels/map_000.png",
        "labels/query_002.png",
        "depth/map_000.bin",
        "depth/query_002.bin",
        "depth/map_000.png",
        "mapping_poses.txt",
        "queries_poses.txt",
        "intrinsics.txt",
        "queries_intrinsics.txt",
        "scene.json",
    ] {
        assert!(fa.contains_key(name), "missing {name}");
    }
    assert_eq!(fa.keys().filter(|k| k.starts_with("mapping/")).count(), 4);
    assert_eq!(fa.keys().filter(|k| k.starts_with("queries/")).count(), 3);
    assert_eq!(fa.keys().collect::<Vec<_>>(), fb.keys().collect::<Vec<_>>());
    for (k, v) in &fa {
        assert!(v == &fb[k], "{k} differs between two runs with the same seed");
    }
    assert_ne!(fa["mapping/map_000.png"], fc["mapping/map_000.png"], "another seed should give another scene");
    // Image formats.
    let img = image::load_from_memory(&fa["mapping/map_000.png"]).unwrap();
    assert_eq!(img.color(), image::ColorType::Rgb8);
    assert_eq!((img.width(), img.height()), (200, 150));
    let lab = image::load_from_memory(&fa["labels/map_000.png"]).unwrap();
    assert_eq!(lab.color(), image::ColorType::L8);
    assert_eq!(fa["depth/map_000.bin"].len(), 200 * 150 * 4);
    let js: serde_json::Value = serde_json::from_slice(&fa["scene.json"]).unwrap();
    assert_eq!(js["seed"], 7);
    assert_eq!(js["mapping_count"], 4);
    assert!(js["mapping_cars"].as_array().unwrap().len() >= 4);
}

#[test]
fn pose_and_intrinsics_files_match_the_cameras() {
    let (_temporary, dir) = tmpdir("poses");
    let o = small();
    generate(&dir, &o).unwrap();
    let scene = build_scene(o.seed);
    let (map, qry) = cameras(&scene, &o);
    for (file, intr, cams) in [("mapping_poses.txt", "intrinsics.txt", &map), ("queries_poses.txt", "queries_intrinsics.txt", &qry)] {
        let poses = read_poses(&dir.join(file)).unwrap();
        assert_eq!(poses.len(), cams.len());
        let intr_text = std::fs::read_to_string(dir.join(intr)).unwrap();
        let intr_lines: Vec<&str> = intr_text.lines().collect();
        assert_eq!(intr_lines.len(), cams.len());
        for (((name, q, t), (pl, cam)), il) in poses.iter().zip(cams.iter()).zip(intr_lines) {
            assert_eq!(name, &pl.name);
            let f: Vec<&str> = il.split_whitespace().collect();
            assert_eq!(f[0], name);
            assert_eq!(f[1], "PINHOLE");
            let nums: Vec<f64> = f[2..].iter().map(|s| s.parse().unwrap()).collect();
            assert_eq!(nums, vec![200.0, 150.0, 180.0, 180.0, 100.0, 75.0]);
            assert!((q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3] - 1.0).abs() < 1e-9);
            assert!(q[0] >= 0.0);
            let c2 = Camera::from_pose(200, 150, nums[2], nums[3], nums[4], nums[5], *q, *t);
            // Same centre and same projection of a test point as the generator's camera.
            assert!((c2.centre() - cam.centre()).norm() < 1e-6);
            let x = cam.backproject(37.5, 101.5, 9.0);
            let (u, v, z) = c2.project(&x).unwrap();
            assert!((u - 37.5).abs() < 1e-5 && (v - 101.5).abs() < 1e-5 && (z - 9.0).abs() < 1e-6);
            // Convention: camera y points down in the world (Z up), z forward is level-ish.
            let down = c2.rotation.inverse() * V3::y();
            assert!(down.z < -0.9, "camera y axis should point down, got {down:?}");
            assert!(c2.centre().z > 1.3 && c2.centre().z < 1.9);
        }
    }
    // Queries never coincide with a mapping view.
    for (qp, qc) in &qry {
        for (mp, mc) in &map {
            let dp = (qc.centre() - mc.centre()).norm();
            let ang = qc.forward().dot(&mc.forward()).clamp(-1.0, 1.0).acos().to_degrees();
            assert!(dp > 0.3 || ang > 5.0, "{} too close to {}", qp.name, mp.name);
        }
    }
    // Depth and labels agree on the sky.
    let depth = read_depth(&dir.join("depth/map_001.bin")).unwrap();
    let lab = image::open(dir.join("labels/map_001.png")).unwrap().to_luma8();
    for (z, l) in depth.iter().zip(lab.as_raw()) {
        assert_eq!(*l == labels::SKY, z.is_infinite());
        if z.is_finite() {
            assert!(*z > 0.1 && *z < 200.0, "depth {z}");
        }
    }
}

/// Inverse depth interpolated bilinearly between pixel centres (exact on planes),
/// None at depth discontinuities or off the image.
fn interp_depth(r: &Rendered, u: f64, v: f64) -> Option<f64> {
    let x = u - 0.5;
    let y = v - 0.5;
    let (x0, y0) = (x.floor(), y.floor());
    if x0 < 0.0 || y0 < 0.0 || x0 + 1.0 >= r.width as f64 || y0 + 1.0 >= r.height as f64 {
        return None;
    }
    let (tx, ty) = (x - x0, y - y0);
    let at = |i: usize, j: usize| r.depth[j * r.width as usize + i] as f64;
    let (i, j) = (x0 as usize, y0 as usize);
    let d = [at(i, j), at(i + 1, j), at(i, j + 1), at(i + 1, j + 1)];
    if d.iter().any(|z| !z.is_finite()) {
        return Some(f64::INFINITY);
    }
    let lo = d.iter().cloned().fold(f64::INFINITY, f64::min);
    let hi = d.iter().cloned().fold(0.0, f64::max);
    if hi > lo * 1.05 {
        return None;
    }
    let inv = (1.0 - ty) * ((1.0 - tx) / d[0] + tx / d[1]) + ty * ((1.0 - tx) / d[2] + tx / d[3]);
    Some(1.0 / inv)
}

#[test]
fn depth_is_geometrically_consistent_across_mapping_views() {
    let scene = build_scene(7);
    let o = Options { width: 320, height: 240, ..Options::default() };
    let (map, _) = cameras(&scene, &o);
    let light = Lighting::mapping();
    let renders: Vec<Rendered> = map.iter().map(|(_, c)| render_ss(&scene, c, &light, CarSet::Mapping, 1)).collect();
    let (mut agree, mut occluded, mut farther, mut label_ok) = (0usize, 0usize, 0usize, 0usize);
    let mut rel_err = Vec::new();
    for a in 0..map.len() {
        for b in [a + 1, a + 2] {
            if b >= map.len() {
                continue;
            }
            let (ca, cb) = (&map[a].1, &map[b].1);
            let (ra, rb) = (&renders[a], &renders[b]);
            for j in (3..240).step_by(7) {
                for i in (3..320).step_by(7) {
                    let z = ra.depth[j * 320 + i];
                    if !z.is_finite() {
                        continue;
                    }
                    let x = ca.backproject(i as f64 + 0.5, j as f64 + 0.5, z as f64);
                    let Some((u, v, zb)) = cb.project(&x) else { continue };
                    let Some(d) = interp_depth(rb, u, v) else { continue };
                    if (d - zb).abs() <= 0.01 * zb {
                        agree += 1;
                        rel_err.push((d - zb).abs() / zb);
                        let lb = rb.labels[(v as usize).min(239) * 320 + (u as usize).min(319)];
                        if lb == ra.labels[j * 320 + i] {
                            label_ok += 1;
                        }
                    } else if d < zb {
                        occluded += 1;
                    } else {
                        farther += 1;
                    }
                }
            }
        }
    }
    rel_err.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let median = rel_err[rel_err.len() / 2];
    eprintln!("agree {agree}, occluded {occluded}, farther {farther}, label agreement {label_ok}, median rel. error {median:.2e}");
    assert!(agree > 1000, "too few co-visible samples: {agree}");
    // A visible point seen "through" (rendered depth beyond it) would be a geometry bug.
    assert!(farther as f64 <= 0.01 * agree as f64, "farther {farther} vs agree {agree}");
    assert!(agree as f64 >= 0.7 * (agree + occluded + farther) as f64, "agree {agree} occluded {occluded}");
    assert!(median < 1e-4, "median relative depth error {median}");
    assert!(label_ok as f64 >= 0.97 * agree as f64, "labels disagree: {label_ok}/{agree}");
}

fn car_points(r: &Rendered, cam: &Camera) -> Vec<V3> {
    let mut pts = Vec::new();
    for j in (0..r.height as usize).step_by(2) {
        for i in (0..r.width as usize).step_by(2) {
            let k = j * r.width as usize + i;
            if r.labels[k] == labels::CAR {
                pts.push(cam.backproject(i as f64 + 0.5, j as f64 + 0.5, r.depth[k] as f64));
            }
        }
    }
    pts
}

fn inside_any(p: &V3, cars: &[Car]) -> bool {
    cars.iter().any(|c| c.aabb().contains(p, 0.05))
}

#[test]
fn labels_present_and_cars_move_between_mapping_and_queries() {
    let scene = build_scene(7);
    let o = Options { width: 320, height: 240, ..Options::default() };
    let (map, qry) = cameras(&scene, &o);
    let ml = Lighting::mapping();
    let ql = Lighting::query();
    let mut counts = [0usize; 256];
    let mut map_car_pts = Vec::new();
    let mut map_masks = Vec::new();
    for (_, cam) in &map {
        let r = render_ss(&scene, cam, &ml, CarSet::Mapping, 1);
        for &l in &r.labels {
            counts[l as usize] += 1;
        }
        map_car_pts.extend(car_points(&r, cam));
        map_masks.push(r.labels.iter().map(|&l| l == labels::CAR).collect::<Vec<bool>>());
    }
    let total: usize = counts.iter().sum();
    for (name, id) in [("road", 0), ("sidewalk", 1), ("building", 2), ("vegetation", 8), ("sky", 10), ("car", 13)] {
        let frac = counts[id] as f64 / total as f64;
        eprintln!("{name}: {:.1}%", 100.0 * frac);
        assert!(frac > 0.005, "{name} (train id {id}) barely present: {frac}");
    }
    assert_eq!(counts[255], 0);
    // Car pixels of the mapping images lie on mapping cars.
    let on = map_car_pts.iter().filter(|p| inside_any(p, &scene.mapping_cars)).count();
    assert!(on as f64 > 0.99 * map_car_pts.len() as f64);

    // The layouts differ: a car removed, one added, every kept car moved.
    let ids_m: Vec<usize> = scene.mapping_cars.iter().map(|c| c.id).collect();
    let ids_q: Vec<usize> = scene.query_cars.iter().map(|c| c.id).collect();
    assert!(ids_m.iter().any(|i| !ids_q.contains(i)), "no car removed");
    assert!(ids_q.iter().any(|i| !ids_m.contains(i)), "no car added");
    for q in &scene.query_cars {
        if let Some(m) = scene.mapping_cars.iter().find(|m| m.id == q.id) {
            assert!((q.x - m.x).abs() >= 3.0 || q.y != m.y, "car {} did not move", q.id);
        }
    }

    let (mut inter, mut union, mut q_car) = (0usize, 0usize, 0usize);
    let mut q_pts = Vec::new();
    let mut nearest_ious = Vec::new();
    for (_, cam) in &qry {
        let rq = render_ss(&scene, cam, &ql, CarSet::Query, 1);
        let rm = render_ss(&scene, cam, &ql, CarSet::Mapping, 1);
        for (a, b) in rq.labels.iter().zip(&rm.labels) {
            let (a, b) = (*a == labels::CAR, *b == labels::CAR);
            inter += (a && b) as usize;
            union += (a || b) as usize;
            q_car += a as usize;
        }
        q_pts.extend(car_points(&rq, cam));
        // Against the nearest mapping image as rendered.
        let k = (0..map.len())
            .min_by(|&a, &b| {
                let da = (map[a].1.centre() - cam.centre()).norm() + 3.0 * (1.0 - map[a].1.forward().dot(&cam.forward()));
                let db = (map[b].1.centre() - cam.centre()).norm() + 3.0 * (1.0 - map[b].1.forward().dot(&cam.forward()));
                da.partial_cmp(&db).unwrap()
            })
            .unwrap();
        let (mut i2, mut u2) = (0usize, 0usize);
        for (a, b) in rq.labels.iter().zip(&map_masks[k]) {
            let a = *a == labels::CAR;
            i2 += (a && *b) as usize;
            u2 += (a || *b) as usize;
        }
        if u2 > 0 {
            nearest_ious.push(i2 as f64 / u2 as f64);
        }
    }
    let iou = inter as f64 / union.max(1) as f64;
    let mean_nearest = nearest_ious.iter().sum::<f64>() / nearest_ious.len().max(1) as f64;
    eprintln!("query car pixels {q_car}, IoU with mapping cars at the query poses {iou:.3}, mean IoU with nearest mapping image {mean_nearest:.3}");
    assert!(q_car > 2000, "queries show too few car pixels: {q_car}");
    assert!(iou < 0.5, "car masks barely change: IoU {iou}");
    assert!(mean_nearest < 0.5, "car masks of queries and nearest mapping images coincide: {mean_nearest}");
    // Query car pixels are on query cars, mostly not where mapping cars stood.
    let on_q = q_pts.iter().filter(|p| inside_any(p, &scene.query_cars)).count();
    let on_m = q_pts.iter().filter(|p| inside_any(p, &scene.mapping_cars)).count();
    assert!(on_q as f64 > 0.99 * q_pts.len() as f64);
    assert!((on_m as f64) < 0.3 * q_pts.len() as f64, "{on_m} of {} query car points on mapping cars", q_pts.len());
}

fn mean_luma(r: &Rendered) -> f64 {
    r.rgb.chunks_exact(3).map(|p| 0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64).sum::<f64>() / (r.rgb.len() / 3) as f64
}

#[test]
fn query_lighting_differs_from_mapping() {
    let scene = build_scene(7);
    let o = Options { width: 160, height: 120, ..Options::default() };
    let (map, qry) = cameras(&scene, &o);
    let ml = Lighting::mapping();
    let ql = Lighting::query();
    let m: f64 = map.iter().map(|(_, c)| mean_luma(&render_ss(&scene, c, &ml, CarSet::Mapping, 1))).sum::<f64>() / map.len() as f64;
    let q: f64 = qry.iter().map(|(_, c)| mean_luma(&render_ss(&scene, c, &ql, CarSet::Query, 1))).sum::<f64>() / qry.len() as f64;
    eprintln!("mean brightness: mapping {m:.1}, queries {q:.1}");
    assert!((m - q).abs() > 0.1 * m, "mapping {m} vs queries {q}");
    // Same pose and cars, only the lighting changed.
    let cam = &qry[0].1;
    let a = render_ss(&scene, cam, &ml, CarSet::Query, 1);
    let b = render_ss(&scene, cam, &ql, CarSet::Query, 1);
    assert_eq!(a.labels, b.labels);
    assert_eq!(a.depth, b.depth);
    assert!((mean_luma(&a) - mean_luma(&b)).abs() > 0.1 * mean_luma(&a));
    // Channel balance shifts too (warm tint).
    let ratio = |r: &Rendered| {
        let (mut rs, mut bs) = (0.0, 0.0);
        for p in r.rgb.chunks_exact(3) {
            rs += p[0] as f64;
            bs += p[2] as f64;
        }
        rs / bs
    };
    assert!(ratio(&b) > ratio(&a) * 1.05);
}

#[test]
fn images_have_texture_everywhere_but_the_sky() {
    // Local contrast: most 8x8 blocks off the sky have intensity variance.
    let scene = build_scene(7);
    let o = Options { width: 320, height: 240, mapping: 4, ..Options::default() };
    let (map, _) = cameras(&scene, &o);
    let r = render(&scene, &map[1].1, &Lighting::mapping(), CarSet::Mapping);
    let (w, h) = (320usize, 240usize);
    let (mut flat, mut blocks) = (0, 0);
    for by in (0..h - 8).step_by(8) {
        for bx in (0..w - 8).step_by(8) {
            let mut vals = Vec::new();
            let mut sky = false;
            for y in by..by + 8 {
                for x in bx..bx + 8 {
                    let k = y * w + x;
                    sky |= r.labels[k] == labels::SKY;
                    let p = &r.rgb[3 * k..3 * k + 3];
                    vals.push(0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64);
                }
            }
            if sky {
                continue;
            }
            blocks += 1;
            let mean = vals.iter().sum::<f64>() / 64.0;
            let var = vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 64.0;
            if var.sqrt() < 1.5 {
                flat += 1;
            }
        }
    }
    eprintln!("flat blocks {flat} of {blocks}");
    assert!((flat as f64) < 0.2 * blocks as f64, "{flat} of {blocks} blocks are flat");
}

#[test]
fn a_later_survey_repaints_facades_both_walks_see_well_and_walks_other_viewpoints() {
    // Seeds 8 and 9 repaint one facade on each side; seed 7 only one (its left row has
    // no facade that both walks see well).
    for (seed, expected) in [(7, 1), (8, 2), (9, 2)] {
        let mut changed = build_scene(seed);
        let (survey1, _) = cameras(&changed, &Options { seed, ..Options::default() });
        let (survey2, _) = cameras(&changed, &Options { seed, survey: 2, ..Options::default() });
        let changes = change_scene(&mut changed, &survey1, &survey2);
        assert_eq!(changes.len(), expected, "seed {seed}: {changes:?}");
        assert!(changes.iter().filter(|c| c.side > 0.0).count() <= 1 && changes.iter().filter(|c| c.side < 0.0).count() <= 1, "at most one facade per side");
    }
    let original = build_scene(7);
    let mut changed = build_scene(7);
    let o = Options { survey: 2, ..Options::default() };
    let (survey1, _) = cameras(&original, &Options::default());
    let (survey2, _) = cameras(&original, &o);
    let changes = change_scene(&mut changed, &survey1, &survey2);
    for (b, (x, y)) in original.buildings.iter().zip(&changed.buildings).enumerate() {
        assert_eq!((x.min, x.max, x.front), (y.min, y.max, y.front), "building {b} keeps its box");
        let repainted = changes.iter().any(|c| c.building == b);
        let same = x.wall == y.wall && x.kind == y.kind && x.seed == y.seed;
        assert_eq!(same, !repainted, "building {b}");
    }
    // Each repainted facade is seen well by two views of each walk: its centre inside
    // the image, within 35 m, at most 70 deg from the facade's normal.
    for c in &changes {
        let b = &changed.buildings[c.building];
        let y = if c.side > 0.0 { b.min[1] } else { b.max[1] };
        let centre = V3::new((b.min[0] + b.max[0]) / 2.0, y, 3.0);
        for (survey, views) in [(1, &survey1), (2, &survey2)] {
            let well = views
                .iter()
                .filter(|(p, cam)| {
                    let ray = V3::from(p.position) - centre;
                    let inside = cam.project(&centre).is_some_and(|(u, v, z)| z > 0.0 && u >= 0.0 && v >= 0.0 && u < cam.width as f64 && v < cam.height as f64);
                    inside && ray.norm() <= 35.0 && -c.side * ray.y >= 70f64.to_radians().cos() * ray.norm()
                })
                .count();
            assert!(well >= 2, "building {} is seen well by {well} views of survey {survey}", c.building);
        }
    }
    assert!(survey2.iter().all(|(p, _)| p.name.starts_with("survey2_")));
    assert!(survey1.iter().zip(&survey2).all(|((a, _), (b, _))| a.position != b.position), "other viewpoints");

    let (_t, dir) = tmpdir("survey2");
    generate(&dir, &Options { survey: 2, ..small() }).unwrap();
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("changes.json")).unwrap()).unwrap();
    let mut small_scene = build_scene(small().seed);
    let (small1, _) = cameras(&small_scene, &small());
    let (small2, _) = cameras(&small_scene, &Options { survey: 2, ..small() });
    let truth = change_scene(&mut small_scene, &small1, &small2);
    assert_eq!(json["changes"].as_array().unwrap().len(), truth.len(), "{json}");
    assert!(std::fs::read_dir(dir.join("mapping")).unwrap().all(|e| e.unwrap().file_name().to_string_lossy().starts_with("survey2_")));
    // A later run of survey 1 into the same folder leaves no ground truth of changes behind.
    generate(&dir, &small()).unwrap();
    assert!(!dir.join("changes.json").exists());
}

/// A street placed in a district (`origin`) renders the same pixels; only its pose files
/// move: every camera centre by the origin, every rotation as it was.
#[test]
fn origin_moves_the_poses_and_nothing_else() {
    let ((_ta, a), (_tb, b)) = (tmpdir("origin_a"), tmpdir("origin_b"));
    let o = Options { mapping: 2, queries: 1, ..small() };
    generate(&a, &o).unwrap();
    generate(&b, &Options { origin: [12.5, -70.0], ..o.clone() }).unwrap();
    let (fa, fb) = (all_files(&a), all_files(&b));
    for name in ["mapping/map_001.png", "queries/query_000.png", "labels/map_000.png", "depth/map_000.bin", "intrinsics.txt"] {
        assert!(fa[name] == fb[name], "{name} differs with an origin");
    }
    for file in ["mapping_poses.txt", "queries_poses.txt"] {
        let (pa, pb) = (read_poses(&a.join(file)).unwrap(), read_poses(&b.join(file)).unwrap());
        assert_eq!(pa.len(), pb.len());
        for ((na, qa, ta), (nb, qb, tb)) in pa.iter().zip(&pb) {
            assert_eq!(na, nb);
            let (ca, cb) = (Camera::from_pose(200, 150, 1.0, 1.0, 0.0, 0.0, *qa, *ta), Camera::from_pose(200, 150, 1.0, 1.0, 0.0, 0.0, *qb, *tb));
            for k in 0..4 {
                assert!((qa[k] - qb[k]).abs() < 1e-9, "{file} {na}: rotation changed");
            }
            let moved = cb.centre() - ca.centre();
            assert!((moved - V3::new(12.5, -70.0, 0.0)).norm() < 1e-6, "{file} {na}: centre moved by {moved:?}");
        }
    }
    let js: serde_json::Value = serde_json::from_slice(&fb["scene.json"]).unwrap();
    assert_eq!(js["origin"], serde_json::json!([12.5, -70.0, 0.0]));
}
