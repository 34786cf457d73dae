//! Synthetic street scenes for testing visual localization end to end.
//!
//! A straight street (X along the street, Y across, Z up, metres) with textured
//! facades, road and sidewalks, trees and parked cars is ray cast on the CPU from a
//! walk of mapping cameras and from query cameras that see the same street with the
//! cars moved and different lighting. Everything is procedural and deterministic in
//! the seed.
//!
//! ```no_run
//! let summary = data_samples::generate(std::path::Path::new("/tmp/scene"), &data_samples::Options::default()).unwrap();
//! println!("{} mapping, {} query images", summary.mapping, summary.queries);
//! ```

#![allow(clippy::too_many_arguments, clippy::type_complexity, clippy::manual_is_multiple_of)]

pub mod camera;
pub mod geom;
pub mod label_noise;
pub mod noise;
pub mod render;
pub mod scene;
pub mod texture;

pub use camera::{Camera, Placement};
pub use label_noise::LabelConfusion;
pub use render::{labels, render, render_ss, Rendered, World};
pub use scene::{build_scene, change_scene, mapping_cameras, query_cameras, survey_cameras, Car, CarSet, CameraPlan, Lighting, Scene, SceneChange};

use anyhow::{Context, Result};
use rayon::prelude::*;
use serde::Serialize;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Options of [`generate`].
#[derive(Clone, Debug)]
pub struct Options {
    pub seed: u64,
    pub width: u32,
    pub height: u32,
    pub mapping: usize,
    pub queries: usize,
    /// n x n colour samples per pixel.
    pub supersample: u32,
    /// Also write `depth/<stem>.png` jet previews.
    pub depth_preview: bool,
    /// Also write `labels_color/<stem>.png` Cityscapes-coloured label previews.
    pub label_preview: bool,
    /// 1: the map's survey. 2 or more: a later survey of the same street, up to two
    /// facades (one per side) repainted ([`scene::change_scene`], listed in `changes.json`), walked from other
    /// viewpoints (`mapping/surveyS_NNN.png`) and queried anew.
    pub survey: u32,
    /// Where the street lies in a larger frame (X, Y in metres): the pose files are
    /// written in that frame (the street's own frame moved by it), so that several streets
    /// rendered apart make one district. `scene.json` keeps the street's own frame.
    pub origin: [f64; 2],
}

impl Default for Options {
    fn default() -> Self {
        Options { seed: 7, width: 640, height: 480, mapping: 12, queries: 8, supersample: 2, depth_preview: true, label_preview: false, survey: 1, origin: [0.0, 0.0] }
    }
}

/// What [`generate`] wrote.
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub out_dir: PathBuf,
    pub mapping: usize,
    pub queries: usize,
    pub width: u32,
    pub height: u32,
    pub render_seconds: f64,
    pub total_seconds: f64,
}

/// Mapping and query cameras of a scene for the given options.
pub fn cameras(scene: &Scene, opts: &Options) -> (Vec<(Placement, Camera)>, Vec<(Placement, Camera)>) {
    let plan = CameraPlan { width: opts.width, height: opts.height, mapping: opts.mapping, queries: opts.queries };
    let map = survey_cameras(scene, &plan, opts.survey);
    let qry = query_cameras(scene, &plan, &map);
    (map, qry)
}

fn pose_line(name: &str, cam: &Camera) -> String {
    let q = cam.quaternion();
    let t = cam.translation;
    format!("{name} {:.12} {:.12} {:.12} {:.12} {:.12} {:.12} {:.12}\n", q[0], q[1], q[2], q[3], t.x, t.y, t.z)
}

fn intrinsics_line(name: &str, cam: &Camera) -> String {
    format!("{name} PINHOLE {} {} {} {} {} {}\n", cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
}

/// Jet colour map of inverse depth (near = red, far = blue, sky = black).
pub fn depth_preview(r: &Rendered) -> Vec<u8> {
    let mut out = vec![0u8; r.depth.len() * 3];
    for (k, &z) in r.depth.iter().enumerate() {
        if !z.is_finite() {
            continue;
        }
        let t = (1.0 / z.max(0.5) as f64 / 0.5 * 0.9).clamp(0.0, 1.0).sqrt(); // 1 near, 0 far
        let r4 = 4.0 * t;
        let col = [
            (1.5 - (r4 - 3.0).abs()).clamp(0.0, 1.0),
            (1.5 - (r4 - 2.0).abs()).clamp(0.0, 1.0),
            (1.5 - (r4 - 1.0).abs()).clamp(0.0, 1.0),
        ];
        out[3 * k] = (col[0] * 255.0) as u8;
        out[3 * k + 1] = (col[1] * 255.0) as u8;
        out[3 * k + 2] = (col[2] * 255.0) as u8;
    }
    out
}

/// Cityscapes palette colouring of a label image.
pub fn label_preview(r: &Rendered) -> Vec<u8> {
    let mut out = vec![0u8; r.labels.len() * 3];
    for (k, &l) in r.labels.iter().enumerate() {
        let c: [u8; 3] = match l {
            0 => [128, 64, 128],
            1 => [244, 35, 232],
            2 => [70, 70, 70],
            8 => [107, 142, 35],
            10 => [70, 130, 180],
            13 => [0, 0, 142],
            _ => [0, 0, 0],
        };
        out[3 * k..3 * k + 3].copy_from_slice(&c);
    }
    out
}

fn write_png_rgb(path: &Path, w: u32, h: u32, data: &[u8]) -> Result<()> {
    image::save_buffer(path, data, w, h, image::ExtendedColorType::Rgb8).with_context(|| format!("writing {}", path.display()))
}

fn write_png_gray(path: &Path, w: u32, h: u32, data: &[u8]) -> Result<()> {
    image::save_buffer(path, data, w, h, image::ExtendedColorType::L8).with_context(|| format!("writing {}", path.display()))
}

fn write_depth(path: &Path, depth: &[f32]) -> Result<()> {
    let mut bytes = Vec::with_capacity(depth.len() * 4);
    for z in depth {
        bytes.extend_from_slice(&z.to_le_bytes());
    }
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// Reads a raw little-endian f32 depth map.
pub fn read_depth(path: &Path) -> Result<Vec<f32>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    anyhow::ensure!(bytes.len() % 4 == 0, "{}: size not a multiple of 4", path.display());
    Ok(bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

/// Parses a `name qw qx qy qz tx ty tz` pose file.
pub fn read_poses(path: &Path) -> Result<Vec<(String, [f64; 4], [f64; 3])>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let f: Vec<&str> = line.split_whitespace().collect();
        anyhow::ensure!(f.len() == 8, "{}:{}: expected 8 fields", path.display(), i + 1);
        let n: Vec<f64> = f[1..].iter().map(|s| s.parse::<f64>()).collect::<Result<_, _>>().with_context(|| format!("{}:{}", path.display(), i + 1))?;
        out.push((f[0].to_string(), [n[0], n[1], n[2], n[3]], [n[4], n[5], n[6]]));
    }
    Ok(out)
}

/// Removes files a previous run left in one of our output folders (our naming only).
fn clear_old(dir: &Path) -> Result<()> {
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            let name = e.file_name();
            let name = name.to_string_lossy();
            if (name.starts_with("map_") || name.starts_with("query_") || name.starts_with("survey")) && e.path().is_file() {
                std::fs::remove_file(e.path())?;
            }
        }
    }
    Ok(())
}

#[derive(Serialize)]
struct SceneJson<'a> {
    generator: &'static str,
    seed: u64,
    width: u32,
    height: u32,
    mapping_count: usize,
    query_count: usize,
    supersample: u32,
    intrinsics: serde_json::Value,
    convention: &'static str,
    world_frame: &'static str,
    origin: [f64; 3],
    labels: serde_json::Value,
    mapping_cars: &'a [Car],
    query_cars: &'a [Car],
    trees: &'a [scene::Tree],
    buildings: &'a [scene::Building],
    mapping_lighting: Lighting,
    query_lighting: Lighting,
    mapping_cameras: Vec<&'a Placement>,
    query_cameras: Vec<&'a Placement>,
}

/// Renders the scene for `opts.seed` into `out_dir` (see the crate README for the layout).
pub fn generate(out_dir: &Path, opts: &Options) -> Result<Summary> {
    let t0 = Instant::now();
    anyhow::ensure!(opts.width >= 8 && opts.height >= 8, "image size too small");
    let dirs = ["mapping", "queries", "labels", "depth"];
    for d in dirs {
        let p = out_dir.join(d);
        std::fs::create_dir_all(&p).with_context(|| format!("creating {}", p.display()))?;
        clear_old(&p)?;
    }
    if opts.label_preview {
        std::fs::create_dir_all(out_dir.join("labels_color"))?;
        clear_old(&out_dir.join("labels_color"))?;
    }
    let mut scene = build_scene(opts.seed);
    let (map, qry) = cameras(&scene, opts);
    // Repainting changes no obstacle, so the walks are the same before and after.
    let changes = if opts.survey > 1 {
        let (first_walk, _) = cameras(&scene, &Options { survey: 1, ..opts.clone() });
        change_scene(&mut scene, &first_walk, &map)
    } else {
        Vec::new()
    };
    anyhow::ensure!(qry.len() == opts.queries, "could only place {} of {} query cameras", qry.len(), opts.queries);
    let map_light = Lighting::mapping();
    let qry_light = Lighting::query();

    let jobs: Vec<(&Placement, &Camera, &str, &Lighting, CarSet)> = map
        .iter()
        // A later survey finds the cars moved as the queries do.
        .map(|(p, c)| (p, c, "mapping", &map_light, if opts.survey > 1 { CarSet::Query } else { CarSet::Mapping }))
        .chain(qry.iter().map(|(p, c)| (p, c, "queries", &qry_light, CarSet::Query)))
        .collect();
    let t_render = Instant::now();
    jobs.par_iter().try_for_each(|(pl, cam, folder, light, which)| -> Result<()> {
        let r = render_ss(&scene, cam, light, *which, opts.supersample);
        let stem = pl.name.trim_end_matches(".png");
        write_png_rgb(&out_dir.join(folder).join(&pl.name), r.width, r.height, &r.rgb)?;
        write_png_gray(&out_dir.join("labels").join(format!("{stem}.png")), r.width, r.height, &r.labels)?;
        write_depth(&out_dir.join("depth").join(format!("{stem}.bin")), &r.depth)?;
        if opts.depth_preview {
            write_png_rgb(&out_dir.join("depth").join(format!("{stem}.png")), r.width, r.height, &depth_preview(&r))?;
        }
        if opts.label_preview {
            write_png_rgb(&out_dir.join("labels_color").join(format!("{stem}.png")), r.width, r.height, &label_preview(&r))?;
        }
        Ok(())
    })?;
    let render_wall = t_render.elapsed().as_secs_f64();

    let origin = geom::V3::new(opts.origin[0], opts.origin[1], 0.0);
    let mut mp = String::new();
    let mut mi = String::new();
    for (pl, cam) in &map {
        mp.push_str(&pose_line(&pl.name, &cam.moved_by(origin)));
        mi.push_str(&intrinsics_line(&pl.name, cam));
    }
    let mut qp = String::new();
    let mut qi = String::new();
    for (pl, cam) in &qry {
        qp.push_str(&pose_line(&pl.name, &cam.moved_by(origin)));
        qi.push_str(&intrinsics_line(&pl.name, cam));
    }
    std::fs::write(out_dir.join("mapping_poses.txt"), mp)?;
    std::fs::write(out_dir.join("intrinsics.txt"), mi)?;
    std::fs::write(out_dir.join("queries_poses.txt"), qp)?;
    std::fs::write(out_dir.join("queries_intrinsics.txt"), qi)?;
    let changes_path = out_dir.join("changes.json");
    if opts.survey > 1 {
        std::fs::write(&changes_path, serde_json::to_string_pretty(&serde_json::json!({ "survey": opts.survey, "changes": changes, "cars": "moved: the mapping images of this survey show the queries' cars" }))? + "\n")?;
    } else if changes_path.exists() {
        std::fs::remove_file(&changes_path)?;
    }

    let (fx, fy, cx, cy) = Camera::default_intrinsics(opts.width, opts.height);
    let sj = SceneJson {
        generator: "data-samples make-scene",
        seed: opts.seed,
        width: opts.width,
        height: opts.height,
        mapping_count: map.len(),
        query_count: qry.len(),
        supersample: opts.supersample,
        intrinsics: serde_json::json!({"model": "PINHOLE", "fx": fx, "fy": fy, "cx": cx, "cy": cy}),
        convention: "COLMAP world-to-camera: x_cam = R(q) x_world + t, q = (qw,qx,qy,qz); camera x right, y down, z forward; pixel centres at +0.5",
        world_frame: "X along the street, Y across (left), Z up, metres, ground Z = 0; the geometry and camera placements below are in this frame, the pose files in it moved by `origin`",
        origin: [opts.origin[0], opts.origin[1], 0.0],
        labels: serde_json::json!({"road": 0, "sidewalk": 1, "building": 2, "vegetation": 8, "sky": 10, "car": 13, "other": 255}),
        mapping_cars: &scene.mapping_cars,
        query_cars: &scene.query_cars,
        trees: &scene.trees,
        buildings: &scene.buildings,
        mapping_lighting: map_light.clone(),
        query_lighting: qry_light.clone(),
        mapping_cameras: map.iter().map(|(p, _)| p).collect(),
        query_cameras: qry.iter().map(|(p, _)| p).collect(),
    };
    let mut js = serde_json::to_string_pretty(&sj)?;
    let _ = writeln!(js);
    std::fs::write(out_dir.join("scene.json"), js)?;

    Ok(Summary {
        out_dir: out_dir.to_path_buf(),
        mapping: map.len(),
        queries: qry.len(),
        width: opts.width,
        height: opts.height,
        render_seconds: render_wall,
        total_seconds: t0.elapsed().as_secs_f64(),
    })
}
