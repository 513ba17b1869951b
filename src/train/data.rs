//! Training data: (scene, SKU) samples from a dataset directory (`crate::dataset`), augmented, fitted
//! to the canvas, with box and mask-vector targets; a background thread prepares batches ahead.
//!
//! A sample's GT is every non-crowd annotation of its SKU in the scene; crowd regions of that SKU are
//! passed on as `ignore` boxes. About `negative_fraction` of samples pair a scene with a SKU that is not
//! in it (empty GT). Each step's batch is drawn from an RNG seeded by `(seed, step)`, so a resumed run
//! sees the same stream as an uninterrupted one.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;
use std::thread::JoinHandle;

use anyhow::{bail, ensure, Context, Result};
use candle_core::Tensor;
use image::{GrayImage, RgbImage};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::loss::Target;
use crate::dataset::DatasetDir;
use crate::inference::monochrome;
use crate::inference::postprocess::Letterbox;
use crate::model::dct::{crop_to_box, MaskCodec, MaskCodecConfig};
use crate::model::preprocess::{image_to_canvas, patch_to_tensor};
use crate::rle::Rle;

/// Random augmentation strengths (all off with [`AugmentConfig::none`]).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct AugmentConfig {
    pub hflip: bool,
    pub vflip: bool,
    /// Random multiples of 90 degrees for the scene (top-down bin views have no "up").
    pub rot90: bool,
    /// Brightness, contrast and saturation factors drawn from `[1 - j, 1 + j]`.
    pub color_jitter: f32,
    /// Each patch is a random crop keeping `[patch_min_scale, 1]` of each side.
    pub patch_min_scale: f32,
    /// Random 90-degree rotations and flips of each patch.
    pub patch_rotate: bool,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            hflip: true,
            vflip: true,
            rot90: true,
            color_jitter: 0.2,
            patch_min_scale: 0.8,
            patch_rotate: true,
        }
    }
}

impl AugmentConfig {
    pub fn none() -> Self {
        Self {
            hflip: false,
            vflip: false,
            rot90: false,
            color_jitter: 0.0,
            patch_min_scale: 1.0,
            patch_rotate: false,
        }
    }
}

/// How samples are built; the sizes come from the model config.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct DataConfig {
    /// `[W, H]`.
    pub canvas: [u32; 2],
    pub patch_size: u32,
    /// At most this many patches per sample (a random 1..=N are used).
    pub max_patches: usize,
    pub negative_fraction: f64,
    pub mask: MaskCodecConfig,
    pub augment: AugmentConfig,
    /// A monochrome scene's patches are shown grey, as the service shows them
    /// (`inference::monochrome`). Absent in run states from before it: off.
    #[serde(default)]
    pub luma_patches_for_monochrome: bool,
}

/// One (scene, SKU) training pair.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pair {
    /// Index into the dataset's `images`.
    pub image: usize,
    pub category_id: u64,
}

/// A prepared sample: the scene on the canvas, its patches and targets.
#[derive(Debug, Clone)]
pub struct Sample {
    /// `[3, H, W]`, raw 0..255.
    pub image: Tensor,
    /// `[n, 3, P, P]`, raw 0..255.
    pub patches: Tensor,
    pub target: Target,
}

/// A batch of samples; patches stay per sample because their counts differ.
#[derive(Debug, Clone)]
pub struct Batch {
    /// `[B, 3, H, W]`.
    pub images: Tensor,
    pub patches: Vec<Tensor>,
    pub targets: Vec<Target>,
}

impl Batch {
    /// The samples in `range`, as their own batch.
    pub fn slice(&self, range: std::ops::Range<usize>) -> Result<Self> {
        ensure!(
            !range.is_empty() && range.end <= self.targets.len(),
            "batch slice {range:?} of {} samples",
            self.targets.len()
        );
        Ok(Self {
            images: self.images.narrow(0, range.start, range.len())?,
            patches: self.patches[range.clone()].to_vec(),
            targets: self.targets[range].to_vec(),
        })
    }

    pub fn from_samples(samples: Vec<Sample>) -> Result<Self> {
        ensure!(!samples.is_empty(), "empty batch");
        let images: Vec<Tensor> = samples.iter().map(|s| s.image.clone()).collect();
        let images = Tensor::stack(&images, 0)?;
        let (patches, targets) = samples.into_iter().map(|s| (s.patches, s.target)).unzip();
        Ok(Self {
            images,
            patches,
            targets,
        })
    }

    pub fn len(&self) -> usize {
        self.targets.len()
    }

    pub fn is_empty(&self) -> bool {
        self.targets.is_empty()
    }
}

/// The dataset, indexed for sampling.
pub struct TrainData {
    dir: DatasetDir,
    cfg: DataConfig,
    codec: MaskCodec,
    /// Positive pairs: every (scene, SKU) with at least one non-crowd instance.
    positives: Vec<Pair>,
    /// SKUs present (crowd or not) per image index, for drawing negatives.
    present: Vec<BTreeSet<u64>>,
    /// Annotation indices per (image index, category).
    anns: BTreeMap<(usize, u64), Vec<usize>>,
    /// Category id -> its patch files (only SKUs with patches are used).
    patches: BTreeMap<u64, Vec<PathBuf>>,
}

impl TrainData {
    pub fn open(root: &Path, cfg: DataConfig) -> Result<Self> {
        let dir = DatasetDir::open(root)?;
        ensure!(cfg.max_patches >= 1, "max_patches must be at least 1");
        ensure!(
            cfg.canvas[0] > 0 && cfg.canvas[1] > 0 && cfg.patch_size > 0,
            "canvas and patch size must be positive"
        );
        let mut patches = BTreeMap::new();
        for c in &dir.coco.categories {
            let paths = dir.patch_paths(&c.name).unwrap_or_default();
            if !paths.is_empty() {
                patches.insert(c.id, paths);
            }
        }
        ensure!(
            !patches.is_empty(),
            "no SKU in {} has patch images",
            root.display()
        );
        let index_of: BTreeMap<u64, usize> = dir
            .coco
            .images
            .iter()
            .enumerate()
            .map(|(i, im)| (im.id, i))
            .collect();
        let mut present = vec![BTreeSet::new(); dir.coco.images.len()];
        let mut anns: BTreeMap<(usize, u64), Vec<usize>> = BTreeMap::new();
        let mut positive_set = BTreeSet::new();
        for (ai, a) in dir.coco.annotations.iter().enumerate() {
            let Some(&ii) = index_of.get(&a.image_id) else {
                continue;
            };
            present[ii].insert(a.category_id);
            anns.entry((ii, a.category_id)).or_default().push(ai);
            if a.iscrowd == 0 && patches.contains_key(&a.category_id) {
                positive_set.insert((ii, a.category_id));
            }
        }
        let positives: Vec<Pair> = positive_set
            .into_iter()
            .map(|(image, category_id)| Pair { image, category_id })
            .collect();
        ensure!(
            !positives.is_empty(),
            "no annotated (scene, SKU) pair with patches in {}",
            root.display()
        );
        let codec = MaskCodec::new(cfg.mask);
        Ok(Self {
            dir,
            cfg,
            codec,
            positives,
            present,
            anns,
            patches,
        })
    }

    pub fn config(&self) -> &DataConfig {
        &self.cfg
    }

    pub fn positives(&self) -> &[Pair] {
        &self.positives
    }

    pub fn num_images(&self) -> usize {
        self.dir.coco.images.len()
    }

    /// Draws a pair: a random positive, or with `negative_fraction` a scene with an absent SKU.
    pub fn draw_pair(&self, rng: &mut impl Rng) -> Pair {
        if rng.random_bool(self.cfg.negative_fraction.clamp(0.0, 1.0)) {
            let skus: Vec<u64> = self.patches.keys().copied().collect();
            for _ in 0..16 {
                let image = rng.random_range(0..self.present.len());
                let category_id = skus[rng.random_range(0..skus.len())];
                if !self.present[image].contains(&category_id) {
                    return Pair { image, category_id };
                }
            }
        }
        self.positives[rng.random_range(0..self.positives.len())]
    }

    /// Builds one sample for `pair` (augmented with `rng` per the config).
    pub fn make_sample(&self, pair: Pair, rng: &mut impl Rng) -> Result<Sample> {
        let aug = self.cfg.augment;
        let info = self
            .dir
            .coco
            .images
            .get(pair.image)
            .context("image index out of range")?;
        let path = self.dir.image_path(info);
        let mut scene = load_rgb(&path)?;
        let grey_photos = self.cfg.luma_patches_for_monochrome && monochrome::is_monochrome(&scene);
        let (h0, w0) = (scene.height(), scene.width());
        let mut objects = Vec::new();
        let mut crowds = Vec::new();
        for &ai in self
            .anns
            .get(&(pair.image, pair.category_id))
            .map(Vec::as_slice)
            .unwrap_or(&[])
        {
            let a = &self.dir.coco.annotations[ai];
            let [rh, rw] = a.segmentation.size;
            let rle = Rle::from_compressed(&a.segmentation.counts, rh, rw)
                .with_context(|| format!("annotation {} has a bad RLE", a.id))?;
            if (rh, rw) != (h0, w0) {
                bail!(
                    "annotation {} mask is {rw}x{rh} but image {} is {w0}x{h0}",
                    a.id,
                    info.file_name
                );
            }
            let mask = GrayImage::from_raw(rw, rh, rle.to_mask()).context("mask buffer size")?;
            if a.iscrowd != 0 {
                crowds.push(mask);
            } else {
                objects.push(mask);
            }
        }

        // Geometric augmentation of the scene and its masks together.
        let geo = Geometry {
            hflip: aug.hflip && rng.random_bool(0.5),
            vflip: aug.vflip && rng.random_bool(0.5),
            quarter_turns: if aug.rot90 {
                rng.random_range(0..4u8)
            } else {
                0
            },
        };
        scene = geo.apply_rgb(&scene);
        let objects: Vec<GrayImage> = objects.iter().map(|m| geo.apply_gray(m)).collect();
        let crowds: Vec<GrayImage> = crowds.iter().map(|m| geo.apply_gray(m)).collect();
        if aug.color_jitter > 0.0 {
            color_jitter(&mut scene, aug.color_jitter, rng);
        }

        let (image, lb) = image_to_canvas(&scene, self.cfg.canvas);
        let (w, h) = (scene.width() as usize, scene.height() as usize);
        let mut target = Target::default();
        for m in &objects {
            let Some(xyxy) = mask_box(m) else { continue };
            let soft = crop_to_box(m.as_raw(), h, w, xyxy, self.cfg.mask.resolution);
            target.masks.push(self.codec.encode(&soft));
            target.boxes.push(self.to_canvas_cxcywh(&lb, xyxy));
            target.shapes.push(soft);
        }
        for m in &crowds {
            if let Some(xyxy) = mask_box(m) {
                target.ignore.push(self.to_canvas_cxcywh(&lb, xyxy));
            }
        }

        let paths = &self
            .patches
            .get(&pair.category_id)
            .context("SKU without patches")?;
        let max_n = self.cfg.max_patches.min(paths.len());
        let n = rng.random_range(1..=max_n);
        let chosen = rand::seq::index::sample(rng, paths.len(), n);
        let mut patch_tensors = Vec::with_capacity(n);
        for pi in chosen.iter() {
            let mut p = load_rgb(&paths[pi])?;
            p = augment_patch(p, &aug, rng);
            if grey_photos {
                p = monochrome::luma(&p);
            }
            patch_tensors.push(patch_to_tensor(&p, self.cfg.patch_size));
        }
        let patches = Tensor::stack(&patch_tensors, 0)?;
        Ok(Sample {
            image,
            patches,
            target,
        })
    }

    /// Box in scene pixels (xyxy) -> cxcywh normalised to the canvas.
    fn to_canvas_cxcywh(&self, lb: &Letterbox, xyxy: [f32; 4]) -> [f32; 4] {
        let [cw, ch] = self.cfg.canvas.map(|v| v as f32);
        let [x0, y0, x1, y1] = lb.orig_to_canvas(xyxy);
        let (x0, x1) = (x0.clamp(0.0, cw), x1.clamp(0.0, cw));
        let (y0, y1) = (y0.clamp(0.0, ch), y1.clamp(0.0, ch));
        [
            (x0 + x1) * 0.5 / cw,
            (y0 + y1) * 0.5 / ch,
            (x1 - x0) / cw,
            (y1 - y0) / ch,
        ]
    }

    /// The batch of step `step`: `batch_size` pairs drawn from an RNG seeded by `(seed, step)`.
    pub fn batch_for_step(&self, seed: u64, step: u64, batch_size: usize) -> Result<Batch> {
        let mut rng = step_rng(seed, step);
        let samples = (0..batch_size)
            .map(|_| {
                let pair = self.draw_pair(&mut rng);
                self.make_sample(pair, &mut rng)
            })
            .collect::<Result<Vec<_>>>()?;
        Batch::from_samples(samples)
    }
}

/// The RNG of one step: a hash of seed and step, so streams of different steps are unrelated.
pub fn step_rng(seed: u64, step: u64) -> SmallRng {
    SmallRng::seed_from_u64(
        seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ step.wrapping_add(0x632B_E59B_D9B4_E019),
    )
}

fn load_rgb(path: &Path) -> Result<RgbImage> {
    let img = image::ImageReader::open(path)
        .with_context(|| format!("opening {}", path.display()))?
        .with_guessed_format()?
        .decode()
        .with_context(|| format!("decoding {}", path.display()))?;
    Ok(img.to_rgb8())
}

/// Flips then quarter turns (clockwise), applied identically to a scene and its masks.
#[derive(Debug, Clone, Copy)]
struct Geometry {
    hflip: bool,
    vflip: bool,
    quarter_turns: u8,
}

impl Geometry {
    fn apply<P: image::Pixel + 'static>(
        &self,
        img: &image::ImageBuffer<P, Vec<P::Subpixel>>,
    ) -> image::ImageBuffer<P, Vec<P::Subpixel>> {
        use image::imageops;
        let mut out = img.clone();
        if self.hflip {
            imageops::flip_horizontal_in_place(&mut out);
        }
        if self.vflip {
            imageops::flip_vertical_in_place(&mut out);
        }
        match self.quarter_turns % 4 {
            1 => imageops::rotate90(&out),
            2 => {
                imageops::rotate180_in_place(&mut out);
                out
            }
            3 => imageops::rotate270(&out),
            _ => out,
        }
    }

    fn apply_rgb(&self, img: &RgbImage) -> RgbImage {
        self.apply(img)
    }

    fn apply_gray(&self, img: &GrayImage) -> GrayImage {
        self.apply(img)
    }
}

/// Tight `xyxy` pixel box of a mask (exclusive max), `None` when empty.
fn mask_box(m: &GrayImage) -> Option<[f32; 4]> {
    let (w, h) = (m.width() as usize, m.height() as usize);
    let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
    for (y, row) in m.as_raw().chunks_exact(w.max(1)).take(h).enumerate() {
        let Some(first) = row.iter().position(|&v| v != 0) else {
            continue;
        };
        let last = row.iter().rposition(|&v| v != 0).unwrap_or(first);
        x0 = x0.min(first);
        x1 = x1.max(last + 1);
        y0 = y0.min(y);
        y1 = y + 1;
    }
    (x0 != usize::MAX).then_some([x0 as f32, y0 as f32, x1 as f32, y1 as f32])
}

/// Brightness, contrast and saturation jitter, each factor in `[1 - j, 1 + j]`.
fn color_jitter(img: &mut RgbImage, j: f32, rng: &mut impl Rng) {
    let mut f = || 1.0 + rng.random_range(-j..=j);
    let (b, c, s) = (f(), f(), f());
    let n = (img.width() * img.height()).max(1) as f32;
    let mean = img
        .pixels()
        .map(|p| 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32)
        .sum::<f32>()
        / n;
    for p in img.pixels_mut() {
        let gray = 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32;
        for ch in 0..3 {
            let v = gray + (p[ch] as f32 - gray) * s;
            let v = ((v - mean) * c + mean) * b;
            p[ch] = v.round().clamp(0.0, 255.0) as u8;
        }
    }
}

/// Random crop (scale jitter), quarter turns and flips (rotation jitter), colour jitter.
fn augment_patch(mut p: RgbImage, aug: &AugmentConfig, rng: &mut impl Rng) -> RgbImage {
    let s = aug.patch_min_scale.clamp(0.1, 1.0);
    if s < 1.0 {
        let cw =
            ((p.width() as f32 * rng.random_range(s..=1.0)).round() as u32).clamp(1, p.width());
        let ch =
            ((p.height() as f32 * rng.random_range(s..=1.0)).round() as u32).clamp(1, p.height());
        let x = rng.random_range(0..=p.width() - cw);
        let y = rng.random_range(0..=p.height() - ch);
        p = image::imageops::crop_imm(&p, x, y, cw, ch).to_image();
    }
    if aug.patch_rotate {
        let g = Geometry {
            hflip: rng.random_bool(0.5),
            vflip: false,
            quarter_turns: rng.random_range(0..4u8),
        };
        p = g.apply_rgb(&p);
    }
    if aug.color_jitter > 0.0 {
        color_jitter(&mut p, aug.color_jitter, rng);
    }
    p
}

/// Batches prepared on a background thread, `depth` ahead of the trainer.
pub struct Prefetcher {
    rx: Receiver<(u64, Result<Batch>)>,
    handle: Option<JoinHandle<()>>,
}

impl Prefetcher {
    /// Produces the batches of steps `start..end` in order.
    pub fn spawn(
        data: Arc<TrainData>,
        seed: u64,
        start: u64,
        end: u64,
        batch_size: usize,
        depth: usize,
    ) -> Self {
        let (tx, rx) = sync_channel(depth.max(1));
        let handle = std::thread::Builder::new()
            .name("train-data".into())
            .spawn(move || {
                for step in start..end {
                    let b = data.batch_for_step(seed, step, batch_size);
                    let failed = b.is_err();
                    // A closed channel means the trainer stopped early: nothing left to do.
                    if tx.send((step, b)).is_err() || failed {
                        return;
                    }
                }
            })
            .ok();
        Self { rx, handle }
    }

    /// The next batch and its step; an error if the producer failed or stopped.
    pub fn next(&self) -> Result<(u64, Batch)> {
        let (step, b) = self.rx.recv().context("data thread stopped")?;
        Ok((step, b?))
    }
}

impl Drop for Prefetcher {
    fn drop(&mut self) {
        // Hang up first, so a producer blocked on a full channel gets a send error and exits.
        drop(std::mem::replace(&mut self.rx, sync_channel(1).1));
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn geometry_moves_masks_with_the_scene() {
        let mut m = GrayImage::new(6, 4);
        m.put_pixel(1, 0, image::Luma([1]));
        let g = Geometry {
            hflip: true,
            vflip: false,
            quarter_turns: 1,
        };
        let out = g.apply_gray(&m);
        assert_eq!((out.width(), out.height()), (4, 6));
        // hflip: (1,0) -> (4,0); rotate90 clockwise: (x,y) -> (H-1-y, x) = (3, 4).
        assert_eq!(out.get_pixel(3, 4)[0], 1);
        assert_eq!(mask_box(&out), Some([3.0, 4.0, 4.0, 5.0]));
        assert_eq!(mask_box(&GrayImage::new(3, 3)), None);
    }

    #[test]
    fn step_rng_is_reproducible() {
        let a: u64 = step_rng(7, 3).random();
        let b: u64 = step_rng(7, 3).random();
        let c: u64 = step_rng(7, 4).random();
        assert_eq!(a, b);
        assert_ne!(a, c);
    }
}
