//! Ray-primitive intersection (boxes, capped cylinders, ellipsoids) and a small BVH.
//!
//! Rays are `o + s * d` with `d` *not* normalised: camera rays use `d = R^T (x, y, 1)`,
//! so the hit parameter `s` is directly the z-depth along the optical axis.

use nalgebra::Vector3;

pub type V3 = Vector3<f64>;

#[derive(Clone, Copy, Debug)]
pub struct Aabb {
    pub min: V3,
    pub max: V3,
}

impl Aabb {
    pub fn new(min: V3, max: V3) -> Self {
        Aabb { min, max }
    }
    pub fn empty() -> Self {
        Aabb { min: V3::repeat(f64::INFINITY), max: V3::repeat(f64::NEG_INFINITY) }
    }
    pub fn union(&self, o: &Aabb) -> Aabb {
        Aabb { min: self.min.inf(&o.min), max: self.max.sup(&o.max) }
    }
    pub fn centre(&self) -> V3 {
        (self.min + self.max) * 0.5
    }
    pub fn contains(&self, p: &V3, margin: f64) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] - margin && p[i] <= self.max[i] + margin)
    }
    /// Slab test; returns the entry parameter when the ray meets the box within (tmin, tmax).
    #[inline(always)]
    pub fn hit(&self, o: &V3, inv_d: &V3, tmin: f64, tmax: f64) -> Option<f64> {
        let ax = (self.min.x - o.x) * inv_d.x;
        let bx = (self.max.x - o.x) * inv_d.x;
        let ay = (self.min.y - o.y) * inv_d.y;
        let by = (self.max.y - o.y) * inv_d.y;
        let az = (self.min.z - o.z) * inv_d.z;
        let bz = (self.max.z - o.z) * inv_d.z;
        let t0 = tmin.max(ax.min(bx)).max(ay.min(by)).max(az.min(bz));
        let t1 = tmax.min(ax.max(bx)).min(ay.max(by)).min(az.max(bz));
        if t0 <= t1 {
            Some(t0)
        } else {
            None
        }
    }
}

/// Geometric primitive.
#[derive(Clone, Copy, Debug)]
pub enum Shape {
    Box(Aabb),
    /// Capped cylinder: axis index (0=x,1=y,2=z), centre of the axis segment, radius, half length.
    Cylinder { axis: usize, c: V3, r: f64, half: f64 },
    Ellipsoid { c: V3, r: V3 },
}

/// Which part of a capped cylinder was hit (side or cap).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Part {
    /// Box face: axis * 2 + (1 if the normal is positive).
    Face(u8),
    Side,
    Cap,
    Surface,
}

impl Shape {
    pub fn bounds(&self) -> Aabb {
        match *self {
            Shape::Box(b) => b,
            Shape::Cylinder { axis, c, r, half } => {
                let mut e = V3::repeat(r);
                e[axis] = half;
                Aabb::new(c - e, c + e)
            }
            Shape::Ellipsoid { c, r } => Aabb::new(c - r, c + r),
        }
    }

    /// Nearest intersection with parameter in (tmin, tmax): (s, outward unit normal, part).
    #[inline]
    pub fn intersect(&self, o: &V3, d: &V3, inv_d: &V3, tmin: f64, tmax: f64) -> Option<(f64, V3, Part)> {
        match *self {
            Shape::Box(b) => {
                let mut t0 = tmin;
                let mut t1 = tmax;
                let mut axis = 0usize;
                for i in 0..3 {
                    let a = (b.min[i] - o[i]) * inv_d[i];
                    let bb = (b.max[i] - o[i]) * inv_d[i];
                    let (lo, hi) = if a < bb { (a, bb) } else { (bb, a) };
                    if lo > t0 {
                        t0 = lo;
                        axis = i;
                    }
                    t1 = t1.min(hi);
                    if t0 > t1 {
                        return None;
                    }
                }
                if t0 <= tmin {
                    return None; // origin inside or behind
                }
                let mut n = V3::zeros();
                let positive = d[axis] < 0.0;
                n[axis] = if positive { 1.0 } else { -1.0 };
                Some((t0, n, Part::Face(axis as u8 * 2 + positive as u8)))
            }
            Shape::Cylinder { axis, c, r, half } => {
                let (i, j) = match axis {
                    0 => (1, 2),
                    1 => (0, 2),
                    _ => (0, 1),
                };
                let mut best: Option<(f64, V3, Part)> = None;
                let ox = o[i] - c[i];
                let oy = o[j] - c[j];
                let a = d[i] * d[i] + d[j] * d[j];
                if a > 1e-18 {
                    let bq = ox * d[i] + oy * d[j];
                    let cq = ox * ox + oy * oy - r * r;
                    let disc = bq * bq - a * cq;
                    if disc >= 0.0 {
                        let t = (-bq - disc.sqrt()) / a;
                        if t > tmin && t < tmax {
                            let h = o[axis] + t * d[axis] - c[axis];
                            if h.abs() <= half {
                                let mut n = V3::zeros();
                                n[i] = (ox + t * d[i]) / r;
                                n[j] = (oy + t * d[j]) / r;
                                best = Some((t, n, Part::Side));
                            }
                        }
                    }
                }
                if d[axis].abs() > 1e-18 {
                    for s in [-1.0, 1.0] {
                        let t = (c[axis] + s * half - o[axis]) * inv_d[axis];
                        if t > tmin && t < best.map_or(tmax, |b| b.0) {
                            let px = ox + t * d[i];
                            let py = oy + t * d[j];
                            if px * px + py * py <= r * r && s * d[axis] < 0.0 {
                                let mut n = V3::zeros();
                                n[axis] = s;
                                best = Some((t, n, Part::Cap));
                            }
                        }
                    }
                }
                best
            }
            Shape::Ellipsoid { c, r } => {
                let oc = (o - c).component_div(&r);
                let dd = d.component_div(&r);
                let a = dd.dot(&dd);
                let b = oc.dot(&dd);
                let cq = oc.dot(&oc) - 1.0;
                let disc = b * b - a * cq;
                if disc < 0.0 {
                    return None;
                }
                let t = (-b - disc.sqrt()) / a;
                if t <= tmin || t >= tmax {
                    return None;
                }
                let p = o + t * d - c;
                let n = p.component_div(&r.component_mul(&r)).normalize();
                Some((t, n, Part::Surface))
            }
        }
    }
}

#[derive(Clone, Copy, Debug)]
struct Node {
    bb: Aabb,
    /// Leaf: first primitive index; inner: left child index (right = left + 1).
    first: u32,
    /// Leaf: primitive count (> 0); inner: 0.
    count: u32,
    /// Inner: split axis (left child holds the smaller coordinates).
    axis: u32,
}

/// Bounding-volume hierarchy over a list of shapes (median split).
pub struct Bvh {
    nodes: Vec<Node>,
    order: Vec<u32>,
}

pub struct TraceHit {
    pub s: f64,
    pub n: V3,
    pub prim: u32,
    pub part: Part,
}

impl Bvh {
    pub fn build(shapes: &[Shape]) -> Bvh {
        let bounds: Vec<Aabb> = shapes.iter().map(|s| s.bounds()).collect();
        let mut order: Vec<u32> = (0..shapes.len() as u32).collect();
        let mut nodes = vec![Node { bb: Aabb::empty(), first: 0, count: 0, axis: 0 }];
        if !shapes.is_empty() {
            Self::split(&mut nodes, 0, &mut order, 0, shapes.len(), &bounds);
        }
        Bvh { nodes, order }
    }

    fn split(nodes: &mut Vec<Node>, ni: usize, order: &mut [u32], lo: usize, hi: usize, bounds: &[Aabb]) {
        let mut bb = Aabb::empty();
        for &k in &order[lo..hi] {
            bb = bb.union(&bounds[k as usize]);
        }
        nodes[ni].bb = bb;
        if hi - lo <= 2 {
            nodes[ni].first = lo as u32;
            nodes[ni].count = (hi - lo) as u32;
            return;
        }
        // Surface-area heuristic over centroid-sorted splits on each axis.
        let area = |b: &Aabb| {
            let e = (b.max - b.min).map(|x| x.max(0.0));
            e.x * e.y + e.y * e.z + e.z * e.x
        };
        let n = hi - lo;
        let mut best = (f64::INFINITY, 0usize, 0usize);
        for axis in 0..3 {
            let mut idx: Vec<u32> = order[lo..hi].to_vec();
            idx.sort_by(|a, b| {
                bounds[*a as usize].centre()[axis]
                    .partial_cmp(&bounds[*b as usize].centre()[axis])
                    .unwrap()
                    .then(a.cmp(b))
            });
            let mut right = vec![0.0; n];
            let mut acc = Aabb::empty();
            for k in (1..n).rev() {
                acc = acc.union(&bounds[idx[k] as usize]);
                right[k] = area(&acc);
            }
            let mut acc = Aabb::empty();
            for k in 1..n {
                acc = acc.union(&bounds[idx[k - 1] as usize]);
                let cost = area(&acc) * k as f64 + right[k] * (n - k) as f64;
                if cost < best.0 {
                    best = (cost, axis, k);
                }
            }
        }
        let axis = best.1;
        order[lo..hi].sort_by(|a, b| {
            bounds[*a as usize].centre()[axis]
                .partial_cmp(&bounds[*b as usize].centre()[axis])
                .unwrap()
                .then(a.cmp(b))
        });
        let mid = lo + best.2;
        let left = nodes.len();
        nodes.push(Node { bb: Aabb::empty(), first: 0, count: 0, axis: 0 });
        nodes.push(Node { bb: Aabb::empty(), first: 0, count: 0, axis: 0 });
        nodes[ni].first = left as u32;
        nodes[ni].count = 0;
        nodes[ni].axis = axis as u32;
        Self::split(nodes, left, order, lo, mid, bounds);
        Self::split(nodes, left + 1, order, mid, hi, bounds);
    }

    /// Closest hit in (tmin, tmax).
    pub fn closest(&self, shapes: &[Shape], o: &V3, d: &V3, tmin: f64, tmax: f64) -> Option<TraceHit> {
        if shapes.is_empty() {
            return None;
        }
        let inv_d = safe_inv(d);
        let mut best: Option<TraceHit> = None;
        let mut tbest = tmax;
        let mut stack = [0u32; 64];
        let mut sp = 1usize;
        while sp > 0 {
            sp -= 1;
            let node = &self.nodes[stack[sp] as usize];
            if node.bb.hit(o, &inv_d, tmin, tbest).is_none() {
                continue;
            }
            if node.count > 0 {
                for k in node.first..node.first + node.count {
                    let pi = self.order[k as usize];
                    if let Some((s, n, part)) = shapes[pi as usize].intersect(o, d, &inv_d, tmin, tbest) {
                        tbest = s;
                        best = Some(TraceHit { s, n, prim: pi, part });
                    }
                }
            } else {
                // Near child last so it is popped first.
                let (near, far) = if d[node.axis as usize] >= 0.0 { (node.first, node.first + 1) } else { (node.first + 1, node.first) };
                stack[sp] = far;
                stack[sp + 1] = near;
                sp += 2;
            }
        }
        best
    }

    /// Whether anything is hit in (tmin, tmax).
    pub fn any(&self, shapes: &[Shape], o: &V3, d: &V3, tmin: f64, tmax: f64) -> bool {
        if shapes.is_empty() {
            return false;
        }
        let inv_d = safe_inv(d);
        let mut stack = [0u32; 64];
        let mut sp = 1usize;
        while sp > 0 {
            sp -= 1;
            let node = &self.nodes[stack[sp] as usize];
            if node.bb.hit(o, &inv_d, tmin, tmax).is_none() {
                continue;
            }
            if node.count > 0 {
                for k in node.first..node.first + node.count {
                    let pi = self.order[k as usize];
                    if shapes[pi as usize].intersect(o, d, &inv_d, tmin, tmax).is_some() {
                        return true;
                    }
                }
            } else {
                stack[sp] = node.first;
                stack[sp + 1] = node.first + 1;
                sp += 2;
            }
        }
        false
    }
}

#[inline]
pub fn safe_inv(d: &V3) -> V3 {
    V3::new(inv1(d.x), inv1(d.y), inv1(d.z))
}

#[inline]
fn inv1(x: f64) -> f64 {
    if x.abs() < 1e-300 {
        1e300
    } else {
        1.0 / x
    }
}
