//! Linear RGB colours in [0, 1] and the few operations packaging and totes need.

use rand::Rng;

pub type Rgb = [f32; 3];

pub fn hsv(h: f32, s: f32, v: f32) -> Rgb {
    let h = h.rem_euclid(1.0) * 6.0;
    let c = v * s;
    let x = c * (1.0 - ((h % 2.0) - 1.0).abs());
    let m = v - c;
    let (r, g, b) = match h as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    [r + m, g + m, b + m]
}

pub fn to_hsv(c: Rgb) -> (f32, f32, f32) {
    let max = c[0].max(c[1]).max(c[2]);
    let min = c[0].min(c[1]).min(c[2]);
    let d = max - min;
    let h = if d <= 1e-6 {
        0.0
    } else if max == c[0] {
        ((c[1] - c[2]) / d).rem_euclid(6.0) / 6.0
    } else if max == c[1] {
        ((c[2] - c[0]) / d + 2.0) / 6.0
    } else {
        ((c[0] - c[1]) / d + 4.0) / 6.0
    };
    let s = if max <= 1e-6 { 0.0 } else { d / max };
    (h, s, max)
}

/// Rotates the hue by `dh` turns, keeping saturation and value (a recoloured variant of a package).
pub fn hue_shift(c: Rgb, dh: f32) -> Rgb {
    let (h, s, v) = to_hsv(c);
    hsv(h + dh, s, v)
}

#[inline]
pub fn mix(a: Rgb, b: Rgb, t: f32) -> Rgb {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

#[inline]
pub fn scale(c: Rgb, k: f32) -> Rgb {
    [c[0] * k, c[1] * k, c[2] * k]
}

#[inline]
pub fn luma(c: Rgb) -> f32 {
    0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]
}

#[inline]
pub fn to_u8(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
}

/// A colour as printed on packaging: mostly saturated brand colours, sometimes white, black or kraft.
pub fn packaging<R: Rng>(rng: &mut R) -> Rgb {
    match rng.random_range(0..10) {
        0 => {
            let v = rng.random_range(0.88..0.98);
            [v, v, v * rng.random_range(0.95..1.0)]
        }
        1 => {
            let v = rng.random_range(0.05..0.2);
            [v, v, v]
        }
        2 => hsv(
            rng.random_range(0.07..0.11),
            rng.random_range(0.35..0.6),
            rng.random_range(0.55..0.8),
        ),
        3 => hsv(
            rng.random::<f32>(),
            rng.random_range(0.15..0.4),
            rng.random_range(0.75..0.95),
        ),
        _ => hsv(
            rng.random::<f32>(),
            rng.random_range(0.55..1.0),
            rng.random_range(0.45..0.95),
        ),
    }
}

/// A colour that reads against `bg`: dark on light backgrounds, light on dark, or a brand colour.
pub fn contrasting<R: Rng>(rng: &mut R, bg: Rgb) -> Rgb {
    let l = luma(bg);
    for _ in 0..8 {
        let c = packaging(rng);
        if (luma(c) - l).abs() > 0.3 {
            return c;
        }
    }
    if l > 0.5 {
        [0.05, 0.05, 0.08]
    } else {
        [0.95, 0.95, 0.95]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hsv_round_trips_and_hue_shift_keeps_value() {
        for c in [
            [0.9, 0.2, 0.1],
            [0.1, 0.5, 0.8],
            [0.3, 0.3, 0.3],
            [0.2, 0.9, 0.4],
        ] {
            let (h, s, v) = to_hsv(c);
            let back = hsv(h, s, v);
            for k in 0..3 {
                assert!((back[k] - c[k]).abs() < 1e-4, "{c:?} -> {back:?}");
            }
            let shifted = hue_shift(c, 0.5);
            assert!((to_hsv(shifted).2 - v).abs() < 1e-4);
        }
        assert!((hue_shift([0.9, 0.1, 0.1], 1.0 / 3.0)[1] - 0.9).abs() < 1e-4);
    }
}
