//! Two-stage query selection (Deformable-DETR's two-stage variant, DINO's mixed query selection) on
//! the calibrated encoder output.
//!
//! After the patch-image correlation encoder every image token already "knows" whether it looks like
//! the target SKU. A light head scores each token and regresses a box from a token-anchored prior;
//! the top-K tokens become the decoder's initial reference boxes (detached), their features seed the
//! object tokens' content and a sine embedding of the box their position. The dense per-token loss
//! on these proposals (`train::loss::proposal_loss`) is what makes training converge in CPU budgets:
//! learned, image-independent initial queries (plain DETR) barely localise after thousands of steps.

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::model::attention::{linear, linear_const, Norm};
use crate::model::encoder::ImageLevel;
use crate::model::heads::{Mlp, CLASS_PRIOR_BIAS};
use crate::model::linear::Linear;
use crate::model::sampling::inverse_sigmoid;

/// Side of the finest level's anchor box, relative to the canvas; it doubles per coarser level.
/// 0.1 of a 384 canvas at stride 16 is 38 px, in the range of a tote's items.
pub const ANCHOR_SIZE: f32 = 0.1;

/// Dense outputs of the proposal head over all tokens of all levels (finest first, row-major).
#[derive(Clone, Debug)]
pub struct ProposalOutput {
    /// `[B, T]` logits: token lies on an instance of the target SKU.
    pub logits: Tensor,
    /// `[B, T, 4]` boxes `(cx, cy, w, h)` in [0, 1] of the canvas.
    pub boxes: Tensor,
    /// `T` token centres `(x, y)` in [0, 1] of the canvas, the loss assigns targets by them.
    pub centres: Vec<[f32; 2]>,
}

impl ProposalOutput {
    /// Item-wise concatenation of parts computed on consecutive items of one canvas.
    pub fn cat(parts: &[&ProposalOutput]) -> Result<ProposalOutput> {
        let cat = |f: fn(&ProposalOutput) -> &Tensor| -> Result<Tensor> {
            Tensor::cat(&parts.iter().map(|p| f(p)).collect::<Vec<_>>(), 0)
        };
        Ok(ProposalOutput {
            logits: cat(|p| &p.logits)?,
            boxes: cat(|p| &p.boxes)?,
            // Token centres depend on the canvas only: the same for every part.
            centres: parts.first().map(|p| p.centres.clone()).unwrap_or_default(),
        })
    }

    /// The items at `index` (`[n]` u32), in that order.
    pub fn gather(&self, index: &Tensor) -> Result<ProposalOutput> {
        Ok(ProposalOutput {
            logits: self.logits.index_select(index, 0)?,
            boxes: self.boxes.index_select(index, 0)?,
            centres: self.centres.clone(),
        })
    }
}

/// What the decoder starts from: `K` selected proposals per item.
#[derive(Clone, Debug)]
pub struct Selection {
    /// `[B, K, 4]` reference boxes (detached).
    pub reference: Tensor,
    /// `[B, K, d]` content added to the encoder's object tokens.
    pub content: Tensor,
    /// `[B, K, d]` position embedding of the reference boxes.
    pub query_pos: Tensor,
    /// `[B, K]` proposal logits of the selected tokens (detached).
    pub logits: Tensor,
}

#[derive(Clone, Debug)]
pub struct ProposalHead {
    proj: Linear,
    norm: Norm,
    class: Linear,
    boxes: Mlp,
    content: Linear,
    content_norm: Norm,
    pos: Mlp,
    dim: usize,
}

impl ProposalHead {
    pub fn new(vb: VarBuilder, dim: usize) -> Result<Self> {
        if !dim.is_multiple_of(8) {
            candle_core::bail!("proposal head needs d % 8 == 0, got {dim}");
        }
        Ok(Self {
            proj: linear(vb.pp("proj"), dim, dim)?,
            norm: Norm::new(vb.pp("norm"), dim)?,
            class: linear_const(vb.pp("class"), dim, 1, 0.0, CLASS_PRIOR_BIAS)?,
            // Zero last layer: the first proposals are the anchors.
            boxes: Mlp::new(vb.pp("box"), dim, 4, 3, Some((0.0, 0.0)))?,
            content: linear(vb.pp("content"), dim, dim)?,
            content_norm: Norm::new(vb.pp("content_norm"), dim)?,
            pos: Mlp::new(vb.pp("pos"), dim, dim, 2, None)?,
            dim,
        })
    }

    /// Scores and boxes for every token of `image` (the encoder's calibrated pyramid); also returns the
    /// projected token features `[B, T, d]` the selection gathers from.
    pub fn forward(&self, image: &[ImageLevel]) -> Result<(ProposalOutput, Tensor)> {
        let tokens: Vec<&Tensor> = image.iter().map(|l| &l.tokens).collect();
        let memory = Tensor::cat(&tokens, 1)?;
        let (b, t, _) = memory.dims3()?;
        let memory = self.norm.forward(&self.proj.forward(&memory)?)?;
        let logits = self.class.forward(&memory)?.squeeze(2)?;
        let (centres, anchors) = anchors(image);
        let anchors = Tensor::from_vec(anchors, (1, t, 4), memory.device())?;
        let delta = self.boxes.forward(&memory)?;
        let boxes = candle_nn::ops::sigmoid(&inverse_sigmoid(&anchors)?.broadcast_add(&delta)?)?;
        debug_assert_eq!(boxes.dims3()?, (b, t, 4));
        Ok((
            ProposalOutput {
                logits,
                boxes,
                centres,
            },
            memory,
        ))
    }

    /// The `k` highest-scoring tokens per item (fewer when the pyramid has fewer tokens). With
    /// `nms_iou` below 1, a token whose proposal box overlaps an already chosen one by more than that
    /// IoU is passed over while others remain (they fill the last places when too few do): the tokens
    /// on one item all score high, and K copies of it leave the one-to-one matched decoder to learn
    /// that all but one are negatives.
    pub fn select(
        &self,
        out: &ProposalOutput,
        memory: &Tensor,
        k: usize,
        nms_iou: f32,
    ) -> Result<Selection> {
        let (b, t) = out.logits.dims2()?;
        let k = k.min(t);
        let scores: Vec<Vec<f32>> = out.logits.detach().to_dtype(DType::F32)?.to_vec2()?;
        let boxes: Option<Vec<Vec<Vec<f32>>>> = if nms_iou < 1.0 {
            Some(out.boxes.detach().to_dtype(DType::F32)?.to_vec3()?)
        } else {
            None
        };
        let mut idx = Vec::with_capacity(b * k);
        for (i, row) in scores.iter().enumerate() {
            let mut order: Vec<usize> = (0..t).collect();
            // NaN-safe descending order; ties keep the token order (deterministic).
            order.sort_by(|&x, &y| row[y].total_cmp(&row[x]));
            let chosen = match &boxes {
                Some(bx) => greedy_distinct(&order, &bx[i], k, nms_iou),
                None => order[..k].to_vec(),
            };
            idx.extend(chosen.iter().map(|&j| (i * t + j) as u32));
        }
        let idx = Tensor::from_vec(idx, b * k, memory.device())?;
        let d = self.dim;
        let reference = out
            .boxes
            .reshape((b * t, 4))?
            .index_select(&idx, 0)?
            .reshape((b, k, 4))?
            .detach();
        let gathered = memory
            .reshape((b * t, d))?
            .index_select(&idx, 0)?
            .reshape((b, k, d))?;
        let content = self
            .content_norm
            .forward(&self.content.forward(&gathered)?)?;
        let query_pos = self.pos.forward(&box_sine_embedding(&reference, d)?)?;
        let logits = out
            .logits
            .detach()
            .reshape(b * t)?
            .index_select(&idx, 0)?
            .reshape((b, k))?;
        Ok(Selection {
            reference,
            content,
            query_pos,
            logits,
        })
    }
}

/// The first `k` of `order` whose boxes overlap no earlier pick by more than `iou`, topped up with the
/// best of those passed over when fewer than `k` qualify. Keeps score order within each group.
fn greedy_distinct(order: &[usize], boxes: &[Vec<f32>], k: usize, iou: f32) -> Vec<usize> {
    let mut kept: Vec<usize> = Vec::with_capacity(k);
    let mut passed = Vec::new();
    for &j in order {
        if kept.len() == k {
            break;
        }
        if kept
            .iter()
            .all(|&q| cxcywh_iou(&boxes[q], &boxes[j]) <= iou)
        {
            kept.push(j);
        } else {
            passed.push(j);
        }
    }
    let missing = k - kept.len();
    kept.extend(passed.into_iter().take(missing));
    kept
}

/// IoU of two `(cx, cy, w, h)` boxes.
pub(crate) fn cxcywh_iou(a: &[f32], b: &[f32]) -> f32 {
    let (ax0, ax1, ay0, ay1) = (
        a[0] - a[2] / 2.0,
        a[0] + a[2] / 2.0,
        a[1] - a[3] / 2.0,
        a[1] + a[3] / 2.0,
    );
    let (bx0, bx1, by0, by1) = (
        b[0] - b[2] / 2.0,
        b[0] + b[2] / 2.0,
        b[1] - b[3] / 2.0,
        b[1] + b[3] / 2.0,
    );
    let iw = (ax1.min(bx1) - ax0.max(bx0)).max(0.0);
    let ih = (ay1.min(by1) - ay0.max(by0)).max(0.0);
    let inter = iw * ih;
    let union = a[2] * a[3] + b[2] * b[3] - inter;
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}

/// Token centres and anchor boxes `(cx, cy, w, h)` (flattened `[T * 4]`) of a pyramid, finest first.
fn anchors(image: &[ImageLevel]) -> (Vec<[f32; 2]>, Vec<f32>) {
    let mut centres = Vec::new();
    let mut boxes = Vec::new();
    for (l, lvl) in image.iter().enumerate() {
        let size = (ANCHOR_SIZE * (1u32 << l.min(8)) as f32).min(0.95);
        for y in 0..lvl.h {
            for x in 0..lvl.w {
                let c = [
                    (x as f32 + 0.5) / lvl.w as f32,
                    (y as f32 + 0.5) / lvl.h as f32,
                ];
                centres.push(c);
                boxes.extend_from_slice(&[c[0], c[1], size, size]);
            }
        }
    }
    (centres, boxes)
}

/// Sine embedding of boxes `[B, K, 4]` in [0, 1] -> `[B, K, dim]`: `dim / 4` features per coordinate,
/// alternating sin/cos of `2π c / 10000^(2i / (dim/4))` (DETR's encoding applied to box coordinates).
pub fn box_sine_embedding(boxes: &Tensor, dim: usize) -> Result<Tensor> {
    let (b, k, four) = boxes.dims3()?;
    if four != 4 || !dim.is_multiple_of(8) {
        candle_core::bail!("box embedding: boxes {:?}, dim {dim}", boxes.dims());
    }
    let per = dim / 4;
    let inv_freq: Vec<f32> = (0..per)
        .map(|i| (1.0 / 10000f64.powf((2 * (i / 2)) as f64 / per as f64)) as f32)
        .collect();
    let inv_freq = Tensor::from_vec(inv_freq, (1, 1, 1, per), boxes.device())?;
    let x = (boxes.unsqueeze(3)? * (2.0 * std::f64::consts::PI))?.broadcast_mul(&inv_freq)?;
    // Even features sine, odd cosine.
    let parity: Vec<f32> = (0..per).map(|i| (i % 2) as f32).collect();
    let parity = Tensor::from_vec(parity, (1, 1, 1, per), boxes.device())?;
    let sin = x.sin()?;
    let cos = x.cos()?;
    let mixed = (sin.broadcast_mul(&parity.affine(-1.0, 1.0)?)? + cos.broadcast_mul(&parity)?)?;
    mixed.reshape((b, k, dim))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::VarMap;

    fn level(b: usize, h: usize, w: usize, d: usize) -> ImageLevel {
        let dev = Device::Cpu;
        ImageLevel {
            tokens: Tensor::randn(0f32, 1.0, (b, h * w, d), &dev).unwrap(),
            h,
            w,
            pos: Tensor::zeros((h * w, d), DType::F32, &dev).unwrap(),
        }
    }

    #[test]
    fn anchors_cover_the_grid_and_start_as_proposals() -> Result<()> {
        let vm = VarMap::new();
        let head = ProposalHead::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu), 16)?;
        let image = [level(2, 4, 6, 16), level(2, 2, 3, 16)];
        let (out, memory) = head.forward(&image)?;
        assert_eq!(out.logits.dims2()?, (2, 30));
        assert_eq!(memory.dims3()?, (2, 30, 16));
        assert_eq!(out.centres.len(), 30);
        assert_eq!(out.centres[0], [1.0 / 12.0, 0.125]);
        // Second level, first token: centre of a 2x3 grid's top-left cell, anchor twice as large.
        assert_eq!(out.centres[24], [1.0 / 6.0, 0.25]);
        let boxes: Vec<Vec<Vec<f32>>> = out.boxes.to_vec3()?;
        let a = &boxes[1][24];
        assert!((a[0] - 1.0 / 6.0).abs() < 1e-5 && (a[2] - 2.0 * ANCHOR_SIZE).abs() < 1e-5);
        // Zero-initialised class weights: every logit is the prior.
        let l: Vec<Vec<f32>> = out.logits.to_vec2()?;
        assert!(l
            .iter()
            .flatten()
            .all(|&v| (v as f64 - CLASS_PRIOR_BIAS).abs() < 1e-5));
        Ok(())
    }

    #[test]
    fn selection_takes_the_top_scoring_tokens() -> Result<()> {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let head = ProposalHead::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), 16)?;
        let t = 6;
        let logits = Tensor::from_slice(
            &[
                0.0f32, 3.0, -1.0, 2.0, 1.0, -2.0, 5.0, 0.0, 0.0, 0.0, 0.0, 4.0,
            ],
            (2, t),
            &dev,
        )?;
        let boxes: Vec<f32> = (0..2 * t)
            .flat_map(|i| [i as f32 / 20.0, 0.5, 0.1, 0.1])
            .collect();
        let out = ProposalOutput {
            logits,
            boxes: Tensor::from_vec(boxes, (2, t, 4), &dev)?,
            centres: vec![[0.5, 0.5]; t],
        };
        let memory = Tensor::randn(0f32, 1.0, (2, t, 16), &dev)?;
        let sel = head.select(&out, &memory, 2, 1.0)?;
        let r: Vec<Vec<Vec<f32>>> = sel.reference.to_vec3()?;
        // Item 0: tokens 1 (3.0) then 3 (2.0); item 1: tokens 0 (5.0) then 5 (4.0).
        let cx: Vec<Vec<f32>> = r.iter().map(|q| q.iter().map(|b| b[0]).collect()).collect();
        assert_eq!(
            cx,
            vec![vec![1.0 / 20.0, 3.0 / 20.0], vec![6.0 / 20.0, 11.0 / 20.0]]
        );
        assert_eq!(sel.content.dims3()?, (2, 2, 16));
        assert_eq!(sel.query_pos.dims3()?, (2, 2, 16));
        // Asking for more than there are gives all tokens.
        assert_eq!(
            head.select(&out, &memory, 50, 1.0)?.reference.dims3()?,
            (2, t, 4)
        );
        Ok(())
    }

    #[test]
    fn distinct_selection_skips_overlapping_boxes_then_tops_up() {
        // Tokens 0-2 share one box, 3 is elsewhere, 4 overlaps 3 a little (IoU 1/3).
        let boxes: Vec<Vec<f32>> = vec![
            vec![0.2, 0.2, 0.1, 0.1],
            vec![0.2, 0.2, 0.1, 0.1],
            vec![0.21, 0.2, 0.1, 0.1],
            vec![0.7, 0.7, 0.2, 0.2],
            vec![0.8, 0.7, 0.2, 0.2],
        ];
        let order = [0, 1, 2, 3, 4];
        assert_eq!(greedy_distinct(&order, &boxes, 3, 0.5), vec![0, 3, 4]);
        // Too few distinct boxes: the best passed-over ones fill the rest, in score order.
        assert_eq!(greedy_distinct(&order, &boxes, 4, 0.5), vec![0, 3, 4, 1]);
        assert_eq!(greedy_distinct(&order, &boxes, 3, 0.2), vec![0, 3, 1]);
        assert!((cxcywh_iou(&boxes[3], &boxes[4]) - 1.0 / 3.0).abs() < 1e-6);
    }

    #[test]
    fn box_embedding_is_sin_cos_of_scaled_coordinates() -> Result<()> {
        let dev = Device::Cpu;
        let b = Tensor::from_slice(&[0.25f32, 0.5, 0.1, 0.2], (1, 1, 4), &dev)?;
        let e: Vec<f32> = box_sine_embedding(&b, 16)?.flatten_all()?.to_vec1()?;
        let two_pi = 2.0 * std::f32::consts::PI;
        // Coordinate 0 (0.25), features 0 and 1: sin and cos at frequency 1.
        assert!((e[0] - (0.25 * two_pi).sin()).abs() < 1e-6);
        assert!((e[1] - (0.25 * two_pi).cos()).abs() < 1e-6);
        // Coordinate 3 (0.2), feature 2: sin at 1 / 10000^(2/4).
        assert!((e[12 + 2] - (0.2 * two_pi / 100.0).sin()).abs() < 1e-6);
        Ok(())
    }
}
