//! COCO-style evaluation (the backend of `skupatch eval`): mask and box AP@[.5:.95], AP50, AP75 and
//! AR@100, matching pycocotools' `COCOeval` (checked against it in `tests/eval_pycocotools.rs`).
//!
//! - `coco`: the COCOeval algorithm for area range "all".
//! - `iou`: box and mask IoU matrices (crowd ground truth: intersection over detection area).
//! - `report`: [`EvalReport`], the metrics grouped by patch count and image subset, as JSON.

mod coco;
pub mod command;
mod iou;
pub mod predict;
mod report;

use serde::{Deserialize, Serialize};

use crate::dataset::{CocoDataset, CocoDetection};

pub use coco::{best_f1, iou_thresholds, recall_thresholds, NUM_IOU_THRS, NUM_REC_THRS};
pub use report::{subset_image_ids, EvalReport, PatchRun, SubsetMetrics, ALL};

/// Which geometry the IoU is computed on (pycocotools' `iouType`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum IouType {
    /// Masks (`segmentation` RLE).
    Segm,
    /// Boxes (`bbox` xywh).
    Bbox,
}

/// The summary figures of `COCOeval.summarize()` we report. All are -1 when no category has ground
/// truth in the evaluated images, as pycocotools prints.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// AP@[.5:.95], area all, maxDets 100 (`stats[0]`).
    pub map: f64,
    /// AP@.5 (`stats[1]`).
    pub map50: f64,
    /// AP@.75 (`stats[2]`).
    pub map75: f64,
    /// AR@100 averaged over IoU thresholds and categories (`stats[8]`).
    pub ar100: f64,
    /// Best-F1 score threshold at IoU 0.5 (not a pycocotools figure): where a client that keeps every
    /// answer above one threshold does best. `None` when nothing was evaluated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub operating: Option<OperatingPoint>,
}

/// Precision, recall and F1 at IoU 0.5 of the detections scoring at least `score_threshold`, pooled
/// over all images and categories (crowd matches ignored, as in COCOeval).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct OperatingPoint {
    pub score_threshold: f64,
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
}

/// What to evaluate.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalParams {
    pub iou_type: IouType,
    /// Restrict to these images (pycocotools' `params.imgIds`), e.g. only the "hard" ones. `None`: all.
    pub image_ids: Option<Vec<u64>>,
    /// Detections kept per image and category, highest scores first (100 in COCO).
    pub max_dets: usize,
}

impl EvalParams {
    /// COCO defaults: all images, 100 detections.
    pub fn new(iou_type: IouType) -> Self {
        Self {
            iou_type,
            image_ids: None,
            max_dets: 100,
        }
    }
}

/// Evaluates `dets` (COCO results format) against `gt`, with categories taken from `gt.categories`
/// (detections of other categories are not evaluated, as in pycocotools). Errors on a detection for an
/// image not in `gt` (pycocotools' `loadRes` asserts the same), a non-finite score, a subset naming an
/// unknown image, or a segmentation whose size is not its image's.
pub fn evaluate(
    gt: &CocoDataset,
    dets: &[CocoDetection],
    params: &EvalParams,
) -> anyhow::Result<Metrics> {
    coco::evaluate(gt, dets, params)
}

#[cfg(test)]
mod tests;
