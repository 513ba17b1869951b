//! Fast CPU kernels for the frozen EfficientNet trunk: depthwise 2-D convolution (groups == channels)
//! with fused bias + activation, and 1x1 ("pointwise") convolution as a matmul.
//!
//! candle's grouped `conv2d` runs one im2col + matmul per group, which for depthwise layers (hundreds of
//! groups of one channel) is very slow. Here each `[H, W]` plane is convolved directly: rayon over the
//! `B * C` planes, and per output row a contiguous multiply-add over the row for every kernel tap
//! (stride > 1 first de-interleaves the input columns by phase so the inner loop stays contiguous).
//!
//! Forward only, f32 on CPU: the CPU preset's trunk is frozen, so `bwd` returns an explicit error
//! instead of a silently wrong gradient.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Zero padding on each side of a feature map (TF "same" padding is asymmetric).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Padding {
    pub top: usize,
    pub bottom: usize,
    pub left: usize,
    pub right: usize,
}

impl Padding {
    /// The same padding on all four sides (PyTorch style).
    pub fn symmetric(p: usize) -> Self {
        Self {
            top: p,
            bottom: p,
            left: p,
            right: p,
        }
    }

    /// TensorFlow "SAME" padding for an `h x w` input: output `ceil(in / stride)`, the odd pixel of
    /// padding goes to the bottom/right.
    pub fn same_tf(h: usize, w: usize, kernel: usize, stride: usize) -> Self {
        let one = |n: usize| {
            let out = n.div_ceil(stride);
            let total = ((out.saturating_sub(1)) * stride + kernel).saturating_sub(n);
            (total / 2, total - total / 2)
        };
        let (top, bottom) = one(h);
        let (left, right) = one(w);
        Self {
            top,
            bottom,
            left,
            right,
        }
    }
}

/// Activation fused into the kernels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Activation {
    #[default]
    Identity,
    /// `min(max(x, 0), 6)`, EfficientNet-Lite's activation.
    Relu6,
}

impl Activation {
    #[inline]
    fn apply_slice(self, xs: &mut [f32]) {
        if self == Activation::Relu6 {
            for x in xs {
                *x = x.clamp(0.0, 6.0);
            }
        }
    }
}

/// Geometry of a depthwise convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DepthwiseConfig {
    pub stride: usize,
    pub padding: Padding,
    pub activation: Activation,
}

/// Depthwise convolution: `x` `[B, C, H, W]`, `weight` `[C, 1, k, k]` (or `[C, k, k]`), `bias` `[C]`.
/// Returns `act(conv(x) + bias)`, `[B, C, H_out, W_out]` with
/// `H_out = (H + top + bottom - k) / stride + 1`.
pub fn depthwise_conv2d(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    cfg: &DepthwiseConfig,
) -> Result<Tensor> {
    let (_, c, _, _) = x.dims4()?;
    let bias = match bias {
        Some(b) => b.contiguous()?,
        None => Tensor::zeros(c, DType::F32, x.device())?,
    };
    x.contiguous()?
        .apply_op3_no_bwd(&weight.contiguous()?, &bias, &DepthwiseOp { cfg: *cfg })
}

/// 1x1 convolution as a matmul: `x` `[B, Cin, H, W]`, `weight` `[Cout, Cin, 1, 1]` (or `[Cout, Cin]`),
/// optional `bias` `[Cout]`, fused activation. Much faster than `conv2d` for 1x1 kernels.
pub fn pointwise_conv2d(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    activation: Activation,
) -> Result<Tensor> {
    let (b, cin, h, w) = x.dims4()?;
    let cout = weight.dim(0)?;
    let weight = weight.reshape((cout, cin))?;
    let x = x.contiguous()?.reshape((b, cin, h * w))?;
    let y = if b == 1 {
        weight.matmul(&x.squeeze(0)?)?.unsqueeze(0)?
    } else {
        weight.broadcast_left(b)?.matmul(&x)?
    };
    let y = y.reshape((b, cout, h, w))?;
    match (bias, activation) {
        (None, Activation::Identity) => Ok(y),
        (bias, activation) => bias_activation(&y, bias, activation),
    }
}

/// `act(x + bias[c])` over `[B, C, ...]` in one pass.
pub fn bias_activation(
    x: &Tensor,
    bias: Option<&Tensor>,
    activation: Activation,
) -> Result<Tensor> {
    let c = x.dim(1)?;
    let bias = match bias {
        Some(b) => b.contiguous()?,
        None => Tensor::zeros(c, DType::F32, x.device())?,
    };
    x.contiguous()?
        .apply_op2_no_bwd(&bias, &BiasActOp { activation })
}

fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(d) => d.as_slice(),
        _ => candle_core::bail!("{what}: only f32 is supported, got {:?}", s.dtype()),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{what}: expected a contiguous tensor"),
    }
}

struct DepthwiseOp {
    cfg: DepthwiseConfig,
}

impl CustomOp3 for DepthwiseOp {
    fn name(&self) -> &'static str {
        "depthwise-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "depthwise input")?;
        let wt = f32_slice(s2, l2, "depthwise weight")?;
        let bias = f32_slice(s3, l3, "depthwise bias")?;
        let (b, c, h, w) = l1.shape().dims4()?;
        let wdims = l2.shape().dims();
        let k = *wdims.last().unwrap_or(&0);
        let ok_w = match wdims {
            [wc, 1, kh, kw] | [wc, kh, kw] => *wc == c && kh == kw,
            _ => false,
        };
        if !ok_w || k == 0 {
            candle_core::bail!("depthwise weight must be [{c}, 1, k, k], got {wdims:?}");
        }
        if bias.len() != c {
            candle_core::bail!("depthwise bias must have {c} values, got {}", bias.len());
        }
        let DepthwiseConfig {
            stride,
            padding: p,
            activation,
        } = self.cfg;
        if stride == 0 {
            candle_core::bail!("depthwise stride must be positive");
        }
        let (hp, wp) = (h + p.top + p.bottom, w + p.left + p.right);
        if hp < k || wp < k {
            candle_core::bail!("depthwise: padded input {hp}x{wp} smaller than kernel {k}");
        }
        let (oh, ow) = ((hp - k) / stride + 1, (wp - k) / stride + 1);
        let mut out = vec![0f32; b * c * oh * ow];
        if !out.is_empty() {
            let geo = PlaneGeometry {
                h,
                w,
                k,
                stride,
                pad: p,
                oh,
                ow,
            };
            out.par_chunks_mut(oh * ow).enumerate().for_each(|(n, o)| {
                let ch = n % c;
                let plane = &x[n * h * w..(n + 1) * h * w];
                geo.convolve(plane, &wt[ch * k * k..(ch + 1) * k * k], bias[ch], o);
                activation.apply_slice(o);
            });
        }
        Ok((CpuStorage::F32(out), Shape::from((b, c, oh, ow))))
    }

    fn bwd(
        &self,
        _: &Tensor,
        _: &Tensor,
        _: &Tensor,
        _: &Tensor,
        _: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        candle_core::bail!(
            "depthwise_conv2d has no backward pass: the CPU trunk is frozen (inference-only kernel)"
        )
    }
}

struct PlaneGeometry {
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    pad: Padding,
    oh: usize,
    ow: usize,
}

impl PlaneGeometry {
    /// One `[H, W]` plane into one `[oh, ow]` plane (`out` starts as the bias).
    fn convolve(&self, plane: &[f32], wk: &[f32], bias: f32, out: &mut [f32]) {
        let &Self {
            h,
            w,
            k,
            stride: s,
            pad,
            oh,
            ow,
        } = self;
        out.fill(bias);
        // Column phases: for stride s, input column ix lives at phase ix % s, index ix / s, so the
        // inputs of consecutive output columns are contiguous within one phase.
        let phase_len: Vec<usize> = (0..s).map(|p| w.saturating_sub(p).div_ceil(s)).collect();
        let phase_start: Vec<usize> = phase_len
            .iter()
            .scan(0, |acc, &n| {
                let start = *acc;
                *acc += n;
                Some(start)
            })
            .collect();
        let deinterleaved;
        let src: &[f32] = if s == 1 {
            plane
        } else {
            let mut buf = vec![0f32; h * w];
            for (row_in, row_out) in plane.chunks_exact(w).zip(buf.chunks_exact_mut(w)) {
                for (ix, &v) in row_in.iter().enumerate() {
                    row_out[phase_start[ix % s] + ix / s] = v;
                }
            }
            deinterleaved = buf;
            &deinterleaved
        };
        // Valid output-column range and source offset for each kernel column.
        let taps: Vec<(usize, usize, usize)> = (0..k)
            .map(|kx| {
                let t = kx as isize - pad.left as isize; // ix = ox * s + t
                let lo = if t >= 0 {
                    0
                } else {
                    ((-t) as usize).div_ceil(s)
                };
                let hi = if (w as isize - 1 - t) < 0 {
                    0
                } else {
                    (((w as isize - 1 - t) as usize) / s + 1).min(ow)
                };
                let phase = t.rem_euclid(s as isize) as usize;
                let first_ix = lo as isize * s as isize + t; // >= 0 when lo < hi
                let src_off = phase_start[phase] + (first_ix.max(0) as usize) / s;
                (lo, hi.max(lo), src_off)
            })
            .collect();
        for (oy, orow) in out.chunks_exact_mut(ow).enumerate().take(oh) {
            for ky in 0..k {
                let iy = (oy * s + ky) as isize - pad.top as isize;
                if iy < 0 || iy >= h as isize {
                    continue;
                }
                let irow = &src[iy as usize * w..(iy as usize + 1) * w];
                for (kx, &(lo, hi, off)) in taps.iter().enumerate() {
                    let wv = wk[ky * k + kx];
                    let n = hi - lo;
                    for (o, &i) in orow[lo..hi].iter_mut().zip(&irow[off..off + n]) {
                        *o += wv * i;
                    }
                }
            }
        }
    }
}

struct BiasActOp {
    activation: Activation,
}

impl CustomOp2 for BiasActOp {
    fn name(&self) -> &'static str {
        "bias-activation"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "bias_activation input")?;
        let bias = f32_slice(s2, l2, "bias_activation bias")?;
        let dims = l1.shape().dims();
        if dims.len() < 2 || dims[1] != bias.len() {
            candle_core::bail!("bias_activation: bias of {} for shape {dims:?}", bias.len());
        }
        let c = dims[1];
        let plane: usize = dims[2..].iter().product();
        let mut out = vec![0f32; x.len()];
        if plane > 0 {
            let act = self.activation;
            out.par_chunks_mut(plane)
                .zip(x.par_chunks(plane))
                .enumerate()
                .for_each(|(n, (o, i))| {
                    let b = bias[n % c];
                    match act {
                        Activation::Identity => o.iter_mut().zip(i).for_each(|(o, &v)| *o = v + b),
                        Activation::Relu6 => o
                            .iter_mut()
                            .zip(i)
                            .for_each(|(o, &v)| *o = (v + b).clamp(0.0, 6.0)),
                    }
                });
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _: &Tensor,
        _: &Tensor,
        _: &Tensor,
        _: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        candle_core::bail!("bias_activation has no backward pass: the CPU trunk is frozen")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, D};

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(D::Minus1)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    /// candle's grouped conv2d, with asymmetric padding done by explicit zero padding.
    fn reference(x: &Tensor, w: &Tensor, b: &Tensor, cfg: &DepthwiseConfig) -> Tensor {
        let c = x.dim(1).unwrap();
        let p = cfg.padding;
        let xp = x
            .pad_with_zeros(2, p.top, p.bottom)
            .unwrap()
            .pad_with_zeros(3, p.left, p.right)
            .unwrap();
        let y = xp.conv2d(w, 0, cfg.stride, 1, c).unwrap();
        let y = y.broadcast_add(&b.reshape((1, c, 1, 1)).unwrap()).unwrap();
        match cfg.activation {
            Activation::Identity => y,
            Activation::Relu6 => y.clamp(0f32, 6f32).unwrap(),
        }
    }

    #[test]
    fn depthwise_matches_grouped_conv2d() {
        let dev = Device::Cpu;
        let pads = [
            Padding::default(),
            Padding::symmetric(1),
            Padding::symmetric(2),
            Padding {
                top: 0,
                bottom: 1,
                left: 0,
                right: 1,
            },
            Padding {
                top: 1,
                bottom: 2,
                left: 2,
                right: 1,
            },
            Padding {
                top: 3,
                bottom: 0,
                left: 0,
                right: 3,
            },
        ];
        let mut cases = 0;
        for &(b, c, h, w) in &[
            (2usize, 5usize, 13usize, 11usize),
            (1, 3, 8, 9),
            (1, 4, 5, 5),
        ] {
            let x = Tensor::randn(0f32, 1., (b, c, h, w), &dev).unwrap();
            for k in [3usize, 5] {
                let wt = Tensor::randn(0f32, 1., (c, 1, k, k), &dev).unwrap();
                let bias = Tensor::randn(0f32, 1., c, &dev).unwrap();
                for stride in [1usize, 2] {
                    for padding in pads {
                        if h + padding.top + padding.bottom < k
                            || w + padding.left + padding.right < k
                        {
                            continue;
                        }
                        for activation in [Activation::Identity, Activation::Relu6] {
                            let cfg = DepthwiseConfig {
                                stride,
                                padding,
                                activation,
                            };
                            let got = depthwise_conv2d(&x, &wt, Some(&bias), &cfg).unwrap();
                            let want = reference(&x, &wt, &bias, &cfg);
                            assert_eq!(got.dims(), want.dims(), "{cfg:?} k={k}");
                            let d = max_abs_diff(&got, &want);
                            assert!(d <= 1e-4, "{cfg:?} k={k} shape {:?}: diff {d}", x.dims());
                            cases += 1;
                        }
                    }
                }
            }
        }
        assert!(cases > 100, "only {cases} cases ran");
    }

    #[test]
    fn same_tf_padding_matches_tf_rule() {
        // TF SAME: out = ceil(in / s), extra pixel at the bottom/right.
        assert_eq!(
            Padding::same_tf(224, 224, 3, 2),
            Padding {
                top: 0,
                bottom: 1,
                left: 0,
                right: 1
            }
        );
        assert_eq!(Padding::same_tf(7, 7, 5, 1), Padding::symmetric(2));
        let p = Padding::same_tf(15, 14, 5, 2);
        assert_eq!((p.top, p.bottom, p.left, p.right), (2, 2, 1, 2));
        let x = Tensor::zeros((1, 2, 15, 14), DType::F32, &Device::Cpu).unwrap();
        let wt = Tensor::zeros((2, 1, 5, 5), DType::F32, &Device::Cpu).unwrap();
        let cfg = DepthwiseConfig {
            stride: 2,
            padding: p,
            activation: Activation::Identity,
        };
        let y = depthwise_conv2d(&x, &wt, None, &cfg).unwrap();
        assert_eq!(y.dims(), &[1, 2, 8, 7]);
    }

    #[test]
    fn pointwise_matches_conv2d() {
        let dev = Device::Cpu;
        for b in [1usize, 3] {
            let x = Tensor::randn(0f32, 1., (b, 7, 6, 5), &dev).unwrap();
            let wt = Tensor::randn(0f32, 1., (4, 7, 1, 1), &dev).unwrap();
            let bias = Tensor::randn(0f32, 1., 4, &dev).unwrap();
            let want = x
                .conv2d(&wt, 0, 1, 1, 1)
                .unwrap()
                .broadcast_add(&bias.reshape((1, 4, 1, 1)).unwrap())
                .unwrap();
            let got = pointwise_conv2d(&x, &wt, Some(&bias), Activation::Identity).unwrap();
            assert!(max_abs_diff(&got, &want) <= 1e-4);
            let got6 = pointwise_conv2d(&x, &wt, Some(&bias), Activation::Relu6).unwrap();
            let want6 = want.clamp(0f32, 6f32).unwrap();
            assert!(max_abs_diff(&got6, &want6) <= 1e-4);
        }
    }

    #[test]
    fn bad_inputs_are_errors() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((1, 3, 4, 4), DType::F32, &dev).unwrap();
        let cfg = DepthwiseConfig {
            stride: 1,
            padding: Padding::default(),
            activation: Activation::Identity,
        };
        let wrong_c = Tensor::zeros((4, 1, 3, 3), DType::F32, &dev).unwrap();
        assert!(depthwise_conv2d(&x, &wrong_c, None, &cfg).is_err());
        let too_big = Tensor::zeros((3, 1, 5, 5), DType::F32, &dev).unwrap();
        assert!(depthwise_conv2d(&x, &too_big, None, &cfg).is_err());
        let f64x = x.to_dtype(DType::F64).unwrap();
        let w = Tensor::zeros((3, 1, 3, 3), DType::F64, &dev).unwrap();
        assert!(depthwise_conv2d(&f64x, &w, None, &cfg).is_err());
    }
}
