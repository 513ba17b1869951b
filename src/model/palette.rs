//! Colour distances between pixels or cells and a SKU's palette (the colours of its patches), in RGB
//! and in chromaticity (r, g, b over their sum: a darker light keeps it, another hue does not). Every
//! palette comparison uses these: colour match on the scene's cells (batched, as tensors), the
//! refinement head's per-cell inputs and the colour re-scoring (scalar loops over the same formula).

use candle_core::{Result, Tensor, D};

/// Keeps chromaticity of near-black cells finite and damps their noise.
pub const CHROMA_EPS: f64 = 0.03;

/// `[.., 3]` colours -> chromaticities `[.., 3]`.
pub fn chroma(c: &Tensor) -> Result<Tensor> {
    let s = (c.sum_keepdim(D::Minus1)? + CHROMA_EPS)?;
    c.broadcast_div(&s)
}

/// One 0..1 RGB colour -> its chromaticity, as [`chroma`].
pub fn chroma_rgb(c: &[f32]) -> [f32; 3] {
    let s = c[0] + c[1] + c[2] + CHROMA_EPS as f32;
    [c[0] / s, c[1] / s, c[2] / s]
}

/// Squared distances `[T, P]` between rows of `a` `[T, 3]` and `b` `[P, 3]`.
pub fn sq_dist(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let aa = a.sqr()?.sum_keepdim(1)?;
    let bb = b.sqr()?.sum_keepdim(1)?.t()?;
    let ab = a.matmul(&b.t()?)?;
    (aa.broadcast_add(&bb)? - (ab * 2.0)?)?.relu()
}

/// Squared distance of two colours, summed in channel order (every scalar comparison rounds alike).
#[inline(always)]
pub fn sq_dist3(a: [f32; 3], b: [f32; 3]) -> f32 {
    (a[0] - b[0]) * (a[0] - b[0]) + (a[1] - b[1]) * (a[1] - b[1]) + (a[2] - b[2]) * (a[2] - b[2])
}

/// Distances per point from [`nearest_distances`]: in RGB, in chromaticity.
pub const DISTANCES: usize = 2;

/// Per point (rows of 0..1 RGB), the distance to the nearest palette colour in RGB and in
/// chromaticity, `DISTANCES` values per point, point-major; 1 everywhere without a palette.
pub fn nearest_distances(rgb: &[f32], palette: &[f32]) -> Vec<f32> {
    use rayon::prelude::*;
    /// Palette colours per step: the inner loop runs over 8 at once, so it vectorises.
    const LANES: usize = 8;
    let chroma = chroma_rgb;
    let n = rgb.len() / 3;
    if palette.len() < 3 {
        // No palette: as far as colours get.
        return vec![1.0; n * DISTANCES];
    }
    // Palette as six padded columns (RGB, chromaticity); padding is far from every colour.
    let len = (palette.len() / 3).div_ceil(LANES) * LANES;
    let mut cols = vec![vec![1e18f32; len]; 6];
    for (j, c) in palette.chunks_exact(3).enumerate() {
        let q = chroma(c);
        for k in 0..3 {
            cols[k][j] = c[k];
            cols[3 + k][j] = q[k];
        }
    }
    let lanes = |v: &[f32], k: usize| -> [f32; LANES] {
        v[k..k + LANES].try_into().expect("padded to whole lanes")
    };
    let mut out = vec![0f32; n * DISTANCES];
    out.par_chunks_mut(DISTANCES * 256)
        .zip(rgb.par_chunks(3 * 256))
        .for_each(|(dst, src)| {
            for (o, c) in dst.chunks_mut(DISTANCES).zip(src.chunks_exact(3)) {
                let q = chroma(c);
                let (mut m_rgb, mut m_chroma) = ([f32::INFINITY; LANES], [f32::INFINITY; LANES]);
                for k in (0..len).step_by(LANES) {
                    let (r, g, b) = (lanes(&cols[0], k), lanes(&cols[1], k), lanes(&cols[2], k));
                    let (cr, cg, cb) = (lanes(&cols[3], k), lanes(&cols[4], k), lanes(&cols[5], k));
                    for l in 0..LANES {
                        let d = sq_dist3([r[l], g[l], b[l]], [c[0], c[1], c[2]]);
                        if d < m_rgb[l] {
                            m_rgb[l] = d;
                        }
                        let d = sq_dist3([cr[l], cg[l], cb[l]], q);
                        if d < m_chroma[l] {
                            m_chroma[l] = d;
                        }
                    }
                }
                let min = |m: [f32; LANES]| m.into_iter().fold(f32::INFINITY, f32::min);
                o[0] = min(m_rgb).sqrt();
                o[1] = min(m_chroma).sqrt();
            }
        });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_distances_are_nearest_colour_distances() {
        let palette = [0.8, 0.2, 0.1, 0.9, 0.9, 0.9];
        // The palette's red, the same red in darker light, green.
        let rgb = [0.8, 0.2, 0.1, 0.4, 0.1, 0.05, 0.2, 0.8, 0.1];
        let f = nearest_distances(&rgb, &palette);
        assert_eq!(f.len(), 3 * DISTANCES);
        assert!(f[0] < 1e-6 && f[1] < 1e-6, "{f:?}");
        // Darker red: far in RGB, near in chromaticity; green: far in both.
        assert!(f[2] > 0.3 && f[3] < 0.03, "{f:?}");
        assert!(f[4] > 0.5 && f[5] > 0.3, "{f:?}");
        // No palette: everything is far.
        assert_eq!(nearest_distances(&rgb[..3], &[]), vec![1.0, 1.0]);
    }

    #[test]
    fn nearest_distances_equal_a_scalar_loop() {
        // 37 colours: not a whole number of lanes.
        let mut x = 0.37f32;
        let mut next = || {
            x = (x * 997.0 + 0.123).fract();
            x
        };
        let palette: Vec<f32> = (0..37 * 3).map(|_| next()).collect();
        let rgb: Vec<f32> = (0..600 * 3).map(|_| next()).collect();
        let eps = CHROMA_EPS as f32;
        let chroma = |c: &[f32]| {
            let s = c[0] + c[1] + c[2] + eps;
            [c[0] / s, c[1] / s, c[2] / s]
        };
        let d2 =
            |a: &[f32], b: &[f32]| -> f32 { (0..3).map(|k| (a[k] - b[k]) * (a[k] - b[k])).sum() };
        let got = nearest_distances(&rgb, &palette);
        for (i, c) in rgb.chunks_exact(3).enumerate() {
            let q = chroma(c);
            let (mut a, mut b) = (f32::INFINITY, f32::INFINITY);
            for p in palette.chunks_exact(3) {
                a = a.min(d2(p, c));
                b = b.min(d2(&chroma(p), &q));
            }
            assert!((got[2 * i] - a.sqrt()).abs() < 1e-6, "pixel {i}");
            assert!((got[2 * i + 1] - b.sqrt()).abs() < 1e-6, "pixel {i}");
        }
    }
}
