//! Patch-similarity prior: an explicit "how much does this image token look like the SKU" signal,
//! added to the image tokens before the patch-image correlation encoder.
//!
//! Why: eq. 1 (image tokens attend to patch tokens) normalises its weights with a softmax over the
//! patch tokens, so a token of a distractor receives a convex mix of patch values just like a token of
//! the target: the *size* of the match is lost. The first trained checkpoint scored distractor items
//! as high as target ones (its class loss stayed flat for 4,500 steps). Here every image token is
//! compared to every patch token by cosine similarity in a learned, shared space; per patch level the
//! max and the mean of those similarities go through a small MLP whose output layer starts at zero,
//! so a checkpoint trained without the prior starts from the same predictions when fine-tuned with it.
//!
//! Each image level is compared with the patch tokens of *every* level: a 128 px patch shows the item
//! about three times larger than a tote photo on the 384 px canvas, so the scene's stride-16 tokens
//! meet the patch's stride-32 tokens at a similar scale.

use candle_core::{Result, Tensor, D};
use candle_nn::VarBuilder;

use crate::model::attention::{linear, linear_const};
use crate::model::linear::Linear;

/// Width of the shared space in which similarities are measured.
pub const SIMILARITY_DIM: usize = 64;

#[derive(Clone, Debug)]
pub struct SimilarityPrior {
    proj: Linear,
    hidden: Linear,
    out: Linear,
    patch_levels: usize,
}

/// Unit-length rows (the epsilon keeps all-zero tokens finite).
fn l2_normalize(x: &Tensor) -> Result<Tensor> {
    let norm = (x.sqr()?.sum_keepdim(D::Minus1)? + 1e-6)?.sqrt()?;
    x.broadcast_div(&norm)
}

impl SimilarityPrior {
    pub fn new(vb: VarBuilder, dim: usize, patch_levels: usize) -> Result<Self> {
        Ok(Self {
            proj: linear(vb.pp("proj"), dim, SIMILARITY_DIM)?,
            hidden: linear(vb.pp("hidden"), 2 * patch_levels, dim)?,
            out: linear_const(vb.pp("out"), dim, dim, 0.0, 0.0)?,
            patch_levels,
        })
    }

    /// The patch tokens of each level (`patch[m]`: `[B, T_m, d]`) in the shared space, unit length and
    /// transposed (`[B, S, T_m]`): computed once per forward, shared by every image level.
    pub fn keys(&self, patch: &[Tensor]) -> Result<PatchKeys> {
        if patch.len() != self.patch_levels {
            candle_core::bail!(
                "similarity prior: {} patch levels, built for {}",
                patch.len(),
                self.patch_levels
            );
        }
        patch
            .iter()
            .map(|p| {
                l2_normalize(&self.proj.forward(p)?)?
                    .transpose(1, 2)?
                    .contiguous()
            })
            .collect::<Result<_>>()
            .map(PatchKeys)
    }

    /// Per-token features `[B, T, 2 * levels]`: max and mean cosine similarity of each image token
    /// `[B, T, d]` to the patch tokens of each level.
    pub fn features(&self, image: &Tensor, keys: &PatchKeys) -> Result<Tensor> {
        let q = l2_normalize(&self.proj.forward(image)?)?;
        let mut feats = Vec::with_capacity(2 * keys.0.len());
        for k in &keys.0 {
            let s = q.matmul(k)?;
            feats.push(s.max_keepdim(D::Minus1)?);
            feats.push(s.mean_keepdim(D::Minus1)?);
        }
        Tensor::cat(&feats, D::Minus1)
    }

    /// `image` tokens plus the prior's embedding of their similarity features.
    pub fn forward(&self, image: &Tensor, keys: &PatchKeys) -> Result<Tensor> {
        let f = self.features(image, keys)?;
        let delta = self.out.forward(&self.hidden.forward(&f)?.relu()?)?;
        image + delta
    }
}

/// See [`SimilarityPrior::keys`].
#[derive(Clone, Debug)]
pub struct PatchKeys(Vec<Tensor>);

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn features_peak_where_the_image_repeats_a_patch_token() -> Result<()> {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let prior = SimilarityPrior::new(vb, 16, 1)?;
        let patch = Tensor::randn(0f32, 1.0, (1, 5, 16), &dev)?;
        let other = Tensor::randn(0f32, 1.0, (1, 3, 16), &dev)?;
        // Tokens 0 and 2 copy patch tokens; 1, 3, 4 are unrelated.
        let image = Tensor::cat(
            &[
                patch.narrow(1, 0, 1)?,
                other.narrow(1, 0, 1)?,
                patch.narrow(1, 3, 1)?,
                other.narrow(1, 1, 2)?,
            ],
            1,
        )?;
        let keys = prior.keys(&[patch])?;
        let f: Vec<Vec<f32>> = prior.features(&image, &keys)?.squeeze(0)?.to_vec2()?;
        for t in [0, 2] {
            assert!((f[t][0] - 1.0).abs() < 1e-4, "token {t}: max {}", f[t][0]);
        }
        for t in [1, 3, 4] {
            assert!(f[t][0] < 0.999, "token {t}: max {}", f[t][0]);
            assert!(f[t][1] <= f[t][0]);
        }
        // The zero-initialised output layer leaves the tokens unchanged.
        let out = prior.forward(&image, &keys)?;
        let diff: f32 = (out - &image)?.abs()?.max_all()?.to_scalar()?;
        assert_eq!(diff, 0.0);
        // Keys of the wrong number of levels are refused.
        assert!(prior.keys(&[]).is_err());
        Ok(())
    }
}
