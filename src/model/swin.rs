//! Swin Transformer (Liu et al. 2021): the paper's Swin-T backbone and the (shifted) window
//! self-attention block that the SKU-Patch encoder reuses as its "intermediate self-attention".
//!
//! Weight names follow the official detection code (`patch_embed.proj`, `layers.{i}.blocks.{j}.attn.qkv`,
//! `layers.{i}.downsample.reduction`, `norm{i}`), so its checkpoints load unchanged. Like that code, inputs
//! of any size are padded to window multiples (and cropped back), not resized.
//!
//! Blocks work on channels-last maps `[B, H, W, C]`: windows are then plain reshapes, and every linear
//! layer is one `[tokens, C] x [C, C']` GEMM.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::{Conv2dConfig, Linear, VarBuilder};

use crate::model::backbone::Backbone;
use crate::model::fused;

/// Masked-out logits get this added before the softmax (the official value: exp(-100) is exactly 0 in f32
/// after normalisation, and unlike -inf it cannot produce NaN for a fully masked row).
const MASK_VALUE: f32 = -100.0;
const LN_EPS: f32 = 1e-5;
/// ImageNet statistics in the 0..255 range that [`Backbone::normalize`] receives.
const IMAGENET_MEAN: [f32; 3] = [0.485 * 255.0, 0.456 * 255.0, 0.406 * 255.0];
const IMAGENET_STD: [f32; 3] = [0.229 * 255.0, 0.224 * 255.0, 0.225 * 255.0];

/// The tanh-form GELU (`Activation::GeluPytorchTanh`, what Swin checkpoints are used with) computed as
/// `x * sigmoid(2u)`, `u = sqrt(2/pi) (x + 0.044715 x^3)`: the same function, but one `expf` per element
/// instead of candle's scalar `tanhf`, and split over the cores. On this 2-core CPU candle's `gelu` costs
/// ~35x an add (47 ms for 1.2 M values), this one a few ms (`cargo bench --bench kernels` prints both).
/// Non-f32 or non-CPU tensors fall back to candle's `gelu`.
pub fn gelu(xs: &Tensor) -> Result<Tensor> {
    if xs.dtype() == DType::F32 && xs.device().is_cpu() {
        xs.contiguous()?.apply_op1(FastGelu)
    } else {
        xs.gelu()
    }
}

const GELU_K0: f32 = 0.797_884_6; // sqrt(2/pi)
const GELU_K1: f32 = 0.044_715;
/// Elements per parallel task: large enough to amortise rayon, small enough to balance two cores.
const GELU_CHUNK: usize = 1 << 14;

fn gelu_scalar(x: f32) -> f32 {
    let u2 = 2.0 * GELU_K0 * (x + GELU_K1 * x * x * x);
    // For very negative x, exp overflows to inf and the result is -0, the right limit; no NaN.
    x / (1.0 + (-u2).exp())
}

/// d gelu / dx = s + x s (1 - s) 2 u'(x), with s = sigmoid(2u).
fn gelu_grad_scalar(x: f32) -> f32 {
    let u2 = 2.0 * GELU_K0 * (x + GELU_K1 * x * x * x);
    let s = 1.0 / (1.0 + (-u2).exp());
    let du2 = 2.0 * GELU_K0 * (1.0 + 3.0 * GELU_K1 * x * x);
    s + x * s * (1.0 - s) * du2
}

fn contiguous_f32<'a>(
    storage: &'a candle_core::CpuStorage,
    layout: &candle_core::Layout,
) -> Result<&'a [f32]> {
    let data = storage.as_slice::<f32>()?;
    match layout.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("fast gelu: input must be contiguous"),
    }
}

struct FastGelu;

impl candle_core::CustomOp1 for FastGelu {
    fn name(&self) -> &'static str {
        "swin-fast-gelu"
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let src = contiguous_f32(storage, layout)?;
        let mut out = vec![0f32; src.len()];
        out.par_chunks_mut(GELU_CHUNK)
            .zip(src.par_chunks(GELU_CHUNK))
            .for_each(|(o, i)| {
                for (o, &x) in o.iter_mut().zip(i) {
                    *o = gelu_scalar(x);
                }
            });
        Ok((candle_core::CpuStorage::F32(out), layout.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(arg.contiguous()?.apply_op2_no_bwd(
            &grad_res.contiguous()?,
            &FastGeluGrad,
        )?))
    }
}

/// `grad * gelu'(x)` in one pass (first-order gradients only).
struct FastGeluGrad;

impl candle_core::CustomOp2 for FastGeluGrad {
    fn name(&self) -> &'static str {
        "swin-fast-gelu-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let (x, g) = (contiguous_f32(s1, l1)?, contiguous_f32(s2, l2)?);
        if x.len() != g.len() {
            candle_core::bail!(
                "fast gelu grad: {} values but {} gradients",
                x.len(),
                g.len()
            )
        }
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(GELU_CHUNK)
            .zip(x.par_chunks(GELU_CHUNK).zip(g.par_chunks(GELU_CHUNK)))
            .for_each(|(o, (x, g))| {
                for ((o, &x), &g) in o.iter_mut().zip(x).zip(g) {
                    *o = g * gelu_grad_scalar(x);
                }
            });
        Ok((candle_core::CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// LayerNorm over the last dim. candle's fused `ops::layer_norm` has no backward pass, so it is used only
/// when no gradient can flow through `x` (inference); training takes ours (`fused`), which has one.
#[derive(Debug, Clone)]
struct Norm {
    weight: Tensor,
    bias: Tensor,
}

impl Norm {
    fn new(vb: VarBuilder, dim: usize) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))?;
        Ok(Self { weight, bias })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.track_op() || self.weight.track_op() {
            fused::layer_norm(x, &self.weight, &self.bias, LN_EPS as f64)
        } else {
            candle_nn::ops::layer_norm(&x.contiguous()?, &self.weight, &self.bias, LN_EPS)
        }
    }
}

/// Softmax over the last dim; candle's kernel for inference, ours with a backward when tracking
/// gradients.
fn softmax_last(x: &Tensor) -> Result<Tensor> {
    if x.track_op() {
        fused::softmax_last_dim(x)
    } else {
        candle_nn::ops::softmax_last_dim(&x.contiguous()?)
    }
}

/// A linear layer on channels-last data of any rank: flattened to one 2-D GEMM (candle's `Linear` would
/// broadcast the weight per batch entry for rank 4).
fn linear_last(layer: &Linear, x: &Tensor) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let c = dims[dims.len() - 1];
    let rows = x.elem_count() / c.max(1);
    let y = layer.forward(&x.reshape((rows, c))?)?;
    let mut out = dims;
    let last = out.len() - 1;
    out[last] = y.dim(1)?;
    y.reshape(out)
}

#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct WindowBlockConfig {
    /// Channels C.
    pub dim: usize,
    pub heads: usize,
    /// Window side M (tokens per window: M*M).
    pub window: usize,
    /// Shifted windows (SW-MSA, shift M/2) instead of regular ones (W-MSA).
    pub shift: bool,
    /// MLP hidden width = mlp_ratio * dim.
    pub mlp_ratio: f32,
}

impl WindowBlockConfig {
    fn shift_size(&self) -> usize {
        if self.shift {
            self.window / 2
        } else {
            0
        }
    }
}

/// Shifted-window masks per padded map shape, `[nW, N, N]`, built once per shape.
type MaskCache = Arc<Mutex<HashMap<(usize, usize), Tensor>>>;

/// One Swin block: `x + W-MSA(LN(x))`, then `x + MLP(LN(x))`.
#[derive(Debug, Clone)]
pub struct WindowBlock {
    cfg: WindowBlockConfig,
    norm1: Norm,
    qkv: Linear,
    proj: Linear,
    /// `[(2M-1)^2, heads]`, learned.
    rel_bias_table: Tensor,
    /// `[N*N]` indices into the table: the relative offset of each (query, key) pair in a window.
    rel_index: Tensor,
    norm2: Norm,
    fc1: Linear,
    fc2: Linear,
    masks: MaskCache,
}

impl WindowBlock {
    pub fn new(vb: VarBuilder, cfg: WindowBlockConfig) -> Result<Self> {
        if cfg.dim == 0 || cfg.heads == 0 || !cfg.dim.is_multiple_of(cfg.heads) {
            candle_core::bail!(
                "swin block: dim {} must be a positive multiple of heads {}",
                cfg.dim,
                cfg.heads
            )
        }
        if cfg.window == 0 {
            candle_core::bail!("swin block: window must be positive")
        }
        let hidden = (cfg.dim as f32 * cfg.mlp_ratio).round() as usize;
        if hidden == 0 {
            candle_core::bail!("swin block: mlp_ratio {} gives an empty MLP", cfg.mlp_ratio)
        }
        let m = cfg.window;
        let attn = vb.pp("attn");
        let rel_bias_table = attn.get_with_hints(
            ((2 * m - 1) * (2 * m - 1), cfg.heads),
            "relative_position_bias_table",
            candle_nn::Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        )?;
        let mlp = vb.pp("mlp");
        Ok(Self {
            cfg,
            norm1: Norm::new(vb.pp("norm1"), cfg.dim)?,
            qkv: candle_nn::linear(cfg.dim, 3 * cfg.dim, attn.pp("qkv"))?,
            proj: candle_nn::linear(cfg.dim, cfg.dim, attn.pp("proj"))?,
            rel_bias_table,
            rel_index: relative_position_index(m, vb.device())?,
            norm2: Norm::new(vb.pp("norm2"), cfg.dim)?,
            fc1: candle_nn::linear(cfg.dim, hidden, mlp.pp("fc1"))?,
            fc2: candle_nn::linear(hidden, cfg.dim, mlp.pp("fc2"))?,
            masks: Arc::default(),
        })
    }

    pub fn config(&self) -> WindowBlockConfig {
        self.cfg
    }

    /// x: [B, H, W, C] -> same shape. Pads H, W to window multiples internally (and crops back); shifted
    /// windows (shift = window/2) use the attention mask of the Swin paper; relative position bias table.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, h, w, c) = x.dims4()?;
        if c != self.cfg.dim {
            candle_core::bail!("swin block: expected {} channels, got {c}", self.cfg.dim)
        }
        let m = self.cfg.window;
        let (hp, wp) = (h.div_ceil(m) * m, w.div_ceil(m) * m);
        let s = self.cfg.shift_size();

        let mut y = self.norm1.forward(x)?;
        // Padding after the norm, as the official code does: pad tokens are zeros, not normalised zeros.
        if hp > h {
            y = y.pad_with_zeros(1, 0, hp - h)?;
        }
        if wp > w {
            y = y.pad_with_zeros(2, 0, wp - w)?;
        }
        if s > 0 {
            y = y.roll(-(s as i32), 1)?.roll(-(s as i32), 2)?;
        }
        let windows = window_partition(&y, m)?; // [B*nW, N, C]
        let mask = if s > 0 {
            Some(self.mask(hp, wp, x.device())?)
        } else {
            None
        };
        let y = self.attention(&windows, mask.as_ref(), b)?;
        let mut y = window_reverse(&y, m, b, hp, wp)?;
        if s > 0 {
            y = y.roll(s as i32, 1)?.roll(s as i32, 2)?;
        }
        if hp > h || wp > w {
            y = y.narrow(1, 0, h)?.narrow(2, 0, w)?;
        }
        let x = (x + y)?;

        let y = self.norm2.forward(&x)?;
        let y = gelu(&linear_last(&self.fc1, &y)?)?;
        let y = linear_last(&self.fc2, &y)?;
        x + y
    }

    /// Multi-head self-attention inside each window, all windows in one batched matmul.
    /// `windows`: [B*nW, N, C]; `mask`: [nW, N, N] additive.
    fn attention(&self, windows: &Tensor, mask: Option<&Tensor>, batch: usize) -> Result<Tensor> {
        let (bw, n, c) = windows.dims3()?;
        let heads = self.cfg.heads;
        let hd = c / heads;
        let qkv = linear_last(&self.qkv, windows)?
            .reshape((bw, n, 3, heads, hd))?
            .permute((2, 0, 3, 1, 4))?; // [3, B*nW, heads, N, hd]
        let q = (qkv.get(0)?.contiguous()? * (hd as f64).powf(-0.5))?;
        let k = qkv.get(1)?.contiguous()?;
        let v = qkv.get(2)?.contiguous()?;
        let logits = q.matmul(&k.t()?)?; // [B*nW, heads, N, N]
        let bias = self
            .rel_bias_table
            .index_select(&self.rel_index, 0)?
            .reshape((n, n, heads))?
            .permute((2, 0, 1))?
            .unsqueeze(0)?; // [1, heads, N, N]
        let mut logits = logits.broadcast_add(&bias)?;
        if let Some(mask) = mask {
            let nw = mask.dim(0)?;
            logits = logits
                .reshape((batch, nw, heads, n, n))?
                .broadcast_add(&mask.unsqueeze(1)?.unsqueeze(0)?)?
                .reshape((bw, heads, n, n))?;
        }
        let attn = softmax_last(&logits)?;
        let out = attn.matmul(&v)?.transpose(1, 2)?.reshape((bw, n, c))?; // heads back into channels
        linear_last(&self.proj, &out)
    }

    /// The SW-MSA mask for a padded `hp x wp` map, from the cache or built once with tensor ops.
    fn mask(&self, hp: usize, wp: usize, device: &Device) -> Result<Tensor> {
        let mut cache = self
            .masks
            .lock()
            .map_err(|_| candle_core::Error::Msg("swin mask cache poisoned".into()))?;
        if let Some(t) = cache.get(&(hp, wp)) {
            return Ok(t.clone());
        }
        let t = shifted_window_mask(hp, wp, self.cfg.window, self.cfg.shift_size(), device)?;
        cache.insert((hp, wp), t.clone());
        Ok(t)
    }
}

/// `[M^4]` u32: for query i and key j of an M x M window, the row of the bias table for their offset.
fn relative_position_index(m: usize, device: &Device) -> Result<Tensor> {
    let n = m * m;
    let side = 2 * m - 1;
    let mut idx = Vec::with_capacity(n * n);
    for i in 0..n {
        for j in 0..n {
            let dy = i / m + m - 1 - j / m;
            let dx = i % m + m - 1 - j % m;
            idx.push((dy * side + dx) as u32);
        }
    }
    Tensor::from_vec(idx, n * n, device)
}

/// The Swin paper's mask for a cyclically shifted `hp x wp` map: after the shift, a window may hold tokens
/// of up to four regions that are not neighbours in the image; tokens attend only within their region.
/// Returns `[nW, N, N]` with 0 (same region) or [`MASK_VALUE`].
fn shifted_window_mask(
    hp: usize,
    wp: usize,
    m: usize,
    s: usize,
    device: &Device,
) -> Result<Tensor> {
    // Region of each row/column: 0 = untouched, 1 = last M-s before the wrap, 2 = the wrapped-in s.
    let region = |len: usize| -> Vec<f32> {
        (0..len)
            .map(|i| {
                if i < len - m {
                    0.0
                } else if i < len - s {
                    1.0
                } else {
                    2.0
                }
            })
            .collect()
    };
    let rows = Tensor::from_vec(region(hp), (hp, 1), device)?;
    let cols = Tensor::from_vec(region(wp), (1, wp), device)?;
    let labels = (rows * 3.0)?
        .broadcast_add(&cols)?
        .reshape((1, hp, wp, 1))?;
    let labels = window_partition(&labels, m)?.squeeze(2)?; // [nW, N]
    let differ = labels.unsqueeze(2)?.broadcast_ne(&labels.unsqueeze(1)?)?; // [nW, N, N]
    differ.to_dtype(DType::F32)? * MASK_VALUE as f64
}

/// [B, Hp, Wp, C] -> [B*nW, M*M, C], windows in row-major order.
fn window_partition(x: &Tensor, m: usize) -> Result<Tensor> {
    let (b, h, w, c) = x.dims4()?;
    x.reshape((b, h / m, m, w / m, m, c))?
        .permute((0, 1, 3, 2, 4, 5))?
        .reshape((b * (h / m) * (w / m), m * m, c))
}

/// Inverse of [`window_partition`].
fn window_reverse(x: &Tensor, m: usize, b: usize, h: usize, w: usize) -> Result<Tensor> {
    let c = x.dim(D::Minus1)?;
    x.reshape((b, h / m, w / m, m, m, c))?
        .permute((0, 1, 3, 2, 4, 5))?
        .reshape((b, h, w, c))
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct SwinConfig {
    pub embed_dim: usize,
    pub depths: Vec<usize>,
    pub heads: Vec<usize>,
    pub window: usize,
    pub mlp_ratio: f32,
    pub patch_size: usize,
}

impl SwinConfig {
    /// Swin-T, the paper's backbone.
    pub fn tiny() -> Self {
        Self {
            embed_dim: 96,
            depths: vec![2, 2, 6, 2],
            heads: vec![3, 6, 12, 24],
            window: 7,
            mlp_ratio: 4.0,
            patch_size: 4,
        }
    }

    fn stage_dim(&self, i: usize) -> usize {
        self.embed_dim << i
    }
}

/// 2x2 neighbourhood concat -> LN -> linear 4C -> 2C (halves the resolution).
#[derive(Debug, Clone)]
struct PatchMerging {
    norm: Norm,
    reduction: Linear,
}

impl PatchMerging {
    fn new(vb: VarBuilder, dim: usize) -> Result<Self> {
        Ok(Self {
            norm: Norm::new(vb.pp("norm"), 4 * dim)?,
            reduction: candle_nn::linear_no_bias(4 * dim, 2 * dim, vb.pp("reduction"))?,
        })
    }

    /// [B, H, W, C] -> [B, ceil(H/2), ceil(W/2), 2C]; odd sides are zero-padded first.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, h, w, c) = x.dims4()?;
        let mut x = x.clone();
        if h % 2 == 1 {
            x = x.pad_with_zeros(1, 0, 1)?;
        }
        if w % 2 == 1 {
            x = x.pad_with_zeros(2, 0, 1)?;
        }
        let (h2, w2) = (h.div_ceil(2), w.div_ceil(2));
        // Official concat order x[0::2,0::2], x[1::2,0::2], x[0::2,1::2], x[1::2,1::2]: column parity
        // major, row parity minor.
        let x = x
            .reshape((b, h2, 2, w2, 2, c))?
            .permute((0, 1, 3, 4, 2, 5))?
            .reshape((b, h2, w2, 4 * c))?;
        linear_last(&self.reduction, &self.norm.forward(&x)?)
    }
}

#[derive(Debug, Clone)]
struct Stage {
    blocks: Vec<WindowBlock>,
    downsample: Option<PatchMerging>,
}

/// The Swin-T backbone: patch embedding, four stages of window blocks with patch merging between them,
/// one LayerNorm per output level.
#[derive(Debug, Clone)]
pub struct SwinT {
    cfg: SwinConfig,
    embed: candle_nn::Conv2d,
    embed_norm: Norm,
    stages: Vec<Stage>,
    out_norms: Vec<Norm>,
    mean: Tensor,
    std: Tensor,
}

impl SwinT {
    pub fn new(vb: VarBuilder, cfg: &SwinConfig) -> Result<Self> {
        let levels = cfg.depths.len();
        if levels == 0 || cfg.heads.len() != levels {
            candle_core::bail!(
                "swin: depths {:?} and heads {:?} must be non-empty and of equal length",
                cfg.depths,
                cfg.heads
            )
        }
        if cfg.patch_size == 0 {
            candle_core::bail!("swin: patch_size must be positive")
        }
        let conv_cfg = Conv2dConfig {
            stride: cfg.patch_size,
            ..Default::default()
        };
        let pe = vb.pp("patch_embed");
        let embed = candle_nn::conv2d(3, cfg.embed_dim, cfg.patch_size, conv_cfg, pe.pp("proj"))?;
        let embed_norm = Norm::new(pe.pp("norm"), cfg.embed_dim)?;
        let mut stages = Vec::with_capacity(levels);
        let mut out_norms = Vec::with_capacity(levels);
        for i in 0..levels {
            let dim = cfg.stage_dim(i);
            let lv = vb.pp(format!("layers.{i}"));
            let blocks = (0..cfg.depths[i])
                .map(|j| {
                    let bc = WindowBlockConfig {
                        dim,
                        heads: cfg.heads[i],
                        window: cfg.window,
                        shift: j % 2 == 1,
                        mlp_ratio: cfg.mlp_ratio,
                    };
                    WindowBlock::new(lv.pp(format!("blocks.{j}")), bc)
                })
                .collect::<Result<Vec<_>>>()?;
            let downsample = if i + 1 < levels {
                Some(PatchMerging::new(lv.pp("downsample"), dim)?)
            } else {
                None
            };
            stages.push(Stage { blocks, downsample });
            out_norms.push(Norm::new(vb.pp(format!("norm{i}")), dim)?);
        }
        let dev = vb.device();
        Ok(Self {
            cfg: cfg.clone(),
            embed,
            embed_norm,
            stages,
            out_norms,
            mean: Tensor::new(&IMAGENET_MEAN, dev)?.reshape((1, 3, 1, 1))?,
            std: Tensor::new(&IMAGENET_STD, dev)?.reshape((1, 3, 1, 1))?,
        })
    }

    pub fn config(&self) -> &SwinConfig {
        &self.cfg
    }
}

impl Backbone for SwinT {
    fn forward(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        let (_, ch, h, w) = x.dims4()?;
        if ch != 3 {
            candle_core::bail!("swin: expected 3 input channels, got {ch}")
        }
        let p = self.cfg.patch_size;
        let mut x = x.clone();
        if h % p != 0 {
            x = x.pad_with_zeros(2, 0, p - h % p)?;
        }
        if w % p != 0 {
            x = x.pad_with_zeros(3, 0, p - w % p)?;
        }
        let x = self.embed.forward(&x)?.permute((0, 2, 3, 1))?; // channels last
        let mut x = self.embed_norm.forward(&x)?;
        let mut outs = Vec::with_capacity(self.stages.len());
        for (stage, norm) in self.stages.iter().zip(&self.out_norms) {
            for block in &stage.blocks {
                x = block.forward(&x)?;
            }
            outs.push(norm.forward(&x)?.permute((0, 3, 1, 2))?.contiguous()?);
            if let Some(down) = &stage.downsample {
                x = down.forward(&x)?;
            }
        }
        Ok(outs)
    }

    fn out_channels(&self) -> Vec<usize> {
        (0..self.stages.len())
            .map(|i| self.cfg.stage_dim(i))
            .collect()
    }

    fn strides(&self) -> Vec<usize> {
        (0..self.stages.len())
            .map(|i| self.cfg.patch_size << i)
            .collect()
    }

    fn normalize(&self, rgb: &Tensor) -> Result<Tensor> {
        rgb.broadcast_sub(&self.mean)?.broadcast_div(&self.std)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_index_is_symmetric_offset() {
        let m = 3;
        let idx = relative_position_index(m, &Device::Cpu)
            .unwrap()
            .to_vec1::<u32>()
            .unwrap();
        let n = m * m;
        // Same token: zero offset, the table's centre row.
        let centre = ((m - 1) * (2 * m - 1) + (m - 1)) as u32;
        for i in 0..n {
            assert_eq!(idx[i * n + i], centre);
        }
        // (i, j) and (j, i) mirror around the centre.
        for i in 0..n {
            for j in 0..n {
                assert_eq!(idx[i * n + j] + idx[j * n + i], 2 * centre);
            }
        }
    }

    #[test]
    fn mask_splits_last_window_into_four_regions() {
        // 4x4 map, window 4, shift 2: one window, four 2x2 regions.
        let mask = shifted_window_mask(4, 4, 4, 2, &Device::Cpu).unwrap();
        assert_eq!(mask.dims(), &[1, 16, 16]);
        let v = mask.squeeze(0).unwrap().to_vec2::<f32>().unwrap();
        let region = |t: usize| (t / 4 / 2) * 2 + (t % 4) / 2;
        for (i, row) in v.iter().enumerate() {
            for (j, &got) in row.iter().enumerate() {
                let want = if region(i) == region(j) {
                    0.0
                } else {
                    MASK_VALUE
                };
                assert_eq!(got, want, "pair ({i}, {j})");
            }
        }
    }

    #[test]
    fn partition_roundtrip() {
        let x = Tensor::arange(0f32, 2.0 * 6.0 * 9.0 * 2.0, &Device::Cpu)
            .unwrap()
            .reshape((2, 6, 9, 2))
            .unwrap();
        let w = window_partition(&x, 3).unwrap();
        assert_eq!(w.dims(), &[12, 9, 2]);
        // Window 1 of image 0 starts at (row 0, col 3).
        let first = w.get(1).unwrap().get(0).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(
            first,
            x.get(0)
                .unwrap()
                .get(0)
                .unwrap()
                .get(3)
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        );
        let back = window_reverse(&w, 3, 2, 6, 9).unwrap();
        let diff = (back - &x)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(diff, 0.0);
    }
}
