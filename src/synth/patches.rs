//! Patch photos of one SKU: separate renders of a single item (another rotation, scale, lean and light)
//! on a neutral or tote-like background, cropped tightly with a little margin, like the photos a
//! warehouse takes of a new product.

use anyhow::Result;
use image::imageops::{self, FilterType};
use image::RgbImage;
use rand::Rng;

use super::bin;
use super::camera::{self, Look};
use super::color;
use super::glare;
use super::noise::Fbm;
use super::perspective::{self, Homography};
use super::product::Sku;
use super::render::{self, Canvas, Item, Lighting};

#[derive(Debug, Clone, Copy)]
pub struct PatchSpec {
    pub count: usize,
    /// Long side of a patch, pixels, drawn uniformly in [min_size, max_size].
    pub min_size: u32,
    pub max_size: u32,
    /// Photographed as a WMS operator would (`synth --realism`): harder light, a steeper and tilted
    /// view, another camera, a looser or tighter crop.
    pub realistic: bool,
    /// A monochrome camera (realistic patches only).
    pub grayscale: bool,
}

fn neutral_background<R: Rng>(canvas: &mut Canvas, rng: &mut R) {
    let v = rng.random_range(0.55..0.95f32);
    let c = if rng.random_bool(0.7) {
        [v, v, v]
    } else {
        color::hsv(rng.random_range(0.05..0.6), 0.12, v)
    };
    let grain = Fbm {
        seed: rng.random(),
        frequency: 0.3,
        octaves: 2,
    };
    let tilt = rng.random_range(-0.25..0.25f32);
    for y in 0..canvas.h {
        for x in 0..canvas.w {
            let t = 1.0 + tilt * (y as f32 / canvas.h as f32 - 0.5);
            let g = 1.0 + 0.03 * (grain.at(x as f32, y as f32) - 0.5);
            canvas.rgb[y * canvas.w + x] = color::scale(c, t * g);
        }
    }
}

/// One patch photo of `sku`.
pub fn render_one<R: Rng>(sku: &Sku, spec: &PatchSpec, rng: &mut R) -> Result<RgbImage> {
    let target = rng.random_range(spec.min_size..=spec.max_size.max(spec.min_size)) as f32;
    // Render at 1.5x and downsample, as a camera integrates over its pixels.
    let long = sku.half[0].max(sku.half[1]) * 2.0;
    let scale = 1.5 * target * rng.random_range(0.72..0.9) / long;
    let extent = sku.half[0].hypot(sku.half[1]) * scale * 1.2 + 0.3 * sku.height * scale + 12.0;
    let side = (2.0 * extent).ceil() as usize;
    let mut canvas = Canvas::new(side, side, [0.5; 3]);
    if rng.random_bool(0.5) {
        neutral_background(&mut canvas, rng);
    } else {
        bin::fill_floor(&mut canvas, rng);
    }
    let la: f32 = rng.random_range(0.0..std::f32::consts::TAU);
    let mut light = Lighting {
        dir: [la.cos(), la.sin()],
        length: rng.random_range(0.05..0.3),
        strength: rng.random_range(0.15..0.4),
        softness: rng.random_range(2.0..6.0),
    };
    let c = side as f32 / 2.0;
    // The camera a little off the item's axis: a sliver of a side shows, from a different side each time.
    let off: f32 = rng.random_range(0.0..std::f32::consts::TAU);
    let mut item = Item {
        sku,
        cx: c,
        cy: c,
        angle: rng.random_range(0.0..std::f32::consts::TAU),
        scale,
        lift: 0.0,
        camera: [c - off.cos() * extent * 0.8, c - off.sin() * extent * 0.8],
        camera_height: rng.random_range(500.0..900.0) * scale,
        brightness: rng.random_range(0.85..1.15),
        seed: rng.random(),
    };
    if spec.realistic {
        // A hand-held phone: nearer, more off-axis, under whatever light the goods-in bay has.
        light.strength = rng.random_range(0.1..0.6);
        light.softness = rng.random_range(0.8..8.0);
        let k = rng.random_range(0.8..1.6);
        item.camera = [c - off.cos() * extent * k, c - off.sin() * extent * k];
        item.camera_height = rng.random_range(300.0..800.0) * scale;
    }
    render::draw_item(&mut canvas, &item, &light, 0);
    let img = if spec.realistic {
        glare::add(&mut canvas, &[sku.gloss], rng);
        if rng.random_bool(0.7) {
            canvas = perspective::warp(&canvas, &Homography::random_tilt(rng, side, side, 0.18));
        }
        let mut look = Look::realistic(rng, spec.grayscale);
        look.blur = look.blur.min(1);
        camera::develop(&canvas, &look)?
    } else {
        camera::develop(&canvas, &Look::mild(rng))?
    };

    // Tight box of the item, a small margin, then no more elongated than 4:3 where the canvas allows.
    let (mut x0, mut y0, mut x1, mut y1) = (side, side, 0, 0);
    for y in 0..side {
        for x in 0..side {
            if canvas.owner[y * side + x] == 0 {
                x0 = x0.min(x);
                y0 = y0.min(y);
                x1 = x1.max(x + 1);
                y1 = y1.max(y + 1);
            }
        }
    }
    anyhow::ensure!(x1 > x0 && y1 > y0, "patch render of {} is empty", sku.name);
    let (mut bw, mut bh) = ((x1 - x0) as f32, (y1 - y0) as f32);
    let margin = if spec.realistic {
        // From a little inside the item (a tight phone crop) to a loose one.
        rng.random_range(-0.06..0.25)
    } else {
        rng.random_range(0.04..0.12)
    } * bw.max(bh);
    bw += 2.0 * margin;
    bh += 2.0 * margin;
    let (bw, bh) = (bw.max(bh * 0.75), bh.max(bw * 0.75));
    let (mx, my) = ((x0 + x1) as f32 / 2.0, (y0 + y1) as f32 / 2.0);
    let cx0 = (mx - bw / 2.0).max(0.0) as u32;
    let cy0 = (my - bh / 2.0).max(0.0) as u32;
    let cw = (bw as u32).min(side as u32 - cx0).max(1);
    let ch = (bh as u32).min(side as u32 - cy0).max(1);
    let crop = imageops::crop_imm(&img, cx0, cy0, cw, ch).to_image();
    let k = target / cw.max(ch) as f32;
    let (ow, oh) = (
        ((cw as f32 * k).round() as u32).max(1),
        ((ch as f32 * k).round() as u32).max(1),
    );
    Ok(imageops::resize(&crop, ow, oh, FilterType::Triangle))
}

pub fn render<R: Rng>(sku: &Sku, spec: &PatchSpec, rng: &mut R) -> Result<Vec<RgbImage>> {
    (0..spec.count)
        .map(|_| render_one(sku, spec, rng))
        .collect()
}
