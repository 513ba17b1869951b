//! Mask quality, our addition (after Mask Scoring R-CNN): from the refinement head's last features,
//! predict the IoU of a refined query's mask with the instance it lies on, and let the score carry it.
//!
//! Why: at stage 12 (colour re-scoring on), 10 % of hard-bin detections at the operating threshold
//! were loose masks (IoU < 0.5, mostly spilling onto a neighbour of the same SKU) scored like hits.
//! Ranking each detection by its true mask IoU as well would lift hard mask mAP50 0.770 -> 0.836 on
//! `data/heldout` (an oracle; 0.825 with noise of 0.2 on the IoU), so even a rough predictor pays.
//!
//! Inputs are detached: training it leaves the masks as they are.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::{Linear, VarBuilder};

use crate::model::attention::{linear, linear_const};

/// Scalar inputs besides the pooled features: mean mask probability (size on the grid) and mean
/// `4 p (1 - p)` (how unsure the mask is).
const SCALARS: usize = 2;

const HIDDEN: usize = 32;

#[derive(Clone, Debug)]
pub struct MaskQuality {
    hidden: Linear,
    /// Zero at first: every query predicts IoU 0.5 until trained.
    out: Linear,
}

impl MaskQuality {
    pub fn new(vb: VarBuilder, channels: usize) -> Result<Self> {
        Ok(Self {
            hidden: linear(vb.pp("hidden"), 2 * channels + SCALARS, HIDDEN)?,
            out: linear_const(vb.pp("out"), HIDDEN, 1, 0.0, 0.0)?,
        })
    }

    /// `features` `[n, cells, c]` (the conv stack's output), `logits` `[n, cells]` (the refined
    /// mask) -> `[n]` logits of the predicted mask IoU.
    pub fn forward(&self, features: &Tensor, logits: &Tensor) -> Result<Tensor> {
        let h = features.detach();
        let p = candle_nn::ops::sigmoid(&logits.detach())?.unsqueeze(2)?; // [n, cells, 1]
        let q = p.affine(-1.0, 1.0)?;
        let eps = 1e-3;
        let pooled = |w: &Tensor| -> Result<Tensor> {
            let num = h.broadcast_mul(w)?.sum(1)?; // [n, c]
            num.broadcast_div(&(w.sum(1)? + eps)?)
        };
        let inside = pooled(&p)?;
        let outside = pooled(&q)?;
        let size = p.mean(1)?; // [n, 1]
        let unsure = (p.mul(&q)? * 4.0)?.mean(1)?;
        let x = Tensor::cat(&[&inside, &outside, &size, &unsure], D::Minus1)?;
        let y = self.hidden.forward(&x)?.relu()?;
        self.out.forward(&y)?.squeeze(1)
    }
}

/// IoU of two masks on one grid, each cell in when >= 0.5 (0 when both are empty).
pub fn grid_iou(a: &[f32], b: &[f32]) -> f32 {
    let (mut inter, mut union) = (0usize, 0usize);
    for (&x, &y) in a.iter().zip(b) {
        let (x, y) = (x >= 0.5, y >= 0.5);
        inter += usize::from(x && y);
        union += usize::from(x || y);
    }
    if union == 0 {
        0.0
    } else {
        inter as f32 / union as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn untrained_quality_is_one_half_and_shapes_fit() -> Result<()> {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let m = MaskQuality::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), 4)?;
        let f = Tensor::randn(0f32, 1.0, (3, 16, 4), &dev)?;
        let l = Tensor::randn(0f32, 3.0, (3, 16), &dev)?;
        let q = m.forward(&f, &l)?;
        assert_eq!(q.dims(), &[3]);
        assert!(q.to_vec1::<f32>()?.iter().all(|&v| v == 0.0));
        Ok(())
    }

    #[test]
    fn grid_iou_thresholds_both_masks() {
        assert_eq!(
            grid_iou(&[0.9, 0.6, 0.1, 0.0], &[0.7, 0.2, 0.8, 0.0]),
            1.0 / 3.0
        );
        assert_eq!(grid_iou(&[0.1; 4], &[0.2; 4]), 0.0);
        assert_eq!(grid_iou(&[1.0; 4], &[0.5; 4]), 1.0);
    }
}
