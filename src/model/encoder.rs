//! Patch-image correlation encoder (paper III-B). One layer per pyramid level, visited fine -> coarse:
//! like the paper's layers, which follow the Swin stages, so the object tokens finish at the most
//! semantic level (`z_O = z_O^L`) and the decoder then walks back coarse -> fine.
//!
//! Layer i, with post-norm residuals:
//! 1. eq. 1, image queries patch:   `z_I = LN(z_I + CA(z_I, z_P))`
//! 2. eq. 2, patch queries image:   `z_P = LN(z_P + CA(z_P, z_I))`, then an FFN
//! 3. intermediate self-attention: a Swin window block on `z_I` (shifted on odd layers)
//! 4. eq. 3, objects query image:   `z_O = LN(z_O + CA(z_O, z_I))`
//! 5. object self-attention, FFN.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::model::attention::{AttentionBlock, FeedForward, KeysValues};
use crate::model::swin::{WindowBlock, WindowBlockConfig};

/// Sizes of one encoder layer.
#[derive(Clone, Copy, Debug)]
pub struct EncoderLayerConfig {
    pub dim: usize,
    pub heads: usize,
    pub ffn_dim: usize,
    pub window: usize,
    pub shift: bool,
    pub mlp_ratio: f32,
}

/// Image tokens of one pyramid level with their grid and position embedding.
#[derive(Clone, Debug)]
pub struct ImageLevel {
    /// `[B, h*w, d]`, row-major.
    pub tokens: Tensor,
    pub h: usize,
    pub w: usize,
    /// `[h*w, d]`: sine encoding plus the level embedding.
    pub pos: Tensor,
}

/// What flows between encoder layers.
#[derive(Clone, Debug)]
pub struct EncoderState {
    /// Pyramid, finest first.
    pub image: Vec<ImageLevel>,
    /// Patch tokens per level `[B, T_l, d]`.
    pub patch: Vec<Tensor>,
    /// Object tokens `[B, K, d]` and their position embedding `[K, d]`.
    pub objects: Tensor,
    pub query_pos: Tensor,
}

#[derive(Clone, Debug)]
pub struct EncoderLayer {
    image_from_patch: AttentionBlock,
    patch_from_image: AttentionBlock,
    patch_ffn: FeedForward,
    window: WindowBlock,
    objects_from_image: AttentionBlock,
    objects_self: AttentionBlock,
    objects_ffn: FeedForward,
}

impl EncoderLayer {
    pub fn new(vb: VarBuilder, cfg: EncoderLayerConfig) -> Result<Self> {
        let (d, h) = (cfg.dim, cfg.heads);
        Ok(Self {
            image_from_patch: AttentionBlock::new(vb.pp("image_from_patch"), d, h)?,
            patch_from_image: AttentionBlock::new(vb.pp("patch_from_image"), d, h)?,
            patch_ffn: FeedForward::new(vb.pp("patch_ffn"), d, cfg.ffn_dim)?,
            window: WindowBlock::new(
                vb.pp("window"),
                WindowBlockConfig {
                    dim: d,
                    heads: h,
                    window: cfg.window,
                    shift: cfg.shift,
                    mlp_ratio: cfg.mlp_ratio,
                },
            )?,
            objects_from_image: AttentionBlock::new(vb.pp("objects_from_image"), d, h)?,
            objects_self: AttentionBlock::new(vb.pp("objects_self"), d, h)?,
            objects_ffn: FeedForward::new(vb.pp("objects_ffn"), d, cfg.ffn_dim)?,
        })
    }

    /// Steps 1-3: the new image and patch tokens of this level (they do not read the objects), and
    /// the keys and values step 4 reads from the new image tokens.
    pub fn update_image(&self, image: &ImageLevel, patch: &Tensor) -> Result<ImageUpdate> {
        let pos = Some(&image.pos);
        // eq. 1: highlight image regions that look like the patch.
        let z_i = self
            .image_from_patch
            .forward(&image.tokens, patch, pos, None)?;
        // eq. 2: augment the patch with in-scene appearance.
        let z_p = self.patch_from_image.forward(patch, &z_i, None, pos)?;
        let z_p = self.patch_ffn.forward(&z_p)?;
        // Intermediate (shifted-)window self-attention over the image.
        let (b, n, d) = z_i.dims3()?;
        let z_i = self
            .window
            .forward(&z_i.reshape((b, image.h, image.w, d))?)?
            .reshape((b, n, d))?;
        let objects_kv = self.objects_from_image.keys_values(&z_i, pos)?;
        Ok(ImageUpdate {
            image: z_i,
            patch: z_p,
            objects_kv,
        })
    }

    /// Steps 4-5: eq. 3 on the updated image tokens (their keys and values), then object
    /// self-attention and FFN.
    pub fn update_objects(
        &self,
        objects: &Tensor,
        image_kv: &KeysValues,
        query_pos: &Tensor,
    ) -> Result<Tensor> {
        let z_o = self
            .objects_from_image
            .forward_kv(objects, Some(query_pos), image_kv)?;
        let z_o = self.objects_self.forward_self(&z_o, Some(query_pos))?;
        self.objects_ffn.forward(&z_o)
    }
}

/// Steps 1-3 of one level: new image and patch tokens, and eq. 3's keys and values.
pub struct ImageUpdate {
    pub image: Tensor,
    pub patch: Tensor,
    pub objects_kv: KeysValues,
}

#[derive(Clone, Debug)]
pub struct Encoder {
    layers: Vec<EncoderLayer>,
}

impl Encoder {
    /// One layer per level; `shifts[l]` says whether level l's window block uses shifted windows.
    pub fn new(vb: VarBuilder, shifts: &[bool], cfg: EncoderLayerConfig) -> Result<Self> {
        let layers = shifts
            .iter()
            .enumerate()
            .map(|(i, &shift)| EncoderLayer::new(vb.pp(i), EncoderLayerConfig { shift, ..cfg }))
            .collect::<Result<_>>()?;
        Ok(Self { layers })
    }

    /// Runs the layers fine -> coarse (level 0 first) and returns the calibrated state.
    pub fn forward(&self, mut state: EncoderState) -> Result<EncoderState> {
        if state.image.len() != self.layers.len() || state.patch.len() != self.layers.len() {
            candle_core::bail!(
                "encoder: {} image / {} patch levels for {} layers",
                state.image.len(),
                state.patch.len(),
                self.layers.len()
            );
        }
        // Steps 1-3 of a level read only that level, so they run for all levels at once: the finest
        // level (most tokens) on one side, the coarser ones on the other. At batch 1 a forward pass
        // keeps ~1.2 of 2 cores busy (many small ops); this overlaps them.
        let run = |range: std::ops::Range<usize>| -> Result<Vec<ImageUpdate>> {
            range
                .map(|l| self.layers[l].update_image(&state.image[l], &state.patch[l]))
                .collect()
        };
        let n = self.layers.len();
        let updates = if n > 1 {
            let (first, rest) = rayon::join(|| run(0..1), || run(1..n));
            let mut u = first?;
            u.extend(rest?);
            u
        } else {
            run(0..n)?
        };
        for (l, (layer, u)) in self.layers.iter().zip(updates).enumerate() {
            state.objects =
                layer.update_objects(&state.objects, &u.objects_kv, &state.query_pos)?;
            state.image[l].tokens = u.image;
            state.patch[l] = u.patch;
        }
        Ok(state)
    }
}
