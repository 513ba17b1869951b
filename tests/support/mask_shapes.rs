//! Mask shapes of the kinds seen in bins, for the mask codec: the test of the default codec
//! (`src/model/dct.rs`) and the sweep over codec sizes (`benches/postprocess.rs`) include this file.

// Each includer uses part of it.
#![allow(dead_code)]

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};

/// Shape families seen in bins: each is a point-membership test in a local frame.
#[derive(Clone, Copy, Debug)]
pub enum Kind {
    RotatedRect,
    Ellipse,
    Occluded,
    LShape,
    Bottle,
}

pub const KINDS: [Kind; 5] = [
    Kind::RotatedRect,
    Kind::Ellipse,
    Kind::Occluded,
    Kind::LShape,
    Kind::Bottle,
];

/// Rasterises one random shape of `kind` (pixel centres) on a w x h image.
pub fn shape(rng: &mut SmallRng, kind: Kind, w: usize, h: usize) -> Vec<u8> {
    let theta = rng.random_range(0.0..std::f32::consts::PI);
    let (s, c) = theta.sin_cos();
    let (cx, cy) = (w as f32 / 2.0, h as f32 / 2.0);
    let a = rng.random_range(30.0..150.0f32);
    let b = rng.random_range(15.0..110.0f32);
    // Occluder: a rectangle or disc centred near the shape's rim.
    let occ = (
        rng.random_range(-a..a),
        rng.random_range(-b..b),
        rng.random_range(0.3..0.8f32) * a,
        rng.random_range(0.3..0.8f32) * b,
        rng.random::<bool>(),
    );
    let (arm_a, arm_b) = (rng.random_range(0.3..0.6f32), rng.random_range(0.3..0.6f32));
    let body_w = rng.random_range(10.0..30.0f32);
    let body_l = rng.random_range(70.0..150.0f32);
    let inside = |x: f32, y: f32| -> bool {
        let (u, v) = (x * c + y * s, -x * s + y * c);
        match kind {
            Kind::RotatedRect => u.abs() <= a && v.abs() <= b,
            Kind::Ellipse => (u / a).powi(2) + (v / b).powi(2) <= 1.0,
            Kind::Occluded => {
                let base = (u / a).powi(2) + (v / b).powi(2) <= 1.0;
                let (ox, oy, ow, oh, disc) = occ;
                let hit = if disc {
                    ((u - ox) / ow).powi(2) + ((v - oy) / oh).powi(2) <= 1.0
                } else {
                    (u - ox).abs() <= ow && (v - oy).abs() <= oh
                };
                base && !hit
            }
            Kind::LShape => {
                let in_box = u.abs() <= a && v.abs() <= b;
                // Remove the top-right quadrant block: an L.
                let notch = u > a * (1.0 - 2.0 * arm_a) && v < -b * (1.0 - 2.0 * arm_b);
                in_box && !notch
            }
            Kind::Bottle => {
                // Body along u, a narrower neck, a round shoulder.
                let body = u.abs() <= body_l * 0.5 && v.abs() <= body_w;
                let shoulder =
                    ((u - body_l * 0.5) / (0.3 * body_w)).powi(2) + (v / body_w).powi(2) <= 1.0;
                let neck = u >= body_l * 0.5
                    && u <= body_l * 0.5 + 0.5 * body_l
                    && v.abs() <= 0.4 * body_w;
                body || shoulder || neck
            }
        }
    };
    let mut m = vec![0u8; w * h];
    for y in 0..h {
        for x in 0..w {
            m[y * w + x] = inside(x as f32 + 0.5 - cx, y as f32 + 0.5 - cy) as u8;
        }
    }
    m
}

pub fn tight_box(m: &[u8], w: usize) -> [f32; 4] {
    let mut b = [f32::MAX, f32::MAX, 0.0f32, 0.0f32];
    for (k, _) in m.iter().enumerate().filter(|(_, v)| **v != 0) {
        let (x, y) = ((k % w) as f32, (k / w) as f32);
        b = [
            b[0].min(x),
            b[1].min(y),
            b[2].max(x + 1.0),
            b[3].max(y + 1.0),
        ];
    }
    b
}

pub fn binary_iou(a: &[f32], b: &[f32]) -> f64 {
    let (mut i, mut u) = (0usize, 0usize);
    for (x, y) in a.iter().zip(b) {
        let (p, q) = (*x >= 0.5, *y >= 0.5);
        i += (p && q) as usize;
        u += (p || q) as usize;
    }
    if u == 0 {
        1.0
    } else {
        i as f64 / u as f64
    }
}

/// Names of [`KINDS`], in order (table headers).
pub const KIND_NAMES: [&str; 5] = ["rect", "ellipse", "occluded", "L", "bottle"];

/// `per_kind` random shapes of every kind on a w x h image, each with its index in [`KINDS`]; shapes
/// of 50 pixels or fewer are left out.
pub fn bin_shapes(seed: u64, per_kind: usize, w: usize, h: usize) -> Vec<(usize, Vec<u8>)> {
    let mut rng = SmallRng::seed_from_u64(seed);
    KINDS
        .iter()
        .enumerate()
        .flat_map(|(k, &kind)| (0..per_kind).map(move |_| (k, kind)))
        .map(|(k, kind)| (k, shape(&mut rng, kind, w, h)))
        .filter(|(_, m)| m.iter().filter(|v| **v != 0).count() > 50)
        .collect()
}

/// IoUs gathered per kind.
pub struct IouByKind {
    pub sums: [f64; 5],
    pub counts: [usize; 5],
    pub min: f64,
}

impl Default for IouByKind {
    fn default() -> Self {
        Self {
            sums: [0.0; 5],
            counts: [0; 5],
            min: f64::MAX,
        }
    }
}

impl IouByKind {
    pub fn add(&mut self, kind: usize, iou: f64) {
        self.sums[kind] += iou;
        self.counts[kind] += 1;
        self.min = self.min.min(iou);
    }

    pub fn kind_means(&self) -> [f64; 5] {
        std::array::from_fn(|k| self.sums[k] / self.counts[k].max(1) as f64)
    }

    pub fn mean(&self) -> f64 {
        self.sums.iter().sum::<f64>() / self.counts.iter().sum::<usize>().max(1) as f64
    }

    pub fn worst_kind_mean(&self) -> f64 {
        self.kind_means().into_iter().fold(f64::MAX, f64::min)
    }
}
