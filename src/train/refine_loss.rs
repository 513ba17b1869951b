//! Loss of the mask refinement head (`model::mask_refine`). Each refined query whose box overlaps a
//! ground-truth box at IoU >= `min_iou` (`LossConfig::refine_min_iou`, 0.5 by default) learns that instance's mask resampled onto its own grid
//! region, by binary cross-entropy and Dice; the others carry no mask loss (Mask R-CNN's rule for
//! proposals). Training on the top-scored queries, not the Hungarian matches, trains the head on
//! exactly the boxes it refines at inference, near-duplicates included.

use candle_core::{Result, Tensor};

use crate::model::mask_refine::RefinedMasks;
use crate::train::boxes::{cxcywh_to_xyxy, iou_xyxy};
use crate::train::loss::{dice_loss, Target};

pub struct RefineLoss {
    /// `bce + dice`, a scalar tensor (zero with no query over an instance).
    pub total: Tensor,
    pub bce: f32,
    pub dice: f32,
    /// Refined queries that had a target.
    pub matched: usize,
}

/// A ground-truth grid (`r x r` over `gt` box, xyxy) resampled at the `g x g` cell centres of `region`
/// (xyxy): bilinear inside the box, zero outside it.
pub fn regrid(shape: &[f32], gt: [f64; 4], region: [f64; 4], g: usize) -> Vec<f32> {
    let r = (shape.len() as f64).sqrt() as usize;
    let mut out = vec![0f32; g * g];
    if r == 0 || r * r != shape.len() || gt[2] <= gt[0] || gt[3] <= gt[1] {
        return out;
    }
    // Grid coordinate of a point along one axis, None outside the box.
    let axis = |p: f64, lo: f64, hi: f64| -> Option<(usize, usize, f32)> {
        if p < lo || p >= hi {
            return None;
        }
        let u = ((p - lo) / (hi - lo) * r as f64 - 0.5).clamp(0.0, (r - 1) as f64);
        let i0 = u.floor() as usize;
        Some((i0, (i0 + 1).min(r - 1), (u - i0 as f64) as f32))
    };
    let cells = |lo: f64, hi: f64| -> Vec<f64> {
        (0..g)
            .map(|i| lo + (i as f64 + 0.5) / g as f64 * (hi - lo))
            .collect()
    };
    let xs: Vec<_> = cells(region[0], region[2])
        .into_iter()
        .map(|x| axis(x, gt[0], gt[2]))
        .collect();
    let ys: Vec<_> = cells(region[1], region[3])
        .into_iter()
        .map(|y| axis(y, gt[1], gt[3]))
        .collect();
    for (i, y) in ys.iter().enumerate() {
        let Some((y0, y1, fy)) = *y else { continue };
        for (j, x) in xs.iter().enumerate() {
            let Some((x0, x1, fx)) = *x else { continue };
            let at = |yy: usize, xx: usize| shape[yy * r + xx];
            let top = at(y0, x0) + (at(y0, x1) - at(y0, x0)) * fx;
            let bottom = at(y1, x0) + (at(y1, x1) - at(y1, x0)) * fx;
            out[i * g + j] = top + (bottom - top) * fy;
        }
    }
    out
}

/// Mean of `max(x, 0) - x t + log(1 + exp(-|x|))`, the stable form of BCE on logits.
pub fn bce_with_logits(logits: &Tensor, target: &Tensor) -> Result<Tensor> {
    let softplus = logits.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?;
    ((logits.relu()? - (logits * target)?)? + softplus)?.mean_all()
}

pub fn refine_loss(
    r: &RefinedMasks,
    targets: &[Target],
    min_iou: f64,
) -> anyhow::Result<RefineLoss> {
    let (b, t, g, _) = r.logits.dims4()?;
    let dev = r.logits.device();
    if targets.len() != b {
        anyhow::bail!("refine loss: {} targets for {b} items", targets.len());
    }
    let boxes = r.boxes.to_vec3::<f32>()?;
    let regions = r.regions.to_vec3::<f32>()?;
    let f64s = |v: &[f32]| [v[0] as f64, v[1] as f64, v[2] as f64, v[3] as f64];
    let mut rows = Vec::new();
    let mut tgt = Vec::new();
    for (bi, target) in targets.iter().enumerate() {
        let gts: Vec<[f64; 4]> = target
            .boxes
            .iter()
            .map(|b| cxcywh_to_xyxy(f64s(b)))
            .collect();
        for ti in 0..t {
            let pred = cxcywh_to_xyxy(f64s(&boxes[bi][ti]));
            let best = gts
                .iter()
                .enumerate()
                .map(|(gi, gt)| (gi, iou_xyxy(pred, *gt)))
                .filter(|&(gi, iou)| iou >= min_iou && target.shapes.get(gi).is_some())
                .max_by(|a, b| a.1.total_cmp(&b.1));
            let Some((gi, _)) = best else { continue };
            let region = cxcywh_to_xyxy(f64s(&regions[bi][ti]));
            tgt.extend(regrid(&target.shapes[gi], gts[gi], region, g));
            rows.push((bi * t + ti) as u32);
        }
    }
    let n = rows.len();
    if n == 0 {
        let zero = Tensor::zeros((), candle_core::DType::F32, dev)?;
        return Ok(RefineLoss {
            total: zero,
            bce: 0.0,
            dice: 0.0,
            matched: 0,
        });
    }
    let idx = Tensor::from_vec(rows, n, dev)?;
    let logits = r.logits.reshape((b * t, g * g))?.index_select(&idx, 0)?;
    let target = Tensor::from_vec(tgt, (n, g * g), dev)?;
    let bce = bce_with_logits(&logits, &target)?;
    let dice = (dice_loss(&candle_nn::ops::sigmoid(&logits)?, &target)? / n as f64)?;
    Ok(RefineLoss {
        bce: bce.to_scalar()?,
        dice: dice.to_scalar()?,
        total: (bce + dice)?,
        matched: n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::loss::REFINE_MIN_IOU as MIN_IOU;

    #[test]
    fn regrid_of_the_same_box_is_the_grid_and_outside_is_empty() {
        let shape: Vec<f32> = (0..16).map(|i| (i % 2) as f32).collect(); // 4x4 stripes
        let gt = [0.2, 0.2, 0.6, 0.6];
        assert_eq!(regrid(&shape, gt, gt, 4), shape);
        // A region twice the box: the box fills the middle half, the rim is zero.
        let full = vec![1.0f32; 16];
        let out = regrid(&full, gt, [0.0, 0.0, 0.8, 0.8], 8);
        let inside: f32 = out.iter().sum();
        assert_eq!(inside, 16.0, "{out:?}");
        assert_eq!(out[0], 0.0);
        assert_eq!(out[2 * 8 + 2], 1.0);
        // Degenerate inputs give an empty target rather than a panic.
        assert!(regrid(&shape[..15], gt, gt, 4).iter().all(|&v| v == 0.0));
        assert!(regrid(&shape, [0.5, 0.5, 0.5, 0.9], gt, 4)
            .iter()
            .all(|&v| v == 0.0));
    }

    #[test]
    fn only_queries_over_an_instance_learn_its_mask() -> anyhow::Result<()> {
        let dev = candle_core::Device::Cpu;
        let gt = [0.5f32, 0.5, 0.4, 0.4];
        // Left half of the instance is object.
        let shape: Vec<f32> = (0..64).map(|i| f32::from(i % 8 < 4)).collect();
        let target = Target {
            boxes: vec![gt],
            shapes: vec![shape],
            ..Default::default()
        };
        // Query 0 sits on the instance, query 1 elsewhere; regions are the boxes.
        let boxes = Tensor::from_slice(
            &[0.5f32, 0.5, 0.4, 0.4, 0.1, 0.1, 0.1, 0.1],
            (1, 2, 4),
            &dev,
        )?;
        let agree: Vec<f32> = (0..2 * 16)
            .map(|i| if i % 4 < 2 { 20.0 } else { -20.0 })
            .collect();
        let refined = |logits: Vec<f32>| -> candle_core::Result<RefinedMasks> {
            Ok(RefinedMasks {
                query: Tensor::from_slice(&[0u32, 1], (1, 2), &dev)?,
                boxes: boxes.clone(),
                regions: boxes.clone(),
                logits: Tensor::from_vec(logits, (1, 2, 4, 4), &dev)?,
                colours: None,
            })
        };
        let good = refine_loss(
            &refined(agree.clone())?,
            std::slice::from_ref(&target),
            MIN_IOU,
        )?;
        assert_eq!(good.matched, 1);
        assert!(
            good.bce < 1e-3 && good.dice < 1e-3,
            "{} {}",
            good.bce,
            good.dice
        );
        // Query 1's logits do not matter; query 0's flipped do.
        let mut other = agree.clone();
        other[16..].iter_mut().for_each(|v| *v = -*v);
        let same = refine_loss(&refined(other)?, std::slice::from_ref(&target), MIN_IOU)?;
        assert_eq!(same.bce, good.bce);
        let flipped: Vec<f32> = agree.iter().map(|v| -v).collect();
        let bad = refine_loss(&refined(flipped)?, std::slice::from_ref(&target), MIN_IOU)?;
        assert!(bad.bce > 10.0 && bad.dice > 0.9, "{} {}", bad.bce, bad.dice);
        // No instance: no target, zero loss.
        let none = refine_loss(&refined(agree)?, &[Target::default()], MIN_IOU)?;
        assert_eq!((none.matched, none.bce), (0, 0.0));
        Ok(())
    }

    #[test]
    fn bce_with_logits_matches_hand_values_and_stays_finite() -> Result<()> {
        let dev = candle_core::Device::Cpu;
        let x = Tensor::from_slice(&[0.0f32, 2.0, -100.0], 3, &dev)?;
        let t = Tensor::from_slice(&[1.0f32, 0.0, 0.0], 3, &dev)?;
        let v: f32 = bce_with_logits(&x, &t)?.to_scalar()?;
        let want = (2f32.ln() + (1.0 + 2f32.exp()).ln() + 0.0) / 3.0;
        assert!((v - want).abs() < 1e-5, "{v} vs {want}");
        Ok(())
    }
}
