//! Multi-head attention `Softmax(Q(x) K(y)^T / sqrt(d)) V(y)` (the paper's eqs. 1-4, 6), the post-norm
//! residual blocks DETR wraps it in, the FFN, and 2-D sine position encodings of image tokens.
//!
//! candle's fast `softmax_last_dim` / `layer_norm` kernels have no backward pass, so [`softmax`] and
//! [`Norm`] use them only when no gradient is being tracked (inference) and our single-node ops with
//! an explicit backward (`fused`) while training.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::model::fused;
use crate::model::linear::Linear;

/// Softmax over the last dimension: candle's kernel for inference, ours with a backward for training.
pub fn softmax(x: &Tensor) -> Result<Tensor> {
    if x.track_op() {
        fused::softmax_last_dim(x)
    } else {
        candle_nn::ops::softmax_last_dim(&x.contiguous()?)
    }
}

/// LayerNorm over the last dimension (see the module note on the fast path).
#[derive(Clone, Debug)]
pub struct Norm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl Norm {
    pub fn new(vb: VarBuilder, dim: usize) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?,
            bias: vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))?,
            eps: 1e-5,
        })
    }
}

impl Module for Norm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if !x.track_op() && !self.weight.track_op() {
            return candle_nn::ops::layer_norm(
                &x.contiguous()?,
                &self.weight,
                &self.bias,
                self.eps as f32,
            );
        }
        fused::layer_norm(x, &self.weight, &self.bias, self.eps)
    }
}

/// A linear layer named like PyTorch's (`weight` `[out, in]`, `bias`).
pub fn linear(vb: VarBuilder, in_dim: usize, out_dim: usize) -> Result<Linear> {
    let layer = candle_nn::linear(in_dim, out_dim, vb)?;
    Ok(Linear::new(layer.weight().clone(), layer.bias().cloned()))
}

/// Linear layer whose weight and bias start at given constants (zero-init heads, prior-biased logits).
pub fn linear_const(
    vb: VarBuilder,
    in_dim: usize,
    out_dim: usize,
    weight: f64,
    bias: f64,
) -> Result<Linear> {
    let w = vb.get_with_hints((out_dim, in_dim), "weight", candle_nn::Init::Const(weight))?;
    let b = vb.get_with_hints(out_dim, "bias", candle_nn::Init::Const(bias))?;
    Ok(Linear::new(w, Some(b)))
}

fn add_pos(x: &Tensor, pos: Option<&Tensor>) -> Result<Tensor> {
    match pos {
        Some(p) => x.broadcast_add(p),
        None => Ok(x.clone()),
    }
}

/// Multi-head attention: queries from one token set, keys and values from another.
#[derive(Clone, Debug)]
pub struct MultiHeadAttention {
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    /// `[Wq; Wk]` stacked, for self-attention at inference (q and k read the same `x + pos`): one GEMM
    /// instead of two. Built from the weights when they are plain tensors (a loaded checkpoint); a
    /// training net keeps the separate layers so gradients reach its variables.
    qk: Option<Linear>,
    heads: usize,
    head_dim: usize,
}

impl MultiHeadAttention {
    pub fn new(vb: VarBuilder, dim: usize, heads: usize) -> Result<Self> {
        if heads == 0 || !dim.is_multiple_of(heads) {
            candle_core::bail!("attention dim {dim} is not a multiple of heads {heads}");
        }
        let q = linear(vb.pp("q"), dim, dim)?;
        let k = linear(vb.pp("k"), dim, dim)?;
        let qk = if q.weight().track_op() {
            None
        } else {
            let w = Tensor::cat(&[q.weight(), k.weight()], 0)?;
            let b = match (q.bias(), k.bias()) {
                (Some(bq), Some(bk)) => Some(Tensor::cat(&[bq, bk], 0)?),
                _ => None,
            };
            Some(Linear::new(w, b))
        };
        Ok(Self {
            q,
            k,
            v: linear(vb.pp("v"), dim, dim)?,
            out: linear(vb.pp("out"), dim, dim)?,
            qk,
            heads,
            head_dim: dim / heads,
        })
    }

    /// Self-attention of `x` `[B, N, d]` with one position embedding for queries and keys.
    pub fn forward_self(&self, x: &Tensor, pos: Option<&Tensor>) -> Result<Tensor> {
        let Some(qk) = self.qk.as_ref().filter(|_| !x.track_op()) else {
            return self.forward(x, x, pos, pos);
        };
        let d = x.dim(2)?;
        let both = qk.forward(&add_pos(x, pos)?)?; // [B, N, 2d]
        let q = self.split_heads(&both.narrow(2, 0, d)?)?;
        let k = self.split_heads(&both.narrow(2, d, d)?)?;
        let v = self.split_heads(&self.v.forward(x)?)?;
        self.attend(&q, &k, &v, x.dims3()?)
    }

    /// `softmax(q k^T / sqrt(dh)) v` on split heads `[B, H, N, dh]`, merged and projected.
    fn attend(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        (b, nq, d): (usize, usize, usize),
    ) -> Result<Tensor> {
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        let attn = softmax(&(q.matmul(&k.t()?)? * scale)?)?;
        let o = attn.matmul(v)?.transpose(1, 2)?.reshape((b, nq, d))?;
        self.out.forward(&o)
    }

    /// `q_in` `[B, Nq, d]`, `kv_in` `[B, Nk, d]`; positions (broadcastable to them) are added to the
    /// query and key inputs, never to the values (DETR). Returns `[B, Nq, d]`.
    pub fn forward(
        &self,
        q_in: &Tensor,
        kv_in: &Tensor,
        pos_q: Option<&Tensor>,
        pos_k: Option<&Tensor>,
    ) -> Result<Tensor> {
        self.forward_kv(q_in, pos_q, &self.keys_values(kv_in, pos_k)?)
    }

    /// `[B, N, d]` -> heads `[B, H, N, dh]`.
    fn split_heads(&self, t: &Tensor) -> Result<Tensor> {
        let (b, n, _) = t.dims3()?;
        t.reshape((b, n, self.heads, self.head_dim))?
            .transpose(1, 2)?
            .contiguous()
    }

    /// The key side of [`MultiHeadAttention::forward`] alone, for when it is ready before the
    /// queries are: `kv_in` `[B, Nk, d]` projected and split into heads.
    pub fn keys_values(&self, kv_in: &Tensor, pos_k: Option<&Tensor>) -> Result<KeysValues> {
        // 2-D GEMMs over all B*N tokens (candle's Linear runs a batched matmul per item for 3-D).
        Ok(KeysValues {
            k: self.split_heads(&self.k.forward(&add_pos(kv_in, pos_k)?)?)?,
            v: self.split_heads(&self.v.forward(kv_in)?)?,
        })
    }

    /// [`MultiHeadAttention::forward`] on keys and values from [`MultiHeadAttention::keys_values`].
    pub fn forward_kv(
        &self,
        q_in: &Tensor,
        pos_q: Option<&Tensor>,
        kv: &KeysValues,
    ) -> Result<Tensor> {
        let q = self.split_heads(&self.q.forward(&add_pos(q_in, pos_q)?)?)?;
        self.attend(&q, &kv.k, &kv.v, q_in.dims3()?)
    }
}

/// Projected keys and values `[B, H, Nk, dh]` of one attention.
#[derive(Clone, Debug)]
pub struct KeysValues {
    k: Tensor,
    v: Tensor,
}

/// `LN(x + MHA(x, kv))`: the post-norm residual wrapper used by every attention in the net.
#[derive(Clone, Debug)]
pub struct AttentionBlock {
    attn: MultiHeadAttention,
    norm: Norm,
}

impl AttentionBlock {
    pub fn new(vb: VarBuilder, dim: usize, heads: usize) -> Result<Self> {
        Ok(Self {
            attn: MultiHeadAttention::new(vb.pp("attn"), dim, heads)?,
            norm: Norm::new(vb.pp("norm"), dim)?,
        })
    }

    pub fn forward(
        &self,
        x: &Tensor,
        kv: &Tensor,
        pos_q: Option<&Tensor>,
        pos_k: Option<&Tensor>,
    ) -> Result<Tensor> {
        self.forward_kv(x, pos_q, &self.keys_values(kv, pos_k)?)
    }

    /// Self-attention: queries, keys and values from `x`.
    pub fn forward_self(&self, x: &Tensor, pos: Option<&Tensor>) -> Result<Tensor> {
        let y = self.attn.forward_self(x, pos)?;
        self.norm.forward(&(x + y)?)
    }

    /// See [`MultiHeadAttention::keys_values`].
    pub fn keys_values(&self, kv: &Tensor, pos_k: Option<&Tensor>) -> Result<KeysValues> {
        self.attn.keys_values(kv, pos_k)
    }

    /// [`AttentionBlock::forward`] on keys and values projected beforehand.
    pub fn forward_kv(
        &self,
        x: &Tensor,
        pos_q: Option<&Tensor>,
        kv: &KeysValues,
    ) -> Result<Tensor> {
        let y = self.attn.forward_kv(x, pos_q, kv)?;
        self.norm.forward(&(x + y)?)
    }
}

/// `LN(x + W2 relu(W1 x))`.
#[derive(Clone, Debug)]
pub struct FeedForward {
    fc1: Linear,
    fc2: Linear,
    norm: Norm,
}

impl FeedForward {
    pub fn new(vb: VarBuilder, dim: usize, hidden: usize) -> Result<Self> {
        Ok(Self {
            fc1: linear(vb.pp("fc1"), dim, hidden)?,
            fc2: linear(vb.pp("fc2"), hidden, dim)?,
            norm: Norm::new(vb.pp("norm"), dim)?,
        })
    }
}

impl Module for FeedForward {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.fc2.forward(&self.fc1.forward(x)?.relu()?)?;
        self.norm.forward(&(x + y)?)
    }
}

/// DETR's 2-D sine position encoding of an `h` x `w` grid, `[h*w, dim]` (row-major): the first half
/// encodes y, the second x, each as interleaved sin/cos of normalised coordinates times 2π.
pub fn sine_position_encoding(h: usize, w: usize, dim: usize, device: &Device) -> Result<Tensor> {
    if !dim.is_multiple_of(4) {
        candle_core::bail!("sine position encoding needs dim % 4 == 0, got {dim}");
    }
    let half = dim / 2;
    let two_pi = 2.0 * std::f64::consts::PI;
    let mut data = vec![0f32; h * w * dim];
    let freq: Vec<f64> = (0..half)
        .map(|i| 10000f64.powf((2 * (i / 2)) as f64 / half as f64))
        .collect();
    for yy in 0..h {
        let ye = (yy as f64 + 1.0) / (h as f64 + 1e-6) * two_pi;
        for xx in 0..w {
            let xe = (xx as f64 + 1.0) / (w as f64 + 1e-6) * two_pi;
            let row = &mut data[(yy * w + xx) * dim..(yy * w + xx + 1) * dim];
            for i in 0..half {
                let (vy, vx) = (ye / freq[i], xe / freq[i]);
                if i % 2 == 0 {
                    row[i] = vy.sin() as f32;
                    row[half + i] = vx.sin() as f32;
                } else {
                    row[i] = vy.cos() as f32;
                    row[half + i] = vx.cos() as f32;
                }
            }
        }
    }
    Tensor::from_vec(data, (h * w, dim), device)?.to_dtype(DType::F32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    #[test]
    fn fused_self_attention_equals_separate_projections() -> Result<()> {
        let dev = Device::Cpu;
        let d = 16;
        let mut weights = HashMap::new();
        for name in ["q", "k", "v", "out"] {
            weights.insert(
                format!("{name}.weight"),
                Tensor::randn(0f32, 0.3, (d, d), &dev)?,
            );
            weights.insert(format!("{name}.bias"), Tensor::randn(0f32, 0.1, d, &dev)?);
        }
        // Plain tensors, as a loaded checkpoint: the fused q/k projection is built.
        let mha =
            MultiHeadAttention::new(VarBuilder::from_tensors(weights, DType::F32, &dev), d, 4)?;
        assert!(mha.qk.is_some());
        let x = Tensor::randn(0f32, 1.0, (2, 7, d), &dev)?;
        let pos = Tensor::randn(0f32, 1.0, (7, d), &dev)?;
        let fused = mha.forward_self(&x, Some(&pos))?;
        let separate = mha.forward(&x, &x, Some(&pos), Some(&pos))?;
        let diff: f32 = (fused - separate)?.abs()?.max_all()?.to_scalar()?;
        assert!(diff < 1e-5, "{diff}");
        Ok(())
    }
}
