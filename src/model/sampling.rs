//! Bilinear sampling of feature maps at fractional points (candle has no `grid_sample`), and bilinear
//! resizing of whole maps. Both are built from differentiable ops (index_select, mul, add, matmul) so
//! gradients reach the values and, for sampling, the point coordinates through the bilinear weights.

use candle_core::{DType, Device, Result, Tensor};

/// Samples `value` at `points` like `grid_sample(mode=bilinear, padding_mode=zeros,
/// align_corners=False)`.
///
/// - `value`: `[B, H*W, C]` (row-major tokens) or `[B, C, H, W]`;
/// - `points`: `[B, Q, 2]`, normalised `(x, y)` with 0 and 1 the outer edges of the map.
///
/// Returns `[B, Q, C]`; corners outside the map contribute zero.
pub fn bilinear_sample(value: &Tensor, h: usize, w: usize, points: &Tensor) -> Result<Tensor> {
    // Nothing to differentiate (serving, or detached inputs in training): one plain loop instead of
    // a dozen tensor ops, whose [B, Q, 4, C] gather and middle-axis sum dominated the refinement head.
    if plain_path(value, points) {
        let b = value.dim(0)?;
        return bilinear_sample_plain(value, h, w, points, &(0..b).collect::<Vec<_>>());
    }
    let shape = SampleShape::of(value, h, w, points, None)?;
    let value = match shape.channels_first {
        false => value.clone(),
        true => value.flatten_from(2)?.transpose(1, 2)?,
    };
    let (b, n, c, q) = (shape.b, h * w, shape.c, shape.q);
    let points = points.to_dtype(value.dtype())?;
    // Pixel-centre coordinates (align_corners = False).
    let x = ((points.narrow(2, 0, 1)?.squeeze(2)? * w as f64)? - 0.5)?;
    let y = ((points.narrow(2, 1, 1)?.squeeze(2)? * h as f64)? - 0.5)?;
    // Corner positions carry no gradient; the fractional parts do.
    let x0 = x.detach().floor()?;
    let y0 = y.detach().floor()?;
    let fx = (&x - &x0)?;
    let fy = (&y - &y0)?;
    let x1 = (&x0 + 1.0)?;
    let y1 = (&y0 + 1.0)?;
    let gx = fx.affine(-1.0, 1.0)?;
    let gy = fy.affine(-1.0, 1.0)?;
    let corners = [
        (&x0, &y0, (&gx * &gy)?),
        (&x1, &y0, (&fx * &gy)?),
        (&x0, &y1, (&gx * &fy)?),
        (&x1, &y1, (&fx * &fy)?),
    ];
    let mut idx = Vec::with_capacity(4);
    let mut wts = Vec::with_capacity(4);
    for (cx, cy, wt) in corners {
        let inside = cx
            .ge(0.0)?
            .to_dtype(DType::F32)?
            .mul(&cx.le((w - 1) as f64)?.to_dtype(DType::F32)?)?
            .mul(&cy.ge(0.0)?.to_dtype(DType::F32)?)?
            .mul(&cy.le((h - 1) as f64)?.to_dtype(DType::F32)?)?
            .to_dtype(wt.dtype())?;
        wts.push((wt * inside)?);
        let flat =
            ((cy.clamp(0.0, (h - 1) as f64)? * w as f64)? + cx.clamp(0.0, (w - 1) as f64)?)?;
        idx.push(flat.to_dtype(DType::U32)?);
    }
    // [B, Q, 4] row indices into the flattened [B*N, C] value, batch offsets added in u32.
    let offsets = Tensor::arange(0u32, b as u32, value.device())?
        .affine(n as f64, 0.0)?
        .reshape((b, 1, 1))?;
    let idx = Tensor::stack(&idx, 2)?
        .broadcast_add(&offsets)?
        .flatten_all()?;
    let wts = Tensor::stack(&wts, 2)?.unsqueeze(3)?; // [B, Q, 4, 1]
    let gathered = value
        .reshape((b * n, c))?
        .index_select(&idx, 0)?
        .reshape((b, q, 4, c))?;
    gathered.broadcast_mul(&wts)?.sum(2)
}

/// Sizes of a [`bilinear_sample`] call, checked.
struct SampleShape {
    b: usize,
    c: usize,
    q: usize,
    /// `[B, C, H, W]` rather than `[B, H*W, C]`.
    channels_first: bool,
}

impl SampleShape {
    /// `map_of`: which map each row of points reads (default: the same index).
    fn of(
        value: &Tensor,
        h: usize,
        w: usize,
        points: &Tensor,
        map_of: Option<&[usize]>,
    ) -> Result<Self> {
        let (b, c, channels_first) = match value.rank() {
            3 => {
                let (b, n, c) = value.dims3()?;
                if n != h * w {
                    candle_core::bail!("bilinear_sample: {n} tokens is not {h}x{w}");
                }
                (b, c, false)
            }
            4 => {
                let (b, c, vh, vw) = value.dims4()?;
                if (vh, vw) != (h, w) {
                    candle_core::bail!("bilinear_sample: map is {vh}x{vw}, told {h}x{w}");
                }
                (b, c, true)
            }
            r => candle_core::bail!("bilinear_sample: value must be rank 3 or 4, got {r}"),
        };
        let (pb, q, two) = points.dims3()?;
        let fits = match map_of {
            None => pb == b,
            Some(m) => m.len() == pb && m.iter().all(|&i| i < b),
        };
        if !fits || two != 2 {
            candle_core::bail!(
                "bilinear_sample: points {:?} do not match value {:?}",
                points.dims(),
                value.dims()
            );
        }
        Ok(Self {
            b,
            c,
            q,
            channels_first,
        })
    }
}

/// Whether a sampling call can take the plain loop: nothing to differentiate, f32 maps on the CPU.
fn plain_path(value: &Tensor, points: &Tensor) -> bool {
    !value.track_op()
        && !points.track_op()
        && value.device().is_cpu()
        && value.dtype() == DType::F32
}

/// [`bilinear_sample`] of maps shared by several items: row i of `points` `[B, Q, 2]` reads map
/// `map_of[i]` of `value` (`[S, ..]`), without copying a map per item. For maps that need no
/// gradient; others are gathered per item and sampled as usual.
pub fn bilinear_sample_shared(
    value: &Tensor,
    h: usize,
    w: usize,
    points: &Tensor,
    map_of: &[usize],
) -> Result<Tensor> {
    if plain_path(value, points) {
        return bilinear_sample_plain(value, h, w, points, map_of);
    }
    let idx: Vec<u32> = map_of.iter().map(|&i| i as u32).collect();
    let idx = Tensor::from_vec(idx, map_of.len(), value.device())?;
    bilinear_sample(&value.index_select(&idx, 0)?, h, w, points)
}

/// Runs `f` on the f32 contents of a CPU tensor (made contiguous f32 first if need be).
pub(crate) fn with_f32<R>(t: &Tensor, what: &str, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    let t = t.to_dtype(DType::F32)?.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        candle_core::Storage::Cpu(s) => Ok(f(crate::model::kernels::depthwise::f32_slice(
            s, layout, what,
        )?)),
        _ => candle_core::bail!("{what}: expected a CPU tensor"),
    }
}

/// [`bilinear_sample`] without autograd for f32 maps, same semantics (zero padding, align_corners =
/// False).
fn bilinear_sample_plain(
    value: &Tensor,
    h: usize,
    w: usize,
    points: &Tensor,
    map_of: &[usize],
) -> Result<Tensor> {
    let SampleShape {
        c,
        q,
        channels_first,
        ..
    } = SampleShape::of(value, h, w, points, Some(map_of))?;
    let b = map_of.len();
    // Offset of channel k at cell i: i * cell + k * chan.
    let (cell, chan) = if channels_first { (1, h * w) } else { (c, 1) };
    let pts = points
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let per_batch = h * w * c;
    let mut out = vec![0f32; b * q * c];
    with_f32(value, "bilinear_sample", |v| {
        use rayon::prelude::*;
        // Rows of Q * C per batch item; chunks of points keep the tasks coarse.
        let chunk = 256;
        out.par_chunks_mut(chunk * c)
            .enumerate()
            .for_each(|(ci, dst)| {
                for (j, o) in dst.chunks_mut(c).enumerate() {
                    let p = ci * chunk + j;
                    let bi = map_of[p / q];
                    let x = pts[2 * p] * w as f32 - 0.5;
                    let y = pts[2 * p + 1] * h as f32 - 0.5;
                    if !x.is_finite() || !y.is_finite() {
                        continue;
                    }
                    let (x0, y0) = (x.floor(), y.floor());
                    let (fx, fy) = (x - x0, y - y0);
                    let base = &v[bi * per_batch..(bi + 1) * per_batch];
                    for (dy, wy) in [(0.0, 1.0 - fy), (1.0, fy)] {
                        for (dx, wx) in [(0.0, 1.0 - fx), (1.0, fx)] {
                            let (cx, cy) = (x0 + dx, y0 + dy);
                            if cx < 0.0 || cy < 0.0 || cx > (w - 1) as f32 || cy > (h - 1) as f32 {
                                continue;
                            }
                            let i = cy as usize * w + cx as usize;
                            let wt = wx * wy;
                            for (k, o) in o.iter_mut().enumerate() {
                                *o += wt * base[i * cell + k * chan];
                            }
                        }
                    }
                }
            });
    })?;
    Tensor::from_vec(out, (b, q, c), value.device())
}

/// `[out, in]` matrix of 1-D bilinear interpolation weights, PyTorch `align_corners=False` semantics.
fn interpolation_matrix(input: usize, output: usize, device: &Device) -> Result<Tensor> {
    let mut m = vec![0f32; output * input];
    let scale = input as f64 / output as f64;
    for o in 0..output {
        let src = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
        let i0 = (src.floor() as usize).min(input - 1);
        let i1 = (i0 + 1).min(input - 1);
        let l1 = (src - i0 as f64) as f32;
        m[o * input + i0] += 1.0 - l1;
        m[o * input + i1] += l1;
    }
    Tensor::from_vec(m, (output, input), device)
}

/// Bilinear resize of `[B, C, h, w]` to `[B, C, out_h, out_w]` (like `F.interpolate(mode="bilinear",
/// align_corners=False)`), as two matmuls so it has a backward pass (candle's `upsample_bilinear2d`
/// does not).
pub fn resize_bilinear(x: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    if h == 0 || w == 0 {
        candle_core::bail!("resize_bilinear: empty input");
    }
    let aw = interpolation_matrix(w, out_w, x.device())?.to_dtype(x.dtype())?; // [out_w, w]
    let ah = interpolation_matrix(h, out_h, x.device())?.to_dtype(x.dtype())?; // [out_h, h]
    let t = x.reshape((b * c * h, w))?.matmul(&aw.t()?)?; // [B*C*h, out_w]
    let t = t.reshape((b * c, h, out_w))?;
    let ah = ah
        .unsqueeze(0)?
        .broadcast_as((b * c, out_h, h))?
        .contiguous()?;
    ah.matmul(&t)?.reshape((b, c, out_h, out_w))
}

/// `log(x / (1 - x))`, clamped so boxes at 0 or 1 stay finite (Deformable-DETR box refinement).
pub fn inverse_sigmoid(x: &Tensor) -> Result<Tensor> {
    let eps = 1e-5;
    let x = x.clamp(0.0, 1.0)?;
    let num = x.clamp(eps, 1.0)?;
    let den = x.affine(-1.0, 1.0)?.clamp(eps, 1.0)?;
    num.log()? - den.log()?
}
