//! Printed text on packaging: words to print (brand names, flavours, claims, weights, nutrition rows)
//! and drawing them with a real font's anti-aliased glyph outlines onto a [`Texture`].

use ab_glyph::{point, Font, FontVec, PxScale, ScaleFont};
use rand::Rng;

use super::color::Rgb;
use super::texture::Texture;

/// Whether `font` has glyphs for the letters and digits packaging prints.
pub fn covers_latin(font: &FontVec) -> bool {
    "AaBbEeMmSsz059%".chars().all(|c| font.glyph_id(c).0 != 0)
}

/// Width in pixels of `text` at `px` pixels per em, kerning included.
pub fn width(font: &FontVec, text: &str, px: f32) -> f32 {
    let f = font.as_scaled(PxScale::from(px));
    let mut w = 0.0;
    let mut prev = None;
    for c in text.chars() {
        let id = f.glyph_id(c);
        if let Some(p) = prev {
            w += f.kern(p, id);
        }
        w += f.h_advance(id);
        prev = Some(id);
    }
    w
}

/// Draws `text` with its baseline at `(x, baseline)`; returns the advance width. Glyph coverage is
/// the alpha, so edges are anti-aliased like print seen through a lens.
pub fn draw(
    t: &mut Texture,
    font: &FontVec,
    text: &str,
    x: f32,
    baseline: f32,
    px: f32,
    c: Rgb,
) -> f32 {
    let f = font.as_scaled(PxScale::from(px));
    let mut caret = x;
    let mut prev = None;
    for ch in text.chars() {
        let id = f.glyph_id(ch);
        if let Some(p) = prev {
            caret += f.kern(p, id);
        }
        let glyph = id.with_scale_and_position(px, point(caret, baseline));
        caret += f.h_advance(id);
        prev = Some(id);
        if let Some(o) = font.outline_glyph(glyph) {
            let b = o.px_bounds();
            o.draw(|gx, gy, cov| {
                let (px_, py_) = (b.min.x as i64 + gx as i64, b.min.y as i64 + gy as i64);
                if px_ >= 0 && py_ >= 0 && (px_ as usize) < t.w && (py_ as usize) < t.h {
                    t.blend(px_ as usize, py_ as usize, c, cov.min(1.0));
                }
            });
        }
    }
    caret - x
}

/// The largest size (at most `max_px`) at which `text` fits in `max_w` pixels.
pub fn fit(font: &FontVec, text: &str, max_w: f32, max_px: f32) -> f32 {
    let w = width(font, text, max_px);
    if w <= max_w || w <= 0.0 {
        max_px
    } else {
        max_px * max_w / w
    }
}

const ONSETS: &[&str] = &[
    "b", "br", "c", "ch", "cr", "d", "f", "fl", "g", "gr", "h", "j", "k", "kl", "l", "m", "n", "p",
    "pr", "qu", "r", "s", "sn", "st", "t", "tr", "v", "w", "z",
];
const VOWELS: &[&str] = &["a", "e", "i", "o", "u", "ai", "ea", "oo", "y", "ou"];
const CODAS: &[&str] = &[
    "", "", "", "n", "r", "s", "x", "k", "l", "m", "tt", "sh", "nd",
];

/// An invented brand name of two or three syllables.
pub fn brand<R: Rng>(rng: &mut R) -> String {
    let mut s = String::new();
    for _ in 0..rng.random_range(2..=3) {
        s.push_str(ONSETS[rng.random_range(0..ONSETS.len())]);
        s.push_str(VOWELS[rng.random_range(0..VOWELS.len())]);
        s.push_str(CODAS[rng.random_range(0..CODAS.len())]);
    }
    let mut c = s.chars();
    let first = c.next().map(|f| f.to_ascii_uppercase()).unwrap_or('X');
    let rest: String = c.collect();
    match rng.random_range(0..4) {
        0 => format!("{first}{rest}").to_uppercase(),
        1 => format!("{first}{rest}").to_lowercase(),
        _ => format!("{first}{rest}"),
    }
}

const FLAVOURS: &[&str] = &[
    "Strawberry",
    "Vanilla",
    "Sea Salt",
    "Tomato",
    "Lemon",
    "Chocolate",
    "Mint",
    "Paprika",
    "Honey",
    "Coconut",
    "Original",
    "Barbecue",
    "Mango",
    "Cherry",
    "Hazelnut",
    "Chili",
    "Garlic",
    "Peach",
    "Caramel",
    "Espresso",
    "Oat",
    "Apple",
    "Orange",
    "Cheese",
    "Onion",
    "Basil",
    "Ginger",
    "Berry",
    "Kakao",
    "Erdbeere",
    "Citron",
    "Fraise",
    "Limone",
    "Pomodoro",
    "Naturel",
    "Classic",
];
const CLAIMS: &[&str] = &[
    "NEW",
    "ORGANIC",
    "100% NATURAL",
    "NO ADDED SUGAR",
    "GLUTEN FREE",
    "FAMILY PACK",
    "EXTRA",
    "LIGHT",
    "ZERO",
    "PREMIUM",
    "BIO",
    "VEGAN",
    "HIGH PROTEIN",
    "WHOLE GRAIN",
    "LIMITED EDITION",
    "FRESH",
    "CRISPY",
    "NEU",
    "NOUVEAU",
    "SPECIAL",
    "RICH IN FIBRE",
    "SINCE 1923",
    "MULTIPACK",
    "RECYCLABLE",
    "LACTOSE FREE",
    "WITH VITAMIN C",
    "Best before: see lid",
    "Keep cool and dry",
];
const NUTRIENTS: &[&str] = &[
    "Energy",
    "Fat",
    "of which saturates",
    "Carbohydrate",
    "of which sugars",
    "Fibre",
    "Protein",
    "Salt",
    "Sodium",
    "Calcium",
];
const WORDS: &[&str] = &[
    "water",
    "sugar",
    "wheat",
    "flour",
    "milk",
    "salt",
    "oil",
    "sunflower",
    "cocoa",
    "butter",
    "egg",
    "yeast",
    "starch",
    "natural",
    "flavouring",
    "acid",
    "citric",
    "emulsifier",
    "lecithin",
    "soya",
    "may",
    "contain",
    "traces",
    "of",
    "nuts",
    "and",
    "rice",
    "corn",
    "extract",
    "vitamin",
    "powder",
];

pub fn flavour<R: Rng>(rng: &mut R) -> &'static str {
    FLAVOURS[rng.random_range(0..FLAVOURS.len())]
}

pub fn claim<R: Rng>(rng: &mut R) -> &'static str {
    CLAIMS[rng.random_range(0..CLAIMS.len())]
}

/// A net quantity as printed: "500 g", "1.5 L", "6 x 330 ml".
pub fn quantity<R: Rng>(rng: &mut R) -> String {
    match rng.random_range(0..5) {
        0 => format!(
            "{} g",
            [100, 125, 150, 200, 250, 400, 500, 750, 1000][rng.random_range(0..9)]
        ),
        1 => format!("{} ml", [200, 250, 330, 500, 750][rng.random_range(0..5)]),
        2 => format!("{}.{} L", rng.random_range(1..3), rng.random_range(0..10)),
        3 => format!(
            "{} x {} g",
            rng.random_range(2..13),
            rng.random_range(10..60)
        ),
        _ => format!("e {} g", rng.random_range(40..900)),
    }
}

/// One nutrition table row: name and amount.
pub fn nutrient_row<R: Rng>(rng: &mut R, i: usize) -> (String, String) {
    let name = NUTRIENTS[i % NUTRIENTS.len()];
    let amount = if i == 0 {
        let kj = rng.random_range(150..2300);
        format!("{kj} kJ / {} kcal", kj * 10 / 42)
    } else {
        format!("{}.{} g", rng.random_range(0..60), rng.random_range(0..10))
    };
    (name.to_string(), amount)
}

/// A run of ingredient-list words, about `n` of them.
pub fn ingredients<R: Rng>(rng: &mut R, n: usize) -> String {
    let mut s = String::from("Ingredients: ");
    for k in 0..n {
        if k > 0 {
            s.push_str(if rng.random_bool(0.2) { ", " } else { " " });
        }
        s.push_str(WORDS[rng.random_range(0..WORDS.len())]);
    }
    s
}

/// A price tag: "2.49", "€ 1,99", "-30%".
pub fn price<R: Rng>(rng: &mut R) -> String {
    let (a, b) = (rng.random_range(0..20), rng.random_range(0..100));
    match rng.random_range(0..4) {
        0 => format!("€ {a},{b:02}"),
        1 => format!("${a}.{b:02}"),
        2 => format!("-{}%", rng.random_range(1..7) * 10),
        _ => format!("{a}.{b:02}"),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand::{rngs::SmallRng, SeedableRng};

    /// DejaVu Sans from Debian's fonts-dejavu-core (`.ci/run` installs it).
    pub fn system_font_path() -> std::path::PathBuf {
        let p = std::path::PathBuf::from("/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf");
        assert!(
            p.exists(),
            "{} is missing: apt-get install fonts-dejavu-core",
            p.display()
        );
        p
    }

    pub fn system_font() -> FontVec {
        FontVec::try_from_vec(std::fs::read(system_font_path()).unwrap()).unwrap()
    }

    #[test]
    fn draws_real_glyphs_inside_their_advance() {
        let font = system_font();
        assert!(covers_latin(&font));
        let mut t = Texture::filled(200, 60, [1.0; 3]);
        let w = draw(&mut t, &font, "Hello 42%", 10.0, 40.0, 30.0, [0.0; 3]);
        assert!((w - width(&font, "Hello 42%", 30.0)).abs() < 1e-3);
        assert!(w > 60.0 && w < 190.0, "{w}");
        // Ink lies between the caret's start and end, above the baseline (no descenders here).
        let mut dark = 0;
        for y in 0..60 {
            for x in 0..200 {
                if t.get(x, y)[0] < 0.5 {
                    dark += 1;
                    assert!((8..=(12 + w as usize)).contains(&x), "ink at x {x}");
                    assert!((10..=41).contains(&y), "ink at y {y}");
                }
            }
        }
        assert!(dark > 200, "{dark} dark pixels");
        let px = fit(&font, "Hello 42%", 50.0, 30.0);
        assert!((width(&font, "Hello 42%", px) - 50.0).abs() < 1.0);
    }

    #[test]
    fn words_are_deterministic_for_a_seed() {
        let a: Vec<String> = (0..5)
            .map(|_| brand(&mut SmallRng::seed_from_u64(3)))
            .collect();
        assert!(a.windows(2).all(|w| w[0] == w[1]));
        let mut rng = SmallRng::seed_from_u64(4);
        assert!(!brand(&mut rng).is_empty());
        assert!(ingredients(&mut rng, 6).starts_with("Ingredients: "));
        assert!(nutrient_row(&mut rng, 0).1.contains("kJ"));
    }
}
