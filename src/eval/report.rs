//! [`EvalReport`]: the figures of one checkpoint on one dataset, per number of patches per SKU ("1", "5")
//! and per image subset ("all", plus one per `images[].difficulty` value: "easy", "hard"), for masks and
//! boxes. Serialised as JSON by `skupatch eval`.

use std::collections::BTreeMap;
use std::fmt;
use std::path::Path;

use anyhow::{ensure, Context, Result};
use serde::{Deserialize, Serialize};

use super::{evaluate, EvalParams, IouType, Metrics};
use crate::dataset::{CocoDataset, CocoDetection};

/// The subset of every image.
pub const ALL: &str = "all";

/// Mask and box metrics of one image subset.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct SubsetMetrics {
    /// Number of images in the subset.
    pub images: usize,
    pub segm: Metrics,
    pub bbox: Metrics,
}

/// The detections of one evaluation run: the model given `num_patches` patches per SKU.
#[derive(Debug, Clone, PartialEq)]
pub struct PatchRun {
    pub num_patches: usize,
    pub detections: Vec<CocoDetection>,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Detections kept per image and category.
    pub max_dets: usize,
    /// Patch count (as a string key, "1", "5") -> subset name ("all", "easy", "hard") -> metrics.
    pub by_patches: BTreeMap<String, BTreeMap<String, SubsetMetrics>>,
}

/// Image ids per subset: "all" and one subset per distinct `difficulty` (images without one are only in
/// "all"). Ids are in `gt.images` order.
pub fn subset_image_ids(gt: &CocoDataset) -> Result<BTreeMap<String, Vec<u64>>> {
    let mut subsets: BTreeMap<String, Vec<u64>> = BTreeMap::new();
    subsets.insert(ALL.to_string(), gt.images.iter().map(|im| im.id).collect());
    for im in &gt.images {
        if let Some(d) = &im.difficulty {
            ensure!(
                d != ALL,
                "image {}: difficulty {ALL:?} would shadow the subset of every image",
                im.id
            );
            subsets.entry(d.clone()).or_default().push(im.id);
        }
    }
    Ok(subsets)
}

impl EvalReport {
    pub fn new(max_dets: usize) -> Self {
        Self {
            max_dets,
            by_patches: BTreeMap::new(),
        }
    }

    /// Evaluates every run on every subset; see [`EvalReport::add_run`].
    pub fn from_runs(gt: &CocoDataset, runs: &[PatchRun], max_dets: usize) -> Result<Self> {
        let mut report = Self::new(max_dets);
        for run in runs {
            report.add_run(gt, run)?;
        }
        Ok(report)
    }

    /// Evaluates one run (segm and bbox) on every subset of [`subset_image_ids`], replacing any earlier
    /// entry for the same patch count.
    pub fn add_run(&mut self, gt: &CocoDataset, run: &PatchRun) -> Result<()> {
        let mut by_subset = BTreeMap::new();
        for (name, ids) in subset_image_ids(gt)? {
            let image_ids = if name == ALL { None } else { Some(ids.clone()) };
            let metrics = |iou_type| {
                let params = EvalParams {
                    iou_type,
                    image_ids: image_ids.clone(),
                    max_dets: self.max_dets,
                };
                evaluate(gt, &run.detections, &params).with_context(|| {
                    format!(
                        "evaluating {iou_type:?}, {} patches, subset {name}",
                        run.num_patches
                    )
                })
            };
            let m = SubsetMetrics {
                images: ids.len(),
                segm: metrics(IouType::Segm)?,
                bbox: metrics(IouType::Bbox)?,
            };
            by_subset.insert(name, m);
        }
        self.by_patches
            .insert(run.num_patches.to_string(), by_subset);
        Ok(())
    }

    /// The metrics of `num_patches` patches on `subset`, if evaluated.
    pub fn get(&self, num_patches: usize, subset: &str) -> Option<&SubsetMetrics> {
        self.by_patches.get(&num_patches.to_string())?.get(subset)
    }

    pub fn to_json_pretty(&self) -> Result<String> {
        Ok(serde_json::to_string_pretty(self)?)
    }

    pub fn save_json(&self, path: &Path) -> Result<()> {
        std::fs::write(path, self.to_json_pretty()?)
            .with_context(|| format!("writing {}", path.display()))
    }

    pub fn load_json(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str(&text)
            .with_context(|| format!("parsing eval report {}", path.display()))
    }
}

/// A plain table, one line per (patches, subset), for the terminal.
impl fmt::Display for EvalReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{:>7} {:<8} {:>6} | {:>6} {:>6} {:>6} {:>6} | {:>6} {:>6} {:>6} {:>6}",
            "patches",
            "subset",
            "images",
            "mAP",
            "AP50",
            "AP75",
            "AR100",
            "boxAP",
            "AP50",
            "AP75",
            "AR100"
        )?;
        // Numeric patch order ("5" before "10"), not the map's string order.
        let mut keys: Vec<&String> = self.by_patches.keys().collect();
        keys.sort_by_key(|k| (k.parse::<usize>().unwrap_or(usize::MAX), k.as_str()));
        for k in keys {
            for (subset, m) in &self.by_patches[k] {
                let (s, b) = (&m.segm, &m.bbox);
                writeln!(
                    f,
                    "{k:>7} {subset:<8} {:>6} | {:>6.3} {:>6.3} {:>6.3} {:>6.3} | {:>6.3} {:>6.3} {:>6.3} {:>6.3}",
                    m.images, s.map, s.map50, s.map75, s.ar100, b.map, b.map50, b.map75, b.ar100
                )?;
            }
        }
        Ok(())
    }
}
