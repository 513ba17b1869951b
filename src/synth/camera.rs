//! What the camera adds: uneven lighting and vignetting, a colour cast, defocus blur, sensor noise and
//! sometimes JPEG compression, then 8-bit output; a monochrome sensor where asked.

use std::io::Cursor;

use anyhow::{Context, Result};
use image::{ImageFormat, RgbImage};
use rand::Rng;

use super::color;
use super::noise::hash2;
use super::render::Canvas;

#[derive(Debug, Clone)]
pub struct Look {
    /// Exposure gradient across the image: direction and strength.
    pub gradient: [f32; 2],
    pub vignette: f32,
    pub exposure: f32,
    pub cast: [f32; 3],
    pub blur: usize,
    pub noise: f32,
    pub noise_seed: u32,
    pub jpeg_quality: Option<u8>,
    /// A monochrome sensor: every channel is the luma.
    pub grayscale: bool,
}

impl Look {
    pub fn random<R: Rng>(rng: &mut R) -> Self {
        let a: f32 = rng.random_range(0.0..std::f32::consts::TAU);
        let g = rng.random_range(0.0..0.35f32);
        let warm = rng.random_range(-0.06..0.06f32);
        Self {
            gradient: [a.cos() * g, a.sin() * g],
            vignette: rng.random_range(0.0..0.35),
            exposure: rng.random_range(0.8..1.2),
            cast: [1.0 + warm, 1.0 + rng.random_range(-0.02..0.02), 1.0 - warm],
            blur: match rng.random_range(0..10) {
                0..6 => 0,
                6..9 => 1,
                _ => 2,
            },
            noise: rng.random_range(0.005..0.03),
            noise_seed: rng.random(),
            jpeg_quality: if rng.random_bool(0.3) {
                Some(rng.random_range(55..92))
            } else {
                None
            },
            grayscale: false,
        }
    }

    /// A wider range of cameras than [`Look::random`], as installed in real picking cells: exposure
    /// and white balance further off, stronger defocus and sensor noise, heavier JPEG.
    pub fn realistic<R: Rng>(rng: &mut R, grayscale: bool) -> Self {
        let a: f32 = rng.random_range(0.0..std::f32::consts::TAU);
        let g = rng.random_range(0.0..0.5f32);
        let warm = rng.random_range(-0.15..0.15f32);
        Self {
            gradient: [a.cos() * g, a.sin() * g],
            vignette: rng.random_range(0.0..0.5),
            exposure: rng.random_range(0.6f32.ln()..1.45f32.ln()).exp(),
            cast: [1.0 + warm, 1.0 + rng.random_range(-0.05..0.05), 1.0 - warm],
            blur: match rng.random_range(0..10) {
                0..4 => 0,
                4..7 => 1,
                7..9 => 2,
                _ => 3,
            },
            noise: rng.random_range(0.005..0.06),
            noise_seed: rng.random(),
            jpeg_quality: if rng.random_bool(0.5) {
                Some(rng.random_range(30..92))
            } else {
                None
            },
            grayscale,
        }
    }

    /// A clean studio look for patch photos: mild variation, no compression.
    pub fn mild<R: Rng>(rng: &mut R) -> Self {
        Self {
            vignette: rng.random_range(0.0..0.15),
            blur: 0,
            jpeg_quality: None,
            ..Self::random(rng)
        }
    }
}

pub fn develop(canvas: &Canvas, look: &Look) -> Result<RgbImage> {
    let (w, h) = (canvas.w, canvas.h);
    let mut rgb = canvas.rgb.clone();
    if look.blur > 0 {
        box_blur(&mut rgb, w, h, look.blur);
    }
    let (cx, cy) = (w as f32 / 2.0, h as f32 / 2.0);
    let diag = cx.hypot(cy);
    let mut img = RgbImage::new(w as u32, h as u32);
    for y in 0..h {
        for x in 0..w {
            let (nx, ny) = ((x as f32 - cx) / diag, (y as f32 - cy) / diag);
            let light = look.exposure
                * (1.0 + look.gradient[0] * nx + look.gradient[1] * ny)
                * (1.0 - look.vignette * (nx * nx + ny * ny) * 2.0);
            let c = rgb[y * w + x];
            let mut out = [0u8; 3];
            for k in 0..3 {
                let n = hash2(x as i32, y as i32, look.noise_seed.wrapping_add(k as u32))
                    + hash2(y as i32, x as i32, look.noise_seed ^ 0x5555)
                    - 1.0;
                out[k] = color::to_u8(c[k] * light * look.cast[k] + n * look.noise * 1.7);
            }
            if look.grayscale {
                let l = color::to_u8(color::luma(out.map(|v| v as f32 / 255.0)));
                out = [l; 3];
            }
            img.put_pixel(x as u32, y as u32, image::Rgb(out));
        }
    }
    if let Some(q) = look.jpeg_quality {
        let mut buf = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut buf, q)
            .encode_image(&img)
            .context("JPEG encoding")?;
        img = image::load(Cursor::new(buf), ImageFormat::Jpeg)
            .context("JPEG decoding")?
            .to_rgb8();
    }
    Ok(img)
}

/// Separable box blur of radius `r`, edges clamped.
fn box_blur(rgb: &mut [color::Rgb], w: usize, h: usize, r: usize) {
    let mut tmp = vec![[0.0f32; 3]; rgb.len()];
    let n = (2 * r + 1) as f32;
    for y in 0..h {
        for x in 0..w {
            let mut s = [0.0f32; 3];
            for dx in 0..=2 * r {
                let xx = (x + dx).saturating_sub(r).min(w - 1);
                let c = rgb[y * w + xx];
                s = [s[0] + c[0], s[1] + c[1], s[2] + c[2]];
            }
            tmp[y * w + x] = [s[0] / n, s[1] / n, s[2] / n];
        }
    }
    for y in 0..h {
        for x in 0..w {
            let mut s = [0.0f32; 3];
            for dy in 0..=2 * r {
                let yy = (y + dy).saturating_sub(r).min(h - 1);
                let c = tmp[yy * w + x];
                s = [s[0] + c[0], s[1] + c[1], s[2] + c[2]];
            }
            rgb[y * w + x] = [s[0] / n, s[1] / n, s[2] / n];
        }
    }
}
