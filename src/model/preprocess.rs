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

/// `img` resized with the triangle filter (vertical pass, then horizontal, as image-rs) straight into
/// the planes of `out`: image-rs's `resize` went through generic RGBA f32 pixels and back to u8, ~4 ms
/// of a 640x480 scene's 5 ms of preprocessing.
fn resize_into_planes(img: &RgbImage, place: &Placement, out: &mut [f32]) {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let ((sw, sh), (x0, y0), (cw, ch)) = (place.size, place.at, place.canvas);
    if w == 0 || h == 0 || sw == 0 || sh == 0 {
        return;
    }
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
            // Rounded as image-rs's u8 output was: the shipped checkpoint was trained on those values,
            // and unrounded ones cost it accuracy.
            for (c, v) in acc.iter().enumerate() {
                out[c * plane + base + ox] = v.clamp(0.0, 255.0).round();
            }
        }
    }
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
