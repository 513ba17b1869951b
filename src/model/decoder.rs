//! Patch-aware transformer decoder (paper III-C).
//!
//! 1. Top-down pyramid fusion: `F_L = z_I^L`; `F_i = B2(B1(z_I^i) + up(F_{i+1}))` with bilinear x2
//!    upsampling and ResNet bottlenecks B1, B2.
//! 2. Decoder layers, coarse -> fine (`decoder_layers / L` consecutive layers per level), each:
//!    eq. 4 `F_i = LN(F_i + CA(F_i, z_P^i))`, deformable attention (eq. 5) refining `z_O` from D tokens
//!    sampled around its reference box, object self-attention, FFN; then the heads, whose box becomes
//!    the next layer's (detached) reference (Deformable-DETR iterative refinement).

use candle_core::{Module, Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, VarBuilder};

use crate::model::attention::{linear, AttentionBlock, FeedForward};
use crate::model::conv3x3::conv3x3_with_kernel;
use crate::model::deformable::{DeformableAttention, DeformableInput};
use crate::model::encoder::ImageLevel;
use crate::model::heads::{Heads, LayerOutput};
use crate::model::linear::Linear;
use crate::model::sampling::resize_bilinear;

/// ResNet bottleneck on tokens: `relu(x + 1x1(relu(3x3(relu(1x1(x))))))`, width d/4 inside.
#[derive(Clone, Debug)]
pub struct Bottleneck {
    reduce: Linear,
    conv: Conv2d,
    expand: Linear,
}

impl Bottleneck {
    pub fn new(vb: VarBuilder, dim: usize) -> Result<Self> {
        let inner = (dim / 4).max(1);
        let cfg = Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        Ok(Self {
            reduce: linear(vb.pp("reduce"), dim, inner)?,
            conv: candle_nn::conv2d(inner, inner, 3, cfg, vb.pp("conv"))?,
            expand: linear(vb.pp("expand"), inner, dim)?,
        })
    }

    /// `x`: `[B, h*w, d]` -> same.
    pub fn forward(&self, x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
        let (b, n, _) = x.dims3()?;
        let y = self.reduce.forward(x)?.relu()?;
        let c = y.dim(2)?;
        if y.track_op() || self.conv.weight().track_op() {
            // Training: the tokens are a channels-last map already, and our 3x3 convolution has a
            // cheaper backward than candle's conv2d (a transposed convolution).
            let y = y.reshape((b, h, w, c))?;
            let y = conv3x3_with_kernel(&y, self.conv.weight(), self.conv.bias())?.relu()?;
            let y = self.expand.forward(&y.reshape((b, n, c))?)?;
            return (x + y)?.relu();
        }
        let y = y.transpose(1, 2)?.reshape((b, c, h, w))?;
        let y = self.conv.forward(&y)?.relu()?;
        // contiguous: candle's batched matmul mis-reads a transposed lhs.
        let y = y.reshape((b, c, n))?.transpose(1, 2)?.contiguous()?;
        let y = self.expand.forward(&y)?;
        (x + y)?.relu()
    }
}

/// Top-down fusion of the pyramid (finest first in and out).
#[derive(Clone, Debug)]
pub struct PyramidFusion {
    /// Per level except the coarsest: (lateral B1, output B2).
    blocks: Vec<(Bottleneck, Bottleneck)>,
}

impl PyramidFusion {
    pub fn new(vb: VarBuilder, dim: usize, levels: usize) -> Result<Self> {
        let blocks = (0..levels.saturating_sub(1))
            .map(|l| {
                Ok((
                    Bottleneck::new(vb.pp(format!("{l}.lateral")), dim)?,
                    Bottleneck::new(vb.pp(format!("{l}.out")), dim)?,
                ))
            })
            .collect::<Result<_>>()?;
        Ok(Self { blocks })
    }

    pub fn forward(&self, image: &[ImageLevel]) -> Result<Vec<Tensor>> {
        let l = image.len();
        if l != self.blocks.len() + 1 {
            candle_core::bail!(
                "pyramid fusion: {l} levels, built for {}",
                self.blocks.len() + 1
            );
        }
        let mut fused = vec![image[l - 1].tokens.clone()];
        for i in (0..l - 1).rev() {
            let (lateral, out) = &self.blocks[i];
            let lvl = &image[i];
            let coarse = &image[i + 1];
            let prev = fused.last().expect("pyramid has a coarsest level");
            let (b, _, d) = prev.dims3()?;
            let up = resize_bilinear(
                &prev.transpose(1, 2)?.reshape((b, d, coarse.h, coarse.w))?,
                lvl.h,
                lvl.w,
            )?;
            let up = up.reshape((b, d, lvl.h * lvl.w))?.transpose(1, 2)?;
            let f = (lateral.forward(&lvl.tokens, lvl.h, lvl.w)? + up)?;
            fused.push(out.forward(&f, lvl.h, lvl.w)?);
        }
        fused.reverse();
        Ok(fused)
    }
}

#[derive(Clone, Debug)]
pub struct DecoderLayer {
    image_from_patch: AttentionBlock,
    deformable: DeformableAttention,
    objects_self: AttentionBlock,
    ffn: FeedForward,
    heads: Heads,
}

/// Sizes of the decoder.
#[derive(Clone, Copy, Debug)]
pub struct DecoderConfig {
    pub dim: usize,
    pub heads: usize,
    pub ffn_dim: usize,
    pub points: usize,
    pub levels: usize,
    pub layers: usize,
    pub mask_len: usize,
    /// Side of the box-relative mask grid the coefficients describe (scales the mask head).
    pub mask_resolution: usize,
}

/// Inputs: the encoder's calibrated pyramid and patch tokens, object tokens and initial references.
pub struct DecoderInput<'a> {
    pub image: &'a [ImageLevel],
    pub patch: &'a [Tensor],
    pub objects: &'a Tensor,
    pub query_pos: &'a Tensor,
    /// `[B, K, 4]` initial reference boxes.
    pub reference: &'a Tensor,
}

/// Everything the decoder leaves: head outputs per layer (the last is the prediction), the pyramid
/// after the layers' eq. 4 updates (finest first) and the last layer's object tokens.
pub struct DecoderOutput {
    pub layers: Vec<LayerOutput>,
    pub fused: Vec<Tensor>,
    pub objects: Tensor,
}

#[derive(Clone, Debug)]
pub struct Decoder {
    fusion: PyramidFusion,
    layers: Vec<DecoderLayer>,
    levels: usize,
}

impl Decoder {
    pub fn new(vb: VarBuilder, cfg: DecoderConfig) -> Result<Self> {
        if cfg.levels == 0 || !cfg.layers.is_multiple_of(cfg.levels) {
            candle_core::bail!(
                "decoder: {} layers is not a multiple of {} levels",
                cfg.layers,
                cfg.levels
            );
        }
        let layers = (0..cfg.layers)
            .map(|i| {
                let vb = vb.pp(format!("layers.{i}"));
                Ok(DecoderLayer {
                    image_from_patch: AttentionBlock::new(
                        vb.pp("image_from_patch"),
                        cfg.dim,
                        cfg.heads,
                    )?,
                    deformable: DeformableAttention::new(
                        vb.pp("deformable"),
                        cfg.dim,
                        cfg.heads,
                        cfg.points,
                    )?,
                    objects_self: AttentionBlock::new(vb.pp("objects_self"), cfg.dim, cfg.heads)?,
                    ffn: FeedForward::new(vb.pp("ffn"), cfg.dim, cfg.ffn_dim)?,
                    heads: Heads::new(vb.pp("heads"), cfg.dim, cfg.mask_len, cfg.mask_resolution)?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            fusion: PyramidFusion::new(vb.pp("fusion"), cfg.dim, cfg.levels)?,
            layers,
            levels: cfg.levels,
        })
    }

    /// Level visited by decoder layer `i`: coarse first.
    pub fn level_of(&self, i: usize) -> usize {
        let per = self.layers.len() / self.levels;
        self.levels - 1 - i / per
    }

    /// Step 1 alone: the top-down fused pyramid.
    pub fn fuse(&self, image: &[ImageLevel]) -> Result<Vec<Tensor>> {
        self.fusion.forward(image)
    }

    /// Step 2 on an already fused pyramid: head outputs after every layer (the last one being the
    /// final prediction), the pyramid as the last layers left it and the final object tokens (the mask
    /// refinement head reads both).
    pub fn forward_full(&self, x: &DecoderInput, mut fused: Vec<Tensor>) -> Result<DecoderOutput> {
        if x.image.len() != self.levels
            || x.patch.len() != self.levels
            || fused.len() != self.levels
        {
            candle_core::bail!("decoder: expected {} levels", self.levels);
        }
        // Eq. 4 reads an image level and the patch, never the objects, and only a layer's box feeds
        // the next layer: so layer i+1's image update and layer i's class and mask heads run beside
        // layer i+1's object update (at batch 1 the object chain alone leaves a core idle).
        let eq4 = |i: usize, image: &Tensor| -> Result<Tensor> {
            let l = self.level_of(i);
            self.layers[i]
                .image_from_patch
                .forward(image, &x.patch[l], Some(&x.image[l].pos), None)
        };
        let n = self.layers.len();
        let l0 = self.level_of(0);
        fused[l0] = eq4(0, &fused[l0])?;
        let mut layer_image = fused[l0].clone();
        let mut objects = x.objects.clone();
        let mut reference = x.reference.clone();
        // (objects, boxes) of the previous layer, whose class and mask heads have not run yet.
        let mut pending: Option<(Tensor, Tensor)> = None;
        let mut outputs = Vec::with_capacity(n);
        for (i, layer) in self.layers.iter().enumerate() {
            let lvl = &x.image[self.level_of(i)];
            let next_image = (i + 1 < n).then(|| fused[self.level_of(i + 1)].clone());
            let object_step = || -> Result<(Tensor, Tensor)> {
                // eq. 5: objects read D sampled tokens around their reference boxes.
                let o = layer.deformable.forward(&DeformableInput {
                    objects: &objects,
                    query_pos: x.query_pos,
                    reference: &reference,
                    image: &layer_image,
                    h: lvl.h,
                    w: lvl.w,
                })?;
                let o = layer.objects_self.forward_self(&o, Some(x.query_pos))?;
                let o = layer.ffn.forward(&o)?;
                let boxes = layer.heads.boxes(&o, &reference)?;
                Ok((o, boxes))
            };
            let side_step = || -> Result<(Option<Tensor>, Option<LayerOutput>)> {
                let image = next_image.map(|img| eq4(i + 1, &img)).transpose()?;
                let done = match &pending {
                    Some((o, boxes)) => Some(self.finish(i - 1, o, boxes)?),
                    None => None,
                };
                Ok((image, done))
            };
            let (step, side) = rayon::join(object_step, side_step);
            let ((o, boxes), (image, done)) = (step?, side?);
            outputs.extend(done);
            if let Some(image) = image {
                let l = self.level_of(i + 1);
                fused[l] = image;
                layer_image = fused[l].clone();
            }
            reference = boxes.detach();
            objects = o.clone();
            pending = Some((o, boxes));
        }
        let Some((o, boxes)) = pending else {
            candle_core::bail!("decoder has no layers");
        };
        outputs.push(self.finish(n - 1, &o, &boxes)?);
        Ok(DecoderOutput {
            layers: outputs,
            fused,
            objects: o,
        })
    }

    /// Layer `i`'s class and mask heads on its objects, joined with its boxes.
    fn finish(&self, i: usize, objects: &Tensor, boxes: &Tensor) -> Result<LayerOutput> {
        let (logits, masks) = self.layers[i].heads.class_and_mask(objects)?;
        Ok(LayerOutput {
            logits,
            boxes: boxes.clone(),
            masks,
        })
    }
}
