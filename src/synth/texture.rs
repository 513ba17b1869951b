//! Packaging artwork: an RGB float image sampled bilinearly by the renderer, drawn procedurally (bands,
//! gradients, stripes, blocky "text" lines, logos, barcodes) over a plain, gradient or photo background.

use image::RgbImage;
use rand::Rng;

use super::color::{self, Rgb};
use super::noise::Fbm;

#[derive(Debug, Clone)]
pub struct Texture {
    pub w: usize,
    pub h: usize,
    data: Vec<Rgb>,
}

impl Texture {
    pub fn filled(w: usize, h: usize, c: Rgb) -> Self {
        Self {
            w: w.max(1),
            h: h.max(1),
            data: vec![c; w.max(1) * h.max(1)],
        }
    }

    pub fn from_image(img: &RgbImage) -> Self {
        let data = img
            .pixels()
            .map(|p| {
                [
                    p[0] as f32 / 255.0,
                    p[1] as f32 / 255.0,
                    p[2] as f32 / 255.0,
                ]
            })
            .collect();
        Self {
            w: img.width() as usize,
            h: img.height() as usize,
            data,
        }
    }

    #[inline]
    pub fn get(&self, x: usize, y: usize) -> Rgb {
        self.data[y * self.w + x]
    }

    #[inline]
    fn put(&mut self, x: usize, y: usize, c: Rgb, alpha: f32) {
        self.blend(x, y, c, alpha);
    }

    /// Mixes `c` into texel (x, y) with opacity `alpha`.
    #[inline]
    pub(super) fn blend(&mut self, x: usize, y: usize, c: Rgb, alpha: f32) {
        let p = &mut self.data[y * self.w + x];
        *p = color::mix(*p, c, alpha);
    }

    /// Bilinear sample at normalised coordinates, clamped to the edge.
    #[inline]
    pub fn sample(&self, u: f32, v: f32) -> Rgb {
        let x = (u.clamp(0.0, 1.0) * (self.w - 1) as f32).max(0.0);
        let y = (v.clamp(0.0, 1.0) * (self.h - 1) as f32).max(0.0);
        let (x0, y0) = (x as usize, y as usize);
        let (x1, y1) = ((x0 + 1).min(self.w - 1), (y0 + 1).min(self.h - 1));
        let (tx, ty) = (x - x0 as f32, y - y0 as f32);
        let top = color::mix(self.get(x0, y0), self.get(x1, y0), tx);
        let bottom = color::mix(self.get(x0, y1), self.get(x1, y1), tx);
        color::mix(top, bottom, ty)
    }

    pub fn mean(&self) -> Rgb {
        let mut s = [0.0f64; 3];
        for c in &self.data {
            for k in 0..3 {
                s[k] += c[k] as f64;
            }
        }
        let n = self.data.len() as f64;
        [(s[0] / n) as f32, (s[1] / n) as f32, (s[2] / n) as f32]
    }

    /// The most common colour (a 6-level-per-channel histogram's fullest bin, averaged): a printed
    /// face's background, which the mean would mix with the print.
    pub fn dominant(&self) -> Rgb {
        const L: usize = 6;
        let bin = |c: &Rgb| {
            c.iter().fold(0, |b, &v| {
                b * L + ((v.clamp(0.0, 1.0) * L as f32) as usize).min(L - 1)
            })
        };
        let mut count = vec![0usize; L * L * L];
        let mut sum = vec![[0.0f64; 3]; L * L * L];
        for c in &self.data {
            let b = bin(c);
            count[b] += 1;
            for k in 0..3 {
                sum[b][k] += c[k] as f64;
            }
        }
        let (b, &n) = count
            .iter()
            .enumerate()
            .max_by_key(|&(_, n)| *n)
            .unwrap_or((0, &0));
        if n == 0 {
            return [0.0; 3];
        }
        let n = n as f64;
        [
            (sum[b][0] / n) as f32,
            (sum[b][1] / n) as f32,
            (sum[b][2] / n) as f32,
        ]
    }

    /// The same artwork in other colours: the hard negative of a look-alike SKU.
    pub fn hue_shifted(&self, dh: f32) -> Self {
        Self {
            w: self.w,
            h: self.h,
            data: self.data.iter().map(|&c| color::hue_shift(c, dh)).collect(),
        }
    }

    /// A `w`x`h` crop of a random window of `src` (at least half its size), resampled.
    pub fn crop_of<R: Rng>(src: &Texture, w: usize, h: usize, rng: &mut R) -> Self {
        let fw = rng.random_range(0.5..1.0f32);
        let fh = (fw * (h as f32 / w as f32) * (src.w as f32 / src.h as f32)).min(1.0);
        let (u0, v0) = (
            rng.random_range(0.0..=1.0 - fw),
            rng.random_range(0.0..=1.0 - fh),
        );
        let mut t = Self::filled(w, h, [0.0; 3]);
        for y in 0..h {
            for x in 0..w {
                let c = src.sample(u0 + fw * x as f32 / w as f32, v0 + fh * y as f32 / h as f32);
                t.data[y * w + x] = c;
            }
        }
        t
    }

    pub(super) fn fill_rect(&mut self, x0: f32, y0: f32, x1: f32, y1: f32, c: Rgb, alpha: f32) {
        let xa = x0.max(0.0) as usize;
        let ya = y0.max(0.0) as usize;
        let xb = (x1.min(self.w as f32).max(0.0)) as usize;
        let yb = (y1.min(self.h as f32).max(0.0)) as usize;
        for y in ya..yb {
            for x in xa..xb {
                self.put(x, y, c, alpha);
            }
        }
    }

    /// Fills pixels where `inside(x, y)` (pixel centres) within a bounding box.
    pub(super) fn fill_where(&mut self, bbox: [f32; 4], c: Rgb, inside: impl Fn(f32, f32) -> bool) {
        let xa = bbox[0].max(0.0) as usize;
        let ya = bbox[1].max(0.0) as usize;
        let xb = (bbox[2].min(self.w as f32).max(0.0)) as usize;
        let yb = (bbox[3].min(self.h as f32).max(0.0)) as usize;
        for y in ya..yb {
            for x in xa..xb {
                if inside(x as f32 + 0.5, y as f32 + 0.5) {
                    self.put(x, y, c, 1.0);
                }
            }
        }
    }
}

/// Draws one procedural packaging face of `w`x`h` texels, now and then on a crop of one of `photos`
/// (real photos of this split; may be empty).
pub fn packaging<R: Rng>(rng: &mut R, w: usize, h: usize, photos: &[Texture]) -> Texture {
    let (wf, hf) = (w as f32, h as f32);
    let base = color::packaging(rng);
    let use_photo = !photos.is_empty() && rng.random_bool(0.3);
    let mut t = if use_photo {
        let p = &photos[rng.random_range(0..photos.len())];
        Texture::crop_of(p, w, h, rng)
    } else {
        background(rng, w, h, base)
    };

    // Colour bands across (or along) the face.
    let vertical = rng.random_bool(0.3);
    for _ in 0..rng.random_range(0..=3) {
        let c = color::packaging(rng);
        let (a, b) = (
            rng.random_range(0.0..0.9f32),
            rng.random_range(0.04..0.3f32),
        );
        if vertical {
            t.fill_rect(a * wf, 0.0, (a + b) * wf, hf, c, 1.0);
        } else {
            t.fill_rect(0.0, a * hf, wf, (a + b) * hf, c, 1.0);
        }
    }
    if rng.random_bool(0.25) {
        stripes(rng, &mut t);
    }
    if rng.random_bool(0.15) {
        dots(rng, &mut t);
    }
    // A "product photo" window: a photo crop or a noisy blob of colour, as on most retail packs.
    if rng.random_bool(0.35) {
        let (cx, cy) = (
            rng.random_range(0.25..0.75) * wf,
            rng.random_range(0.3..0.7) * hf,
        );
        let r = rng.random_range(0.15..0.35) * wf.min(hf);
        let window = if !photos.is_empty() && rng.random_bool(0.6) {
            let p = &photos[rng.random_range(0..photos.len())];
            Texture::crop_of(p, (2.0 * r) as usize + 1, (2.0 * r) as usize + 1, rng)
        } else {
            let c = color::packaging(rng);
            let n = Fbm {
                seed: rng.random(),
                frequency: 0.08,
                octaves: 3,
            };
            let side = (2.0 * r) as usize + 1;
            let mut wt = Texture::filled(side, side, c);
            for y in 0..side {
                for x in 0..side {
                    let v = n.at(x as f32, y as f32);
                    wt.data[y * side + x] = color::scale(c, 0.5 + v);
                }
            }
            wt
        };
        let round = rng.random_bool(0.6);
        for y in 0..window.h {
            for x in 0..window.w {
                let (dx, dy) = (x as f32 - r, y as f32 - r);
                if round && dx * dx + dy * dy > r * r {
                    continue;
                }
                let (tx, ty) = ((cx + dx) as isize, (cy + dy) as isize);
                if tx >= 0 && ty >= 0 && (tx as usize) < t.w && (ty as usize) < t.h {
                    t.put(tx as usize, ty as usize, window.get(x, y), 1.0);
                }
            }
        }
    }
    for _ in 0..rng.random_range(1..=2) {
        logo(rng, &mut t);
    }
    if rng.random_bool(0.5) {
        brand_name(rng, &mut t);
    }
    text_lines(rng, &mut t);
    if rng.random_bool(0.3) {
        barcode(rng, &mut t);
    }
    t
}

pub(super) fn background<R: Rng>(rng: &mut R, w: usize, h: usize, base: Rgb) -> Texture {
    let mut t = Texture::filled(w, h, base);
    let other = if rng.random_bool(0.5) {
        color::packaging(rng)
    } else {
        color::scale(base, 0.6)
    };
    let kind = rng.random_range(0..4);
    let angle: f32 = rng.random_range(0.0..std::f32::consts::TAU);
    let (ca, sa) = (angle.cos(), angle.sin());
    let paper = Fbm {
        seed: rng.random(),
        frequency: 0.15,
        octaves: 2,
    };
    let grain = rng.random_range(0.0..0.12f32);
    for y in 0..h {
        for x in 0..w {
            let (u, v) = (x as f32 / w as f32 - 0.5, y as f32 / h as f32 - 0.5);
            let c = match kind {
                0 => base,
                1 => color::mix(base, other, (u * ca + v * sa + 0.5).clamp(0.0, 1.0)),
                2 => color::mix(base, other, ((u * u + v * v).sqrt() * 1.6).min(1.0)),
                _ => color::mix(base, other, 0.5 + 0.5 * ((u * ca + v * sa) * 9.0).sin()),
            };
            let n = 1.0 + grain * (paper.at(x as f32, y as f32) - 0.5);
            t.data[y * w + x] = color::scale(c, n);
        }
    }
    t
}

pub(super) fn stripes<R: Rng>(rng: &mut R, t: &mut Texture) {
    let c = color::packaging(rng);
    let period = rng.random_range(6.0..24.0f32);
    let duty = rng.random_range(0.3..0.6f32);
    let angle: f32 = rng.random_range(0.0..std::f32::consts::PI);
    let (ca, sa) = (angle.cos(), angle.sin());
    // Stripes fill one region only (a panel), as printed accents do.
    let (x0, y0) = (
        rng.random_range(0.0..0.6) * t.w as f32,
        rng.random_range(0.0..0.6) * t.h as f32,
    );
    let (x1, y1) = (
        x0 + rng.random_range(0.3..1.0) * t.w as f32,
        y0 + rng.random_range(0.2..0.6) * t.h as f32,
    );
    t.fill_where([x0, y0, x1, y1], c, |x, y| {
        ((x * ca + y * sa) / period).rem_euclid(1.0) < duty
    });
}

pub(super) fn logo<R: Rng>(rng: &mut R, t: &mut Texture) {
    let (wf, hf) = (t.w as f32, t.h as f32);
    let r = rng.random_range(0.08..0.25) * wf.min(hf);
    let (cx, cy) = (
        rng.random_range(0.15..0.85) * wf,
        rng.random_range(0.15..0.85) * hf,
    );
    let bg = t.sample(cx / wf, cy / hf);
    let c = color::contrasting(rng, bg);
    let bbox = [cx - r, cy - r, cx + r + 1.0, cy + r + 1.0];
    match rng.random_range(0..5) {
        0 => t.fill_where(bbox, c, |x, y| (x - cx).powi(2) + (y - cy).powi(2) < r * r),
        1 => {
            let inner = r * rng.random_range(0.5..0.8);
            t.fill_where(bbox, c, |x, y| {
                let d = (x - cx).powi(2) + (y - cy).powi(2);
                d < r * r && d > inner * inner
            })
        }
        2 => {
            // Triangle (pointing up or down).
            let up = rng.random_bool(0.5);
            t.fill_where(bbox, c, |x, y| {
                let fy = if up {
                    (y - (cy - r)) / (2.0 * r)
                } else {
                    ((cy + r) - y) / (2.0 * r)
                };
                (0.0..=1.0).contains(&fy) && (x - cx).abs() < fy * r
            })
        }
        3 => {
            // A badge: rounded rectangle with a second colour ring.
            let (hw, hh) = (r * 1.4, r * 0.7);
            let bbox = [cx - hw, cy - hh, cx + hw + 1.0, cy + hh + 1.0];
            let c2 = color::contrasting(rng, c);
            t.fill_where(bbox, c, |x, y| {
                ((x - cx) / hw).powi(4) + ((y - cy) / hh).powi(4) < 1.0
            });
            t.fill_where(bbox, c2, |x, y| {
                let q = ((x - cx) / hw).powi(4) + ((y - cy) / hh).powi(4);
                q < 1.0 && q > 0.7
            });
        }
        _ => {
            // Star.
            let k = rng.random_range(5..=8) as f32;
            let phase: f32 = rng.random_range(0.0..std::f32::consts::TAU);
            t.fill_where(bbox, c, |x, y| {
                let (dx, dy) = (x - cx, y - cy);
                let a = dy.atan2(dx);
                let rr = r * (0.6 + 0.4 * (a * k + phase).cos());
                dx * dx + dy * dy < rr * rr
            })
        }
    }
}

/// A dot or checker pattern over one panel.
pub(super) fn dots<R: Rng>(rng: &mut R, t: &mut Texture) {
    let c = color::packaging(rng);
    let p = rng.random_range(8.0..20.0f32);
    let r = p * rng.random_range(0.2..0.4);
    let checker = rng.random_bool(0.4);
    let (x0, y0) = (
        rng.random_range(0.0..0.5) * t.w as f32,
        rng.random_range(0.0..0.5) * t.h as f32,
    );
    let bbox = [
        x0,
        y0,
        x0 + rng.random_range(0.3..1.0) * t.w as f32,
        y0 + rng.random_range(0.3..1.0) * t.h as f32,
    ];
    t.fill_where(bbox, c, |x, y| {
        let (i, j) = ((x / p).floor() as i32, (y / p).floor() as i32);
        if checker {
            (i + j).rem_euclid(2) == 0
        } else {
            let (dx, dy) = (x - (i as f32 + 0.5) * p, y - (j as f32 + 0.5) * p);
            dx * dx + dy * dy < r * r
        }
    });
}

/// A large brand name: a row of letter-like glyphs, each two or three strokes.
fn brand_name<R: Rng>(rng: &mut R, t: &mut Texture) {
    let (wf, hf) = (t.w as f32, t.h as f32);
    let n = rng.random_range(3..=7);
    let gh = rng.random_range(0.1..0.22) * hf;
    let gw = (gh * rng.random_range(0.55..0.8)).min(0.85 * wf / n as f32);
    let stroke = gw * rng.random_range(0.18..0.3);
    let x0 = rng.random_range(0.05..0.95) * (wf - n as f32 * gw * 1.15).max(0.0);
    let y0 = rng.random_range(0.05..0.95) * (hf - gh);
    let bg = t.sample((x0 + gw) / wf, (y0 + gh / 2.0) / hf);
    let c = color::contrasting(rng, bg);
    for g in 0..n {
        let gx = x0 + g as f32 * gw * 1.15;
        for _ in 0..rng.random_range(2..=3) {
            match rng.random_range(0..4) {
                // Vertical stem at the left, middle or right.
                0 => {
                    let x = gx + rng.random_range(0..3) as f32 * (gw - stroke) / 2.0;
                    t.fill_rect(x, y0, x + stroke, y0 + gh, c, 1.0);
                }
                // Horizontal bar at the top, middle or bottom.
                1 => {
                    let y = y0 + rng.random_range(0..3) as f32 * (gh - stroke) / 2.0;
                    t.fill_rect(gx, y, gx + gw, y + stroke, c, 1.0);
                }
                // A bowl (ring) in the upper or lower half, or the whole height.
                2 => {
                    let (cx, cy) = (
                        gx + gw / 2.0,
                        y0 + gh * [0.3, 0.7, 0.5][rng.random_range(0..3)],
                    );
                    let ro = gw / 2.0;
                    let ri = ro - stroke;
                    t.fill_where([gx, y0, gx + gw, y0 + gh], c, |x, y| {
                        let d = (x - cx).powi(2) + ((y - cy) * gw / gh.max(1.0) * 1.4).powi(2);
                        d < ro * ro && d > ri * ri
                    });
                }
                // A diagonal.
                _ => {
                    let flip = rng.random_bool(0.5);
                    t.fill_where([gx, y0, gx + gw, y0 + gh], c, |x, y| {
                        let fy = (y - y0) / gh;
                        let xc = if flip {
                            gx + fy * (gw - stroke)
                        } else {
                            gx + (1.0 - fy) * (gw - stroke)
                        };
                        x >= xc && x < xc + stroke * 1.2
                    });
                }
            }
        }
    }
}

/// Rows of word-sized blocks: what a low-resolution camera makes of printed text.
fn text_lines<R: Rng>(rng: &mut R, t: &mut Texture) {
    let (wf, hf) = (t.w as f32, t.h as f32);
    let mut y = rng.random_range(0.05..0.5) * hf;
    let title = rng.random_bool(0.7);
    let lines = rng.random_range(1..=7);
    let left = rng.random_range(0.05..0.2) * wf;
    let right = wf - rng.random_range(0.05..0.2) * wf;
    let centered = rng.random_bool(0.5);
    for line in 0..lines {
        let h = if line == 0 && title {
            rng.random_range(0.06..0.14) * hf
        } else {
            rng.random_range(0.02..0.045) * hf
        };
        if y + h > hf * 0.97 {
            break;
        }
        let bg = t.sample(0.5, (y + h / 2.0) / hf);
        let c = color::contrasting(rng, bg);
        let mut words = Vec::new();
        let mut x = 0.0;
        let max = (right - left) * rng.random_range(0.4..1.0);
        while x < max {
            let ww = h * rng.random_range(1.2..5.0);
            words.push((x, ww.min(max - x)));
            x += ww + h * rng.random_range(0.4..0.8);
        }
        let used = x.min(max);
        let x0 = if centered { (wf - used) / 2.0 } else { left };
        for (wx, ww) in words {
            if line == 0 && title {
                // Title words as letters: blocks with gaps.
                let letter = h * 0.6;
                let mut lx = 0.0;
                while lx < ww {
                    t.fill_rect(x0 + wx + lx, y, x0 + wx + lx + letter * 0.8, y + h, c, 1.0);
                    lx += letter;
                }
            } else {
                t.fill_rect(x0 + wx, y, x0 + wx + ww, y + h, c, 0.9);
            }
        }
        y += h * rng.random_range(1.5..2.2);
    }
}

pub(super) fn barcode<R: Rng>(rng: &mut R, t: &mut Texture) {
    let (wf, hf) = (t.w as f32, t.h as f32);
    let (bw, bh) = (
        rng.random_range(0.18..0.3) * wf,
        rng.random_range(0.1..0.18) * hf,
    );
    let (x0, y0) = (
        rng.random_range(0.05..0.95) * (wf - bw),
        rng.random_range(0.6..0.95) * (hf - bh),
    );
    t.fill_rect(x0, y0, x0 + bw, y0 + bh, [0.95, 0.95, 0.95], 1.0);
    let mut x = x0 + bw * 0.08;
    while x < x0 + bw * 0.92 {
        let bar = rng.random_range(0.6..2.5f32);
        t.fill_rect(
            x,
            y0 + bh * 0.1,
            x + bar,
            y0 + bh * 0.85,
            [0.05, 0.05, 0.05],
            1.0,
        );
        x += bar + rng.random_range(0.8..2.5);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{rngs::SmallRng, SeedableRng};

    #[test]
    fn packaging_is_deterministic_and_not_flat() {
        let a = packaging(&mut SmallRng::seed_from_u64(5), 128, 96, &[]);
        let b = packaging(&mut SmallRng::seed_from_u64(5), 128, 96, &[]);
        assert_eq!(a.data, b.data);
        assert_eq!((a.w, a.h), (128, 96));
        let m = a.mean();
        let var: f32 = a
            .data
            .iter()
            .map(|c| (0..3).map(|k| (c[k] - m[k]).powi(2)).sum::<f32>())
            .sum::<f32>()
            / a.data.len() as f32;
        assert!(var > 1e-3, "artwork has no contrast: {var}");
    }

    #[test]
    fn dominant_is_the_background_not_the_mean() {
        let mut t = Texture::filled(10, 10, [0.1, 0.1, 0.1]);
        t.fill_rect(0.0, 0.0, 10.0, 3.0, [0.9, 0.2, 0.2], 1.0);
        let d = t.dominant();
        assert!(d.iter().all(|&v| (v - 0.1).abs() < 1e-6), "{d:?}");
        assert!(t.mean()[0] > 0.3);
    }

    #[test]
    fn sample_interpolates_between_texels() {
        let mut t = Texture::filled(2, 1, [0.0; 3]);
        t.put(1, 0, [1.0; 3], 1.0);
        assert!((t.sample(0.5, 0.5)[0] - 0.5).abs() < 1e-6);
        assert_eq!(t.sample(-1.0, 0.0), [0.0; 3]);
    }
}
