//! One bin scene: which SKUs go in (targets, look-alikes, distractors), where each instance lies (easy:
//! a few items apart; hard: many, packed in rows, overlapping and stacked, or dropped into heaps),
//! drawing in stacking order, and the visible mask of every instance after occlusion.

use anyhow::Result;
use image::RgbImage;
use rand::seq::SliceRandom;
use rand::Rng;

use super::bin;
use super::camera::{self, Look};
use super::glare;
use super::perspective::{self, Homography};
use super::product::Sku;
use super::render::{self, Canvas, Item, Lighting};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Difficulty {
    Easy,
    Hard,
}

impl Difficulty {
    pub fn as_str(self) -> &'static str {
        match self {
            Difficulty::Easy => "easy",
            Difficulty::Hard => "hard",
        }
    }
}

/// What a scene is drawn from and at what size.
pub struct SceneSpec<'a> {
    pub skus: &'a [Sku],
    pub width: usize,
    pub height: usize,
    pub difficulty: Difficulty,
    /// The first target SKU (so that a run covers every SKU).
    pub lead_sku: usize,
    /// A tote of the lead SKU's packaging colour: only its edges separate it from the floor (meant as
    /// a hard case for masks; stage 15 turned out no worse on it, docs/TRAINING.md).
    pub camouflage: bool,
    /// Draw the scene with the wider camera and scene model of `synth --realism`: item scale 0.55x to
    /// 1.45x, harder and softer shadows, glare, camera tilt and [`Look::realistic`].
    pub realistic: bool,
    /// A monochrome camera (realistic scenes only).
    pub grayscale: bool,
    /// Hard scenes only: the items dropped into one to three heaps instead of spread over the floor,
    /// so that many lie partly under others (`synth --heap-fraction`).
    pub heaped: bool,
}

/// One instance in the finished image.
#[derive(Debug, Clone)]
pub struct Instance {
    /// Index into the catalogue.
    pub sku: usize,
    /// Row-major 0/1 visible mask.
    pub mask: Vec<u8>,
    pub visible: usize,
    /// Pixels it would cover with nothing on top.
    pub unoccluded: usize,
}

pub struct Scene {
    pub image: RgbImage,
    /// Bottom to top; fully hidden instances are left out.
    pub instances: Vec<Instance>,
}

/// SKUs related by recolouring (parent and variants) of `i`.
fn family(skus: &[Sku], i: usize) -> Vec<usize> {
    let root = skus[i].variant_of.unwrap_or(i);
    (0..skus.len())
        .filter(|&j| j != i && (j == root || skus[j].variant_of == Some(root)))
        .collect()
}

/// The SKU index of each instance, in no particular order.
fn pick_items<R: Rng>(spec: &SceneSpec, rng: &mut R) -> Vec<usize> {
    let n = spec.skus.len();
    let hard = spec.difficulty == Difficulty::Hard;
    let total = if hard {
        rng.random_range(8..=20)
    } else {
        rng.random_range(2..=6)
    };
    let n_main = if hard {
        rng.random_range(1..=4)
    } else {
        rng.random_range(1..=2)
    }
    .min(n);
    let mut chosen = vec![spec.lead_sku % n];
    while chosen.len() < n_main {
        let j = rng.random_range(0..n);
        if !chosen.contains(&j) {
            chosen.push(j);
        }
    }
    let mut extras = Vec::new();
    for &m in &chosen {
        let fam = family(spec.skus, m);
        if !fam.is_empty() && rng.random_bool(0.6) {
            let f = fam[rng.random_range(0..fam.len())];
            if !chosen.contains(&f) && !extras.contains(&f) {
                extras.push(f);
            }
        }
    }
    let n_distractors = if hard {
        rng.random_range(1..=3)
    } else {
        rng.random_range(0..=1)
    };
    for _ in 0..n_distractors {
        let j = rng.random_range(0..n);
        if !chosen.contains(&j) && !extras.contains(&j) {
            extras.push(j);
        }
    }
    // One or two of each extra; the targets share the rest, each at least once.
    let mut items: Vec<usize> = Vec::with_capacity(total);
    for &e in &extras {
        let k = if hard { rng.random_range(1..=2) } else { 1 };
        items.extend(std::iter::repeat_n(e, k));
    }
    items.truncate(total.saturating_sub(chosen.len()));
    items.extend(chosen.iter().copied());
    while items.len() < total {
        items.push(chosen[rng.random_range(0..chosen.len())]);
    }
    items
}

struct Placed {
    sku: usize,
    cx: f32,
    cy: f32,
    angle: f32,
    scale: f32,
    radius: f32,
    lift: f32,
}

fn random_angle<R: Rng>(rng: &mut R) -> f32 {
    if rng.random_bool(0.35) {
        // Items tend to settle along the tote walls.
        rng.random_range(0..4) as f32 * std::f32::consts::FRAC_PI_2 + rng.random_range(-0.12..0.12)
    } else {
        rng.random_range(0.0..std::f32::consts::TAU)
    }
}

fn place<R: Rng>(
    spec: &SceneSpec,
    items: &[usize],
    floor: &bin::Floor,
    zoom_factor: f32,
    rng: &mut R,
) -> Vec<Placed> {
    let hard = spec.difficulty == Difficulty::Hard;
    let s = spec.width as f32 / 640.0 * zoom_factor;
    let zoom = if hard {
        rng.random_range(0.7..1.05)
    } else {
        rng.random_range(0.85..1.3)
    } * s;
    let mut placed: Vec<Placed> = Vec::new();
    let in_floor = |rng: &mut R, r: f32| point_on_floor(floor, floor_margin(floor, r), rng);
    let heaps = (hard && spec.heaped).then(|| Heaps::draw(spec, items, floor, zoom, rng));
    // Hard scenes: some targets packed side by side in a row, as stock is put away.
    let mut row: Option<(f32, f32, f32, usize)> = None;
    for (k, &sku) in items.iter().enumerate() {
        let sk = &spec.skus[sku];
        let scale = zoom * rng.random_range(0.93..1.07);
        let radius = footprint(sk) * 1.15 * scale;
        let (cx, cy, angle) = if let Some(heaps) = &heaps {
            let (x, y) = heaps.position(floor, radius, rng);
            (x, y, random_angle(rng))
        } else if hard {
            let same_as_prev = k > 0 && items[k - 1] == sku;
            match row {
                Some((x, y, a, prev)) if same_as_prev && prev == sku && rng.random_bool(0.7) => {
                    let step = 2.0 * sk.half[1] * scale * rng.random_range(1.0..1.08);
                    let (nx, ny) = (x - a.sin() * step, y + a.cos() * step);
                    let a2 = a + rng.random_range(-0.06..0.06);
                    if nx > floor.x0 && nx < floor.x1 && ny > floor.y0 && ny < floor.y1 {
                        (nx, ny, a2)
                    } else {
                        let (x, y) = in_floor(rng, radius);
                        (x, y, random_angle(rng))
                    }
                }
                _ => {
                    let (x, y) = in_floor(rng, radius);
                    (x, y, random_angle(rng))
                }
            }
        } else {
            // Easy scenes: keep items apart (a little overlap at most).
            let mut best = None;
            let mut best_gap = f32::MIN;
            for _ in 0..40 {
                let (x, y) = in_floor(rng, radius * 2.0);
                let gap = placed
                    .iter()
                    .map(|p| {
                        ((p.cx - x).hypot(p.cy - y) - 0.9 * (p.radius + radius))
                            / (p.radius + radius)
                    })
                    .fold(f32::MAX, f32::min);
                if gap > best_gap {
                    best_gap = gap;
                    best = Some((x, y));
                }
                if gap > 0.2 {
                    break;
                }
            }
            let (x, y) = best.unwrap_or_else(|| in_floor(rng, radius));
            if best_gap < -0.1 {
                continue;
            }
            (x, y, random_angle(rng))
        };
        row = Some((cx, cy, angle, sku));
        // Lying on what is already there: its height is how tall those items are.
        let lift = placed
            .iter()
            .filter(|p| (p.cx - cx).hypot(p.cy - cy) < 0.8 * (p.radius + radius))
            .map(|p| p.lift + spec.skus[p.sku].height * 0.7)
            .fold(0.0, f32::max)
            .min(120.0);
        placed.push(Placed {
            sku,
            cx,
            cy,
            angle,
            scale,
            radius,
            lift,
        });
    }
    placed
}

/// An item's size at scale 1: the geometric mean of its half extents.
fn footprint(sku: &Sku) -> f32 {
    (sku.half[0] * sku.half[1]).sqrt()
}

/// A uniform point on the floor at least `margin` inside its edges.
fn point_on_floor<R: Rng>(floor: &bin::Floor, margin: f32, rng: &mut R) -> (f32, f32) {
    (
        rng.random_range(floor.x0 + margin..=floor.x1 - margin),
        rng.random_range(floor.y0 + margin..=floor.y1 - margin),
    )
}

/// How far inside the floor's edges an item of `radius` is centred.
fn floor_margin(floor: &bin::Floor, radius: f32) -> f32 {
    (radius * 0.5)
        .min((floor.x1 - floor.x0) * 0.45)
        .min((floor.y1 - floor.y0) * 0.45)
}

/// Where the items of a heaped scene go: one to three heap centres on the floor, each item near one of
/// them (a Gaussian spread that grows with the items' size and the heap's item count; the visible
/// fractions it gives are in docs/DATA.md).
struct Heaps {
    centres: Vec<(f32, f32)>,
    spread: f32,
}

impl Heaps {
    fn draw<R: Rng>(
        spec: &SceneSpec,
        items: &[usize],
        floor: &bin::Floor,
        zoom: f32,
        rng: &mut R,
    ) -> Heaps {
        let mean_radius = items
            .iter()
            .map(|&k| footprint(&spec.skus[k]) * zoom)
            .sum::<f32>()
            / items.len().max(1) as f32;
        let n = rng.random_range(1..=3usize);
        let margin = (1.5 * mean_radius)
            .min((floor.x1 - floor.x0) * 0.3)
            .min((floor.y1 - floor.y0) * 0.3);
        let centres = (0..n).map(|_| point_on_floor(floor, margin, rng)).collect();
        // Fewer heaps hold more items each, so they spread wider.
        let per_heap = items.len() as f32 / n as f32;
        Heaps {
            centres,
            spread: mean_radius * rng.random_range(0.55..0.85) * per_heap.sqrt(),
        }
    }

    /// A point near one of the centres, kept on the floor.
    fn position<R: Rng>(&self, floor: &bin::Floor, radius: f32, rng: &mut R) -> (f32, f32) {
        let (x, y) = self.centres[rng.random_range(0..self.centres.len())];
        // An isotropic 2-D Gaussian offset: Box-Muller's radius and a uniform angle.
        let u: f32 = rng.random_range(f32::EPSILON..1.0);
        let t: f32 = rng.random_range(0.0..std::f32::consts::TAU);
        let r = (-2.0 * u.ln()).sqrt() * self.spread;
        let m = floor_margin(floor, radius);
        (
            (x + r * t.cos()).clamp(floor.x0 + m, floor.x1 - m),
            (y + r * t.sin()).clamp(floor.y0 + m, floor.y1 - m),
        )
    }
}

pub fn render<R: Rng>(spec: &SceneSpec, rng: &mut R) -> Result<Scene> {
    let (w, h) = (spec.width, spec.height);
    let la: f32 = rng.random_range(0.0..std::f32::consts::TAU);
    let mut light = Lighting {
        dir: [la.cos(), la.sin()],
        length: rng.random_range(0.1..0.45),
        strength: rng.random_range(0.2..0.5),
        softness: rng.random_range(1.5..7.0),
    };
    // Realistic scenes draw their extra parameters after the usual ones, so that turning the option
    // off leaves every other scene as it was.
    let zoom_factor = if spec.realistic {
        light.strength = rng.random_range(0.12..0.65);
        light.softness = rng.random_range(0.4..10.0);
        rng.random_range(0.55f32.ln()..1.45f32.ln()).exp()
    } else {
        1.0
    };
    let mut canvas = Canvas::new(w, h, [0.0; 3]);
    // Light comes from the side opposite to where shadows fall.
    let camouflage = spec.camouflage.then(|| {
        let c = spec.skus[spec.lead_sku].face.dominant();
        let v = rng.random_range(0.85..1.1f32);
        c.map(|x| (x * v * rng.random_range(0.95..1.05f32)).clamp(0.0, 1.0))
    });
    let floor = bin::draw(&mut canvas, rng, [-light.dir[0], -light.dir[1]], camouflage);
    let mut items = pick_items(spec, rng);
    items.shuffle(rng);
    let placed = place(spec, &items, &floor, zoom_factor, rng);
    let camera = [
        w as f32 * rng.random_range(0.4..0.6),
        h as f32 * rng.random_range(0.4..0.6),
    ];
    let camera_height = rng.random_range(700.0..1100.0) * w as f32 / 640.0;
    let mut unoccluded = Vec::with_capacity(placed.len());
    for (k, p) in placed.iter().enumerate() {
        let item = Item {
            sku: &spec.skus[p.sku],
            cx: p.cx,
            cy: p.cy,
            angle: p.angle,
            // Stacked items are nearer the camera, so they look bigger.
            scale: p.scale * (1.0 + p.lift * p.scale / camera_height),
            lift: p.lift,
            camera,
            camera_height,
            brightness: rng.random_range(0.85..1.12),
            seed: rng.random(),
        };
        unoccluded.push(render::draw_item(&mut canvas, &item, &light, k as u16));
    }
    if spec.realistic {
        let gloss: Vec<f32> = placed.iter().map(|p| spec.skus[p.sku].gloss).collect();
        glare::add(&mut canvas, &gloss, rng);
        if rng.random_bool(0.7) {
            let hm = Homography::random_tilt(rng, w, h, 0.12);
            canvas = perspective::warp(&canvas, &hm);
            // Unoccluded areas scale with the view: by the image area over the source quad's.
            let k = perspective::area_ratio(&hm, w, h);
            for u in &mut unoccluded {
                *u = (*u as f64 * k).round() as usize;
            }
        }
    }
    let mut visible = vec![0usize; placed.len()];
    for &o in &canvas.owner {
        if (o as usize) < visible.len() {
            visible[o as usize] += 1;
        }
    }
    let mut instances = Vec::new();
    for (k, p) in placed.iter().enumerate() {
        if visible[k] == 0 {
            continue;
        }
        let mask = canvas
            .owner
            .iter()
            .map(|&o| (o as usize == k) as u8)
            .collect();
        instances.push(Instance {
            sku: p.sku,
            mask,
            visible: visible[k],
            unoccluded: unoccluded[k],
        });
    }
    let look = if spec.realistic {
        Look::realistic(rng, spec.grayscale)
    } else {
        Look::random(rng)
    };
    let image = camera::develop(&canvas, &look)?;
    Ok(Scene { image, instances })
}
