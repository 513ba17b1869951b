//! The COCOeval algorithm of pycocotools (`evaluate` -> `evaluateImg` -> `accumulate` -> `summarize`) for
//! area range "all", reproduced step for step so the figures agree with the reference implementation:
//! the same stable score sorts, the same greedy matching (non-crowd ground truth preferred, crowd ground
//! truth matching any number of detections, which are then ignored), the same 101-point interpolated
//! precision and the same averaging over categories that have ground truth.

use std::cmp::Ordering;
use std::collections::{BTreeMap, BTreeSet, HashMap};

use anyhow::{ensure, Result};
use rayon::prelude::*;

use super::iou::{box64, box_matrix, decode_rle, json_f64, mask_matrix, IouMatrix};
use super::{EvalParams, IouType, Metrics, OperatingPoint};
use crate::dataset::{CocoAnnotation, CocoDataset, CocoDetection};

/// Number of IoU thresholds (0.50:0.05:0.95).
pub const NUM_IOU_THRS: usize = 10;
/// Number of recall thresholds (0:0.01:1).
pub const NUM_REC_THRS: usize = 101;
/// Index of IoU 0.75 among the thresholds.
const T75: usize = 5;
/// Area range "all": `[0 ** 2, 1e5 ** 2]`.
const AREA_ALL: (f64, f64) = (0.0, 1e10);

/// `np.linspace(.5, 0.95, 10)`, computed as numpy does (`i * step + start`, last = stop) so thresholds
/// such as 0.8999999999999999 are bit-identical.
pub fn iou_thresholds() -> [f64; NUM_IOU_THRS] {
    linspace(0.5, 0.95)
}

/// `np.linspace(0, 1, 101)`.
pub fn recall_thresholds() -> [f64; NUM_REC_THRS] {
    linspace(0.0, 1.0)
}

fn linspace<const N: usize>(start: f64, stop: f64) -> [f64; N] {
    let step = (stop - start) / (N - 1) as f64;
    let mut out = [0.0; N];
    for (i, v) in out.iter_mut().enumerate() {
        *v = i as f64 * step + start;
    }
    out[N - 1] = stop;
    out
}

/// Descending order for a stable sort; scores are finite (checked), and unlike `total_cmp` this keeps
/// -0.0 and 0.0 tied, as numpy's sort of `-score` does.
fn desc(a: f64, b: f64) -> Ordering {
    b.partial_cmp(&a).unwrap_or(Ordering::Equal)
}

/// What `evaluateImg` keeps of one (image, category): detections in score order, per threshold.
struct ImageEval {
    scores: Vec<f64>,
    /// `[t][d]`: matched to some ground truth (pycocotools' `dtMatches != 0`).
    matched: Vec<Vec<bool>>,
    /// `[t][d]`: matched to an ignored (crowd) ground truth, or unmatched and outside the area range.
    ignored: Vec<Vec<bool>>,
    /// Ground truth that counts (`gtIgnore == 0`).
    num_gt: usize,
}

/// Per-category result of `accumulate`.
struct CategoryEval {
    /// `[t][r]` interpolated precision.
    precision: Vec<[f64; NUM_REC_THRS]>,
    /// `[t]` final recall.
    recall: Vec<f64>,
}

/// The inputs of one (image, category) cell.
struct Cell<'a> {
    hw: [u32; 2],
    gts: Vec<&'a CocoAnnotation>,
    dts: Vec<&'a CocoDetection>,
}

pub(crate) fn evaluate(
    gt: &CocoDataset,
    dets: &[CocoDetection],
    params: &EvalParams,
) -> Result<Metrics> {
    let image_hw: HashMap<u64, [u32; 2]> = gt
        .images
        .iter()
        .map(|im| (im.id, [im.height, im.width]))
        .collect();
    // p.imgIds = np.unique(...): sorted and deduplicated.
    let image_ids: BTreeSet<u64> = match &params.image_ids {
        None => image_hw.keys().copied().collect(),
        Some(ids) => {
            ensure!(!ids.is_empty(), "empty image subset: nothing to evaluate");
            for id in ids {
                ensure!(
                    image_hw.contains_key(id),
                    "image id {id} of the subset is not in the ground truth"
                );
            }
            ids.iter().copied().collect()
        }
    };
    let cat_ids: BTreeSet<u64> = gt.categories.iter().map(|c| c.id).collect();

    // Cells keyed (category, image): accumulate concatenates images in sorted id order per category.
    // Within a cell, annotations and detections keep their file order (what stable sorts break ties by).
    let mut cells: BTreeMap<(u64, u64), Cell> = BTreeMap::new();
    for a in &gt.annotations {
        if image_ids.contains(&a.image_id) && cat_ids.contains(&a.category_id) {
            cell(&mut cells, &image_hw, a.category_id, a.image_id)
                .gts
                .push(a);
        }
    }
    for (i, d) in dets.iter().enumerate() {
        // loadRes asserts every result belongs to an image of the ground truth.
        ensure!(
            image_hw.contains_key(&d.image_id),
            "detection {i}: image id {} is not in the ground truth",
            d.image_id
        );
        ensure!(
            d.score.is_finite(),
            "detection {i}: score {} is not finite",
            d.score
        );
        if image_ids.contains(&d.image_id) && cat_ids.contains(&d.category_id) {
            cell(&mut cells, &image_hw, d.category_id, d.image_id)
                .dts
                .push(d);
        }
    }

    let cells: Vec<((u64, u64), Cell)> = cells.into_iter().collect();
    let evals: Vec<Result<Option<ImageEval>>> = cells
        .par_iter()
        .map(|((cat, img), c)| evaluate_image(c, params, *cat, *img))
        .collect();

    let mut categories: Vec<CategoryEval> = Vec::new();
    let mut current: Option<u64> = None;
    let mut per_image: Vec<ImageEval> = Vec::new();
    // (score, true positive) at IoU 0.5 of every counted detection, and the ground truth that counts.
    let mut pooled: Vec<(f64, bool)> = Vec::new();
    let mut pooled_gt = 0;
    for (((cat, _), _), ev) in cells.iter().zip(evals) {
        if current != Some(*cat) {
            categories.extend(accumulate(&per_image));
            per_image.clear();
            current = Some(*cat);
        }
        if let Some(e) = ev? {
            pooled_gt += e.num_gt;
            pooled.extend(
                (0..e.scores.len())
                    .filter(|&d| !e.ignored[0][d])
                    .map(|d| (e.scores[d], e.matched[0][d])),
            );
            per_image.push(e);
        }
    }
    categories.extend(accumulate(&per_image));
    let mut metrics = summarize(&categories);
    metrics.operating = best_f1(&mut pooled, pooled_gt);
    Ok(metrics)
}

/// The score threshold with the best F1 over `dets` (score, true positive) against `num_gt` ground
/// truths. Thresholds are taken at detection scores, keeping every detection tied at the threshold.
/// `None` without ground truth or detections.
pub fn best_f1(dets: &mut [(f64, bool)], num_gt: usize) -> Option<OperatingPoint> {
    if num_gt == 0 || dets.is_empty() {
        return None;
    }
    dets.sort_by(|a, b| desc(a.0, b.0));
    let mut best: Option<OperatingPoint> = None;
    let mut tp = 0usize;
    for (i, &(score, hit)) in dets.iter().enumerate() {
        tp += usize::from(hit);
        if dets.get(i + 1).is_some_and(|n| n.0 == score) {
            continue; // not the end of a tie group
        }
        let precision = tp as f64 / (i + 1) as f64;
        let recall = tp as f64 / num_gt as f64;
        let f1 = if tp == 0 {
            0.0
        } else {
            2.0 * precision * recall / (precision + recall)
        };
        if best.is_none_or(|b| f1 > b.f1) {
            best = Some(OperatingPoint {
                score_threshold: score,
                precision,
                recall,
                f1,
            });
        }
    }
    best
}

fn cell<'c, 'a>(
    cells: &'c mut BTreeMap<(u64, u64), Cell<'a>>,
    image_hw: &HashMap<u64, [u32; 2]>,
    cat: u64,
    img: u64,
) -> &'c mut Cell<'a> {
    cells.entry((cat, img)).or_insert_with(|| Cell {
        hw: image_hw[&img],
        gts: Vec::new(),
        dts: Vec::new(),
    })
}

/// `computeIoU` + `evaluateImg` for one cell, with `maxDet = params.max_dets`.
fn evaluate_image(
    cell: &Cell,
    params: &EvalParams,
    cat: u64,
    img: u64,
) -> Result<Option<ImageEval>> {
    if cell.gts.is_empty() && cell.dts.is_empty() {
        return Ok(None);
    }
    // gt sorted by _ignore (stable): counted ground truth first, so a match to it is preferred.
    let gt_ignore_of = |g: &CocoAnnotation| {
        let area = json_f64(g.area);
        g.iscrowd != 0 || area < AREA_ALL.0 || area > AREA_ALL.1
    };
    let mut gts = cell.gts.clone();
    gts.sort_by_key(|g| gt_ignore_of(g));
    let gt_ignore: Vec<bool> = gts.iter().map(|g| gt_ignore_of(g)).collect();
    let crowd: Vec<bool> = gts.iter().map(|g| g.iscrowd != 0).collect();

    // dt sorted by -score (stable, like mergesort), truncated to maxDet.
    let mut dts = cell.dts.clone();
    dts.sort_by(|a, b| desc(a.score as f64, b.score as f64));
    dts.truncate(params.max_dets);

    let ious = if gts.is_empty() || dts.is_empty() {
        None
    } else {
        Some(iou_matrix(
            &gts,
            &dts,
            &crowd,
            cell.hw,
            params.iou_type,
            cat,
            img,
        )?)
    };

    let thresholds = iou_thresholds();
    let (nd, ng) = (dts.len(), gts.len());
    let mut matched = vec![vec![false; nd]; NUM_IOU_THRS];
    let mut ignored = vec![vec![false; nd]; NUM_IOU_THRS];
    if let Some(ious) = &ious {
        for (t, &thr) in thresholds.iter().enumerate() {
            let mut gt_taken = vec![false; ng];
            for d in 0..nd {
                let mut best_iou = thr.min(1.0 - 1e-10);
                let mut m: Option<usize> = None;
                for g in 0..ng {
                    // A ground truth already matched is only available again if it is a crowd.
                    if gt_taken[g] && !crowd[g] {
                        continue;
                    }
                    // Matched to a counted ground truth and reached the ignored ones: stop.
                    if m.is_some_and(|m| !gt_ignore[m]) && gt_ignore[g] {
                        break;
                    }
                    let iou = ious.get(d, g);
                    if iou < best_iou {
                        continue;
                    }
                    best_iou = iou;
                    m = Some(g);
                }
                if let Some(m) = m {
                    ignored[t][d] = gt_ignore[m];
                    matched[t][d] = true;
                    gt_taken[m] = true;
                }
            }
        }
    }
    // Unmatched detections outside the area range are ignored. loadRes sets a result's area to its
    // bbox w*h whenever the result has a bbox (ours always do), for segm as well.
    for (d, det) in dts.iter().enumerate() {
        let area = json_f64(det.bbox[2]) * json_f64(det.bbox[3]);
        if area < AREA_ALL.0 || area > AREA_ALL.1 {
            for t in 0..NUM_IOU_THRS {
                ignored[t][d] |= !matched[t][d];
            }
        }
    }
    Ok(Some(ImageEval {
        scores: dts.iter().map(|d| d.score as f64).collect(),
        matched,
        ignored,
        num_gt: gt_ignore.iter().filter(|&&i| !i).count(),
    }))
}

fn iou_matrix(
    gts: &[&CocoAnnotation],
    dts: &[&CocoDetection],
    crowd: &[bool],
    hw: [u32; 2],
    iou_type: IouType,
    cat: u64,
    img: u64,
) -> Result<IouMatrix> {
    Ok(match iou_type {
        IouType::Bbox => {
            let g: Vec<_> = gts.iter().map(|g| box64(&g.bbox)).collect();
            let d: Vec<_> = dts.iter().map(|d| box64(&d.bbox)).collect();
            box_matrix(&d, &g, crowd)
        }
        IouType::Segm => {
            let g = gts
                .iter()
                .map(|g| decode_rle(&g.segmentation, hw, &format!("annotation {}", g.id)))
                .collect::<Result<Vec<_>>>()?;
            let d = dts
                .iter()
                .map(|d| {
                    decode_rle(
                        &d.segmentation,
                        hw,
                        &format!("detection on image {img}, category {cat}"),
                    )
                })
                .collect::<Result<Vec<_>>>()?;
            mask_matrix(&d, &g, crowd)
        }
    })
}

/// `accumulate` for one category over its images (in image id order). `None` when the category has no
/// counted ground truth: pycocotools leaves its entries at -1 and `summarize` skips them.
fn accumulate(images: &[ImageEval]) -> Option<CategoryEval> {
    let num_gt: usize = images.iter().map(|e| e.num_gt).sum();
    if images.is_empty() || num_gt == 0 {
        return None;
    }
    // Concatenate in image order, then a stable sort on -score (np.argsort(..., kind='mergesort')).
    let mut dets: Vec<(usize, usize)> = images
        .iter()
        .enumerate()
        .flat_map(|(i, e)| (0..e.scores.len()).map(move |d| (i, d)))
        .collect();
    dets.sort_by(|&(ia, da), &(ib, db)| desc(images[ia].scores[da], images[ib].scores[db]));

    let rec_thrs = recall_thresholds();
    let npig = num_gt as f64;
    let nd = dets.len();
    let mut precision = Vec::with_capacity(NUM_IOU_THRS);
    let mut recall = Vec::with_capacity(NUM_IOU_THRS);
    for t in 0..NUM_IOU_THRS {
        let (mut tp, mut fp) = (0.0f64, 0.0f64);
        let mut rc = Vec::with_capacity(nd);
        let mut pr = Vec::with_capacity(nd);
        for &(i, d) in &dets {
            let e = &images[i];
            if !e.ignored[t][d] {
                if e.matched[t][d] {
                    tp += 1.0;
                } else {
                    fp += 1.0;
                }
            }
            rc.push(tp / npig);
            pr.push(tp / (fp + tp + f64::EPSILON));
        }
        recall.push(rc.last().copied().unwrap_or(0.0));
        // Precision envelope: make it non-increasing from the right.
        for i in (1..nd).rev() {
            if pr[i] > pr[i - 1] {
                pr[i - 1] = pr[i];
            }
        }
        let mut q = [0.0; NUM_REC_THRS];
        for (r, &thr) in rec_thrs.iter().enumerate() {
            // np.searchsorted(rc, thr, side='left'); past the end the precision stays 0.
            let idx = rc.partition_point(|&x| x < thr);
            if idx >= nd {
                break;
            }
            q[r] = pr[idx];
        }
        precision.push(q);
    }
    Some(CategoryEval { precision, recall })
}

/// `summarize` for stats[0], [1], [2] and [8]: means over the categories that have ground truth; -1 when
/// there is none (as pycocotools reports).
fn summarize(categories: &[CategoryEval]) -> Metrics {
    if categories.is_empty() {
        return Metrics {
            map: -1.0,
            map50: -1.0,
            map75: -1.0,
            ar100: -1.0,
            operating: None,
        };
    }
    let k = categories.len() as f64;
    let mean_at = |t: usize| {
        categories
            .iter()
            .map(|c| c.precision[t].iter().sum::<f64>())
            .sum::<f64>()
            / (k * NUM_REC_THRS as f64)
    };
    let map = (0..NUM_IOU_THRS).map(mean_at).sum::<f64>() / NUM_IOU_THRS as f64;
    let ar100 = categories
        .iter()
        .map(|c| c.recall.iter().sum::<f64>())
        .sum::<f64>()
        / (k * NUM_IOU_THRS as f64);
    Metrics {
        map,
        map50: mean_at(0),
        map75: mean_at(T75),
        ar100,
        operating: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn best_f1_picks_the_threshold_by_hand() {
        // 3 ground truths. Sorted: 0.9 hit, 0.8 miss, 0.7 hit, 0.7 hit (tie), 0.2 miss.
        let mut d = vec![
            (0.7, true),
            (0.9, true),
            (0.2, false),
            (0.8, false),
            (0.7, true),
        ];
        let op = best_f1(&mut d, 3).unwrap();
        // At 0.7: 3 of 4 kept are hits, all 3 found: P 0.75, R 1, F1 6/7 (0.9 alone: P 1, R 1/3).
        assert_eq!(op.score_threshold, 0.7);
        assert!((op.precision - 0.75).abs() < 1e-12 && (op.recall - 1.0).abs() < 1e-12);
        assert!((op.f1 - 6.0 / 7.0).abs() < 1e-12);
        assert!(best_f1(&mut [], 3).is_none());
        assert!(best_f1(&mut [(0.5, false)], 0).is_none());
    }

    #[test]
    fn thresholds_match_numpy_linspace() {
        let t = iou_thresholds();
        assert_eq!(t[0], 0.5);
        assert_eq!(t[T75], 0.75);
        // numpy gives 0.8999999999999999 here, not 0.9: an IoU of exactly 0.9 passes this threshold.
        assert_eq!(t[8], 0.8999999999999999);
        assert_eq!(t[9], 0.95);
        let r = recall_thresholds();
        assert_eq!(r.len(), 101);
        assert_eq!(r[100], 1.0);
        assert_eq!(r[7], 0.07);
    }
}
