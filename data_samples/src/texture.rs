//! Procedural materials: facades (brick, plaster, stone, panels with windows, shops,
//! doors, signs), road and sidewalks, cars, wheels, bark, foliage and the sky.
//!
//! All colours are linear RGB albedos. `fw` is the sample footprint in metres.

use crate::geom::V3;
use crate::noise::*;
use crate::scene::*;

#[derive(Clone, Copy, Debug)]
pub struct Mat {
    pub albedo: V3,
    /// Sun specular strength.
    pub spec: f64,
    pub shininess: f64,
    /// Mirror reflection of the environment.
    pub refl: f64,
}

impl Mat {
    pub fn diffuse(albedo: V3) -> Mat {
        Mat { albedo, spec: 0.0, shininess: 1.0, refl: 0.0 }
    }
    fn blend(self, o: Mat, t: f64) -> Mat {
        if t <= 0.0 {
            return self;
        }
        if t >= 1.0 {
            return o;
        }
        Mat {
            albedo: self.albedo.lerp(&o.albedo, t),
            spec: self.spec + (o.spec - self.spec) * t,
            shininess: self.shininess + (o.shininess - self.shininess) * t,
            refl: self.refl + (o.refl - self.refl) * t,
        }
    }
}

#[inline]
fn v(c: [f64; 3]) -> V3 {
    V3::new(c[0], c[1], c[2])
}

#[inline]
fn grey(g: f64) -> V3 {
    V3::new(g, g, g)
}

#[inline]
fn lerp3(a: V3, b: V3, t: f64) -> V3 {
    if t <= 0.0 {
        a
    } else if t >= 1.0 {
        b
    } else {
        a.lerp(&b, t)
    }
}

const BRICK_UNDER: [f64; 3] = [0.30, 0.085, 0.05];

// ---------------------------------------------------------------------------------
// Walls
// ---------------------------------------------------------------------------------

fn brick(b: &Building, colour: V3, u: f64, vv: f64, fw: f64) -> V3 {
    let ch = b.course_h;
    let bl = b.brick_len;
    let mt = 0.011;
    let row = ffloor(vv / ch);
    let off = if (row as i64).rem_euclid(2) == 0 { 0.0 } else { bl * 0.5 };
    let uu = u + off;
    let bi = ffloor(uu / bl);
    let h1 = h01(b.seed, row as i64, bi as i64, 1);
    let h2 = h01(b.seed, row as i64, bi as i64, 2);
    let a = octave_weight(ch, fw);
    let mut tone = 1.0 + a * 0.55 * (h1 - 0.5);
    if h1 > 0.94 {
        tone -= a * 0.35; // burnt bricks
    }
    let grain = fbm2(b.seed ^ 11, u * 35.0, vv * 35.0, 3, fw * 35.0) * 0.14;
    let mut c = colour * (tone * (1.0 + grain));
    c.x *= 1.0 + a * 0.18 * (h2 - 0.5);
    c.z *= 1.0 - a * 0.25 * (h2 - 0.5);
    let mh = fpulse(vv, ch, mt, fw);
    let mv = fpulse(uu, bl, mt, fw);
    let mort = 1.0 - (1.0 - mh) * (1.0 - mv);
    lerp3(c, v(b.mortar) * (1.0 + 0.1 * grain), mort)
}

fn plaster(b: &Building, u: f64, vv: f64, fw: f64) -> V3 {
    let s = b.seed;
    let n1 = fbm2(s, u * 0.6, vv * 0.6, 3, fw * 0.6);
    let n2 = fbm2(s ^ 2, u * 5.0, vv * 5.0, 4, fw * 5.0);
    let g = fbm2(s ^ 3, u * 45.0, vv * 45.0, 2, fw * 45.0);
    let mut c = v(b.wall) * (1.0 + 0.13 * n1 + 0.11 * n2 + 0.09 * g);
    let cr = cracks2(s ^ 4, u * 0.9, vv * 0.9, 0.012, fw * 0.9);
    c *= 1.0 - 0.6 * cr;
    // Peeled patches showing the brick underneath, with a dark rim.
    let pn = fbm2(s ^ 5, u * 0.35 + 3.1, vv * 0.35, 3, fw * 0.35);
    let rim = smoothstep(0.30, 0.38, pn);
    if rim > 0.0 {
        let t = smoothstep(0.38, 0.42, pn);
        c *= 1.0 - 0.35 * rim * (1.0 - t);
        if t > 0.0 {
            c = lerp3(c, brick(b, v(BRICK_UNDER), u, vv, fw), t);
        }
    }
    c
}

fn stone(b: &Building, u: f64, vv: f64, fw: f64) -> V3 {
    let s = b.seed;
    let bh = 0.42;
    let row = ffloor(vv / bh);
    let bw = 0.7 + 0.4 * h01(s, row as i64, 0, 3);
    let off = h01(s, row as i64, 0, 4) * bw;
    let uu = u + off;
    let bi = ffloor(uu / bw);
    let hb = h01(s, row as i64, bi as i64, 5);
    let a = octave_weight(bh, fw);
    let rough = fbm2(s ^ 6, u * 7.0, vv * 7.0, 4, fw * 7.0) * 0.12 + fbm2(s ^ 7, u * 55.0, vv * 55.0, 2, fw * 55.0) * 0.07;
    let mut c = v(b.wall) * (1.0 + a * 0.3 * (hb - 0.5) + rough);
    let chips = cracks2(s ^ 8, u * 2.0, vv * 2.0, 0.01, fw * 2.0);
    c *= 1.0 - 0.4 * chips;
    let joint = 1.0 - (1.0 - fpulse(vv, bh, 0.02, fw)) * (1.0 - fpulse(uu, bw, 0.02, fw));
    lerp3(c, v(b.wall) * 0.45, joint)
}

fn panel(b: &Building, u: f64, vv: f64, fw: f64) -> V3 {
    let s = b.seed;
    let pw = 1.5;
    let ph = b.floor_h;
    let pi = ffloor(u / pw);
    let pj = ((vv - b.ground_h) / ph).floor();
    let hp = h01(s, pi as i64, pj as i64, 9);
    let a = octave_weight(pw, fw);
    let speck_cell = 0.012;
    let sp = h01(s, ffloor(u / speck_cell) as i64, ffloor(vv / speck_cell) as i64, 10) - 0.5;
    let speck = sp * 0.35 * octave_weight(speck_cell, fw);
    let streak = fbm2(s ^ 12, u * 4.0, vv * 0.3, 3, fw * 4.0);
    let mut c = v(b.wall) * (1.0 + a * 0.22 * (hp - 0.5) + speck + 0.12 * streak);
    let mottle = fbm2(s ^ 13, u * 8.0, vv * 8.0, 3, fw * 8.0);
    c *= 1.0 + 0.08 * mottle;
    let groove = 1.0 - (1.0 - fpulse(u, pw, 0.03, fw)) * (1.0 - fpulse(vv - b.ground_h, ph, 0.03, fw));
    lerp3(c, v(b.wall) * 0.35, groove)
}

fn wall_material(b: &Building, u: f64, vv: f64, fw: f64) -> V3 {
    match b.kind {
        WallKind::Brick => brick(b, v(b.wall), u, vv, fw),
        WallKind::Plaster => plaster(b, u, vv, fw),
        WallKind::Stone => stone(b, u, vv, fw),
        WallKind::Panel => panel(b, u, vv, fw),
    }
}

fn weather(b: &Building, c: V3, u: f64, vv: f64, fw: f64) -> V3 {
    let ground = 0.68 + 0.32 * smoothstep(0.0, 1.1, vv);
    let streak = 1.0 - 0.18 * fbm2(b.seed ^ 21, u * 2.5, vv * 0.22, 3, fw * 2.5).max(0.0);
    let graffiti = if vv < 2.2 {
        let g = fbm2(b.seed ^ 22, u * 1.7, vv * 1.7, 4, fw * 1.7);
        smoothstep(0.55, 0.6, g) * 0.6
    } else {
        0.0
    };
    let c = c * (ground * streak);
    if graffiti > 0.0 {
        let hue = h01(b.seed, ffloor(u / 3.0) as i64, 0, 23);
        let gc = if hue < 0.33 { V3::new(0.05, 0.1, 0.45) } else if hue < 0.66 { V3::new(0.5, 0.05, 0.2) } else { V3::new(0.02, 0.02, 0.02) };
        lerp3(c, gc, graffiti)
    } else {
        c
    }
}

// ---------------------------------------------------------------------------------
// Facade elements
// ---------------------------------------------------------------------------------

struct Acc {
    m: Mat,
}

impl Acc {
    fn put(&mut self, cov: f64, m: Mat) {
        self.m = self.m.blend(m, cov);
    }
    fn put_c(&mut self, cov: f64, c: V3) {
        self.m = self.m.blend(Mat::diffuse(c), cov);
    }
}

fn glass_mat(interior: V3, refl: f64) -> Mat {
    Mat { albedo: interior, spec: 0.9, shininess: 120.0, refl }
}

/// Window contents: x in [-hw, hw] (centred), y in [0, hgt] (from the sill up).
fn glass(b: &Building, wh: u64, x: f64, y: f64, hw: f64, hgt: f64, fw: f64) -> Mat {
    let kind = (wh >> 8) % 7;
    let r1 = ((wh >> 16) & 0xff) as f64 / 255.0;
    let r2 = ((wh >> 24) & 0xff) as f64 / 255.0;
    let r3 = ((wh >> 32) & 0xff) as f64 / 255.0;
    let mut interior = V3::new(0.022, 0.026, 0.03) * (0.6 + 0.9 * r1) * (0.8 + 0.4 * y / hgt);
    let mut refl = 0.42;
    let curtain_palette = [V3::new(0.7, 0.66, 0.58), V3::new(0.45, 0.08, 0.06), V3::new(0.1, 0.18, 0.38), V3::new(0.75, 0.72, 0.7), V3::new(0.38, 0.42, 0.12), V3::new(0.6, 0.4, 0.15)];
    match kind {
        0 | 1 => {
            let cw = 0.18 + 0.32 * r2;
            let xs = (x + hw) / (2.0 * hw);
            let cov = fbox(xs, -1.0, cw, fw / (2.0 * hw)) + fbox(xs, 1.0 - cw, 2.0, fw / (2.0 * hw));
            if cov > 0.0 {
                let cc = curtain_palette[(r3 * 5.99) as usize] * (0.72 + 0.28 * fpulse(x, 0.09, 0.045, fw));
                interior = lerp3(interior, cc, cov.min(1.0));
                refl = 0.42 - 0.22 * cov.min(1.0);
            }
        }
        2 => {
            let bf = 0.3 + 0.6 * r2;
            let cov = fbox(y, hgt * (1.0 - bf), hgt * 2.0, fw);
            if cov > 0.0 {
                let bc = V3::new(0.62, 0.6, 0.55) * (0.55 + 0.45 * fpulse(y, 0.035, 0.022, fw));
                interior = lerp3(interior, bc, cov);
                refl = 0.3;
            }
        }
        3 => {
            // Lit room: warm light and a lamp shade.
            interior = V3::new(0.35, 0.22, 0.09) * (0.5 + 0.5 * r2) * (0.7 + 0.3 * (y / hgt));
            let lamp = frect(x, y, -0.15 + 0.3 * r3, 0.1 + 0.3 * r3, hgt * 0.55, hgt * 0.7, fw);
            interior = lerp3(interior, V3::new(0.9, 0.75, 0.45), lamp);
            refl = 0.25;
        }
        4 => {
            // Plants / clutter behind the glass.
            let n = fbm2(wh, x * 6.0, y * 6.0, 4, fw * 6.0);
            let t = smoothstep(0.05, 0.2, n - 0.9 * (y / hgt - 0.35));
            interior = lerp3(interior, V3::new(0.04, 0.12, 0.03) * (1.0 + 0.6 * n), t);
        }
        5 => {
            // Net curtain: light, finely patterned.
            let pat = fpulse(x + 0.5 * y, 0.05, 0.025, fw) * fpulse(y, 0.05, 0.03, fw);
            interior = V3::new(0.55, 0.55, 0.52) * (0.75 + 0.25 * pat);
            refl = 0.2;
        }
        _ => {}
    }
    let _ = b;
    glass_mat(interior, refl)
}

#[allow(clippy::too_many_arguments)]
fn window_cell(b: &Building, acc: &mut Acc, lu: f64, lv: f64, fl: i64, col: i64, sill: f64, bars: bool, fw: f64) {
    let hw = b.win_w / 2.0;
    let top = sill + b.win_h;
    if lu.abs() > hw + hw + 0.2 || lv < sill - 0.45 || lv > top + 0.3 {
        return;
    }
    let wh = hash3(b.seed, fl, col, 7);
    let trim = v(b.trim);
    // Lintel.
    let lint = frect(lu, lv, -hw - 0.07, hw + 0.07, top, top + 0.16, fw);
    if lint > 0.0 {
        let lc = if b.kind == WallKind::Brick {
            lerp3(v(b.wall) * 0.85, v(b.mortar), fpulse(lu, 0.085, 0.011, fw))
        } else {
            trim * (0.95 + 0.1 * fbm2(b.seed, lu * 20.0, lv * 20.0, 2, fw * 20.0))
        };
        acc.put_c(lint, lc);
        acc.put_c(frect(lu, lv, -hw - 0.07, hw + 0.07, top, top + 0.025, fw), lc * 0.45);
    }
    // Shutters (open at the sides, or closed over the glass).
    let closed = b.shutters && (wh >> 40) % 5 == 0;
    if b.shutters && !closed {
        for s in [-1.0, 1.0] {
            let x0 = s * (hw + 0.03);
            let x1 = s * (hw + 0.03 + hw * 0.95);
            let (a, bb) = if s < 0.0 { (x1, x0) } else { (x0, x1) };
            let cov = frect(lu, lv, a, bb, sill, top, fw);
            if cov > 0.0 {
                let slat = 0.6 + 0.4 * fpulse(lv, 0.06, 0.035, fw);
                let edge = frect(lu, lv, a + 0.04, bb - 0.04, sill + 0.04, top - 0.04, fw);
                let sc = v(b.shutter) * lerp(0.55, slat, edge);
                acc.put_c(cov, sc);
            }
        }
    }
    // Window.
    let wcov = frect(lu, lv, -hw, hw, sill, top, fw);
    if wcov > 0.0 {
        let ft = 0.06;
        let frame = v(b.frame);
        let inner = frect(lu, lv, -hw + ft, hw - ft, sill + ft, top - ft, fw);
        let mull = if b.mullion { fbox(lu, -ft * 0.5, ft * 0.5, fw) } else { 0.0 };
        let tr_y = sill + 0.7 * b.win_h;
        let transom = fbox(lv, tr_y - ft * 0.5, tr_y + ft * 0.5, fw);
        let g = if closed {
            Mat::diffuse(v(b.shutter) * (0.6 + 0.4 * fpulse(lv, 0.06, 0.035, fw)))
        } else {
            glass(b, wh, lu, lv - sill, hw, b.win_h, fw)
        };
        let glass_cov = inner * (1.0 - mull) * (1.0 - transom);
        // Reveal: a thin shadowed band inside the frame on top and left.
        let reveal = frect(lu, lv, -hw + ft, hw - ft, top - ft - 0.05, top - ft, fw);
        let mut wm = Mat::diffuse(frame).blend(g, glass_cov);
        if !closed {
            wm.albedo *= 1.0 - 0.5 * reveal * glass_cov;
        }
        if bars {
            let bar = fpulse(lu + hw, 0.12, 0.018, fw) * inner;
            wm = wm.blend(Mat { albedo: grey(0.03), spec: 0.3, shininess: 30.0, refl: 0.0 }, bar);
        }
        acc.put(wcov, wm);
    }
    // Sill.
    let sc = frect(lu, lv, -hw - 0.09, hw + 0.09, sill - 0.08, sill, fw);
    if sc > 0.0 {
        let shade = 0.6 + 0.4 * fbox(lv, sill - 0.05, sill, fw);
        acc.put_c(sc, trim * 1.05 * shade);
    }
    // Flower box under some sills.
    if (wh >> 44) % 6 == 0 {
        let fb = frect(lu, lv, -hw + 0.05, hw - 0.05, sill - 0.32, sill - 0.08, fw);
        if fb > 0.0 {
            let n = fbm2(wh ^ 3, lu * 14.0, lv * 14.0, 3, fw * 14.0);
            let box_c = V3::new(0.35, 0.12, 0.05);
            let flowers = smoothstep(0.1, 0.25, n) * fbox(lv, sill - 0.2, sill + 0.2, fw);
            let fc = if (wh >> 50) % 2 == 0 { V3::new(0.7, 0.05, 0.08) } else { V3::new(0.8, 0.7, 0.1) };
            let leaves = V3::new(0.05, 0.16, 0.03) * (1.0 + 0.5 * n);
            let c = lerp3(box_c, lerp3(leaves, fc, flowers), fbox(lv, sill - 0.18, sill, fw));
            acc.put_c(fb, c);
        }
    }
}

#[inline]
fn lerp(a: f64, b: f64, t: f64) -> f64 {
    a + (b - a) * t
}

fn sign_text(b: &Building, acc: &mut Acc, u: f64, vv: f64, w: f64, sv0: f64, sv1: f64, fw: f64) {
    let x0s = 0.3;
    let x1s = w - 0.3;
    let cov = frect(u, vv, x0s, x1s, sv0, sv1, fw);
    if cov <= 0.0 {
        return;
    }
    let bg = v(b.accent);
    let lum = 0.3 * bg.x + 0.6 * bg.y + 0.1 * bg.z;
    let ink = if lum > 0.25 { grey(0.02) } else { V3::new(0.85, 0.82, 0.7) };
    let border = 1.0 - frect(u, vv, x0s + 0.05, x1s - 0.05, sv0 + 0.05, sv1 - 0.05, fw);
    let mut c = lerp3(bg * (1.0 + 0.1 * fbm2(b.seed, u * 3.0, vv * 3.0, 2, fw * 3.0)), grey(0.08), border);
    let letter_h = (sv1 - sv0) * 0.62;
    let px = letter_h / 7.0;
    let n = (((x1s - x0s) - 0.4) / (6.0 * px)).floor().clamp(0.0, 16.0) as usize;
    let n = n.min(5 + (b.seed % 10) as usize);
    if n > 0 {
        let tx0 = w / 2.0 - n as f64 * 6.0 * px / 2.0;
        let ty0 = sv1 - (sv1 - sv0 - letter_h) / 2.0;
        let seed = b.seed;
        let t = text_coverage(
            (u - tx0) / px,
            (ty0 - vv) / px,
            n,
            |i| {
                let h = hash3(seed, i as i64, 0, 31);
                if h % 9 == 0 && i > 0 && i + 1 < n {
                    None
                } else {
                    Some((h >> 8) as usize % FONT_LETTERS)
                }
            },
            fw / px,
        );
        c = lerp3(c, ink, t);
    }
    acc.put_c(cov, c);
}

/// Shop display: shelves with goods.
fn display(seed: u64, x: f64, y: f64, fw: f64) -> V3 {
    let shelf = 0.38;
    let row = ffloor(y / shelf);
    let ly = y - row * shelf;
    let cw = 0.13;
    let shift = h01(seed, row as i64, 0, 40) * cw;
    let ci = ((x + shift) / cw).floor();
    let lx = x + shift - ci * cw;
    let h = hash3(seed, row as i64, ci as i64, 41);
    let hf = 0.35 + 0.55 * ((h & 0xff) as f64 / 255.0);
    let palette = [V3::new(0.7, 0.1, 0.08), V3::new(0.1, 0.3, 0.6), V3::new(0.8, 0.7, 0.1), V3::new(0.1, 0.45, 0.15), V3::new(0.8, 0.8, 0.78), V3::new(0.5, 0.25, 0.6), V3::new(0.85, 0.4, 0.1)];
    let mut c = V3::new(0.03, 0.03, 0.035);
    if (h >> 12) % 5 != 0 {
        let item = frect(lx, ly, 0.012, cw - 0.012, 0.03, 0.03 + hf * (shelf - 0.06), fw);
        let pc = palette[((h >> 16) % palette.len() as u64) as usize];
        let lab = fbox(ly, 0.06 + 0.1 * hf, 0.1 + 0.15 * hf, fw);
        let pc = lerp3(pc, grey(0.85), lab * 0.8);
        c = lerp3(c, pc, item);
    }
    let board = fbox(ly, -1.0, 0.03, fw);
    lerp3(c, grey(0.5), board)
}

fn shop_ground(b: &Building, acc: &mut Acc, u: f64, vv: f64, w: f64, fw: f64) {
    let gh = b.ground_h;
    let sv0 = gh - 0.95;
    let sv1 = gh - 0.2;
    let bays = (w / 3.2).round().max(1.0);
    let bw = w / bays;
    let bay = ffloor(u / bw).clamp(0.0, bays - 1.0);
    let lu = u - (bay + 0.5) * bw;
    let door_bay = (b.seed >> 7) % bays as u64;
    let frame = v(b.frame);
    // Plinth.
    let pl = fbox(vv, -1.0, 0.45, fw);
    if pl > 0.0 {
        let c = v(b.trim) * 0.55 * (1.0 + 0.15 * fbm2(b.seed ^ 50, u * 6.0, vv * 6.0, 3, fw * 6.0));
        acc.put_c(pl, c);
    }
    let open_hw = bw / 2.0 - 0.25;
    let top = if b.awning { sv0 - 0.45 } else { sv0 - 0.1 };
    if bay as u64 == door_bay {
        // Glazed shop door with transom.
        let dcov = frect(lu, vv, -0.6, 0.6, 0.0, 2.35, fw);
        if dcov > 0.0 {
            let inner = frect(lu, vv, -0.5, 0.5, 0.1, 2.25, fw);
            let g = glass_mat(V3::new(0.02, 0.02, 0.025) * (1.0 + vv * 0.3), 0.35);
            let mut m = Mat::diffuse(frame).blend(g, inner);
            let handle = frect(lu, vv, 0.3, 0.34, 0.8, 1.25, fw);
            m = m.blend(Mat { albedo: grey(0.6), spec: 1.0, shininess: 60.0, refl: 0.2 }, handle);
            let kick = frect(lu, vv, -0.5, 0.5, 0.1, 0.35, fw);
            m = m.blend(Mat::diffuse(frame * 0.7), kick);
            acc.put(dcov, m);
        }
        let tcov = frect(lu, vv, -0.6, 0.6, 2.35, top, fw);
        if tcov > 0.0 {
            let inner = frect(lu, vv, -0.52, 0.52, 2.43, top - 0.06, fw);
            acc.put(tcov, Mat::diffuse(frame).blend(glass_mat(grey(0.03), 0.4), inner));
        }
    } else {
        let wcov = frect(lu, vv, -open_hw, open_hw, 0.45, top, fw);
        if wcov > 0.0 {
            let inner = frect(lu, vv, -open_hw + 0.07, open_hw - 0.07, 0.52, top - 0.07, fw);
            let d = display(b.seed ^ (bay as u64) << 3, lu + open_hw, vv - 0.52, fw);
            let g = glass_mat(d, 0.22);
            let mut m = Mat::diffuse(frame).blend(g, inner);
            // Price stickers / posters.
            let ph = hash3(b.seed, bay as i64, 0, 52);
            if ph % 3 == 0 {
                let px = -open_hw + 0.2 + ((ph >> 8) & 0xff) as f64 / 255.0 * (2.0 * open_hw - 0.8);
                let poster = frect(lu, vv, px, px + 0.42, 1.1, 1.7, fw);
                let pc = lerp3(V3::new(0.85, 0.8, 0.6), v(b.accent), fpulse(vv, 0.08, 0.04, fw) * frect(lu, vv, px + 0.05, px + 0.37, 1.15, 1.45, fw));
                m = m.blend(Mat::diffuse(pc), poster);
            }
            acc.put(wcov, m);
        }
    }
    if b.awning {
        let acov = frect(u, vv, 0.2, w - 0.2, sv0 - 0.45, sv0 - 0.05, fw);
        if acov > 0.0 {
            let stripe = fpulse(u, 0.5, 0.25, fw);
            let c = lerp3(v(b.accent), grey(0.8), stripe);
            let scallop = fbox(vv, sv0 - 0.45, sv0 - 0.38, fw);
            acc.put_c(acov, c * (1.0 - 0.35 * scallop));
        }
    }
    sign_text(b, acc, u, vv, w, sv0, sv1, fw);
}

fn residential_ground(b: &Building, acc: &mut Acc, u: f64, vv: f64, _w: f64, ncol: f64, sp: f64, fw: f64) {
    // Rusticated plinth.
    let pl = fbox(vv, -1.0, 0.6, fw);
    if pl > 0.0 {
        let j = 1.0 - (1.0 - fpulse(u, 0.75, 0.02, fw)) * (1.0 - fpulse(vv, 0.3, 0.02, fw));
        let c = v(b.trim) * 0.7 * (1.0 + 0.15 * fbm2(b.seed ^ 60, u * 8.0, vv * 8.0, 3, fw * 8.0)) * (1.0 - 0.5 * j);
        acc.put_c(pl, c);
    }
    let cu = u - b.margin;
    let col = ffloor(cu / sp);
    let door_col = ((b.seed >> 9) % ncol as u64) as f64;
    if col < 0.0 || col >= ncol {
        return;
    }
    let lu = cu - (col + 0.5) * sp;
    if col == door_col {
        let dh = 2.35;
        let frame = frect(lu, vv, -0.65, 0.65, 0.0, dh + 0.12, fw);
        if frame > 0.0 {
            acc.put_c(frame, v(b.trim) * 0.9);
            let wood = v(b.accent) * 0.45 + V3::new(0.05, 0.03, 0.015);
            let leaf = frect(lu, vv, -0.55, 0.55, 0.0, dh, fw);
            let grain = 1.0 + 0.15 * fbm2(b.seed ^ 61, lu * 30.0, vv * 3.0, 3, fw * 30.0);
            let mut c = wood * grain;
            // Panels: 2 columns x 3 rows of recessed panels.
            for (px0, px1) in [(-0.45, -0.06), (0.06, 0.45)] {
                for (py0, py1) in [(0.15, 0.75), (0.9, 1.5), (1.65, 2.2)] {
                    let outer = frect(lu, vv, px0, px1, py0, py1, fw);
                    let innerp = frect(lu, vv, px0 + 0.04, px1 - 0.04, py0 + 0.04, py1 - 0.04, fw);
                    c = lerp3(c, wood * 0.55, outer - innerp);
                }
            }
            let knob = frect(lu, vv, 0.38, 0.45, 1.0, 1.07, fw);
            c = lerp3(c, V3::new(0.7, 0.55, 0.2), knob);
            acc.put(leaf, Mat { albedo: c, spec: 0.15, shininess: 20.0, refl: 0.0 });
            // Transom window above the door.
            let tcov = frect(lu, vv, -0.55, 0.55, dh + 0.12, dh + 0.55, fw);
            if tcov > 0.0 {
                let inner = frect(lu, vv, -0.5, 0.5, dh + 0.17, dh + 0.5, fw);
                let spokes = fpulse(lu + 0.5, 0.2, 0.02, fw);
                acc.put(tcov, Mat::diffuse(v(b.frame)).blend(glass_mat(grey(0.03), 0.4), inner * (1.0 - spokes)));
            }
            // House number plate.
            let plate = frect(lu, vv, 0.75, 0.95, 1.9, 2.08, fw);
            if plate > 0.0 {
                let num = (b.seed % 90 + 1) as usize;
                let px = 0.018;
                let digits = if num >= 10 { 2 } else { 1 };
                let t = text_coverage((lu - 0.85 + digits as f64 * 3.0 * px) / px, (2.05 - vv) / px, digits, |i| {
                    let d = if digits == 2 { if i == 0 { num / 10 } else { num % 10 } } else { num };
                    Some(FONT_DIGIT0 + d)
                }, fw / px);
                acc.put_c(plate, lerp3(V3::new(0.05, 0.12, 0.45), grey(0.9), t));
            }
        }
    } else {
        window_cell(b, acc, lu, vv, -1, col as i64, 1.1, true, fw);
    }
}

fn cornice(b: &Building, u: f64, lv: f64, fw: f64) -> V3 {
    let trim = v(b.trim) * (1.0 + 0.08 * fbm2(b.seed ^ 70, u * 10.0, lv * 10.0, 3, fw * 10.0));
    let dentil_zone = fbox(lv, -1.0, 0.13, fw);
    let dentil = fpulse(u, 0.2, 0.11, fw);
    let shadow_line = fbox(lv, 0.13, 0.2, fw);
    let top = fbox(lv, 0.45, 9.0, fw);
    let mut c = trim;
    c = lerp3(c, lerp3(trim * 0.45, trim, dentil), dentil_zone);
    c = lerp3(c, trim * 0.5, shadow_line);
    c = lerp3(c, trim * 0.8, top);
    c
}

fn front_facade(b: &Building, u: f64, vv: f64, w: f64, h: f64, fw: f64) -> Mat {
    let base = weather(b, wall_material(b, u, vv, fw), u, vv, fw);
    let mut acc = Acc { m: Mat::diffuse(base) };
    let corn = h - 0.55;
    let gh = b.ground_h;
    let inner = w - 2.0 * b.margin;
    let ncol = (inner / b.col_spacing).round().max(1.0);
    let sp = inner / ncol;
    if vv >= gh - 0.1 && vv < corn + fw {
        // String courses at the floor lines.
        let sc = fpulse(vv - gh + 0.06, b.floor_h, 0.12, fw) * fbox(vv, gh - 0.1, corn, fw);
        if sc > 0.0 {
            acc.put_c(sc, v(b.trim) * 0.9);
        }
        let nfl = ((corn - gh) / b.floor_h).floor().max(0.0);
        let fl = ((vv - gh) / b.floor_h).floor();
        let cu = u - b.margin;
        let col = ffloor(cu / sp);
        if fl >= 0.0 && fl < nfl && col >= 0.0 && col < ncol {
            let lu = cu - (col + 0.5) * sp;
            let lv = vv - gh - fl * b.floor_h;
            // Balconies with railings on some buildings' first floor.
            window_cell(b, &mut acc, lu, lv, fl as i64, col as i64, 0.85, false, fw);
        }
    }
    if vv < gh + fw {
        if b.shop {
            shop_ground(b, &mut acc, u, vv, w, fw);
        } else {
            residential_ground(b, &mut acc, u, vv, w, ncol, sp, fw);
        }
    }
    if vv > corn - fw {
        let t = fbox(vv, corn, h + 1.0, fw);
        acc.put_c(t, cornice(b, u, vv - corn, fw));
    }
    // Drain pipe on some buildings.
    if b.seed % 3 == 0 {
        let pu = w - 0.3;
        let t = frect(u, vv, pu - 0.05, pu + 0.05, 0.0, corn, fw);
        if t > 0.0 {
            let across = ((u - pu) / 0.05).clamp(-1.0, 1.0);
            let shade = 0.25 + 0.2 * (1.0 - across * across).sqrt();
            let joint = fpulse(vv, 1.8, 0.06, fw);
            acc.put(t, Mat { albedo: grey(shade * (1.0 - 0.4 * joint)), spec: 0.4, shininess: 30.0, refl: 0.0 });
        }
    }
    acc.m
}

/// Albedo of a building box face. `face` is the box face code (axis * 2 + positive).
pub fn building(b: &Building, face: u8, p: &V3, fw: f64) -> Mat {
    let axis = face / 2;
    let positive = face % 2 == 1;
    if axis == 2 {
        let g = fbm2(b.seed ^ 80, p.x * 20.0, p.y * 20.0, 3, fw * 20.0);
        return Mat::diffuse(grey(0.12 * (1.0 + 0.3 * g)));
    }
    let (front_axis, front_pos) = match b.front {
        Front::PosX => (0, true),
        Front::NegX => (0, false),
        Front::PosY => (1, true),
        Front::NegY => (1, false),
    };
    // u runs to the right of a viewer facing the wall.
    let (u, w) = match (axis, positive) {
        (1, false) => (p.x - b.min[0], b.max[0] - b.min[0]),
        (1, true) => (b.max[0] - p.x, b.max[0] - b.min[0]),
        (0, true) => (p.y - b.min[1], b.max[1] - b.min[1]),
        _ => (b.max[1] - p.y, b.max[1] - b.min[1]),
    };
    let vv = p.z;
    if axis == front_axis && positive == front_pos {
        front_facade(b, u, vv, w, b.max[2], fw)
    } else {
        let mut c = weather(b, wall_material(b, u, vv, fw), u, vv, fw);
        // A few small windows on exposed side walls.
        let cell_u = ffloor(u / 3.0);
        let cell_v = ((vv - 1.0) / 3.2).floor();
        if cell_v >= 0.0 && vv < b.max[2] - 1.5 && h01(b.seed, cell_u as i64, cell_v as i64, 90) < 0.3 {
            let lu = u - (cell_u + 0.5) * 3.0;
            let lv = vv - 1.0 - cell_v * 3.2;
            let t = frect(lu, lv, -0.35, 0.35, 1.0, 1.9, fw);
            let inner = frect(lu, lv, -0.3, 0.3, 1.05, 1.85, fw);
            c = lerp3(c, lerp3(v(b.frame), grey(0.03), inner), t);
        }
        Mat::diffuse(c)
    }
}

// ---------------------------------------------------------------------------------
// Ground
// ---------------------------------------------------------------------------------

pub struct GroundSample {
    pub mat: Mat,
    pub ao: f64,
}

/// Semantic train id of a ground point.
pub fn ground_label(p: &V3) -> u8 {
    if p.y.abs() < ROAD_HALF {
        0
    } else {
        1
    }
}

fn road(scene: &Scene, x: f64, y: f64, fw: f64) -> Mat {
    let s = scene.seed ^ 0x0a0a;
    let ay = y.abs();
    let mut g = 0.075 * (1.0 + 0.22 * fbm2(s, x * 0.25, y * 0.25, 3, fw * 0.25) + 0.18 * fbm2(s ^ 1, x * 3.0, y * 3.0, 3, fw * 3.0));
    // Aggregate: bright and dark stones.
    let cell = 0.018;
    let hc = h01(s, ffloor(x / cell) as i64, ffloor(y / cell) as i64, 2);
    let aw = octave_weight(cell, fw);
    g *= 1.0 + aw * (if hc > 0.85 { 1.4 * (hc - 0.85) / 0.15 } else { -0.25 * hc });
    // Repair patches.
    let pcx = ffloor(x / 7.0);
    let side = if y > 0.0 { 1 } else { 0 };
    let hp = hash3(s, pcx as i64, side, 3);
    if hp % 5 < 2 {
        let f = |k: u64| ((hp >> k) & 0xff) as f64 / 255.0;
        let x0 = pcx * 7.0 + f(8) * 4.0;
        let x1 = x0 + 0.8 + f(16) * 2.5;
        let y0 = if side == 1 { 0.3 + f(24) * 2.0 } else { -0.3 - f(24) * 2.0 - 1.5 };
        let y1 = y0 + 0.6 + f(32) * 1.0;
        let cov = frect(x, y, x0, x1, y0, y1, fw);
        if cov > 0.0 {
            let tone = 0.75 + 0.6 * f(40);
            let seam = cov * (1.0 - frect(x, y, x0 + 0.03, x1 - 0.03, y0 + 0.03, y1 - 0.03, fw));
            g = lerp(g, g * tone, cov);
            g = lerp(g, 0.03, seam * 0.8);
        }
    }
    let cr = cracks2(s ^ 4, x * 0.45, y * 0.45, 0.008, fw * 0.45);
    g *= 1.0 - 0.65 * cr;
    // Oil stains in the parking strips.
    if ay > 1.8 {
        let o = fbm2(s ^ 5, x * 1.2, y * 1.2, 3, fw * 1.2);
        g *= 1.0 - 0.35 * smoothstep(0.2, 0.45, o);
    }
    let mut c = grey(g);
    // Road markings.
    let mut paint = fbox(y, -0.06, 0.06, fw) * fpulse(x, 8.0, 3.0, fw);
    paint += fbox(ay, 1.75, 1.85, fw) * (1.0 - fbox(x, CROSSING.0, CROSSING.1, fw));
    paint += fbox(ay, 1.85, 3.6, fw) * fpulse(x + 0.05, 5.5, 0.1, fw) * (1.0 - fbox(x, CROSSING.0 - 1.0, CROSSING.1 + 1.0, fw));
    paint += fbox(x, CROSSING.0, CROSSING.1, fw) * fpulse(y + 0.25, 1.0, 0.5, fw) * fbox(ay, -1.0, ROAD_HALF - 0.3, fw);
    // Stop line before the crossing.
    paint += fbox(x, CROSSING.0 - 1.0, CROSSING.0 - 0.7, fw) * fbox(y, -1.75, 0.0, fw);
    if paint > 0.0 {
        let wear = smoothstep(-0.6, -0.2, fbm2(s ^ 7, x * 3.0, y * 3.0, 4, fw * 3.0));
        let white = V3::new(0.62, 0.62, 0.58) * (0.85 + 0.15 * fbm2(s ^ 8, x * 9.0, y * 9.0, 2, fw * 9.0));
        c = lerp3(c, white, paint.min(1.0) * wear);
    }
    // Gutter.
    let gut = fbox(ay, ROAD_HALF - 0.3, ROAD_HALF + 1.0, fw);
    if gut > 0.0 {
        let gc = grey(0.16 * (1.0 + 0.2 * fbm2(s ^ 9, x * 8.0, y * 8.0, 3, fw * 8.0))) * (1.0 - 0.6 * fpulse(x, 1.0, 0.012, fw));
        c = lerp3(c, gc, gut);
        // Drain grates.
        let dg = frect(x.rem_euclid(12.0), ay, 5.0, 5.6, ROAD_HALF - 0.3, ROAD_HALF - 0.02, fw);
        if dg > 0.0 {
            let bars = fpulse(x, 0.05, 0.02, fw);
            c = lerp3(c, grey(0.02 + 0.1 * bars), dg);
        }
    }
    // Manhole covers.
    for m in &scene.manholes {
        let dx = x - m[0];
        let dy = y - m[1];
        let r = (dx * dx + dy * dy).sqrt();
        if r < 0.42 + fw {
            let disk = fbox(r, -1.0, 0.4, fw);
            let ring = fbox(r, 0.36, 0.4, fw);
            let grid = fpulse(dx + dy, 0.07, 0.025, fw) * fpulse(dx - dy, 0.07, 0.025, fw);
            let mc = grey(0.05 + 0.08 * grid) * (1.0 - 0.5 * ring);
            c = lerp3(c, mc, disk);
        }
    }
    Mat { albedo: c, spec: 0.08, shininess: 10.0, refl: 0.0 }
}

fn curb(scene: &Scene, x: f64, y: f64, fw: f64) -> Mat {
    let s = scene.seed ^ 0x0b0b;
    let cell = 0.01;
    let sp = h01(s, ffloor(x / cell) as i64, ffloor(y / cell) as i64, 1) - 0.5;
    let g = 0.3 * (1.0 + 0.4 * sp * octave_weight(cell, fw) + 0.12 * fbm2(s, x * 4.0, y * 4.0, 3, fw * 4.0));
    let joint = fpulse(x, 1.2, 0.012, fw);
    let edge = fbox(y.abs(), ROAD_HALF, ROAD_HALF + 0.04, fw);
    Mat::diffuse(grey(g * (1.0 - 0.6 * joint) * (1.0 - 0.45 * edge)))
}

fn sidewalk(scene: &Scene, x: f64, y: f64, fw: f64) -> Mat {
    let s = scene.seed ^ 0x0c0c;
    let ay = y.abs();
    // Tree pits.
    for t in &scene.trees {
        let dx = (x - t.x).abs();
        let dy = (y - t.y).abs();
        if dx < 0.65 + fw && dy < 0.65 + fw {
            let pit = fbox(dx, -1.0, 0.6, fw) * fbox(dy, -1.0, 0.6, fw);
            if pit > 0.0 {
                let soil = V3::new(0.07, 0.05, 0.035) * (1.0 + 0.5 * fbm2(s ^ 1, x * 12.0, y * 12.0, 4, fw * 12.0));
                let grate = (fpulse(dx, 0.08, 0.02, fw) + fpulse(dy, 0.08, 0.02, fw)).min(1.0) * (1.0 - fbox(dx.max(dy), -1.0, t.trunk_r + 0.15, fw));
                let c = lerp3(soil, grey(0.06), grate);
                let edge = 1.0 - fbox(dx, -1.0, 0.55, fw) * fbox(dy, -1.0, 0.55, fw);
                let c = lerp3(c, grey(0.25), edge);
                let base = sidewalk_plain(s, x, y, ay, fw);
                return Mat::diffuse(lerp3(base, c, pit));
            }
        }
    }
    Mat::diffuse(sidewalk_plain(s, x, y, ay, fw))
}

fn sidewalk_plain(s: u64, x: f64, y: f64, ay: f64, fw: f64) -> V3 {
    if ay > FACADE + 0.05 {
        // Cobbles in alleys and beyond.
        let cs = 0.16;
        let row = ffloor(y / cs);
        let off = if (row as i64).rem_euclid(2) == 0 { 0.0 } else { cs * 0.5 };
        let ci = ((x + off) / cs).floor();
        let lx = (x + off) / cs - ci - 0.5;
        let ly = y / cs - row - 0.5;
        let hc = h01(s, ci as i64, row as i64, 5);
        let a = octave_weight(cs, fw);
        let r = (lx * lx + ly * ly).sqrt() * 2.0;
        let bump = 1.0 - a * 0.5 * smoothstep(0.7, 1.0, r);
        return V3::new(0.2, 0.19, 0.17) * (1.0 + a * 0.5 * (hc - 0.5)) * bump;
    }
    let ts = 0.4;
    let row = ffloor(y / ts);
    let off = if (row as i64).rem_euclid(2) == 0 { 0.0 } else { ts * 0.5 };
    let ci = ((x + off) / ts).floor();
    let ht = hash3(s, ci as i64, row as i64, 6);
    let a = octave_weight(ts, fw);
    let tone = 1.0 + a * 0.35 * (((ht & 0xff) as f64 / 255.0) - 0.5);
    let tint = if (ht >> 8) % 7 == 0 { V3::new(0.32, 0.26, 0.22) } else { V3::new(0.30, 0.29, 0.27) };
    let cell = 0.01;
    let sp = h01(s, ffloor(x / cell) as i64, ffloor(y / cell) as i64, 7) - 0.5;
    let grain = 0.3 * sp * octave_weight(cell, fw) + 0.1 * fbm2(s ^ 8, x * 6.0, y * 6.0, 3, fw * 6.0);
    let mut c = tint * (tone * (1.0 + grain));
    let stains = fbm2(s ^ 9, x * 0.8, y * 0.8, 3, fw * 0.8);
    c *= 1.0 - 0.25 * smoothstep(0.2, 0.6, stains);
    let cr = cracks2(s ^ 10, x * 0.7, y * 0.7, 0.01, fw * 0.7);
    c *= 1.0 - 0.5 * cr;
    // Chewing gum spots.
    let gc = 0.3;
    let gi = ffloor(x / gc);
    let gj = ffloor(y / gc);
    let hg = hash3(s, gi as i64, gj as i64, 11);
    if hg % 23 == 0 {
        let gx = x - (gi + 0.2 + 0.6 * ((hg >> 8) & 0xff) as f64 / 255.0) * gc;
        let gy = y - (gj + 0.2 + 0.6 * ((hg >> 16) & 0xff) as f64 / 255.0) * gc;
        let rr = (gx * gx + gy * gy).sqrt();
        c = lerp3(c, grey(0.06), fbox(rr, -1.0, 0.025, fw));
    }
    let joint = 1.0 - (1.0 - fpulse(y, ts, 0.012, fw)) * (1.0 - fpulse(x + off, ts, 0.012, fw));
    lerp3(c, grey(0.08), joint)
}

pub fn ground(scene: &Scene, cars: &[Car], p: &V3, fw: f64) -> GroundSample {
    let ay = p.y.abs();
    let mat = if ay < ROAD_HALF {
        road(scene, p.x, p.y, fw)
    } else if ay < CURB_OUTER {
        curb(scene, p.x, p.y, fw)
    } else {
        sidewalk(scene, p.x, p.y, fw)
    };
    // Ambient occlusion under cars and along the facades.
    let mut ao: f64 = 1.0;
    for c in cars {
        let dx = (p.x - c.x).abs() - c.length / 2.0;
        let dy = (p.y - c.y).abs() - c.width / 2.0;
        let d = dx.max(dy);
        if d < 0.4 {
            ao = ao.min(0.25 + 0.75 * smoothstep(-0.5, 0.4, d));
        }
    }
    if ay > FACADE - 0.8 && ay < FACADE + 0.8 {
        ao *= 0.7 + 0.3 * smoothstep(0.0, 0.8, (FACADE + 0.3 - ay).abs());
    }
    GroundSample { mat, ao }
}

// ---------------------------------------------------------------------------------
// Cars
// ---------------------------------------------------------------------------------

fn paint(car: &Car, p: &V3, fw: f64) -> Mat {
    let q = p.y + p.z;
    let n = fbm2(car.seed, p.x * 3.0, q * 3.0, 2, fw * 3.0);
    // Dust, splashes and small scratches.
    let dust = fbm2(car.seed ^ 1, p.x * 9.0, q * 9.0, 4, fw * 9.0);
    let specks = fbm2(car.seed ^ 2, p.x * 45.0, q * 45.0, 2, fw * 45.0);
    let scratch = cracks2(car.seed ^ 3, p.x * 2.5, q * 2.5, 0.006, fw * 2.5);
    let base = v(car.colour) * (1.0 + 0.05 * n);
    let grime = V3::new(0.18, 0.16, 0.13);
    let mut c = lerp3(base, grime, (0.35 * smoothstep(-0.2, 0.6, dust) + 0.2 * specks.max(0.0)).min(0.6));
    c = lerp3(c, grey(0.5), 0.5 * scratch);
    Mat { albedo: c, spec: 0.9, shininess: 60.0, refl: 0.12 }
}

fn car_glass(car: &Car, p: &V3, fw: f64) -> Mat {
    // Seats and headrests dimly visible behind tinted glass.
    let n = fbm2(car.seed ^ 4, p.x * 6.0, (p.y + p.z) * 6.0, 3, fw * 6.0);
    let g = 0.018 + 0.02 * (0.5 + 0.5 * n);
    Mat { albedo: V3::new(g, g * 1.1, g * 1.25), spec: 1.0, shininess: 150.0, refl: 0.5 }
}

fn plate(car: &Car, acc: &mut Acc, ly: f64, z: f64, fw: f64) {
    let cov = frect(ly, z, -0.26, 0.26, 0.33, 0.45, fw);
    if cov <= 0.0 {
        return;
    }
    let blue = fbox(ly, -0.26, -0.22, fw);
    let mut c = lerp3(grey(0.8), V3::new(0.02, 0.05, 0.4), blue);
    let px = 0.011;
    let n = 7;
    let seed = car.seed;
    let t = text_coverage((ly + 0.2) / px, (0.43 - z) / px, n, |i| {
        let h = hash3(seed, i as i64, 1, 3);
        if i == 2 {
            None
        } else if i < 2 {
            Some((h % 26) as usize)
        } else {
            Some(FONT_DIGIT0 + (h % 10) as usize)
        }
    }, fw / px);
    c = lerp3(c, grey(0.02), t);
    acc.put(cov, Mat { albedo: c, spec: 0.3, shininess: 20.0, refl: 0.0 });
}

/// Car body or cabin face.
pub fn car(car: &Car, cabin: bool, face: u8, p: &V3, fw: f64) -> Mat {
    let axis = face / 2;
    let lx = (p.x - car.x) * car.facing; // towards the front
    let ly = p.y - car.y;
    let z = p.z;
    let hl = car.length / 2.0;
    let mut acc = Acc { m: paint(car, p, fw) };
    let dark_plastic = Mat { albedo: grey(0.025), spec: 0.2, shininess: 15.0, refl: 0.0 };
    if !cabin {
        match axis {
            1 => {
                acc.put(fbox(z, -1.0, 0.42, fw), dark_plastic);
                // Door seams, crease, handles.
                let s1 = 0.1 * car.length;
                let s2 = -0.18 * car.length;
                let s3 = 0.34 * car.length;
                let seam = (fbox(lx, s1 - 0.006, s1 + 0.006, fw) + fbox(lx, s2 - 0.006, s2 + 0.006, fw) + fbox(lx, s3 - 0.006, s3 + 0.006, fw)).min(1.0) * fbox(z, 0.42, car.body_top, fw);
                let base = acc.m.albedo;
                acc.put_c(seam, base * 0.3);
                acc.put_c(fbox(z, 0.7, 0.715, fw), base * 0.55);
                acc.put_c(fbox(z, 0.715, 0.74, fw), (base * 1.3).map(|c| c.min(1.0)));
                let handle = frect(lx, z, s1 - 0.22, s1 - 0.08, 0.8, 0.84, fw) + frect(lx, z, s2 - 0.22, s2 - 0.08, 0.8, 0.84, fw);
                acc.put(handle.min(1.0), Mat { albedo: grey(0.35), spec: 1.0, shininess: 80.0, refl: 0.3 });
                let ind = frect(lx, z, hl - 0.55, hl - 0.45, 0.78, 0.83, fw);
                acc.put_c(ind, V3::new(0.8, 0.35, 0.02));
                // Wheel arches.
                let wx = hl - 0.8;
                for c in [wx, -wx] {
                    let r = ((lx - c).powi(2) + (z - WHEEL_R).powi(2)).sqrt();
                    let t = fbox(r, -1.0, WHEEL_R + 0.09, fw);
                    acc.put_c(t, grey(0.008));
                }
                let dirt = 0.8 + 0.2 * smoothstep(0.3, 0.6, z);
                acc.m.albedo *= dirt;
            }
            0 => {
                let front = lx > 0.0;
                acc.put(fbox(z, -1.0, 0.48, fw), dark_plastic);
                if front {
                    let gr = frect(ly, z, -0.45, 0.45, 0.5, 0.72, fw);
                    let slats = fpulse(z, 0.035, 0.012, fw);
                    acc.put_c(gr, grey(0.015 + 0.12 * slats));
                    let hlight = frect(ly.abs(), z, 0.52, 0.8, 0.66, 0.84, fw);
                    let inner = frect(ly.abs(), z, 0.57, 0.68, 0.7, 0.8, fw);
                    acc.put(hlight, Mat { albedo: lerp3(grey(0.6), grey(0.95), inner), spec: 1.0, shininess: 100.0, refl: 0.4 });
                    let r = (ly * ly + (z - 0.61).powi(2)).sqrt();
                    acc.put_c(fbox(r, -1.0, 0.05, fw), grey(0.6));
                } else {
                    let tl = frect(ly.abs(), z, 0.5, 0.84, 0.68, 0.86, fw);
                    let inner = frect(ly.abs(), z, 0.55, 0.7, 0.72, 0.82, fw);
                    acc.put(tl, Mat { albedo: lerp3(V3::new(0.45, 0.01, 0.01), V3::new(0.8, 0.5, 0.3), inner * 0.5), spec: 0.9, shininess: 80.0, refl: 0.2 });
                    acc.put_c(fbox(z, 0.88, 0.895, fw) * fbox(ly.abs(), -1.0, 0.5, fw), acc.m.albedo * 0.35);
                }
                plate(car, &mut acc, ly * car.facing * if front { 1.0 } else { -1.0 }, z, fw);
            }
            _ => {
                // Hood / boot seams.
                let cab = car.cabin();
                let cx0 = (cab.min.x - car.x) * car.facing;
                let cx1 = (cab.max.x - car.x) * car.facing;
                let (cf, cb) = (cx0.max(cx1), cx0.min(cx1));
                let seam = fbox(lx, cf + 0.05, cf + 0.06, fw) + fbox(lx, cb - 0.06, cb - 0.05, fw);
                let base = acc.m.albedo;
                acc.put_c(seam.min(1.0), base * 0.3);
            }
        }
    } else {
        let cab = car.cabin();
        match axis {
            1 => {
                let cx0 = (cab.min.x - car.x) * car.facing;
                let cx1 = (cab.max.x - car.x) * car.facing;
                let (cf, cb) = (cx0.max(cx1), cx0.min(cx1));
                let win = frect(lx, z, cb + 0.14, cf - 0.1, car.body_top + 0.05, car.cabin_top - 0.05, fw);
                let mid = 0.5 * (cf + cb);
                let pillar = fbox(lx, mid - 0.045, mid + 0.045, fw);
                acc.put(win * (1.0 - pillar), car_glass(car, p, fw));
                acc.put_c(fbox(z, car.body_top, car.body_top + 0.03, fw), grey(0.05));
            }
            0 => {
                let hw = (cab.max.y - cab.min.y) / 2.0;
                let win = frect(ly, z, -hw + 0.08, hw - 0.08, car.body_top + 0.04, car.cabin_top - 0.06, fw);
                acc.put(win, car_glass(car, p, fw));
                let front = lx > 0.0;
                if front {
                    let wiper = fbox(z, car.body_top + 0.06, car.body_top + 0.08, fw) * fbox(ly, -0.6, 0.5, fw);
                    acc.put_c(wiper, grey(0.02));
                }
            }
            _ => {
                let rail = fbox(ly.abs(), (cab.max.y - cab.min.y) / 2.0 - 0.12, (cab.max.y - cab.min.y) / 2.0 - 0.08, fw);
                acc.put_c(rail, grey(0.04));
            }
        }
    }
    acc.m
}

/// Wheel: tyre tread on the side, rim with spokes on the caps.
pub fn wheel(car: &Car, cap: bool, wheel_x: f64, p: &V3, fw: f64) -> Mat {
    let dx = p.x - wheel_x;
    let dz = p.z - WHEEL_R;
    let r = (dx * dx + dz * dz).sqrt();
    let ang = dz.atan2(dx);
    if !cap {
        let tread = fpulse(ang * WHEEL_R, 0.035, 0.012, fw) * 0.5 + fpulse(p.y - car.y, 0.05, 0.015, fw) * 0.5;
        return Mat { albedo: grey(0.02 + 0.025 * tread), spec: 0.1, shininess: 8.0, refl: 0.0 };
    }
    if r > 0.245 {
        let letters = fpulse(ang * r, 0.03, 0.012, fw) * fbox(r, 0.27, 0.3, fw);
        return Mat { albedo: grey(0.025 + 0.03 * letters), spec: 0.1, shininess: 8.0, refl: 0.0 };
    }
    let metal = Mat { albedo: grey(0.45), spec: 0.9, shininess: 60.0, refl: 0.25 };
    let lip = fbox(r, 0.225, 0.245, fw);
    let spokes = (car.seed % 3 + 5) as f64;
    let a = (ang / std::f64::consts::TAU + 1.0) * spokes;
    let fw_a = fw / r.max(0.02) / std::f64::consts::TAU * spokes;
    let spoke = fpulse(a, 1.0, 0.42, fw_a) * fbox(r, 0.07, 0.23, fw);
    let hub = fbox(r, -1.0, 0.07, fw);
    let bolts = {
        let ab = (ang / std::f64::consts::TAU + 1.0) * 5.0;
        fpulse(ab, 1.0, 0.25, fw / 0.05 / std::f64::consts::TAU * 5.0) * fbox(r, 0.035, 0.055, fw)
    };
    let gap = Mat::diffuse(grey(0.05 + 0.08 * fpulse(r, 0.015, 0.006, fw)));
    let m = gap.blend(metal, (spoke + hub + lip).min(1.0));
    m.blend(Mat::diffuse(grey(0.1)), bolts)
}

// ---------------------------------------------------------------------------------
// Trees
// ---------------------------------------------------------------------------------

pub fn trunk(t: &Tree, p: &V3, fw: f64) -> Mat {
    let ang = (p.y - t.y).atan2(p.x - t.x);
    let u = ang * t.trunk_r;
    let ridges = fbm2(t.seed, u * 14.0, p.z * 2.5, 4, fw * 14.0);
    let fine = fbm2(t.seed ^ 1, u * 60.0, p.z * 20.0, 2, fw * 60.0);
    let g = 0.55 + 0.35 * ridges + 0.15 * fine;
    let moss = smoothstep(0.3, 0.6, fbm2(t.seed ^ 2, u * 4.0, p.z * 1.5, 2, fw * 4.0)) * 0.5;
    let c = lerp3(V3::new(0.11, 0.075, 0.05), V3::new(0.06, 0.09, 0.03), moss) * g.max(0.1);
    Mat::diffuse(c)
}

/// Foliage albedo and a perturbed shading normal.
pub fn foliage(t: &Tree, p: &V3, n: &V3, fw: f64) -> (Mat, V3) {
    let q = p - V3::from(t.crown_c);
    let n1 = fbm3(t.seed, q.x * 2.2, q.y * 2.2, q.z * 2.2, 4, fw * 2.2);
    let n2 = fbm3(t.seed ^ 1, q.x * 11.0, q.y * 11.0, q.z * 11.0, 3, fw * 11.0);
    let leaf = (0.5 + 0.6 * n1 + 0.35 * n2).clamp(0.0, 1.0);
    let mut c = lerp3(v(t.leaf_dark), v(t.leaf_light), leaf);
    // Holes and deep gaps between clumps.
    let gap = 1.0 - smoothstep(-0.45, -0.2, n1 + 0.3 * n2);
    c *= 1.0 - 0.75 * gap;
    let w = octave_weight(0.25, fw);
    let pert = V3::new(
        vnoise3(t.seed ^ 2, q.x * 4.0, q.y * 4.0, q.z * 4.0),
        vnoise3(t.seed ^ 3, q.x * 4.0, q.y * 4.0, q.z * 4.0),
        vnoise3(t.seed ^ 4, q.x * 4.0, q.y * 4.0, q.z * 4.0),
    );
    let ns = (n + pert * (0.9 * w)).normalize();
    (Mat { albedo: c, spec: 0.15, shininess: 12.0, refl: 0.0 }, ns)
}

// ---------------------------------------------------------------------------------
// Sky
// ---------------------------------------------------------------------------------

/// Sky radiance in direction `d` (unit). `fw` is the angular footprint (radians).
pub fn sky(l: &Lighting, seed: u64, d: &V3, fw: f64) -> V3 {
    let e = d.z.max(0.0);
    let mut c = lerp3(v(l.sky_horizon), v(l.sky_zenith), e.powf(0.55));
    if d.z > 0.01 {
        let k = 1.0 / (d.z + 0.06);
        let px = d.x * k * 0.9;
        let py = d.y * k * 0.9;
        let fwp = fw * k * k * 0.9;
        let n = fbm2(seed ^ 0x5c5c, px, py, 6, fwp);
        let n2 = fbm2(seed ^ 0x5d5d, px * 3.0, py * 3.0, 3, fwp * 3.0);
        let dens = smoothstep(1.0 - l.cloud_cover - 0.15, 1.0 - l.cloud_cover + 0.35, 0.5 + 0.5 * n + 0.1 * n2);
        let s = V3::from(l.sun_dir);
        let lit = 0.8 + 0.3 * n2 + 0.2 * d.dot(&s).max(0.0);
        let cloud = v(l.cloud_colour) * lit * (0.85 + 0.15 * e);
        c = lerp3(c, cloud, dens * smoothstep(0.01, 0.12, d.z));
    }
    let s = V3::from(l.sun_dir);
    let cs = d.dot(&s).max(0.0);
    c += v(l.sun_colour) * (0.05 * cs.powi(8) + 2.0 * smoothstep(0.9995, 0.9998, cs));
    c
}
