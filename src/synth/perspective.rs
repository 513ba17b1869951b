//! Camera tilt: a homography that moves the image corners by a few percent, applied to the rendered
//! canvas before the sensor (blur, noise, JPEG). Colour is sampled bilinearly and the owner map by
//! nearest neighbour at the same point, so every instance mask stays exactly the pixels its item
//! covers in the tilted image.

use rand::Rng;

use super::color;
use super::render::{Canvas, NO_OWNER};

/// Maps output pixel coordinates to source coordinates (row-major 3x3, h[8] = 1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Homography(pub [f64; 9]);

impl Homography {
    pub const IDENTITY: Homography = Homography([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);

    /// The homography taking each `from[i]` to `to[i]` (four points, no three collinear).
    pub fn from_points(from: [[f64; 2]; 4], to: [[f64; 2]; 4]) -> Option<Self> {
        // Eight equations in h0..h7: u = (h0 x + h1 y + h2) / (h6 x + h7 y + 1), v likewise.
        let mut a = [[0.0f64; 9]; 8];
        for i in 0..4 {
            let ([x, y], [u, v]) = (from[i], to[i]);
            a[2 * i] = [x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y, u];
            a[2 * i + 1] = [0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y, v];
        }
        // Gauss-Jordan with partial pivoting on the augmented 8x9 system.
        for col in 0..8 {
            let p = (col..8).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
            if a[p][col].abs() < 1e-12 {
                return None;
            }
            a.swap(col, p);
            let d = a[col][col];
            for v in a[col].iter_mut().skip(col) {
                *v /= d;
            }
            let pivot = a[col];
            for (r, row) in a.iter_mut().enumerate() {
                if r != col {
                    let f = row[col];
                    for (x, p) in row.iter_mut().zip(pivot).skip(col) {
                        *x -= f * p;
                    }
                }
            }
        }
        let mut h = [0.0; 9];
        for (i, row) in a.iter().enumerate() {
            h[i] = row[8];
        }
        h[8] = 1.0;
        Some(Homography(h))
    }

    #[inline]
    pub fn apply(&self, x: f64, y: f64) -> (f64, f64) {
        let h = &self.0;
        let d = h[6] * x + h[7] * y + h[8];
        (
            (h[0] * x + h[1] * y + h[2]) / d,
            (h[3] * x + h[4] * y + h[5]) / d,
        )
    }

    /// A random tilt of a `w`x`h` view: each corner moves by up to `strength` of the image size,
    /// as when the camera is not square to the tote floor.
    pub fn random_tilt<R: Rng>(rng: &mut R, w: usize, h: usize, strength: f64) -> Self {
        let (wf, hf) = (w as f64, h as f64);
        let corners = [[0.0, 0.0], [wf, 0.0], [wf, hf], [0.0, hf]];
        // A tilt pulls one side's corners in together (keystone), plus a little independent jitter.
        let kx = rng.random_range(-strength..strength);
        let ky = rng.random_range(-strength..strength);
        let mut src = corners;
        for (i, c) in src.iter_mut().enumerate() {
            let (sx, sy) = (
                if i == 0 || i == 3 { -1.0 } else { 1.0 },
                if i < 2 { -1.0 } else { 1.0 },
            );
            let jx = rng.random_range(-0.3..0.3) * strength;
            let jy = rng.random_range(-0.3..0.3) * strength;
            // Output corner i shows source point c: moving it outward zooms that side in.
            c[0] += (kx * sy + jx) * wf * sx * 0.5;
            c[1] += (ky * sx + jy) * hf * sy * 0.5;
        }
        Self::from_points(corners, src).unwrap_or(Self::IDENTITY)
    }
}

/// How much larger an area looks after the warp, on average: the image over the source quad.
pub fn area_ratio(hm: &Homography, w: usize, h: usize) -> f64 {
    let (wf, hf) = (w as f64, h as f64);
    let q = [(0.0, 0.0), (wf, 0.0), (wf, hf), (0.0, hf)].map(|(x, y)| hm.apply(x, y));
    let mut a = 0.0;
    for i in 0..4 {
        let (p, n) = (q[i], q[(i + 1) % 4]);
        a += p.0 * n.1 - n.0 * p.1;
    }
    let a = a.abs() / 2.0;
    if a > 0.0 {
        wf * hf / a
    } else {
        1.0
    }
}

/// The canvas seen through `hm` (output -> source). Pixels whose source falls outside keep the
/// nearest edge colour and no owner.
pub fn warp(canvas: &Canvas, hm: &Homography) -> Canvas {
    let (w, h) = (canvas.w, canvas.h);
    let mut out = Canvas::new(w, h, [0.0; 3]);
    for y in 0..h {
        for x in 0..w {
            let (sx, sy) = hm.apply(x as f64 + 0.5, y as f64 + 0.5);
            let (fx, fy) = (sx as f32 - 0.5, sy as f32 - 0.5);
            let x0 = fx.floor().clamp(0.0, (w - 1) as f32) as usize;
            let y0 = fy.floor().clamp(0.0, (h - 1) as f32) as usize;
            let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
            let (tx, ty) = (
                (fx - x0 as f32).clamp(0.0, 1.0),
                (fy - y0 as f32).clamp(0.0, 1.0),
            );
            let top = color::mix(canvas.rgb[y0 * w + x0], canvas.rgb[y0 * w + x1], tx);
            let bottom = color::mix(canvas.rgb[y1 * w + x0], canvas.rgb[y1 * w + x1], tx);
            out.rgb[y * w + x] = color::mix(top, bottom, ty);
            let inside = sx >= 0.0 && sy >= 0.0 && sx < w as f64 && sy < h as f64;
            out.owner[y * w + x] = if inside {
                canvas.owner[sy as usize * w + sx as usize]
            } else {
                NO_OWNER
            };
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{rngs::SmallRng, SeedableRng};

    #[test]
    fn from_points_maps_the_four_points_and_identity_is_identity() {
        let from = [[0.0, 0.0], [10.0, 0.0], [10.0, 8.0], [0.0, 8.0]];
        let to = [[1.0, 0.5], [9.0, -0.5], [10.5, 8.5], [-0.5, 7.0]];
        let hm = Homography::from_points(from, to).unwrap();
        for i in 0..4 {
            let (u, v) = hm.apply(from[i][0], from[i][1]);
            assert!((u - to[i][0]).abs() < 1e-9 && (v - to[i][1]).abs() < 1e-9);
        }
        let id = Homography::from_points(from, from).unwrap();
        for (a, b) in id.0.iter().zip(Homography::IDENTITY.0) {
            assert!((a - b).abs() < 1e-12);
        }
        assert!(Homography::from_points(from, [[0.0, 0.0]; 4]).is_none());
    }

    #[test]
    fn warp_moves_colour_and_owner_together() {
        let (w, h) = (64, 48);
        let mut c = Canvas::new(w, h, [0.2; 3]);
        for y in 10..30 {
            for x in 20..40 {
                c.rgb[y * w + x] = [1.0, 0.0, 0.0];
                c.owner[y * w + x] = 3;
            }
        }
        let hm = Homography::random_tilt(&mut SmallRng::seed_from_u64(5), w, h, 0.12);
        assert_ne!(hm, Homography::IDENTITY);
        let out = warp(&c, &hm);
        let owned = out.owner.iter().filter(|&&o| o == 3).count();
        assert!(owned > 200 && owned < 800, "{owned}");
        // Every owned pixel is red inside, and every clearly red pixel is owned: the mask is exact
        // up to the anti-aliased rim.
        for i in 0..w * h {
            if out.rgb[i][0] > 0.99 && out.rgb[i][1] < 0.01 {
                assert_eq!(out.owner[i], 3);
            }
            if out.owner[i] == 3 {
                assert!(out.rgb[i][0] > 0.5);
            }
        }
        // The identity changes nothing.
        let same = warp(&c, &Homography::IDENTITY);
        assert_eq!(same.owner, c.owner);
        assert!(same.rgb.iter().zip(&c.rgb).all(|(a, b)| a == b));
    }
}
