//! A linear layer (`weight` `[out, in]`, `bias` `[out]`, named like PyTorch's) on inputs of rank 2 or
//! more. The same ops as candle's `Linear` at inference; while training, the bias is added by
//! `fused::add_bias`, whose backward is a row sum instead of candle's broadcast reduction, and a
//! strided input is copied once rather than matmul'd against a broadcast weight (whose gradient
//! would be reduced the same slow way).

use candle_core::{Module, Result, Tensor};

use crate::model::fused;

#[derive(Clone, Debug)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self { weight, bias }
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// Whether a gradient can reach the weight or the bias (they are variables, or computed from
    /// them): serving's fast paths apply only when not.
    pub fn trainable(&self) -> bool {
        self.weight.track_op() || self.bias.as_ref().is_some_and(|b| b.track_op())
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Linear::forward(self, x)
    }
}

impl Linear {
    /// `x` `[.., in]` of any rank -> `[.., out]` (an inherent method, so callers need no trait import).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let Some((&k, lead)) = dims.split_last() else {
            candle_core::bail!("linear layer on a scalar");
        };
        // A reshape is a graph node whose backward copies the whole gradient: none for a matrix.
        let matrix = lead.len() == 1;
        let x = x.contiguous()?;
        let x = match matrix {
            true => x,
            false => x.reshape((lead.iter().product::<usize>(), k))?,
        };
        let y = x.matmul(&self.weight.t()?)?;
        let y = match &self.bias {
            None => y,
            Some(b) if y.track_op() || b.track_op() => fused::add_bias(&y, b)?,
            Some(b) => y.broadcast_add(b)?,
        };
        if matrix {
            return Ok(y);
        }
        let mut out = dims;
        *out.last_mut().expect("rank checked above") = y.dim(1)?;
        y.reshape(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::tests::grads_of;
    use crate::model::kernels::depthwise::tests::max_abs_diff as max_diff;
    use candle_core::{Device, Var};

    /// Values and gradients equal candle's `Linear` on a strided rank-3 input.
    #[test]
    fn matches_candles_linear() {
        let dev = Device::Cpu;
        let w = Var::randn(0f32, 1.0, (5, 7), &dev).unwrap();
        let b = Var::randn(0f32, 1.0, 5, &dev).unwrap();
        let x = Var::randn(0f32, 1.0, (7, 3, 4), &dev).unwrap();
        let xt = x.as_tensor().permute((1, 2, 0)).unwrap();
        let ours = Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone()));
        let theirs = candle_nn::Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone()));
        let (yo, yt) = (ours.forward(&xt).unwrap(), theirs.forward(&xt).unwrap());
        assert_eq!(yo.dims(), &[3, 4, 5]);
        assert!(max_diff(&yo, &yt) < 1e-5);
        let up = Tensor::randn(0f32, 1.0, (3, 4, 5), &dev).unwrap();
        let go = grads_of(yo, &up);
        let gt = grads_of(yt, &up);
        for v in [&w, &b, &x] {
            assert!(max_diff(go.get(v).unwrap(), gt.get(v).unwrap()) < 1e-4);
        }
    }
}
