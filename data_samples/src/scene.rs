//! Procedural layout of the street: buildings, trees, parked cars, lighting and cameras.

use crate::camera::{Camera, Placement};
use crate::geom::{Aabb, V3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// Street cross-section (world Y, metres). The street runs along X.
pub const ROAD_HALF: f64 = 3.75;
pub const CURB_OUTER: f64 = 3.95;
pub const FACADE: f64 = 6.0;
/// Lateral position of parked car centres.
pub const PARK_Y: f64 = 2.7;
/// X extent of the side rows of buildings.
pub const ROW_X0: f64 = -26.0;
pub const ROW_X1: f64 = 70.0;
/// Pedestrian crossing (X range).
pub const CROSSING: (f64, f64) = (18.0, 21.0);

#[derive(Clone, Copy, Debug, Serialize, PartialEq, Eq)]
pub enum WallKind {
    Brick,
    Plaster,
    Stone,
    Panel,
}

/// Which box face of a building is its street facade.
#[derive(Clone, Copy, Debug, Serialize, PartialEq, Eq)]
pub enum Front {
    PosX,
    NegX,
    PosY,
    NegY,
}

#[derive(Clone, Debug, Serialize)]
pub struct Building {
    pub min: [f64; 3],
    pub max: [f64; 3],
    pub front: Front,
    pub kind: WallKind,
    /// Linear RGB albedos.
    pub wall: [f64; 3],
    pub mortar: [f64; 3],
    pub trim: [f64; 3],
    pub frame: [f64; 3],
    pub accent: [f64; 3],
    pub shutter: [f64; 3],
    pub floor_h: f64,
    pub ground_h: f64,
    pub win_w: f64,
    pub win_h: f64,
    pub col_spacing: f64,
    pub margin: f64,
    pub shop: bool,
    pub awning: bool,
    pub shutters: bool,
    pub mullion: bool,
    pub brick_len: f64,
    pub course_h: f64,
    pub seed: u64,
}

impl Building {
    pub fn aabb(&self) -> Aabb {
        Aabb::new(V3::from(self.min), V3::from(self.max))
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct Tree {
    pub x: f64,
    pub y: f64,
    pub trunk_r: f64,
    pub trunk_h: f64,
    pub crown_c: [f64; 3],
    pub crown_r: [f64; 3],
    pub leaf_dark: [f64; 3],
    pub leaf_light: [f64; 3],
    pub seed: u64,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Car {
    /// Identity across mapping and query layouts (the same car moved keeps its id).
    pub id: usize,
    pub x: f64,
    pub y: f64,
    pub length: f64,
    pub width: f64,
    pub body_top: f64,
    pub cabin_top: f64,
    /// +1: front towards +X, -1: towards -X.
    pub facing: f64,
    /// Linear RGB paint.
    pub colour: [f64; 3],
    pub colour_name: String,
    pub seed: u64,
}

pub const WHEEL_R: f64 = 0.33;
pub const BODY_BOTTOM: f64 = 0.3;

impl Car {
    pub fn body(&self) -> Aabb {
        Aabb::new(
            V3::new(self.x - self.length / 2.0, self.y - self.width / 2.0, BODY_BOTTOM),
            V3::new(self.x + self.length / 2.0, self.y + self.width / 2.0, self.body_top),
        )
    }
    /// Cabin box (set back towards the rear).
    pub fn cabin(&self) -> Aabb {
        let cl = 0.52 * self.length;
        let cxo = self.x - self.facing * 0.08 * self.length;
        Aabb::new(
            V3::new(cxo - cl / 2.0, self.y - self.width / 2.0 + 0.1, self.body_top),
            V3::new(cxo + cl / 2.0, self.y + self.width / 2.0 - 0.1, self.cabin_top),
        )
    }
    /// Wheel centres (x) and the y range of each wheel.
    pub fn wheels(&self) -> [(f64, f64, f64); 4] {
        let dx = self.length / 2.0 - 0.8;
        let yo = self.width / 2.0;
        let mut w = [(0.0, 0.0, 0.0); 4];
        let mut k = 0;
        for sx in [-1.0, 1.0] {
            for sy in [-1.0, 1.0] {
                let outer = self.y + sy * (yo + 0.02);
                let inner = self.y + sy * (yo - 0.24);
                w[k] = (self.x + sx * dx, outer.min(inner), outer.max(inner));
                k += 1;
            }
        }
        w
    }
    /// Bounding box of the whole car.
    pub fn aabb(&self) -> Aabb {
        Aabb::new(
            V3::new(self.x - self.length / 2.0, self.y - self.width / 2.0 - 0.03, 0.0),
            V3::new(self.x + self.length / 2.0, self.y + self.width / 2.0 + 0.03, self.cabin_top),
        )
    }
}

/// Which set of parked cars to render.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CarSet {
    Mapping,
    Query,
    None,
}

/// Directional sun + sky ambient + camera response.
#[derive(Clone, Debug, Serialize)]
pub struct Lighting {
    /// Unit vector towards the sun.
    pub sun_dir: [f64; 3],
    pub sun_colour: [f64; 3],
    pub ambient: [f64; 3],
    pub sky_zenith: [f64; 3],
    pub sky_horizon: [f64; 3],
    pub cloud_colour: [f64; 3],
    pub cloud_cover: f64,
    pub exposure: f64,
    pub gamma: f64,
    pub tint: [f64; 3],
}

impl Lighting {
    /// Bright midday sun from over the right-hand (-Y) buildings.
    pub fn mapping() -> Lighting {
        let s = V3::new(0.3, -0.5, 0.81).normalize();
        Lighting {
            sun_dir: s.into(),
            sun_colour: [2.9, 2.8, 2.55],
            ambient: [0.50, 0.56, 0.68],
            sky_zenith: [0.20, 0.38, 0.80],
            sky_horizon: [0.72, 0.80, 0.92],
            cloud_colour: [1.0, 1.0, 1.0],
            cloud_cover: 0.45,
            exposure: 1.0,
            gamma: 2.2,
            tint: [1.0, 1.0, 1.0],
        }
    }

    /// Late-afternoon: low warm sun from the other side, darker, warmer, more clouds.
    pub fn query() -> Lighting {
        let s = V3::new(-0.55, 0.62, 0.42).normalize();
        Lighting {
            sun_dir: s.into(),
            sun_colour: [2.6, 1.85, 1.1],
            ambient: [0.34, 0.33, 0.40],
            sky_zenith: [0.25, 0.32, 0.55],
            sky_horizon: [0.95, 0.72, 0.50],
            cloud_colour: [1.0, 0.85, 0.72],
            cloud_cover: 0.6,
            exposure: 0.62,
            gamma: 2.45,
            tint: [1.06, 0.96, 0.84],
        }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct Scene {
    pub seed: u64,
    pub buildings: Vec<Building>,
    pub trees: Vec<Tree>,
    pub mapping_cars: Vec<Car>,
    pub query_cars: Vec<Car>,
    /// Manhole covers on the road (x, y).
    pub manholes: Vec<[f64; 2]>,
}

impl Scene {
    pub fn cars(&self, which: CarSet) -> &[Car] {
        match which {
            CarSet::Mapping => &self.mapping_cars,
            CarSet::Query => &self.query_cars,
            CarSet::None => &[],
        }
    }
}

fn srgb(r: f64, g: f64, b: f64) -> [f64; 3] {
    [r.powf(2.2), g.powf(2.2), b.powf(2.2)]
}

fn jitter(rng: &mut ChaCha8Rng, c: [f64; 3], amount: f64) -> [f64; 3] {
    let k = 1.0 + rng.random_range(-amount..amount);
    [
        (c[0] * k * (1.0 + rng.random_range(-amount..amount) * 0.5)).clamp(0.0, 1.0),
        (c[1] * k * (1.0 + rng.random_range(-amount..amount) * 0.5)).clamp(0.0, 1.0),
        (c[2] * k * (1.0 + rng.random_range(-amount..amount) * 0.5)).clamp(0.0, 1.0),
    ]
}

fn pick<T: Copy>(rng: &mut ChaCha8Rng, v: &[T]) -> T {
    v[rng.random_range(0..v.len())]
}

fn make_building(rng: &mut ChaCha8Rng, min: [f64; 3], max: [f64; 3], front: Front) -> Building {
    let kind = match rng.random_range(0..20) {
        0..=6 => WallKind::Brick,
        7..=13 => WallKind::Plaster,
        14..=16 => WallKind::Stone,
        _ => WallKind::Panel,
    };
    let wall = match kind {
        WallKind::Brick => pick(rng, &[srgb(0.62, 0.30, 0.22), srgb(0.55, 0.25, 0.18), srgb(0.70, 0.45, 0.32), srgb(0.48, 0.30, 0.26), srgb(0.75, 0.62, 0.45)]),
        WallKind::Plaster => pick(rng, &[srgb(0.88, 0.82, 0.68), srgb(0.80, 0.70, 0.55), srgb(0.70, 0.78, 0.80), srgb(0.90, 0.74, 0.62), srgb(0.78, 0.80, 0.70), srgb(0.85, 0.85, 0.82), srgb(0.72, 0.55, 0.50)]),
        WallKind::Stone => pick(rng, &[srgb(0.70, 0.66, 0.58), srgb(0.60, 0.58, 0.55), srgb(0.76, 0.70, 0.60)]),
        WallKind::Panel => pick(rng, &[srgb(0.62, 0.62, 0.60), srgb(0.55, 0.57, 0.60), srgb(0.68, 0.64, 0.58)]),
    };
    let wall = jitter(rng, wall, 0.12);
    let mortar = jitter(rng, srgb(0.72, 0.70, 0.66), 0.1);
    let trim0 = pick(rng, &[srgb(0.92, 0.90, 0.85), srgb(0.80, 0.78, 0.72), srgb(0.55, 0.52, 0.48), srgb(0.35, 0.33, 0.30)]);
    let trim = jitter(rng, trim0, 0.08);
    let frame = pick(rng, &[srgb(0.95, 0.95, 0.93), srgb(0.25, 0.22, 0.20), srgb(0.40, 0.28, 0.18), srgb(0.20, 0.30, 0.25), srgb(0.55, 0.55, 0.58)]);
    let accent = pick(rng, &[srgb(0.75, 0.12, 0.10), srgb(0.10, 0.25, 0.55), srgb(0.12, 0.45, 0.25), srgb(0.85, 0.65, 0.10), srgb(0.15, 0.15, 0.18), srgb(0.55, 0.15, 0.45), srgb(0.90, 0.45, 0.10)]);
    let shutter = pick(rng, &[srgb(0.20, 0.40, 0.30), srgb(0.50, 0.20, 0.15), srgb(0.30, 0.35, 0.55), srgb(0.85, 0.82, 0.75)]);
    let floor_h: f64 = rng.random_range(2.9..3.5);
    let win_h = rng.random_range(1.3..(floor_h - 1.15).max(1.35));
    Building {
        min,
        max,
        front,
        kind,
        wall,
        mortar,
        trim,
        frame,
        accent,
        shutter,
        floor_h,
        ground_h: rng.random_range(3.6..4.4),
        win_w: rng.random_range(0.85..1.35),
        win_h,
        col_spacing: rng.random_range(2.1..3.1),
        margin: rng.random_range(0.5..1.0),
        shop: rng.random_bool(0.65),
        awning: rng.random_bool(0.5),
        shutters: rng.random_bool(0.3),
        mullion: rng.random_bool(0.6),
        brick_len: rng.random_range(0.21..0.25),
        course_h: rng.random_range(0.07..0.085),
        seed: rng.random(),
    }
}

const CAR_COLOURS: [(&str, [f64; 3]); 10] = [
    ("red", [0.72, 0.06, 0.05]),
    ("blue", [0.06, 0.16, 0.55]),
    ("white", [0.82, 0.82, 0.80]),
    ("silver", [0.45, 0.46, 0.48]),
    ("black", [0.03, 0.03, 0.035]),
    ("yellow", [0.85, 0.62, 0.04]),
    ("green", [0.05, 0.30, 0.12]),
    ("orange", [0.85, 0.28, 0.03]),
    ("teal", [0.04, 0.40, 0.42]),
    ("purple", [0.30, 0.08, 0.40]),
];

fn make_car(rng: &mut ChaCha8Rng, id: usize, x: f64, side: f64, colour_idx: usize) -> Car {
    let length = rng.random_range(3.9..4.7);
    let width = rng.random_range(1.72..1.86);
    let body_top = rng.random_range(0.92..1.02);
    let (name, c) = CAR_COLOURS[colour_idx % CAR_COLOURS.len()];
    Car {
        id,
        x,
        y: side * (PARK_Y + rng.random_range(-0.1..0.1)),
        length,
        width,
        body_top,
        cabin_top: body_top + rng.random_range(0.45..0.58),
        facing: if rng.random_bool(0.8) { -side.signum() } else { side.signum() },
        colour: [0.55 * c[0].powf(1.6), 0.55 * c[1].powf(1.6), 0.55 * c[2].powf(1.6)],
        colour_name: name.to_string(),
        seed: rng.random(),
    }
}

fn overlaps(cars: &[Car], x: f64, y: f64, len: f64, skip: Option<usize>) -> bool {
    cars.iter().any(|c| Some(c.id) != skip && (c.y > 0.0) == (y > 0.0) && (c.x - x).abs() < (c.length + len) / 2.0 + 1.2)
}

fn forbidden_x(x: f64, len: f64) -> bool {
    // Keep the crossing clear.
    x + len / 2.0 > CROSSING.0 - 1.0 && x - len / 2.0 < CROSSING.1 + 1.0
}

/// Builds the static scene and both parked-car layouts, deterministically from `seed`.
pub fn build_scene(seed: u64) -> Scene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut buildings = Vec::new();
    for side in [1.0f64, -1.0] {
        let mut x = ROW_X0;
        while x < ROW_X1 - 0.5 {
            let mut w = rng.random_range(5.0..11.5);
            if ROW_X1 - (x + w) < 3.0 {
                w = ROW_X1 - x;
            }
            let x1 = x + w;
            let setback = if rng.random_bool(0.4) { 0.0 } else { rng.random_range(0.1..0.7) };
            let front_y = FACADE + setback;
            let h = rng.random_range(8.0..15.0);
            let depth = 12.0;
            let (min, max, front) = if side > 0.0 {
                ([x, front_y, 0.0], [x1, front_y + depth, h], Front::NegY)
            } else {
                ([x, -front_y - depth, 0.0], [x1, -front_y, h], Front::PosY)
            };
            buildings.push(make_building(&mut rng, min, max, front));
            x = x1;
            if rng.random_bool(0.15) && x < ROW_X1 - 8.0 {
                x += rng.random_range(1.6..3.0); // alley
            }
        }
    }
    // Back rows visible through alleys, and buildings closing both ends of the street.
    buildings.push(make_building(&mut rng, [-40.0, 24.0, 0.0], [85.0, 34.0, 16.0], Front::NegY));
    buildings.push(make_building(&mut rng, [-40.0, -34.0, 0.0], [85.0, -24.0, 16.0], Front::PosY));
    let h = rng.random_range(12.0..16.0);
    buildings.push(make_building(&mut rng, [ROW_X1 + 2.0, -24.0, 0.0], [ROW_X1 + 14.0, 24.0, h], Front::NegX));
    let h = rng.random_range(12.0..16.0);
    buildings.push(make_building(&mut rng, [-40.0, -24.0, 0.0], [ROW_X0 - 2.0, 24.0, h], Front::PosX));

    // Trees on the sidewalks.
    let mut trees = Vec::new();
    let n_trees = rng.random_range(4..=5);
    let mut tx = rng.random_range(-2.0..4.0);
    for k in 0..n_trees {
        let side = if k % 2 == 0 { 1.0 } else { -1.0 };
        let r = rng.random_range(1.1..1.45);
        let trunk_h = rng.random_range(2.4..3.0);
        let cz = trunk_h + rng.random_range(1.2..1.6);
        let y = side * (FACADE - r - 0.05).min(4.9);
        trees.push(Tree {
            x: tx,
            y,
            trunk_r: rng.random_range(0.13..0.2),
            trunk_h: cz,
            crown_c: [tx, y, cz],
            crown_r: [r, r, rng.random_range(1.5..2.0)],
            leaf_dark: jitter(&mut rng, srgb(0.12, 0.25, 0.08), 0.15),
            leaf_light: jitter(&mut rng, srgb(0.42, 0.58, 0.20), 0.15),
            seed: rng.random(),
        });
        tx += rng.random_range(7.0..11.0);
    }

    // Mapping cars.
    let n_map = rng.random_range(4..=6);
    let mut colours: Vec<usize> = (0..CAR_COLOURS.len()).collect();
    for i in (1..colours.len()).rev() {
        let j = rng.random_range(0..=i);
        colours.swap(i, j);
    }
    let mut mapping_cars: Vec<Car> = Vec::new();
    let mut tries = 0;
    while mapping_cars.len() < n_map && tries < 1000 {
        tries += 1;
        let side = if mapping_cars.len() % 2 == 0 { 1.0 } else { -1.0 };
        let x = rng.random_range(5.0..44.0);
        let id = mapping_cars.len();
        let car = make_car(&mut rng, id, x, side, colours[id]);
        if forbidden_x(car.x, car.length) || overlaps(&mapping_cars, car.x, car.y, car.length, None) {
            continue;
        }
        mapping_cars.push(car);
    }

    // Query cars: every kept car moved along the curb (sometimes across the street),
    // at least one removed, one or two new ones added.
    let mut query_cars: Vec<Car> = Vec::new();
    let remove = rng.random_range(0..mapping_cars.len());
    for (k, c) in mapping_cars.iter().enumerate() {
        if k == remove || rng.random_bool(0.12) {
            continue;
        }
        for _ in 0..200 {
            let mut m = c.clone();
            let shift = rng.random_range(3.5..9.0) * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            m.x = (c.x + shift).clamp(2.0, 52.0);
            if rng.random_bool(0.3) {
                m.y = -m.y;
                m.facing = -m.facing;
            }
            if (m.x - c.x).abs() < 3.0 && m.y == c.y {
                continue;
            }
            if forbidden_x(m.x, m.length) || overlaps(&query_cars, m.x, m.y, m.length, None) {
                continue;
            }
            // Into a spot that was free in the mapping layout.
            if overlaps(&mapping_cars, m.x, m.y, m.length - 1.5, None) {
                continue;
            }
            query_cars.push(m);
            break;
        }
    }
    let kept = query_cars.len();
    let n_new = (kept + rng.random_range(1..=2)).clamp(4, 6).max(kept + 1) - kept;
    let mut added = 0;
    let mut tries = 0;
    while added < n_new && tries < 5000 {
        tries += 1;
        let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let x = rng.random_range(2.0..52.0);
        let id = mapping_cars.len() + added;
        let car = make_car(&mut rng, id, x, side, colours[id]);
        if forbidden_x(car.x, car.length) || overlaps(&query_cars, car.x, car.y, car.length, None) {
            continue;
        }
        // Not where a mapping car stood.
        if overlaps(&mapping_cars, car.x, car.y, car.length - 1.5, None) {
            continue;
        }
        query_cars.push(car);
        added += 1;
    }

    let mut manholes = Vec::new();
    for _ in 0..4 {
        manholes.push([rng.random_range(-5.0..60.0), rng.random_range(-1.2..1.2)]);
    }

    Scene { seed, buildings, trees, mapping_cars, query_cars, manholes }
}

/// A change of the street between surveys, for ground truth.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct SceneChange {
    /// Index into [`Scene::buildings`].
    pub building: usize,
    pub what: &'static str,
    pub front: Front,
    /// The facade's extent along the street (X, metres) and its side (+1 left, -1 right).
    pub x_range: [f64; 2],
    pub side: f64,
}

/// The facade centre (3 m up) of building `b` is seen well by at least two of `views`:
/// inside the image, within 35 m, at most 70 deg from the facade's normal. (Inside the
/// image alone let a facade that one walk sees only at a grazing angle along its own
/// sidewalk be changed: its first survey had no 3D point on it, so the change could not
/// be seen.)
fn facade_seen(b: &Building, views: &[(Placement, Camera)]) -> bool {
    let (y, normal_y) = match b.front {
        Front::NegY => (b.min[1], -1.0),
        Front::PosY => (b.max[1], 1.0),
        Front::NegX => (b.min[1].clamp(-5.0, 5.0), 0.0),
        Front::PosX => (b.max[1].clamp(-5.0, 5.0), 0.0),
    };
    let centre = V3::new((b.min[0] + b.max[0]) / 2.0, y, 3.0);
    let seen_well = |(placement, cam): &(Placement, Camera)| {
        let ray = V3::from(placement.position) - centre;
        let inside = cam.project(&centre).is_some_and(|(u, v, _)| u >= 0.0 && v >= 0.0 && u < cam.width as f64 && v < cam.height as f64);
        inside && ray.norm() <= 35.0 && normal_y * ray.y >= 0.342 * ray.norm()
    };
    views.iter().filter(|v| seen_well(v)).count() >= 2
}

/// The street at a later survey: up to two facades of the side rows (one on each side,
/// where a facade qualifies) that both walks see well ([`facade_seen`] for two views of
/// each of `before` and `after`) repainted, with a new wall, trim, windows and shop front on the same box; everything
/// else as it was. Deterministic in the seed and the walks.
pub fn change_scene(scene: &mut Scene, before: &[(Placement, Camera)], after: &[(Placement, Camera)]) -> Vec<SceneChange> {
    let mut rng = ChaCha8Rng::seed_from_u64(scene.seed ^ 0x0063_6861_6e67_6564);
    let mut changes = Vec::new();
    for front in [Front::NegY, Front::PosY] {
        let candidates: Vec<usize> = (0..scene.buildings.len())
            .filter(|&b| {
                let x = &scene.buildings[b];
                x.front == front && x.max[1] - x.min[1] <= 13.0 && facade_seen(x, before) && facade_seen(x, after)
            })
            .collect();
        if candidates.is_empty() {
            continue;
        }
        let b = candidates[rng.random_range(0..candidates.len())];
        let old = scene.buildings[b].clone();
        // Redraw until the wall itself looks different (kind or colour).
        let mut new = make_building(&mut rng, old.min, old.max, old.front);
        while new.kind == old.kind && (0..3).map(|k| (new.wall[k] - old.wall[k]).abs()).sum::<f64>() < 0.15 {
            new = make_building(&mut rng, old.min, old.max, old.front);
        }
        scene.buildings[b] = new;
        let side = if front == Front::NegY { 1.0 } else { -1.0 };
        changes.push(SceneChange { building: b, what: "repainted", front, x_range: [old.min[0], old.max[0]], side });
    }
    changes
}

/// Parameters of the camera paths.
#[derive(Clone, Debug)]
pub struct CameraPlan {
    pub width: u32,
    pub height: u32,
    pub mapping: usize,
    pub queries: usize,
}

fn clear_of_obstacles(scene: &Scene, p: &V3) -> bool {
    let trunks_ok = scene
        .trees
        .iter()
        .all(|t| ((p.x - t.x).powi(2) + (p.y - t.y).powi(2)).sqrt() > t.trunk_r + 0.9);
    // Not inside, on top of, or right in front of / behind a car.
    let cars_ok = scene.mapping_cars.iter().chain(scene.query_cars.iter()).all(|c| {
        let b = c.aabb();
        let dx = (b.min.x - p.x).max(p.x - b.max.x);
        let dy = (b.min.y - p.y).max(p.y - b.max.y);
        dy > 0.45 || dx > 1.8
    });
    trunks_ok && cars_ok && p.y.abs() < FACADE - 0.6
}

/// Nearest obstacle-free position to `p` (small shifts along and across the street),
/// or None.
fn place(scene: &Scene, p: V3) -> Option<V3> {
    for k in 0..12 {
        let dx = 0.4 * ((k + 1) / 2) as f64 * if k % 2 == 0 { 1.0 } else { -1.0 };
        for dy in [0.0, 0.3, -0.3] {
            let q = V3::new(p.x + dx, p.y + dy * p.y.signum(), p.z);
            if clear_of_obstacles(scene, &q) {
                return Some(q);
            }
        }
    }
    None
}

/// Lateral camera position for a "lane": -1 right sidewalk, 0 road centre, 1 left sidewalk.
fn lane_y(lane: i32, jitter: f64) -> f64 {
    match lane {
        0 => 1.1 * jitter,
        l => l as f64 * (4.45 + 0.25 * jitter),
    }
}

/// Mapping cameras: a walk along the street with smoothly varying lateral position,
/// yaw (within +-40 degrees of the street direction), pitch and roll.
pub fn mapping_cameras(scene: &Scene, plan: &CameraPlan) -> Vec<(Placement, Camera)> {
    survey_cameras(scene, plan, 1)
}

/// The mapping walk of survey `survey` (1 for the map's own, `map_NNN.png`; a later
/// survey walks the same street from other viewpoints, `surveyS_NNN.png`).
pub fn survey_cameras(scene: &Scene, plan: &CameraPlan, survey: u32) -> Vec<(Placement, Camera)> {
    let salt = if survey <= 1 { 0 } else { 0x0073_7572_7665_7900 + survey as u64 };
    let mut rng = ChaCha8Rng::seed_from_u64(scene.seed ^ 0x006d_6170_7069_6e67 ^ salt);
    let n = plan.mapping;
    let length = (2.5 * (n.max(2) - 1) as f64).min(34.0);
    let step = if n > 1 { length / (n - 1) as f64 } else { 0.0 };
    let x0 = 2.0 + (34.0 - length) / 2.0;
    let ph_lane: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    let ph_yaw: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    let mut out = Vec::new();
    for i in 0..n {
        let fi = i as f64;
        let lane = (1.45 * (ph_lane + 0.42 * fi).sin()).round() as i32;
        let p0 = V3::new(x0 + fi * step + rng.random_range(-0.3..0.3), lane_y(lane, rng.random_range(-1.0..1.0)), rng.random_range(1.55..1.72));
        // Blocked: step aside, else walk in the road centre.
        let p = place(scene, p0).or_else(|| place(scene, V3::new(p0.x, 0.0, p0.z))).unwrap_or(V3::new(p0.x, 0.0, p0.z));
        let yaw = (-(lane as f64) * 10.0 + 30.0 * (ph_yaw + 0.55 * fi).sin() + rng.random_range(-4.0..4.0)).clamp(-40.0, 40.0);
        let pitch = 3.0 + 3.5 * (0.7 * fi + 1.0).sin() + rng.random_range(-1.0..1.0);
        let roll = rng.random_range(-1.5..1.5);
        let name = if survey <= 1 { format!("map_{i:03}.png") } else { format!("survey{survey}_{i:03}.png") };
        let cam = Camera::look(plan.width, plan.height, p, yaw, pitch, roll);
        out.push((Placement { name, position: p.into(), yaw_deg: yaw, pitch_deg: pitch, roll_deg: roll }, cam));
    }
    out
}

/// Query cameras: random positions/orientations within the span of the mapping walk,
/// never coinciding with a mapping view.
pub fn query_cameras(scene: &Scene, plan: &CameraPlan, mapping: &[(Placement, Camera)]) -> Vec<(Placement, Camera)> {
    let mut rng = ChaCha8Rng::seed_from_u64(scene.seed ^ 0x0071_7565_7269_6573);
    let (xmin, xmax) = mapping
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), (pl, _)| (a.min(pl.position[0]), b.max(pl.position[0])));
    let (xmin, xmax) = if xmin.is_finite() { (xmin, xmax.max(xmin + 1.0)) } else { (2.0, 30.0) };
    let mut out = Vec::new();
    let mut i = 0;
    let mut tries = 0;
    while out.len() < plan.queries && tries < 10_000 {
        tries += 1;
        let lane = rng.random_range(-1..=1);
        let p = V3::new(rng.random_range(xmin..xmax), lane_y(lane, rng.random_range(-1.0..1.0)), rng.random_range(1.4..1.8));
        let yaw: f64 = rng.random_range(-40.0..40.0);
        let pitch: f64 = rng.random_range(-2.0..8.0);
        let roll: f64 = rng.random_range(-2.5..2.5);
        if !clear_of_obstacles(scene, &p) {
            continue;
        }
        let distinct = mapping.iter().all(|(pl, _)| {
            let dp = (V3::from(pl.position) - p).norm();
            dp > 0.6 || (pl.yaw_deg - yaw).abs() > 8.0
        });
        if !distinct {
            continue;
        }
        let name = format!("query_{i:03}.png");
        i += 1;
        let cam = Camera::look(plan.width, plan.height, p, yaw, pitch, roll);
        out.push((Placement { name, position: p.into(), yaw_deg: yaw, pitch_deg: pitch, roll_deg: roll }, cam));
    }
    out
}
