//! A 3x3 convolution (zero padding, stride 1, taps `dilation` apart) on channels-last maps
//! `[n, h, w, c]` as nine matmuls over one zero-padded copy of each image, forward only: no 9c-wide
//! im2col columns are written and read back. Laid out row-major, tap (dy, dx) of every output pixel
//! is the padded image read from a fixed offset, so each tap is one `[h * wp, c] x [c, c_out]`
//! matmul accumulated into an output that is `wp` pixels wide (its last `2 * dilation` columns of
//! each row fall on the padding and are dropped).
//!
//! The refinement head's no-gradient path (`conv3x3::Conv3x3::forward`); `conv3x3::im2col` and the
//! reference columns are what it is tested against.

use rayon::prelude::*;

/// Sizes of one call: `n` images of `h x w`, `c_in -> c_out`, taps `dilation` apart.
#[derive(Clone, Copy, Debug)]
pub struct ShiftedConv {
    pub n: usize,
    pub h: usize,
    pub w: usize,
    pub c_in: usize,
    pub c_out: usize,
    pub dilation: usize,
}

impl ShiftedConv {
    /// `x` `[n, h, w, c_in]`, `weight` `[c_out, 9 * c_in]` in (dy, dx, channel) input order (the
    /// im2col layout), `bias` `[c_out]` -> `[n, h, w, c_out]`.
    pub fn forward(&self, x: &[f32], weight: &[f32], bias: Option<&[f32]>) -> Vec<f32> {
        let &Self {
            n,
            h,
            w,
            c_in,
            c_out,
            ..
        } = self;
        assert_eq!(x.len(), n * h * w * c_in, "shifted conv: input size");
        assert_eq!(weight.len(), c_out * 9 * c_in, "shifted conv: weight size");
        assert!(bias.is_none_or(|b| b.len() == c_out), "shifted conv: bias");
        let mut out = vec![0f32; n * h * w * c_out];
        if out.is_empty() || c_in == 0 {
            if let Some(b) = bias {
                out.chunks_mut(c_out.max(1))
                    .for_each(|o| o.copy_from_slice(b));
            }
            return out;
        }
        // Bands of rows, so that one image (a batch of one query) still keeps every core busy.
        let bands = (2 * rayon::current_num_threads()).div_ceil(n).clamp(1, h);
        let band = h.div_ceil(bands);
        out.par_chunks_mut(h * w * c_out)
            .zip(x.par_chunks(h * w * c_in))
            .for_each(|(dst, src)| {
                dst.par_chunks_mut(band * w * c_out)
                    .enumerate()
                    .for_each(|(i, dst)| {
                        let rows = dst.len() / (w * c_out);
                        self.band(src, weight, bias, i * band, rows, dst);
                    });
            });
        out
    }

    /// Output rows `y0..y0 + rows` of one image `src` into `dst` (`rows x w x c_out`).
    fn band(
        &self,
        src: &[f32],
        weight: &[f32],
        bias: Option<&[f32]>,
        y0: usize,
        rows: usize,
        dst: &mut [f32],
    ) {
        let &Self {
            h,
            w,
            c_in,
            c_out,
            dilation: d,
            ..
        } = self;
        let wp = w + 2 * d;
        // Padded rows y0 .. y0 + rows + 2d (image rows y0 - d ..), zero off the image, and 2d spare
        // pixels that the last row's taps read past.
        let mut padded = vec![0f32; ((rows + 2 * d) * wp + 2 * d) * c_in];
        for r in 0..rows + 2 * d {
            let Some(y) = (y0 + r).checked_sub(d).filter(|&y| y < h) else {
                continue;
            };
            let at = (r * wp + d) * c_in;
            padded[at..at + w * c_in].copy_from_slice(&src[y * w * c_in..(y + 1) * w * c_in]);
        }
        let m = rows * wp;
        let mut acc = vec![0f32; m * c_out];
        for tap in 0..9 {
            let (dy, dx) = (tap / 3, tap % 3);
            let offset = (dy * d * wp + dx * d) * c_in;
            // SAFETY: rows offset .. offset + m of `padded` (c_in wide) lie inside it (2d spare
            // pixels past its last row); the rhs reads weight[j * 9 c_in + tap * c_in + k] for
            // j < c_out, k < c_in; `acc` is m x c_out and overlaps neither.
            unsafe {
                gemm::gemm(
                    m,
                    c_out,
                    c_in,
                    acc.as_mut_ptr(),
                    1,
                    c_out as isize,
                    tap > 0,
                    padded.as_ptr().add(offset),
                    1,
                    c_in as isize,
                    weight.as_ptr().add(tap * c_in),
                    (9 * c_in) as isize,
                    1,
                    1.0,
                    1.0,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
            }
        }
        for y in 0..rows {
            for x in 0..w {
                let o = &mut dst[(y * w + x) * c_out..(y * w + x + 1) * c_out];
                o.copy_from_slice(&acc[(y * wp + x) * c_out..(y * wp + x + 1) * c_out]);
                if let Some(b) = bias {
                    o.iter_mut().zip(b).for_each(|(o, b)| *o += b);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::conv3x3::im2col_reference;
    use candle_core::{Device, Tensor};

    /// Against the im2col reference columns times the same weights, on maps wider than tall and
    /// taller than wide, one image (split into bands) and several, dilations past the map's size,
    /// with and without a bias.
    #[test]
    fn equals_the_im2col_reference() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        for (n, h, w, c_in, c_out, dilation, with_bias) in [
            (1, 32, 32, 32, 32, 1, true),
            (3, 5, 7, 3, 4, 1, true),
            (2, 9, 4, 5, 2, 2, false),
            (1, 16, 16, 8, 8, 4, true),
            (1, 3, 3, 2, 3, 8, true),
            (4, 1, 1, 2, 2, 1, false),
        ] {
            let x = Tensor::randn(0f32, 1.0, (n, h, w, c_in), &dev)?;
            let weight = Tensor::randn(0f32, 1.0, (c_out, 9 * c_in), &dev)?;
            let bias = Tensor::randn(0f32, 1.0, c_out, &dev)?;
            let mut want = im2col_reference(&x, dilation)?.matmul(&weight.t()?)?;
            if with_bias {
                want = want.broadcast_add(&bias)?;
            }
            let conv = ShiftedConv {
                n,
                h,
                w,
                c_in,
                c_out,
                dilation,
            };
            let bias = bias.to_vec1::<f32>()?;
            let got = conv.forward(
                &x.flatten_all()?.to_vec1::<f32>()?,
                &weight.flatten_all()?.to_vec1::<f32>()?,
                with_bias.then_some(bias.as_slice()),
            );
            let want = want.flatten_all()?.to_vec1::<f32>()?;
            assert_eq!(got.len(), want.len());
            let diff = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(
                diff < 1e-4,
                "{n}x{h}x{w}x{c_in} -> {c_out}, dilation {dilation}: {diff}"
            );
        }
        Ok(())
    }
}
