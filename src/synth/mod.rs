//! `skupatch synth`: synthetic auto-store bin scenes and per-SKU patch photos, written in the dataset
//! layout of [`crate::dataset`]. Train and Test use disjoint SKU identities and texture sources, so a
//! model evaluated on Test sees unseen SKUs. Same config and seed give byte-identical output.
//!
//! Concepts, one per file: `noise`/`color` (primitives), `texture` (packaging artwork), `photos` (real
//! photos as artwork, split by file), `product` (the SKU catalogue), `bin` (the tote), `render` (drawing
//! one item with its mask), `camera` (lighting, blur, noise, JPEG), `scene` (layout and occlusion),
//! `patches` (patch photos); `art` (the artwork library of photos, icons and fonts), `text` (printed
//! words), `layout` (packaging composed from the library), `perspective` (camera tilt) and `glare`
//! (specular spots) for `--art-dir` and `--realism`.

pub mod art;
pub mod artwork;
pub mod bin;
pub mod camera;
pub mod color;
pub mod glare;
pub mod layout;
pub mod noise;
pub mod patches;
pub mod perspective;
pub mod photos;
pub mod product;
pub mod render;
pub mod scene;
pub mod text;
pub mod texture;

use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use image::RgbImage;
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::dataset::{CocoAnnotation, CocoCategory, CocoDataset, CocoImage, CocoRle, DatasetDir};
use crate::rle::Rle;

/// Which SKU universe to draw: Train and Test never share SKU ids, artwork seeds or photos.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    #[default]
    Train,
    Test,
}

impl Split {
    pub fn prefix(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Test => "test",
        }
    }
}

impl std::str::FromStr for Split {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "train" => Ok(Split::Train),
            "test" => Ok(Split::Test),
            other => anyhow::bail!("unknown split {other:?} (expected train or test)"),
        }
    }
}

impl std::fmt::Display for Split {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.prefix())
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default)]
pub struct SynthConfig {
    pub out_dir: PathBuf,
    pub scenes: usize,
    pub skus: usize,
    pub patches_per_sku: usize,
    pub seed: u64,
    pub split: Split,
    pub width: u32,
    pub height: u32,
    /// Share of scenes with hard clutter (8-20 items, rows, overlap, stacking); the rest are easy (2-6).
    pub hard_fraction: f32,
    /// Real photos used as packaging artwork (split between Train and Test by file name).
    pub photos_dir: Option<PathBuf>,
    /// Share of SKUs that are recoloured look-alikes of another SKU (hard negatives).
    pub lookalike_fraction: f32,
    /// Share of scenes whose tote is the colour of their lead SKU's packaging (0 leaves every other
    /// scene exactly as without the option).
    pub camouflage_fraction: f32,
    /// Share of hard scenes whose items are dropped into heaps rather than spread over the floor (0
    /// leaves every scene exactly as without the option).
    pub heap_fraction: f32,
    /// Instances hidden more than this share are marked `iscrowd` (ignored by evaluation).
    pub crowd_hidden_fraction: f32,
    /// Patch long side range, pixels.
    pub patch_min_size: u32,
    pub patch_max_size: u32,
    /// Artwork library (`scripts/fetch_art.sh`): packaging composed from photos, icons and fonts of
    /// this split's sources.
    pub art_dir: Option<PathBuf>,
    /// Share of new SKUs whose face is composed from the library (the rest: procedural artwork).
    pub art_share: f32,
    /// Share of scenes (and of SKUs' patch sets) drawn with the realistic camera and scene model
    /// (0 leaves every data set exactly as without the option).
    pub realism: f32,
    /// Share of realistic scenes seen by a monochrome camera; half that share of SKUs get monochrome
    /// patch photos.
    pub grayscale_fraction: f32,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            out_dir: PathBuf::from("data/synth"),
            scenes: 1000,
            skus: 50,
            patches_per_sku: 5,
            seed: 0,
            split: Split::Train,
            width: 640,
            height: 480,
            hard_fraction: 0.5,
            photos_dir: None,
            lookalike_fraction: 0.25,
            camouflage_fraction: 0.0,
            heap_fraction: 0.0,
            crowd_hidden_fraction: 0.7,
            patch_min_size: 96,
            patch_max_size: 160,
            art_dir: None,
            art_share: 0.8,
            realism: 0.0,
            grayscale_fraction: 0.0,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SynthSummary {
    pub images: usize,
    pub annotations: usize,
    pub skus: usize,
}

impl SynthConfig {
    pub fn validate(&self) -> Result<()> {
        ensure!(self.skus >= 1, "skus must be at least 1");
        ensure!(
            self.skus < 10_000,
            "skus must be below 10000 (ids are 4 digits)"
        );
        ensure!(
            self.patches_per_sku >= 1,
            "patches_per_sku must be at least 1"
        );
        ensure!(
            (64..=4096).contains(&self.width) && (64..=4096).contains(&self.height),
            "width and height must be within 64..=4096, got {}x{}",
            self.width,
            self.height
        );
        ensure!(
            (0.0..=1.0).contains(&self.hard_fraction),
            "hard_fraction must be within [0, 1]"
        );
        ensure!(
            (0.0..=1.0).contains(&self.lookalike_fraction),
            "lookalike_fraction must be within [0, 1]"
        );
        ensure!(
            (0.0..=1.0).contains(&self.camouflage_fraction),
            "camouflage_fraction must be within [0, 1]"
        );
        for (name, v) in [
            ("art_share", self.art_share),
            ("realism", self.realism),
            ("grayscale_fraction", self.grayscale_fraction),
            ("heap_fraction", self.heap_fraction),
        ] {
            ensure!((0.0..=1.0).contains(&v), "{name} must be within [0, 1]");
        }
        ensure!(
            self.crowd_hidden_fraction > 0.0 && self.crowd_hidden_fraction <= 1.0,
            "crowd_hidden_fraction must be within (0, 1]"
        );
        ensure!(
            self.patch_min_size >= 16
                && self.patch_min_size <= self.patch_max_size
                && self.patch_max_size <= 1024,
            "patch sizes must satisfy 16 <= min <= max <= 1024"
        );
        Ok(())
    }
}

/// Independent RNG streams: one per (split, purpose, index), so scenes can render in any order.
fn stream(seed: u64, split: Split, purpose: u64, index: u64) -> SmallRng {
    let mut z = seed
        ^ (split as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15)
        ^ purpose.wrapping_mul(0xd1b5_4a32_d192_ed03);
    z = z.wrapping_add(index.wrapping_mul(0x94d0_49bb_1331_11eb));
    // splitmix64 finaliser
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    SmallRng::seed_from_u64(z ^ (z >> 31))
}

const PURPOSE_CATALOG: u64 = 1;
const PURPOSE_PATCH: u64 = 2;
const PURPOSE_SCENE: u64 = 3;

/// Whether scene `i` is in a share `fraction` of the scenes, spread evenly (low-discrepancy: any prefix
/// of scenes has about that share). Each property takes its own irrational `step`, so hard scenes and
/// camouflage totes are independent.
fn in_share(i: usize, step: f64, fraction: f32) -> bool {
    ((i as f64 + 1.0) * step).fract() < fraction as f64
}

/// The step of hard scenes (the golden ratio's fraction; what data sets have always used).
const HARD_STEP: f64 = 0.618_034;
/// The step of camouflage totes.
const CAMOUFLAGE_STEP: f64 = std::f64::consts::SQRT_2 - 1.0;
/// The steps of realistic scenes (and SKUs) and of monochrome cameras among them.
const REALISM_STEP: f64 = 0.754_877_666; // 1 / plastic number
const GRAYSCALE_STEP: f64 = 0.569_840_291;
/// The step of heaped scenes among the hard ones.
const HEAP_STEP: f64 = 0.438_283_725;

fn write_png(img: &RgbImage, path: &Path) -> Result<()> {
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    use image::ImageEncoder;
    let file =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let w = std::io::BufWriter::new(file);
    PngEncoder::new_with_quality(w, CompressionType::Fast, FilterType::Adaptive)
        .write_image(
            img.as_raw(),
            img.width(),
            img.height(),
            image::ExtendedColorType::Rgb8,
        )
        .with_context(|| format!("writing {}", path.display()))
}

/// One encoded instance, before ids are assigned.
struct EncodedInstance {
    category_id: u64,
    segmentation: CocoRle,
    bbox: [f32; 4],
    area: f32,
    iscrowd: u8,
    visible_fraction: f32,
}

/// Generates the dataset into `cfg.out_dir` (created if needed; existing files are overwritten).
pub fn generate(cfg: &SynthConfig) -> Result<SynthSummary> {
    cfg.validate()?;
    let photos = match &cfg.photos_dir {
        Some(dir) => photos::load(dir, cfg.split)?,
        None => Vec::new(),
    };
    let library = match &cfg.art_dir {
        Some(dir) => Some(art::ArtLibrary::load(dir, cfg.split)?),
        None => None,
    };
    if let Some(lib) = &library {
        tracing::info!(?lib, split = %cfg.split, "artwork library");
    }
    let art = artwork::ArtSources {
        photos: &photos,
        library: library.as_ref(),
        library_share: cfg.art_share,
    };
    let spec = product::CatalogSpec {
        prefix: cfg.split.prefix(),
        count: cfg.skus,
        lookalike_fraction: cfg.lookalike_fraction,
    };
    let skus = product::catalog(
        &spec,
        &mut stream(cfg.seed, cfg.split, PURPOSE_CATALOG, 0),
        &art,
    );

    let images_dir = cfg.out_dir.join("images");
    let patches_dir = cfg.out_dir.join("patches");
    std::fs::create_dir_all(&images_dir)
        .with_context(|| format!("creating {}", images_dir.display()))?;
    std::fs::create_dir_all(&patches_dir)
        .with_context(|| format!("creating {}", patches_dir.display()))?;

    skus.par_iter()
        .enumerate()
        .try_for_each(|(i, sku)| -> Result<()> {
            let realistic = in_share(i, REALISM_STEP, cfg.realism);
            let patch_spec = patches::PatchSpec {
                count: cfg.patches_per_sku,
                min_size: cfg.patch_min_size,
                max_size: cfg.patch_max_size,
                realistic,
                grayscale: realistic && in_share(i, GRAYSCALE_STEP, cfg.grayscale_fraction * 0.5),
            };
            let dir = patches_dir.join(&sku.name);
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            let mut rng = stream(cfg.seed, cfg.split, PURPOSE_PATCH, i as u64);
            for (n, img) in patches::render(sku, &patch_spec, &mut rng)?
                .iter()
                .enumerate()
            {
                write_png(img, &dir.join(format!("{n}.png")))?;
            }
            Ok(())
        })?;

    let (w, h) = (cfg.width as usize, cfg.height as usize);
    let scenes: Vec<(CocoImage, Vec<EncodedInstance>)> = (0..cfg.scenes)
        .into_par_iter()
        .map(|i| -> Result<(CocoImage, Vec<EncodedInstance>)> {
            let mut rng = stream(cfg.seed, cfg.split, PURPOSE_SCENE, i as u64);
            let difficulty = if in_share(i, HARD_STEP, cfg.hard_fraction) {
                scene::Difficulty::Hard
            } else {
                scene::Difficulty::Easy
            };
            let lead_sku = (i + rng.random_range(0..2) * cfg.skus / 2) % cfg.skus;
            let spec = scene::SceneSpec {
                skus: &skus,
                width: w,
                height: h,
                difficulty,
                lead_sku,
                camouflage: in_share(i, CAMOUFLAGE_STEP, cfg.camouflage_fraction),
                realistic: in_share(i, REALISM_STEP, cfg.realism),
                grayscale: in_share(i, GRAYSCALE_STEP, cfg.grayscale_fraction),
                heaped: in_share(i, HEAP_STEP, cfg.heap_fraction),
            };
            let sc = scene::render(&spec, &mut rng)?;
            let file_name = format!("{}_{:06}.png", cfg.split.prefix(), i);
            write_png(&sc.image, &images_dir.join(&file_name))?;
            let instances = sc
                .instances
                .iter()
                .map(|inst| {
                    let rle = Rle::from_mask(&inst.mask, cfg.height, cfg.width);
                    // A tilted view scales the unoccluded count by its mean area ratio, so it can come out a
                    // little under the visible one.
                    let visible_fraction =
                        (inst.visible as f32 / inst.unoccluded.max(1) as f32).min(1.0);
                    EncodedInstance {
                        category_id: skus[inst.sku].category_id,
                        segmentation: CocoRle {
                            size: [cfg.height, cfg.width],
                            counts: rle.to_compressed(),
                        },
                        bbox: rle.bbox(),
                        area: rle.area() as f32,
                        iscrowd: (1.0 - visible_fraction > cfg.crowd_hidden_fraction) as u8,
                        visible_fraction,
                    }
                })
                .collect();
            let image = CocoImage {
                id: i as u64 + 1,
                file_name,
                width: cfg.width,
                height: cfg.height,
                difficulty: Some(difficulty.as_str().to_string()),
            };
            Ok((image, instances))
        })
        .collect::<Result<_>>()?;

    let mut coco = CocoDataset {
        categories: skus
            .iter()
            .map(|s| CocoCategory {
                id: s.category_id,
                name: s.name.clone(),
                supercategory: Some("sku".into()),
            })
            .collect(),
        ..Default::default()
    };
    for (image, instances) in scenes {
        for inst in instances {
            coco.annotations.push(CocoAnnotation {
                id: coco.annotations.len() as u64 + 1,
                image_id: image.id,
                category_id: inst.category_id,
                segmentation: inst.segmentation,
                bbox: inst.bbox,
                area: inst.area,
                iscrowd: inst.iscrowd,
                visible_fraction: Some(inst.visible_fraction),
            });
        }
        coco.images.push(image);
    }
    coco.save_json(&cfg.out_dir.join(DatasetDir::ANNOTATIONS))?;
    Ok(SynthSummary {
        images: coco.images.len(),
        annotations: coco.annotations.len(),
        skus: skus.len(),
    })
}
