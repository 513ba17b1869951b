//! Hash-based lattice value noise: deterministic textures (paper fibre, wood grain, wrinkles, plastic
//! grain) without drawing from the scene's RNG once per pixel.

/// A hash of an integer lattice point into [0, 1).
#[inline]
pub fn hash2(x: i32, y: i32, seed: u32) -> f32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ seed.wrapping_mul(0xcb1a_b31f).wrapping_add(0x9e37_79b9);
    h ^= h >> 13;
    h = h.wrapping_mul(0x5bd1_e995);
    h ^= h >> 15;
    (h & 0x00ff_ffff) as f32 / 16_777_216.0
}

#[inline]
fn smooth(t: f32) -> f32 {
    t * t * (3.0 - 2.0 * t)
}

/// Smoothly interpolated value noise in [0, 1) with unit lattice spacing.
#[inline]
pub fn value(x: f32, y: f32, seed: u32) -> f32 {
    let (fx, fy) = (x.floor(), y.floor());
    let (ix, iy) = (fx as i32, fy as i32);
    let (tx, ty) = (smooth(x - fx), smooth(y - fy));
    let a = hash2(ix, iy, seed);
    let b = hash2(ix + 1, iy, seed);
    let c = hash2(ix, iy + 1, seed);
    let d = hash2(ix + 1, iy + 1, seed);
    let top = a + (b - a) * tx;
    let bottom = c + (d - c) * tx;
    top + (bottom - top) * ty
}

/// Fractal noise: `octaves` layers of value noise, each twice as fine and half as strong, in [0, 1).
#[derive(Debug, Clone, Copy)]
pub struct Fbm {
    pub seed: u32,
    /// Lattice cells per pixel of the coarsest octave (e.g. 1/32 for blobs of ~32 px).
    pub frequency: f32,
    pub octaves: u32,
}

impl Fbm {
    pub fn at(&self, x: f32, y: f32) -> f32 {
        let (mut sum, mut norm, mut amp, mut f) = (0.0, 0.0, 1.0, self.frequency);
        for o in 0..self.octaves {
            sum += amp * value(x * f, y * f, self.seed.wrapping_add(o * 7919));
            norm += amp;
            amp *= 0.5;
            f *= 2.0;
        }
        sum / norm
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn value_noise_is_bounded_deterministic_and_continuous() {
        let n = Fbm {
            seed: 3,
            frequency: 0.1,
            octaves: 3,
        };
        for i in 0..200 {
            let (x, y) = (i as f32 * 0.37, i as f32 * 0.91);
            let v = n.at(x, y);
            assert!((0.0..1.0).contains(&v));
            assert_eq!(v, n.at(x, y));
            assert!((v - n.at(x + 0.01, y)).abs() < 0.05);
        }
        assert_ne!(value(0.5, 0.5, 1), value(0.5, 0.5, 2));
    }
}
