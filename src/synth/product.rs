//! The SKU catalogue of one split: shape, size, artwork and material of each product, plus look-alike
//! variants (same artwork, other colours) that serve as hard negatives.

use rand::Rng;

use super::artwork::{self, ArtSources};
use super::color::{self, Rgb};
use super::texture::Texture;

/// How a product looks from a top-down bin camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// A carton seen from above: its printed top face, and the side facing the camera.
    Box,
    /// A can or jar standing upright: a round lid, and a sliver of label on the camera side.
    Upright { printed_lid: bool },
    /// A can or bottle lying on its side: a cylinder with a wrapped label.
    Lying { bottle: bool },
    /// A soft bag or pouch: a blobby, wrinkled outline.
    Bag { crimped: bool },
}

#[derive(Debug, Clone)]
pub struct Sku {
    /// The SKU id, e.g. `train-0007`; also the COCO category name and the patch folder.
    pub name: String,
    pub category_id: u64,
    pub shape: Shape,
    /// Half extents in pixels at scale 1 of a 640 px wide image (along, across the item's own axis).
    pub half: [f32; 2],
    /// Height above the floor in the same pixels (perspective lean and shadow length).
    pub height: f32,
    pub face: Texture,
    /// `face` at halved resolutions, finest first; nothing fills it, so [`Sku::face_for`] gives `face`.
    pub face_mips: Vec<Texture>,
    /// Material colour of what is not printed: metal rims, bottle plastic, box board.
    pub material: Rgb,
    /// Cap colour of bottles and jars.
    pub accent: Rgb,
    /// 0 (matte board) .. 1 (glossy film): strength of specular highlights.
    pub gloss: f32,
    /// Box corner radius as a fraction of the short half extent.
    pub corner: f32,
    /// Bag outline: superellipse exponent and three outline harmonics (amplitude, phase).
    pub roundness: f32,
    pub wobble: [(f32, f32); 3],
    /// Index of the SKU this one recolours, if it is a look-alike variant.
    pub variant_of: Option<usize>,
}

/// How many SKUs, and how likely one is a recoloured look-alike of an earlier one.
#[derive(Debug, Clone)]
pub struct CatalogSpec {
    pub prefix: &'static str,
    pub count: usize,
    pub lookalike_fraction: f32,
}

pub fn catalog<R: Rng>(spec: &CatalogSpec, rng: &mut R, art: &ArtSources) -> Vec<Sku> {
    let mut skus: Vec<Sku> = Vec::with_capacity(spec.count);
    for i in 0..spec.count {
        let name = format!("{}-{:04}", spec.prefix, i);
        let originals: Vec<usize> = (0..i).filter(|&j| skus[j].variant_of.is_none()).collect();
        let sku = if !originals.is_empty() && rng.random_bool(spec.lookalike_fraction as f64) {
            let parent = originals[rng.random_range(0..originals.len())];
            lookalike(&skus[parent], parent, name, rng)
        } else {
            new_sku(name, rng, art)
        };
        skus.push(Sku {
            category_id: i as u64 + 1,
            ..sku
        });
    }
    skus
}

fn lookalike<R: Rng>(parent: &Sku, index: usize, name: String, rng: &mut R) -> Sku {
    let dh = rng.random_range(0.12..0.88f32);
    let s = rng.random_range(0.95..1.05f32);
    Sku {
        name,
        face: parent.face.hue_shifted(dh),
        material: color::hue_shift(parent.material, dh),
        accent: color::hue_shift(parent.accent, dh),
        half: [parent.half[0] * s, parent.half[1] * s],
        variant_of: Some(index),
        ..parent.clone()
    }
}

fn new_sku<R: Rng>(name: String, rng: &mut R, art: &ArtSources) -> Sku {
    let shape = match rng.random_range(0..100) {
        0..40 => Shape::Box,
        40..55 => Shape::Upright {
            printed_lid: rng.random_bool(0.6),
        },
        55..75 => Shape::Lying {
            bottle: rng.random_bool(0.5),
        },
        _ => Shape::Bag {
            crimped: rng.random_bool(0.5),
        },
    };
    let size = rng.random_range(0.75..1.35f32);
    let (half, height) = match shape {
        Shape::Box => {
            let long = rng.random_range(38.0..80.0) * size;
            let aspect = rng.random_range(1.0..2.4f32);
            ([long, long / aspect], rng.random_range(10.0..50.0) * size)
        }
        Shape::Upright { .. } => {
            let r = rng.random_range(24.0..44.0) * size;
            ([r, r], rng.random_range(40.0..90.0) * size)
        }
        Shape::Lying { bottle } => {
            let long = rng.random_range(45.0..90.0) * size;
            let aspect = if bottle {
                rng.random_range(2.6..3.8f32)
            } else {
                rng.random_range(1.3..2.2f32)
            };
            ([long, long / aspect], 2.0 * long / aspect)
        }
        Shape::Bag { .. } => {
            let long = rng.random_range(45.0..85.0) * size;
            let aspect = rng.random_range(1.0..1.7f32);
            ([long, long / aspect], rng.random_range(10.0..25.0) * size)
        }
    };
    // Artwork at about 3 texels per pixel of the largest rendering, in the face's own aspect ratio.
    let (tw, th) = match shape {
        Shape::Lying { .. } => (
            256,
            ((256.0 * half[1] * 1.6 / half[0]) as usize).clamp(48, 256),
        ),
        _ => (256, ((256.0 * half[1] / half[0]) as usize).clamp(48, 256)),
    };
    let face = artwork::face(rng, tw, th, art);
    let material = match shape {
        Shape::Lying { bottle: true } => color::hsv(
            rng.random_range(0.2..0.6),
            rng.random_range(0.0..0.4),
            rng.random_range(0.5..0.85),
        ),
        Shape::Upright { .. } | Shape::Lying { bottle: false } => {
            let v = rng.random_range(0.6..0.85);
            [v, v, v * rng.random_range(0.95..1.05)]
        }
        _ => color::scale(face.mean(), 0.8),
    };
    let gloss = match shape {
        Shape::Box => rng.random_range(0.0..0.5),
        _ => rng.random_range(0.3..1.0),
    };
    let mut wobble = [(0.0, 0.0); 3];
    for (k, w) in wobble.iter_mut().enumerate() {
        *w = (
            rng.random_range(0.0..0.08 / (k as f32 + 1.0)),
            rng.random_range(0.0..std::f32::consts::TAU),
        );
    }
    Sku {
        name,
        category_id: 0,
        shape,
        half,
        height,
        face,
        face_mips: Vec::new(),
        material,
        accent: color::packaging(rng),
        gloss,
        corner: rng.random_range(0.02..0.15),
        roundness: rng.random_range(2.2..4.5),
        wobble,
        variant_of: None,
    }
}

impl Sku {
    /// The artwork level to sample when the face spans `pixels` along its long axis.
    pub fn face_for(&self, pixels: f32) -> &Texture {
        let mut t = &self.face;
        for m in &self.face_mips {
            if (m.w as f32) < pixels * 1.5 {
                break;
            }
            t = m;
        }
        t
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{rngs::SmallRng, SeedableRng};

    #[test]
    fn catalog_names_ids_and_lookalikes() {
        let spec = CatalogSpec {
            prefix: "test",
            count: 20,
            lookalike_fraction: 0.4,
        };
        let skus = catalog(
            &spec,
            &mut SmallRng::seed_from_u64(1),
            &ArtSources::photos(&[]),
        );
        assert_eq!(skus.len(), 20);
        for (i, s) in skus.iter().enumerate() {
            assert_eq!(s.name, format!("test-{i:04}"));
            assert_eq!(s.category_id, i as u64 + 1);
            if let Some(p) = s.variant_of {
                assert!(p < i);
                assert_eq!(skus[p].shape, s.shape);
                assert_eq!((skus[p].face.w, skus[p].face.h), (s.face.w, s.face.h));
            }
        }
        assert!(skus.iter().any(|s| s.variant_of.is_some()));
    }
}
