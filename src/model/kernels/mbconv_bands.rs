//! An inverted-bottleneck (MBConv) block of the frozen trunk run in bands of output rows: expand 1x1,
//! depthwise k x k and project 1x1 for a few rows at a time, so a band's expanded activations stay in
//! the core's cache. Run layer by layer, the early blocks write full `[mid, H, W]` maps (14 MB per
//! scene for the first stride-2 block at 384 px) and read them back twice; these blocks are bound by
//! memory traffic, not arithmetic, which is also why the trunk slowed far more than the matmul
//! reference when the shared machine was busy.
//!
//! A band of output rows `[r0, r1)` needs input rows `[r0*s - top, (r1-1)*s - top + k)` (the halo is
//! recomputed by each band's expansion); rows outside the image become the band's own zero padding,
//! so the depthwise kernel of [`crate::model::kernels::depthwise`] runs on a band exactly as on a whole plane.
//! The result equals the layer-by-layer path (same sums, same order per output) up to float rounding.

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Storage, StorageRef, Tensor};
use rayon::prelude::*;
use std::mem::MaybeUninit;

use crate::model::kernels::depthwise::{
    epilogue, f32_slice, matmul_into, simd_available, Activation, Padding, PlaneGeometry,
    Polyphase, Rows, SharedMut,
};

/// Floats of scratch (a band's expansion + its depthwise output) a task aims to keep: ~1 MB, half
/// the per-core L2 of these machines.
pub const BAND_FLOATS: usize = 256 * 1024;

/// Blocks whose expanded input map is smaller than this (floats per image, 2 MB: the per-core L2) run
/// layer by layer. Per-block timings at 384 px: banding the 48x48 and larger maps gained 15-30 % each
/// (the first stride-2 block 2.0 -> 1.4 ms); the 24x24 blocks gained nothing and the stride-2 one into
/// 12x12 lost (0.81 -> 0.97 ms), where splitting channels keeps both cores busier than bands.
pub const FUSE_MIN_FLOATS: usize = 512 * 1024;

/// One folded convolution: `weight` (`[Cout, Cin, 1, 1]` pointwise, `[C, 1, k, k]` depthwise) and `bias`.
#[derive(Clone, Copy)]
pub struct ConvRef<'a> {
    pub weight: &'a Tensor,
    pub bias: &'a Tensor,
}

impl<'a> ConvRef<'a> {
    pub fn new(weight: &'a Tensor, bias: &'a Tensor) -> Self {
        Self { weight, bias }
    }
}

/// The block's convolutions and geometry. `residual` adds the input (stride 1, `Cin == Cout`).
#[derive(Clone, Copy)]
pub struct BandedMbConv<'a> {
    pub expand: Option<ConvRef<'a>>,
    pub depthwise: ConvRef<'a>,
    pub project: ConvRef<'a>,
    pub stride: usize,
    pub residual: bool,
    /// Scratch budget per band in floats ([`BAND_FLOATS`]; tests force tiny bands).
    pub band_floats: usize,
}

impl BandedMbConv<'_> {
    /// Whether banding pays for an input `[B, Cin, H, W]`: the expanded map is larger than
    /// [`FUSE_MIN_FLOATS`].
    pub fn worth_it(&self, x: &Tensor) -> Result<bool> {
        let (_, _, h, w) = x.dims4()?;
        let mid = self.depthwise.weight.dim(0)?;
        Ok(mid * h * w >= FUSE_MIN_FLOATS)
    }

    /// `project(relu6(depthwise(relu6(expand(x))))) (+ x)`, `[B, Cout, H_out, W_out]` with TF "same"
    /// padding. f32 on CPU, no gradient (the trunk is frozen).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.contiguous()?.apply_op1_no_bwd(self)
    }
}

/// Read access to a tensor's f32 values.
struct Held<'a> {
    guard: StorageRef<'a>,
    layout: &'a Layout,
    what: &'static str,
}

impl<'a> Held<'a> {
    fn new(t: &'a Tensor, what: &'static str) -> Self {
        let (guard, layout) = t.storage_and_layout();
        Self {
            guard,
            layout,
            what,
        }
    }

    fn slice(&self) -> Result<&[f32]> {
        match &*self.guard {
            Storage::Cpu(s) => f32_slice(s, self.layout, self.what),
            _ => candle_core::bail!("{}: the banded MBConv runs on the CPU only", self.what),
        }
    }
}

/// Rows of the input a band of output rows reads, and the zero rows it pads with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct BandRows {
    first: usize,
    rows: usize,
    top: usize,
    bottom: usize,
}

/// The input rows behind output rows `[r0, r1)` of a `k`-tap, stride-`s` convolution over `h` rows
/// with `pad_top` rows of zeros above the image.
fn band_rows(r0: usize, r1: usize, h: usize, k: usize, s: usize, pad_top: usize) -> BandRows {
    let start = (r0 * s) as isize - pad_top as isize;
    let end = ((r1 - 1) * s + k) as isize - pad_top as isize;
    let first = start.max(0) as usize;
    let last = (end.min(h as isize)).max(first as isize) as usize;
    BandRows {
        first,
        rows: last - first,
        top: (-start).max(0) as usize,
        bottom: (end - h as isize).max(0) as usize,
    }
}

/// Output rows per band: as many as fit the scratch budget, but enough bands for every worker.
fn rows_per_band(cfg: BandShape, budget: usize, tasks_wanted: usize) -> usize {
    let BandShape {
        b,
        mid,
        w,
        wo,
        ho,
        k,
        s,
    } = cfg;
    let floats = |r: usize| mid * (((r - 1) * s + k) * w + r * wo);
    let mut r = 1;
    while r < ho && floats(r + 1) <= budget {
        r += 1;
    }
    let bands_wanted = tasks_wanted.div_ceil(b.max(1));
    r.min(ho.div_ceil(bands_wanted)).max(1)
}

#[derive(Clone, Copy)]
struct BandShape {
    b: usize,
    mid: usize,
    w: usize,
    wo: usize,
    ho: usize,
    k: usize,
    s: usize,
}

/// Per-task scratch, reused across the bands a worker runs.
#[derive(Default)]
struct Scratch {
    expanded: Vec<f32>,
    comps: Polyphase,
    lin: Vec<f32>,
    dw: Vec<MaybeUninit<f32>>,
}

impl CustomOp1 for BandedMbConv<'_> {
    fn name(&self) -> &'static str {
        "banded-mbconv"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "mbconv input")?;
        let (b, cin, h, w) = l.shape().dims4()?;
        let dw_w = Held::new(self.depthwise.weight, "depthwise weight");
        let dw_b = Held::new(self.depthwise.bias, "depthwise bias");
        let pr_w = Held::new(self.project.weight, "project weight");
        let pr_b = Held::new(self.project.bias, "project bias");
        let ex = self.expand.map(|e| {
            (
                Held::new(e.weight, "expand weight"),
                Held::new(e.bias, "expand bias"),
            )
        });
        let (dw_w, dw_b, pr_w, pr_b) = (dw_w.slice()?, dw_b.slice()?, pr_w.slice()?, pr_b.slice()?);
        let ex = match &ex {
            Some((w, b)) => Some((w.slice()?, b.slice()?)),
            None => None,
        };
        let wdims = self.depthwise.weight.dims();
        let (mid, k) = (wdims[0], *wdims.last().unwrap_or(&0));
        let cout = self.project.weight.dim(0)?;
        let s = self.stride;
        let shapes_ok = dw_w.len() == mid * k * k
            && dw_b.len() == mid
            && pr_w.len() == cout * mid
            && pr_b.len() == cout
            && match ex {
                Some((ew, eb)) => ew.len() == mid * cin && eb.len() == mid,
                None => mid == cin,
            }
            && (!self.residual || (s == 1 && cin == cout));
        if !shapes_ok || k == 0 || s == 0 {
            candle_core::bail!(
                "banded MBConv: weights do not fit a {cin}-channel input (mid {mid}, k {k}, out {cout}, stride {s})"
            );
        }
        let pad = Padding::same_tf(h, w, k, s);
        let (ho, wo) = (
            (h + pad.top + pad.bottom - k) / s + 1,
            (w + pad.left + pad.right - k) / s + 1,
        );
        let total = b * cout * ho * wo;
        let mut out: Vec<f32> = Vec::with_capacity(total);
        if total == 0 || h * w == 0 {
            out.resize(total, 0.0);
            return Ok((CpuStorage::F32(out), Shape::from((b, cout, ho, wo))));
        }
        let shape = BandShape {
            b,
            mid,
            w,
            wo,
            ho,
            k,
            s,
        };
        let r_band = rows_per_band(shape, self.band_floats, 2 * rayon::current_num_threads());
        let n_bands = ho.div_ceil(r_band);
        let simd = simd_available();
        let dst = SharedMut(out.as_mut_ptr());
        let (hw, howo) = (h * w, ho * wo);
        (0..b * n_bands).into_par_iter().try_for_each_init(
            Scratch::default,
            |sc, t| -> Result<()> {
                let (bi, band) = (t / n_bands, t % n_bands);
                let (r0, r1) = (band * r_band, ((band + 1) * r_band).min(ho));
                let rows = band_rows(r0, r1, h, k, s, pad.top);
                let n_in = rows.rows * w;
                let image = &x[bi * cin * hw..(bi + 1) * cin * hw];
                // 1. Expansion of the band's input rows (all columns), ReLU6.
                if let Some((ew, eb)) = ex {
                    sc.expanded.clear();
                    sc.expanded.reserve(mid * n_in);
                    // SAFETY: gemm writes all mid x n_in outputs (read_dst false) into the reserved
                    // buffer before anything reads it; strides describe row-major views: the weight
                    // [mid, cin], the input rows [cin, n_in] with row stride h*w, the band [mid, n_in].
                    unsafe {
                        matmul_into(
                            (mid, n_in, cin),
                            Rows::new(sc.expanded.as_mut_ptr(), n_in),
                            Rows::new(ew.as_ptr(), cin),
                            Rows::new(image.as_ptr().add(rows.first * w), hw),
                        );
                        sc.expanded.set_len(mid * n_in);
                    }
                    for (c, o) in sc.expanded.chunks_exact_mut(n_in.max(1)).enumerate() {
                        epilogue(o, eb[c], None, Activation::Relu6, simd);
                    }
                }
                // 2. Depthwise per channel on the band, its own zero rows above/below.
                let geo = PlaneGeometry::new(
                    rows.rows,
                    w,
                    k,
                    s,
                    Padding {
                        top: rows.top,
                        bottom: rows.bottom,
                        left: pad.left,
                        right: pad.right,
                    },
                )?;
                let n_out = (r1 - r0) * wo;
                if geo.oh != r1 - r0 || geo.ow != wo {
                    candle_core::bail!(
                        "banded MBConv: band geometry {}x{} for {} rows",
                        geo.oh,
                        geo.ow,
                        r1 - r0
                    );
                }
                sc.dw.resize(mid * n_out, MaybeUninit::uninit());
                for c in 0..mid {
                    let plane = match ex {
                        Some(_) => &sc.expanded[c * n_in..(c + 1) * n_in],
                        None => &image[c * hw + rows.first * w..c * hw + rows.first * w + n_in],
                    };
                    let comps = geo.components(plane, &mut sc.comps, simd);
                    geo.depthwise(
                        comps,
                        &dw_w[c * k * k..(c + 1) * k * k],
                        dw_b[c],
                        (Activation::Relu6, simd),
                        &mut sc.lin,
                        &mut sc.dw[c * n_out..(c + 1) * n_out],
                    );
                }
                // 3. Projection into the output rows [r0, r1) of every channel, bias and residual.
                // SAFETY: every channel's rows [r0, r1) of image bi are written by this task only
                // (bands and images are disjoint) and lie inside `out`; `dw` was written in full above.
                unsafe {
                    let d = dst.ptr().add(bi * cout * howo + r0 * wo);
                    matmul_into(
                        (cout, n_out, mid),
                        Rows::new(d, howo),
                        Rows::new(pr_w.as_ptr(), mid),
                        Rows::new(sc.dw.as_ptr().cast::<f32>(), n_out),
                    );
                    for c in 0..cout {
                        let o = std::slice::from_raw_parts_mut(d.add(c * howo), n_out);
                        // Residual blocks have stride 1 and h, w == ho, wo: the same rows of x.
                        let res = self
                            .residual
                            .then(|| &image[c * hw + r0 * w..c * hw + r0 * w + n_out]);
                        epilogue(o, pr_b[c], res, Activation::Identity, simd);
                    }
                }
                Ok(())
            },
        )?;
        // SAFETY: the bands cover output rows [0, ho) of every channel of every image.
        unsafe { out.set_len(total) };
        Ok((CpuStorage::F32(out), Shape::from((b, cout, ho, wo))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::kernels::depthwise::tests::max_abs_diff;
    use crate::model::kernels::depthwise::{depthwise_conv2d, pointwise_conv2d, DepthwiseConfig};
    use candle_core::{DType, Device};

    #[test]
    fn band_rows_cover_the_padded_input() {
        // k 5, stride 1, TF same padding 2 / 2 over 10 rows: output rows 3..5 read input 1..7.
        assert_eq!(
            band_rows(3, 5, 10, 5, 1, 2),
            BandRows {
                first: 1,
                rows: 6,
                top: 0,
                bottom: 0
            }
        );
        // The first band pads above, the last below.
        assert_eq!(band_rows(0, 2, 10, 5, 1, 2).top, 2);
        assert_eq!(band_rows(8, 10, 10, 5, 1, 2).bottom, 2);
        // k 5, stride 1: the next-to-last band already reaches past the image (pad 2 > stride).
        assert_eq!(band_rows(7, 9, 10, 5, 1, 2).bottom, 1);
        // Stride 2, k 3, 9 rows -> 5 outputs, padding 1 / 1: the last output reads rows 7..9 + one zero.
        let r = band_rows(4, 5, 9, 3, 2, 1);
        assert_eq!((r.first, r.rows, r.top, r.bottom), (7, 2, 0, 1));
    }

    fn layer_by_layer(x: &Tensor, blk: &BandedMbConv) -> Tensor {
        let h = match blk.expand {
            Some(e) => {
                pointwise_conv2d(x, e.weight, Some(e.bias), None, Activation::Relu6).unwrap()
            }
            None => x.clone(),
        };
        let (_, _, hh, ww) = h.dims4().unwrap();
        let k = blk.depthwise.weight.dim(3).unwrap();
        let cfg = DepthwiseConfig {
            stride: blk.stride,
            padding: Padding::same_tf(hh, ww, k, blk.stride),
            activation: Activation::Relu6,
        };
        let h = depthwise_conv2d(&h, blk.depthwise.weight, Some(blk.depthwise.bias), &cfg).unwrap();
        pointwise_conv2d(
            &h,
            blk.project.weight,
            Some(blk.project.bias),
            blk.residual.then_some(x),
            Activation::Identity,
        )
        .unwrap()
    }

    #[test]
    fn banded_equals_layer_by_layer() {
        let dev = Device::Cpu;
        let r = |shape: &[usize], scale: f64| {
            (Tensor::randn(0f32, 1f32, shape, &dev).unwrap() * scale).unwrap()
        };
        // (batch, cin, expand, cout, k, stride, h, w): odd sizes, both strides and kernels, no expansion.
        let cases = [
            (2, 8, 6, 12, 3, 2, 17, 13),
            (1, 12, 6, 12, 5, 1, 11, 9),
            (2, 16, 1, 8, 3, 1, 10, 12),
            (1, 6, 4, 10, 5, 2, 15, 16),
            (1, 8, 6, 8, 3, 1, 1, 7),
        ];
        for (b, cin, e, cout, k, s, h, w) in cases {
            let mid = cin * e;
            let ew = r(&[mid, cin, 1, 1], 0.4);
            let eb = r(&[mid], 0.2);
            let dww = r(&[mid, 1, k, k], 0.3);
            let dwb = r(&[mid], 0.2);
            let pw = r(&[cout, mid, 1, 1], 0.2);
            let pb = r(&[cout], 0.2);
            let x = r(&[b, cin, h, w], 1.0);
            for band_floats in [1, mid * 3 * w * 2, BAND_FLOATS] {
                let blk = BandedMbConv {
                    expand: (e != 1).then_some(ConvRef::new(&ew, &eb)),
                    depthwise: ConvRef::new(&dww, &dwb),
                    project: ConvRef::new(&pw, &pb),
                    stride: s,
                    residual: s == 1 && cin == cout,
                    band_floats,
                };
                let want = layer_by_layer(&x, &blk);
                let got = blk.forward(&x).unwrap();
                assert_eq!(got.dims(), want.dims());
                let diff = max_abs_diff(&got, &want);
                assert!(
                    diff < 1e-4,
                    "case {:?} budget {band_floats}: max diff {diff}",
                    (b, cin, e, cout, k, s, h, w)
                );
            }
        }
    }

    #[test]
    fn mismatched_weights_are_an_error() {
        let dev = Device::Cpu;
        let z = |shape: &[usize]| Tensor::zeros(shape, DType::F32, &dev).unwrap();
        let (dww, dwb, pw, pb) = (z(&[8, 1, 3, 3]), z(&[8]), z(&[4, 8, 1, 1]), z(&[4]));
        let blk = BandedMbConv {
            expand: None,
            depthwise: ConvRef::new(&dww, &dwb),
            project: ConvRef::new(&pw, &pb),
            stride: 1,
            residual: false,
            band_floats: BAND_FLOATS,
        };
        // 6 input channels cannot feed an 8-channel depthwise without an expansion.
        assert!(blk.forward(&z(&[1, 6, 5, 5])).is_err());
        assert!(blk.forward(&z(&[1, 8, 5, 5])).is_ok());
    }
}
