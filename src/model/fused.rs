//! LayerNorm, softmax (both over the last dimension) and bias addition as single graph nodes with
//! explicit backward passes, for training. candle's fused kernels for the first two have no backward,
//! and the composed forms put 2-9 nodes in the graph, each with its own backward, gradient buffer
//! and, for a broadcast, a slow strided reduction (docs/TRAINING.md, "Training ops with their own
//! backward"). f32 on the CPU only; anything else takes the composed path, which is also the
//! reference the tests check these against and what `SKUPATCH_REFERENCE_OPS=1` selects for a whole
//! process (to time one against the other).

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Device, Layout, Result, Shape, Tensor, D,
};
use rayon::prelude::*;

use crate::model::kernels::depthwise::f32_slice;
use crate::model::sampling::with_f32;

/// Elements handed to one rayon task at least: these ops do little work per element, so a task
/// must hold many to pay for itself.
const TASK_ELEMENTS: usize = 1 << 16;

/// Elements of one rayon task for rows of `d`: whole rows, at least [`TASK_ELEMENTS`].
fn task_len(d: usize) -> usize {
    TASK_ELEMENTS.div_ceil(d) * d
}

/// LayerNorm of `x` over its last dimension with `weight` and `bias` (`[d]`), differentiable in all
/// three.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    if !fused_applies(x) || weight.dtype() != DType::F32 || bias.dtype() != DType::F32 {
        return candle_nn::ops::layer_norm_slow(x, weight, bias, eps as f32);
    }
    x.contiguous()?.apply_op3_arc(
        &weight.contiguous()?,
        &bias.contiguous()?,
        std::sync::Arc::new(Box::new(LayerNormOp { eps: eps as f32 })),
    )
}

/// Softmax of `x` over its last dimension, differentiable.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if !fused_applies(x) {
        return candle_nn::ops::softmax(x, D::Minus1);
    }
    x.contiguous()?
        .apply_op1_arc(std::sync::Arc::new(Box::new(SoftmaxOp)))
}

/// `y + bias` over the rows of `y` (`[.., d]`, `bias` `[d]`), differentiable in both. candle's
/// broadcast add sums the bias gradient with a per-element index division; here it is a row sum.
pub fn add_bias(y: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if !fused_applies(y) || bias.dtype() != DType::F32 {
        return y.broadcast_add(bias);
    }
    y.contiguous()?.apply_op2_arc(
        &bias.contiguous()?,
        std::sync::Arc::new(Box::new(AddBiasOp)),
    )
}

/// Whether the single-node ops take `x`: f32 on the CPU, unless the reference ops are asked for.
pub(crate) fn fused_applies(x: &Tensor) -> bool {
    matches!(x.device(), Device::Cpu)
        && x.dtype() == DType::F32
        && x.rank() >= 1
        && !reference_ops()
}

/// `SKUPATCH_REFERENCE_OPS=1`: the composed ops everywhere, read once per process.
fn reference_ops() -> bool {
    static REFERENCE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *REFERENCE.get_or_init(|| std::env::var("SKUPATCH_REFERENCE_OPS").is_ok_and(|v| v == "1"))
}

fn last_dim(shape: &Shape) -> Result<usize> {
    match shape.dims().last() {
        Some(&d) if d > 0 => Ok(d),
        _ => candle_core::bail!("fused op on an empty last dimension {shape:?}"),
    }
}

/// A tensor from f32 data, outside the graph (gradients are leaves of the backward pass).
fn tensor_from(data: Vec<f32>, shape: &Shape) -> Result<Tensor> {
    Tensor::from_vec(data, shape.clone(), &Device::Cpu)
}

struct LayerNormOp {
    eps: f32,
}

/// Mean and reciprocal standard deviation of one row.
fn row_stats(row: &[f32], eps: f32) -> (f32, f32) {
    let d = row.len() as f32;
    let mean = row.iter().sum::<f32>() / d;
    let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d;
    (mean, 1.0 / (var + eps).sqrt())
}

impl LayerNormOp {
    /// dx, dw, db of rows of `d` (`x`, `g` `[rows, d]`, `w` `[d]`).
    fn backward(
        &self,
        xs: &[f32],
        w: &[f32],
        g: &[f32],
        d: usize,
    ) -> Result<(Vec<f32>, Vec<f32>, Vec<f32>)> {
        if w.len() != d || xs.len() != g.len() {
            candle_core::bail!(
                "layer norm backward: {} inputs, {} gradients, weight {}",
                xs.len(),
                g.len(),
                w.len()
            );
        }
        let mut dx = vec![0f32; xs.len()];
        // Per task: its rows' dx, and its partial sums of dw (g * xhat) and db (g).
        let partials: Vec<(Vec<f32>, Vec<f32>)> = dx
            .par_chunks_mut(task_len(d))
            .zip(xs.par_chunks(task_len(d)))
            .zip(g.par_chunks(task_len(d)))
            .map(|((dx, x), g)| {
                let mut dw = vec![0f32; d];
                let mut db = vec![0f32; d];
                let mut xhat = vec![0f32; d];
                for ((dx, row), g) in dx.chunks_mut(d).zip(x.chunks(d)).zip(g.chunks(d)) {
                    let (mean, rstd) = row_stats(row, self.eps);
                    let (mut mean_gh, mut mean_ghx) = (0f32, 0f32);
                    for i in 0..d {
                        xhat[i] = (row[i] - mean) * rstd;
                        let gh = g[i] * w[i];
                        mean_gh += gh;
                        mean_ghx += gh * xhat[i];
                        dw[i] += g[i] * xhat[i];
                        db[i] += g[i];
                    }
                    mean_gh /= d as f32;
                    mean_ghx /= d as f32;
                    for i in 0..d {
                        dx[i] = rstd * (g[i] * w[i] - mean_gh - xhat[i] * mean_ghx);
                    }
                }
                (dw, db)
            })
            .collect();
        let mut dw = vec![0f32; d];
        let mut db = vec![0f32; d];
        for (pw, pb) in &partials {
            for i in 0..d {
                dw[i] += pw[i];
                db[i] += pb[i];
            }
        }
        Ok((dx, dw, db))
    }
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "fused-layer-norm"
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
        let x = f32_slice(s1, l1, "layer norm input")?;
        let w = f32_slice(s2, l2, "layer norm weight")?;
        let b = f32_slice(s3, l3, "layer norm bias")?;
        let d = last_dim(l1.shape())?;
        if w.len() != d || b.len() != d {
            candle_core::bail!(
                "layer norm: weight {} / bias {} for rows of {d}",
                w.len(),
                b.len()
            );
        }
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(task_len(d))
            .zip(x.par_chunks(task_len(d)))
            .for_each(|(out, x)| {
                for (o, row) in out.chunks_mut(d).zip(x.chunks(d)) {
                    let (mean, rstd) = row_stats(row, self.eps);
                    for i in 0..d {
                        o[i] = (row[i] - mean) * rstd * w[i] + b[i];
                    }
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = last_dim(x.shape())?;
        let (dx, dw, db) = with_f32(x, "layer norm input", |xs| {
            with_f32(weight, "layer norm weight", |w| {
                with_f32(grad, "layer norm gradient", |g| self.backward(xs, w, g, d))?
            })?
        })??;
        let dx = x
            .track_op()
            .then(|| tensor_from(dx, x.shape()))
            .transpose()?;
        let dw = weight
            .track_op()
            .then(|| tensor_from(dw, weight.shape()))
            .transpose()?;
        let db = bias
            .track_op()
            .then(|| tensor_from(db, bias.shape()))
            .transpose()?;
        Ok((dx, dw, db))
    }
}

struct AddBiasOp;

impl CustomOp2 for AddBiasOp {
    fn name(&self) -> &'static str {
        "fused-add-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let y = f32_slice(s1, l1, "bias add input")?;
        let b = f32_slice(s2, l2, "bias")?;
        let d = last_dim(l1.shape())?;
        if b.len() != d {
            candle_core::bail!("bias add: bias of {} for rows of {d}", b.len());
        }
        // Written once: zeroing the buffer first would be a second pass over it.
        let mut out: Vec<f32> = Vec::with_capacity(y.len());
        out.spare_capacity_mut()[..y.len()]
            .par_chunks_mut(task_len(d))
            .zip(y.par_chunks(task_len(d)))
            .for_each(|(out, y)| {
                for (o, y) in out.chunks_mut(d).zip(y.chunks(d)) {
                    for i in 0..d {
                        o[i].write(y[i] + b[i]);
                    }
                }
            });
        // SAFETY: the chunks above cover all y.len() elements (the same length as `y`'s), each
        // written once.
        unsafe { out.set_len(y.len()) };
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        y: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dy = y.track_op().then(|| grad.detach());
        let db = if bias.track_op() {
            let d = last_dim(y.shape())?;
            let sums = with_f32(grad, "bias gradient", |g| column_sums(g, d))?;
            Some(tensor_from(sums, bias.shape())?)
        } else {
            None
        };
        Ok((dy, db))
    }
}

/// Sums of the columns of row-major `[rows, d]` data.
fn column_sums(data: &[f32], d: usize) -> Vec<f32> {
    let partials: Vec<Vec<f32>> = data
        .par_chunks(task_len(d))
        .map(|rows| {
            let mut acc = vec![0f32; d];
            for row in rows.chunks(d) {
                acc.iter_mut().zip(row).for_each(|(a, v)| *a += v);
            }
            acc
        })
        .collect();
    let mut sums = vec![0f32; d];
    for p in &partials {
        sums.iter_mut().zip(p).for_each(|(s, v)| *s += v);
    }
    sums
}

struct SoftmaxOp;

impl CustomOp1 for SoftmaxOp {
    fn name(&self) -> &'static str {
        "fused-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "softmax input")?;
        let d = last_dim(l.shape())?;
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(task_len(d))
            .zip(x.par_chunks(task_len(d)))
            .for_each(|(out, x)| {
                for (o, row) in out.chunks_mut(d).zip(x.chunks(d)) {
                    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    let mut sum = 0f32;
                    for (o, &v) in o.iter_mut().zip(row) {
                        *o = (v - max).exp();
                        sum += *o;
                    }
                    let inv = 1.0 / sum;
                    o.iter_mut().for_each(|o| *o *= inv);
                }
            });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        if !x.track_op() {
            return Ok(None);
        }
        let d = last_dim(x.shape())?;
        let dx = with_f32(res, "softmax output", |y| {
            with_f32(grad, "softmax gradient", |g| {
                let mut dx = vec![0f32; y.len()];
                dx.par_chunks_mut(task_len(d))
                    .zip(y.par_chunks(task_len(d)))
                    .zip(g.par_chunks(task_len(d)))
                    .for_each(|((dx, y), g)| {
                        for ((dx, y), g) in dx.chunks_mut(d).zip(y.chunks(d)).zip(g.chunks(d)) {
                            let dot: f32 = y.iter().zip(g).map(|(y, g)| y * g).sum();
                            for i in 0..d {
                                dx[i] = y[i] * (g[i] - dot);
                            }
                        }
                    });
                dx
            })
        })??;
        Ok(Some(tensor_from(dx, x.shape())?))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::model::kernels::depthwise::tests::max_abs_diff as max_diff;
    use candle_core::backprop::GradStore;
    use candle_core::Var;

    fn random(shape: &[usize], seed: u64) -> Tensor {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(-2.0..2.0)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    /// The gradients of `sum(y * up)`: what a loss with upstream gradient `up` gives `y`'s inputs.
    pub(crate) fn grads_of(y: Tensor, up: &Tensor) -> GradStore {
        (y * up).unwrap().sum_all().unwrap().backward().unwrap()
    }

    /// Forward values and the gradients of x, weight and bias against candle's composed LayerNorm, on
    /// a non-contiguous input with an uneven last dimension and more rows than one task holds.
    #[test]
    fn layer_norm_matches_the_composed_reference() {
        let x = Var::from_tensor(&random(&[700, 3, 130], 1).transpose(0, 1).unwrap()).unwrap();
        assert!(x.elem_count() > 2 * task_len(130));
        let w = Var::from_tensor(&random(&[130], 2)).unwrap();
        let b = Var::from_tensor(&random(&[130], 3)).unwrap();
        let up = random(&[3, 700, 130], 4);
        let fused = layer_norm(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-5).unwrap();
        let composed =
            candle_nn::ops::layer_norm_slow(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-5)
                .unwrap();
        assert!(max_diff(&fused, &composed) < 1e-4);
        let gf = grads_of(fused, &up);
        let gc = grads_of(composed, &up);
        for v in [&x, &w, &b] {
            let (f, c) = (gf.get(v).unwrap(), gc.get(v).unwrap());
            let scale = c
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(max_diff(f, c) < 1e-4 * scale.max(1.0), "{:?}", v.shape());
        }
    }

    /// A frozen weight and bias get no gradient; the input still does.
    #[test]
    fn layer_norm_leaves_frozen_parameters_alone() {
        let x = Var::from_tensor(&random(&[5, 8], 5)).unwrap();
        let (w, b) = (random(&[8], 6), random(&[8], 7));
        let y = layer_norm(x.as_tensor(), &w, &b, 1e-5).unwrap();
        let grads = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        assert!(grads.get(&w).is_none() && grads.get(&b).is_none());
        assert_eq!(grads.get(&x).unwrap().dims(), &[5, 8]);
    }

    #[test]
    fn softmax_matches_the_composed_reference() {
        let x = Var::from_tensor(&(random(&[70, 4, 33], 8) * 4.0).unwrap()).unwrap();
        let up = random(&[70, 4, 33], 9);
        let fused = softmax_last_dim(x.as_tensor()).unwrap();
        let composed = candle_nn::ops::softmax(x.as_tensor(), D::Minus1).unwrap();
        assert!(max_diff(&fused, &composed) < 1e-6);
        let rows = fused.sum(D::Minus1).unwrap();
        assert!(max_diff(&rows, &Tensor::ones_like(&rows).unwrap()) < 1e-5);
        let gf = grads_of(fused, &up);
        let gc = grads_of(composed, &up);
        assert!(max_diff(gf.get(&x).unwrap(), gc.get(&x).unwrap()) < 1e-5);
    }

    #[test]
    fn add_bias_matches_broadcast_add() {
        let y = Var::from_tensor(&random(&[3000, 2, 24], 11).transpose(0, 1).unwrap()).unwrap();
        // Several tasks, so their partial bias sums are merged.
        assert!(y.elem_count() > 2 * task_len(24));
        let b = Var::from_tensor(&random(&[24], 12)).unwrap();
        let up = random(&[2, 3000, 24], 13);
        let fused = add_bias(y.as_tensor(), b.as_tensor()).unwrap();
        let composed = y.as_tensor().broadcast_add(b.as_tensor()).unwrap();
        assert!(max_diff(&fused, &composed) < 1e-6);
        let gf = grads_of(fused, &up);
        let gc = grads_of(composed, &up);
        assert!(max_diff(gf.get(&y).unwrap(), gc.get(&y).unwrap()) < 1e-6);
        assert!(max_diff(gf.get(&b).unwrap(), gc.get(&b).unwrap()) < 1e-3);
    }

    /// Other dtypes take the composed path rather than failing.
    #[test]
    fn f64_inputs_take_the_composed_path() {
        let x = random(&[4, 6], 10).to_dtype(DType::F64).unwrap();
        let w = Tensor::ones(6, DType::F64, &Device::Cpu).unwrap();
        let b = Tensor::zeros(6, DType::F64, &Device::Cpu).unwrap();
        let y = layer_norm(&x, &w, &b, 1e-5).unwrap();
        let mean = y.mean_all().unwrap().to_scalar::<f64>().unwrap();
        assert!(mean.abs() < 1e-6);
        let s = softmax_last_dim(&x).unwrap().sum_all().unwrap();
        assert!((s.to_scalar::<f64>().unwrap() - 4.0).abs() < 1e-9);
    }
}
