//! 3x3 convolution (zero padding, stride 1, optional dilation) on channels-last maps
//! `[n, G, G, C]`, the refinement head's conv stack: the nine shifted neighbourhoods of each pixel
//! side by side (im2col), then one matmul. candle's CPU conv2d backward is a transposed convolution,
//! slow at these sizes (docs/TRAINING.md, "Speed"). im2col is one graph node with its own backward
//! (col2im); the reference builds the same columns from pads, narrows and a concatenation
//! (differentiable through candle, one gradient buffer per node), taken where the single-node ops do
//! not apply (`fused::fused_applies`). Where nothing needs a gradient (serving) the convolution is
//! `kernels::shifted_conv` instead, with no columns at all.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;

use crate::model::attention::{linear, linear_const};
use crate::model::fused;
use crate::model::kernels::shifted_conv::ShiftedConv;
use crate::model::linear::Linear;
use crate::model::sampling::with_f32;

#[derive(Clone, Debug)]
pub struct Conv3x3 {
    /// `9 * c_in -> c_out`, input order (dy, dx, channel).
    proj: Linear,
    /// Taps `dilation` pixels apart (1: a plain 3x3), padding as wide, so the map keeps its size.
    dilation: usize,
}

impl Conv3x3 {
    pub fn new(vb: VarBuilder, c_in: usize, c_out: usize) -> Result<Self> {
        Ok(Self {
            proj: linear(vb, 9 * c_in, c_out)?,
            dilation: 1,
        })
    }

    /// A dilated convolution whose weights start at zero (a residual branch that begins as nothing).
    pub fn dilated_zero(
        vb: VarBuilder,
        c_in: usize,
        c_out: usize,
        dilation: usize,
    ) -> Result<Self> {
        if dilation == 0 {
            candle_core::bail!("conv3x3: dilation must be positive");
        }
        Ok(Self {
            proj: linear_const(vb, 9 * c_in, c_out, 0.0, 0.0)?,
            dilation,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (n, h, w, c_in) = x.dims4()?;
        let serving = !x.track_op() && !self.proj.trainable() && fused::fused_applies(x);
        if serving && self.proj.weight().dtype() == DType::F32 {
            return self.forward_shifted(x, (n, h, w, c_in));
        }
        let cols = if fused::fused_applies(x) {
            im2col(x, self.dilation)?
        } else {
            im2col_reference(x, self.dilation)?
        };
        let out = self.proj.forward(&cols)?;
        out.reshape((n, h, w, out.dim(1)?))
    }

    /// Serving's path: [`ShiftedConv`] on the f32 contents, no graph.
    fn forward_shifted(
        &self,
        x: &Tensor,
        (n, h, w, c_in): (usize, usize, usize, usize),
    ) -> Result<Tensor> {
        let weight = self.proj.weight();
        let c_out = weight.dim(0)?;
        let bias = self.proj.bias();
        if weight.dims() != [c_out, 9 * c_in] || bias.is_some_and(|b| b.dims() != [c_out]) {
            candle_core::bail!(
                "conv3x3: weight {:?} / bias {:?} do not fit {c_in} input channels",
                weight.dims(),
                bias.map(|b| b.dims())
            );
        }
        let bias = bias
            .map(|b| b.to_dtype(DType::F32)?.to_vec1::<f32>())
            .transpose()?;
        let conv = ShiftedConv {
            n,
            h,
            w,
            c_in,
            c_out,
            dilation: self.dilation,
        };
        let out = with_f32(x, "conv3x3", |x| {
            with_f32(weight, "conv3x3 weight", |wt| {
                conv.forward(x, wt, bias.as_deref())
            })
        })??;
        Tensor::from_vec(out, (n, h, w, c_out), x.device())
    }
}

/// A 3x3 convolution with a PyTorch-layout kernel (`[c_out, c_in, 3, 3]`, as candle's `Conv2d` keeps
/// it) on a channels-last map `[n, h, w, c_in]` -> `[n, h, w, c_out]`, for training: the kernel is
/// laid out for the im2col columns on every call (it is small, and a variable changes every step).
pub fn conv3x3_with_kernel(x: &Tensor, kernel: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let (c_out, c_in, kh, kw) = kernel.dims4()?;
    if (kh, kw) != (3, 3) {
        candle_core::bail!("conv3x3 with a {kh}x{kw} kernel");
    }
    let proj = Linear::new(
        kernel.permute((0, 2, 3, 1))?.reshape((c_out, 9 * c_in))?,
        bias.cloned(),
    );
    Conv3x3 { proj, dilation: 1 }.forward(x)
}

/// `[n, h, w, c]` -> `[n*h*w, 9c]` as one node with a col2im backward (f32 on the CPU).
pub fn im2col(x: &Tensor, dilation: usize) -> Result<Tensor> {
    x.contiguous()?
        .apply_op1_arc(std::sync::Arc::new(Box::new(Im2col3x3 { dilation })))
}

/// `[n, h, w, c]` -> `[n*h*w, 9c]` with candle's differentiable ops (the reference of [`im2col`]).
pub fn im2col_reference(x: &Tensor, dilation: usize) -> Result<Tensor> {
    let (n, h, w, c) = x.dims4()?;
    let d = dilation;
    let padded = x.pad_with_zeros(1, d, d)?.pad_with_zeros(2, d, d)?;
    let mut shifted = Vec::with_capacity(9);
    for dy in 0..3 {
        for dx in 0..3 {
            // Contiguous pieces: candle concatenates non-contiguous ones along an inner axis
            // element by element (through a transpose), ten times slower.
            shifted.push(
                padded
                    .narrow(1, dy * d, h)?
                    .narrow(2, dx * d, w)?
                    .contiguous()?,
            );
        }
    }
    Tensor::cat(&shifted, 3)?.reshape((n * h * w, 9 * c))
}

/// The source pixel of neighbour `d` (0..3) of position `p` in a line of `len`, taps `dil` apart, if
/// inside.
fn neighbour(p: usize, d: usize, len: usize, dil: usize) -> Option<usize> {
    (p + d * dil).checked_sub(dil).filter(|&s| s < len)
}

/// `[n, h, w, c]` -> `[n*h*w, 9c]`, each pixel's 3x3 neighbourhood (taps `dilation` apart) in
/// (dy, dx, channel) order, zeros outside the map.
struct Im2col3x3 {
    dilation: usize,
}

impl CustomOp1 for Im2col3x3 {
    fn name(&self) -> &'static str {
        "im2col-3x3-channels-last"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, h, w, c) = l.shape().dims4()?;
        let v = match l.contiguous_offsets() {
            Some((a, b)) => &s.as_slice::<f32>()?[a..b],
            None => candle_core::bail!("im2col needs a contiguous input"),
        };
        let dil = self.dilation;
        let mut cols = vec![0f32; n * h * w * 9 * c];
        if !cols.is_empty() {
            // One task per output image row: its w pixels' 9c columns.
            cols.par_chunks_mut(w * 9 * c)
                .enumerate()
                .for_each(|(row, dst)| {
                    let (img, y) = (row / h, row % h);
                    for dy in 0..3 {
                        let Some(sy) = neighbour(y, dy, h, dil) else {
                            continue;
                        };
                        let src = &v[(img * h + sy) * w * c..(img * h + sy + 1) * w * c];
                        for x in 0..w {
                            for dx in 0..3 {
                                let Some(sx) = neighbour(x, dx, w, dil) else {
                                    continue;
                                };
                                let at = x * 9 * c + (dy * 3 + dx) * c;
                                dst[at..at + c].copy_from_slice(&src[sx * c..(sx + 1) * c]);
                            }
                        }
                    }
                });
        }
        Ok((CpuStorage::F32(cols), Shape::from((n * h * w, 9 * c))))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        if !x.track_op() {
            return Ok(None);
        }
        let (n, h, w, c) = x.dims4()?;
        let dil = self.dilation;
        let dx = with_f32(grad, "im2col gradient", |g| col2im(g, (n, h, w, c), dil))?;
        Ok(Some(Tensor::from_vec(dx, (n, h, w, c), x.device())?))
    }
}

/// The gradient of `[n, h, w, c]` from its columns' gradient `g` (`[n*h*w, 9c]`, [`Im2col3x3`]'s
/// layout, taps `dil` apart): each input pixel gathers every column it was copied into.
fn col2im(g: &[f32], (n, h, w, c): (usize, usize, usize, usize), dil: usize) -> Vec<f32> {
    let mut dx = vec![0f32; n * h * w * c];
    if !dx.is_empty() {
        dx.par_chunks_mut(w * c).enumerate().for_each(|(row, dst)| {
            let (img, sy) = (row / h, row % h);
            for dy in 0..3 {
                // The output row whose neighbour dy is this input row.
                let Some(y) = (sy + dil).checked_sub(dy * dil).filter(|&y| y < h) else {
                    continue;
                };
                let cols = &g[(img * h + y) * w * 9 * c..(img * h + y + 1) * w * 9 * c];
                for sx in 0..w {
                    let out = &mut dst[sx * c..(sx + 1) * c];
                    for ddx in 0..3 {
                        let Some(x) = (sx + dil).checked_sub(ddx * dil).filter(|&x| x < w) else {
                            continue;
                        };
                        let at = x * 9 * c + (dy * 3 + ddx) * c;
                        out.iter_mut()
                            .zip(&cols[at..at + c])
                            .for_each(|(o, g)| *o += g);
                    }
                }
            }
        });
    }
    dx
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::tests::grads_of;
    use crate::model::kernels::depthwise::tests::max_abs_diff as max_diff;
    use candle_core::{DType, Device, Module, Var};
    use candle_nn::VarMap;

    #[test]
    fn conv3x3_equals_candle_conv2d_on_both_paths() -> Result<()> {
        let dev = Device::Cpu;
        let (n, h, w, ci, co) = (2, 5, 7, 3, 4);
        let vm = VarMap::new();
        let conv = Conv3x3::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), ci, co)?;
        let x = Tensor::randn(0f32, 1.0, (n, h, w, ci), &dev)?;
        // The same weights as a [co, ci, 3, 3] kernel: input order (dy, dx, channel).
        let kernel = conv
            .proj
            .weight()
            .reshape((co, 3, 3, ci))?
            .permute((0, 3, 1, 2))?
            .contiguous()?;
        let cfg = candle_nn::Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        let bias = conv.proj.bias().cloned();
        let want = candle_nn::Conv2d::new(kernel, bias, cfg)
            .forward(&x.permute((0, 3, 1, 2))?)?
            .permute((0, 2, 3, 1))?;
        // The variables make this the differentiable path...
        let graph = conv.forward(&x)?;
        // ...and plain copies of them the no-gradient one.
        let plain = Conv3x3 {
            proj: Linear::new(
                conv.proj.weight().detach(),
                conv.proj.bias().map(|b| b.detach()),
            ),
            dilation: 1,
        };
        let fast = plain.forward(&x)?;
        for got in [&graph, &fast] {
            assert!(max_diff(got, &want) < 1e-5);
        }
        Ok(())
    }

    /// Weights that do not fit the input are an error on the serving path, as on the graph one.
    #[test]
    fn mismatched_weights_are_an_error() -> Result<()> {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (1, 4, 4, 2), &dev)?;
        let conv = Conv3x3 {
            proj: Linear::new(Tensor::zeros((4, 27), DType::F32, &dev)?, None),
            dilation: 1,
        };
        assert!(conv.forward(&x).is_err());
        let conv = Conv3x3 {
            proj: Linear::new(
                Tensor::zeros((4, 18), DType::F32, &dev)?,
                Some(Tensor::zeros(3, DType::F32, &dev)?),
            ),
            dilation: 1,
        };
        assert!(conv.forward(&x).is_err());
        Ok(())
    }

    /// A dilated convolution equals candle's conv2d with the same dilation and padding, through the
    /// single-node columns and through the reference ones, and a zero-initialised one outputs zero.
    #[test]
    fn dilated_conv_equals_candle_conv2d() -> Result<()> {
        let dev = Device::Cpu;
        let (n, h, w, ci, co) = (2, 9, 11, 3, 4);
        let x = Tensor::randn(0f32, 1.0, (n, h, w, ci), &dev)?;
        for dilation in [2, 4] {
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
            let zero = Conv3x3::dilated_zero(vb.pp("z"), ci, co, dilation)?;
            assert_eq!(zero.forward(&x)?.abs()?.sum_all()?.to_scalar::<f32>()?, 0.0);
            let weight = Tensor::randn(0f32, 1.0, (co, 9 * ci), &dev)?;
            let bias = Tensor::randn(0f32, 1.0, co, &dev)?;
            let kernel = weight
                .reshape((co, 3, 3, ci))?
                .permute((0, 3, 1, 2))?
                .contiguous()?;
            let cfg = candle_nn::Conv2dConfig {
                padding: dilation,
                dilation,
                ..Default::default()
            };
            let want = candle_nn::Conv2d::new(kernel, Some(bias.clone()), cfg)
                .forward(&x.permute((0, 3, 1, 2))?)?
                .permute((0, 2, 3, 1))?;
            let conv = Conv3x3 {
                proj: Linear::new(weight.clone(), Some(bias.clone())),
                dilation,
            };
            // The reference columns through the same projection.
            let reference = conv
                .proj
                .forward(&im2col_reference(&x, dilation)?)?
                .reshape((n, h, w, co))?;
            for got in [conv.forward(&x)?, reference] {
                assert!(max_diff(&got, &want) < 1e-4);
            }
        }
        Ok(())
    }

    /// The channels-last convolution with a PyTorch-layout kernel equals candle's conv2d, values
    /// and the kernel's gradient.
    #[test]
    fn a_pytorch_layout_kernel_gives_candles_conv2d() -> Result<()> {
        let dev = Device::Cpu;
        let kernel = Var::randn(0f32, 1.0, (4, 3, 3, 3), &dev)?;
        let bias = Tensor::randn(0f32, 1.0, 4, &dev)?;
        let x = Tensor::randn(0f32, 1.0, (2, 3, 5, 6), &dev)?;
        let cfg = candle_nn::Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        let want = candle_nn::Conv2d::new(kernel.as_tensor().clone(), Some(bias.clone()), cfg)
            .forward(&x)?;
        let got = conv3x3_with_kernel(&x.permute((0, 2, 3, 1))?, kernel.as_tensor(), Some(&bias))?
            .permute((0, 3, 1, 2))?;
        assert!(max_diff(&got, &want) < 1e-5);
        let up = Tensor::randn(0f32, 1.0, want.dims(), &dev)?;
        let gw = grads_of(want, &up);
        let gg = grads_of(got, &up);
        assert!(max_diff(gw.get(&kernel).unwrap(), gg.get(&kernel).unwrap()) < 1e-4);
        Ok(())
    }

    /// The op's columns and col2im gradient against the reference built from candle's ops, on maps
    /// wider than tall and taller than wide (the edges are where a shift goes wrong).
    #[test]
    fn im2col_and_its_gradient_match_the_reference() -> Result<()> {
        let dev = Device::Cpu;
        for ((n, h, w, c), dilation) in [
            ((2, 4, 6, 3), 1),
            ((1, 7, 3, 5), 1),
            ((1, 1, 1, 2), 1),
            ((2, 9, 6, 3), 2),
            ((1, 11, 13, 2), 4),
            ((1, 3, 3, 2), 8),
        ] {
            let x = Var::randn(0f32, 1.0, (n, h, w, c), &dev)?;
            let up = Tensor::randn(0f32, 1.0, (n * h * w, 9 * c), &dev)?;
            let op = x
                .as_tensor()
                .apply_op1_arc(std::sync::Arc::new(Box::new(Im2col3x3 { dilation })))?;
            let reference = im2col_reference(x.as_tensor(), dilation)?;
            assert!(max_diff(&op, &reference) == 0.0);
            let go = grads_of(op, &up);
            let gr = grads_of(reference, &up);
            assert!(max_diff(go.get(&x).unwrap(), gr.get(&x).unwrap()) < 1e-5);
        }
        Ok(())
    }
}
