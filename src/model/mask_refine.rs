//! Mask refinement, our addition to the paper. The DCT head (`heads`) predicts a box-relative mask from
//! the object token alone: it knows the item's rough shape but cannot see where an occluding item's
//! edge runs, and in cluttered bins most misses were the right box with a loose mask
//! (docs/TRAINING.md, stage 9). This head reads pixels: for the top-ranked queries it
//! samples a G x G grid over the (slightly enlarged) box from the fused finest pyramid level (gated by
//! the object token), the finest trunk map (stride 8) and the normalised image itself, stacks the DCT
//! mask as one more channel and predicts a residual on its logits with a few 3x3 convs. The last conv
//! starts at zero, so an untrained head reproduces the DCT mask.
//!
//! All inputs are detached: the head learns on top of the network without moving it, which is what
//! lets `train --train-only mask_refine` train it alone at a fraction of a full step's cost.

use candle_core::{DType, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::model::attention::{linear, linear_const};
use crate::model::chunking;
use crate::model::conv3x3::Conv3x3;
use crate::model::dct::{MaskCodec, MaskCodecConfig};
use crate::model::linear::Linear;
use crate::model::other_instances::{self, other_instances, QueryMasks};
use crate::model::palette;
use crate::model::sampling::{bilinear_sample, bilinear_sample_shared};

/// Variable prefix of the head (`train --train-only` names it).
pub const PREFIX: &str = "mask_refine";

/// Context convs beyond this would dilate past any grid the config allows.
const MAX_CONTEXT: usize = 6;

/// Soft masks are clamped to this margin before the logit, so an empty or full DCT cell stays finite.
const LOGIT_EPS: f64 = 1e-2;

#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct MaskRefineConfig {
    /// Side G of the refined grid.
    pub grid: usize,
    /// Channels of the conv stack.
    pub channels: usize,
    /// The grid spans the box scaled by this about its centre, so a mask can reach past a box that
    /// cuts its item short.
    pub expand: f32,
    /// Per-cell colour match against the SKU's palette ([`palette::nearest_distances`]) as two more inputs.
    /// Absent in the first refinement checkpoints: off.
    #[serde(default)]
    pub palette: bool,
    /// Where the item's other refined queries put their masks ([`other_instances`]) as two more
    /// inputs: the cue that splits two touching instances of one SKU. Absent in older heads: off.
    #[serde(default)]
    pub others: bool,
    /// Residual 3x3 convs after the stack, dilated 2, 4, 8, ...: the context that says which of two
    /// overlapping items lies on top, wider than the plain stack's 5 x 5 cells. Each starts at zero,
    /// so a head trained without them starts from its own predictions. Absent in older heads: 0.
    #[serde(default)]
    pub context: usize,
    /// The context convs on the grid pooled 2 x 2 (dilated 1, 2, 4, ...; their correction upsampled
    /// back): about the same reach for a quarter of the work. Needs an even grid. Absent: off.
    #[serde(default)]
    pub context_pool: bool,
}

impl Default for MaskRefineConfig {
    fn default() -> Self {
        Self {
            grid: 32,
            channels: 32,
            expand: 1.2,
            palette: true,
            // Stages 10 and 11 (`--preset cpu --mask-refine`) ran without it; configs/cpu_stage12.json
            // turns it on.
            others: false,
            context: 0,
            context_pool: false,
        }
    }
}

impl MaskRefineConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.grid < 4 || self.grid > 128 || self.channels == 0 {
            return Err(format!(
                "mask_refine: grid {} must be in 4..=128, channels positive",
                self.grid
            ));
        }
        if self.context_pool && !self.grid.is_multiple_of(2) {
            return Err(format!(
                "mask_refine: context_pool halves the grid, and grid {} is odd",
                self.grid
            ));
        }
        if self.context > MAX_CONTEXT {
            return Err(format!(
                "mask_refine: context {} must be at most {MAX_CONTEXT} dilated convs",
                self.context
            ));
        }
        if !(self.expand >= 1.0 && self.expand <= 2.0) {
            return Err(format!(
                "mask_refine: expand {} must be in [1, 2]",
                self.expand
            ));
        }
        Ok(())
    }
}

/// What the head reads, per batch item.
pub struct RefineInput<'a> {
    /// `[B, h*w, d]` fused finest pyramid level after the decoder.
    pub fine: &'a Tensor,
    pub fine_hw: (usize, usize),
    /// Per scene (item i looks at scene `scene_of[i]`): `[S, C_t, H_t, W_t]` finest trunk map.
    pub trunk: &'a Tensor,
    /// `[S, 3, H, W]` the normalised input canvas.
    pub image: &'a Tensor,
    /// `[S, 3, H, W]` the same canvas, raw 0..255.
    pub raw: &'a Tensor,
    pub scene_of: &'a [usize],
    /// Per item its SKU's palette `[P, 3]` (0..1 RGB; empty: the model matches no colours). Read only
    /// by a head with `palette` on.
    pub palettes: &'a [Tensor],
    /// Final decoder layer: `[B, K, d]` object tokens, `[B, K, 4]` boxes, `[B, K, M]` DCT vectors.
    pub objects: &'a Tensor,
    pub boxes: &'a Tensor,
    pub coeffs: &'a Tensor,
    /// `[B, K]` detection scores in [0, 1] (read by a head with `others` on).
    pub scores: &'a Tensor,
    /// `[B, T]` u32: which queries to refine.
    pub query: &'a Tensor,
    /// Queries of `query` scoring below this keep their DCT mask (slot [`UNREFINED`]) once no later
    /// query of their item reaches it (items refined in one pass, [`chunking::REFINE_ITEMS_PER_PASS`],
    /// keep as many slots as the one that needs most): a caller that drops detections below a
    /// threshold need not pay for their masks. They still count as other instances for the refined
    /// ones, so the refined masks are those of `min_score` 0.
    pub min_score: f32,
}

/// The trunk map as [`MaskRefiner::trunk_map`] prepared it for one forward call.
enum TrunkMap {
    /// `RefineInput::trunk` itself, projected after sampling (training).
    AsGiven,
    /// `[S, H*W, c]`: projected by `trunk_proj`'s weight, its bias not yet added (serving).
    Projected(Tensor),
}

/// The query index of a slot the head left unrefined ([`RefineInput::min_score`]).
pub const UNREFINED: u32 = u32::MAX;

/// Refined masks of T queries per item.
#[derive(Clone, Debug)]
pub struct RefinedMasks {
    /// `[B, T]` u32 query indices.
    pub query: Tensor,
    /// `[B, T, 4]` the refined queries' predicted boxes `(cx, cy, w, h)`, canvas-normalised.
    pub boxes: Tensor,
    /// `[B, T, 4]` the region the grid covers: those boxes scaled by `expand`.
    pub regions: Tensor,
    /// `[B, T, G, G]` mask logits over the region, row-major.
    pub logits: Tensor,
    /// The refined grids' cells against the SKU's palette (heads with `palette`), for colour
    /// re-scoring after the network.
    pub colours: Option<CellColours>,
}

/// The refined queries' grid cells against their SKU's palette, per item.
#[derive(Clone, Debug, Default)]
pub struct CellColours {
    /// `T * G*G * 3` 0..1 RGB of the cells, query-major.
    pub rgb: Vec<Vec<f32>>,
    /// `T * G*G` chromaticity distance of each cell to the nearest palette colour.
    pub chroma_distance: Vec<Vec<f32>>,
    /// The SKU's palette as rows of 0..1 RGB.
    pub palettes: Vec<Vec<f32>>,
}

impl CellColours {
    fn cat(parts: Vec<CellColours>) -> CellColours {
        let mut all = CellColours::default();
        for p in parts {
            all.rgb.extend(p.rgb);
            all.chroma_distance.extend(p.chroma_distance);
            all.palettes.extend(p.palettes);
        }
        all
    }
}

impl RefinedMasks {
    /// The same masks with unrefined slots appended up to `t` per item: query [`UNREFINED`], zero
    /// boxes, logits at -inf (no covered cell) and cells that match no colour.
    fn padded(self, t: usize) -> Result<RefinedMasks> {
        let (b, have, g, _) = self.logits.dims4()?;
        if have >= t {
            return Ok(self);
        }
        let more = t - have;
        let dev = self.logits.device();
        let pad = |v: &Tensor, fill: Tensor| Tensor::cat(&[v, &fill], 1);
        let cells = more * g * g;
        Ok(RefinedMasks {
            query: pad(&self.query, Tensor::full(UNREFINED, (b, more), dev)?)?,
            boxes: pad(&self.boxes, Tensor::zeros((b, more, 4), DType::F32, dev)?)?,
            regions: pad(&self.regions, Tensor::zeros((b, more, 4), DType::F32, dev)?)?,
            logits: pad(
                &self.logits,
                Tensor::full(f32::NEG_INFINITY, (b, more, g, g), dev)?,
            )?,
            colours: self.colours.map(|mut c| {
                c.rgb
                    .iter_mut()
                    .for_each(|v| v.resize(v.len() + cells * 3, 0.0));
                c.chroma_distance
                    .iter_mut()
                    .for_each(|v| v.resize(v.len() + cells, f32::INFINITY));
                c
            }),
        })
    }

    /// Item-wise concatenation of parts computed on consecutive items.
    pub fn cat(parts: &[&RefinedMasks]) -> Result<RefinedMasks> {
        let cat = |f: fn(&RefinedMasks) -> &Tensor| -> Result<Tensor> {
            Tensor::cat(&parts.iter().map(|p| f(p)).collect::<Vec<_>>(), 0)
        };
        let colours: Option<Vec<CellColours>> = parts.iter().map(|p| p.colours.clone()).collect();
        Ok(RefinedMasks {
            query: cat(|p| &p.query)?,
            boxes: cat(|p| &p.boxes)?,
            regions: cat(|p| &p.regions)?,
            logits: cat(|p| &p.logits)?,
            colours: colours.map(CellColours::cat),
        })
    }

    /// The items at `index` (`[n]` u32), in that order.
    pub fn gather(&self, index: &Tensor) -> Result<RefinedMasks> {
        let rows: Vec<usize> = index
            .to_vec1::<u32>()?
            .into_iter()
            .map(|i| i as usize)
            .collect();
        let pick =
            |v: &[Vec<f32>]| -> Vec<Vec<f32>> { rows.iter().map(|&i| v[i].clone()).collect() };
        Ok(RefinedMasks {
            query: self.query.index_select(index, 0)?,
            boxes: self.boxes.index_select(index, 0)?,
            regions: self.regions.index_select(index, 0)?,
            logits: self.logits.index_select(index, 0)?,
            colours: self.colours.as_ref().map(|c| CellColours {
                rgb: pick(&c.rgb),
                chroma_distance: pick(&c.chroma_distance),
                palettes: pick(&c.palettes),
            }),
        })
    }
}

/// The refined queries' rows of the flattened `[B*K, ..]` tensors and what was picked with them.
struct Picked {
    rows: Tensor,
    n_all: usize,
    per_item: usize,
    /// `[B, T, 4]`
    boxes: Tensor,
    /// `[B*T, M]`
    coeffs: Tensor,
}

#[derive(Clone, Debug)]
pub struct MaskRefiner {
    cfg: MaskRefineConfig,
    fine_proj: Linear,
    gate: Linear,
    trunk_proj: Linear,
    /// 1x1 mixing of the stacked inputs down to `channels`, before the 3x3 convs (the shifted copies
    /// cost memory in proportion to their input width).
    mix: Linear,
    /// Palette features -> `channels`, added to `mix`; zero at first, so a head trained without them
    /// starts from its own predictions.
    palette_proj: Option<Linear>,
    /// Other-instance features -> `channels`, added to `mix`; zero at first, like `palette_proj`.
    others_proj: Option<Linear>,
    /// `[M, R*R]` the DCT decoder, for the other queries' masks (heads with `others`).
    mask_basis: Option<(Tensor, usize)>,
    convs: Vec<Conv3x3>,
    /// Residual dilated convs after `convs` (config `context`).
    context: Vec<Conv3x3>,
    /// `c -> 1`, zero at first (the head starts as the DCT mask).
    out: Linear,
    /// `[M, G*G]` DCT decoder sampled at the grid cells: coefficients -> the DCT mask on this head's
    /// grid over the enlarged region (decoding and bilinear sampling are both linear, so they fold
    /// into one matrix, built once).
    grid_basis: Tensor,
    /// `[G]` cell centres as offsets in (-0.5, 0.5) of the region.
    cell_offsets: Tensor,
}

/// The codec's `[M, R*R]` decoder sampled at the `g x g` cell centres of a region `expand` times the
/// box, as `[M, g*g]` (zero outside the box, like the sampling everywhere else).
fn grid_basis(
    codec: &MaskCodec,
    g: usize,
    expand: f32,
    dev: &candle_core::Device,
) -> Result<Tensor> {
    let mc = codec.config();
    let (m, r) = (mc.coefficients, mc.resolution);
    let basis = Tensor::from_vec(codec.basis(), (m, r * r, 1), dev)?;
    let at = |i: usize| ((i as f32 + 0.5) / g as f32 - 0.5) * expand + 0.5;
    let inner: Vec<f32> = (0..g)
        .flat_map(|i| (0..g).flat_map(move |j| [at(j), at(i)]))
        .collect();
    let inner = Tensor::from_vec(inner, (1, g * g, 2), dev)?
        .broadcast_as((m, g * g, 2))?
        .contiguous()?;
    bilinear_sample(&basis, r, r, &inner)?.reshape((m, g * g))
}

impl MaskRefiner {
    pub fn new(
        vb: VarBuilder,
        cfg: MaskRefineConfig,
        dim: usize,
        trunk_channels: usize,
        mask: MaskCodecConfig,
    ) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::msg)?;
        let c = cfg.channels;
        // Fine features, trunk features, RGB, DCT logit.
        let c_in = 2 * c + 3 + 1;
        let convs = (0..2)
            .map(|i| Conv3x3::new(vb.pp(format!("conv.{i}")), c, c))
            .collect::<Result<_>>()?;
        let context = (0..cfg.context)
            .map(|i| {
                // On the pooled grid a cell is two wide: dilations 1, 2, 4 reach as 2, 4, 8 do.
                let dilation = if cfg.context_pool { 1 << i } else { 2 << i };
                Conv3x3::dilated_zero(vb.pp(format!("context.{i}")), c, c, dilation)
            })
            .collect::<Result<_>>()?;
        let codec = MaskCodec::new(mask);
        Ok(Self {
            cfg,
            fine_proj: linear(vb.pp("fine_proj"), dim, c)?,
            gate: linear(vb.pp("gate"), dim, c)?,
            trunk_proj: linear(vb.pp("trunk_proj"), trunk_channels, c)?,
            mix: linear(vb.pp("mix"), c_in, c)?,
            palette_proj: if cfg.palette {
                Some(linear_const(
                    vb.pp("palette_proj"),
                    palette::DISTANCES,
                    c,
                    0.0,
                    0.0,
                )?)
            } else {
                None
            },
            others_proj: if cfg.others {
                Some(linear_const(
                    vb.pp("others_proj"),
                    other_instances::FEATURES,
                    c,
                    0.0,
                    0.0,
                )?)
            } else {
                None
            },
            mask_basis: if cfg.others {
                let r = codec.config().resolution;
                let m = codec.config().coefficients;
                Some((Tensor::from_vec(codec.basis(), (m, r * r), vb.device())?, r))
            } else {
                None
            },
            convs,
            context,
            out: linear_const(vb.pp("out"), c, 1, 0.0, 0.0)?,
            grid_basis: grid_basis(&codec, cfg.grid, cfg.expand, vb.device())?,
            cell_offsets: Tensor::from_vec(
                (0..cfg.grid)
                    .map(|i| (i as f32 + 0.5) / cfg.grid as f32 - 0.5)
                    .collect(),
                cfg.grid,
                vb.device(),
            )?,
        })
    }

    pub fn config(&self) -> MaskRefineConfig {
        self.cfg
    }

    /// The context convs on `h` (`[n, G, G, c]`, non-negative), each `relu(x + conv(x))`; with
    /// `context_pool` on the 2 x 2 mean of `h`, their change upsampled back and added to `h`. Zero
    /// convs leave `h` as it is either way.
    fn with_context(&self, h: &Tensor) -> Result<Tensor> {
        if !self.cfg.context_pool {
            let mut h = h.clone();
            for conv in &self.context {
                h = (&h + conv.forward(&h)?)?.relu()?;
            }
            return Ok(h);
        }
        let (n, g, _, c) = h.dims4()?;
        let half = g / 2;
        let pooled = (h.reshape((n, half, 2, half, 2, c))?.sum(4)?.sum(2)? * 0.25)?;
        let mut x = pooled.clone();
        for conv in &self.context {
            x = (&x + conv.forward(&x)?)?.relu()?;
        }
        let change = (x - pooled)?
            .reshape((n, half, 1, half, 1, c))?
            .broadcast_as((n, half, 2, half, 2, c))?
            .contiguous()?
            .reshape((n, g, g, c))?;
        (h + change)?.relu()
    }

    /// The trunk map as the head will read it. Without gradients it is projected to `channels`
    /// here, once per forward call for every item and scene (channels-last `[S, H*W, c]`, no bias):
    /// a point then reads `c` values instead of the trunk's channels-first ones. Training keeps the
    /// map as given and projects the samples, so the projection's gradient is taken per point.
    fn trunk_map(&self, trunk: &Tensor) -> Result<TrunkMap> {
        if self.trunk_proj.trainable() || trunk.dtype() != DType::F32 {
            return Ok(TrunkMap::AsGiven);
        }
        let (s, ct, th, tw) = trunk.dims4()?;
        let map = trunk
            .detach()
            .reshape((s, ct, th * tw))?
            .transpose(1, 2)?
            .contiguous()?;
        let weight_only = Linear::new(self.trunk_proj.weight().clone(), None);
        Ok(TrunkMap::Projected(weight_only.forward(&map)?))
    }

    /// `trunk_proj` of the trunk map at `points` (`[B, Q, 2]`) -> `[B, Q, c]`. On a projected map the
    /// bias is added after sampling, so points near the edge (whose corners off the map count zero)
    /// agree with projecting the samples.
    fn trunk_at(&self, x: &RefineInput, map: &TrunkMap, points: &Tensor) -> Result<Tensor> {
        let (_, _, th, tw) = x.trunk.dims4()?;
        match map {
            TrunkMap::AsGiven => {
                let trunk = bilinear_sample_shared(&x.trunk.detach(), th, tw, points, x.scene_of)?;
                self.trunk_proj.forward(&trunk)
            }
            TrunkMap::Projected(projected) => {
                let sampled = bilinear_sample_shared(projected, th, tw, points, x.scene_of)?;
                match self.trunk_proj.bias() {
                    Some(b) => sampled.broadcast_add(b),
                    None => Ok(sampled),
                }
            }
        }
    }

    /// `[n, G*G, palette::DISTANCES]` palette features at the grid points (no gradient: colours only).
    fn palette_input(
        &self,
        x: &RefineInput,
        points: &Tensor,
        n: usize,
        g: usize,
    ) -> Result<(Tensor, CellColours)> {
        let b = x.scene_of.len();
        if x.palettes.len() != b {
            candle_core::bail!(
                "mask refinement: this head matches colours and needs the SKU palettes \
                 ({} for {b} items: a model without colour match cannot use it)",
                x.palettes.len()
            );
        }
        let (_, _, ih, iw) = x.raw.dims4()?;
        let rgb = (bilinear_sample_shared(
            &x.raw.detach().to_dtype(DType::F32)?,
            ih,
            iw,
            points,
            x.scene_of,
        )? / 255.0)?;
        let per_item = rgb.dim(1)?;
        let mut feats = Vec::with_capacity(b * per_item * palette::DISTANCES);
        let mut cells = CellColours {
            rgb: Vec::with_capacity(b),
            chroma_distance: Vec::with_capacity(b),
            palettes: Vec::with_capacity(b),
        };
        for (i, pal) in x.palettes.iter().enumerate() {
            let pal = pal.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            let px = rgb.get(i)?.flatten_all()?.to_vec1::<f32>()?;
            let distances = palette::nearest_distances(&px, &pal);
            cells.chroma_distance.push(
                distances
                    .iter()
                    .skip(1)
                    .step_by(palette::DISTANCES)
                    .copied()
                    .collect(),
            );
            feats.extend(distances);
            cells.rgb.push(px);
            cells.palettes.push(pal);
        }
        let feats = Tensor::from_vec(feats, (n, g * g, palette::DISTANCES), x.raw.device())?;
        Ok((feats, cells))
    }

    /// `[n, G*G, other_instances::FEATURES]` where the item's other asked queries (`pick`) put their
    /// DCT masks, at the grid points of its first `refined` ones (no gradient: a cue, like the
    /// colours).
    fn others_input(
        &self,
        x: &RefineInput,
        pick: &Picked,
        refined: usize,
        points: &Tensor,
    ) -> Result<Tensor> {
        let Some((basis, resolution)) = &self.mask_basis else {
            candle_core::bail!("mask refinement: this head has no other-instance inputs");
        };
        let vec = |t: &Tensor| -> Result<Vec<f32>> {
            t.detach()
                .to_dtype(DType::F32)?
                .flatten_all()?
                .to_vec1::<f32>()
        };
        let masks = pick
            .coeffs
            .detach()
            .to_dtype(DType::F32)?
            .matmul(basis)?
            .clamp(0.0, 1.0)?;
        let scores = x
            .scores
            .detach()
            .reshape((pick.n_all, 1))?
            .index_select(&pick.rows, 0)?;
        let g2 = self.cfg.grid * self.cfg.grid;
        let feats = other_instances(
            &QueryMasks {
                per_item: pick.per_item,
                boxes: &vec(&pick.boxes)?,
                masks: &vec(&masks)?,
                resolution: *resolution,
                scores: &vec(&scores)?,
            },
            refined,
            &vec(points)?,
            g2,
        );
        let n = x.scene_of.len() * refined;
        Tensor::from_vec(feats, (n, g2, other_instances::FEATURES), points.device())
    }

    /// The `top` best queries of each row of `scores` `[B, K]`, best first, as `[B, T]` u32.
    pub fn top_queries(scores: &Tensor, top: usize) -> Result<Tensor> {
        let rows = scores.to_dtype(DType::F32)?.to_vec2::<f32>()?;
        let k = rows.first().map_or(0, Vec::len);
        let t = top.min(k);
        let mut idx = Vec::with_capacity(rows.len() * t);
        for r in &rows {
            let mut order: Vec<u32> = (0..r.len() as u32).collect();
            // NaN scores sort last rather than panicking.
            order.sort_by(|&a, &b| {
                let (x, y) = (r[a as usize], r[b as usize]);
                y.partial_cmp(&x)
                    .unwrap_or_else(|| x.is_nan().cmp(&y.is_nan()))
            });
            idx.extend_from_slice(&order[..t]);
        }
        Tensor::from_vec(idx, (rows.len(), t), scores.device())
    }

    /// Refines `x.query` of every item, [`chunking::REFINE_ITEMS_PER_PASS`] items at a time (items
    /// are independent: other-instance inputs look within an item only).
    pub fn forward(&self, x: &RefineInput) -> Result<RefinedMasks> {
        let b = x.objects.dim(0)?;
        let trunk = self.trunk_map(x.trunk)?;
        if b <= chunking::REFINE_ITEMS_PER_PASS {
            return self.forward_gated(x, &trunk);
        }
        let parts = chunking::in_pieces(b, chunking::REFINE_ITEMS_PER_PASS, |start, len| {
            let rows = |t: &Tensor| t.narrow(0, start, len);
            let part = RefineInput {
                fine: &rows(x.fine)?,
                fine_hw: x.fine_hw,
                trunk: x.trunk,
                image: x.image,
                raw: x.raw,
                scene_of: x.scene_of.get(start..start + len).unwrap_or(&[]),
                palettes: x.palettes.get(start..start + len).unwrap_or(&[]),
                objects: &rows(x.objects)?,
                boxes: &rows(x.boxes)?,
                coeffs: &rows(x.coeffs)?,
                scores: &rows(x.scores)?,
                query: &rows(x.query)?,
                min_score: x.min_score,
            };
            self.forward_gated(&part, &trunk)
        })?;
        RefinedMasks::cat(&parts.iter().collect::<Vec<_>>())
    }

    /// The slots of `x.query` worth refining at `x.min_score` (per item, up to its last query that
    /// reaches it; the most over the items), refined, and the rest padded [`UNREFINED`].
    fn forward_gated(&self, x: &RefineInput, trunk: &TrunkMap) -> Result<RefinedMasks> {
        let t = x.query.dim(1)?;
        let slots = if x.min_score > 0.0 && t > 0 {
            let scores = x.scores.detach().to_dtype(DType::F32)?.to_vec2::<f32>()?;
            let query = x.query.to_dtype(DType::U32)?.to_vec2::<u32>()?;
            scores
                .iter()
                .zip(&query)
                .map(|(s, q)| {
                    q.iter()
                        .rposition(|&k| s.get(k as usize).is_some_and(|&v| v >= x.min_score))
                        .map_or(0, |last| last + 1)
                })
                .max()
                .unwrap_or(0)
        } else {
            t
        };
        self.forward_items(x, slots, trunk)?.padded(t)
    }

    /// Refines the first `slots` queries of each item of `x.query`; all of `x.query` are the other
    /// instances the refined ones see.
    fn forward_items(
        &self,
        x: &RefineInput,
        slots: usize,
        trunk: &TrunkMap,
    ) -> Result<RefinedMasks> {
        let (b, k, d) = x.objects.dims3()?;
        let (qb, t_all) = x.query.dims2()?;
        if qb != b || x.scene_of.len() != b || slots > t_all {
            candle_core::bail!(
                "mask_refine: {qb} query rows ({slots} of {t_all} refined) and {} scene indices \
                 for {b} items",
                x.scene_of.len()
            );
        }
        let t = slots;
        let g = self.cfg.grid;
        let c = self.cfg.channels;
        let dev = x.objects.device();
        let n = b * t;
        if n == 0 {
            // No query to refine (an empty selection, or all gated): nothing to compute, every
            // query keeps its DCT mask. A head that compares colours still says so, with no cells,
            // or a batch holding this item would lose every other item's colours when joined.
            let colours = match self.palette_proj {
                Some(_) => Some(CellColours {
                    rgb: vec![Vec::new(); b],
                    chroma_distance: vec![Vec::new(); b],
                    palettes: x
                        .palettes
                        .iter()
                        .map(|p| p.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>())
                        .collect::<Result<_>>()?,
                }),
                None => None,
            };
            return Ok(RefinedMasks {
                query: Tensor::zeros((b, t), DType::U32, dev)?,
                boxes: Tensor::zeros((b, t, 4), DType::F32, dev)?,
                regions: Tensor::zeros((b, t, 4), DType::F32, dev)?,
                logits: Tensor::zeros((b, t, g, g), DType::F32, dev)?,
                colours,
            });
        }
        // Rows of the flattened [B*K, ..] tensors: every asked query, and the refined ones.
        let offsets = Tensor::arange(0u32, b as u32, dev)?
            .affine(k as f64, 0.0)?
            .reshape((b, 1))?;
        let query = x.query.to_dtype(DType::U32)?.narrow(1, 0, t)?;
        let rows_of = |q: &Tensor| q.broadcast_add(&offsets)?.flatten_all();
        let rows = rows_of(&query)?;
        let pick = |v: &Tensor, rows: &Tensor, width: usize| -> Result<Tensor> {
            v.detach().reshape((b * k, width))?.index_select(rows, 0)
        };
        let objects = pick(x.objects, &rows, d)?.reshape((b, t, d))?;
        let boxes = pick(x.boxes, &rows, 4)?.reshape((b, t, 4))?;
        let coeffs = pick(x.coeffs, &rows, x.coeffs.dim(2)?)?;
        let picked = if t == t_all {
            Picked {
                rows: rows.clone(),
                n_all: b * k,
                per_item: t,
                boxes: boxes.clone(),
                coeffs: coeffs.clone(),
            }
        } else {
            let all = rows_of(&x.query.to_dtype(DType::U32)?)?;
            Picked {
                n_all: b * k,
                per_item: t_all,
                boxes: pick(x.boxes, &all, 4)?.reshape((b, t_all, 4))?,
                coeffs: pick(x.coeffs, &all, x.coeffs.dim(2)?)?,
                rows: all,
            }
        };
        let e = self.cfg.expand as f64;
        let centre = boxes.narrow(2, 0, 2)?;
        let size = (boxes.narrow(2, 2, 2)? * e)?;
        let regions = Tensor::cat(&[&centre, &size], 2)?;

        // Cell centres: offsets in (-0.5, 0.5) of the region, x along a row.
        let ox = self
            .cell_offsets
            .reshape((1, 1, 1, g))?
            .broadcast_as((b, t, g, g))?;
        let oy = self
            .cell_offsets
            .reshape((1, 1, g, 1))?
            .broadcast_as((b, t, g, g))?;
        let col = |v: &Tensor, i: usize| -> Result<Tensor> { v.narrow(2, i, 1)?.unsqueeze(3) };
        let px = col(&regions, 0)?.broadcast_add(&ox.broadcast_mul(&col(&regions, 2)?)?)?;
        let py = col(&regions, 1)?.broadcast_add(&oy.broadcast_mul(&col(&regions, 3)?)?)?;
        let points = Tensor::stack(&[px, py], 4)?.reshape((b, t * g * g, 2))?;

        let (fh, fw) = x.fine_hw;
        let fine = self.fine_proj.forward(&x.fine.detach())?;
        let fine = bilinear_sample(&fine, fh, fw, &points)?.reshape((b, t, g * g, c))?;
        let gate = candle_nn::ops::sigmoid(&self.gate.forward(&objects)?)?.unsqueeze(2)?;
        let fine = fine.broadcast_mul(&gate)?.reshape((n, g * g, c))?;
        let trunk = self.trunk_at(x, trunk, &points)?.reshape((n, g * g, c))?;
        let (_, _, ih, iw) = x.image.dims4()?;
        let rgb = bilinear_sample_shared(&x.image.detach(), ih, iw, &points, x.scene_of)?
            .reshape((n, g * g, 3))?;

        // The DCT mask lives on the box; the grid covers the enlarged region around it.
        let coarse = coeffs
            .matmul(&self.grid_basis)?
            .reshape((n, g * g, 1))?
            .clamp(LOGIT_EPS, 1.0 - LOGIT_EPS)?;
        let coarse = (coarse.log()? - coarse.affine(-1.0, 1.0)?.log()?)?; // [n, G*G, 1]

        let stacked = Tensor::cat(&[&fine, &trunk, &rgb, &coarse], 2)?;
        let (palette, colour_cells) = match &self.palette_proj {
            Some(_) => {
                let (feats, cells) = self.palette_input(x, &points, n, g)?;
                (Some(feats), Some(cells))
            }
            None => (None, None),
        };
        let others = match &self.others_proj {
            Some(_) => Some(self.others_input(x, &picked, t, &points)?),
            None => None,
        };
        let deltas = chunking::in_pieces(n, chunking::REFINE_QUERIES_PER_CONV, |start, len| {
            let part = stacked.narrow(0, start, len)?;
            let mut h = self.mix.forward(&part)?;
            if let (Some(proj), Some(p)) = (&self.palette_proj, &palette) {
                h = (h + proj.forward(&p.narrow(0, start, len)?)?)?;
            }
            if let (Some(proj), Some(o)) = (&self.others_proj, &others) {
                h = (h + proj.forward(&o.narrow(0, start, len)?)?)?;
            }
            let mut h = h.relu()?.reshape((len, g, g, c))?;
            for conv in &self.convs {
                h = conv.forward(&h)?.relu()?;
            }
            if !self.context.is_empty() {
                h = self.with_context(&h)?;
            }
            self.out.forward(&h.reshape((len * g * g, c))?)
        })?;
        let delta = Tensor::cat(&deltas, 0)?;
        let logits = (delta.reshape((n, g * g, 1))? + coarse)?.reshape((b, t, g, g))?;
        Ok(RefinedMasks {
            query,
            boxes,
            regions,
            logits,
            colours: colour_cells,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::VarMap;

    fn head(vm: &VarMap, cfg: MaskRefineConfig) -> MaskRefiner {
        head_on(VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu), cfg)
    }

    /// The tests' head (fine features 16 wide, trunk 8) on any weights.
    fn head_on(vb: VarBuilder, cfg: MaskRefineConfig) -> MaskRefiner {
        MaskRefiner::new(vb, cfg, 16, 8, MaskCodecConfig::default()).unwrap()
    }

    #[test]
    fn top_queries_are_best_first_and_nan_last() -> Result<()> {
        let vm = VarMap::new();
        let h = head(&vm, MaskRefineConfig::default());
        let s = Tensor::from_slice(
            &[0.1f32, f32::NAN, 0.9, 0.5, 0.7, 0.2],
            (2, 3),
            &Device::Cpu,
        )?;
        assert_eq!(
            MaskRefiner::top_queries(&s, 3)?.to_vec2::<u32>()?,
            vec![vec![2, 0, 1], vec![1, 0, 2]]
        );
        // More asked for than there are queries: all of them.
        assert_eq!(MaskRefiner::top_queries(&s, 10)?.dims(), &[2, 3]);
        // No queries at all: nothing refined, no error.
        let none = Tensor::zeros((1, 0), DType::F32, &Device::Cpu)?;
        let q = MaskRefiner::top_queries(&none, 10)?;
        assert_eq!(q.dims(), &[1, 0]);
        let dev = Device::Cpu;
        let out = h.forward(&RefineInput {
            fine: &Tensor::zeros((1, 36, 16), DType::F32, &dev)?,
            fine_hw: (6, 6),
            trunk: &Tensor::zeros((1, 8, 12, 12), DType::F32, &dev)?,
            image: &Tensor::zeros((1, 3, 48, 48), DType::F32, &dev)?,
            raw: &Tensor::zeros((1, 3, 48, 48), DType::F32, &dev)?,
            scene_of: &[0],
            palettes: &[Tensor::zeros((1, 3), DType::F32, &dev)?],
            objects: &Tensor::zeros((1, 0, 16), DType::F32, &dev)?,
            boxes: &Tensor::zeros((1, 0, 4), DType::F32, &dev)?,
            coeffs: &Tensor::zeros((1, 0, 256), DType::F32, &dev)?,
            scores: &none,
            query: &q,
            min_score: 0.0,
        })?;
        assert_eq!(out.logits.dims(), &[1, 0, 32, 32]);
        Ok(())
    }

    #[test]
    fn untrained_head_is_the_dct_mask_on_the_enlarged_region() -> Result<()> {
        // With and without the palette and other-instance inputs (the first refinement checkpoints
        // have neither).
        // And with context convs, full size or pooled, which start at zero.
        for (palette, others, context, context_pool) in [
            (false, false, 0, false),
            (true, false, 0, false),
            (true, true, 0, false),
            (true, true, 3, false),
            (true, true, 3, true),
        ] {
            untrained_head_case(palette, others, context, context_pool)?;
        }
        Ok(())
    }

    fn untrained_head_case(
        palette: bool,
        others: bool,
        context: usize,
        context_pool: bool,
    ) -> Result<()> {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let cfg = MaskRefineConfig {
            grid: 20,
            channels: 8,
            expand: 1.25,
            palette,
            others,
            context,
            context_pool,
        };
        let h = head(&vm, cfg);
        assert_eq!(
            vm.all_vars().len(),
            14 + 2 * usize::from(palette) + 2 * usize::from(others) + 2 * context
        );
        let codec = MaskCodec::new(MaskCodecConfig::default());
        // Query 0: the whole box; query 1: its left half.
        let full = codec.encode(&vec![1.0; 64 * 64]);
        let left: Vec<f32> = (0..64 * 64).map(|i| f32::from(i % 64 < 32)).collect();
        let coeffs = [full, codec.encode(&left)].concat();
        let coeffs = Tensor::from_vec(coeffs, (1, 2, 256), &dev)?;
        let boxes = Tensor::from_slice(
            &[0.5f32, 0.5, 0.4, 0.4, 0.3, 0.6, 0.2, 0.5],
            (1, 2, 4),
            &dev,
        )?;
        let out = h.forward(&RefineInput {
            fine: &Tensor::randn(0f32, 1.0, (1, 36, 16), &dev)?,
            fine_hw: (6, 6),
            trunk: &Tensor::randn(0f32, 1.0, (1, 8, 12, 12), &dev)?,
            image: &Tensor::randn(0f32, 1.0, (1, 3, 48, 48), &dev)?,
            raw: &Tensor::rand(0f32, 255.0, (1, 3, 48, 48), &dev)?,
            scene_of: &[0],
            palettes: &[Tensor::rand(0f32, 1.0, (5, 3), &dev)?],
            objects: &Tensor::randn(0f32, 1.0, (1, 2, 16), &dev)?,
            boxes: &boxes,
            coeffs: &coeffs,
            scores: &Tensor::from_slice(&[0.9f32, 0.6], (1, 2), &dev)?,
            query: &Tensor::from_slice(&[1u32, 0], (1, 2), &dev)?,
            min_score: 0.0,
        })?;
        assert_eq!(out.logits.dims(), &[1, 2, 20, 20]);
        assert_eq!(out.query.to_vec2::<u32>()?, vec![vec![1, 0]]);
        let regions = out.regions.to_vec3::<f32>()?;
        assert!((regions[0][0][2] - 0.25).abs() < 1e-6 && (regions[0][1][2] - 0.5).abs() < 1e-6);
        let p = candle_nn::ops::sigmoid(&out.logits)?
            .flatten_from(2)?
            .to_vec3::<f32>()?;
        let p = |t: usize, y: usize, x: usize| p[0][t][y * 20 + x];
        // The box spans cells 2..18 of the 20 (a 1.25x region): its rim is background.
        for t in 0..2 {
            assert!(p(t, 0, 10) < 0.02 && p(t, 10, 0) < 0.02 && p(t, 19, 19) < 0.02);
        }
        // Refined slot 1 is query 0 (full box): inside is object.
        assert!(p(1, 10, 4) > 0.97 && p(1, 10, 15) > 0.97);
        // Slot 0 is query 1 (left half): left inside, right outside.
        assert!(p(0, 10, 4) > 0.9 && p(0, 10, 15) < 0.1);
        Ok(())
    }

    /// Serving's no-gradient path (the trunk projected before sampling, the shifted-matmul convs)
    /// gives the training path's masks, with every weight non-zero and boxes that reach past the
    /// canvas, for two items on two scenes.
    #[test]
    fn no_gradient_path_equals_the_graph_path() -> Result<()> {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let cfg = MaskRefineConfig {
            grid: 8,
            channels: 8,
            expand: 1.25,
            palette: true,
            others: true,
            context: 2,
            context_pool: true,
        };
        let graph = head(&vm, cfg);
        let mut plain = std::collections::HashMap::new();
        for (name, v) in vm.data().lock().unwrap().iter() {
            v.set(&Tensor::randn(0f32, 0.3, v.dims(), &dev)?)?;
            plain.insert(name.clone(), v.as_tensor().detach());
        }
        let served = head_on(VarBuilder::from_tensors(plain, DType::F32, &dev), cfg);
        // Variables take the graph path, plain tensors serving's.
        assert!(graph.trunk_proj.trainable() && !served.trunk_proj.trainable());
        let boxes = Tensor::from_slice(
            &[
                0.5f32, 0.5, 0.4, 0.4, 0.05, 0.9, 0.3, 0.4, 0.95, 0.1, 0.2, 0.3, //
                0.3, 0.6, 0.2, 0.5, 0.5, 0.5, 1.2, 1.1, 0.8, 0.8, 0.3, 0.3,
            ],
            (2, 3, 4),
            &dev,
        )?;
        let palettes = [
            Tensor::rand(0f32, 1.0, (5, 3), &dev)?,
            Tensor::rand(0f32, 1.0, (7, 3), &dev)?,
        ];
        let x = RefineInput {
            fine: &Tensor::randn(0f32, 1.0, (2, 36, 16), &dev)?,
            fine_hw: (6, 6),
            trunk: &Tensor::randn(0f32, 1.0, (2, 8, 12, 12), &dev)?,
            image: &Tensor::randn(0f32, 1.0, (2, 3, 48, 48), &dev)?,
            raw: &Tensor::rand(0f32, 255.0, (2, 3, 48, 48), &dev)?,
            scene_of: &[1, 0],
            palettes: &palettes,
            objects: &Tensor::randn(0f32, 1.0, (2, 3, 16), &dev)?,
            boxes: &boxes,
            coeffs: &Tensor::randn(0f32, 1.0, (2, 3, 256), &dev)?,
            scores: &Tensor::from_slice(&[0.9f32, 0.6, 0.3, 0.8, 0.7, 0.2], (2, 3), &dev)?,
            query: &Tensor::from_slice(&[1u32, 0, 2, 2, 0, 1], (2, 3), &dev)?,
            min_score: 0.0,
        };
        let (a, b) = (graph.forward(&x)?.logits, served.forward(&x)?.logits);
        assert_eq!(b.dims(), &[2, 3, 8, 8]);
        let diff = (&a - &b)?.abs()?.max_all()?.to_scalar::<f32>()?;
        let scale = a.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(
            diff < 1e-4 * scale.max(1.0),
            "{diff} (logits up to {scale})"
        );
        Ok(())
    }

    /// The pooled context equals the same convs run by hand on candle's NCHW 2 x 2 average pool and
    /// nearest upsampling, with weights that are not zero.
    #[test]
    fn pooled_context_is_pool_convs_upsample() -> Result<()> {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let cfg = MaskRefineConfig {
            grid: 8,
            channels: 4,
            context: 2,
            context_pool: true,
            ..Default::default()
        };
        let h = head(&vm, cfg);
        for (name, v) in vm.data().lock().unwrap().iter() {
            if name.starts_with("context.") {
                v.set(&Tensor::randn(0f32, 0.3, v.dims(), &dev)?)?;
            }
        }
        let x = Tensor::rand(0f32, 1.0, (3, 8, 8, 4), &dev)?;
        let got = h.with_context(&x)?;
        let nchw = x.permute((0, 3, 1, 2))?;
        let pooled = nchw.avg_pool2d(2)?.permute((0, 2, 3, 1))?.contiguous()?;
        let mut y = pooled.clone();
        for conv in &h.context {
            y = (&y + conv.forward(&y)?)?.relu()?;
        }
        let up = (y - &pooled)?
            .permute((0, 3, 1, 2))?
            .upsample_nearest2d(8, 8)?
            .permute((0, 2, 3, 1))?;
        let want = (x + up)?.relu()?;
        let diff = (got - want)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff < 1e-5, "{diff}");
        Ok(())
    }

    #[test]
    fn bad_sizes_are_refused() {
        for cfg in [
            MaskRefineConfig {
                grid: 2,
                ..Default::default()
            },
            MaskRefineConfig {
                channels: 0,
                ..Default::default()
            },
            MaskRefineConfig {
                expand: 0.5,
                ..Default::default()
            },
            MaskRefineConfig {
                expand: f32::NAN,
                ..Default::default()
            },
            MaskRefineConfig {
                context: 7,
                ..Default::default()
            },
            MaskRefineConfig {
                grid: 31,
                context: 1,
                context_pool: true,
                ..Default::default()
            },
        ] {
            assert!(cfg.validate().is_err(), "{cfg:?}");
        }
        MaskRefineConfig::default().validate().unwrap();
    }
}
