//! Packaging faces composed like real retail packs from the artwork library: a photo, gradient or
//! pattern background, a hero image (a photo window or icons and emoji), the brand name and flavour in
//! real fonts, claims and the net quantity, and sometimes a nutrition panel or ingredient list, a
//! barcode with its digits, a price sticker and a small logo.

use image::imageops::{self, FilterType};
use image::{RgbImage, RgbaImage};
use rand::Rng;

use super::art::ArtLibrary;
use super::color::{self, Rgb};
use super::text;
use super::texture::{self, Texture};

/// A `w`x`h` crop of a random window of `photo` (at least half of it), resampled.
pub fn photo_crop<R: Rng>(photo: &RgbImage, w: usize, h: usize, rng: &mut R) -> Texture {
    let (pw, ph) = (photo.width() as f32, photo.height() as f32);
    let aspect = w as f32 / h as f32;
    let f = rng.random_range(0.5..1.0f32);
    let (mut cw, mut ch) = (pw * f, pw * f / aspect);
    if ch > ph * f {
        ch = ph * f;
        cw = ch * aspect;
    }
    let (cw, ch) = (cw.max(2.0) as u32, ch.max(2.0) as u32);
    let x0 = rng.random_range(0..=photo.width().saturating_sub(cw));
    let y0 = rng.random_range(0..=photo.height().saturating_sub(ch));
    let crop = imageops::crop_imm(photo, x0, y0, cw, ch).to_image();
    Texture::from_image(&imageops::resize(
        &crop,
        w.max(1) as u32,
        h.max(1) as u32,
        FilterType::Triangle,
    ))
}

/// Pastes `sticker` with its long side `side` texels, top-left at (x, y), alpha-blended.
fn paste(t: &mut Texture, sticker: &RgbaImage, x: f32, y: f32, side: f32) {
    let k = side / sticker.width().max(sticker.height()) as f32;
    let (sw, sh) = (
        ((sticker.width() as f32 * k) as u32).max(1),
        ((sticker.height() as f32 * k) as u32).max(1),
    );
    let s = imageops::resize(sticker, sw, sh, FilterType::Triangle);
    for (sx, sy, p) in s.enumerate_pixels() {
        let (tx, ty) = (x as i64 + sx as i64, y as i64 + sy as i64);
        if tx >= 0 && ty >= 0 && (tx as usize) < t.w && (ty as usize) < t.h && p[3] > 0 {
            let c = [p[0], p[1], p[2]].map(|v| v as f32 / 255.0);
            t.blend(tx as usize, ty as usize, c, p[3] as f32 / 255.0);
        }
    }
}

/// A horizontal band behind a text line, so that it reads on a busy background.
fn band(t: &mut Texture, y0: f32, y1: f32, c: Rgb) {
    let w = t.w as f32;
    t.fill_rect(0.0, y0, w, y1, c, 0.92);
}

/// Mean colour of a region (where a text colour must contrast).
fn region_mean(t: &Texture, x0: f32, y0: f32, x1: f32, y1: f32) -> Rgb {
    let mut s = [0.0f32; 3];
    let mut n = 0.0;
    for k in 0..16 {
        let u = (x0 + (x1 - x0) * ((k % 4) as f32 + 0.5) / 4.0) / t.w as f32;
        let v = (y0 + (y1 - y0) * ((k / 4) as f32 + 0.5) / 4.0) / t.h as f32;
        let c = t.sample(u, v);
        for i in 0..3 {
            s[i] += c[i];
        }
        n += 1.0;
    }
    s.map(|v| v / n)
}

/// Where one line of text goes: fitted into `[x0, x0 + max_w]` at `top`, at most `max_px` tall.
struct Line<'a> {
    text: &'a str,
    x0: f32,
    max_w: f32,
    top: f32,
    max_px: f32,
    centred: bool,
}

/// Draws `l` in a colour that reads against what is beneath; returns the line's bottom.
fn line<R: Rng>(rng: &mut R, t: &mut Texture, font: &ab_glyph::FontVec, l: &Line) -> f32 {
    let px = text::fit(font, l.text, l.max_w, l.max_px).max(4.0);
    let w = text::width(font, l.text, px);
    let x = if l.centred {
        l.x0 + (l.max_w - w) / 2.0
    } else {
        l.x0
    };
    let baseline = l.top + px * 0.8;
    let bg = region_mean(t, x, l.top, x + w, l.top + px);
    let c = color::contrasting(rng, bg);
    text::draw(t, font, l.text, x, baseline, px, c);
    l.top + px * 1.05
}

/// Draws one packaging face of `w`x`h` texels from the library.
pub fn compose<R: Rng>(rng: &mut R, w: usize, h: usize, lib: &ArtLibrary) -> Texture {
    let (wf, hf) = (w as f32, h as f32);
    let base = color::packaging(rng);
    let mut t = match rng.random_range(0..10) {
        0..4 if !lib.photos.is_empty() => photo_crop(
            &lib.photos[rng.random_range(0..lib.photos.len())],
            w,
            h,
            rng,
        ),
        0..7 => texture::background(rng, w, h, base),
        _ => {
            let mut t = texture::background(rng, w, h, base);
            if rng.random_bool(0.5) {
                texture::stripes(rng, &mut t);
            } else {
                texture::dots(rng, &mut t);
            }
            t
        }
    };
    let font = &lib.fonts[rng.random_range(0..lib.fonts.len())];
    // A second family for small print, as most packs do.
    let small = &lib.fonts[rng.random_range(0..lib.fonts.len())];

    // Hero image: a photo window or stickers, in the middle band.
    let hero = rng.random_range(0..10);
    if hero < 4 && !lib.photos.is_empty() {
        let (pw, ph) = (
            rng.random_range(0.3..0.6) * wf,
            rng.random_range(0.3..0.6) * hf,
        );
        let (x0, y0) = (
            rng.random_range(0.0..1.0) * (wf - pw),
            rng.random_range(0.2..0.8) * (hf - ph),
        );
        let win = photo_crop(
            &lib.photos[rng.random_range(0..lib.photos.len())],
            pw as usize + 1,
            ph as usize + 1,
            rng,
        );
        let round = rng.random_bool(0.4);
        for y in 0..win.h {
            for x in 0..win.w {
                let (u, v) = (
                    (x as f32 / win.w as f32 - 0.5) * 2.0,
                    (y as f32 / win.h as f32 - 0.5) * 2.0,
                );
                if round && u * u + v * v > 1.0 {
                    continue;
                }
                let (tx, ty) = (x0 as usize + x, y0 as usize + y);
                if tx < t.w && ty < t.h {
                    t.blend(tx, ty, win.get(x, y), 1.0);
                }
            }
        }
    } else if hero < 8 && !lib.stickers.is_empty() {
        for _ in 0..rng.random_range(1..=3) {
            let side = rng.random_range(0.25..0.55) * wf.min(hf);
            let s = &lib.stickers[rng.random_range(0..lib.stickers.len())];
            paste(
                &mut t,
                s,
                rng.random_range(0.0..1.0) * (wf - side),
                rng.random_range(0.15..0.85) * (hf - side),
                side,
            );
        }
    }

    // Brand name across the top or the middle, sometimes on a band.
    let brand = text::brand(rng);
    let top = rng.random_range(0.03..0.35) * hf;
    let max_px = rng.random_range(0.16..0.32) * hf;
    if rng.random_bool(0.35) {
        band(
            &mut t,
            top - 0.02 * hf,
            top + max_px * 1.05,
            color::packaging(rng),
        );
    }
    let centred = rng.random_bool(0.7);
    let mut y = line(
        rng,
        &mut t,
        font,
        &Line {
            text: &brand,
            x0: 0.06 * wf,
            max_w: 0.88 * wf,
            top,
            max_px,
            centred,
        },
    );
    // Flavour and claims.
    for _ in 0..rng.random_range(1..=3) {
        let s = match rng.random_range(0..3) {
            0 => text::flavour(rng).to_string(),
            1 => text::claim(rng).to_string(),
            _ => text::quantity(rng),
        };
        if y > hf * 0.92 {
            break;
        }
        let f = if rng.random_bool(0.5) { font } else { small };
        let l = Line {
            text: &s,
            x0: 0.06 * wf,
            max_w: 0.88 * wf,
            top: y + 0.02 * hf,
            max_px: rng.random_range(0.07..0.14) * hf,
            centred: rng.random_bool(0.6),
        };
        y = line(rng, &mut t, f, &l);
    }

    // Back-of-pack print: a nutrition panel or an ingredient list, in a corner.
    match rng.random_range(0..10) {
        0..3 => {
            let (pw, ph) = (
                rng.random_range(0.35..0.5) * wf,
                rng.random_range(0.35..0.6) * hf,
            );
            let (x0, y0) = (
                rng.random_range(0.0..1.0) * (wf - pw),
                rng.random_range(0.3..1.0) * (hf - ph),
            );
            t.fill_rect(x0, y0, x0 + pw, y0 + ph, [0.96, 0.96, 0.94], 1.0);
            let ink = [0.05, 0.05, 0.06];
            let rows = rng.random_range(4..=8);
            let rh = ph / (rows as f32 + 1.5);
            text::draw(&mut t, small, "Nutrition", x0 + 2.0, y0 + rh, rh * 0.9, ink);
            for i in 0..rows {
                let ry = y0 + rh * (i as f32 + 2.2);
                let (name, amount) = text::nutrient_row(rng, i);
                let px = rh * 0.7;
                text::draw(&mut t, small, &name, x0 + 2.0, ry, px, ink);
                let aw = text::width(small, &amount, px);
                text::draw(&mut t, small, &amount, x0 + pw - aw - 2.0, ry, px, ink);
                t.fill_rect(
                    x0 + 1.0,
                    ry + rh * 0.2,
                    x0 + pw - 1.0,
                    ry + rh * 0.2 + 0.7,
                    ink,
                    1.0,
                );
            }
        }
        3..5 => {
            let px = rng.random_range(0.035..0.06) * hf;
            let bg = region_mean(&t, 0.0, hf * 0.7, wf, hf);
            let c = color::contrasting(rng, bg);
            let mut ly = rng.random_range(0.6..0.8) * hf;
            let words = text::ingredients(rng, 40);
            let mut cur = String::new();
            for word in words.split(' ') {
                let next = if cur.is_empty() {
                    word.to_string()
                } else {
                    format!("{cur} {word}")
                };
                if text::width(small, &next, px) > 0.9 * wf && !cur.is_empty() {
                    text::draw(&mut t, small, &cur, 0.05 * wf, ly, px, c);
                    ly += px * 1.2;
                    cur = word.to_string();
                    if ly > hf {
                        break;
                    }
                } else {
                    cur = next;
                }
            }
        }
        _ => {}
    }
    if rng.random_bool(0.3) {
        texture::barcode(rng, &mut t);
    }
    // A price or offer sticker, axis-aligned and rounded.
    if rng.random_bool(0.15) {
        let s = text::price(rng);
        let px = rng.random_range(0.1..0.18) * hf;
        let sw = text::width(font, &s, px) + px * 0.6;
        let (x0, y0) = (
            rng.random_range(0.0..1.0) * (wf - sw).max(0.0),
            rng.random_range(0.0..1.0) * (hf - px * 1.4).max(0.0),
        );
        let fill = [[0.98, 0.85, 0.1], [0.9, 0.1, 0.1], [0.97, 0.97, 0.97]][rng.random_range(0..3)];
        let (cx, cy, hw, hh) = (x0 + sw / 2.0, y0 + px * 0.7, sw / 2.0, px * 0.7);
        t.fill_where(
            [x0, y0, x0 + sw + 1.0, y0 + px * 1.4 + 1.0],
            fill,
            |x, y| ((x - cx) / hw).powi(4) + ((y - cy) / hh).powi(4) < 1.0,
        );
        let ink = if fill[1] < 0.5 { [0.98; 3] } else { [0.05; 3] };
        text::draw(&mut t, font, &s, x0 + px * 0.3, y0 + px * 1.05, px, ink);
    }
    // A small brand logo: an icon or a drawn mark.
    if rng.random_bool(0.4) {
        if !lib.stickers.is_empty() && rng.random_bool(0.6) {
            let side = rng.random_range(0.12..0.22) * wf.min(hf);
            let s = &lib.stickers[rng.random_range(0..lib.stickers.len())];
            paste(
                &mut t,
                s,
                rng.random_range(0.0..1.0) * (wf - side),
                rng.random_range(0.0..1.0) * (hf - side),
                side,
            );
        } else {
            texture::logo(rng, &mut t);
        }
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{rngs::SmallRng, SeedableRng};

    fn library() -> ArtLibrary {
        ArtLibrary {
            photos: vec![RgbImage::from_fn(300, 200, |x, y| {
                image::Rgb([x as u8, y as u8, 90])
            })],
            stickers: vec![RgbaImage::from_fn(64, 64, |x, y| {
                let inside = (x as i32 - 32).pow(2) + (y as i32 - 32).pow(2) < 600;
                image::Rgba([240, 30, 30, if inside { 255 } else { 0 }])
            })],
            fonts: vec![crate::synth::text::tests::system_font()],
        }
    }

    #[test]
    fn compose_is_deterministic_varied_and_printed() {
        let lib = library();
        let a = compose(&mut SmallRng::seed_from_u64(7), 256, 160, &lib);
        let b = compose(&mut SmallRng::seed_from_u64(7), 256, 160, &lib);
        assert_eq!((a.w, a.h), (256, 160));
        let same = (0..160).all(|y| (0..256).all(|x| a.get(x, y) == b.get(x, y)));
        assert!(same, "same seed, same face");
        let c = compose(&mut SmallRng::seed_from_u64(8), 256, 160, &lib);
        let differ = (0..160)
            .flat_map(|y| (0..256).map(move |x| (x, y)))
            .filter(|&(x, y)| a.get(x, y) != c.get(x, y))
            .count();
        assert!(
            differ > 256 * 160 / 4,
            "another seed, another face ({differ})"
        );
        // Print has edges: many strong horizontal steps.
        let edges = (0..160)
            .flat_map(|y| (1..256).map(move |x| (x, y)))
            .filter(|&(x, y)| (color::luma(a.get(x, y)) - color::luma(a.get(x - 1, y))).abs() > 0.2)
            .count();
        assert!(edges > 100, "{edges} edges");
    }

    #[test]
    fn photo_crop_keeps_the_size_asked() {
        let lib = library();
        let t = photo_crop(&lib.photos[0], 90, 30, &mut SmallRng::seed_from_u64(1));
        assert_eq!((t.w, t.h), (90, 30));
    }
}
