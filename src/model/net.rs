//! The whole SKU-Patch network: trunk -> pyramid tokens -> patch-image correlation encoder -> pyramid
//! fusion + patch-aware decoder -> heads, and the patch side (trunk -> tokens -> N-to-1).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use candle_core::{Device, Module, Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, VarBuilder};

use crate::model::attention::{linear, sine_position_encoding, Norm};
use crate::model::backbone::Backbone;
use crate::model::batch_halves;
use crate::model::chunking;
use crate::model::colour::ColourTokens;
use crate::model::colour_match::{self, ColourMatch};
use crate::model::config::{BackboneKind, ModelConfig};
use crate::model::decoder::{Decoder, DecoderConfig, DecoderInput};
pub use crate::model::embedding::PatchEmbedding;
use crate::model::encoder::{Encoder, EncoderLayerConfig, EncoderState, ImageLevel};
use crate::model::forward_options::ForwardOptions;
use crate::model::linear::Linear;
use crate::model::mask_refine::{self, MaskRefiner, RefineInput};
use crate::model::n_to_1::NToOne;
pub use crate::model::predictions::Predictions;
use crate::model::proposals::{ProposalHead, ProposalOutput};
use crate::model::similarity::SimilarityPrior;
use crate::model::stage_times;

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

    pub fn backbone(&self) -> &dyn Backbone {
        self.backbone.as_ref()
    }

    /// The trunk over a batch, [`chunking::TRUNK_PIXELS_PER_CALL`] input pixels per call.
    fn trunk_in_chunks(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        let (n, _, h, w) = x.dims4()?;
        let per_call = (chunking::TRUNK_PIXELS_PER_CALL / (h * w).max(1)).max(1);
        if n <= per_call {
            return self.backbone.forward(x);
        }
        let parts = chunking::in_pieces(n, per_call, |start, len| {
            self.backbone.forward(&x.narrow(0, start, len)?)
        })?;
        (0..parts[0].len())
            .map(|l| Tensor::cat(&parts.iter().map(|p| &p[l]).collect::<Vec<_>>(), 0))
            .collect()
    }

    /// Raw 0..255 images `[B, 3, H, W]` -> pyramid maps `[B, d, h_l, w_l]`, finest first, plus the
    /// normalised input and the finest trunk map when the model refines masks.
    fn pyramid(&self, images: &Tensor) -> Result<(Vec<Tensor>, Option<Pixels>)> {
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
        let (feats, colour_pools) = crate::stage!(
            "trunk",
            rayon::join(|| self.trunk_in_chunks(&x), colour_pools)
        );
        let (mut feats, colour_pools) = (feats?, colour_pools?);
        let _span = tracing::trace_span!(target: stage_times::TARGET, "pyramid").entered();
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
        let (maps, _) = self.pyramid(patches)?;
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
                    // The network sees the photos at patch size; their local features are taken
                    // from the full photos by the pipeline.
                    local: Vec::new(),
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
            local: each.iter().flat_map(|e| e.local.clone()).collect(),
        })
    }

    /// `images` `[B, 3, H, W]` raw 0..255 on the canvas; `embeddings`: one per batch item.
    pub fn forward(
        &self,
        images: &Tensor,
        embeddings: &[&PatchEmbedding],
        opts: &ForwardOptions,
    ) -> Result<Predictions> {
        let scene_of: Vec<usize> = (0..images.dim(0)?).collect();
        self.forward_scenes(images, &scene_of, embeddings, opts)
    }

    /// Like [`SkuPatchNet::forward`] for items that share scenes: `scenes` `[S, 3, H, W]` holds each
    /// distinct scene once and item `i` looks at `scenes[scene_of[i]]`. The trunk and pyramid run once
    /// per scene (a Segment call for several SKUs of one bin pays for one trunk pass).
    pub fn forward_scenes(
        &self,
        scenes: &Tensor,
        scene_of: &[usize],
        embeddings: &[&PatchEmbedding],
        opts: &ForwardOptions,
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
        if rayon::current_num_threads() < 2 {
            let features = self.scene_features(scenes)?;
            return self.forward_items(&features, scene_of, embeddings, opts);
        }
        if let Some(halves) = batch_halves::by_scene(scene_of, s) {
            let run = |h: &batch_halves::Half| -> Result<Predictions> {
                let idx: Vec<u32> = h.scenes.iter().map(|&i| i as u32).collect();
                let idx = Tensor::from_vec(idx, h.scenes.len(), scenes.device())?;
                let features = self.scene_features(&scenes.index_select(&idx, 0)?)?;
                let embs: Vec<&PatchEmbedding> = h.items.iter().map(|&i| embeddings[i]).collect();
                self.forward_items(&features, &h.scene_of, &embs, opts)
            };
            let (a, b) = rayon::join(|| run(&halves[0]), || run(&halves[1]));
            return batch_halves::join(&halves, [a?, b?], scenes.device());
        }
        // One scene: its trunk once, then its items in two halves.
        let features = self.scene_features(scenes)?;
        let Some([first, second]) = batch_halves::by_item(b) else {
            return self.forward_items(&features, scene_of, embeddings, opts);
        };
        let run = |r: std::ops::Range<usize>| {
            self.forward_items(&features, &scene_of[r.clone()], &embeddings[r], opts)
        };
        let (a, b) = rayon::join(|| run(first), || run(second));
        Predictions::cat(&[&a?, &b?])
    }

    /// What is computed once per scene, whichever SKUs are asked: the pyramid maps, the pixels the
    /// refinement head reads and the mean colours colour match compares (pooled beside the trunk).
    fn scene_features(&self, scenes: &Tensor) -> Result<SceneFeatures> {
        let match_strides: &[usize] = match self.colour_match {
            Some(_) => &self.level_strides,
            None => &[],
        };
        let (pyramid, means) = rayon::join(
            || self.pyramid(scenes),
            || ColourMatch::scene_means(scenes, match_strides),
        );
        let ((maps, pixels), means) = (pyramid?, means?);
        Ok(SceneFeatures {
            maps,
            pixels,
            colours: SceneColours { means },
        })
    }

    /// Per level, the items' patch tokens `[B, T, d]`.
    fn patch_tokens(&self, embeddings: &[&PatchEmbedding], device: &Device) -> Result<Vec<Tensor>> {
        let d = self.cfg.d_model;
        (0..self.cfg.num_levels)
            .map(|l| {
                let items = embeddings
                    .iter()
                    .map(|e| match e.levels.get(l) {
                        Some(t) if t.rank() == 2 && t.dim(1)? == d => t.to_device(device),
                        _ => candle_core::bail!(
                            "forward: embedding level {l} missing or not [T, {d}]"
                        ),
                    })
                    .collect::<Result<Vec<_>>>()?;
                Tensor::stack(&items, 0)
            })
            .collect()
    }

    /// Per item, its SKU's palette `[P, 3]` (models that match colours; empty otherwise).
    fn palettes(&self, embeddings: &[&PatchEmbedding], device: &Device) -> Result<Vec<Tensor>> {
        if self.colour_match.is_none() {
            return Ok(Vec::new());
        }
        embeddings
            .iter()
            .map(|e| match &e.palette {
                Some(p) if p.rank() == 2 && p.dim(1)? == 3 && p.dim(0)? > 0 => p.to_device(device),
                _ => candle_core::bail!(
                    "forward: this model matches colours and the embedding has no palette \
                     (embedded by another model: embed the patches again)"
                ),
            })
            .collect()
    }

    /// The items' pyramid maps -> image tokens per level: the patch-similarity prior and the colour
    /// match against each item's palette applied, with their position encodings.
    fn image_levels(
        &self,
        maps: &[Tensor],
        scene: &SceneColours,
        items: &Items,
    ) -> Result<Vec<ImageLevel>> {
        let d = self.cfg.d_model;
        let b = items.scene_of.len();
        let device = maps[0].device();
        let keys = self
            .similarity
            .as_ref()
            .map(|p| p.keys(items.patch))
            .transpose()?;
        maps.iter()
            .enumerate()
            .map(|(l, m)| {
                let (_, _, h, w) = m.dims4()?;
                let pos = self
                    .position(h, w, device)?
                    .broadcast_add(&self.level_embed.get(l)?)?;
                let mut tokens = m.reshape((b, d, h * w))?.transpose(1, 2)?.contiguous()?;
                if let (Some(prior), Some(keys)) = (&self.similarity, &keys) {
                    tokens = prior.forward(&tokens, keys)?;
                }
                if let (Some(cm), Some(means)) = (&self.colour_match, scene.means.get(l)) {
                    let cells = ColourMatch::cells(means, h, w)?;
                    let cells: Vec<Tensor> = items
                        .scene_of
                        .iter()
                        .map(|&i| cells.get(i))
                        .collect::<Result<_>>()?;
                    tokens = cm.forward(&tokens, &cells, items.palettes)?;
                }
                Ok(ImageLevel { tokens, h, w, pos })
            })
            .collect()
    }

    /// Two-stage selection (the top-scored encoder tokens seed the queries) or the learned reference
    /// boxes of a one-stage model.
    fn select_queries(&self, state: &EncoderState, opts: &ForwardOptions) -> Result<Queries> {
        let (b, k, d) = state.objects.dims3()?;
        match (&self.proposals, &self.reference) {
            (Some(head), _) => {
                let (out, memory) = head.forward(&state.image)?;
                let sel = head.select(&out, &memory, k, opts.selection_nms)?;
                let k_sel = sel.reference.dim(1)?;
                Ok(Queries {
                    objects: (state.objects.narrow(1, 0, k_sel)? + sel.content)?,
                    reference: sel.reference,
                    query_pos: sel.query_pos,
                    proposals: Some(out),
                    proposal_logits: Some(sel.logits),
                })
            }
            (None, Some((centre, size))) => {
                debug_assert_eq!(d, self.cfg.d_model);
                let reference = candle_nn::ops::sigmoid(&Tensor::cat(&[centre, size], 1)?)?
                    .unsqueeze(0)?
                    .broadcast_as((b, k, 4))?
                    .contiguous()?;
                Ok(Queries {
                    reference,
                    objects: state.objects.clone(),
                    query_pos: state.query_pos.clone(),
                    proposals: None,
                    proposal_logits: None,
                })
            }
            (None, None) => candle_core::bail!("network has neither proposals nor references"),
        }
    }

    /// The SKU-conditioned rest of the network for items of already computed scenes (item `i` looks
    /// at scene `scene_of[i]` of `features`).
    fn forward_items(
        &self,
        features: &SceneFeatures,
        scene_of: &[usize],
        embeddings: &[&PatchEmbedding],
        opts: &ForwardOptions,
    ) -> Result<Predictions> {
        let b = scene_of.len();
        let s = features.maps[0].dim(0)?;
        let device = features.maps[0].device();
        let patch = self.patch_tokens(embeddings, device)?;
        let palettes = self.palettes(embeddings, device)?;
        let pixels = &features.pixels;
        let items = Items {
            scene_of,
            patch: &patch,
            palettes: &palettes,
        };
        let image = crate::stage!("image tokens", {
            let maps = per_item(&features.maps, scene_of, s)?;
            self.image_levels(&maps, &features.colours, &items)
        })?;
        let k = self.cfg.num_queries;
        let d = self.cfg.d_model;
        let objects = self
            .object_init
            .unsqueeze(0)?
            .broadcast_as((b, k, d))?
            .contiguous()?;
        let state = crate::stage!(
            "encoder",
            self.encoder.forward(EncoderState {
                image,
                patch,
                objects,
                query_pos: self.query_pos.clone(),
            })
        )?;
        // Independent of each other: both read only the encoder's image tokens.
        let (queries, fused) = crate::stage!(
            "query selection + pyramid fusion",
            rayon::join(
                || self.select_queries(&state, opts),
                || self.decoder.fuse(&state.image)
            )
        );
        let (queries, fused) = (queries?, fused?);
        let input = DecoderInput {
            image: &state.image,
            patch: &state.patch,
            objects: &queries.objects,
            query_pos: &queries.query_pos,
            reference: &queries.reference,
        };
        let out = crate::stage!(
            "decoder layers + heads",
            self.decoder.forward_full(&input, fused)
        )?;
        let mut layers = out.layers;
        let Some(last) = layers.pop() else {
            candle_core::bail!("decoder produced no output")
        };
        let refined = match (&self.mask_refine, pixels) {
            (Some(head), Some(px)) if opts.refine_top > 0 => {
                Some(crate::stage!("mask refinement", {
                    let scores = opts
                        .score
                        .probability(&last.logits, queries.proposal_logits.as_ref())?;
                    head.forward(&RefineInput {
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
                        query: &MaskRefiner::top_queries(&scores, opts.refine_top)?,
                        min_score: opts.refine_min_score,
                    })
                })?)
            }
            _ => None,
        };
        Ok(Predictions {
            logits: last.logits,
            boxes: last.boxes,
            masks: last.masks,
            aux: layers,
            proposals: queries.proposals,
            query_proposal_logits: queries.proposal_logits,
            refined,
        })
    }
}

/// What every item of a scene shares ([`SkuPatchNet::scene_features`]).
struct SceneFeatures {
    /// Per level `[S, d, h, w]` pyramid maps.
    maps: Vec<Tensor>,
    pixels: Option<Pixels>,
    colours: SceneColours,
}

/// Per scene, its mean colours at each pyramid level's stride (colour match).
struct SceneColours {
    means: Vec<Tensor>,
}

/// What each batch item brings besides its scene.
struct Items<'a> {
    scene_of: &'a [usize],
    /// Per level `[B, T, d]` patch tokens.
    patch: &'a [Tensor],
    /// Per item its SKU's palette (models that match colours).
    palettes: &'a [Tensor],
}

/// The decoder's starting point.
struct Queries {
    /// `[B, K, 4]` reference boxes, `[B, K, d]` object tokens and their position embedding.
    reference: Tensor,
    objects: Tensor,
    query_pos: Tensor,
    /// Dense proposals and each query's proposal logit (two-stage models).
    proposals: Option<ProposalOutput>,
    proposal_logits: Option<Tensor>,
}

/// Per-scene maps -> per-item maps (item i looks at scene `scene_of[i]`); as they are when every item
/// has its own scene.
fn per_item(maps: &[Tensor], scene_of: &[usize], scenes: usize) -> Result<Vec<Tensor>> {
    if scenes == scene_of.len() && scene_of.iter().enumerate().all(|(i, &j)| i == j) {
        return Ok(maps.to_vec());
    }
    let device = maps[0].device();
    let idx = Tensor::from_vec(
        scene_of.iter().map(|&i| i as u32).collect::<Vec<_>>(),
        scene_of.len(),
        device,
    )?;
    maps.iter().map(|m| m.index_select(&idx, 0)).collect()
}

/// Smallest square pooling factor that leaves at most `max_tokens` tokens of an `h` x `w` map.
fn pool_factor(h: usize, w: usize, max_tokens: usize) -> usize {
    let mut k = 1;
    while (h / k).max(1) * (w / k).max(1) > max_tokens && k < h.max(w) {
        k += 1;
    }
    k
}
