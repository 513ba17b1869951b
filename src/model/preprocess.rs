//! Images to network inputs: scenes letterboxed onto the fixed canvas (top-left, zero pad), patches
//! letterboxed to a P x P square (centred, mean-grey pad). Values stay raw 0..255; the trunk normalises.

use candle_core::{Device, Tensor};
#[cfg(test)]
use image::Rgb;
use image::RgbImage;

use crate::inference::postprocess::Letterbox;

/// Mean grey used to pad patches (neutral after the trunk's normalisation).
const PATCH_PAD: u8 = 127;

/// Size of `(w, h)` scaled by `scale`, at least 1 pixel and at most the box.
pub(crate) fn scaled(w: u32, h: u32, scale: f64, max_w: u32, max_h: u32) -> (u32, u32) {
    let sw = ((w as f64 * scale).round() as u32).clamp(1, max_w.max(1));
    let sh = ((h as f64 * scale).round() as u32).clamp(1, max_h.max(1));
    (sw, sh)
}

/// Per output index: the first source index and the normalised weights of image-rs's triangle filter
/// (support one source pixel, widened by the downscale ratio), so results match `FilterType::Triangle`.
fn triangle_taps(src: usize, dst: usize) -> Vec<(usize, Vec<f32>)> {
    let ratio = src as f32 / dst as f32;
    let support = ratio.max(1.0);
    (0..dst)
        .map(|o| {
            let centre = (o as f32 + 0.5) * ratio;
            let left = ((centre - support).floor() as i64).clamp(0, src as i64 - 1) as usize;
            let right =
                ((centre + support).ceil() as i64).clamp(left as i64 + 1, src as i64) as usize;
            let mut w: Vec<f32> = (left..right)
                .map(|i| (1.0 - ((i as f32 - (centre - 0.5)) / support).abs()).max(0.0))
                .collect();
            let sum: f32 = w.iter().sum();
            if sum > 0.0 {
                w.iter_mut().for_each(|v| *v /= sum);
            }
            (left, w)
        })
        .collect()
}

/// Where a resized image goes in an f32 `[3, H, W]` buffer: its size and top-left corner.
struct Placement {
    size: (usize, usize),
    at: (usize, usize),
    canvas: (usize, usize),
}

/// Horizontal taps at one width per output, zero weights padded where an output has fewer (the
/// window moved left at the right edge), so the inner loop has a fixed length. A zero tap adds an
/// exact zero, so the sums equal those over the unpadded taps.
struct FixedTaps {
    width: usize,
    left: Vec<usize>,
    weights: Vec<f32>,
}

impl FixedTaps {
    fn new(src: usize, dst: usize) -> FixedTaps {
        let taps = triangle_taps(src, dst);
        let width = taps
            .iter()
            .map(|(_, w)| w.len())
            .max()
            .unwrap_or(1)
            .min(src);
        let mut left = Vec::with_capacity(dst);
        let mut weights = vec![0f32; dst * width];
        for ((l, ws), row) in taps.iter().zip(weights.chunks_exact_mut(width)) {
            let start = (*l).min(src - width);
            row[l - start..l - start + ws.len()].copy_from_slice(ws);
            left.push(start);
        }
        FixedTaps {
            width,
            left,
            weights,
        }
    }

    /// One channel's row `src` filtered into `dst`, then rounded (see [`round_pixel`]).
    fn apply(&self, src: &[f32], dst: &mut [f32]) {
        match self.width {
            1 => self.apply_n::<1>(src, dst),
            2 => self.apply_n::<2>(src, dst),
            3 => self.apply_n::<3>(src, dst),
            4 => self.apply_n::<4>(src, dst),
            5 => self.apply_n::<5>(src, dst),
            6 => self.apply_n::<6>(src, dst),
            _ => {
                let n = self.width;
                for ((d, &l), ws) in dst
                    .iter_mut()
                    .zip(&self.left)
                    .zip(self.weights.chunks_exact(n))
                {
                    let mut acc = 0f32;
                    for (w, s) in ws.iter().zip(&src[l..l + n]) {
                        acc += w * s;
                    }
                    *d = acc;
                }
            }
        }
        dst.iter_mut().for_each(|d| *d = round_pixel(*d));
    }

    fn apply_n<const N: usize>(&self, src: &[f32], dst: &mut [f32]) {
        for ((d, &l), ws) in dst
            .iter_mut()
            .zip(&self.left)
            .zip(self.weights.chunks_exact(N))
        {
            let s: &[f32; N] = src[l..l + N].try_into().expect("N source pixels");
            let mut acc = 0f32;
            for k in 0..N {
                acc += ws[k] * s[k];
            }
            *d = acc;
        }
        dst.iter_mut().for_each(|d| *d = round_pixel(*d));
    }
}

/// `v.clamp(0, 255).round()` (half away from zero) without the `roundf` call baseline x86-64 makes
/// for `f32::round`, so a row of them vectorises: adding and taking away 2^23 rounds to nearest
/// even, and a tie that went down to the even neighbour is put up again (`v - r` is exact here).
#[inline]
fn round_pixel(v: f32) -> f32 {
    const TWO_23: f32 = 8_388_608.0;
    let v = v.clamp(0.0, 255.0);
    let r = (v + TWO_23) - TWO_23;
    r + if v - r == 0.5 { 1.0 } else { 0.0 }
}

/// The threads that resize, one per core, apart from rayon's global pool: the model's forward pass
/// keeps that pool's workers busy and a resize queued there waits for the batch (docs/TRAINING.md,
/// "Images in"). Its own threads get their share of the cores from the OS. `None` when its threads
/// could not be spawned.
fn resize_pool() -> Option<&'static rayon::ThreadPool> {
    static POOL: std::sync::OnceLock<Option<rayon::ThreadPool>> = std::sync::OnceLock::new();
    POOL.get_or_init(|| {
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("skupatch-resize-{i}"))
            .build()
            .ok()
    })
    .as_ref()
}

/// `img` resized with the triangle filter (vertical pass, then horizontal, as image-rs) straight into
/// the planes of `out`: image-rs's `resize` went through generic RGBA f32 pixels and back to u8.
/// Output rows are independent (each sums its own source rows into a row buffer that stays in L1),
/// so they are spread over the cores ([`resize_pool`], else the caller's pool); per value the sums
/// run in the same order as a whole-image vertical pass would, so the result does not depend on the
/// split.
fn resize_into_planes(img: &RgbImage, place: &Placement, out: &mut [f32]) {
    match resize_pool() {
        Some(pool) => pool.install(|| resize_rows(img, place, out)),
        None => resize_rows(img, place, out),
    }
}

fn resize_rows(img: &RgbImage, place: &Placement, out: &mut [f32]) {
    use rayon::prelude::*;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let ((sw, sh), (x0, y0), (cw, ch)) = (place.size, place.at, place.canvas);
    if w == 0 || h == 0 || sw == 0 || sh == 0 {
        return;
    }
    let raw = img.as_raw();
    let row = 3 * w;
    let vertical = triangle_taps(h, sh);
    let horizontal = FixedTaps::new(w, sw);
    let plane = cw * ch;
    let (r, rest) = out.split_at_mut(plane);
    let (g, b) = rest.split_at_mut(plane);
    r.par_chunks_mut(cw)
        .zip(g.par_chunks_mut(cw))
        .zip(b.par_chunks_mut(cw))
        .skip(y0)
        .take(sh)
        .zip(vertical.par_iter())
        .with_min_len(16)
        .for_each_init(
            || (vec![0f32; row], vec![0f32; row]),
            |(tmp, planar), (((r, g), b), (top, ws))| {
                tmp.fill(0.0);
                for (k, &wk) in ws.iter().enumerate() {
                    let src = &raw[(top + k) * row..(top + k + 1) * row];
                    tmp.iter_mut()
                        .zip(src)
                        .for_each(|(d, &s)| *d += wk * s as f32);
                }
                let (pr, rest) = planar.split_at_mut(w);
                let (pg, pb) = rest.split_at_mut(w);
                for (i, px) in tmp.chunks_exact(3).enumerate() {
                    (pr[i], pg[i], pb[i]) = (px[0], px[1], px[2]);
                }
                // Rounded as image-rs's u8 output was: the shipped checkpoint was trained on those
                // values, and unrounded ones cost it accuracy.
                for (src, dst) in [(&*pr, r), (&*pg, g), (&*pb, b)] {
                    horizontal.apply(src, &mut dst[x0..x0 + sw]);
                }
            },
        );
}

/// Resizes `img` keeping its aspect ratio to fit `canvas` `[W, H]`, places it top-left, pads with zeros.
/// Returns `[3, H, W]` f32 in 0..255 and the letterbox that maps canvas coordinates back.
pub fn image_to_canvas(img: &RgbImage, canvas: [u32; 2]) -> (Tensor, Letterbox) {
    let (ow, oh) = img.dimensions();
    let [cw, ch] = canvas;
    let lb = Letterbox::fit(ow, oh, cw, ch);
    let (cw, ch) = (cw as usize, ch as usize);
    let mut out = vec![0f32; 3 * cw * ch];
    if ow > 0 && oh > 0 {
        // The letterbox's own rounding, so postprocess maps boxes back with exactly this geometry.
        let (sw, sh) = lb.resized_size();
        let place = Placement {
            size: ((sw.max(1) as usize).min(cw), (sh.max(1) as usize).min(ch)),
            at: (0, 0),
            canvas: (cw, ch),
        };
        resize_into_planes(img, &place, &mut out);
    }
    // Building a tensor from an in-memory vector on the CPU cannot fail.
    let t = Tensor::from_vec(out, (3, ch, cw), &Device::Cpu).expect("in-memory CPU tensor");
    (t, lb)
}

/// Letterboxes a patch into a `size` x `size` square (centred, mean-grey pad): `[3, size, size]` f32.
pub fn patch_to_tensor(img: &RgbImage, size: u32) -> Tensor {
    let (w, h) = img.dimensions();
    let n = size as usize;
    let mut out = vec![PATCH_PAD as f32; 3 * n * n];
    if w > 0 && h > 0 && size > 0 {
        let scale = (size as f64 / w as f64).min(size as f64 / h as f64);
        let (sw, sh) = scaled(w, h, scale, size, size);
        let place = Placement {
            size: (sw as usize, sh as usize),
            at: (((size - sw) / 2) as usize, ((size - sh) / 2) as usize),
            canvas: (n, n),
        };
        resize_into_planes(img, &place, &mut out);
    }
    Tensor::from_vec(out, (3, n, n), &Device::Cpu).expect("in-memory CPU tensor")
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::imageops::{self, FilterType};

    fn textured(w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            let v = (x * 37 + y * 91 + (x * y) % 53) as u8;
            Rgb([v, v.wrapping_mul(3), ((x / 7 + y / 5) % 2 * 200) as u8])
        })
    }

    /// The resize gives image-rs's triangle-filter pixels, down and up (a value at .5 may round the
    /// other way after a different summation order).
    #[test]
    fn resize_matches_image_triangle_filter() {
        for ((w, h), (sw, sh)) in [
            ((640, 480), (384, 288)),
            ((100, 90), (128, 115)),
            ((37, 300), (5, 41)),
            ((384, 288), (384, 288)),
        ] {
            let img = textured(w, h);
            let want = imageops::resize(&img, sw, sh, FilterType::Triangle);
            let (sw, sh) = (sw as usize, sh as usize);
            let place = Placement {
                size: (sw, sh),
                at: (2, 1),
                canvas: (sw + 3, sh + 2),
            };
            let mut got = vec![-1f32; 3 * (sw + 3) * (sh + 2)];
            resize_into_planes(&img, &place, &mut got);
            let plane = (sw + 3) * (sh + 2);
            let mut worst = 0f32;
            for (x, y, p) in want.enumerate_pixels() {
                for c in 0..3 {
                    let g = got[c * plane + (y as usize + 1) * (sw + 3) + x as usize + 2];
                    worst = worst.max((g - p[c] as f32).abs());
                }
            }
            assert!(worst <= 1.0, "{w}x{h} -> {sw}x{sh}: differs by {worst}");
            // Outside the placement nothing was written.
            assert_eq!(got[0], -1.0);
        }
    }

    /// The single-threaded whole-image form [`resize_into_planes`] replaced (a vertical pass over
    /// every row into one buffer, then the horizontal one): the fast path must give its values exactly.
    fn resize_reference(img: &RgbImage, place: &Placement, out: &mut [f32]) {
        let (w, h) = (img.width() as usize, img.height() as usize);
        let ((sw, sh), (x0, y0), (cw, ch)) = (place.size, place.at, place.canvas);
        let raw = img.as_raw();
        let row = 3 * w;
        let mut tmp = vec![0f32; sh * row];
        for ((top, ws), dst) in triangle_taps(h, sh).iter().zip(tmp.chunks_exact_mut(row)) {
            for (k, &wk) in ws.iter().enumerate() {
                let src = &raw[(top + k) * row..(top + k + 1) * row];
                dst.iter_mut()
                    .zip(src)
                    .for_each(|(d, &s)| *d += wk * s as f32);
            }
        }
        let plane = cw * ch;
        let taps = triangle_taps(w, sw);
        for (oy, src) in tmp.chunks_exact(row).enumerate() {
            let base = (y0 + oy) * cw + x0;
            for (ox, (left, ws)) in taps.iter().enumerate() {
                let mut acc = [0f32; 3];
                for (k, &wk) in ws.iter().enumerate() {
                    let p = &src[3 * (left + k)..3 * (left + k) + 3];
                    acc[0] += wk * p[0];
                    acc[1] += wk * p[1];
                    acc[2] += wk * p[2];
                }
                for (c, v) in acc.iter().enumerate() {
                    out[c * plane + base + ox] = v.clamp(0.0, 255.0).round();
                }
            }
        }
    }

    /// Row by row over the cores, the same values as the whole-image reference, bit for bit, and
    /// nothing written outside the placement.
    #[test]
    fn parallel_rows_equal_the_whole_image_reference() {
        for ((w, h), (sw, sh), (x0, y0)) in [
            ((640, 480), (512, 384), (0, 0)),
            ((1920, 1080), (512, 288), (0, 0)),
            ((100, 90), (128, 115), (0, 6)),
            ((37, 300), (5, 41), (3, 2)),
            ((7, 5), (7, 5), (1, 1)),
        ] {
            let img = textured(w, h);
            let place = Placement {
                size: (sw, sh),
                at: (x0, y0),
                canvas: (sw + x0 + 2, sh + y0 + 3),
            };
            let n = 3 * place.canvas.0 * place.canvas.1;
            let (mut got, mut want) = (vec![-1f32; n], vec![-1f32; n]);
            resize_into_planes(&img, &place, &mut got);
            resize_reference(&img, &place, &mut want);
            let same = got
                .iter()
                .zip(&want)
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same, "{w}x{h} -> {sw}x{sh} at ({x0}, {y0})");
            assert!(got.contains(&-1.0) && got.iter().any(|&v| v > 0.0));
        }
    }

    /// The branch-free rounding is `clamp` then `round` on every value a filter can give, ties and
    /// the floats just below them included.
    #[test]
    fn round_pixel_is_clamp_then_round() {
        let mut v = -3.0f32;
        while v < 260.0 {
            for x in [v, v.next_down(), v.next_up()] {
                assert_eq!(round_pixel(x), x.clamp(0.0, 255.0).round(), "{x}");
            }
            v += 0.25;
        }
    }

    #[test]
    fn canvas_pads_with_zeros_and_patches_with_grey() {
        let img = RgbImage::from_pixel(64, 32, Rgb([200, 100, 50]));
        let (t, lb) = image_to_canvas(&img, [32, 32]);
        assert_eq!(lb.resized_size(), (32, 16));
        let v = t.to_vec3::<f32>().unwrap();
        assert_eq!((v[0][0][0], v[1][15][31], v[2][8][8]), (200.0, 100.0, 50.0));
        assert_eq!(v[0][16][0], 0.0);
        let p = patch_to_tensor(&img, 32).to_vec3::<f32>().unwrap();
        assert_eq!((p[0][0][0], p[0][16][16]), (PATCH_PAD as f32, 200.0));
    }
}
