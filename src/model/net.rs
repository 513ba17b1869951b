//! The whole SKU-Patch network: trunk -> pyramid tokens -> patch-image correlation encoder -> pyramid
//! fusion + patch-aware decoder -> heads, and the patch side (trunk -> tokens -> N-to-1).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, Linear, VarBuilder};

use crate::model::attention::{linear, sine_position_encoding, Norm};
use crate::model::backbone::Backbone;
use crate::model::batch_halves;
use crate::model::colour::ColourTokens;
use crate::model::colour_match::{self, ColourMatch};
use crate::model::colour_rescore::{self, ColourRescoreConfig};
use crate::model::config::{BackboneKind, ModelConfig, ScoreRule};
use crate::model::decoder::{Decoder, DecoderConfig, DecoderInput};
pub use crate::model::embedding::PatchEmbedding;
use crate::model::encoder::{Encoder, EncoderLayerConfig, EncoderState, ImageLevel};
use crate::model::heads::LayerOutput;
use crate::model::mask_refine::{self, MaskRefiner, RefineInput, RefinedMasks};
use crate::model::n_to_1::NToOne;
use crate::model::proposals::{ProposalHead, ProposalOutput};
use crate::model::similarity::SimilarityPrior;

/// Input pixels per trunk call. The trunk's widest tensors (MBConv expansions: 96 channels at half
/// resolution) grow with the batch, 113 MB each for 8 scenes of 384², and the allocator keeps their pages
/// afterwards. One scene's worth per call bounds them at ~14 MB; the trunk kernels already use every
/// core at batch 1, so larger calls buy nothing measurable (server under 8 clients: 185 calls in 20 s at
/// one scene per call vs 170-177 unchunked; peak RSS 458-468 vs 591-620 MB).
const TRUNK_PIXELS_PER_CALL: usize = 384 * 384;

/// Final head outputs plus those of every earlier decoder layer (auxiliary losses).
#[derive(Clone, Debug)]
pub struct Predictions {
    /// `[B, K]` class logits.
    pub logits: Tensor,
    /// `[B, K, 4]` `(cx, cy, w, h)` in [0, 1] of the canvas.
    pub boxes: Tensor,
    /// `[B, K, M]` mask coefficient vectors.
    pub masks: Tensor,
    pub aux: Vec<LayerOutput>,
    /// Dense encoder proposals (two-stage models), for their loss.
    pub proposals: Option<ProposalOutput>,
    /// `[B, K]` proposal logit of the token each query started from (two-stage models).
    pub query_proposal_logits: Option<Tensor>,
    /// Refined masks of the top-scored queries (models with a refinement head).
    pub refined: Option<RefinedMasks>,
}

/// Wall time of each stage of one forward pass, in order (benchmarks; see
/// [`SkuPatchNet::forward_scenes_timed`]).
#[derive(Clone, Debug, Default)]
pub struct StageTimes {
    /// `(stage, milliseconds)`.
    pub stages: Vec<(&'static str, f64)>,
}

/// Marks stage boundaries when on; free when off (the serving path).
struct Clock {
    last: Option<Instant>,
    times: StageTimes,
}

impl Clock {
    fn new(on: bool) -> Self {
        Self {
            last: on.then(Instant::now),
            times: StageTimes::default(),
        }
    }

    fn mark(&mut self, stage: &'static str) {
        if let Some(t) = self.last {
            let now = Instant::now();
            self.times
                .stages
                .push((stage, now.duration_since(t).as_secs_f64() * 1e3));
            self.last = Some(now);
        }
    }
}

/// Maps a trunk level (or the previous pyramid level) to d-dim tokens.
#[derive(Clone, Debug)]
enum LevelProjection {
    /// 1x1 projection of a trunk level.
    Trunk { proj: Linear, norm: Norm },
    /// Stride-2 3x3 conv on the level below (Deformable-DETR's extra levels).
    Extra { conv: Conv2d, norm: Norm },
}

/// What the mask refinement head reads besides the pyramid, per scene (items share them).
struct Pixels {
    /// `[S, 3, H, W]` normalised canvas, and raw (0..255).
    image: Tensor,
    raw: Tensor,
    /// `[S, C, h, w]` finest trunk map.
    trunk: Tensor,
}

pub struct SkuPatchNet {
    cfg: ModelConfig,
    backbone: Box<dyn Backbone>,
    /// Which trunk outputs feed the pyramid.
    trunk_start: usize,
    projections: Vec<LevelProjection>,
    /// Stride of each pyramid level in input pixels.
    level_strides: Vec<usize>,
    /// Colour tokens added to every level, when the config asks for them.
    colour: Option<ColourTokens>,
    /// `[L, d]`, added to the image tokens' sine encodings.
    level_embed: Tensor,
    /// `[K, d]` initial object tokens and their position embedding.
    object_init: Tensor,
    query_pos: Tensor,
    /// `[K, 2]` each: learned initial reference boxes, inverse-sigmoid space (one-stage models; two-stage
    /// ones start from their proposals).
    reference: Option<(Tensor, Tensor)>,
    /// Patch-similarity prior on the image tokens, when the config asks for it.
    similarity: Option<SimilarityPrior>,
    /// Colour match of the image tokens against the SKU's palette, when the config asks for it.
    colour_match: Option<ColourMatch>,
    encoder: Encoder,
    /// Two-stage query selection, when the config asks for it.
    proposals: Option<ProposalHead>,
    decoder: Decoder,
    mask_refine: Option<MaskRefiner>,
    n_to_1: NToOne,
    /// Sine encodings per grid size: they depend only on the shape.
    pos_cache: Arc<Mutex<HashMap<(usize, usize), Tensor>>>,
}

impl SkuPatchNet {
    /// Builds the configured trunk under `vb.pp("backbone")`.
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let backbone: Box<dyn Backbone> = match &cfg.backbone {
            BackboneKind::EfficientNetLite0 => Box::new(
                crate::model::efficientnet::EfficientNetLite0::new(vb.pp("backbone"))?,
            ),
            BackboneKind::SwinT(s) => {
                Box::new(crate::model::swin::SwinT::new(vb.pp("backbone"), s)?)
            }
        };
        Self::with_backbone(cfg, backbone, vb)
    }

    /// Same with a given trunk (tests use small stand-ins).
    pub fn with_backbone(
        cfg: &ModelConfig,
        backbone: Box<dyn Backbone>,
        vb: VarBuilder,
    ) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::msg)?;
        let d = cfg.d_model;
        let channels = backbone.out_channels();
        let strides = backbone.strides();
        if channels.len() < cfg.trunk_levels || strides.len() != channels.len() {
            candle_core::bail!(
                "backbone has {} levels, config wants {}",
                channels.len(),
                cfg.trunk_levels
            );
        }
        let trunk_start = channels.len() - cfg.trunk_levels;
        let mut projections = Vec::with_capacity(cfg.num_levels);
        let mut level_strides = Vec::with_capacity(cfg.num_levels);
        for l in 0..cfg.num_levels {
            let vb = vb.pp(format!("input_proj.{l}"));
            if l < cfg.trunk_levels {
                let c = channels[trunk_start + l];
                projections.push(LevelProjection::Trunk {
                    proj: linear(vb.pp("proj"), c, d)?,
                    norm: Norm::new(vb.pp("norm"), d)?,
                });
                level_strides.push(strides[trunk_start + l]);
            } else {
                // The first extra level reads the coarsest trunk map, later ones the previous extra level.
                let c_in = if l == cfg.trunk_levels {
                    channels[channels.len() - 1]
                } else {
                    d
                };
                let conv_cfg = Conv2dConfig {
                    padding: 1,
                    stride: 2,
                    ..Default::default()
                };
                projections.push(LevelProjection::Extra {
                    conv: candle_nn::conv2d(c_in, d, 3, conv_cfg, vb.pp("conv"))?,
                    norm: Norm::new(vb.pp("norm"), d)?,
                });
                level_strides.push(level_strides[l - 1] * 2);
            }
        }
        // Shifted windows on odd levels, where the map is larger than a window (else a shift does nothing).
        let shifts: Vec<bool> = level_strides
            .iter()
            .enumerate()
            .map(|(l, &s)| {
                let side = (cfg.canvas[0].min(cfg.canvas[1]) as usize).div_ceil(s);
                l % 2 == 1 && side > cfg.window
            })
            .collect();
        let k = cfg.num_queries;
        let randn = candle_nn::Init::Randn {
            mean: 0.0,
            stdev: 1.0,
        };
        let encoder = Encoder::new(
            vb.pp("encoder"),
            &shifts,
            EncoderLayerConfig {
                dim: d,
                heads: cfg.heads,
                ffn_dim: cfg.ffn_dim,
                window: cfg.window,
                shift: false,
                mlp_ratio: cfg.mlp_ratio,
            },
        )?;
        let decoder = Decoder::new(
            vb.pp("decoder"),
            DecoderConfig {
                dim: d,
                heads: cfg.heads,
                ffn_dim: cfg.ffn_dim,
                points: cfg.deform_points,
                levels: cfg.num_levels,
                layers: cfg.decoder_layers,
                mask_len: cfg.mask.coefficients,
                mask_resolution: cfg.mask.resolution,
            },
        )?;
        Ok(Self {
            trunk_start,
            projections,
            colour: if cfg.colour_tokens {
                Some(ColourTokens::new(vb.pp("colour"), d, cfg.num_levels)?)
            } else {
                None
            },
            level_strides,
            level_embed: vb.get_with_hints((cfg.num_levels, d), "level_embed", randn)?,
            object_init: vb.get_with_hints((k, d), "object_init", randn)?,
            query_pos: vb.get_with_hints((k, d), "query_pos", randn)?,
            // Centres spread over the canvas (sigmoid(±2.5) = 0.08..0.92), sizes start at ~0.1.
            reference: if cfg.two_stage {
                None
            } else {
                Some((
                    vb.get_with_hints(
                        (k, 2),
                        "ref_centre",
                        candle_nn::Init::Uniform { lo: -2.5, up: 2.5 },
                    )?,
                    vb.get_with_hints((k, 2), "ref_size", candle_nn::Init::Const(-2.2))?,
                ))
            },
            similarity: if cfg.similarity_prior {
                Some(SimilarityPrior::new(
                    vb.pp("similarity"),
                    d,
                    cfg.num_levels,
                )?)
            } else {
                None
            },
            colour_match: if cfg.colour_match {
                Some(ColourMatch::new(vb.pp("colour_match"), d)?)
            } else {
                None
            },
            encoder,
            proposals: if cfg.two_stage {
                Some(ProposalHead::new(vb.pp("proposals"), d)?)
            } else {
                None
            },
            decoder,
            mask_refine: cfg
                .mask_refine
                .map(|r| MaskRefiner::new(vb.pp(mask_refine::PREFIX), r, d, channels[0], cfg.mask))
                .transpose()?,
            n_to_1: NToOne::new(vb.pp("n_to_1"), d, cfg.heads, cfg.num_levels)?,
            pos_cache: Arc::default(),
            backbone,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// Overrides how scores are formed (evaluation compares the rules on one checkpoint).
    pub fn set_score_rule(&mut self, rule: ScoreRule) {
        self.cfg.score = rule;
    }

    /// Overrides the two-stage selection's IoU (`ModelConfig::selection_nms`; evaluation experiments).
    pub fn set_selection_nms(&mut self, iou: f32) {
        self.cfg.selection_nms = iou;
    }

    /// Refines the `top` best queries per item instead of the config's; 0 turns the head off (DCT masks
    /// only). No effect on a model without the head (evaluation experiments).
    pub fn set_refine_top(&mut self, top: usize) {
        if top == 0 {
            self.mask_refine = None;
            self.cfg.mask_refine = None;
        } else if let (Some(head), Some(cfg)) = (&mut self.mask_refine, &mut self.cfg.mask_refine) {
            head.set_top(top);
            cfg.top = top;
        }
    }

    /// Turn the refinement head's colour re-scoring on with these settings, or off (`None`).
    pub fn set_colour_rescore(&mut self, rescore: Option<ColourRescoreConfig>) {
        if let Some(cfg) = &mut self.cfg.mask_refine {
            cfg.colour_rescore = rescore;
        }
        if let Some(head) = &mut self.mask_refine {
            head.set_colour_rescore(rescore);
        }
    }

    /// `[B, K]` detection scores in [0, 1] per the config's [`ScoreRule`], re-scored by the refined
    /// masks' colours when the head is configured to (`colour_rescore`).
    pub fn scores(&self, pred: &Predictions) -> Result<Tensor> {
        let raw = self.score_of(&pred.logits, pred.query_proposal_logits.as_ref())?;
        let rescore = self.cfg.mask_refine.as_ref().and_then(|r| r.colour_rescore);
        match (rescore, &pred.refined) {
            (Some(cfg), Some(refined)) if refined.colour_share.is_some() => {
                let (b, k) = raw.dims2()?;
                let mut s = raw.to_dtype(DType::F32)?.to_vec2::<f32>()?;
                colour_rescore::rescore(&mut s, refined, &cfg)?;
                Tensor::from_vec(s.concat(), (b, k), raw.device())
            }
            _ => Ok(raw),
        }
    }

    fn score_of(&self, logits: &Tensor, query_proposal_logits: Option<&Tensor>) -> Result<Tensor> {
        let p = candle_nn::ops::sigmoid(logits)?;
        match (query_proposal_logits, self.cfg.score) {
            (Some(l), ScoreRule::ClassProposalMean) => (p * candle_nn::ops::sigmoid(l)?)?.sqrt(),
            _ => Ok(p),
        }
    }

    pub fn backbone(&self) -> &dyn Backbone {
        self.backbone.as_ref()
    }

    /// Raw 0..255 images `[B, 3, H, W]` -> pyramid maps `[B, d, h_l, w_l]`, finest first.
    fn pyramid(&self, images: &Tensor) -> Result<Vec<Tensor>> {
        Ok(self.pyramid_timed(images, &mut Clock::new(false))?.0)
    }

    /// The trunk over a batch, [`TRUNK_PIXELS_PER_CALL`] input pixels per call, levels concatenated.
    fn trunk_in_chunks(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        let (n, _, h, w) = x.dims4()?;
        let per_call = (TRUNK_PIXELS_PER_CALL / (h * w).max(1)).max(1);
        if n <= per_call {
            return self.backbone.forward(x);
        }
        let mut parts: Vec<Vec<Tensor>> = Vec::new();
        for start in (0..n).step_by(per_call) {
            parts.push(
                self.backbone
                    .forward(&x.narrow(0, start, per_call.min(n - start))?)?,
            );
        }
        (0..parts[0].len())
            .map(|l| Tensor::cat(&parts.iter().map(|p| &p[l]).collect::<Vec<_>>(), 0))
            .collect()
    }

    /// Pyramid maps, plus the normalised input and the finest trunk map when the model refines masks.
    fn pyramid_timed(
        &self,
        images: &Tensor,
        clock: &mut Clock,
    ) -> Result<(Vec<Tensor>, Option<Pixels>)> {
        let x = self.backbone.normalize(images)?;
        // The colour statistics need only the input: pooled beside the trunk.
        let colour_pools = || -> Result<Option<Vec<Tensor>>> {
            if self.colour.is_none() {
                return Ok(None);
            }
            let input = ColourTokens::input(&x)?;
            self.level_strides
                .iter()
                .map(|&s| ColourTokens::pool(&input, s))
                .collect::<Result<Vec<_>>>()
                .map(Some)
        };
        let (feats, colour_pools) = rayon::join(|| self.trunk_in_chunks(&x), colour_pools);
        let (mut feats, colour_pools) = (feats?, colour_pools?);
        clock.mark("trunk");
        if !self.cfg.train_backbone {
            feats = feats.iter().map(|f| f.detach()).collect();
        }
        let mut out: Vec<Tensor> = Vec::with_capacity(self.projections.len());
        for (l, p) in self.projections.iter().enumerate() {
            let map = match p {
                LevelProjection::Trunk { proj, norm } => {
                    let f = &feats[self.trunk_start + l];
                    let (b, c, h, w) = f.dims4()?;
                    // contiguous: candle's batched matmul mis-reads a transposed lhs.
                    let t = f.reshape((b, c, h * w))?.transpose(1, 2)?.contiguous()?;
                    let t = norm.forward(&proj.forward(&t)?)?;
                    t.transpose(1, 2)?.reshape((b, self.cfg.d_model, h, w))?
                }
                LevelProjection::Extra { conv, norm } => {
                    let src = if l == self.cfg.trunk_levels {
                        &feats[feats.len() - 1]
                    } else {
                        &out[l - 1]
                    };
                    let f = conv.forward(src)?;
                    let (b, c, h, w) = f.dims4()?;
                    let t = norm.forward(&f.reshape((b, c, h * w))?.transpose(1, 2)?)?;
                    t.transpose(1, 2)?.reshape((b, c, h, w))?
                }
            };
            let map = match (&self.colour, colour_pools.as_ref().and_then(|p| p.get(l))) {
                (Some(colour), Some(pooled)) => colour.add(l, &map, pooled)?,
                _ => map,
            };
            out.push(map);
        }
        let pixels = self.mask_refine.as_ref().map(|_| Pixels {
            image: x.detach(),
            raw: images.detach(),
            trunk: feats[0].detach(),
        });
        Ok((out, pixels))
    }

    fn position(&self, h: usize, w: usize, device: &Device) -> Result<Tensor> {
        let mut cache = self.pos_cache.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(p) = cache.get(&(h, w)) {
            return Ok(p.clone());
        }
        let p = sine_position_encoding(h, w, self.cfg.d_model, device)?;
        cache.insert((h, w), p.clone());
        Ok(p)
    }

    /// `patches`: `[N, 3, P, P]` raw 0..255 of ONE SKU -> fused embedding (N-to-1 over the patches).
    pub fn embed_patches(&self, patches: &Tensor) -> Result<PatchEmbedding> {
        let each = self.embed_each(patches)?;
        self.fuse(&each)
    }

    /// Per-patch tokens before fusion: trunk levels projected to d, average-pooled to at most
    /// `patch_tokens` per level.
    pub fn embed_each(&self, patches: &Tensor) -> Result<Vec<PatchEmbedding>> {
        let (n, c, _, _) = patches.dims4()?;
        if n == 0 || c != 3 {
            candle_core::bail!(
                "embed_each: expected [N>0, 3, P, P], got {:?}",
                patches.dims()
            );
        }
        let maps = self.pyramid(patches)?;
        let mut per_level = Vec::with_capacity(maps.len());
        for m in &maps {
            let (_, d, h, w) = m.dims4()?;
            let k = pool_factor(h, w, self.cfg.patch_tokens);
            let pooled = if k > 1 {
                m.avg_pool2d_with_stride((k.min(h), k.min(w)), (k.min(h), k.min(w)))?
            } else {
                m.clone()
            };
            let (_, _, ph, pw) = pooled.dims4()?;
            per_level.push(
                pooled
                    .reshape((n, d, ph * pw))?
                    .transpose(1, 2)?
                    .contiguous()?,
            );
        }
        let mut palettes = match self.colour_match {
            Some(_) => ColourMatch::palettes(patches)?
                .into_iter()
                .map(Some)
                .collect(),
            None => vec![None; n],
        }
        .into_iter();
        (0..n)
            .map(|j| {
                Ok(PatchEmbedding {
                    levels: per_level.iter().map(|t| t.get(j)).collect::<Result<_>>()?,
                    palette: palettes.next().flatten(),
                })
            })
            .collect()
    }

    /// N-to-1 (eq. 6) over per-patch embeddings, in the given order (the first one is the anchor).
    /// Palettes are joined: every patch's colours count.
    pub fn fuse(&self, each: &[PatchEmbedding]) -> Result<PatchEmbedding> {
        let sets: Vec<Vec<Tensor>> = each.iter().map(|e| e.levels.clone()).collect();
        let palettes: Option<Vec<Tensor>> = each.iter().map(|e| e.palette.clone()).collect();
        let palette = match palettes {
            Some(p) if !p.is_empty() => {
                let p = Tensor::cat(&p, 0)?;
                // Keep the stored size bounded however many patches a SKU has.
                Some(p.narrow(0, 0, p.dim(0)?.min(colour_match::MAX_PALETTE))?)
            }
            _ => None,
        };
        Ok(PatchEmbedding {
            levels: self.n_to_1.forward(&sets)?,
            palette,
        })
    }

    /// `images` `[B, 3, H, W]` raw 0..255 on the canvas; `embeddings`: one per batch item (items may
    /// share a scene).
    pub fn forward(&self, images: &Tensor, embeddings: &[&PatchEmbedding]) -> Result<Predictions> {
        let scene_of: Vec<usize> = (0..images.dim(0)?).collect();
        self.forward_scenes(images, &scene_of, embeddings)
    }

    /// Like [`SkuPatchNet::forward`] for items that share scenes: `scenes` `[S, 3, H, W]` holds each
    /// distinct scene once and item `i` looks at `scenes[scene_of[i]]`. The trunk and pyramid run once
    /// per scene (a Segment call for several SKUs of one bin pays for one trunk pass).
    pub fn forward_scenes(
        &self,
        scenes: &Tensor,
        scene_of: &[usize],
        embeddings: &[&PatchEmbedding],
    ) -> Result<Predictions> {
        let n_scenes = scenes.dim(0)?;
        // Two or more scenes: two half-batches side by side (`batch_halves`). Mismatched inputs go
        // straight to `forward_inner`, which says what is wrong.
        let halves = (rayon::current_num_threads() > 1 && embeddings.len() == scene_of.len())
            .then(|| batch_halves::split(scene_of, n_scenes))
            .flatten();
        let Some(halves) = halves else {
            return self.forward_inner(scenes, scene_of, embeddings, &mut Clock::new(false));
        };
        let run = |h: &batch_halves::Half| -> Result<Predictions> {
            let idx: Vec<u32> = h.scenes.iter().map(|&i| i as u32).collect();
            let idx = Tensor::from_vec(idx, h.scenes.len(), scenes.device())?;
            let embs: Vec<&PatchEmbedding> = h.items.iter().map(|&i| embeddings[i]).collect();
            self.forward_inner(
                &scenes.index_select(&idx, 0)?,
                &h.scene_of,
                &embs,
                &mut Clock::new(false),
            )
        };
        let (a, b) = rayon::join(|| run(&halves[0]), || run(&halves[1]));
        batch_halves::join(&halves, [a?, b?], scenes.device())
    }

    /// [`SkuPatchNet::forward_scenes`] that also reports the wall time of each stage.
    pub fn forward_scenes_timed(
        &self,
        scenes: &Tensor,
        scene_of: &[usize],
        embeddings: &[&PatchEmbedding],
    ) -> Result<(Predictions, StageTimes)> {
        let mut clock = Clock::new(true);
        let p = self.forward_inner(scenes, scene_of, embeddings, &mut clock)?;
        Ok((p, clock.times))
    }

    fn forward_inner(
        &self,
        scenes: &Tensor,
        scene_of: &[usize],
        embeddings: &[&PatchEmbedding],
        clock: &mut Clock,
    ) -> Result<Predictions> {
        let (s, c, _, _) = scenes.dims4()?;
        let b = scene_of.len();
        if c != 3 || b != embeddings.len() || b == 0 || scene_of.iter().any(|&i| i >= s) {
            candle_core::bail!(
                "forward: scenes {:?}, items of scenes {scene_of:?} with {} embeddings",
                scenes.dims(),
                embeddings.len()
            );
        }
        let identity = s == b && scene_of.iter().enumerate().all(|(i, &j)| i == j);
        let d = self.cfg.d_model;
        let device = scenes.device();
        let levels = self.cfg.num_levels;
        let mut patch = Vec::with_capacity(levels);
        for l in 0..levels {
            let mut items = Vec::with_capacity(b);
            for e in embeddings {
                match e.levels.get(l) {
                    Some(t) if t.rank() == 2 && t.dim(1)? == d => items.push(t.to_device(device)?),
                    _ => candle_core::bail!("forward: embedding level {l} missing or not [T, {d}]"),
                }
            }
            patch.push(Tensor::stack(&items, 0)?);
        }
        // Scene colours for colour match, pooled beside the trunk.
        let match_strides: &[usize] = match self.colour_match {
            Some(_) => &self.level_strides,
            None => &[],
        };
        let (maps, scene_means) = rayon::join(
            || self.pyramid_timed(scenes, clock),
            || ColourMatch::scene_means(scenes, match_strides),
        );
        let ((mut maps, pixels), scene_means) = (maps?, scene_means?);
        if !identity {
            let idx = Tensor::from_vec(
                scene_of.iter().map(|&i| i as u32).collect::<Vec<_>>(),
                b,
                device,
            )?;
            maps = maps
                .iter()
                .map(|m| m.index_select(&idx, 0))
                .collect::<Result<_>>()?;
        }
        let keys = self
            .similarity
            .as_ref()
            .map(|p| p.keys(&patch))
            .transpose()?;
        let (palettes, scene_cells) = if self.colour_match.is_some() {
            let palettes = embeddings
                .iter()
                .map(|e| match &e.palette {
                    Some(p) if p.rank() == 2 && p.dim(1)? == 3 && p.dim(0)? > 0 => {
                        p.to_device(device)
                    }
                    _ => candle_core::bail!(
                        "forward: this model matches colours and the embedding has no palette \
                         (embedded by another model: embed the patches again)"
                    ),
                })
                .collect::<Result<Vec<_>>>()?;
            let cells = maps
                .iter()
                .zip(&scene_means)
                .map(|(m, means)| ColourMatch::cells(means, m.dim(2)?, m.dim(3)?))
                .collect::<Result<Vec<_>>>()?;
            (palettes, cells)
        } else {
            (Vec::new(), Vec::new())
        };
        let mut image = Vec::with_capacity(levels);
        for (l, m) in maps.iter().enumerate() {
            let (_, _, h, w) = m.dims4()?;
            let pos = self
                .position(h, w, device)?
                .broadcast_add(&self.level_embed.get(l)?)?;
            let mut tokens = m.reshape((b, d, h * w))?.transpose(1, 2)?.contiguous()?;
            if let (Some(prior), Some(keys)) = (&self.similarity, &keys) {
                tokens = prior.forward(&tokens, keys)?;
            }
            if let (Some(cm), Some(cells)) = (&self.colour_match, scene_cells.get(l)) {
                let cells: Vec<Tensor> = scene_of
                    .iter()
                    .map(|&i| cells.get(i))
                    .collect::<Result<_>>()?;
                tokens = cm.forward(&tokens, &cells, &palettes)?;
            }
            image.push(ImageLevel { tokens, h, w, pos });
        }
        clock.mark("pyramid projections");
        let k = self.cfg.num_queries;
        let objects = self
            .object_init
            .unsqueeze(0)?
            .broadcast_as((b, k, d))?
            .contiguous()?;
        let state = self.encoder.forward(EncoderState {
            image,
            patch,
            objects,
            query_pos: self.query_pos.clone(),
        })?;
        clock.mark("encoder");
        let select_queries = || -> Result<_> {
            Ok(match (&self.proposals, &self.reference) {
                (Some(head), _) => {
                    let (out, memory) = head.forward(&state.image)?;
                    let sel = head.select(&out, &memory, k, self.cfg.selection_nms)?;
                    let k_sel = sel.reference.dim(1)?;
                    let objects = (state.objects.narrow(1, 0, k_sel)? + sel.content)?;
                    (
                        sel.reference,
                        objects,
                        sel.query_pos,
                        Some(out),
                        Some(sel.logits),
                    )
                }
                (None, Some((centre, size))) => {
                    let reference = candle_nn::ops::sigmoid(&Tensor::cat(&[centre, size], 1)?)?
                        .unsqueeze(0)?
                        .broadcast_as((b, k, 4))?
                        .contiguous()?;
                    (
                        reference,
                        state.objects.clone(),
                        state.query_pos.clone(),
                        None,
                        None,
                    )
                }
                (None, None) => candle_core::bail!("network has neither proposals nor references"),
            })
        };
        // Independent of each other: both read only the encoder's image tokens.
        let (selected, fused) = rayon::join(select_queries, || self.decoder.fuse(&state.image));
        let (reference, objects, query_pos, proposals, query_proposal_logits) = selected?;
        let fused = fused?;
        clock.mark("query selection + pyramid fusion");
        let input = DecoderInput {
            image: &state.image,
            patch: &state.patch,
            objects: &objects,
            query_pos: &query_pos,
            reference: &reference,
        };
        let out = self.decoder.forward_full(&input, fused)?;
        clock.mark("decoder layers + heads");
        let mut outputs = out.layers;
        let last = match outputs.pop() {
            Some(o) => o,
            None => candle_core::bail!("decoder produced no output"),
        };
        let refined = match (&self.mask_refine, &pixels) {
            (Some(head), Some(px)) => {
                let scores = self.score_of(&last.logits, query_proposal_logits.as_ref())?;
                let query = head.top_queries(&scores)?;
                let r = head.forward(&RefineInput {
                    fine: &out.fused[0],
                    fine_hw: (state.image[0].h, state.image[0].w),
                    trunk: &px.trunk,
                    image: &px.image,
                    raw: &px.raw,
                    scene_of,
                    palettes: &palettes,
                    objects: &out.objects,
                    boxes: &last.boxes,
                    coeffs: &last.masks,
                    scores: &scores,
                    palette_rows_per_photo: ColourMatch::palette_rows(self.cfg.patch_size as usize),
                    query: &query,
                })?;
                clock.mark("mask refinement");
                Some(r)
            }
            _ => None,
        };
        Ok(Predictions {
            logits: last.logits,
            boxes: last.boxes,
            masks: last.masks,
            aux: outputs,
            proposals,
            query_proposal_logits,
            refined,
        })
    }
}

/// Smallest square pooling factor that leaves at most `max_tokens` tokens of an `h` x `w` map.
fn pool_factor(h: usize, w: usize, max_tokens: usize) -> usize {
    let mut k = 1;
    while (h / k).max(1) * (w / k).max(1) > max_tokens && k < h.max(w) {
        k += 1;
    }
    k
}
