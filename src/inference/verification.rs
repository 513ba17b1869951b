//! Local-feature verification after the network: each returned instance is checked against its SKU's
//! patch photos with SIFT keypoints and a RANSAC homography, and instances whose pixels carry few
//! geometrically consistent matches are scored down. The network ranks by learned features that
//! carry only partly to packaging it never saw; a homography between a patch photo and the item's
//! printed face is evidence that does not depend on what the network learned (docs/TRAINING.md,
//! "Local-feature verification"). Identity between recoloured look-alikes stays with the network's
//! colour evidence: keypoints are taken on grey images.

use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::inference::instance::{cut_and_sort, Instance};
use crate::local_features::homography::ransac_homography;
use crate::local_features::matching::ratio_matches;
use crate::local_features::sift::{detect_and_describe, GreyImage, Keypoints, SiftConfig};
use crate::model::net::PatchEmbedding;
use crate::model::preprocess;

/// Photos and scenes are searched for keypoints at most this large (longer side, px), a bound on the
/// cost of a 40 MP frame. Scenes are then searched at twice that: a bin item's printed detail is
/// small (docs/TRAINING.md, "Local-feature verification", measures both sizes).
const MAX_SIDE: usize = 640;
/// Keypoints kept in an (upsampled) scene, strongest first.
const SCENE_KEYPOINTS: usize = 4000;
/// Lowe's ratio test.
const RATIO: f32 = 0.8;
/// RANSAC inlier distance, in pixels of the (fitted) scene.
const RANSAC_PX: f32 = 5.0;
/// Scene keypoints this close outside a mask still count for it (masks end at the item's edge,
/// where a keypoint's centre often lies just outside).
const MASK_MARGIN: i64 = 4;
/// A homography fits any 4 pairs: inliers up to this many are no evidence.
const CHANCE_INLIERS: usize = 4;

/// `inference.json` `local_features`: score x ((1 - weight) + weight x min(1, evidence)), where
/// evidence = (inliers - 4) / full_inliers over the SKU's best-matching patch photo.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LocalFeatureConfig {
    /// Share of the score that depends on the evidence (0: off, 1: all of it).
    pub weight: f32,
    /// Inliers beyond chance that count as full evidence.
    pub full_inliers: usize,
}

impl Default for LocalFeatureConfig {
    fn default() -> Self {
        Self {
            weight: 0.5,
            full_inliers: 8,
        }
    }
}

impl LocalFeatureConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !(0.0..=1.0).contains(&self.weight) {
            return Err(format!(
                "local_features.weight {} must be in [0, 1]",
                self.weight
            ));
        }
        if self.full_inliers == 0 {
            return Err("local_features.full_inliers must be at least 1".into());
        }
        Ok(())
    }

    /// The factor an instance's score is multiplied by, for its best patch's inlier count.
    pub fn factor(&self, inliers: usize) -> f32 {
        let evidence = inliers.saturating_sub(CHANCE_INLIERS) as f32 / self.full_inliers as f32;
        (1.0 - self.weight) + self.weight * evidence.min(1.0)
    }
}

/// SIFT keypoints of a photo or scene, on a grey copy fitted within [`MAX_SIDE`].
pub struct ImageFeatures {
    pub keypoints: Keypoints,
    /// Multiplies a keypoint's position into the original image's pixels.
    pub to_original: f32,
}

impl ImageFeatures {
    /// A bin image's keypoints (searched at twice the fitted size).
    pub fn of_scene(image: &RgbImage) -> Self {
        let cfg = SiftConfig {
            upsample: true,
            max_keypoints: SCENE_KEYPOINTS,
            ..SiftConfig::default()
        };
        Self::of(image, &cfg)
    }

    fn of(image: &RgbImage, cfg: &SiftConfig) -> Self {
        let (w, h) = image.dimensions();
        let side = w.max(h) as usize;
        // A 16 MP photo is shrunk before it becomes floats (64 MB of them at full size).
        let small;
        let fitted = if side > MAX_SIDE {
            let (sw, sh) = preprocess::scaled(w, h, MAX_SIDE as f64 / side as f64, w, h);
            small = image::imageops::thumbnail(image, sw, sh);
            &small
        } else {
            image
        };
        let grey = GreyImage::from_rgb8(
            fitted.width() as usize,
            fitted.height() as usize,
            fitted.as_raw(),
        );
        Self {
            keypoints: detect_and_describe(&grey, cfg),
            to_original: w as f32 / fitted.width().max(1) as f32,
        }
    }
}

/// A patch photo's keypoints, as the embedding stores them.
pub fn photo_keypoints(photo: &RgbImage) -> Keypoints {
    ImageFeatures::of(photo, &SiftConfig::default()).keypoints
}

/// Re-scores one SKU's instances by their local-feature evidence, drops those that fall below
/// `score_threshold` and keeps the rest best first. SKUs stored without local features (embeddings
/// from before format 3) are left as they are.
pub fn verify(
    instances: &mut Vec<Instance>,
    sku: &PatchEmbedding,
    scene: &ImageFeatures,
    cfg: &LocalFeatureConfig,
    score_threshold: f32,
) {
    if sku.local.is_empty() || instances.is_empty() || cfg.weight == 0.0 {
        return;
    }
    let scene_kp = &scene.keypoints;
    // The scene keypoints near any instance, against each photo once; each instance then uses the
    // pairs on its own pixels.
    let near: Vec<usize> = (0..scene_kp.len())
        .filter(|&k| {
            instances
                .iter()
                .any(|i| near_box(i, scene_kp.xy[k], scene.to_original))
        })
        .collect();
    let queries: Vec<[u8; 128]> = near.iter().map(|&k| scene_kp.descriptors[k]).collect();
    let pairs: Vec<Vec<(usize, usize)>> = sku
        .local
        .iter()
        .map(|photo| {
            ratio_matches(&queries, &photo.descriptors, RATIO)
                .into_iter()
                .map(|(q, p)| (near[q], p))
                .collect()
        })
        .collect();
    for inst in instances.iter_mut() {
        let on_item = on_mask(inst, scene_kp, scene.to_original);
        let best = sku
            .local
            .iter()
            .zip(&pairs)
            .map(|(photo, pairs)| {
                let (src, dst): (Vec<[f32; 2]>, Vec<[f32; 2]>) = pairs
                    .iter()
                    .filter(|(s, _)| on_item[*s])
                    .map(|&(s, p)| (photo.xy[p], scene_kp.xy[s]))
                    .unzip();
                if src.len() <= CHANCE_INLIERS {
                    return 0;
                }
                ransac_homography(&src, &dst, RANSAC_PX, src.len() as u64).0
            })
            .max()
            .unwrap_or(0);
        inst.score *= cfg.factor(best);
    }
    cut_and_sort(instances, score_threshold);
}

/// A keypoint (fitted-scene position) within [`MASK_MARGIN`] px of the instance's box.
fn near_box(inst: &Instance, p: [f32; 2], to_original: f32) -> bool {
    let [bx, by, bw, bh] = inst.bbox;
    let m = MASK_MARGIN as f32;
    let (x, y) = (p[0] * to_original, p[1] * to_original);
    x >= bx - m && x <= bx + bw + m && y >= by - m && y <= by + bh + m
}

/// Which scene keypoints lie on the instance's mask, or within [`MASK_MARGIN`] px of it.
fn on_mask(inst: &Instance, scene: &Keypoints, to_original: f32) -> Vec<bool> {
    let (h, w) = (inst.mask.height as i64, inst.mask.width as i64);
    let mut mask: Option<Vec<u8>> = None;
    scene
        .xy
        .iter()
        .map(|&p| {
            if !near_box(inst, p, to_original) {
                return false;
            }
            let (x, y) = ((p[0] * to_original) as i64, (p[1] * to_original) as i64);
            let m = mask.get_or_insert_with(|| inst.mask.to_mask());
            let (ya, yb) = ((y - MASK_MARGIN).max(0), (y + MASK_MARGIN).min(h - 1));
            let (xa, xb) = ((x - MASK_MARGIN).max(0), (x + MASK_MARGIN).min(w - 1));
            (ya..=yb).any(|yy| (xa..=xb).any(|xx| m[(yy * w + xx) as usize] != 0))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::local_features::rng::SplitMix64;
    use crate::rle::Rle;

    /// Colourful blobs on a gradient: texture SIFT finds keypoints in, different for each seed.
    fn texture(w: u32, h: u32, seed: u64) -> RgbImage {
        let mut rng = SplitMix64(seed);
        let mut next = move || rng.uniform(0.0, 1.0);
        let blobs: Vec<[f32; 6]> = (0..60)
            .map(|_| {
                [
                    next() * w as f32,
                    next() * h as f32,
                    2.0 + next() * 9.0,
                    next() * 255.0,
                    next() * 255.0,
                    next() * 255.0,
                ]
            })
            .collect();
        RgbImage::from_fn(w, h, |x, y| {
            let mut c = [40.0 + x as f32 * 0.2, 60.0, 50.0 + y as f32 * 0.2];
            for b in &blobs {
                let d2 = (x as f32 - b[0]).powi(2) + (y as f32 - b[1]).powi(2);
                let a = (-d2 / (2.0 * b[2] * b[2])).exp();
                for k in 0..3 {
                    c[k] = c[k] * (1.0 - a) + b[3 + k] * a;
                }
            }
            image::Rgb(c.map(|v| v.clamp(0.0, 255.0) as u8))
        })
    }

    fn instance(score: f32, (w, h): (u32, u32), [x0, y0, x1, y1]: [u32; 4]) -> Instance {
        let mask: Vec<u8> = (0..h)
            .flat_map(|y| (0..w).map(move |x| u8::from(x >= x0 && x < x1 && y >= y0 && y < y1)))
            .collect();
        Instance::of_mask(score, Rle::from_mask(&mask, h, w))
    }

    #[test]
    fn the_item_that_shows_the_patch_keeps_its_score_the_other_loses_half() {
        let photo = texture(160, 120, 1);
        let mut scene = texture(420, 300, 2);
        image::imageops::replace(&mut scene, &photo, 40, 50);
        let dims = scene.dimensions();
        let sku = PatchEmbedding {
            levels: Vec::new(),
            palette: None,
            local: vec![photo_keypoints(&photo)],
        };
        let features = ImageFeatures::of_scene(&scene);
        let cfg = LocalFeatureConfig::default();
        let item = instance(0.6, dims, [40, 50, 200, 170]);
        let elsewhere = instance(0.8, dims, [250, 140, 410, 290]);
        let mut found = vec![elsewhere.clone(), item.clone()];
        verify(&mut found, &sku, &features, &cfg, 0.0);
        assert_eq!(found.len(), 2);
        assert_eq!(found[0].bbox, item.bbox, "the verified item ranks first");
        assert_eq!(found[0].score, 0.6, "full evidence keeps the score");
        assert!(found[1].score < 0.8 * 0.7, "{}", found[1].score);
        // Below the threshold after verification: dropped.
        let mut cut = vec![elsewhere.clone(), item.clone()];
        verify(&mut cut, &sku, &features, &cfg, 0.59);
        assert_eq!(cut.len(), 1);
        // A SKU stored without local features is left alone.
        let old = PatchEmbedding {
            local: Vec::new(),
            ..sku
        };
        let mut same = vec![elsewhere, item];
        verify(&mut same, &old, &features, &cfg, 0.0);
        assert_eq!((same[0].score, same[1].score), (0.8, 0.6));
    }

    #[test]
    fn the_factor_spans_one_minus_weight_to_one() {
        let c = LocalFeatureConfig {
            weight: 0.5,
            full_inliers: 8,
        };
        assert_eq!(c.factor(0), 0.5);
        assert_eq!(c.factor(4), 0.5);
        assert_eq!(c.factor(8), 0.75);
        assert_eq!(c.factor(12), 1.0);
        assert_eq!(c.factor(500), 1.0);
        let off = LocalFeatureConfig { weight: 0.0, ..c };
        assert_eq!(off.factor(0), 1.0);
        assert!(LocalFeatureConfig { weight: 1.5, ..c }.validate().is_err());
        assert!(LocalFeatureConfig {
            full_inliers: 0,
            ..c
        }
        .validate()
        .is_err());
    }
}
