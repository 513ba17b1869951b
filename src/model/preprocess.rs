//! Images to network inputs: scenes letterboxed onto the fixed canvas (top-left, zero pad), patches
//! letterboxed to a P x P square (centred, mean-grey pad). Values stay raw 0..255; the trunk normalises.

use candle_core::{Device, Result, Tensor};
use image::imageops::{self, FilterType};
use image::{Rgb, RgbImage};

use crate::postprocess::Letterbox;

/// Mean grey used to pad patches (neutral after the trunk's normalisation).
const PATCH_PAD: u8 = 127;

/// Size of `(w, h)` scaled by `scale`, at least 1 pixel and at most the box.
fn scaled(w: u32, h: u32, scale: f64, max_w: u32, max_h: u32) -> (u32, u32) {
    let sw = ((w as f64 * scale).round() as u32).clamp(1, max_w.max(1));
    let sh = ((h as f64 * scale).round() as u32).clamp(1, max_h.max(1));
    (sw, sh)
}

fn to_chw(img: &RgbImage, device: &Device) -> Result<Tensor> {
    let (w, h) = img.dimensions();
    let (w, h) = (w as usize, h as usize);
    let raw = img.as_raw();
    let mut data = vec![0f32; 3 * h * w];
    let plane = h * w;
    for (i, px) in raw.chunks_exact(3).enumerate() {
        data[i] = px[0] as f32;
        data[plane + i] = px[1] as f32;
        data[2 * plane + i] = px[2] as f32;
    }
    Tensor::from_vec(data, (3, h, w), device)
}

/// Resizes `img` keeping its aspect ratio to fit `canvas` `[W, H]`, places it top-left, pads with zeros.
/// Returns `[3, H, W]` f32 in 0..255 and the letterbox that maps canvas coordinates back.
pub fn image_to_canvas(img: &RgbImage, canvas: [u32; 2]) -> (Tensor, Letterbox) {
    let (ow, oh) = img.dimensions();
    let [cw, ch] = canvas;
    let lb = Letterbox::fit(ow, oh, cw, ch);
    let mut out = RgbImage::new(cw, ch);
    if ow > 0 && oh > 0 {
        // The letterbox's own rounding, so postprocess maps boxes back with exactly this geometry.
        let (sw, sh) = lb.resized_size();
        let (sw, sh) = (sw.max(1), sh.max(1));
        let resized = if (sw, sh) == (ow, oh) {
            img.clone()
        } else {
            imageops::resize(img, sw, sh, FilterType::Triangle)
        };
        imageops::replace(&mut out, &resized, 0, 0);
    }
    // Building a tensor from an in-memory vector on the CPU cannot fail.
    let t = to_chw(&out, &Device::Cpu).expect("in-memory CPU tensor");
    (t, lb)
}

/// Letterboxes a patch into a `size` x `size` square (centred, mean-grey pad): `[3, size, size]` f32.
pub fn patch_to_tensor(img: &RgbImage, size: u32) -> Tensor {
    let (w, h) = img.dimensions();
    let mut out = RgbImage::from_pixel(size, size, Rgb([PATCH_PAD; 3]));
    if w > 0 && h > 0 && size > 0 {
        let scale = (size as f64 / w as f64).min(size as f64 / h as f64);
        let (sw, sh) = scaled(w, h, scale, size, size);
        let resized = imageops::resize(img, sw, sh, FilterType::Triangle);
        imageops::replace(
            &mut out,
            &resized,
            ((size - sw) / 2) as i64,
            ((size - sh) / 2) as i64,
        );
    }
    to_chw(&out, &Device::Cpu).expect("in-memory CPU tensor")
}
