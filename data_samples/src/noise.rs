//! Seeded hashing, value noise, fBm and analytically box-filtered patterns.
//!
//! Every texture function takes a footprint `fw` (the size of the surface patch one
//! sample covers, in the same units as the coordinates) so that detail finer than a
//! sample fades to its mean instead of aliasing.

#[inline]
pub fn mix64(mut x: u64) -> u64 {
    x ^= x >> 30;
    x = x.wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x ^= x >> 27;
    x = x.wrapping_mul(0x94d0_49bb_1331_11eb);
    x ^ (x >> 31)
}

/// Hash of a seed and three lattice coordinates.
#[inline]
pub fn hash3(seed: u64, a: i64, b: i64, c: i64) -> u64 {
    let x = mix64(seed)
        ^ (a as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
        ^ (b as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f).rotate_left(21)
        ^ (c as u64).wrapping_mul(0x1656_67b1_9e37_79f9).rotate_left(42);
    mix64(x)
}

/// Floor without a libm call (the baseline x86-64 target has no `roundsd`).
#[inline]
pub fn ffloor(x: f64) -> f64 {
    let i = x as i64 as f64;
    if i > x {
        i - 1.0
    } else {
        i
    }
}

/// Uniform value in [0, 1) from a hash.
#[inline]
pub fn h01(seed: u64, a: i64, b: i64, c: i64) -> f64 {
    (hash3(seed, a, b, c) >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Lattice value in [0, 1) for a pre-mixed seed.
#[inline]
fn lattice(ms: u64, a: i64, b: i64, c: i64) -> f64 {
    let x = ms
        ^ (a as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
        ^ (b as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f).rotate_left(21)
        ^ (c as u64).wrapping_mul(0x1656_67b1_9e37_79f9).rotate_left(42);
    (mix64(x) >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

#[inline]
fn fade(t: f64) -> f64 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

#[inline]
fn lerp(a: f64, b: f64, t: f64) -> f64 {
    a + (b - a) * t
}

/// Signed 2D value noise in [-1, 1], wavelength 1.
pub fn vnoise2(seed: u64, x: f64, y: f64) -> f64 {
    let xf = ffloor(x);
    let yf = ffloor(y);
    let (ix, iy) = (xf as i64, yf as i64);
    let (tx, ty) = (fade(x - xf), fade(y - yf));
    let ms = mix64(seed);
    let c = |dx: i64, dy: i64| lattice(ms, ix + dx, iy + dy, 0);
    let (v00, v10, v01, v11) = (c(0, 0), c(1, 0), c(0, 1), c(1, 1));
    2.0 * lerp(lerp(v00, v10, tx), lerp(v01, v11, tx), ty) - 1.0
}

/// Signed 3D value noise in [-1, 1], wavelength 1.
pub fn vnoise3(seed: u64, x: f64, y: f64, z: f64) -> f64 {
    let (xf, yf, zf) = (ffloor(x), ffloor(y), ffloor(z));
    let (ix, iy, iz) = (xf as i64, yf as i64, zf as i64);
    let (tx, ty, tz) = (fade(x - xf), fade(y - yf), fade(z - zf));
    let ms = mix64(seed);
    let c = |dx: i64, dy: i64, dz: i64| lattice(ms, ix + dx, iy + dy, iz + dz);
    let x00 = lerp(c(0, 0, 0), c(1, 0, 0), tx);
    let x10 = lerp(c(0, 1, 0), c(1, 1, 0), tx);
    let x01 = lerp(c(0, 0, 1), c(1, 0, 1), tx);
    let x11 = lerp(c(0, 1, 1), c(1, 1, 1), tx);
    2.0 * lerp(lerp(x00, x10, ty), lerp(x01, x11, ty), tz) - 1.0
}

/// Weight of an octave of wavelength `wl` for a footprint `fw`: 1 when the
/// wavelength spans several footprints, fading to 0 when it is under two.
#[inline]
pub fn octave_weight(wl: f64, fw: f64) -> f64 {
    ((wl / fw.max(1e-12) - 2.0) * 0.5).clamp(0.0, 1.0)
}

/// Footprint-aware 2D fBm, roughly in [-1, 1]. `fw` in noise units.
pub fn fbm2(seed: u64, x: f64, y: f64, octaves: u32, fw: f64) -> f64 {
    let (mut sum, mut amp, mut freq) = (0.0, 0.5, 1.0);
    for o in 0..octaves {
        let w = octave_weight(1.0 / freq, fw);
        if w <= 0.0 {
            break;
        }
        sum += amp * w * vnoise2(seed.wrapping_add(o as u64 * 7919), x * freq + 17.3 * o as f64, y * freq);
        amp *= 0.5;
        freq *= 2.03;
    }
    sum * 1.6
}

/// Footprint-aware 3D fBm, roughly in [-1, 1]. `fw` in noise units.
pub fn fbm3(seed: u64, x: f64, y: f64, z: f64, octaves: u32, fw: f64) -> f64 {
    let (mut sum, mut amp, mut freq) = (0.0, 0.5, 1.0);
    for o in 0..octaves {
        let w = octave_weight(1.0 / freq, fw);
        if w <= 0.0 {
            break;
        }
        sum += amp
            * w
            * vnoise3(seed.wrapping_add(o as u64 * 7919), x * freq + 11.1 * o as f64, y * freq, z * freq);
        amp *= 0.5;
        freq *= 2.03;
    }
    sum * 1.6
}

/// Thin crack network along the zero set of a value-noise field: 1 on a crack, 0 off.
/// `width` and `fw` in noise units; a wide footprint spreads the crack thinner.
pub fn cracks2(seed: u64, x: f64, y: f64, width: f64, fw: f64) -> f64 {
    let n = vnoise2(seed, x, y) + 0.35 * vnoise2(seed ^ 0xabc, x * 2.7, y * 2.7);
    let w = width.max(fw);
    let strength = (width / w) * octave_weight(1.0, fw * 0.5);
    if strength <= 0.0 {
        return 0.0;
    }
    let d = n.abs() / w;
    (1.0 - smoothstep(0.0, 1.0, d)) * strength
}

#[inline]
pub fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

#[inline]
fn pulse_integral(x: f64, period: f64, width: f64) -> f64 {
    let k = ffloor(x / period);
    k * width + (x - k * period).min(width)
}

/// Box-filtered pulse train: fraction of [x - fw/2, x + fw/2] covered by the pulses
/// [k*period, k*period + width).
#[inline]
pub fn fpulse(x: f64, period: f64, width: f64, fw: f64) -> f64 {
    if fw < 1e-6 * period {
        return if x.rem_euclid(period) < width { 1.0 } else { 0.0 };
    }
    let fw = fw.min(period * 64.0);
    ((pulse_integral(x + 0.5 * fw, period, width) - pulse_integral(x - 0.5 * fw, period, width)) / fw)
        .clamp(0.0, 1.0)
}

/// Box-filtered indicator of the interval [a, b].
#[inline]
pub fn fbox(x: f64, a: f64, b: f64, fw: f64) -> f64 {
    let h = 0.5 * fw.max(1e-9);
    (((x + h).min(b) - (x - h).max(a)) / (2.0 * h)).clamp(0.0, 1.0)
}

/// Box-filtered indicator of a rectangle.
#[inline]
pub fn frect(u: f64, v: f64, u0: f64, u1: f64, v0: f64, v1: f64, fw: f64) -> f64 {
    if u < u0 - fw || u > u1 + fw || v < v0 - fw || v > v1 + fw {
        return 0.0;
    }
    fbox(u, u0, u1, fw) * fbox(v, v0, v1, fw)
}

/// 5x7 bitmap font (rows top to bottom, 5 bits, MSB = leftmost) for A-Z then 0-9.
const FONT: [[u8; 7]; 36] = [
    [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
    [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
    [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
    [0x1E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x1E],
    [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
    [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
    [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
    [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
    [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
    [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
    [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
    [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
    [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
    [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
    [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
    [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
    [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
    [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
    [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
    [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
    [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
    [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
    [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
    [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
    [0x11, 0x11, 0x0A, 0x04, 0x04, 0x04, 0x04],
    [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
    [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
    [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
    [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
    [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
    [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
    [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
    [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
    [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
    [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
    [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
];

/// Coverage of a line of text at (x, y), y measured downwards from the top of the line,
/// both in glyph-pixel units (a glyph is 5x7 pixels in a 6-pixel advance).
/// `glyph_of(i)` gives the font index of character i (None past the end / for a space).
/// `fw` is the footprint in glyph pixels.
pub fn text_coverage(x: f64, y: f64, n_chars: usize, glyph_of: impl Fn(usize) -> Option<usize>, fw: f64) -> f64 {
    if x < 0.0 || !(0.0..7.0).contains(&y) || x >= 6.0 * n_chars as f64 {
        return 0.0;
    }
    let ci = (x / 6.0) as usize;
    let Some(g) = glyph_of(ci) else { return 0.0 };
    let gx = x - 6.0 * ci as f64;
    if gx >= 5.0 {
        return 0.0;
    }
    // Too small to resolve: the glyph's mean ink.
    let fade = octave_weight(2.0, fw);
    let bit = FONT[g % FONT.len()][y as usize] >> (4 - gx as usize) & 1;
    fade * bit as f64 + (1.0 - fade) * 0.45
}

pub const FONT_LETTERS: usize = 26;
pub const FONT_DIGIT0: usize = 26;
