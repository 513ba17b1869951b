//! The network's architecture: what the weights mean (sizes, which optional parts exist). Presets `cpu`
//! (EfficientNet-Lite0 trunk, what we train and ship) and `swin-t` (the paper's), plus `tiny` for
//! tests. How a loaded network is run and its outputs scored (score rule, thresholds, how many masks
//! to refine) is the operating point, `inference::config`, kept out of here so that changing it
//! leaves the model id and every stored embedding as they are.

use serde::{Deserialize, Serialize};

use crate::model::dct::MaskCodecConfig;
use crate::model::mask_refine::MaskRefineConfig;
use crate::model::swin::SwinConfig;

/// Which trunk tokenizes images and patches.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(rename_all = "snake_case")]
pub enum BackboneKind {
    /// Pretrained, frozen EfficientNet-Lite0: strides 8/16/32, channels 40/112/320.
    EfficientNetLite0,
    /// Swin-T (paper): four stages at strides 4/8/16/32.
    SwinT(SwinConfig),
}

#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct ModelConfig {
    /// Preset name; the model id starts with it.
    pub preset: String,
    pub backbone: BackboneKind,
    /// When false the trunk output is detached (no gradients into it).
    pub train_backbone: bool,
    /// Token dimension d.
    pub d_model: usize,
    pub heads: usize,
    pub ffn_dim: usize,
    /// How many of the trunk's last (coarsest) levels feed the pyramid.
    pub trunk_levels: usize,
    /// Pyramid levels L: the trunk's last levels, plus stride-2 3x3 conv levels when it has fewer.
    pub num_levels: usize,
    /// Object queries K.
    pub num_queries: usize,
    /// Window of the encoder's intermediate (Swin) self-attention.
    pub window: usize,
    /// Sampled points D per query and head in deformable attention (eq. 5).
    pub deform_points: usize,
    /// Decoder layers: a multiple of `num_levels`; they visit levels coarse to fine.
    pub decoder_layers: usize,
    /// Fixed input canvas `[W, H]` in pixels.
    pub canvas: [u32; 2],
    /// Patches are letterboxed to `patch_size` x `patch_size`.
    pub patch_size: u32,
    /// Most patch tokens per level after average pooling.
    pub patch_tokens: usize,
    /// Hidden layers of the window-attention MLP, relative to d.
    pub mlp_ratio: f32,
    pub mask: MaskCodecConfig,
    /// Two-stage query selection (`model::proposals`): the decoder starts from the top-K scored encoder
    /// tokens instead of learned, image-independent queries. Absent in older checkpoints: off.
    #[serde(default)]
    pub two_stage: bool,
    /// Patch-similarity prior (`model::similarity`) on the image tokens before the encoder. Absent in
    /// older checkpoints: off.
    #[serde(default)]
    pub similarity_prior: bool,
    /// Colour tokens (`model::colour`): pooled RGB statistics added to every level's tokens. Absent in
    /// older checkpoints: off.
    #[serde(default)]
    pub colour_tokens: bool,
    /// Colour match (`model::colour_match`): each image token's colour against the union palette of
    /// the SKU's patches. Absent in older checkpoints: off.
    #[serde(default)]
    pub colour_match: bool,
    /// Mask refinement head (`model::mask_refine`) on the top-scored queries. Absent in older
    /// checkpoints: off (masks come from the DCT head alone).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask_refine: Option<MaskRefineConfig>,
}

impl ModelConfig {
    /// The CPU preset: frozen EfficientNet-Lite0 at 384x384, d = 128, K = 50, what the recipe's early
    /// stages train (the shipped checkpoint's own config carries its later 512x384 canvas). Levels at
    /// strides 16, 32 (trunk) and 64 (extra conv): a stride-8 level made a training step several times
    /// slower on 2 cores (docs/TRAINING.md), and box-relative DCT masks keep their detail without it.
    pub fn cpu() -> Self {
        Self {
            preset: "cpu".into(),
            backbone: BackboneKind::EfficientNetLite0,
            train_backbone: false,
            d_model: 128,
            heads: 4,
            ffn_dim: 256,
            trunk_levels: 2,
            num_levels: 3,
            num_queries: 50,
            window: 8,
            deform_points: 4,
            decoder_layers: 3,
            canvas: [384, 384],
            patch_size: 128,
            patch_tokens: 64,
            mlp_ratio: 2.0,
            mask: MaskCodecConfig::default(),
            two_stage: true,
            similarity_prior: true,
            colour_tokens: true,
            colour_match: true,
            mask_refine: None,
        }
    }

    /// The paper's configuration: Swin-T trunk, d = 256, K = 200, window 7.
    pub fn swin_t() -> Self {
        Self {
            preset: "swin-t".into(),
            backbone: BackboneKind::SwinT(SwinConfig::tiny()),
            train_backbone: true,
            d_model: 256,
            heads: 8,
            ffn_dim: 1024,
            trunk_levels: 3,
            num_levels: 4,
            num_queries: 200,
            window: 7,
            deform_points: 4,
            decoder_layers: 4,
            canvas: [800, 800],
            patch_size: 128,
            patch_tokens: 64,
            mlp_ratio: 4.0,
            mask: MaskCodecConfig::default(),
            two_stage: true,
            similarity_prior: true,
            colour_tokens: true,
            colour_match: true,
            mask_refine: None,
        }
    }

    /// Small numbers for unit tests (pair it with a stand-in backbone).
    pub fn tiny() -> Self {
        Self {
            preset: "tiny".into(),
            d_model: 32,
            heads: 4,
            ffn_dim: 64,
            num_queries: 10,
            window: 4,
            deform_points: 4,
            canvas: [64, 64],
            patch_size: 32,
            patch_tokens: 4,
            // Every code path: three trunk levels, an extra conv level, four decoder layers (more
            // extra levels would shrink to 1x1, where attention over one key has no q/k gradient).
            trunk_levels: 3,
            num_levels: 4,
            decoder_layers: 4,
            ..Self::cpu()
        }
    }

    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "cpu" => Some(Self::cpu()),
            "swin-t" | "swin_t" => Some(Self::swin_t()),
            "tiny" => Some(Self::tiny()),
            _ => None,
        }
    }

    /// Checks the numbers fit together; `SkuPatchNet::new` calls it.
    pub fn validate(&self) -> Result<(), String> {
        let d = self.d_model;
        if self.heads == 0 || !d.is_multiple_of(self.heads) {
            return Err(format!(
                "d_model {d} is not a multiple of heads {}",
                self.heads
            ));
        }
        if !d.is_multiple_of(4) {
            return Err(format!(
                "d_model {d} must be a multiple of 4 (2-D sine encoding)"
            ));
        }
        if self.num_levels == 0
            || self.decoder_layers == 0
            || !self.decoder_layers.is_multiple_of(self.num_levels)
        {
            return Err(format!(
                "decoder_layers {} must be a positive multiple of num_levels {}",
                self.decoder_layers, self.num_levels
            ));
        }
        if self.trunk_levels == 0 || self.trunk_levels > self.num_levels {
            return Err(format!(
                "trunk_levels {} must be in 1..=num_levels {}",
                self.trunk_levels, self.num_levels
            ));
        }
        if self.num_queries == 0
            || self.deform_points == 0
            || self.patch_tokens == 0
            || self.window == 0
        {
            return Err(
                "num_queries, deform_points, patch_tokens and window must be positive".into(),
            );
        }
        if self.two_stage && !d.is_multiple_of(8) {
            return Err(format!(
                "two-stage selection needs d_model {d} to be a multiple of 8"
            ));
        }
        if self.train_backbone && self.backbone == BackboneKind::EfficientNetLite0 {
            // Its fused CPU kernels are forward-only (`model::depthwise`): training it would silently
            // leave it as loaded.
            return Err(
                "train_backbone: the EfficientNet-Lite0 trunk is frozen (forward-only kernels); set it false"
                    .into(),
            );
        }
        if self.canvas[0] == 0 || self.canvas[1] == 0 || self.patch_size == 0 {
            return Err("canvas and patch_size must be positive".into());
        }
        if let Some(r) = &self.mask_refine {
            r.validate()?;
            if r.palette && !self.colour_match {
                return Err(
                    "mask_refine.palette compares colours with the SKU palette: it needs colour_match"
                        .into(),
                );
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recipe_configs_parse_and_validate() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        let mut seen = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            let cfg: ModelConfig = serde_json::from_slice(&std::fs::read(&path).unwrap())
                .unwrap_or_else(|e| {
                    panic!("{}: {e}", path.display());
                });
            cfg.validate().unwrap();
            seen += 1;
        }
        assert!(seen >= 4, "{seen} configs in {}", dir.display());
        // Stage 9's head predates the palette inputs.
        let stage9: ModelConfig =
            serde_json::from_slice(&std::fs::read(dir.join("cpu_stage9.json")).unwrap()).unwrap();
        assert_eq!(stage9.mask_refine.map(|r| r.palette), Some(false));
    }

    #[test]
    fn presets_validate_and_a_trainable_lite0_trunk_is_refused() {
        for p in ["cpu", "swin-t", "tiny"] {
            ModelConfig::preset(p).unwrap().validate().unwrap();
        }
        let frozen_trunk = ModelConfig {
            train_backbone: true,
            ..ModelConfig::cpu()
        };
        assert!(frozen_trunk
            .validate()
            .unwrap_err()
            .contains("train_backbone"));
    }
}
