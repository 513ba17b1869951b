//! The set-prediction loss (paper sec. III-E with Deformable-DETR habits): per decoder layer, match
//! queries to GT with the Hungarian matcher, then sigmoid focal loss on the class logit (normalised by
//! the number of GT; optionally IoU-aware, [`LossConfig::class_iou_power`]), L1 + GIoU on matched
//! boxes, smooth-L1 on matched mask DCT vectors. The final layer
//! and every auxiliary layer get the same loss, each with its own matching. Two-stage models add a dense
//! loss on their encoder proposals ([`proposal_loss`]): no matching, every token on an instance counts.

use anyhow::{ensure, Result};
use candle_core::{DType, Tensor};
use serde::{Deserialize, Serialize};

use super::boxes::{cxcywh_to_xyxy, cxcywh_to_xyxy_t, giou_xyxy_t, iou_xyxy};
use super::matcher::MatchCost;
use crate::model::proposals::ProposalOutput;

/// Loss weights and shapes.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct LossConfig {
    pub class: f64,
    pub bbox_l1: f64,
    pub giou: f64,
    pub mask: f64,
    pub focal_alpha: f64,
    pub focal_gamma: f64,
    /// Smooth-L1 transition point for mask coefficients (orthonormal DCT of a 0/1 grid: the DC term is
    /// up to R, the rest mostly well below 1).
    pub mask_beta: f64,
    /// Losses on every decoder layer, not only the last.
    pub aux: bool,
    pub matcher: MatchCost,
    /// Weight of the dense two-stage proposal loss (class, L1 and GIoU weighted as above) relative to
    /// one decoder layer. Absent in older run states: 1.
    #[serde(default = "one")]
    pub proposal: f64,
    /// Weight of a Dice loss on the matched masks decoded to the R x R box grid. Smooth-L1 on DCT
    /// coefficients weighs every frequency alike; Dice weighs what IoU (the metric) weighs: the overlap.
    /// 0 (older runs and the first stages of the recipe): off.
    #[serde(default)]
    pub mask_dice: f64,
    /// Weight of the mask refinement head's loss (`train::refine_loss`), for models that have the head.
    #[serde(default = "one")]
    pub mask_refine: f64,
    /// Box IoU from which a refined query learns an instance's mask (`train::refine_loss`).
    #[serde(default = "refine_min_iou")]
    pub refine_min_iou: f64,
    /// IoU-aware class targets (after the quality focal loss of GFL, Li et al. 2020): a matched query's
    /// (and a positive proposal token's) class target is its detached box IoU with the instance to this
    /// power, so the score ranks well-placed detections above loose ones. 0 (also when absent): hard
    /// 0/1 targets.
    #[serde(default)]
    pub class_iou_power: f64,
    /// With `class_iou_power > 0`, a matched query's target also takes its decoded mask's IoU with the
    /// instance's mask on the box grid (to the same power): the metric is mask AP, and a box can be
    /// right around a wrong mask. Needs the Dice term's codec basis (`mask_dice > 0`). Absent: off.
    #[serde(default)]
    pub class_mask_iou: bool,
}

/// Smallest soft class target: a matched query whose box misses its instance still counts as positive.
const MIN_SOFT_TARGET: f64 = 0.01;

/// Predicted `[B, T, 4]` `cxcywh` boxes, detached, as host rows.
type HostBoxes = Vec<Vec<Vec<f32>>>;

fn host_boxes(boxes: &Tensor) -> Result<HostBoxes> {
    Ok(boxes.detach().to_dtype(DType::F32)?.to_vec3()?)
}

/// Class targets of positives: 1, or with a power their predicted box's IoU with the instance (the
/// mask's IoU joins later, [`scale_by_mask_iou`]).
struct ClassTargets<'a> {
    /// Present exactly when `power > 0`.
    boxes: Option<&'a HostBoxes>,
    power: f64,
}

impl ClassTargets<'_> {
    /// Target of prediction `j` of item `i`, a positive for the instance whose box is `gt`.
    fn of(&self, i: usize, j: usize, gt: [f32; 4]) -> f32 {
        let Some(boxes) = self.boxes else { return 1.0 };
        let p = &boxes[i][j];
        let iou = iou_xyxy(
            cxcywh_to_xyxy([p[0], p[1], p[2], p[3]].map(f64::from)),
            cxcywh_to_xyxy(gt.map(f64::from)),
        );
        iou.max(MIN_SOFT_TARGET).powf(self.power) as f32
    }
}

/// Box IoU from which a refined query learns a ground-truth mask, unless the config says otherwise.
pub const REFINE_MIN_IOU: f64 = 0.5;

fn refine_min_iou() -> f64 {
    REFINE_MIN_IOU
}

fn one() -> f64 {
    1.0
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            class: 2.0,
            bbox_l1: 5.0,
            giou: 2.0,
            mask: 5.0,
            focal_alpha: 0.25,
            focal_gamma: 2.0,
            mask_beta: 1.0,
            aux: true,
            matcher: MatchCost::default(),
            proposal: 1.0,
            mask_dice: 0.0,
            mask_refine: 1.0,
            refine_min_iou: refine_min_iou(),
            class_iou_power: 0.0,
            class_mask_iou: false,
        }
    }
}

/// Ground truth of one (scene, SKU) sample.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Target {
    /// `cxcywh` normalised to the canvas.
    pub boxes: Vec<[f32; 4]>,
    /// One mask coefficient vector (length M) per box.
    pub masks: Vec<Vec<f32>>,
    /// Crowd regions (`cxcywh`, normalised): unmatched queries mostly inside one are not pushed
    /// towards "no object".
    pub ignore: Vec<[f32; 4]>,
    /// Per box, its mask on a box-relative `R x R` grid (row-major, 0..1), which assigns encoder
    /// tokens to instances for the proposal loss. Empty: tokens inside the box count.
    pub shapes: Vec<Vec<f32>>,
}

/// One decoder layer's outputs: `logits [B, K]`, `boxes [B, K, 4]`, `masks [B, K, M]`.
#[derive(Debug, Clone, Copy)]
pub struct LayerPreds<'a> {
    pub logits: &'a Tensor,
    pub boxes: &'a Tensor,
    pub masks: &'a Tensor,
}

/// Unweighted loss terms of one layer (scalar tensors, with gradients).
#[derive(Debug, Clone)]
pub struct LayerLoss {
    pub class: Tensor,
    pub bbox_l1: Tensor,
    pub giou: Tensor,
    pub mask: Tensor,
    /// Dice loss of the decoded masks (zero without a decoder basis).
    pub mask_dice: Tensor,
}

impl LayerLoss {
    /// Only a class term (no positives to regress): the other terms are zero.
    fn class_only(class: Tensor) -> Result<Self> {
        let zero = Tensor::zeros((), DType::F32, class.device())?;
        Ok(Self {
            class,
            bbox_l1: zero.clone(),
            giou: zero.clone(),
            mask: zero.clone(),
            mask_dice: zero,
        })
    }
}

/// What a training step reports: the weighted total to back-propagate and the final layer's parts.
#[derive(Debug, Clone)]
pub struct LossParts {
    pub total: Tensor,
    pub class: f32,
    pub bbox_l1: f32,
    pub giou: f32,
    pub mask: f32,
    pub mask_dice: f32,
    /// Weighted proposal loss (0 without two-stage outputs).
    pub proposal: f32,
    /// Mask refinement loss, BCE + Dice (0 without the head); the trainer fills it in.
    pub mask_refine: f32,
    pub num_gt: usize,
}

impl LossParts {
    /// `wa * a + wb * b`, part by part (the halves of a split batch, weighted by sample count).
    pub fn weighted(
        a: &LossParts,
        wa: f64,
        b: &LossParts,
        wb: f64,
    ) -> candle_core::Result<LossParts> {
        let mix = |x: f32, y: f32| (wa * x as f64 + wb * y as f64) as f32;
        Ok(LossParts {
            total: ((&a.total * wa)? + (&b.total * wb)?)?,
            class: mix(a.class, b.class),
            bbox_l1: mix(a.bbox_l1, b.bbox_l1),
            giou: mix(a.giou, b.giou),
            mask: mix(a.mask, b.mask),
            mask_dice: mix(a.mask_dice, b.mask_dice),
            proposal: mix(a.proposal, b.proposal),
            mask_refine: mix(a.mask_refine, b.mask_refine),
            num_gt: a.num_gt + b.num_gt,
        })
    }
}

/// Elementwise sigmoid focal loss (Lin et al.): `alpha_t |p - t|^gamma BCE(x, t)`, `alpha_t` being
/// `alpha` where `t > 0` and `1 - alpha` elsewhere. For 0/1 targets `|p - t| = 1 - p_t`; for soft
/// targets it is the quality focal loss, whose minimum is at `p = t`.
pub fn sigmoid_focal_elems(
    logits: &Tensor,
    targets: &Tensor,
    alpha: f64,
    gamma: f64,
) -> Result<Tensor> {
    // Stable BCE with logits: max(x, 0) - x t + ln(1 + e^{-|x|}).
    let ce =
        ((logits.relu()? - (logits * targets)?)? + (logits.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
    let p = candle_nn::ops::sigmoid(logits)?;
    let one_minus_pt = (&p - targets)?.abs()?;
    let modulator = if gamma == 2.0 {
        one_minus_pt.sqr()?
    } else {
        // Clamped so the power's gradient stays finite at 0.
        one_minus_pt.clamp(1e-12f32, 1f32)?.powf(gamma)?
    };
    let positive = targets.gt(0f64)?.to_dtype(targets.dtype())?;
    let alpha_t = positive.affine(2.0 * alpha - 1.0, 1.0 - alpha)?;
    Ok((alpha_t * modulator)?.mul(&ce)?)
}

/// Smooth-L1 summed over all elements: `0.5 d^2 / beta` below `beta`, `d - 0.5 beta` above.
pub fn smooth_l1(pred: &Tensor, target: &Tensor, beta: f64) -> Result<Tensor> {
    let d = (pred - target)?.abs()?;
    let small = d.minimum(beta)?;
    let quad = (small.sqr()? * (0.5 / beta))?;
    Ok((quad + (d - small)?)?.sum_all()?)
}

/// Loss of one layer for given matches (`(query, gt)` per image); `num_gt` normalises. `mask_basis`
/// (`[M, R*R]`, [`crate::model::dct::MaskCodec::basis`]) turns on the Dice term.
pub fn layer_loss(
    layer: LayerPreds,
    targets: &[Target],
    matches: &[Vec<(usize, usize)>],
    num_gt: f64,
    cfg: &LossConfig,
    mask_basis: Option<&Tensor>,
) -> Result<LayerLoss> {
    let (b, k) = layer.logits.dims2()?;
    let m = layer.masks.dim(2)?;
    let dev = layer.logits.device();
    ensure!(
        targets.len() == b && matches.len() == b,
        "{b} predictions, {} targets",
        targets.len()
    );
    let mut cls_t = vec![0f32; b * k];
    let mut idx = Vec::new();
    let mut tgt_boxes = Vec::new();
    let mut tgt_masks = Vec::new();
    let mut tgt_shapes = Vec::new();
    // One host copy of the boxes for what needs them: soft targets and crowd regions.
    let soft_targets = cfg.class_iou_power > 0.0;
    let crowds = targets.iter().any(|t| !t.ignore.is_empty());
    let pred_boxes = (soft_targets || crowds)
        .then(|| host_boxes(layer.boxes))
        .transpose()?;
    let class_targets = ClassTargets {
        boxes: pred_boxes.as_ref().filter(|_| soft_targets),
        power: cfg.class_iou_power,
    };
    for (i, (t, ms)) in targets.iter().zip(matches).enumerate() {
        for &(q, g) in ms {
            cls_t[i * k + q] = class_targets.of(i, q, t.boxes[g]);
            idx.push((i * k + q) as u32);
            tgt_boxes.extend_from_slice(&t.boxes[g]);
            ensure!(
                t.masks[g].len() == m,
                "target mask has {} coefficients, head gives {m}",
                t.masks[g].len()
            );
            tgt_masks.extend_from_slice(&t.masks[g]);
            if let Some(b) = mask_basis {
                let shape = t.shapes.get(g).map_or(&[][..], |s| &s[..]);
                ensure!(
                    shape.len() == b.dim(1)?,
                    "target mask grid has {} cells, the codec decodes {}",
                    shape.len(),
                    b.dim(1)?
                );
                tgt_shapes.extend_from_slice(shape);
            }
        }
    }
    let cls_w = match &pred_boxes {
        Some(boxes) if crowds => Some(ignore_weights(boxes, targets, &cls_t, k)),
        _ => None,
    };
    let n = idx.len();
    if n == 0 {
        return LayerLoss::class_only(class_loss(&layer, cls_t, cls_w, num_gt, cfg)?);
    }
    let idx_t = Tensor::from_slice(&idx, n, dev)?;
    let (bbox_l1, giou) = box_losses(layer.boxes, &idx_t, tgt_boxes, num_gt)?;
    let pm = layer
        .masks
        .to_dtype(DType::F32)?
        .reshape((b * k, m))?
        .index_select(&idx_t, 0)?;
    let tm = Tensor::from_vec(tgt_masks, (n, m), dev)?;
    // Mean over the M coefficients so the term's scale does not grow with M.
    let mask = (smooth_l1(&pm, &tm, cfg.mask_beta)? / (num_gt * m as f64))?;
    let mask_dice = match mask_basis {
        Some(b) => {
            let soft = pm.matmul(b)?.clamp(0f32, 1f32)?;
            if soft_targets && cfg.class_mask_iou {
                scale_by_mask_iou(&mut cls_t, &idx, &soft, &tgt_shapes, cfg.class_iou_power)?;
            }
            let ts = Tensor::from_vec(tgt_shapes, (n, b.dim(1)?), dev)?;
            (dice_loss(&soft, &ts)? / num_gt)?
        }
        None => Tensor::zeros((), DType::F32, dev)?,
    };
    let class = class_loss(&layer, cls_t, cls_w, num_gt, cfg)?;
    Ok(LayerLoss {
        class,
        bbox_l1,
        giou,
        mask,
        mask_dice,
    })
}

/// Focal class loss of a layer for targets `cls_t` (`[B*K]`) and optional per-query weights.
fn class_loss(
    layer: &LayerPreds,
    cls_t: Vec<f32>,
    cls_w: Option<Vec<f32>>,
    num_gt: f64,
    cfg: &LossConfig,
) -> Result<Tensor> {
    let (b, k) = layer.logits.dims2()?;
    let dev = layer.logits.device();
    let logits = layer.logits.to_dtype(DType::F32)?;
    let cls_t = Tensor::from_vec(cls_t, (b, k), dev)?;
    let focal = sigmoid_focal_elems(&logits, &cls_t, cfg.focal_alpha, cfg.focal_gamma)?;
    let focal = match cls_w {
        Some(w) => (focal * Tensor::from_vec(w, (b, k), dev)?)?,
        None => focal,
    };
    Ok((focal.sum_all()? / num_gt)?)
}

/// Multiplies the class targets of the matched queries `idx` (rows of `decoded`, their masks on the
/// box grid, `[n, cells]`) by their mask's IoU with the instance's (`shapes`, row by row) to `power`.
fn scale_by_mask_iou(
    cls_t: &mut [f32],
    idx: &[u32],
    decoded: &Tensor,
    shapes: &[f32],
    power: f64,
) -> Result<()> {
    let grid = decoded.detach().to_vec2::<f32>()?;
    let cells = decoded.dim(1)?;
    for ((pred, t), &q) in grid.iter().zip(shapes.chunks(cells)).zip(idx) {
        let iou = mask_grid_iou(pred, t).max(MIN_SOFT_TARGET);
        let c = &mut cls_t[q as usize];
        *c = (*c * iou.powf(power) as f32).max(MIN_SOFT_TARGET as f32);
    }
    Ok(())
}

/// IoU of two masks on the same box grid, each thresholded at 0.5; two empty masks agree fully.
fn mask_grid_iou(pred: &[f32], target: &[f32]) -> f64 {
    let (mut inter, mut union) = (0usize, 0usize);
    for (&p, &t) in pred.iter().zip(target) {
        let (p, t) = (p >= 0.5, t >= 0.5);
        inter += usize::from(p && t);
        union += usize::from(p || t);
    }
    if union == 0 {
        1.0
    } else {
        inter as f64 / union as f64
    }
}

/// Sum over rows of `1 - (2 p·t + 1) / (|p| + |t| + 1)` for soft masks `[n, P]` (the +1 keeps an empty
/// target and prediction at zero loss).
pub fn dice_loss(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    let inter = (pred * target)?.sum(1)?;
    let total = (pred.sum(1)? + target.sum(1)?)?;
    let ratio = ((inter * 2.0)? + 1.0)?.div(&(total + 1.0)?)?;
    Ok(ratio.affine(-1.0, 1.0)?.sum_all()?)
}

/// Class-loss weights that drop unmatched queries whose (detached) box lies at least half inside a
/// crowd region.
fn ignore_weights(boxes: &HostBoxes, targets: &[Target], cls_t: &[f32], k: usize) -> Vec<f32> {
    let mut w = vec![1f32; cls_t.len()];
    for (i, t) in targets.iter().enumerate() {
        for (q, b) in boxes[i].iter().enumerate() {
            if cls_t[i * k + q] > 0.0 {
                continue;
            }
            let p = cxcywh_to_xyxy([b[0], b[1], b[2], b[3]].map(f64::from));
            let area = ((p[2] - p[0]) * (p[3] - p[1])).max(1e-12);
            let inside = t.ignore.iter().any(|g| {
                let g = cxcywh_to_xyxy(g.map(f64::from));
                let iw = (p[2].min(g[2]) - p[0].max(g[0])).max(0.0);
                let ih = (p[3].min(g[3]) - p[1].max(g[1])).max(0.0);
                iw * ih / area > 0.5
            });
            if inside {
                w[i * k + q] = 0.0;
            }
        }
    }
    w
}

/// L1 and (1 - GIoU) of the boxes `[B, T, 4]` picked by flat indices `idx` against `targets`
/// (`cxcywh`, 4 per index), each summed and divided by `norm`.
fn box_losses(
    boxes: &Tensor,
    idx: &Tensor,
    targets: Vec<f32>,
    norm: f64,
) -> Result<(Tensor, Tensor)> {
    let n = idx.dim(0)?;
    let pb = boxes
        .to_dtype(DType::F32)?
        .reshape(((), 4))?
        .index_select(idx, 0)?;
    let tb = Tensor::from_vec(targets, (n, 4), boxes.device())?;
    let l1 = ((&pb - &tb)?.abs()?.sum_all()? / norm)?;
    let giou = giou_xyxy_t(&cxcywh_to_xyxy_t(&pb)?, &cxcywh_to_xyxy_t(&tb)?)?;
    let giou = (giou.affine(-1.0, 1.0)?.sum_all()? / norm)?;
    Ok((l1, giou))
}

/// Which GT (if any) each token of `centres` lies on: inside the box and on the mask (`shapes`);
/// the smallest such instance wins. `None` for background.
pub fn assign_tokens(centres: &[[f32; 2]], target: &Target) -> Vec<Option<usize>> {
    centres
        .iter()
        .map(|&[x, y]| {
            let mut best: Option<(usize, f32)> = None;
            for (g, b) in target.boxes.iter().enumerate() {
                let [x0, y0, x1, y1] = cxcywh_to_xyxy(b.map(f64::from)).map(|v| v as f32);
                if x < x0 || x >= x1 || y < y0 || y >= y1 {
                    continue;
                }
                let on_mask = match target.shapes.get(g) {
                    Some(s) if !s.is_empty() => {
                        let r = (s.len() as f64).sqrt() as usize;
                        let u = (((x - x0) / (x1 - x0).max(1e-9)) * r as f32) as usize;
                        let v = (((y - y0) / (y1 - y0).max(1e-9)) * r as f32) as usize;
                        s.get(v.min(r - 1) * r + u.min(r - 1))
                            .is_some_and(|&m| m >= 0.5)
                    }
                    _ => true,
                };
                let area = b[2] * b[3];
                if on_mask && best.is_none_or(|(_, a)| area < a) {
                    best = Some((g, area));
                }
            }
            best.map(|(g, _)| g)
        })
        .collect()
}

/// Dense loss of the two-stage proposals: every token on an instance of the target SKU is a positive
/// for the focal class loss and regresses that instance's box (L1 + GIoU); tokens inside crowd
/// regions are ignored. Normalised by the number of positive tokens. Terms are unweighted.
pub fn proposal_loss(
    p: &ProposalOutput,
    targets: &[Target],
    cfg: &LossConfig,
) -> Result<LayerLoss> {
    let (b, t) = p.logits.dims2()?;
    ensure!(
        targets.len() == b && p.centres.len() == t,
        "proposals: {b} items x {t} tokens, {} targets, {} centres",
        targets.len(),
        p.centres.len()
    );
    let dev = p.logits.device();
    let mut cls_t = vec![0f32; b * t];
    let mut weight = vec![1f32; b * t];
    let mut idx = Vec::new();
    let mut tgt_boxes = Vec::new();
    let pred_boxes = (cfg.class_iou_power > 0.0)
        .then(|| host_boxes(&p.boxes))
        .transpose()?;
    let class_targets = ClassTargets {
        boxes: pred_boxes.as_ref(),
        power: cfg.class_iou_power,
    };
    for (i, target) in targets.iter().enumerate() {
        for (j, a) in assign_tokens(&p.centres, target).into_iter().enumerate() {
            match a {
                Some(g) => {
                    cls_t[i * t + j] = class_targets.of(i, j, target.boxes[g]);
                    idx.push((i * t + j) as u32);
                    tgt_boxes.extend_from_slice(&target.boxes[g]);
                }
                None => {
                    let [x, y] = p.centres[j];
                    let in_crowd = target.ignore.iter().any(|c| {
                        let [x0, y0, x1, y1] = cxcywh_to_xyxy(c.map(f64::from));
                        let (x, y) = (f64::from(x), f64::from(y));
                        x >= x0 && x < x1 && y >= y0 && y < y1
                    });
                    if in_crowd {
                        weight[i * t + j] = 0.0;
                    }
                }
            }
        }
    }
    let n = idx.len();
    let norm = n.max(1) as f64;
    let logits = p.logits.to_dtype(DType::F32)?;
    let cls_t = Tensor::from_vec(cls_t, (b, t), dev)?;
    let focal = sigmoid_focal_elems(&logits, &cls_t, cfg.focal_alpha, cfg.focal_gamma)?;
    let class = ((focal * Tensor::from_vec(weight, (b, t), dev)?)?.sum_all()? / norm)?;
    if n == 0 {
        return LayerLoss::class_only(class);
    }
    let idx = Tensor::from_vec(idx, n, dev)?;
    let (bbox_l1, giou) = box_losses(&p.boxes, &idx, tgt_boxes, norm)?;
    Ok(LayerLoss {
        mask: Tensor::zeros((), DType::F32, dev)?,
        mask_dice: Tensor::zeros((), DType::F32, dev)?,
        class,
        bbox_l1,
        giou,
    })
}

/// Full criterion: `layers` lists the final layer first, then the auxiliary ones (ignored when
/// `!cfg.aux`). Each layer is matched on its own detached predictions. `mask_basis`: see
/// [`layer_loss`]; used only when `cfg.mask_dice > 0`.
pub fn criterion(
    layers: &[LayerPreds],
    proposals: Option<&ProposalOutput>,
    targets: &[Target],
    cfg: &LossConfig,
    mask_basis: Option<&Tensor>,
) -> Result<LossParts> {
    let mask_basis = mask_basis.filter(|_| cfg.mask_dice > 0.0);
    ensure!(!layers.is_empty(), "no decoder layer outputs");
    let num_gt_count: usize = targets.iter().map(|t| t.boxes.len()).sum();
    let num_gt = num_gt_count.max(1) as f64;
    let gt: Vec<Vec<[f32; 4]>> = targets.iter().map(|t| t.boxes.clone()).collect();
    let used = if cfg.aux { layers.len() } else { 1 };
    let mut total: Option<Tensor> = None;
    let mut last = None;
    for (li, layer) in layers.iter().take(used).enumerate() {
        let matches = cfg.matcher.match_batch(layer.logits, layer.boxes, &gt)?;
        let l = layer_loss(*layer, targets, &matches, num_gt, cfg, mask_basis)?;
        let mut weighted = ((((&l.class * cfg.class)? + (&l.bbox_l1 * cfg.bbox_l1)?)?
            + (&l.giou * cfg.giou)?)?
            + (&l.mask * cfg.mask)?)?;
        if mask_basis.is_some() {
            weighted = (weighted + (&l.mask_dice * cfg.mask_dice)?)?;
        }
        total = Some(match total {
            None => weighted,
            Some(t) => (t + weighted)?,
        });
        if li == 0 {
            last = Some(l);
        }
    }
    let (mut total, l) = (
        total.expect("at least one layer"),
        last.expect("at least one layer"),
    );
    let mut proposal = 0f32;
    if let Some(p) = proposals.filter(|_| cfg.proposal > 0.0) {
        let pl = proposal_loss(p, targets, cfg)?;
        let weighted = (((&pl.class * cfg.class)? + (&pl.bbox_l1 * cfg.bbox_l1)?)?
            + (&pl.giou * cfg.giou)?)?
            .affine(cfg.proposal, 0.0)?;
        proposal = weighted.to_scalar()?;
        total = (total + weighted)?;
    }
    Ok(LossParts {
        total,
        proposal,
        class: l.class.to_scalar()?,
        bbox_l1: l.bbox_l1.to_scalar()?,
        giou: l.giou.to_scalar()?,
        mask: l.mask.to_scalar()?,
        mask_dice: l.mask_dice.to_scalar()?,
        mask_refine: 0.0,
        num_gt: num_gt_count,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn t1(v: &[f32]) -> Tensor {
        Tensor::from_slice(v, v.len(), &Device::Cpu).unwrap()
    }

    /// Sigmoid focal loss summed over all elements.
    fn sigmoid_focal_loss(
        logits: &Tensor,
        targets: &Tensor,
        alpha: f64,
        gamma: f64,
    ) -> Result<Tensor> {
        Ok(sigmoid_focal_elems(logits, targets, alpha, gamma)?.sum_all()?)
    }

    #[test]
    fn focal_matches_hand_value() -> Result<()> {
        // x = 0, t = 1: p = 0.5, BCE = ln 2, alpha_t = 0.25, (1 - p)^2 = 0.25.
        let l: f32 = sigmoid_focal_loss(&t1(&[0.0]), &t1(&[1.0]), 0.25, 2.0)?.to_scalar()?;
        assert!((l as f64 - 0.25 * 0.25 * 2f64.ln()).abs() < 1e-6, "{l}");
        // x = 2, t = 0: p = sigmoid(2), BCE = ln(1 + e^2), alpha_t = 0.75, p^2.
        let p = 1.0 / (1.0 + (-2f64).exp());
        let want = 0.75 * p * p * (1.0 + 2f64.exp()).ln();
        let l: f32 = sigmoid_focal_loss(&t1(&[2.0]), &t1(&[0.0]), 0.25, 2.0)?.to_scalar()?;
        assert!((l as f64 - want).abs() < 1e-5, "{l} vs {want}");
        // The general power path agrees with the squared fast path.
        let a: f32 =
            sigmoid_focal_loss(&t1(&[0.3, -1.0]), &t1(&[1.0, 0.0]), 0.25, 2.0)?.to_scalar()?;
        let b: f32 = sigmoid_focal_loss(&t1(&[0.3, -1.0]), &t1(&[1.0, 0.0]), 0.25, 2.0000001)?
            .to_scalar()?;
        assert!((a - b).abs() < 1e-5);
        // Stable for large logits.
        let l: f32 =
            sigmoid_focal_loss(&t1(&[80.0, -80.0]), &t1(&[1.0, 0.0]), 0.25, 2.0)?.to_scalar()?;
        assert!(l.is_finite() && l < 1e-6);
        Ok(())
    }

    #[test]
    fn smooth_l1_both_regimes() -> Result<()> {
        let l: f32 = smooth_l1(&t1(&[0.05, 2.0]), &t1(&[0.0, 0.0]), 0.1)?.to_scalar()?;
        let want = 0.5 * 0.05 * 0.05 / 0.1 + (2.0 - 0.05);
        assert!((l as f64 - want).abs() < 1e-6);
        Ok(())
    }

    #[test]
    fn identical_boxes_give_zero_box_losses() -> Result<()> {
        let dev = Device::Cpu;
        let boxes = Tensor::from_slice(
            &[0.5f32, 0.5, 0.2, 0.3, 0.1, 0.1, 0.1, 0.1],
            (1, 2, 4),
            &dev,
        )?;
        let logits = Tensor::from_slice(&[5.0f32, -5.0], (1, 2), &dev)?;
        let masks = Tensor::from_slice(&[1.0f32, 0.5, 0.0, 0.0], (1, 2, 2), &dev)?;
        let targets = vec![Target {
            boxes: vec![[0.5, 0.5, 0.2, 0.3]],
            masks: vec![vec![1.0, 0.5]],
            ..Default::default()
        }];
        let cfg = LossConfig::default();
        let layer = LayerPreds {
            logits: &logits,
            boxes: &boxes,
            masks: &masks,
        };
        let parts = criterion(&[layer], None, &targets, &cfg, None)?;
        assert!(
            parts.bbox_l1.abs() < 1e-6 && parts.giou.abs() < 1e-5 && parts.mask.abs() < 1e-6,
            "{parts:?}"
        );
        assert!(parts.class > 0.0 && parts.class < 1e-3);
        assert_eq!(parts.num_gt, 1);
        // Aux layers add their own loss: two copies of the layer give twice the total.
        let one: f32 = parts.total.to_scalar()?;
        let two: f32 = criterion(&[layer, layer], None, &targets, &cfg, None)?
            .total
            .to_scalar()?;
        assert!((two - 2.0 * one).abs() < 1e-6);
        // A negative sample (no GT) still yields a finite class loss and zero box terms.
        let neg = vec![Target::default()];
        let p = criterion(&[layer], None, &neg, &cfg, None)?;
        assert!(p.class > 0.0 && p.bbox_l1 == 0.0);
        // A crowd region covering the unmatched query removes its (confidently negative) class loss.
        let crowd = vec![Target {
            ignore: vec![[0.1, 0.1, 0.2, 0.2]],
            ..targets[0].clone()
        }];
        let with_crowd = criterion(&[layer], None, &crowd, &cfg, None)?;
        assert!(with_crowd.class < parts.class);
        Ok(())
    }

    #[test]
    fn soft_targets_are_quality_focal() -> Result<()> {
        // Zero exactly where the probability equals the soft target, positive on either side, and
        // weighted as a positive (alpha), not by the target's value.
        let t = 0.6f64;
        let at = |p: f64| -> Result<f32> {
            let x = (p / (1.0 - p)).ln() as f32;
            Ok(sigmoid_focal_loss(&t1(&[x]), &t1(&[t as f32]), 0.25, 2.0)?.to_scalar()?)
        };
        assert!(at(t)?.abs() < 1e-6);
        let (below, above) = (at(0.4)?, at(0.8)?);
        let bce = |p: f64| -(t * p.ln() + (1.0 - t) * (1.0 - p).ln());
        assert!(
            (below as f64 - 0.25 * 0.04 * bce(0.4)).abs() < 1e-5,
            "{below}"
        );
        assert!(
            (above as f64 - 0.25 * 0.04 * bce(0.8)).abs() < 1e-5,
            "{above}"
        );
        Ok(())
    }

    #[test]
    fn iou_aware_targets_follow_the_box() -> Result<()> {
        let dev = Device::Cpu;
        let gt = [0.5f32, 0.5, 0.2, 0.2];
        let targets = vec![Target {
            boxes: vec![gt],
            masks: vec![vec![0.0, 0.0]],
            ..Default::default()
        }];
        let masks = Tensor::zeros((1, 1, 2), DType::F32, &dev)?;
        let logits = Tensor::from_slice(&[0.0f32], (1, 1), &dev)?;
        let class_at = |pred: [f32; 4], power: f64| -> Result<f32> {
            let boxes = Tensor::from_slice(&pred, (1, 1, 4), &dev)?;
            let layer = LayerPreds {
                logits: &logits,
                boxes: &boxes,
                masks: &masks,
            };
            let cfg = LossConfig {
                class_iou_power: power,
                ..LossConfig::default()
            };
            Ok(criterion(&[layer], None, &targets, &cfg, None)?.class)
        };
        // Power 0 is the hard target whatever the box; a perfect box gives the same at any power.
        let hard = class_at([0.55, 0.5, 0.2, 0.2], 0.0)?;
        assert!((hard - class_at(gt, 0.0)?).abs() < 1e-7);
        assert!((class_at(gt, 1.0)? - hard).abs() < 1e-5);
        // Shifted by a quarter of its width: IoU 0.15 / 0.25 = 0.6; p = 0.5.
        let iou = 0.15f64 / 0.25;
        let want = 0.25 * (0.5 - iou).powi(2) * 2f64.ln();
        let soft = class_at([0.55, 0.5, 0.2, 0.2], 1.0)?;
        assert!((soft as f64 - want).abs() < 1e-5, "{soft} vs {want}");
        assert!(soft < hard);
        Ok(())
    }

    #[test]
    fn mask_loss_is_mean_per_coefficient() -> Result<()> {
        let dev = Device::Cpu;
        let boxes = Tensor::from_slice(&[0.5f32, 0.5, 0.2, 0.3], (1, 1, 4), &dev)?;
        let logits = Tensor::from_slice(&[0.0f32], (1, 1), &dev)?;
        let masks = Tensor::from_slice(&[2.0f32, 0.0], (1, 1, 2), &dev)?;
        let targets = vec![Target {
            boxes: vec![[0.5, 0.5, 0.2, 0.3]],
            masks: vec![vec![0.0, 0.0]],
            ..Default::default()
        }];
        let layer = LayerPreds {
            logits: &logits,
            boxes: &boxes,
            masks: &masks,
        };
        let p = criterion(
            &[layer],
            None,
            &targets,
            &LossConfig {
                mask_beta: 1.0,
                ..Default::default()
            },
            None,
        )?;
        // smooth-L1(2, beta 1) = 1.5 and 0 for the other coefficient: mean 0.75.
        assert!((p.mask - 0.75).abs() < 1e-6, "{}", p.mask);
        Ok(())
    }

    /// A 16 x 16, 64-coefficient mask codec, its basis as a tensor and the left half of the grid.
    #[allow(clippy::type_complexity)]
    fn small_codec_and_left_half(
        dev: &Device,
    ) -> Result<(usize, usize, crate::model::dct::MaskCodec, Tensor, Vec<f32>)> {
        use crate::model::dct::{MaskCodec, MaskCodecConfig};
        let (r, m) = (16, 64);
        let codec = MaskCodec::new(MaskCodecConfig {
            resolution: r,
            coefficients: m,
        });
        let basis = Tensor::from_vec(codec.basis(), (m, r * r), dev)?;
        let left: Vec<f32> = (0..r * r).map(|p| f32::from(p % r < r / 2)).collect();
        Ok((r, m, codec, basis, left))
    }

    #[test]
    fn dice_term_scores_decoded_overlap_and_trains_the_coefficients() -> Result<()> {
        use candle_core::Var;
        let dev = Device::Cpu;
        let (_, m, codec, basis, left) = small_codec_and_left_half(&dev)?;
        // Target: the left half of the box; one prediction exact, one the right half.
        let right: Vec<f32> = left.iter().map(|v| 1.0 - v).collect();
        let target = Target {
            boxes: vec![[0.5, 0.5, 0.2, 0.3]],
            masks: vec![codec.encode(&left)],
            shapes: vec![left.clone()],
            ..Default::default()
        };
        let cfg = LossConfig {
            mask_dice: 1.0,
            ..Default::default()
        };
        let boxes = Tensor::from_slice(&[0.5f32, 0.5, 0.2, 0.3], (1, 1, 4), &dev)?;
        let logits = Tensor::from_slice(&[3.0f32], (1, 1), &dev)?;
        let dice_of = |coeffs: Vec<f32>| -> Result<f32> {
            let masks = Var::from_tensor(&Tensor::from_vec(coeffs, (1, 1, m), &dev)?)?;
            let layer = LayerPreds {
                logits: &logits,
                boxes: &boxes,
                masks: masks.as_tensor(),
            };
            let p = criterion(
                &[layer],
                None,
                std::slice::from_ref(&target),
                &cfg,
                Some(&basis),
            )?;
            let g = p.total.backward()?;
            assert!(
                g.get(masks.as_tensor()).is_some(),
                "no gradient to the mask"
            );
            Ok(p.mask_dice)
        };
        let exact = dice_of(codec.encode(&left))?;
        let wrong = dice_of(codec.encode(&right))?;
        assert!(exact < 0.05, "exact mask: dice loss {exact}");
        assert!(wrong > 0.9, "disjoint mask: dice loss {wrong}");
        // Without a basis (or with weight 0) the term is off.
        let layer = LayerPreds {
            logits: &logits,
            boxes: &boxes,
            masks: &Tensor::from_vec(codec.encode(&right), (1, 1, m), &dev)?,
        };
        let off = criterion(&[layer], None, std::slice::from_ref(&target), &cfg, None)?;
        assert_eq!(off.mask_dice, 0.0);
        Ok(())
    }

    #[test]
    fn mask_iou_targets_follow_the_decoded_mask() -> Result<()> {
        let dev = Device::Cpu;
        let (r, m, codec, basis, left) = small_codec_and_left_half(&dev)?;
        // Target: the left half of the box. The box is exact, so box IoU is 1 and only the mask counts.
        let left_quarter: Vec<f32> = (0..r * r).map(|p| f32::from(p % r < r / 4)).collect();
        let gt = [0.5f32, 0.5, 0.2, 0.3];
        let target = Target {
            boxes: vec![gt],
            masks: vec![codec.encode(&left)],
            shapes: vec![left.clone()],
            ..Default::default()
        };
        let boxes = Tensor::from_slice(&gt, (1, 1, 4), &dev)?;
        let logits = Tensor::from_slice(&[0.0f32], (1, 1), &dev)?;
        let class_of = |shape: &[f32], mask_iou: bool| -> Result<f32> {
            let masks = Tensor::from_vec(codec.encode(shape), (1, 1, m), &dev)?;
            let layer = LayerPreds {
                logits: &logits,
                boxes: &boxes,
                masks: &masks,
            };
            let cfg = LossConfig {
                mask_dice: 1.0,
                class_iou_power: 1.0,
                class_mask_iou: mask_iou,
                ..Default::default()
            };
            let p = criterion(
                &[layer],
                None,
                std::slice::from_ref(&target),
                &cfg,
                Some(&basis),
            )?;
            Ok(p.class)
        };
        // An exact mask keeps the box-only target (1); at p = 0.5 the loss is alpha * 0.25 * ln 2.
        let box_only = class_of(&left_quarter, false)?;
        let exact = class_of(&left, true)?;
        assert!((exact - box_only).abs() < 1e-5, "{exact} vs {box_only}");
        // Half the target's mask: IoU 0.5, so the target is 0.5 and the loss at p = 0.5 vanishes.
        let half = class_of(&left_quarter, true)?;
        assert!(half.abs() < 1e-4, "{half}");
        assert!((mask_grid_iou(&left_quarter, &left) - 0.5).abs() < 1e-9);
        assert_eq!(mask_grid_iou(&[0.0; 4], &[0.0; 4]), 1.0);
        Ok(())
    }

    #[test]
    fn tokens_are_assigned_by_mask_and_smallest_instance() {
        // A big box whose mask is only its left half, and a small box inside its right half.
        let r = 4;
        let left_half: Vec<f32> = (0..r * r)
            .map(|i| if i % r < r / 2 { 1.0 } else { 0.0 })
            .collect();
        let target = Target {
            boxes: vec![[0.5, 0.5, 0.8, 0.8], [0.7, 0.5, 0.2, 0.2]],
            masks: vec![vec![], vec![]],
            ignore: vec![],
            shapes: vec![left_half, vec![]],
        };
        let centres = [[0.3, 0.5], [0.6, 0.3], [0.7, 0.5], [0.95, 0.95]];
        // On the big mask; in the big box but off its mask; on the small box (smaller wins); outside.
        assert_eq!(
            assign_tokens(&centres, &target),
            vec![Some(0), None, Some(1), None]
        );
    }

    fn proposal_loss_default(p: &ProposalOutput, t: &[Target]) -> Result<LayerLoss> {
        proposal_loss(p, t, &LossConfig::default())
    }

    #[test]
    fn proposal_loss_rewards_right_tokens_and_boxes() -> Result<()> {
        let dev = Device::Cpu;
        let centres = vec![[0.25, 0.25], [0.75, 0.25], [0.25, 0.75], [0.75, 0.75]];
        let target = Target {
            boxes: vec![[0.25, 0.25, 0.4, 0.4]],
            masks: vec![vec![0.0]],
            ..Default::default()
        };
        let boxes = |b: [f32; 4]| -> Result<Tensor> {
            let v: Vec<f32> = (0..4).flat_map(|_| b).collect();
            Ok(Tensor::from_vec(v, (1, 4, 4), &dev)?)
        };
        let out = |logits: [f32; 4], b: [f32; 4]| -> Result<ProposalOutput> {
            Ok(ProposalOutput {
                logits: Tensor::from_slice(&logits, (1, 4), &dev)?,
                boxes: boxes(b)?,
                centres: centres.clone(),
            })
        };
        let good = proposal_loss_default(
            &out([6.0, -6.0, -6.0, -6.0], [0.25, 0.25, 0.4, 0.4])?,
            std::slice::from_ref(&target),
        )?;
        let bad = proposal_loss_default(
            &out([-6.0, 6.0, 6.0, 6.0], [0.6, 0.6, 0.2, 0.2])?,
            std::slice::from_ref(&target),
        )?;
        let v = |t: &Tensor| -> Result<f32> { Ok(t.to_scalar::<f32>()?) };
        assert!(v(&good.class)? < 1e-3 && v(&good.bbox_l1)? < 1e-6 && v(&good.giou)? < 1e-5);
        assert!(v(&bad.class)? > 1.0 && v(&bad.bbox_l1)? > 0.3 && v(&bad.giou)? > 0.5);
        // A crowd region over the confidently-positive background tokens removes their class loss.
        let crowd = Target {
            ignore: vec![[0.75, 0.5, 0.5, 1.0]],
            ..target.clone()
        };
        let ignored = proposal_loss_default(
            &out([6.0, 6.0, -6.0, 6.0], [0.25, 0.25, 0.4, 0.4])?,
            &[crowd],
        )?;
        assert!(v(&ignored.class)? < 1e-3, "{}", v(&ignored.class)?);
        // The criterion adds it, weighted, to the decoder loss.
        let logits = Tensor::from_slice(&[0.0f32], (1, 1), &dev)?;
        let dboxes = Tensor::from_slice(&[0.25f32, 0.25, 0.4, 0.4], (1, 1, 4), &dev)?;
        let masks = Tensor::from_slice(&[0.0f32], (1, 1, 1), &dev)?;
        let layer = LayerPreds {
            logits: &logits,
            boxes: &dboxes,
            masks: &masks,
        };
        let p = out([-6.0, 6.0, 6.0, 6.0], [0.6, 0.6, 0.2, 0.2])?;
        let cfg = LossConfig::default();
        let without = criterion(&[layer], None, std::slice::from_ref(&target), &cfg, None)?;
        let with = criterion(&[layer], Some(&p), &[target], &cfg, None)?;
        let want = 2.0 * v(&bad.class)? + 5.0 * v(&bad.bbox_l1)? + 2.0 * v(&bad.giou)?;
        assert!(
            (with.proposal - want).abs() < 1e-4,
            "{} vs {want}",
            with.proposal
        );
        let diff = with.total.to_scalar::<f32>()? - without.total.to_scalar::<f32>()?;
        assert!((diff - want).abs() < 1e-3);
        Ok(())
    }
}
