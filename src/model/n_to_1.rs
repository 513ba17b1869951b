//! N-to-1 (paper eq. 6): fuse the token sets of N patches of one SKU into one. Start from the first
//! patch's tokens; each further patch j updates them by cross-attention `ẑ = LN(ẑ + CA(ẑ, z_P^j))`,
//! level by level. With N = 1 the first patch's tokens come back unchanged.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;

use crate::model::attention::AttentionBlock;

#[derive(Clone, Debug)]
pub struct NToOne {
    levels: Vec<AttentionBlock>,
}

impl NToOne {
    pub fn new(vb: VarBuilder, dim: usize, heads: usize, num_levels: usize) -> Result<Self> {
        let levels = (0..num_levels)
            .map(|l| AttentionBlock::new(vb.pp(l), dim, heads))
            .collect::<Result<_>>()?;
        Ok(Self { levels })
    }

    /// `patches[j][l]` is patch j's tokens at level l, `[T_l, d]`. Returns the fused `[T_l, d]` per level.
    pub fn forward(&self, patches: &[Vec<Tensor>]) -> Result<Vec<Tensor>> {
        let first = match patches.first() {
            Some(f) => f,
            None => candle_core::bail!("N-to-1 needs at least one patch"),
        };
        if first.len() != self.levels.len() {
            candle_core::bail!(
                "N-to-1: patch has {} levels, expected {}",
                first.len(),
                self.levels.len()
            );
        }
        // Levels are independent chains: run them side by side (each is many small ops).
        self.levels
            .par_iter()
            .enumerate()
            .map(|(l, block)| {
                let mut z = first[l].unsqueeze(0)?;
                for p in &patches[1..] {
                    let other = match p.get(l) {
                        Some(t) => t.unsqueeze(0)?,
                        None => candle_core::bail!("N-to-1: a patch lacks level {l}"),
                    };
                    z = block.forward(&z, &other, None, None)?;
                }
                z.squeeze(0)
            })
            .collect()
    }
}
