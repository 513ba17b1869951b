//! Network sizes: one config type, presets `cpu` (EfficientNet-Lite0 trunk, what we train and ship) and
//! `swin-t` (the paper's), plus `tiny` for tests. Same code path, different numbers.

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

/// How a detection's score is formed from the heads.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
#[value(rename_all = "snake_case")]
pub enum ScoreRule {
    /// The final decoder layer's class probability.
    Class,
    /// Geometric mean of that and the probability of the encoder proposal the query started from
    /// (two-stage models; others fall back to `Class`). The dense proposal head learns "this token
    /// is on the target SKU" far sooner than the set-matched class head: on `data/heldout` after 600
    /// steps it doubled mask mAP50 (easy, 5 patches, 40 images: 0.145 -> 0.283).
    #[default]
    ClassProposalMean,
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
    #[serde(default)]
    pub score: ScoreRule,
    /// Patch-similarity prior (`model::similarity`) on the image tokens before the encoder. Absent in
    /// older checkpoints: off.
    #[serde(default)]
    pub similarity_prior: bool,
    /// Two-stage selection skips a token whose proposal box overlaps a chosen one by more than this
    /// IoU (`ProposalHead::select`); 1 keeps plain top-K, what older checkpoints were trained with.
    #[serde(default = "no_selection_nms")]
    pub selection_nms: f32,
    /// Operating score threshold measured on held-out data (`eval --write-threshold`: best F1 at mask
    /// IoU 0.5 with the most patches evaluated). Scores are not probabilities a client can guess a cut
    /// for, so the service uses this when a request leaves `score_threshold` 0 and no
    /// `--default-score-threshold` is set.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score_threshold: Option<f32>,
    /// Soft-mask level at which a pixel is object, chosen for this checkpoint (stage 12: 0.45, its
    /// refinement head being a little shy at edges); `eval --write-threshold` stores the level it ran
    /// at. Absent: 0.5, what checkpoints before it were measured at.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask_threshold: Option<f32>,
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

/// Whether `t` lies in (0, 1], the range of score thresholds (0 would keep every query, above 1
/// nothing) and IoUs.
pub fn in_unit_interval(t: f32) -> bool {
    t > 0.0 && t <= 1.0
}

/// Default score threshold for a checkpoint that carries none.
pub const FALLBACK_SCORE_THRESHOLD: f32 = 0.3;

/// Mask threshold of a checkpoint that carries none.
pub const FALLBACK_MASK_THRESHOLD: f32 = 0.5;

/// A soft-mask level keeps some pixels and drops others only inside (0, 1).
pub fn check_mask_threshold(t: f32) -> Result<(), String> {
    if t > 0.0 && t < 1.0 {
        Ok(())
    } else {
        Err(format!("mask_threshold {t} must be in (0, 1)"))
    }
}

fn no_selection_nms() -> f32 {
    1.0
}

impl ModelConfig {
    /// The threshold a request that leaves it 0 gets, unless the server overrides it.
    pub fn default_score_threshold(&self) -> f32 {
        self.score_threshold.unwrap_or(FALLBACK_SCORE_THRESHOLD)
    }

    /// The soft-mask level post-processing thresholds at (service, `segment`, `eval`).
    pub fn default_mask_threshold(&self) -> f32 {
        self.mask_threshold.unwrap_or(FALLBACK_MASK_THRESHOLD)
    }

    /// The CPU preset: frozen EfficientNet-Lite0 at 384x384, d = 128, K = 50. The shipped checkpoint's
    /// stages 1-15 trained at this canvas (4-8, 10 and 11 from this preset); its last stage moved to
    /// 512x384 (`configs/cpu_stage18.json`: a 640x480 bin at 0.8x, no padding), which the checkpoint's own
    /// config carries. The preset stays so the recipe's earlier stages (README) reproduce.
    /// Levels at strides 16, 32 (trunk) and 64 (extra conv); no stride-8 level: with it a training step
    /// at batch 2 took 7-8 s here against 1.5 s without (`benches/model.rs`, `train` logs), and 2 CPU
    /// cores cannot afford that. Masks are box-relative DCT vectors, so they keep their detail anyway.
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
            score: ScoreRule::ClassProposalMean,
            similarity_prior: true,
            selection_nms: 0.5,
            score_threshold: None,
            mask_threshold: None,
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
            score: ScoreRule::ClassProposalMean,
            similarity_prior: true,
            selection_nms: 1.0,
            score_threshold: None,
            mask_threshold: None,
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
        if !in_unit_interval(self.selection_nms) {
            return Err(format!(
                "selection_nms {} must be in (0, 1]",
                self.selection_nms
            ));
        }
        if let Some(t) = self.score_threshold {
            if !in_unit_interval(t) {
                return Err(format!("score_threshold {t} must be in (0, 1]"));
            }
        }
        if let Some(t) = self.mask_threshold {
            check_mask_threshold(t)?;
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
    fn presets_validate_and_bad_thresholds_are_refused() {
        for p in ["cpu", "swin-t", "tiny"] {
            ModelConfig::preset(p).unwrap().validate().unwrap();
        }
        let bad_nms = ModelConfig {
            selection_nms: 0.0,
            ..ModelConfig::cpu()
        };
        assert!(bad_nms.validate().unwrap_err().contains("selection_nms"));
        let bad_cut = ModelConfig {
            score_threshold: Some(1.5),
            ..ModelConfig::cpu()
        };
        assert!(bad_cut.validate().unwrap_err().contains("score_threshold"));
        let frozen_trunk = ModelConfig {
            train_backbone: true,
            ..ModelConfig::cpu()
        };
        assert!(frozen_trunk
            .validate()
            .unwrap_err()
            .contains("train_backbone"));
        let bad_mask = ModelConfig {
            mask_threshold: Some(1.0),
            ..ModelConfig::cpu()
        };
        assert!(bad_mask.validate().unwrap_err().contains("mask_threshold"));
        assert_eq!(
            ModelConfig::cpu().default_mask_threshold(),
            FALLBACK_MASK_THRESHOLD
        );
        assert_eq!(
            ModelConfig::cpu().default_score_threshold(),
            FALLBACK_SCORE_THRESHOLD
        );
    }
}
