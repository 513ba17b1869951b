//! The tote seen from above: outer rim, four walls in perspective (trapezoids between the rim and the
//! floor), and a floor of plastic, cardboard liner, wood or paper. Returns where items may lie.

use rand::Rng;

use super::color::{self, Rgb};
use super::noise::Fbm;
use super::render::Canvas;

/// The tote floor in pixels: items are centred inside it.
#[derive(Debug, Clone, Copy)]
pub struct Floor {
    pub x0: f32,
    pub y0: f32,
    pub x1: f32,
    pub y1: f32,
}

#[derive(Debug, Clone, Copy)]
enum FloorKind {
    Plastic,
    Cardboard,
    Wood,
    Paper,
}

fn tote_colour<R: Rng>(rng: &mut R) -> Rgb {
    match rng.random_range(0..10) {
        0..3 => {
            let v = rng.random_range(0.35..0.62);
            [v, v, v * rng.random_range(0.98..1.06)]
        }
        3..5 => {
            let v = rng.random_range(0.06..0.16);
            [v, v, v * 1.05]
        }
        5..8 => color::hsv(
            rng.random_range(0.56..0.63),
            rng.random_range(0.45..0.85),
            rng.random_range(0.3..0.62),
        ),
        8 => color::hsv(
            rng.random_range(0.28..0.42),
            rng.random_range(0.3..0.6),
            rng.random_range(0.25..0.5),
        ),
        _ => color::hsv(
            rng.random_range(0.0..0.1),
            rng.random_range(0.5..0.85),
            rng.random_range(0.45..0.75),
        ),
    }
}

/// Paints a tote over the whole canvas; `light` is the direction light comes from (unit, image plane).
/// `camouflage`: a tote colour to use instead of a random one, with a floor of the same plastic (items
/// the colour of their bin).
pub fn draw<R: Rng>(
    canvas: &mut Canvas,
    rng: &mut R,
    light: [f32; 2],
    camouflage: Option<Rgb>,
) -> Floor {
    let (w, h) = (canvas.w as f32, canvas.h as f32);
    let s = w / 640.0;
    let tote = camouflage.unwrap_or_else(|| tote_colour(rng));
    // Either the whole tote with some of the grid around it, or a closer view that crops the rim.
    let margin = |rng: &mut R| {
        if rng.random_bool(0.45) {
            rng.random_range(2.0..40.0) * s
        } else {
            rng.random_range(-14.0..2.0) * s
        }
    };
    let outer = [margin(rng), margin(rng), w - margin(rng), h - margin(rng)];
    let rim = rng.random_range(7.0..18.0) * s;
    let wall_base = rng.random_range(22.0..60.0) * s;
    // Unequal walls: the camera is rarely exactly above the tote centre.
    let (skew_x, skew_y) = (
        rng.random_range(-0.5..0.5f32),
        rng.random_range(-0.5..0.5f32),
    );
    let walls = [
        wall_base * (1.0 + skew_x),
        wall_base * (1.0 + skew_y),
        wall_base * (1.0 - skew_x),
        wall_base * (1.0 - skew_y),
    ];
    let inner = [
        outer[0] + rim,
        outer[1] + rim,
        outer[2] - rim,
        outer[3] - rim,
    ];
    let floor = [
        inner[0] + walls[0],
        inner[1] + walls[1],
        inner[2] - walls[2],
        inner[3] - walls[3],
    ];

    let mat = FloorMaterial::random(rng, tote, s, camouflage.is_some());
    let outside = {
        let v = rng.random_range(0.1..0.35);
        [v, v, v * 1.04]
    };
    let grain = mat.grain;
    let dirt = Fbm {
        seed: rng.random(),
        frequency: 1.0 / 90.0,
        octaves: 3,
    };
    let dirt_amount = rng.random_range(0.0..0.25f32);
    let rib_period = mat.rib_period;

    for y in 0..canvas.h {
        for x in 0..canvas.w {
            let (px, py) = (x as f32 + 0.5, y as f32 + 0.5);
            let g = grain.at(px, py) - 0.5;
            let c = if px >= floor[0] && px < floor[2] && py >= floor[1] && py < floor[3] {
                let base = mat.at(px - floor[0], py - floor[1], g);
                // Shade toward the walls: the floor's corners see less light.
                let edge = (px - floor[0])
                    .min(floor[2] - px)
                    .min(py - floor[1])
                    .min(floor[3] - py);
                let ao = 1.0 - 0.25 * (1.0 - (edge / (25.0 * s)).min(1.0));
                color::scale(base, ao)
            } else if px >= inner[0] && px < inner[2] && py >= inner[1] && py < inner[3] {
                // Which wall: the side this pixel has travelled farthest into, relative to its depth.
                let cand = [
                    ((floor[0] - px) / walls[0], [1.0, 0.0], py),
                    ((floor[1] - py) / walls[1], [0.0, 1.0], px),
                    ((px - floor[2]) / walls[2], [-1.0, 0.0], py),
                    ((py - floor[3]) / walls[3], [0.0, -1.0], px),
                ];
                let (t, normal, along) =
                    cand.iter()
                        .copied()
                        .fold(
                            (f32::MIN, [0.0, 0.0], 0.0),
                            |a, b| if b.0 > a.0 { b } else { a },
                        );
                let facing = normal[0] * light[0] + normal[1] * light[1];
                let rib = if ((along / rib_period).fract()) < 0.25 {
                    1.07
                } else {
                    1.0
                };
                let depth = 0.72 + 0.28 * t.clamp(0.0, 1.0);
                color::scale(tote, (0.85 + 0.3 * facing) * depth * rib * (1.0 + 0.04 * g))
            } else if px >= outer[0] && px < outer[2] && py >= outer[1] && py < outer[3] {
                let d = (px - outer[0])
                    .min(outer[2] - px)
                    .min(py - outer[1])
                    .min(outer[3] - py);
                let lip = if d > rim * 0.75 { 1.25 } else { 1.12 };
                color::scale(tote, lip * (1.0 + 0.04 * g))
            } else {
                let grid =
                    if ((px / (50.0 * s)).fract() < 0.08) || ((py / (50.0 * s)).fract() < 0.08) {
                        0.6
                    } else {
                        1.0
                    };
                color::scale(outside, grid * (1.0 + 0.1 * g))
            };
            let dirt_k = 1.0 - dirt_amount * (dirt.at(px, py) - 0.4).max(0.0);
            canvas.rgb[y * canvas.w + x] = color::scale(c, dirt_k);
        }
    }
    Floor {
        x0: floor[0].max(0.0),
        y0: floor[1].max(0.0),
        x1: floor[2].min(w),
        y1: floor[3].min(h),
    }
}

/// What the floor is made of, and how to paint a point of it.
#[derive(Debug, Clone, Copy)]
pub struct FloorMaterial {
    kind: FloorKind,
    colour: Rgb,
    grain: Fbm,
    wood: Fbm,
    rib_period: f32,
    ribs: bool,
    plank: f32,
    wood_vertical: bool,
}

impl FloorMaterial {
    /// `tote` is the tote colour (a plastic floor is the same plastic; `plastic` forces one); `s` is
    /// pixels per reference pixel.
    pub fn random<R: Rng>(rng: &mut R, tote: Rgb, s: f32, plastic: bool) -> Self {
        // Drawn even when forced: the scene sets made with camouflage (stage 17's) stay reproducible.
        let roll = rng.random_range(0..20);
        let kind = match roll {
            _ if plastic => FloorKind::Plastic,
            0..12 => FloorKind::Plastic,
            12..15 => FloorKind::Cardboard,
            15..17 => FloorKind::Wood,
            _ => FloorKind::Paper,
        };
        let colour = match kind {
            FloorKind::Plastic => color::scale(tote, rng.random_range(0.8..1.0)),
            FloorKind::Cardboard => color::hsv(
                rng.random_range(0.07..0.1),
                rng.random_range(0.35..0.55),
                rng.random_range(0.5..0.72),
            ),
            FloorKind::Wood => color::hsv(
                rng.random_range(0.06..0.11),
                rng.random_range(0.3..0.6),
                rng.random_range(0.45..0.8),
            ),
            FloorKind::Paper => {
                let v = rng.random_range(0.7..0.92);
                [v, v, v * rng.random_range(0.94..1.0)]
            }
        };
        Self {
            kind,
            colour,
            grain: Fbm {
                seed: rng.random(),
                frequency: 0.35,
                octaves: 2,
            },
            wood: Fbm {
                seed: rng.random(),
                frequency: 1.0 / 40.0,
                octaves: 3,
            },
            rib_period: rng.random_range(14.0..30.0) * s,
            ribs: matches!(kind, FloorKind::Plastic) && rng.random_bool(0.4),
            plank: rng.random_range(60.0..140.0) * s,
            wood_vertical: rng.random_bool(0.5),
        }
    }

    /// Colour at floor coordinates (px, py); `g` is fine grain noise centred on 0.
    pub fn at(&self, px: f32, py: f32, g: f32) -> Rgb {
        match self.kind {
            FloorKind::Plastic => {
                let rib = if self.ribs && (px / self.rib_period).fract() < 0.12 {
                    0.9
                } else {
                    1.0
                };
                color::scale(self.colour, rib * (1.0 + 0.05 * g))
            }
            FloorKind::Cardboard => color::scale(self.colour, 1.0 + 0.12 * g),
            FloorKind::Paper => color::scale(self.colour, 1.0 + 0.04 * g),
            FloorKind::Wood => {
                let (a, b) = if self.wood_vertical {
                    (px, py)
                } else {
                    (py, px)
                };
                let seam = (a / self.plank).fract() < 0.02;
                let stripes =
                    0.5 + 0.5 * ((a * 0.25 + 8.0 * self.wood.at(a * 0.2, b * 0.02)) * 0.7).sin();
                color::scale(
                    self.colour,
                    if seam {
                        0.6
                    } else {
                        0.85 + 0.2 * stripes + 0.05 * g
                    },
                )
            }
        }
    }
}

/// Fills the canvas with a floor only (patch photos on a tote-like background).
pub fn fill_floor<R: Rng>(canvas: &mut Canvas, rng: &mut R) {
    let tote = tote_colour(rng);
    let mat = FloorMaterial::random(rng, tote, canvas.w as f32 / 640.0, false);
    for y in 0..canvas.h {
        for x in 0..canvas.w {
            let (px, py) = (x as f32 + 0.5, y as f32 + 0.5);
            let g = mat.grain.at(px, py) - 0.5;
            canvas.rgb[y * canvas.w + x] = mat.at(px, py, g);
        }
    }
}
