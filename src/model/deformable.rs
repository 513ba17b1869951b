//! Deformable attention as the paper writes eq. 5: each object query predicts, per head, D sampling
//! offsets around its reference box; the D image tokens sampled there give keys and values, and the
//! query attends over them with `Softmax(Q K^T / sqrt(d_h)) V`.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::model::attention::{linear, linear_const, softmax, Norm};
use crate::model::linear::Linear;
use crate::model::sampling::bilinear_sample;

#[derive(Clone, Debug)]
pub struct DeformableAttention {
    offsets: Linear,
    q: Linear,
    kv: Linear,
    out: Linear,
    norm: Norm,
    /// `[H, D, 2]` fixed starting pattern (Deformable-DETR's bias init): head h looks along direction
    /// 2πh/H, point p at radius p+1. The learned offsets start at zero around it.
    base: Tensor,
    heads: usize,
    points: usize,
    head_dim: usize,
}

/// Inputs of one deformable attention step.
pub struct DeformableInput<'a> {
    /// Object tokens `[B, K, d]` and their position embedding (broadcastable).
    pub objects: &'a Tensor,
    pub query_pos: &'a Tensor,
    /// Reference boxes `[B, K, 4]`, `(cx, cy, w, h)` in [0, 1].
    pub reference: &'a Tensor,
    /// Image tokens of one level `[B, h*w, d]`.
    pub image: &'a Tensor,
    pub h: usize,
    pub w: usize,
}

impl DeformableAttention {
    pub fn new(vb: VarBuilder, dim: usize, heads: usize, points: usize) -> Result<Self> {
        if heads == 0 || !dim.is_multiple_of(heads) {
            candle_core::bail!("deformable attention: dim {dim} not a multiple of heads {heads}");
        }
        let mut base = Vec::with_capacity(heads * points * 2);
        for h in 0..heads {
            let theta = 2.0 * std::f64::consts::PI * h as f64 / heads as f64;
            let (c, s) = (theta.cos(), theta.sin());
            let m = c.abs().max(s.abs());
            for p in 0..points {
                base.push((c / m * (p + 1) as f64) as f32);
                base.push((s / m * (p + 1) as f64) as f32);
            }
        }
        Ok(Self {
            offsets: linear_const(vb.pp("offsets"), dim, heads * points * 2, 0.0, 0.0)?,
            q: linear(vb.pp("q"), dim, dim)?,
            kv: linear(vb.pp("kv"), dim, 2 * dim)?,
            out: linear(vb.pp("out"), dim, dim)?,
            norm: Norm::new(vb.pp("norm"), dim)?,
            base: Tensor::from_vec(base, (heads, points, 2), vb.device())?,
            heads,
            points,
            head_dim: dim / heads,
        })
    }

    /// `LN(z_O + DeformAttn(z_O))`, `[B, K, d]`.
    pub fn forward(&self, x: &DeformableInput) -> Result<Tensor> {
        let (b, k, d) = x.objects.dims3()?;
        let (hh, dp, dh) = (self.heads, self.points, self.head_dim);
        let n = x.image.dim(1)?;
        let query = x.objects.broadcast_add(x.query_pos)?;

        // Sampling locations: centre + (pattern + offset) / D * size / 2, so the points start inside
        // the reference box and scale with it.
        let off = self.offsets.forward(&query)?.reshape((b, k, hh, dp, 2))?;
        let off = off.broadcast_add(&self.base.unsqueeze(0)?.unsqueeze(0)?)?;
        let centre = x.reference.narrow(2, 0, 2)?.reshape((b, k, 1, 1, 2))?;
        let size = x.reference.narrow(2, 2, 2)?.reshape((b, k, 1, 1, 2))?;
        let loc = off
            .broadcast_mul(&(size * (0.5 / dp as f64))?)?
            .broadcast_add(&centre)?;
        let loc = loc.permute((0, 2, 1, 3, 4))?.reshape((b * hh, k * dp, 2))?;

        // Keys and values of every image token, split per head so each head samples its channels.
        let kv = self
            .kv
            .forward(x.image)?
            .reshape((b, n, 2, hh, dh))?
            .permute((0, 3, 1, 2, 4))?
            .reshape((b * hh, n, 2 * dh))?;
        let sampled = bilinear_sample(&kv, x.h, x.w, &loc)?.reshape((b, hh, k, dp, 2 * dh))?;
        let keys = sampled.narrow(4, 0, dh)?;
        let values = sampled.narrow(4, dh, dh)?;

        let q = self
            .q
            .forward(&query)?
            .reshape((b, k, hh, dh))?
            .transpose(1, 2)?
            .unsqueeze(3)?; // [B,H,K,1,dh]
        let logits = (keys.broadcast_mul(&q)?.sum(4)? * (1.0 / (dh as f64).sqrt()))?; // [B,H,K,D]
        let attn = softmax(&logits)?.unsqueeze(4)?;
        let o = values.broadcast_mul(&attn)?.sum(3)?; // [B,H,K,dh]
        let o = o.transpose(1, 2)?.reshape((b, k, d))?;
        let y = self.out.forward(&o)?;
        self.norm.forward(&(x.objects + y)?)
    }
}
