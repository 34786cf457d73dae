//! CPU ray casting: primary rays (2x2 supersampled for colour), one shadow ray per
//! sample towards the sun, Lambertian + Blinn-Phong shading, sky at infinity.

use crate::camera::Camera;
use crate::geom::{Bvh, Part, Shape, V3};
use crate::scene::*;
use crate::texture;
use rayon::prelude::*;

/// Cityscapes train ids used in the labels.
pub mod labels {
    pub const ROAD: u8 = 0;
    pub const SIDEWALK: u8 = 1;
    pub const BUILDING: u8 = 2;
    pub const VEGETATION: u8 = 8;
    pub const SKY: u8 = 10;
    pub const CAR: u8 = 13;
    pub const IGNORE: u8 = 255;
}

/// One rendered view: RGB8 (row-major, 3 bytes a pixel), train-id labels and metric
/// z-depth (f32::INFINITY for sky), all width * height.
#[derive(Clone, Debug, PartialEq)]
pub struct Rendered {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
    pub labels: Vec<u8>,
    pub depth: Vec<f32>,
}

#[derive(Clone, Copy, Debug)]
enum Surf {
    Building(u32),
    Body(u32),
    Cabin(u32),
    Wheel(u32, f64),
    Trunk(u32),
    Foliage(u32),
}

enum HitKind {
    Ground,
    Prim(u32, Part),
    Big(u32, Part),
}

struct Hit {
    s: f64,
    n: V3,
    kind: HitKind,
}

/// The scene's geometry with one car layout, ready to trace.
pub struct World<'a> {
    scene: &'a Scene,
    cars: &'a [Car],
    shapes: Vec<Shape>,
    surfs: Vec<Surf>,
    bvh: Bvh,
    /// Very large boxes (back rows, street ends), tested linearly after the BVH.
    big: Vec<(Shape, Surf)>,
}

impl<'a> World<'a> {
    pub fn new(scene: &'a Scene, which: CarSet) -> World<'a> {
        let cars = scene.cars(which);
        let mut shapes = Vec::new();
        let mut surfs = Vec::new();
        for (i, b) in scene.buildings.iter().enumerate() {
            shapes.push(Shape::Box(b.aabb()));
            surfs.push(Surf::Building(i as u32));
        }
        for (i, t) in scene.trees.iter().enumerate() {
            shapes.push(Shape::Cylinder { axis: 2, c: V3::new(t.x, t.y, t.trunk_h / 2.0), r: t.trunk_r, half: t.trunk_h / 2.0 });
            surfs.push(Surf::Trunk(i as u32));
            shapes.push(Shape::Ellipsoid { c: V3::from(t.crown_c), r: V3::from(t.crown_r) });
            surfs.push(Surf::Foliage(i as u32));
        }
        for (i, c) in cars.iter().enumerate() {
            shapes.push(Shape::Box(c.body()));
            surfs.push(Surf::Body(i as u32));
            shapes.push(Shape::Box(c.cabin()));
            surfs.push(Surf::Cabin(i as u32));
            for (wx, y0, y1) in c.wheels() {
                shapes.push(Shape::Cylinder { axis: 1, c: V3::new(wx, (y0 + y1) / 2.0, WHEEL_R), r: WHEEL_R, half: (y1 - y0) / 2.0 });
                surfs.push(Surf::Wheel(i as u32, wx));
            }
        }
        let mut big = Vec::new();
        let mut k = 0;
        while k < shapes.len() {
            let b = shapes[k].bounds();
            if b.max.x - b.min.x > 30.0 || b.max.y - b.min.y > 30.0 {
                big.push((shapes.remove(k), surfs.remove(k)));
            } else {
                k += 1;
            }
        }
        let bvh = Bvh::build(&shapes);
        World { scene, cars, shapes, surfs, bvh, big }
    }

    fn trace(&self, o: &V3, d: &V3) -> Option<Hit> {
        let mut tmax = f64::INFINITY;
        let mut best = None;
        if d.z < 0.0 && o.z > 0.0 {
            let s = -o.z / d.z;
            tmax = s;
            best = Some(Hit { s, n: V3::z(), kind: HitKind::Ground });
        }
        if let Some(h) = self.bvh.closest(&self.shapes, o, d, 1e-9, tmax) {
            tmax = h.s;
            best = Some(Hit { s: h.s, n: h.n, kind: HitKind::Prim(h.prim, h.part) });
        }
        let inv_d = crate::geom::safe_inv(d);
        for (k, (shape, _)) in self.big.iter().enumerate() {
            if let Some((s, n, part)) = shape.intersect(o, d, &inv_d, 1e-9, tmax) {
                tmax = s;
                best = Some(Hit { s, n, kind: HitKind::Big(k as u32, part) });
            }
        }
        best
    }

    fn occluded(&self, o: &V3, d: &V3) -> bool {
        if self.bvh.any(&self.shapes, o, d, 1e-9, f64::INFINITY) {
            return true;
        }
        let inv_d = crate::geom::safe_inv(d);
        self.big.iter().any(|(shape, _)| shape.intersect(o, d, &inv_d, 1e-9, f64::INFINITY).is_some())
    }

    fn surf(&self, kind: &HitKind) -> Option<(Surf, Part)> {
        match *kind {
            HitKind::Ground => None,
            HitKind::Prim(i, part) => Some((self.surfs[i as usize], part)),
            HitKind::Big(i, part) => Some((self.big[i as usize].1, part)),
        }
    }

    fn label(&self, hit: &Hit, p: &V3) -> u8 {
        match self.surf(&hit.kind) {
            None => texture::ground_label(p),
            Some((surf, _)) => match surf {
                Surf::Building(_) => labels::BUILDING,
                Surf::Body(_) | Surf::Cabin(_) | Surf::Wheel(..) => labels::CAR,
                Surf::Trunk(_) | Surf::Foliage(_) => labels::VEGETATION,
            },
        }
    }

    /// Label and z-depth of the ray through continuous pixel (u, v).
    pub fn probe(&self, cam: &Camera, u: f64, v: f64) -> (u8, f32) {
        let o = cam.centre();
        let d = cam.ray_dir(u, v);
        match self.trace(&o, &d) {
            None => (labels::SKY, f32::INFINITY),
            Some(h) => {
                let p = o + d * h.s;
                (self.label(&h, &p), h.s as f32)
            }
        }
    }

    /// Linear radiance along a ray; `fw_per_s` converts ray parameter to footprint.
    fn shade(&self, light: &Lighting, sun: &V3, o: &V3, d: &V3, fw_per_s: f64) -> V3 {
        let dn = d.norm();
        let view_d = d / dn;
        let Some(h) = self.trace(o, d) else {
            return texture::sky(light, self.scene.seed, &view_d, fw_per_s / dn);
        };
        let p = o + d * h.s;
        let cos_v = h.n.dot(&view_d).abs().max(0.2);
        let fw = (h.s * fw_per_s / cos_v).max(1e-5);
        let mut ns = h.n;
        let mut ao = 1.0;
        let mat = match self.surf(&h.kind) {
            None => {
                let g = texture::ground(self.scene, self.cars, &p, fw);
                ao = g.ao;
                g.mat
            }
            Some((surf, part)) => match surf {
                Surf::Building(b) => {
                    let face = if let Part::Face(f) = part { f } else { 0 };
                    let bb = &self.scene.buildings[b as usize];
                    ao = 0.75 + 0.25 * (p.z / 6.0).min(1.0);
                    texture::building(bb, face, &p, fw)
                }
                Surf::Body(c) | Surf::Cabin(c) => {
                    let face = if let Part::Face(f) = part { f } else { 0 };
                    let cabin = matches!(surf, Surf::Cabin(_));
                    texture::car(&self.cars[c as usize], cabin, face, &p, fw)
                }
                Surf::Wheel(c, wx) => texture::wheel(&self.cars[c as usize], part == Part::Cap, wx, &p, fw),
                Surf::Trunk(t) => texture::trunk(&self.scene.trees[t as usize], &p, fw),
                Surf::Foliage(t) => {
                    let (m, n2) = texture::foliage(&self.scene.trees[t as usize], &p, &h.n, fw);
                    ns = n2;
                    ao = 0.55 + 0.45 * ((p.z - self.scene.trees[t as usize].crown_c[2]) / 2.0 + 0.5).clamp(0.0, 1.0);
                    m
                }
            },
        };
        // Direct sun with a shadow ray.
        let ndl_geo = h.n.dot(sun);
        let ndl = ns.dot(sun).max(0.0);
        let mut direct = 0.0;
        if ndl_geo > 0.0 && ndl > 0.0 {
            let eps = 1e-4 * (1.0 + h.s * dn);
            let so = p + h.n * eps;
            if !self.occluded(&so, sun) {
                direct = 1.0;
            }
        }
        let sun_c = V3::from(light.sun_colour);
        let amb = V3::from(light.ambient) * ((0.62 + 0.38 * ns.z) * ao) + V3::from(light.ambient) * (0.12 * (1.0 - ns.z.max(0.0)));
        let mut c = mat.albedo.component_mul(&(sun_c * (ndl * direct) + amb));
        if mat.spec > 0.0 && direct > 0.0 {
            let hv = (sun - view_d).normalize();
            let sp = ns.dot(&hv).max(0.0).powi(mat.shininess as i32);
            c += sun_c * (mat.spec * sp * 0.25);
        }
        if mat.refl > 0.0 {
            let r = view_d - ns * (2.0 * view_d.dot(&ns));
            let env = if r.z > 0.05 {
                texture::sky(light, self.scene.seed, &r, 0.01) * 0.8
            } else {
                // Blurry reflection of the street and the facades opposite.
                let k = crate::noise::fbm2(self.scene.seed ^ 0xe, r.x * 5.0 + r.z * 3.0, r.y * 5.0 + r.z * 3.0, 3, 0.05);
                V3::from(light.ambient) * (0.12 * (1.0 + 0.9 * k))
            };
            let fresnel = 0.6 + 0.4 * (1.0 - view_d.dot(&ns).abs()).powi(3);
            c += env * (mat.refl * fresnel);
        }
        c
    }
}

#[inline]
fn tonemap(c: V3, l: &Lighting) -> [u8; 3] {
    let mut out = [0u8; 3];
    for k in 0..3 {
        let x = (c[k] * l.tint[k] * l.exposure).max(0.0);
        let y = 1.0 - (-1.15 * x).exp();
        out[k] = (y.powf(1.0 / l.gamma) * 255.0 + 0.5).clamp(0.0, 255.0) as u8;
    }
    out
}

/// Renders one view. `supersample` = n gives n x n colour samples per pixel (>= 1);
/// labels and depth always come from the ray through the pixel centre.
pub fn render_ss(scene: &Scene, cam: &Camera, light: &Lighting, which: CarSet, supersample: u32) -> Rendered {
    let world = World::new(scene, which);
    let (w, h) = (cam.width as usize, cam.height as usize);
    let ss = supersample.max(1) as usize;
    let sun = V3::from(light.sun_dir).normalize();
    let o = cam.centre();
    let fw_per_s = 1.0 / (cam.fx * ss as f64);
    let mut rgb = vec![0u8; w * h * 3];
    let mut lab = vec![0u8; w * h];
    let mut depth = vec![0f32; w * h];
    rgb.par_chunks_mut(w * 3)
        .zip(lab.par_chunks_mut(w))
        .zip(depth.par_chunks_mut(w))
        .enumerate()
        .for_each(|(j, ((rrow, lrow), drow))| {
            for i in 0..w {
                let mut acc = V3::zeros();
                for sy in 0..ss {
                    for sx in 0..ss {
                        let u = i as f64 + (sx as f64 + 0.5) / ss as f64;
                        let v = j as f64 + (sy as f64 + 0.5) / ss as f64;
                        let d = cam.ray_dir(u, v);
                        acc += world.shade(light, &sun, &o, &d, fw_per_s);
                    }
                }
                let px = tonemap(acc / (ss * ss) as f64, light);
                rrow[3 * i..3 * i + 3].copy_from_slice(&px);
                let (l, z) = world.probe(cam, i as f64 + 0.5, j as f64 + 0.5);
                lrow[i] = l;
                drow[i] = z;
            }
        });
    Rendered { width: cam.width, height: cam.height, rgb, labels: lab, depth }
}

/// Renders one view with 2x2 supersampling.
pub fn render(scene: &Scene, cam: &Camera, light: &Lighting, which: CarSet) -> Rendered {
    render_ss(scene, cam, light, which, 2)
}
