//! The operating point of a checkpoint: how its network is run and its outputs turned into instances
//! (score rule, two-stage selection IoU, how many masks to refine, colour re-scoring, score and mask
//! thresholds). It lives in `inference.json` beside the architecture's `config.json`, so choosing a
//! new threshold (`eval --write-threshold`) changes neither the model id nor any stored embedding.
//! Checkpoints and recipe files from before the split carry these fields inside `config.json`; they
//! are read from there when no `inference.json` exists.

use std::path::Path;

use anyhow::Context;
use serde::{Deserialize, Serialize};

use crate::inference::postprocess::DEFAULT_NMS_IOU;
use crate::inference::scoring::ColourRescoreConfig;
use crate::inference::verification::LocalFeatureConfig;
use crate::model::checkpoint::CONFIG_FILE;
use crate::model::config::ModelConfig;
use crate::model::forward_options::{ForwardOptions, ScoreRule};

/// File of the operating point in a checkpoint directory.
pub const INFERENCE_FILE: &str = "inference.json";

/// Score threshold of a checkpoint that carries none.
pub const FALLBACK_SCORE_THRESHOLD: f32 = 0.3;

/// Mask threshold of a checkpoint that carries none.
pub const FALLBACK_MASK_THRESHOLD: f32 = 0.5;

/// Whether `t` lies in (0, 1], the range of score thresholds (0 would keep every query, above 1
/// nothing) and IoUs.
pub fn in_unit_interval(t: f32) -> bool {
    t > 0.0 && t <= 1.0
}

/// A flag in (0, 1] ([`in_unit_interval`]): score thresholds and IoUs.
pub fn parse_unit_interval(s: &str) -> Result<f32, String> {
    let t: f32 = s.parse().map_err(|_| format!("{s:?} is not a number"))?;
    if in_unit_interval(t) {
        Ok(t)
    } else {
        Err(format!("{t} is outside (0, 1]"))
    }
}

/// What a new model drops of a mask's smaller parts (fraction of its largest part), measured on
/// validation draws with unseen artwork (docs/TRAINING.md, "Mask parts").
pub const DEFAULT_MASK_MIN_PART: f32 = 0.3;

/// A soft-mask level keeps some pixels and drops others only inside (0, 1).
pub fn check_mask_threshold(t: f32) -> Result<(), String> {
    if t > 0.0 && t < 1.0 {
        Ok(())
    } else {
        Err(format!("mask_threshold {t} must be in (0, 1)"))
    }
}

#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct InferenceConfig {
    /// How a query's probability is formed (it also ranks the queries to refine).
    #[serde(default)]
    pub score: ScoreRule,
    /// Two-stage selection's IoU (1: plain top-K, what checkpoints without the field ran with).
    #[serde(default = "plain_top_k")]
    pub selection_nms: f32,
    /// Queries per item the refinement head refines (0: none, DCT masks only; ignored by a model
    /// without the head).
    #[serde(default)]
    pub refine_top: usize,
    /// Colour re-scoring (`inference::scoring`); needs a refinement head with palette inputs, and does
    /// nothing without one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub colour_rescore: Option<ColourRescoreConfig>,
    /// Operating score threshold measured on held-out data (`eval --write-threshold`: best F1 at mask
    /// IoU 0.5 with the most patches evaluated). Scores are not probabilities a client can guess a cut
    /// for, so the service uses this when a request leaves `score_threshold` 0 and no
    /// `--default-score-threshold` is set.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score_threshold: Option<f32>,
    /// Soft-mask level at which a pixel is object (absent: 0.5).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask_threshold: Option<f32>,
    /// A returned mask's parts smaller than this fraction of its largest are dropped
    /// (`inference::mask_parts`). Absent: every part kept, as checkpoints before the field ran.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask_min_part: Option<f32>,
    /// Mask NMS: an instance whose mask IoU with a higher-scored one of its SKU exceeds this is
    /// dropped. Absent: [`DEFAULT_NMS_IOU`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask_nms_iou: Option<f32>,
    /// Instances scaled by how much of their mask stronger ones claim (`inference::occupancy`), in
    /// place of the cross-SKU arbitration. Absent: off, the arbitration as before.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub occupancy_decay: Option<f32>,
    /// Local-feature verification of the instances (`inference::verification`; absent: off).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub local_features: Option<LocalFeatureConfig>,
    /// Monochrome bins are matched against grey copies of the SKUs' photos
    /// (`inference::monochrome`). Absent: on.
    #[serde(default = "on")]
    pub luma_patches_for_monochrome: bool,
}

fn on() -> bool {
    true
}

fn plain_top_k() -> f32 {
    1.0
}

/// The operating fields as older `config.json` files nest them.
#[derive(Deserialize)]
struct Legacy {
    #[serde(default)]
    score: ScoreRule,
    #[serde(default = "plain_top_k")]
    selection_nms: f32,
    #[serde(default)]
    score_threshold: Option<f32>,
    #[serde(default)]
    mask_threshold: Option<f32>,
    #[serde(default)]
    mask_refine: Option<LegacyRefine>,
}

#[derive(Deserialize)]
struct LegacyRefine {
    top: usize,
    #[serde(default)]
    colour_rescore: Option<ColourRescoreConfig>,
}

impl InferenceConfig {
    /// What a new model of this architecture runs with before anything was measured on it.
    pub fn for_model(model: &ModelConfig) -> Self {
        let refine = model.mask_refine.is_some();
        Self {
            score: ScoreRule::ClassProposalMean,
            selection_nms: if model.preset.starts_with("swin") {
                1.0
            } else {
                0.5
            },
            refine_top: if refine { 10 } else { 0 },
            colour_rescore: model
                .mask_refine
                .filter(|r| r.palette)
                .map(|_| ColourRescoreConfig::default()),
            score_threshold: None,
            mask_threshold: None,
            mask_min_part: Some(DEFAULT_MASK_MIN_PART),
            mask_nms_iou: None,
            occupancy_decay: None,
            local_features: None,
            luma_patches_for_monochrome: true,
        }
    }

    /// The operating fields of a `config.json` written before the split (recipe files in `configs/`,
    /// older checkpoints and training runs).
    pub fn from_legacy_json(config_json: &[u8]) -> anyhow::Result<Self> {
        let l: Legacy = serde_json::from_slice(config_json)?;
        Ok(Self {
            score: l.score,
            selection_nms: l.selection_nms,
            refine_top: l.mask_refine.as_ref().map_or(0, |r| r.top),
            colour_rescore: l.mask_refine.and_then(|r| r.colour_rescore),
            score_threshold: l.score_threshold,
            mask_threshold: l.mask_threshold,
            mask_min_part: None,
            mask_nms_iou: None,
            occupancy_decay: None,
            local_features: None,
            luma_patches_for_monochrome: true,
        })
    }

    /// The operating point of a checkpoint or run directory: `inference.json`, else the fields of an
    /// older `config.json`.
    pub fn load(dir: &Path) -> anyhow::Result<Self> {
        let path = dir.join(INFERENCE_FILE);
        let cfg = if path.exists() {
            let bytes =
                std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
            serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", path.display()))?
        } else {
            let path = dir.join(CONFIG_FILE);
            let bytes =
                std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
            Self::from_legacy_json(&bytes)
                .with_context(|| format!("parsing the operating point in {}", path.display()))?
        };
        cfg.validate()
            .map_err(anyhow::Error::msg)
            .with_context(|| format!("the operating point in {}", dir.display()))?;
        Ok(cfg)
    }

    pub fn save(&self, dir: &Path) -> anyhow::Result<()> {
        let path = dir.join(INFERENCE_FILE);
        std::fs::write(&path, serde_json::to_vec_pretty(self)?)
            .with_context(|| format!("writing {}", path.display()))
    }

    pub fn validate(&self) -> Result<(), String> {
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
        if let Some(f) = self.mask_min_part {
            if !in_unit_interval(f) {
                return Err(format!("mask_min_part {f} must be in (0, 1]"));
            }
        }
        if let Some(t) = self.mask_nms_iou {
            if !in_unit_interval(t) {
                return Err(format!("mask_nms_iou {t} must be in (0, 1]"));
            }
        }
        if let Some(d) = self.occupancy_decay {
            crate::inference::occupancy::check_decay(d)?;
        }
        if let Some(c) = &self.colour_rescore {
            c.validate()?;
        }
        if let Some(c) = &self.local_features {
            c.validate()?;
        }
        Ok(())
    }

    /// What the network itself is told.
    pub fn forward_options(&self) -> ForwardOptions {
        ForwardOptions {
            score: self.score,
            selection_nms: self.selection_nms,
            refine_top: self.refine_top,
            refine_min_score: 0.0,
        }
    }

    /// [`InferenceConfig::forward_options`] for a caller that keeps only detections scoring at
    /// least `score_threshold`: queries no re-scoring could lift to it are not refined.
    pub fn forward_options_keeping(&self, score_threshold: f32) -> ForwardOptions {
        let gain = self
            .colour_rescore
            .as_ref()
            .map_or(1.0, ColourRescoreConfig::max_gain);
        ForwardOptions {
            refine_min_score: (score_threshold / gain).max(0.0),
            ..self.forward_options()
        }
    }

    /// The threshold a request that leaves it 0 gets, unless the server overrides it.
    pub fn default_score_threshold(&self) -> f32 {
        self.score_threshold.unwrap_or(FALLBACK_SCORE_THRESHOLD)
    }

    /// The soft-mask level post-processing thresholds at (service, `segment`, `eval`).
    pub fn default_mask_threshold(&self) -> f32 {
        self.mask_threshold.unwrap_or(FALLBACK_MASK_THRESHOLD)
    }

    /// The mask NMS IoU post-processing drops duplicates at.
    pub fn default_nms_iou(&self) -> f32 {
        self.mask_nms_iou.unwrap_or(DEFAULT_NMS_IOU)
    }
}

/// Changes to a checkpoint's operating point for one run (`eval` and `serve` flags).
#[derive(clap::Args, Clone, Debug, Default)]
pub struct InferenceOverrides {
    /// Score rule instead of the checkpoint's.
    #[arg(long, value_enum)]
    pub score: Option<ScoreRule>,
    /// Two-stage selection IoU instead of the checkpoint's (1: plain top-K).
    #[arg(long, value_parser = parse_unit_interval)]
    pub selection_nms: Option<f32>,
    /// Queries per item the mask refinement head refines, instead of the checkpoint's (0: none, DCT
    /// masks only; models without the head ignore it).
    #[arg(long)]
    pub refine_top: Option<usize>,
    /// Colour re-scoring's chromaticity radius instead of the checkpoint's (turns it on with the
    /// default power for a head that has palette inputs).
    #[arg(long)]
    pub colour_radius: Option<f32>,
    /// Colour re-scoring's exponent instead of the checkpoint's (0: off, the class scores alone).
    #[arg(long)]
    pub colour_power: Option<f32>,
    /// Colour re-scoring's exponent on the palette coverage instead of the checkpoint's (0: unused).
    #[arg(long)]
    pub coverage_power: Option<f32>,
    /// Re-scoring's exponent on the refined mask's confidence instead of the checkpoint's (0: unused).
    #[arg(long)]
    pub confidence_power: Option<f32>,
    /// Soft-mask level at which a pixel is object instead of the checkpoint's.
    #[arg(long)]
    pub mask_threshold: Option<f32>,
    /// Drop a mask's parts smaller than this fraction of its largest, instead of the checkpoint's
    /// (0: keep every part; 1: only the largest).
    #[arg(long)]
    pub mask_min_part: Option<f32>,
    /// Pixel occupancy's decay instead of the checkpoint's (0: off, the cross-SKU arbitration instead).
    #[arg(long)]
    pub occupancy_decay: Option<f32>,
    /// Local-feature verification's weight instead of the checkpoint's (0: off; turns it on with
    /// the default inlier count otherwise).
    #[arg(long)]
    pub local_features_weight: Option<f32>,
    /// Local-feature verification's inliers for full evidence instead of the checkpoint's.
    #[arg(long)]
    pub local_features_inliers: Option<usize>,
    /// Grey copies of the photos for monochrome bins (true) or the photos as registered (false),
    /// instead of the checkpoint's.
    #[arg(long)]
    pub luma_patches_for_monochrome: Option<bool>,
}

impl InferenceOverrides {
    /// `cfg` with these changes, checked.
    pub fn apply(&self, cfg: &InferenceConfig) -> anyhow::Result<InferenceConfig> {
        let mut out = cfg.clone();
        if let Some(rule) = self.score {
            out.score = rule;
        }
        if let Some(iou) = self.selection_nms {
            out.selection_nms = iou;
        }
        if let Some(top) = self.refine_top {
            out.refine_top = top;
        }
        if self.colour_radius.is_some()
            || self.colour_power.is_some()
            || self.coverage_power.is_some()
            || self.confidence_power.is_some()
        {
            let mut c = cfg.colour_rescore.unwrap_or_default();
            c.chroma_radius = self.colour_radius.unwrap_or(c.chroma_radius);
            c.power = self.colour_power.unwrap_or(c.power);
            c.coverage_power = self.coverage_power.unwrap_or(c.coverage_power);
            c.confidence_power = self.confidence_power.unwrap_or(c.confidence_power);
            c.validate().map_err(anyhow::Error::msg)?;
            let used = [c.power, c.coverage_power, c.confidence_power];
            out.colour_rescore = used.iter().any(|&p| p > 0.0).then_some(c);
        }
        if let Some(t) = self.mask_threshold {
            out.mask_threshold = Some(t);
        }
        if let Some(f) = self.mask_min_part {
            out.mask_min_part = (f != 0.0).then_some(f);
        }
        if let Some(d) = self.occupancy_decay {
            out.occupancy_decay = (d != 0.0).then_some(d);
        }
        if self.local_features_weight.is_some() || self.local_features_inliers.is_some() {
            let mut c = cfg.local_features.unwrap_or_default();
            c.weight = self.local_features_weight.unwrap_or(c.weight);
            c.full_inliers = self.local_features_inliers.unwrap_or(c.full_inliers);
            out.local_features = (c.weight > 0.0).then_some(c);
        }
        if let Some(on) = self.luma_patches_for_monochrome {
            out.luma_patches_for_monochrome = on;
        }
        out.validate().map_err(anyhow::Error::msg)?;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mask_part_flag_sets_clears_and_checks_the_cut() {
        let base = InferenceConfig::for_model(&ModelConfig::cpu());
        assert_eq!(base.mask_min_part, Some(DEFAULT_MASK_MIN_PART));
        let with = |f: f32| {
            InferenceOverrides {
                mask_min_part: Some(f),
                ..Default::default()
            }
            .apply(&base)
        };
        assert_eq!(with(1.0).unwrap().mask_min_part, Some(1.0));
        assert_eq!(with(0.0).unwrap().mask_min_part, None);
        let err = with(1.5).unwrap_err().to_string();
        assert!(err.contains("mask_min_part"), "{err}");
        // Checkpoints written before the field keep every part.
        let old: InferenceConfig =
            serde_json::from_str(r#"{"score": "class_proposal_mean"}"#).unwrap();
        assert_eq!(old.mask_min_part, None);
    }

    #[test]
    fn occupancy_flag_sets_clears_and_checks_the_decay() {
        let base = InferenceConfig::for_model(&ModelConfig::cpu());
        assert_eq!(base.occupancy_decay, None);
        let with = |d: f32| {
            InferenceOverrides {
                occupancy_decay: Some(d),
                ..Default::default()
            }
            .apply(&base)
        };
        assert_eq!(with(3.0).unwrap().occupancy_decay, Some(3.0));
        assert_eq!(with(0.0).unwrap().occupancy_decay, None);
        for bad in [-1.0, f32::NAN] {
            let err = with(bad).unwrap_err().to_string();
            assert!(err.contains("occupancy_decay"), "{err}");
        }
        let file: InferenceConfig =
            serde_json::from_str(r#"{"score": "class_proposal_mean", "occupancy_decay": 3.0}"#)
                .unwrap();
        assert_eq!(file.occupancy_decay, Some(3.0));
        let bad: InferenceConfig =
            serde_json::from_str(r#"{"score": "class_proposal_mean", "occupancy_decay": -2}"#)
                .unwrap();
        assert!(bad.validate().unwrap_err().contains("occupancy_decay"));
    }

    #[test]
    fn mask_nms_iou_defaults_to_half_and_is_checked() {
        let old: InferenceConfig =
            serde_json::from_str(r#"{"score": "class_proposal_mean"}"#).unwrap();
        assert_eq!(old.default_nms_iou(), DEFAULT_NMS_IOU);
        let set: InferenceConfig =
            serde_json::from_str(r#"{"score": "class_proposal_mean", "mask_nms_iou": 0.7}"#)
                .unwrap();
        assert_eq!(set.default_nms_iou(), 0.7);
        for bad in [0.0, 1.5, f32::NAN] {
            let c = InferenceConfig {
                mask_nms_iou: Some(bad),
                ..set.clone()
            };
            assert!(c.validate().unwrap_err().contains("mask_nms_iou"));
        }
    }

    #[test]
    fn local_feature_flags_turn_verification_on_and_off() {
        let base = InferenceConfig::for_model(&ModelConfig::cpu());
        assert!(base.local_features.is_none());
        let on = InferenceOverrides {
            local_features_weight: Some(0.3),
            ..Default::default()
        };
        let c = on.apply(&base).unwrap().local_features.unwrap();
        assert_eq!((c.weight, c.full_inliers), (0.3, 8));
        let off = InferenceOverrides {
            local_features_weight: Some(0.0),
            ..Default::default()
        };
        assert!(off
            .apply(&on.apply(&base).unwrap())
            .unwrap()
            .local_features
            .is_none());
        let bad = InferenceOverrides {
            local_features_weight: Some(2.0),
            ..Default::default()
        };
        assert!(bad.apply(&base).is_err());
    }

    #[test]
    fn grey_photos_for_monochrome_bins_are_on_unless_turned_off() {
        let older: InferenceConfig = serde_json::from_str(r#"{"refine_top": 10}"#).unwrap();
        assert!(older.luma_patches_for_monochrome);
        let off = InferenceOverrides {
            luma_patches_for_monochrome: Some(false),
            ..Default::default()
        };
        let cfg = off.apply(&older).unwrap();
        assert!(!cfg.luma_patches_for_monochrome);
        let text = serde_json::to_string(&cfg).unwrap();
        let back: InferenceConfig = serde_json::from_str(&text).unwrap();
        assert!(!back.luma_patches_for_monochrome);
    }

    #[test]
    fn unit_interval_flags() {
        assert_eq!(parse_unit_interval("0.33"), Ok(0.33));
        assert_eq!(parse_unit_interval("1"), Ok(1.0));
        for bad in ["0", "-0.1", "1.5", "NaN", "x"] {
            assert!(parse_unit_interval(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn legacy_configs_keep_their_operating_point() {
        // The shape of a checkpoint config.json before the split.
        let legacy = br#"{"preset": "cpu", "selection_nms": 0.5, "score_threshold": 0.25,
            "mask_threshold": 0.45, "mask_refine": {"grid": 32, "channels": 32, "top": 7, "expand": 1.2,
            "colour_rescore": {"chroma_radius": 0.04, "power": 0.5, "coverage_power": 1.0}}}"#;
        let c = InferenceConfig::from_legacy_json(legacy).unwrap();
        assert_eq!(c.score, ScoreRule::ClassProposalMean);
        assert_eq!(
            (
                c.selection_nms,
                c.refine_top,
                c.score_threshold,
                c.mask_threshold
            ),
            (0.5, 7, Some(0.25), Some(0.45))
        );
        assert_eq!(c.colour_rescore.map(|r| r.power), Some(0.5));
        // Fields absent: what such checkpoints ran with.
        let bare = InferenceConfig::from_legacy_json(br#"{"preset": "cpu"}"#).unwrap();
        assert_eq!(
            (bare.selection_nms, bare.refine_top, bare.colour_rescore),
            (1.0, 0, None)
        );
        assert_eq!(bare.default_score_threshold(), FALLBACK_SCORE_THRESHOLD);
        assert_eq!(bare.default_mask_threshold(), FALLBACK_MASK_THRESHOLD);
    }

    #[test]
    fn bad_operating_points_and_overrides_are_refused() {
        let ok = InferenceConfig::for_model(&ModelConfig::cpu());
        ok.validate().unwrap();
        for (bad, what) in [
            (
                InferenceConfig {
                    selection_nms: 0.0,
                    ..ok.clone()
                },
                "selection_nms",
            ),
            (
                InferenceConfig {
                    score_threshold: Some(1.5),
                    ..ok.clone()
                },
                "score_threshold",
            ),
            (
                InferenceConfig {
                    mask_threshold: Some(1.0),
                    ..ok.clone()
                },
                "mask_threshold",
            ),
        ] {
            assert!(bad.validate().unwrap_err().contains(what), "{bad:?}");
        }
        let off = InferenceOverrides {
            colour_power: Some(0.0),
            coverage_power: Some(0.0),
            ..Default::default()
        };
        assert_eq!(off.apply(&ok).unwrap().colour_rescore, None);
        let bad = InferenceOverrides {
            mask_threshold: Some(0.0),
            ..Default::default()
        };
        assert!(bad.apply(&ok).is_err());
    }
}
