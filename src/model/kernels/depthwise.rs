//! Fast CPU convolution kernels for the frozen EfficientNet trunk: depthwise 2-D convolution
//! (groups == channels), 1x1 ("pointwise") convolution as a tiled matmul, and a dense k x k convolution
//! (the stem) as im2col + the same matmul; each with bias, residual and activation fused.
//!
//! candle's grouped `conv2d` runs one im2col + matmul per group, which for depthwise layers (hundreds of
//! groups of one channel) is very slow. Here each `[H, W]` plane is convolved directly: rayon over the
//! `B * C` planes, each padded and split into polyphase components so that all k * k taps are
//! unit-stride reads and the whole plane is one AVX2 multiply-add loop (see [`PlaneGeometry`]).
//!
//! Forward only, f32 on CPU: the CPU preset's trunk is frozen, so `bwd` returns an explicit error
//! instead of a silently wrong gradient.

use candle_core::backend::BackendStorage;
use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor,
};
use rayon::prelude::*;
use std::mem::MaybeUninit;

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
    fn apply(self, x: f32) -> f32 {
        match self {
            Activation::Identity => x,
            Activation::Relu6 => x.clamp(0.0, 6.0),
        }
    }
}

/// A plane's polyphase components, reused across planes by one worker ([`PlaneGeometry::components`]).
#[derive(Default)]
pub(crate) struct Polyphase {
    data: Vec<f32>,
    /// The (h, w, stride, padding) whose zero padding `data` holds.
    filled_for: Option<(usize, usize, usize, Padding)>,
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
    let op = DepthwiseOp {
        cfg: *cfg,
        simd: simd_available(),
    };
    op.apply(x, weight, bias)
}

/// 1x1 convolution as a matmul with a fused epilogue: `act(W x + bias + residual)`.
/// `x` `[B, Cin, H, W]`, `weight` `[Cout, Cin, 1, 1]` (or `[Cout, Cin]`), `bias` `[Cout]`, `residual`
/// `[B, Cout, H, W]`. The matmul runs in cache-sized output tiles (gemm, one tile per rayon task) and
/// each tile gets its bias/residual/activation while still in cache.
pub fn pointwise_conv2d(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    residual: Option<&Tensor>,
    activation: Activation,
) -> Result<Tensor> {
    let (b, cin, h, w) = x.dims4()?;
    let cout = weight.dim(0)?;
    if weight.elem_count() != cout * cin {
        candle_core::bail!(
            "pointwise weight {:?} does not match {cin} input channels",
            weight.dims()
        );
    }
    let weight = weight.reshape((cout, cin))?.contiguous()?;
    let bias = match bias {
        Some(t) => {
            let v = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            if v.len() != cout {
                candle_core::bail!("pointwise bias has {} values, expected {cout}", v.len());
            }
            Some(v)
        }
        None => None,
    };
    let op = PointwiseOp {
        bias,
        activation,
        simd: simd_available(),
    };
    let x = x.contiguous()?;
    match residual {
        Some(r) => {
            if r.dims() != [b, cout, h, w] {
                candle_core::bail!(
                    "pointwise residual {:?} must be [{b}, {cout}, {h}, {w}]",
                    r.dims()
                );
            }
            x.apply_op3_no_bwd(&weight, &r.contiguous()?, &op)
        }
        None => x.apply_op2_no_bwd(&weight, &op),
    }
}

/// Dense k x k convolution (groups = 1, e.g. the stem) as im2col + [`pointwise_conv2d`]: the im2col
/// rows are contiguous copies of (phase-de-interleaved) input rows. `weight` `[Cout, Cin, k, k]`.
pub fn dense_conv2d(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    cfg: &DepthwiseConfig,
) -> Result<Tensor> {
    let (cout, cin, kh, kw) = weight.dims4()?;
    if kh != kw || x.dim(1)? != cin {
        candle_core::bail!(
            "dense_conv2d: weight {:?} for input {:?}",
            weight.dims(),
            x.dims()
        );
    }
    let cols = x.contiguous()?.apply_op1_no_bwd(&Im2colOp {
        k: kh,
        stride: cfg.stride,
        pad: cfg.padding,
    })?;
    let w2 = weight.reshape((cout, cin * kh * kw))?;
    pointwise_conv2d(&cols, &w2, bias, None, cfg.activation)
}

/// `act(x + bias[c])` over `[B, C, H, W]` in one pass.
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
    x.contiguous()?.apply_op2_no_bwd(
        &bias,
        &BiasActOp {
            activation,
            simd: simd_available(),
        },
    )
}

/// AVX2 + FMA at run time (the std macro caches the CPUID answer).
pub(crate) fn simd_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

pub(crate) fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(d) => d.as_slice(),
        _ => candle_core::bail!("{what}: only f32 is supported, got {:?}", s.dtype()),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{what}: expected a contiguous tensor"),
    }
}

/// A fully written buffer as plain floats.
fn assume_init(v: Vec<MaybeUninit<f32>>) -> Vec<f32> {
    let mut v = std::mem::ManuallyDrop::new(v);
    // SAFETY: the caller wrote every element; MaybeUninit<f32> has f32's size and alignment.
    unsafe { Vec::from_raw_parts(v.as_mut_ptr().cast::<f32>(), v.len(), v.capacity()) }
}

/// A raw output pointer shared by rayon tasks that write disjoint tiles.
#[derive(Clone, Copy)]
pub(crate) struct SharedMut(pub(crate) *mut f32);
// SAFETY: every task writes a distinct region of the buffer, which outlives the parallel loop.
unsafe impl Send for SharedMut {}
unsafe impl Sync for SharedMut {}
impl SharedMut {
    /// A method (not field access) so closures capture the whole Sync wrapper.
    pub(crate) fn ptr(self) -> *mut f32 {
        self.0
    }
}

/// A row-major matrix view: its first element and its row stride (columns are adjacent).
#[derive(Clone, Copy)]
pub(crate) struct Rows<P> {
    ptr: P,
    stride: usize,
}

impl<P> Rows<P> {
    pub(crate) fn new(ptr: P, stride: usize) -> Self {
        Self { ptr, stride }
    }
}

/// `dst[m, n] = lhs[m, k] rhs[k, n]`, overwriting `dst` (never read, so it may be uninitialised), on
/// the calling thread: the callers parallelise over tiles or bands.
///
/// # Safety
/// Each view must be valid for its rows x columns at its stride, and `dst` must not overlap the inputs.
pub(crate) unsafe fn matmul_into(
    (m, n, k): (usize, usize, usize),
    dst: Rows<*mut f32>,
    lhs: Rows<*const f32>,
    rhs: Rows<*const f32>,
) {
    gemm::gemm(
        m,
        n,
        k,
        dst.ptr,
        1,
        dst.stride as isize,
        false,
        lhs.ptr,
        1,
        lhs.stride as isize,
        rhs.ptr,
        1,
        rhs.stride as isize,
        0.0,
        1.0,
        false,
        false,
        false,
        gemm::Parallelism::None,
    );
}

/// `o = act(o + bias + residual)`.
pub(crate) fn epilogue(
    o: &mut [f32],
    bias: f32,
    residual: Option<&[f32]>,
    act: Activation,
    simd: bool,
) {
    #[cfg(target_arch = "x86_64")]
    if simd {
        // SAFETY: AVX2/FMA presence checked by the caller (`simd_available`).
        unsafe { avx::epilogue(o, bias, residual, act == Activation::Relu6) };
        return;
    }
    let _ = simd;
    match residual {
        Some(r) => o
            .iter_mut()
            .zip(r)
            .for_each(|(o, &r)| *o = act.apply(*o + bias + r)),
        None => o.iter_mut().for_each(|o| *o = act.apply(*o + bias)),
    }
}

struct PointwiseOp {
    bias: Option<Vec<f32>>,
    activation: Activation,
    simd: bool,
}

/// Output tile budget in floats (256 KiB): stays in L2 for the epilogue.
const TILE_ELEMS: usize = 64 * 1024;
const TILE_MAX_COLS: usize = 1024;

impl PointwiseOp {
    fn run(
        &self,
        (s1, l1): (&CpuStorage, &Layout),
        (s2, l2): (&CpuStorage, &Layout),
        residual: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "pointwise input")?;
        let wt = f32_slice(s2, l2, "pointwise weight")?;
        let res = residual
            .map(|(s, l)| f32_slice(s, l, "pointwise residual"))
            .transpose()?;
        let (b, cin, h, w) = l1.shape().dims4()?;
        let (cout, wcin) = l2.shape().dims2()?;
        if wcin != cin {
            candle_core::bail!("pointwise weight [{cout}, {wcin}] for {cin} input channels");
        }
        let hw = h * w;
        let total = b * cout * hw;
        if res.is_some_and(|r| r.len() != total) {
            candle_core::bail!("pointwise residual has the wrong size");
        }
        if cin == 0 || total == 0 {
            // Empty sum: zeros, then the epilogue's bias, residual and activation.
            let mut out = vec![0f32; total];
            for (i, o) in out.chunks_exact_mut(hw.max(1)).enumerate() {
                let bias = self.bias.as_ref().map_or(0.0, |v| v[i % cout]);
                let r = res.map(|r| &r[i * hw..(i + 1) * hw]);
                epilogue(o, bias, r, self.activation, self.simd);
            }
            return Ok((CpuStorage::F32(out), Shape::from((b, cout, h, w))));
        }
        // Every element is written by gemm (read_dst false) before the epilogue reads it, so the
        // buffer is not zero-filled first (that memset was ~3 % of a forward pass in `perf`).
        let mut out: Vec<f32> = Vec::with_capacity(total);
        {
            let nt = hw.min(TILE_MAX_COLS);
            let mut mt = (TILE_ELEMS / nt).clamp(8, cout.max(8)).min(cout);
            let n_chunks = hw.div_ceil(nt);
            // Keep both cores busy on small maps (late stages): split the channels instead.
            if b * n_chunks * cout.div_ceil(mt) < 2 * rayon::current_num_threads() {
                let want = (2 * rayon::current_num_threads()).div_ceil(b * n_chunks);
                mt = cout.div_ceil(want).max(8).min(cout);
            }
            let m_chunks = cout.div_ceil(mt);
            let dst = SharedMut(out.as_mut_ptr());
            (0..b * m_chunks * n_chunks).into_par_iter().for_each(|t| {
                let bi = t / (m_chunks * n_chunks);
                let mi = (t / n_chunks) % m_chunks;
                let ni = t % n_chunks;
                let (m0, n0) = (mi * mt, ni * nt);
                let (m, n) = (mt.min(cout - m0), nt.min(hw - n0));
                let tile = bi * cout * hw + m0 * hw + n0;
                // SAFETY: tiles are disjoint and in bounds (m0 + m <= cout, n0 + n <= hw); strides
                // describe row-major [m, n] views with row stride hw (dst, rhs) and cin (lhs).
                unsafe {
                    let d = dst.ptr().add(tile);
                    matmul_into(
                        (m, n, cin),
                        Rows::new(d, hw),
                        Rows::new(wt.as_ptr().add(m0 * cin), cin),
                        Rows::new(x.as_ptr().add(bi * cin * hw + n0), hw),
                    );
                    for row in 0..m {
                        let o = std::slice::from_raw_parts_mut(d.add(row * hw), n);
                        let bias = self.bias.as_ref().map_or(0.0, |v| v[m0 + row]);
                        let r = res.map(|r| &r[tile + row * hw..tile + row * hw + n]);
                        epilogue(o, bias, r, self.activation, self.simd);
                    }
                }
            });
        }
        // SAFETY: the tiles cover [0, total) (every (batch, row tile, column tile)), each written in full.
        unsafe { out.set_len(total) };
        Ok((CpuStorage::F32(out), Shape::from((b, cout, h, w))))
    }
}

impl CustomOp2 for PointwiseOp {
    fn name(&self) -> &'static str {
        "pointwise-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.run((s1, l1), (s2, l2), None)
    }

    fn bwd(
        &self,
        _: &Tensor,
        _: &Tensor,
        _: &Tensor,
        _: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        candle_core::bail!("pointwise_conv2d has no backward pass: the CPU trunk is frozen")
    }
}

impl CustomOp3 for PointwiseOp {
    fn name(&self) -> &'static str {
        "pointwise-conv2d-residual"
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
        self.run((s1, l1), (s2, l2), Some((s3, l3)))
    }

    fn bwd(
        &self,
        _: &Tensor,
        _: &Tensor,
        _: &Tensor,
        _: &Tensor,
        _: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        candle_core::bail!("pointwise_conv2d has no backward pass: the CPU trunk is frozen")
    }
}

/// Geometry of one plane's convolution, shared by all planes of an op.
///
/// The padded plane is split into `stride * stride` polyphase components (component `(py, px)` holds
/// padded pixels `(s*i + py, s*j + px)`), all `[hc, wc]`. Then every tap `(ky, kx)` of a strided
/// convolution is a unit-stride read of one component, at a fixed offset, and with the rows laid end
/// to end a whole plane is one long vector loop: output `(oy, ox)` sits at `oy * wc + ox` of a
/// `[oh, wc]` scratch row set (the `wc - ow` extra columns per row are computed and dropped). No edge
/// cases remain, which matters for the small late-stage planes (12 x 12 at 384 px input).
pub(crate) struct PlaneGeometry {
    h: usize,
    w: usize,
    stride: usize,
    pad: Padding,
    pub(crate) oh: usize,
    pub(crate) ow: usize,
    hc: usize,
    wc: usize,
    /// Per tap `ky * k + kx`: offset of its first read in the component buffer.
    tap_offsets: Vec<usize>,
}

impl PlaneGeometry {
    pub(crate) fn new(h: usize, w: usize, k: usize, stride: usize, pad: Padding) -> Result<Self> {
        if stride == 0 || k == 0 {
            candle_core::bail!("convolution stride and kernel must be positive");
        }
        let (hp, wp) = (h + pad.top + pad.bottom, w + pad.left + pad.right);
        if hp < k || wp < k {
            candle_core::bail!("padded input {hp}x{wp} smaller than kernel {k}");
        }
        let s = stride;
        let (oh, ow) = ((hp - k) / s + 1, (wp - k) / s + 1);
        let (hc, wc) = (hp.div_ceil(s), wp.div_ceil(s));
        let tap_offsets = (0..k * k)
            .map(|t| {
                let (ky, kx) = (t / k, t % k);
                ((ky % s) * s + kx % s) * hc * wc + (ky / s) * wc + kx / s
            })
            .collect();
        Ok(Self {
            h,
            w,
            stride,
            pad,
            oh,
            ow,
            hc,
            wc,
            tap_offsets,
        })
    }

    /// Floats in the polyphase buffer of one plane.
    fn components_len(&self) -> usize {
        self.stride * self.stride * self.hc * self.wc
    }

    /// Fills `buf` with the zero-padded plane split into polyphase components; returns them.
    pub(crate) fn components<'b>(
        &self,
        plane: &[f32],
        buf: &'b mut Polyphase,
        simd: bool,
    ) -> &'b [f32] {
        let (s, w, hc, wc) = (self.stride, self.w, self.hc, self.wc);
        // The same geometry writes the same cells for every plane: the padding cells stay zero from
        // the first fill, so a buffer reused for this geometry is only overwritten. Another geometry
        // (a band with other padding rows, even of equal length) starts from zeros.
        let key = (self.h, w, s, self.pad);
        if buf.filled_for != Some(key) {
            buf.data.clear();
            buf.data.resize(self.components_len(), 0.0);
            buf.filled_for = Some(key);
        }
        let buf = &mut buf.data;
        for (y, row) in plane.chunks_exact(w).enumerate() {
            let yp = y + self.pad.top;
            let (py, i) = (yp % s, yp / s);
            let xp0 = self.pad.left;
            if s == 1 {
                buf[i * wc + xp0..i * wc + xp0 + w].copy_from_slice(row);
                continue;
            }
            // Column phases of this padded row: pixel x lands in component px = (x + left) % s.
            let comp = |px: usize| (py * s + px) * hc * wc + i * wc;
            #[cfg(target_arch = "x86_64")]
            if simd && s == 2 {
                // Even padded columns are the input columns with parity of `left`.
                let (e_off, o_off) = (
                    comp(xp0 % 2) + xp0 / 2,
                    comp((xp0 + 1) % 2) + xp0.div_ceil(2),
                );
                let (n_even, n_odd) = (w.div_ceil(2), w / 2);
                let (lo, hi) = buf.split_at_mut(e_off.max(o_off));
                let (even, odd) = if e_off < o_off {
                    (&mut lo[e_off..e_off + n_even], &mut hi[..n_odd])
                } else {
                    (&mut hi[..n_even], &mut lo[o_off..o_off + n_odd])
                };
                // SAFETY: AVX2 checked by the caller; even/odd hold ceil(w/2) / floor(w/2) floats.
                unsafe { avx::deinterleave2(row, even, odd) };
                continue;
            }
            let _ = simd;
            for (x, &v) in row.iter().enumerate() {
                let xp = x + xp0;
                buf[comp(xp % s) + xp / s] = v;
            }
        }
        buf
    }

    /// Depthwise: one plane's polyphase buffer into one `[oh, ow]` plane (`lin` is scratch).
    pub(crate) fn depthwise(
        &self,
        comps: &[f32],
        wk: &[f32],
        bias: f32,
        (act, simd): (Activation, bool),
        lin: &mut Vec<f32>,
        out: &mut [MaybeUninit<f32>],
    ) {
        let (wc, ow) = (self.wc, self.ow);
        let n = (self.oh - 1) * wc + ow;
        // dw_interior writes all n values.
        lin.resize(n, 0.0);
        // On the stack for kernels up to 7 x 7: late-stage planes are tiny (4 x 4 for a 128 px
        // patch) and a heap vector per plane showed in their timings.
        let mut stack = [std::ptr::null::<f32>(); 49];
        let heap: Vec<*const f32>;
        let ptrs: &[*const f32] = if self.tap_offsets.len() <= stack.len() {
            for (p, &o) in stack.iter_mut().zip(&self.tap_offsets) {
                *p = comps[o..].as_ptr();
            }
            &stack[..self.tap_offsets.len()]
        } else {
            heap = self
                .tap_offsets
                .iter()
                .map(|&o| comps[o..].as_ptr())
                .collect();
            &heap
        };
        dw_interior(lin, ptrs, wk, bias, act, simd);
        for (oy, orow) in out.chunks_exact_mut(ow).enumerate() {
            let src = &lin[oy * wc..oy * wc + ow];
            // SAFETY: `orow` and `src` both hold `ow` floats and do not overlap.
            unsafe {
                std::ptr::copy_nonoverlapping(src.as_ptr(), orow.as_mut_ptr().cast::<f32>(), ow)
            };
        }
    }

    /// im2col: `k * k` rows of `[oh, ow]` for one plane's polyphase buffer.
    fn im2col(&self, comps: &[f32], out: &mut [f32]) {
        let (wc, ow, n) = (self.wc, self.ow, self.oh * self.ow);
        for (t, &off) in self.tap_offsets.iter().enumerate() {
            let dst = &mut out[t * n..(t + 1) * n];
            for (oy, drow) in dst.chunks_exact_mut(ow).enumerate() {
                drow.copy_from_slice(&comps[off + oy * wc..off + oy * wc + ow]);
            }
        }
    }
}

/// `o[j] = act(bias + sum_t w[t] * ptrs[t][j])`; every `ptrs[t]` must be valid for `o.len()` reads.
fn dw_interior(
    o: &mut [f32],
    ptrs: &[*const f32],
    wts: &[f32],
    bias: f32,
    act: Activation,
    simd: bool,
) {
    #[cfg(target_arch = "x86_64")]
    if simd {
        // SAFETY: AVX2/FMA checked by the caller; pointer validity is this function's contract.
        unsafe { avx::dw_interior(o, ptrs, wts, bias, act == Activation::Relu6) };
        return;
    }
    let _ = simd;
    for (j, oj) in o.iter_mut().enumerate() {
        let mut acc = bias;
        for (p, &w) in ptrs.iter().zip(wts) {
            // SAFETY: see the function contract.
            acc += w * unsafe { *p.add(j) };
        }
        *oj = act.apply(acc);
    }
}

struct DepthwiseOp {
    cfg: DepthwiseConfig,
    simd: bool,
}

impl DepthwiseOp {
    fn apply(&self, x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
        let (_, c, _, _) = x.dims4()?;
        let bias = match bias {
            Some(b) => b.contiguous()?,
            None => Tensor::zeros(c, DType::F32, x.device())?,
        };
        x.contiguous()?
            .apply_op3_no_bwd(&weight.contiguous()?, &bias, self)
    }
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
        let geo = PlaneGeometry::new(h, w, k, self.cfg.stride, self.cfg.padding)?;
        let (oh, ow) = (geo.oh, geo.ow);
        // Every output plane is written in full by `depthwise`: no zero fill first.
        let mut out: Vec<MaybeUninit<f32>> = Vec::with_capacity(b * c * oh * ow);
        // SAFETY: MaybeUninit needs no initialisation.
        unsafe { out.set_len(b * c * oh * ow) };
        if h * w == 0 {
            out.fill(MaybeUninit::new(0.0));
        } else if !out.is_empty() {
            let (act, simd) = (self.cfg.activation, self.simd);
            out.par_chunks_mut(oh * ow).enumerate().for_each_init(
                || (Polyphase::default(), Vec::new()),
                |(buf, lin), (n, o)| {
                    let ch = n % c;
                    let comps = geo.components(&x[n * h * w..(n + 1) * h * w], buf, simd);
                    let wk = &wt[ch * k * k..(ch + 1) * k * k];
                    geo.depthwise(comps, wk, bias[ch], (act, simd), lin, o);
                },
            );
        }
        Ok((
            CpuStorage::F32(assume_init(out)),
            Shape::from((b, c, oh, ow)),
        ))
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

struct Im2colOp {
    k: usize,
    stride: usize,
    pad: Padding,
}

impl CustomOp1 for Im2colOp {
    fn name(&self) -> &'static str {
        "im2col"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "im2col input")?;
        let (b, c, h, w) = l.shape().dims4()?;
        let geo = PlaneGeometry::new(h, w, self.k, self.stride, self.pad)?;
        let (kk, n) = (self.k * self.k, geo.oh * geo.ow);
        let mut out = vec![0f32; b * c * kk * n];
        if !out.is_empty() && h * w > 0 {
            let simd = simd_available();
            out.par_chunks_mut(kk * n).enumerate().for_each_init(
                Polyphase::default,
                |buf, (p, o)| {
                    let comps = geo.components(&x[p * h * w..(p + 1) * h * w], buf, simd);
                    geo.im2col(comps, o);
                },
            );
        }
        Ok((
            CpuStorage::F32(out),
            Shape::from((b, c * kk, geo.oh, geo.ow)),
        ))
    }

    fn bwd(&self, _: &Tensor, _: &Tensor, _: &Tensor) -> Result<Option<Tensor>> {
        candle_core::bail!("dense_conv2d has no backward pass: the CPU trunk is frozen")
    }
}

struct BiasActOp {
    activation: Activation,
    simd: bool,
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
        let mut out = x.to_vec();
        if plane > 0 {
            let (act, simd) = (self.activation, self.simd);
            out.par_chunks_mut(plane)
                .enumerate()
                .for_each(|(n, o)| epilogue(o, bias[n % c], None, act, simd));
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

/// AVX2 + FMA inner loops. Explicit intrinsics because our crate builds at opt-level 1 in dev, where
/// LLVM does not auto-vectorise; intrinsics give the same code at any opt level.
#[cfg(target_arch = "x86_64")]
mod avx {
    use std::arch::x86_64::*;

    #[inline(always)]
    unsafe fn act(v: __m256, relu6: bool) -> __m256 {
        if relu6 {
            _mm256_min_ps(_mm256_max_ps(v, _mm256_setzero_ps()), _mm256_set1_ps(6.0))
        } else {
            v
        }
    }

    #[inline(always)]
    fn act1(v: f32, relu6: bool) -> f32 {
        if relu6 {
            v.clamp(0.0, 6.0)
        } else {
            v
        }
    }

    /// Caller guarantees AVX2/FMA and that every `ptrs[t]` is valid for `o.len()` reads.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn dw_interior(
        o: &mut [f32],
        ptrs: &[*const f32],
        wts: &[f32],
        bias: f32,
        relu6: bool,
    ) {
        let n = o.len();
        let op = o.as_mut_ptr();
        let taps = ptrs.len().min(wts.len());
        let b = _mm256_set1_ps(bias);
        let mut j = 0;
        // Four independent accumulators hide the FMA latency.
        while j + 32 <= n {
            let (mut a0, mut a1, mut a2, mut a3) = (b, b, b, b);
            for t in 0..taps {
                let wv = _mm256_set1_ps(*wts.get_unchecked(t));
                let p = ptrs.get_unchecked(t).add(j);
                a0 = _mm256_fmadd_ps(wv, _mm256_loadu_ps(p), a0);
                a1 = _mm256_fmadd_ps(wv, _mm256_loadu_ps(p.add(8)), a1);
                a2 = _mm256_fmadd_ps(wv, _mm256_loadu_ps(p.add(16)), a2);
                a3 = _mm256_fmadd_ps(wv, _mm256_loadu_ps(p.add(24)), a3);
            }
            _mm256_storeu_ps(op.add(j), act(a0, relu6));
            _mm256_storeu_ps(op.add(j + 8), act(a1, relu6));
            _mm256_storeu_ps(op.add(j + 16), act(a2, relu6));
            _mm256_storeu_ps(op.add(j + 24), act(a3, relu6));
            j += 32;
        }
        while j + 8 <= n {
            let mut a = b;
            for t in 0..taps {
                let wv = _mm256_set1_ps(*wts.get_unchecked(t));
                a = _mm256_fmadd_ps(wv, _mm256_loadu_ps(ptrs.get_unchecked(t).add(j)), a);
            }
            _mm256_storeu_ps(op.add(j), act(a, relu6));
            j += 8;
        }
        while j < n {
            let mut a = bias;
            for t in 0..taps {
                a += *wts.get_unchecked(t) * *ptrs.get_unchecked(t).add(j);
            }
            *op.add(j) = act1(a, relu6);
            j += 1;
        }
    }

    /// `o = act(o + bias + residual)`; caller guarantees AVX2.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn epilogue(o: &mut [f32], bias: f32, residual: Option<&[f32]>, relu6: bool) {
        let n = o.len();
        let op = o.as_mut_ptr();
        let b = _mm256_set1_ps(bias);
        let mut j = 0;
        match residual {
            Some(r) => {
                let n = n.min(r.len());
                let rp = r.as_ptr();
                while j + 8 <= n {
                    let v = _mm256_add_ps(
                        _mm256_add_ps(_mm256_loadu_ps(op.add(j)), b),
                        _mm256_loadu_ps(rp.add(j)),
                    );
                    _mm256_storeu_ps(op.add(j), act(v, relu6));
                    j += 8;
                }
                while j < n {
                    *op.add(j) = act1(*op.add(j) + bias + *rp.add(j), relu6);
                    j += 1;
                }
            }
            None => {
                while j + 8 <= n {
                    let v = _mm256_add_ps(_mm256_loadu_ps(op.add(j)), b);
                    _mm256_storeu_ps(op.add(j), act(v, relu6));
                    j += 8;
                }
                while j < n {
                    *op.add(j) = act1(*op.add(j) + bias, relu6);
                    j += 1;
                }
            }
        }
    }

    /// Splits a row into even and odd columns; caller guarantees AVX2,
    /// `even.len() >= ceil(w / 2)` and `odd.len() >= w / 2`.
    #[target_feature(enable = "avx2")]
    pub unsafe fn deinterleave2(src: &[f32], even: &mut [f32], odd: &mut [f32]) {
        let w = src.len();
        let (sp, ep, opp) = (src.as_ptr(), even.as_mut_ptr(), odd.as_mut_ptr());
        let mut i = 0; // output index; input index 2 * i
        while 2 * i + 16 <= w {
            let a = _mm256_loadu_ps(sp.add(2 * i));
            let b = _mm256_loadu_ps(sp.add(2 * i + 8));
            // Per 128-bit lane: (a0 a2 b0 b2); then reorder 64-bit pairs [0, 2, 1, 3].
            let e = _mm256_shuffle_ps::<0b10_00_10_00>(a, b);
            let od = _mm256_shuffle_ps::<0b11_01_11_01>(a, b);
            let e = _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(e)));
            let od = _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(od)));
            _mm256_storeu_ps(ep.add(i), e);
            _mm256_storeu_ps(opp.add(i), od);
            i += 8;
        }
        for ix in 2 * i..w {
            if ix % 2 == 0 {
                *ep.add(ix / 2) = *sp.add(ix);
            } else {
                *opp.add(ix / 2) = *sp.add(ix);
            }
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use candle_core::{Device, D};

    pub(crate) fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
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

    fn pad(x: &Tensor, p: Padding) -> Tensor {
        x.pad_with_zeros(2, p.top, p.bottom)
            .unwrap()
            .pad_with_zeros(3, p.left, p.right)
            .unwrap()
    }

    fn activate(y: Tensor, act: Activation) -> Tensor {
        match act {
            Activation::Identity => y,
            Activation::Relu6 => y.clamp(0f32, 6f32).unwrap(),
        }
    }

    /// candle's (grouped) conv2d, with asymmetric padding done by explicit zero padding.
    fn reference(
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        groups: usize,
        cfg: &DepthwiseConfig,
    ) -> Tensor {
        let y = pad(x, cfg.padding)
            .conv2d(w, 0, cfg.stride, 1, groups)
            .unwrap();
        let c = y.dim(1).unwrap();
        activate(
            y.broadcast_add(&b.reshape((1, c, 1, 1)).unwrap()).unwrap(),
            cfg.activation,
        )
    }

    const PADS: [Padding; 6] = [
        Padding {
            top: 0,
            bottom: 0,
            left: 0,
            right: 0,
        },
        Padding {
            top: 1,
            bottom: 1,
            left: 1,
            right: 1,
        },
        Padding {
            top: 2,
            bottom: 2,
            left: 2,
            right: 2,
        },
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

    /// Runs `check` for every (k, stride, padding, activation) that fits the input.
    fn for_each_case(h: usize, w: usize, mut check: impl FnMut(usize, DepthwiseConfig)) -> usize {
        let mut n = 0;
        for k in [3usize, 5] {
            for stride in [1usize, 2] {
                for padding in PADS {
                    if h + padding.top + padding.bottom < k || w + padding.left + padding.right < k
                    {
                        continue;
                    }
                    for activation in [Activation::Identity, Activation::Relu6] {
                        check(
                            k,
                            DepthwiseConfig {
                                stride,
                                padding,
                                activation,
                            },
                        );
                        n += 1;
                    }
                }
            }
        }
        n
    }

    #[test]
    fn depthwise_matches_grouped_conv2d() {
        let dev = Device::Cpu;
        let mut cases = 0;
        // Small planes (edge code only) and wide ones (the 32- and 8-wide vector loops + remainder).
        for &(b, c, h, w) in &[
            (2usize, 5usize, 13usize, 11usize),
            (1, 3, 8, 9),
            (1, 4, 5, 5),
            (2, 3, 9, 87),
        ] {
            let x = Tensor::randn(0f32, 1., (b, c, h, w), &dev).unwrap();
            let bias = Tensor::randn(0f32, 1., c, &dev).unwrap();
            cases += for_each_case(h, w, |k, cfg| {
                let wt = Tensor::randn(0f32, 1., (c, 1, k, k), &dev).unwrap();
                let want = reference(&x, &wt, &bias, c, &cfg);
                for simd in [simd_available(), false] {
                    let got = DepthwiseOp { cfg, simd }
                        .apply(&x, &wt, Some(&bias))
                        .unwrap();
                    assert_eq!(got.dims(), want.dims(), "{cfg:?} k={k}");
                    let d = max_abs_diff(&got, &want);
                    assert!(
                        d <= 1e-4,
                        "{cfg:?} k={k} simd={simd} shape {:?}: diff {d}",
                        x.dims()
                    );
                }
            });
        }
        assert!(cases > 150, "only {cases} cases ran");
    }

    #[test]
    fn dense_conv_matches_conv2d() {
        let dev = Device::Cpu;
        let mut cases = 0;
        for &(b, cin, h, w) in &[(2usize, 3usize, 11usize, 40usize), (1, 2, 6, 7)] {
            let x = Tensor::randn(0f32, 1., (b, cin, h, w), &dev).unwrap();
            let bias = Tensor::randn(0f32, 1., 4, &dev).unwrap();
            cases += for_each_case(h, w, |k, cfg| {
                let wt = Tensor::randn(0f32, 1., (4, cin, k, k), &dev).unwrap();
                let got = dense_conv2d(&x, &wt, Some(&bias), &cfg).unwrap();
                let want = reference(&x, &wt, &bias, 1, &cfg);
                assert_eq!(got.dims(), want.dims(), "{cfg:?} k={k}");
                let d = max_abs_diff(&got, &want);
                assert!(d <= 1e-4, "{cfg:?} k={k}: diff {d}");
            });
        }
        assert!(cases > 50);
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
        // 1x1 and 37x41 maps: one tile, and several column tiles with a ragged last one.
        for &(b, cin, cout, h, w) in &[
            (1usize, 7usize, 4usize, 6usize, 5usize),
            (3, 7, 4, 1, 1),
            (2, 24, 40, 37, 41),
        ] {
            let x = Tensor::randn(0f32, 1., (b, cin, h, w), &dev).unwrap();
            let wt = Tensor::randn(0f32, 1., (cout, cin, 1, 1), &dev).unwrap();
            let bias = Tensor::randn(0f32, 1., cout, &dev).unwrap();
            let res = Tensor::randn(0f32, 1., (b, cout, h, w), &dev).unwrap();
            let conv = x.conv2d(&wt, 0, 1, 1, 1).unwrap();
            let biased = conv
                .broadcast_add(&bias.reshape((1, cout, 1, 1)).unwrap())
                .unwrap();
            for act in [Activation::Identity, Activation::Relu6] {
                let got = pointwise_conv2d(&x, &wt, Some(&bias), None, act).unwrap();
                assert!(max_abs_diff(&got, &activate(biased.clone(), act)) <= 1e-4);
                let got = pointwise_conv2d(&x, &wt, Some(&bias), Some(&res), act).unwrap();
                assert!(max_abs_diff(&got, &activate((&biased + &res).unwrap(), act)) <= 1e-4);
            }
            let plain = pointwise_conv2d(&x, &wt, None, None, Activation::Identity).unwrap();
            assert!(max_abs_diff(&plain, &conv) <= 1e-4);
            let ba = bias_activation(&conv, Some(&bias), Activation::Relu6).unwrap();
            assert!(max_abs_diff(&ba, &activate(biased.clone(), Activation::Relu6)) <= 1e-5);
        }
    }

    /// A buffer reused for another geometry of the same length (a band padded below instead of
    /// above) holds exactly what a fresh buffer would: no stale pixels where the new padding is.
    #[test]
    fn reused_polyphase_buffer_follows_the_geometry() {
        let pad = |top, bottom| Padding {
            top,
            bottom,
            left: 1,
            right: 1,
        };
        let above = PlaneGeometry::new(4, 5, 3, 1, pad(1, 0)).unwrap();
        let below = PlaneGeometry::new(4, 5, 3, 1, pad(0, 1)).unwrap();
        assert_eq!(above.components_len(), below.components_len());
        let plane = vec![1f32; 20];
        let mut reused = Polyphase::default();
        above.components(&plane, &mut reused, false);
        let got = below.components(&plane, &mut reused, false).to_vec();
        let mut fresh = Polyphase::default();
        assert_eq!(got, below.components(&plane, &mut fresh, false));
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
        let pw = Tensor::zeros((5, 2, 1, 1), DType::F32, &dev).unwrap();
        assert!(pointwise_conv2d(&x, &pw, None, None, Activation::Identity).is_err());
        let pw = Tensor::zeros((5, 3, 1, 1), DType::F32, &dev).unwrap();
        let bad_res = Tensor::zeros((1, 4, 4, 4), DType::F32, &dev).unwrap();
        assert!(pointwise_conv2d(&x, &pw, None, Some(&bad_res), Activation::Identity).is_err());
        let zero_stride = DepthwiseConfig { stride: 0, ..cfg };
        assert!(depthwise_conv2d(
            &x,
            &Tensor::zeros((3, 1, 3, 3), DType::F32, &dev).unwrap(),
            None,
            &zero_stride
        )
        .is_err());
    }
}
