//! AdamW with learning-rate groups and saveable moments, global-norm gradient clipping, and the
//! warmup + cosine schedule. Our own rather than `candle_nn::AdamW` because that one keeps its moments
//! private, so a resumed run would restart them; here they go to `optimizer.safetensors`.

use std::collections::HashMap;

use anyhow::{ensure, Context, Result};
use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};
use serde::{Deserialize, Serialize};

/// Hyper-parameters shared by all groups.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-4,
        }
    }
}

/// Variables optimised with `lr * lr_mult` (e.g. the trunk at 0.1).
pub struct ParamGroup {
    pub name: String,
    pub lr_mult: f64,
    pub vars: Vec<(String, Var)>,
}

struct Param {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
    decay: bool,
}

struct Group {
    lr_mult: f64,
    params: Vec<Param>,
}

pub struct AdamW {
    cfg: AdamWConfig,
    groups: Vec<Group>,
    step_t: u64,
}

impl AdamW {
    pub fn new(groups: Vec<ParamGroup>, cfg: AdamWConfig) -> Result<Self> {
        let groups = groups
            .into_iter()
            .map(|g| {
                let params = g
                    .vars
                    .into_iter()
                    .map(|(name, var)| {
                        let m = var.as_tensor().zeros_like()?;
                        let v = var.as_tensor().zeros_like()?;
                        // No decay on biases and norm scales (rank 1), as is usual for transformers.
                        let decay = var.as_tensor().rank() > 1;
                        Ok(Param {
                            name,
                            var,
                            m,
                            v,
                            decay,
                        })
                    })
                    .collect::<Result<Vec<_>>>()?;
                Ok(Group {
                    lr_mult: g.lr_mult,
                    params,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg,
            groups,
            step_t: 0,
        })
    }

    pub fn num_params(&self) -> usize {
        self.groups
            .iter()
            .flat_map(|g| &g.params)
            .map(|p| p.var.as_tensor().elem_count())
            .sum()
    }

    /// Every optimised variable with its name.
    pub fn vars(&self) -> impl Iterator<Item = (&str, &Var)> {
        self.groups
            .iter()
            .flat_map(|g| g.params.iter().map(|p| (p.name.as_str(), &p.var)))
    }

    /// One update at base learning rate `lr`; gradients are multiplied by `grad_scale` (clipping).
    /// Variables without a gradient are left alone.
    pub fn step(&mut self, grads: &GradStore, lr: f64, grad_scale: f64) -> Result<()> {
        self.step_t += 1;
        let c = self.cfg;
        let t = self.step_t as i32;
        let bc1 = 1.0 - c.beta1.powi(t);
        let bc2 = 1.0 - c.beta2.powi(t);
        for g in &mut self.groups {
            let lr = lr * g.lr_mult;
            for p in &mut g.params {
                let Some(grad) = grads.get(p.var.as_tensor()) else {
                    continue;
                };
                let grad = if grad_scale != 1.0 {
                    (grad * grad_scale)?
                } else {
                    grad.clone()
                };
                // Detached: a moment that kept its op graph would chain every earlier step's tensors
                // behind it (RSS grew ~160 MB a step until the OOM killer stopped the run).
                let grad = grad.detach();
                p.m = ((&p.m * c.beta1)? + (&grad * (1.0 - c.beta1))?)?.detach();
                p.v = ((&p.v * c.beta2)? + (grad.sqr()? * (1.0 - c.beta2))?)?.detach();
                let denom = ((&p.v / bc2)?.sqrt()? + c.eps)?;
                let update = ((&p.m / bc1)? / denom)?;
                let theta = p.var.as_tensor();
                let theta = if p.decay {
                    (theta * (1.0 - lr * c.weight_decay))?
                } else {
                    theta.clone()
                };
                p.var.set(&(theta - (update * lr)?)?)?;
            }
        }
        Ok(())
    }

    /// Moments as named tensors (`m.<var>`, `v.<var>`, `step`), for `optimizer.safetensors`.
    pub fn state(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for p in self.groups.iter().flat_map(|g| &g.params) {
            out.insert(format!("m.{}", p.name), p.m.clone());
            out.insert(format!("v.{}", p.name), p.v.clone());
        }
        let dev = self
            .groups
            .iter()
            .flat_map(|g| &g.params)
            .next()
            .map(|p| p.var.device().clone());
        let dev = dev.unwrap_or(candle_core::Device::Cpu);
        out.insert("step".into(), Tensor::new(&[self.step_t as f32], &dev)?);
        Ok(out)
    }

    /// Restores what [`AdamW::state`] saved; every optimised variable must be present.
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>) -> Result<()> {
        for p in self.groups.iter_mut().flat_map(|g| &mut g.params) {
            let shape = p.var.as_tensor().shape().clone();
            for (key, slot) in [("m", &mut p.m), ("v", &mut p.v)] {
                let t = state
                    .get(&format!("{key}.{}", p.name))
                    .with_context(|| format!("optimizer state lacks {key}.{}", p.name))?;
                ensure!(
                    t.shape() == &shape,
                    "optimizer state {key}.{} has shape {:?}, var {:?}",
                    p.name,
                    t.shape(),
                    shape
                );
                *slot = t.to_dtype(p.var.dtype())?.to_device(p.var.device())?;
            }
        }
        let step = state.get("step").context("optimizer state lacks step")?;
        self.step_t = step.to_dtype(DType::F32)?.to_vec1::<f32>()?[0] as u64;
        Ok(())
    }
}

/// L2 norm of all gradients of `vars` together (missing gradients count as zero).
pub fn global_grad_norm<'a>(grads: &GradStore, vars: impl Iterator<Item = &'a Var>) -> Result<f64> {
    let mut sq = 0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq += g
                .sqr()?
                .sum_all()?
                .to_dtype(DType::F64)?
                .to_scalar::<f64>()?;
        }
    }
    Ok(sq.sqrt())
}

/// Factor that clips a gradient of norm `norm` to `max_norm` (1 when within, or clipping is off).
pub fn clip_factor(norm: f64, max_norm: f64) -> f64 {
    if max_norm > 0.0 && norm > max_norm {
        max_norm / (norm + 1e-6)
    } else {
        1.0
    }
}

/// Linear warmup to `base`, then cosine decay to `base * min_factor` at `total` steps.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct LrSchedule {
    pub base: f64,
    pub warmup: u64,
    pub total: u64,
    pub min_factor: f64,
}

impl LrSchedule {
    /// Learning rate for the update that makes step `step` (0-based) into `step + 1`.
    pub fn at(&self, step: u64) -> f64 {
        if self.warmup > 0 && step < self.warmup {
            return self.base * (step + 1) as f64 / self.warmup as f64;
        }
        let span = self.total.saturating_sub(self.warmup).max(1) as f64;
        let progress = ((step.saturating_sub(self.warmup)) as f64 / span).min(1.0);
        let cos = 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
        self.base * (self.min_factor + (1.0 - self.min_factor) * cos)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn schedule_shape() {
        let s = LrSchedule {
            base: 1e-4,
            warmup: 10,
            total: 110,
            min_factor: 0.1,
        };
        assert!((s.at(0) - 1e-5).abs() < 1e-12);
        assert!((s.at(9) - 1e-4).abs() < 1e-12);
        assert!((s.at(10) - 1e-4).abs() < 1e-12);
        assert!((s.at(60) - 0.55e-4).abs() < 1e-9);
        assert!((s.at(500) - 1e-5).abs() < 1e-12);
    }

    #[test]
    fn adamw_minimises_a_quadratic_and_round_trips_state() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::new(&[[3f32, -2.0]], &dev)?)?;
        let group = ParamGroup {
            name: "all".into(),
            lr_mult: 1.0,
            vars: vec![("x".into(), x.clone())],
        };
        let cfg = AdamWConfig {
            weight_decay: 0.0,
            ..Default::default()
        };
        let mut opt = AdamW::new(vec![group], cfg)?;
        for _ in 0..300 {
            let loss = x.as_tensor().sqr()?.sum_all()?;
            let grads = loss.backward()?;
            let n = global_grad_norm(&grads, opt.vars().map(|(_, v)| v))?;
            opt.step(&grads, 0.05, clip_factor(n, 1.0))?;
        }
        let v: Vec<f32> = x.as_tensor().flatten_all()?.to_vec1()?;
        assert!(v.iter().all(|e| e.abs() < 0.05), "{v:?}");
        let state = opt.state()?;
        let group = ParamGroup {
            name: "all".into(),
            lr_mult: 1.0,
            vars: vec![("x".into(), x.clone())],
        };
        let mut opt2 = AdamW::new(vec![group], cfg)?;
        opt2.load_state(&state)?;
        assert_eq!(opt2.step_t, 300);
        assert!(opt2.load_state(&HashMap::new()).is_err());
        Ok(())
    }

    #[test]
    fn clipping() {
        assert_eq!(clip_factor(0.5, 1.0), 1.0);
        assert!((clip_factor(4.0, 1.0) - 0.25).abs() < 1e-6);
        assert_eq!(clip_factor(4.0, 0.0), 1.0);
    }
}
