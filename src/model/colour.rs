//! Colour tokens: the mean and spread of the input's RGB under each pyramid token, embedded and added to
//! the projected trunk tokens of scenes and patches alike.
//!
//! Why: recoloured look-alike SKUs (same artwork and shape, another hue) were the model's strongest
//! false positives: ImageNet features are largely hue-invariant at strides 16-64, and after projection
//! and layer norm little colour is left for the encoder to match. Pooling the raw pixels keeps it. The
//! output layer starts at zero, so a checkpoint trained without colour tokens starts unchanged.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::model::attention::{linear, linear_const};
use crate::model::linear::Linear;

/// Per token: mean R, G, B and their standard deviations.
const FEATURES: usize = 6;

#[derive(Clone, Debug)]
struct LevelColour {
    hidden: Linear,
    out: Linear,
}

#[derive(Clone, Debug)]
pub struct ColourTokens {
    levels: Vec<LevelColour>,
}

impl ColourTokens {
    pub fn new(vb: VarBuilder, dim: usize, levels: usize) -> Result<Self> {
        let levels = (0..levels)
            .map(|l| {
                let vb = vb.pp(l);
                Ok(LevelColour {
                    hidden: linear(vb.pp("hidden"), FEATURES, dim)?,
                    out: linear_const(vb.pp("out"), dim, dim, 0.0, 0.0)?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self { levels })
    }

    /// What the levels pool, built once per forward: the normalised input `x` `[B, 3, H, W]` and its
    /// square, `[B, 6, H, W]` (one pooling per level then gives means and mean squares).
    pub fn input(x: &Tensor) -> Result<Tensor> {
        Tensor::cat(&[x, &x.sqr()?], 1)
    }

    /// Colour statistics `[B, 6, h', w']` of [`ColourTokens::input`] over `stride` x `stride` cells
    /// (the grid the pooling gives; [`ColourTokens::add`] fits it to the level's).
    pub fn pool(input: &Tensor, stride: usize) -> Result<Tensor> {
        let pooled = cell_mean(input, stride)?;
        let mean = pooled.narrow(1, 0, 3)?;
        let sq = pooled.narrow(1, 3, 3)?;
        let std = ((sq - mean.sqr()?)?.relu()? + 1e-6)?.sqrt()?;
        Tensor::cat(&[mean, std], 1)
    }

    /// `map` `[B, d, h, w]` of level `l` plus the embedding of its colour statistics `pooled`
    /// ([`ColourTokens::pool`] at the level's stride).
    pub fn add(&self, l: usize, map: &Tensor, pooled: &Tensor) -> Result<Tensor> {
        let Some(lc) = self.levels.get(l) else {
            candle_core::bail!("colour tokens: no level {l}");
        };
        let (b, d, h, w) = map.dims4()?;
        let f = fit_grid(pooled, h, w)?
            .reshape((b, FEATURES, h * w))?
            .transpose(1, 2)?
            .contiguous()?;
        let e = lc.out.forward(&lc.hidden.forward(&f)?.relu()?)?;
        map + e.transpose(1, 2)?.reshape((b, d, h, w))?
    }
}

/// Mean of `t` `[B, C, H, W]` over `stride` x `stride` cells, `[B, C, H / stride, W / stride]` (floor).
/// A stride coarser than the input (a small patch's extra level) averages the whole input.
pub(crate) fn cell_mean(t: &Tensor, stride: usize) -> Result<Tensor> {
    let (_, _, ih, iw) = t.dims4()?;
    let k = (stride.min(ih).max(1), stride.min(iw).max(1));
    t.avg_pool2d_with_stride(k, k)
}

/// `[B, C, h', w']` cropped or edge-padded to `h` x `w`.
pub(crate) fn fit_grid(t: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    fit(&fit(t, 2, h)?, 3, w)
}

/// `t` with dimension `dim` cropped to `n` or padded by repeating its last entry.
fn fit(t: &Tensor, dim: usize, n: usize) -> Result<Tensor> {
    let have = t.dim(dim)?;
    if have >= n {
        t.narrow(dim, 0, n)
    } else if have == 0 {
        candle_core::bail!("colour tokens: input smaller than one cell")
    } else {
        t.pad_with_same(dim, 0, n - have)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn features_are_cell_mean_and_spread() -> Result<()> {
        let dev = Device::Cpu;
        // One 4x4 image, channel 0 = [0, 1] stripes, channels 1, 2 constant 0.5.
        let mut v = vec![0f32; 3 * 16];
        for i in 0..16 {
            v[i] = (i % 2) as f32;
            v[16 + i] = 0.5;
            v[32 + i] = 0.5;
        }
        let x = Tensor::from_vec(v, (1, 3, 4, 4), &dev)?;
        let input = ColourTokens::input(&x)?;
        let f: Vec<f32> = fit_grid(&ColourTokens::pool(&input, 4)?, 1, 1)?
            .flatten_all()?
            .to_vec1()?;
        let want = [0.5, 0.5, 0.5, 0.5, 0.0, 0.0];
        for (a, b) in f.iter().zip(want) {
            assert!((a - b).abs() < 2e-3, "{f:?}");
        }
        // A grid one cell larger than the pooled map is edge-padded.
        assert_eq!(
            fit_grid(&ColourTokens::pool(&input, 2)?, 3, 2)?.dims4()?,
            (1, 6, 3, 2)
        );
        Ok(())
    }

    #[test]
    fn zero_output_layer_leaves_the_map_unchanged() -> Result<()> {
        let dev = Device::Cpu;
        let vm = candle_nn::VarMap::new();
        let c = ColourTokens::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), 8, 1)?;
        let x = Tensor::randn(0f32, 1.0, (2, 3, 16, 16), &dev)?;
        let map = Tensor::randn(0f32, 1.0, (2, 8, 4, 4), &dev)?;
        let out = c.add(0, &map, &ColourTokens::pool(&ColourTokens::input(&x)?, 4)?)?;
        let diff: f32 = (out - &map)?.abs()?.max_all()?.to_scalar()?;
        assert_eq!(diff, 0.0);
        Ok(())
    }
}
