//! Running a checkpoint over a dataset directory to get COCO detections, then the report.
//!
//! Protocol: for every image, the model is asked for each SKU that has (non-crowd) instances in it, as a
//! picking controller asks for SKUs it knows are in the bin; other SKUs in the scene are distractors.
//! Each SKU is embedded from its first N patch files (sorted by name), for every N asked.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};

use super::{EvalReport, PatchRun};
use crate::dataset::{CocoDetection, CocoRle, DatasetDir};
use crate::inference::job::SegmentJob;
use crate::inference::monochrome::PatchView;
use crate::inference::pipeline::Pipeline;
use crate::inference::postprocess::PostprocessConfig;
use crate::model::net::PatchEmbedding;

pub struct PredictConfig {
    pub data_dir: PathBuf,
    /// Patches per SKU to evaluate with, e.g. [1, 5].
    pub patch_counts: Vec<usize>,
    /// Only the first N images.
    pub limit: Option<usize>,
    /// Mask NMS IoU (the service uses the checkpoint's, `InferenceConfig::default_nms_iou`; `None` turns NMS off).
    pub nms_iou: Option<f32>,
    /// Soft-mask level at which a pixel is object (the service uses the checkpoint's).
    pub mask_threshold: f32,
    /// Smallest mask part kept, as a fraction of the largest (the service uses the checkpoint's).
    pub mask_min_part: Option<f32>,
    /// Cross-SKU arbitration between the SKUs of an image (the service's default; `None`: off).
    pub cross_sku: Option<crate::inference::arbitration::CrossSkuConfig>,
    /// Pixel occupancy's decay (the service uses the checkpoint's; replaces the arbitration).
    pub occupancy_decay: Option<f32>,
    /// Also write each run's detections in COCO results format (pycocotools' `loadRes`) to
    /// `<dir>/detections_<N>patches.json`, for error analysis.
    pub detections_dir: Option<PathBuf>,
    /// Test-time mirroring ([`crate::inference::mirror`]).
    pub mirror: bool,
}

/// Detections kept per image and category, as COCOeval's maxDets.
pub const MAX_DETS: usize = 100;
/// SKUs of an image per forward pass.
const SKUS_PER_PASS: usize = 8;
/// Low, so the precision-recall curve is complete.
pub const EVAL_SCORE_THRESHOLD: f32 = 0.05;

pub fn evaluate_model(pipeline: &Pipeline, cfg: &PredictConfig) -> Result<EvalReport> {
    let mut ds = DatasetDir::open(&cfg.data_dir)?;
    if let Some(n) = cfg.limit {
        ds.coco.images.truncate(n);
        let keep: BTreeSet<u64> = ds.coco.images.iter().map(|i| i.id).collect();
        ds.coco.annotations.retain(|a| keep.contains(&a.image_id));
    }
    let mut runs = Vec::new();
    for &n in &cfg.patch_counts {
        let t = std::time::Instant::now();
        let detections = predict(pipeline, &ds, n, cfg)?;
        if let Some(dir) = &cfg.detections_dir {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            let path = dir.join(format!("detections_{n}patches.json"));
            std::fs::write(&path, serde_json::to_vec(&detections)?)
                .with_context(|| format!("writing {}", path.display()))?;
        }
        tracing::info!(
            patches = n,
            detections = detections.len(),
            secs = t.elapsed().as_secs_f32(),
            "predicted"
        );
        runs.push(PatchRun {
            num_patches: n,
            detections,
        });
    }
    EvalReport::from_runs(&ds.coco, &runs, MAX_DETS)
}

/// COCO detections of the model on every image, SKUs embedded from their first `num_patches` patches.
pub fn predict(
    pipeline: &Pipeline,
    ds: &DatasetDir,
    num_patches: usize,
    cfg: &PredictConfig,
) -> Result<Vec<CocoDetection>> {
    let names: BTreeMap<u64, &str> = ds
        .coco
        .categories
        .iter()
        .map(|c| (c.id, c.name.as_str()))
        .collect();
    // Per (SKU, how its photos are shown): a monochrome bin's SKUs are embedded from grey copies.
    let mut embeddings: BTreeMap<(u64, PatchView), Arc<PatchEmbedding>> = BTreeMap::new();
    let mut embedding = |c: u64, view: PatchView| -> Result<Arc<PatchEmbedding>> {
        if let Some(e) = embeddings.get(&(c, view)) {
            return Ok(e.clone());
        }
        let sku = names
            .get(&c)
            .with_context(|| format!("annotation category {c} has no category entry"))?;
        let paths = ds.patch_paths(sku)?;
        let patches = paths
            .iter()
            .take(num_patches.max(1))
            .map(|p| {
                Ok(image::open(p)
                    .with_context(|| format!("reading {}", p.display()))?
                    .to_rgb8())
            })
            .collect::<Result<Vec<_>>>()?;
        anyhow::ensure!(!patches.is_empty(), "SKU {sku} has no patches");
        let e = Arc::new(pipeline.embed_patches_as(&patches, view)?);
        embeddings.insert((c, view), e.clone());
        Ok(e)
    };
    let by_image = ds.coco.annotations_by_image();
    let pp = PostprocessConfig {
        score_threshold: EVAL_SCORE_THRESHOLD,
        max_instances: MAX_DETS,
        mask_threshold: cfg.mask_threshold,
        mask_min_part: cfg.mask_min_part,
        nms_iou: cfg.nms_iou,
        cross_sku: cfg.cross_sku,
        occupancy_decay: cfg.occupancy_decay,
    };
    let mut out = Vec::new();
    for image in &ds.coco.images {
        let cats: BTreeSet<u64> = by_image
            .get(&image.id)
            .map(|anns| {
                anns.iter()
                    .filter(|a| a.iscrowd == 0)
                    .map(|a| a.category_id)
                    .collect()
            })
            .unwrap_or_default();
        if cats.is_empty() {
            continue;
        }
        let path = ds.image_path(image);
        let rgb = image::open(&path)
            .with_context(|| format!("reading {}", path.display()))?
            .to_rgb8();
        let cat_list: Vec<u64> = cats.into_iter().collect();
        let view = pipeline.view_for(&rgb);
        let embs = cat_list
            .iter()
            .map(|&c| embedding(c, view))
            .collect::<Result<Vec<_>>>()?;
        // All of the image's SKUs in one request, as a WMS that knows the bin's contents asks; they go
        // through the model 8 at a time (with their mirrored views when mirroring: 16 items).
        let job = SegmentJob::prepare(pipeline, &rgb, embs, cfg.mirror)?;
        let per_sku = job.run(pipeline, &pp, SKUS_PER_PASS)?;
        for (&c, instances) in cat_list.iter().zip(per_sku) {
            for inst in instances {
                out.push(CocoDetection {
                    image_id: image.id,
                    category_id: c,
                    segmentation: CocoRle {
                        size: [inst.mask.height, inst.mask.width],
                        counts: inst.mask.to_compressed(),
                    },
                    bbox: inst.bbox,
                    score: inst.score,
                });
            }
        }
    }
    Ok(out)
}
