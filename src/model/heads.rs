//! Task heads (paper III-D), 4-layer FFNs each: class (one logit, target SKU vs no object), box (delta on
//! the reference box in inverse-sigmoid space) and mask (UQR coefficient vector).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::model::attention::{linear, linear_const};
use crate::model::linear::Linear;
use crate::model::sampling::inverse_sigmoid;

/// Class logit bias: sigmoid(-4.6) ≈ 0.01, the focal-loss prior (few queries are objects at first).
pub const CLASS_PRIOR_BIAS: f64 = -4.6;

/// `layers` linear layers with ReLU between them.
#[derive(Clone, Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    /// Hidden layers are `dim` wide; the last layer's weights are `last_init` (weight, bias) when given.
    pub fn new(
        vb: VarBuilder,
        dim: usize,
        out: usize,
        layers: usize,
        last_init: Option<(f64, f64)>,
    ) -> Result<Self> {
        let mut v = Vec::with_capacity(layers);
        for i in 0..layers {
            let o = if i + 1 == layers { out } else { dim };
            let l = match (i + 1 == layers, last_init) {
                (true, Some((w, b))) => linear_const(vb.pp(i), dim, o, w, b)?,
                _ => linear(vb.pp(i), dim, o)?,
            };
            v.push(l);
        }
        Ok(Self { layers: v })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut x = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            x = l.forward(&x)?;
            if i + 1 < self.layers.len() {
                x = x.relu()?;
            }
        }
        Ok(x)
    }
}

/// What the heads say after one decoder layer.
#[derive(Clone, Debug)]
pub struct LayerOutput {
    /// `[B, K]` class logits (sigmoid = probability of the target SKU).
    pub logits: Tensor,
    /// `[B, K, 4]` boxes `(cx, cy, w, h)` in [0, 1] of the canvas.
    pub boxes: Tensor,
    /// `[B, K, M]` mask coefficient vectors.
    pub masks: Tensor,
}

impl LayerOutput {
    /// Item-wise concatenation of parts computed on consecutive items.
    pub fn cat(parts: &[&LayerOutput]) -> Result<LayerOutput> {
        let cat = |f: fn(&LayerOutput) -> &Tensor| -> Result<Tensor> {
            Tensor::cat(&parts.iter().map(|p| f(p)).collect::<Vec<_>>(), 0)
        };
        Ok(LayerOutput {
            logits: cat(|p| &p.logits)?,
            boxes: cat(|p| &p.boxes)?,
            masks: cat(|p| &p.masks)?,
        })
    }

    /// The items at `index` (`[n]` u32), in that order.
    pub fn gather(&self, index: &Tensor) -> Result<LayerOutput> {
        Ok(LayerOutput {
            logits: self.logits.index_select(index, 0)?,
            boxes: self.boxes.index_select(index, 0)?,
            masks: self.masks.index_select(index, 0)?,
        })
    }
}

#[derive(Clone, Debug)]
pub struct Heads {
    class: Mlp,
    boxes: Mlp,
    mask: Mlp,
    /// `[M]` per-coefficient output scale, see [`mask_coefficient_scale`].
    mask_scale: Tensor,
}

/// Orthonormal DCT coefficients of a box-relative R x R mask span two orders of magnitude: the DC term
/// is about R x the fill ratio (up to 64 at R = 64), high frequencies are below 1. An MLP with small
/// initial weights cannot reach the large ones at Adam's step sizes (the mask loss plateaued), so the
/// head predicts `coefficient / scale_k` with `scale_k = R / (1 + u + v)` for zig-zag entry `k = (u, v)`,
/// roughly the magnitude of that frequency's coefficient for a filled shape.
pub fn mask_coefficient_scale(resolution: usize, coefficients: usize) -> Vec<f32> {
    crate::model::dct::zigzag_order(resolution, coefficients)
        .into_iter()
        .map(|(u, v)| resolution as f32 / (1 + u + v) as f32)
        .collect()
}

impl Heads {
    pub fn new(
        vb: VarBuilder,
        dim: usize,
        mask_len: usize,
        mask_resolution: usize,
    ) -> Result<Self> {
        let scale = mask_coefficient_scale(mask_resolution, mask_len);
        if scale.len() != mask_len {
            candle_core::bail!(
                "mask length {mask_len} exceeds {mask_resolution}x{mask_resolution} coefficients"
            );
        }
        let mask_scale = Tensor::from_vec(scale, mask_len, vb.device())?;
        Ok(Self {
            mask_scale,
            class: Mlp::new(vb.pp("class"), dim, 1, 4, Some((0.0, CLASS_PRIOR_BIAS)))?,
            // Zero-initialised so the first predictions are the reference boxes.
            boxes: Mlp::new(vb.pp("box"), dim, 4, 4, Some((0.0, 0.0)))?,
            mask: Mlp::new(vb.pp("mask"), dim, mask_len, 4, None)?,
        })
    }

    /// `objects` `[B, K, d]`, `reference` `[B, K, 4]` boxes the box head refines.
    pub fn forward(&self, objects: &Tensor, reference: &Tensor) -> Result<LayerOutput> {
        let boxes = self.boxes(objects, reference)?;
        let (logits, masks) = self.class_and_mask(objects)?;
        Ok(LayerOutput {
            logits,
            boxes,
            masks,
        })
    }

    /// The box head alone: `[B, K, 4]`, the only output the next decoder layer reads.
    pub fn boxes(&self, objects: &Tensor, reference: &Tensor) -> Result<Tensor> {
        let delta = self.boxes.forward(objects)?;
        candle_nn::ops::sigmoid(&(inverse_sigmoid(reference)? + delta)?)
    }

    /// Class logits `[B, K]` and mask vectors `[B, K, M]`.
    pub fn class_and_mask(&self, objects: &Tensor) -> Result<(Tensor, Tensor)> {
        let logits = self.class.forward(objects)?.squeeze(2)?;
        let masks = self
            .mask
            .forward(objects)?
            .broadcast_mul(&self.mask_scale)?;
        Ok((logits, masks))
    }
}
