//! Specular glare: the bright, washed-out spot that a ring light leaves on shrink film, cans and
//! glossy cartons, where the artwork (and its colour) disappears. Drawn only on pixels the item owns,
//! so masks are unchanged.

use rand::Rng;

use super::color;
use super::render::Canvas;

/// Adds glare spots to the items of `canvas` (owner index k has gloss `gloss[k]`, 0..1).
pub fn add<R: Rng>(canvas: &mut Canvas, gloss: &[f32], rng: &mut R) {
    let (w, h) = (canvas.w, canvas.h);
    // Each item's pixels, in one pass over the owner map.
    let mut pixels: Vec<Vec<usize>> = vec![Vec::new(); gloss.len()];
    for (i, &o) in canvas.owner.iter().enumerate() {
        if let Some(p) = pixels.get_mut(o as usize) {
            p.push(i);
        }
    }
    for (k, &g) in gloss.iter().enumerate() {
        if !rng.random_bool((g as f64 * 0.6).clamp(0.0, 1.0)) {
            continue;
        }
        let owned = &pixels[k];
        if owned.len() < 30 {
            continue;
        }
        let centre = owned[rng.random_range(0..owned.len())];
        let (cx, cy) = ((centre % w) as f32, (centre / w) as f32);
        let r = rng.random_range(0.08..0.3) * (owned.len() as f32).sqrt() + 1.5;
        // Elongated along a random direction, as a reflected tube or window would be.
        let a: f32 = rng.random_range(0.0..std::f32::consts::PI);
        let (ca, sa) = (a.cos(), a.sin());
        let stretch = rng.random_range(1.0..3.0f32);
        let peak = rng.random_range(0.4..0.95f32);
        let reach = (r * stretch * 2.5) as isize + 1;
        let (x0, x1) = (
            (cx as isize - reach).max(0),
            (cx as isize + reach).min(w as isize - 1),
        );
        let (y0, y1) = (
            (cy as isize - reach).max(0),
            (cy as isize + reach).min(h as isize - 1),
        );
        for y in y0..=y1 {
            for x in x0..=x1 {
                let i = y as usize * w + x as usize;
                if canvas.owner[i] as usize != k {
                    continue;
                }
                let (dx, dy) = (x as f32 - cx, y as f32 - cy);
                let (u, v) = ((dx * ca + dy * sa) / stretch, -dx * sa + dy * ca);
                let t = peak * (-(u * u + v * v) / (2.0 * r * r)).exp();
                canvas.rgb[i] = color::mix(canvas.rgb[i], [0.98, 0.98, 0.97], t);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{rngs::SmallRng, SeedableRng};

    #[test]
    fn glare_brightens_only_the_glossy_items_own_pixels() {
        let (w, h) = (80, 60);
        let mut c = Canvas::new(w, h, [0.1; 3]);
        for y in 10..50 {
            for x in 10..40 {
                c.owner[y * w + x] = 0;
                c.rgb[y * w + x] = [0.2, 0.3, 0.6];
            }
            for x in 40..70 {
                c.owner[y * w + x] = 1;
                c.rgb[y * w + x] = [0.2, 0.3, 0.6];
            }
        }
        let before = c.clone();
        // Gloss 1 glares with probability 0.6: take the first seed that does, so the pixel checks
        // below always run on a canvas with glare.
        let glared = (0..20)
            .map(|seed| {
                let mut d = before.clone();
                add(&mut d, &[1.0, 0.0], &mut SmallRng::seed_from_u64(seed));
                d
            })
            .find(|d| d.rgb != before.rgb)
            .expect("no seed of 20 glared");
        for i in 0..w * h {
            if glared.rgb[i] != before.rgb[i] {
                assert_eq!(glared.owner[i], 0, "glare outside the glossy item");
                assert!(color::luma(glared.rgb[i]) > color::luma(before.rgb[i]));
            }
        }
        assert_eq!(glared.owner, before.owner);
        // A matte item never glares.
        for seed in 0..20 {
            let mut d = before.clone();
            add(&mut d, &[0.0, 0.0], &mut SmallRng::seed_from_u64(seed));
            assert_eq!(d.rgb, before.rgb);
        }
    }
}
