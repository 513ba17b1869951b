//! `skupatch eval`: a checkpoint at its operating point (or with overrides) over a dataset directory,
//! the report, and (`--write-threshold`) the measured operating threshold stored in the checkpoint's
//! `inference.json`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use crate::eval::predict::{evaluate_model, PredictConfig};
use crate::eval::{EvalReport, ALL};
use crate::inference::arbitration::CrossSkuConfig;
use crate::inference::config::{check_mask_threshold, InferenceConfig, InferenceOverrides};
use crate::inference::pipeline::Pipeline;

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    #[arg(long, default_value = crate::config::DEFAULT_MODEL_DIR)]
    pub model: PathBuf,
    #[arg(long)]
    pub data: PathBuf,
    /// Patch counts to evaluate with, e.g. 1,5.
    #[arg(long, value_delimiter = ',', default_value = "1,5")]
    pub patches: Vec<usize>,
    #[arg(long, default_value = "eval_report.json")]
    pub out: PathBuf,
    /// Evaluate only the first N images.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Mask NMS IoU threshold instead of the checkpoint's (`mask_nms_iou` in its inference.json, else
    /// 0.5; 1 keeps every detection).
    #[arg(long)]
    pub nms_iou: Option<f32>,
    #[command(flatten)]
    pub overrides: InferenceOverrides,
    /// Cross-SKU arbitration: mask IoU above which two SKUs' instances are one item.
    #[arg(long, default_value_t = CrossSkuConfig::default().iou)]
    pub cross_sku_iou: f32,
    /// Cross-SKU arbitration: score factor of the weaker claim (1: off, each SKU on its own).
    #[arg(long, default_value_t = CrossSkuConfig::default().factor)]
    pub cross_sku_factor: f32,
    /// Folder to write each run's detections to (COCO results JSON, `detections_<N>patches.json`).
    #[arg(long)]
    pub detections: Option<PathBuf>,
    /// Store the measured operating threshold (best F1 at mask IoU 0.5, all images, the largest
    /// patch count) as `score_threshold` in the model's inference.json: the service's default cut; and
    /// the mask threshold the run used as `mask_threshold`. The model id does not change.
    #[arg(long)]
    pub write_threshold: bool,
    /// Also run every scene mirrored left-right and merge the two views (test-time mirroring, twice
    /// the network's work; the service's `SegmentRequest.mirror`)
    #[arg(long)]
    pub mirror: bool,
}

/// Runs the evaluation; the report is written to `args.out` and returned.
pub fn run(args: EvalArgs) -> Result<EvalReport> {
    let mut pipeline = Pipeline::load(&args.model)?;
    let cfg = args.overrides.apply(pipeline.inference())?;
    let mask_threshold = cfg.default_mask_threshold();
    check_mask_threshold(mask_threshold).map_err(anyhow::Error::msg)?;
    let mask_min_part = cfg.mask_min_part;
    let occupancy_decay = cfg.occupancy_decay;
    let nms_default = cfg.default_nms_iou();
    pipeline.set_inference(cfg);
    let cross_sku = CrossSkuConfig {
        iou: args.cross_sku_iou,
        factor: args.cross_sku_factor,
    };
    cross_sku.validate().map_err(anyhow::Error::msg)?;
    let report = evaluate_model(
        &pipeline,
        &PredictConfig {
            data_dir: args.data,
            patch_counts: args.patches,
            limit: args.limit,
            nms_iou: Some(args.nms_iou.unwrap_or(nms_default)).filter(|&t| t < 1.0),
            mask_threshold,
            mask_min_part,
            // Factor 1 changes nothing (`arbitrate` returns at once).
            cross_sku: Some(cross_sku),
            occupancy_decay,
            detections_dir: args.detections,
            mirror: args.mirror,
        },
    )?;
    report.save_json(&args.out)?;
    if args.write_threshold {
        write_operating_threshold(&args.model, &report, mask_threshold)?;
    }
    Ok(report)
}

/// `--write-threshold`: the operating point of the largest patch count, all images, masks, stored in
/// `model_dir`'s inference.json with the mask threshold the run used.
pub fn write_operating_threshold(
    model_dir: &Path,
    report: &EvalReport,
    mask_threshold: f32,
) -> Result<()> {
    let (patches, op) = report
        .by_patches
        .iter()
        .filter_map(|(n, subsets)| {
            Some((n.parse::<usize>().ok()?, subsets.get(ALL)?.segm.operating?))
        })
        .max_by_key(|(n, _)| *n)
        .context("--write-threshold: the report has no operating point (no ground truth?)")?;
    let mut cfg = InferenceConfig::load(model_dir)?;
    cfg.score_threshold = Some(op.score_threshold as f32);
    cfg.mask_threshold = Some(mask_threshold);
    cfg.validate().map_err(anyhow::Error::msg)?;
    cfg.save(model_dir)?;
    tracing::info!(
        dir = %model_dir.display(),
        score_threshold = op.score_threshold,
        mask_threshold,
        patches,
        precision = op.precision,
        recall = op.recall,
        f1 = op.f1,
        "operating threshold written (best F1 at mask IoU 0.5)"
    );
    Ok(())
}
