//! One loaded checkpoint and its operating point, shared by the service, `segment` and `eval`:
//! patches -> embedding; scene -> canvas tensor; batched forward + scoring -> raw detections;
//! raw detections -> instances. A Segment call's steps in order are `inference::job`.

use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use image::RgbImage;

use crate::inference::config::InferenceConfig;
use crate::inference::instance::Instance;
use crate::inference::monochrome::{self, PatchView};
use crate::inference::postprocess::{self, Letterbox, PostprocessConfig, RawDetections, SoftMask};
use crate::inference::scoring;
use crate::inference::verification;
use crate::local_features::sift::Keypoints;
use crate::model::checkpoint;
use crate::model::colour_match::ColourMatch;
use crate::model::config::ModelConfig;
use crate::model::dct::MaskCodec;
use crate::model::mask_refine::RefinedMasks;
use crate::model::net::{PatchEmbedding, SkuPatchNet};
use crate::model::preprocess;

/// One patch photo ready to embed: the network's input tensor and, when the operating point
/// verifies instances, the photo's local features.
pub struct PreparedPatch {
    tensor: Tensor,
    keypoints: Option<Keypoints>,
}

/// A scene fitted onto the model canvas, ready to batch.
#[derive(Debug, Clone)]
pub struct Scene {
    /// `[3, H, W]` raw RGB 0..255 on the canvas.
    pub tensor: Tensor,
    pub letterbox: Letterbox,
}

pub struct Pipeline {
    net: SkuPatchNet,
    model_id: String,
    codec: MaskCodec,
    device: Device,
    inference: InferenceConfig,
}

impl Pipeline {
    pub fn load(dir: &Path) -> Result<Self> {
        let device = Device::Cpu;
        let loaded = checkpoint::load(dir, &device)
            .with_context(|| format!("loading the checkpoint in {}", dir.display()))?;
        let inference = InferenceConfig::load(dir)?;
        Ok(Self::from_parts(
            loaded.net,
            loaded.model_id,
            device,
            inference,
        ))
    }

    pub fn from_parts(
        net: SkuPatchNet,
        model_id: String,
        device: Device,
        inference: InferenceConfig,
    ) -> Self {
        let codec = MaskCodec::new(net.config().mask);
        Self {
            net,
            model_id,
            codec,
            device,
            inference,
        }
    }

    pub fn model_id(&self) -> &str {
        &self.model_id
    }

    /// The operating point every call runs at.
    pub fn inference(&self) -> &InferenceConfig {
        &self.inference
    }

    /// Runs at another operating point from now on (`eval` and `serve` overrides). The model id stays:
    /// embeddings do not depend on it.
    pub fn set_inference(&mut self, cfg: InferenceConfig) {
        self.inference = cfg;
    }

    pub fn codec(&self) -> &MaskCodec {
        &self.codec
    }

    pub fn config(&self) -> &ModelConfig {
        self.net.config()
    }

    pub fn net(&self) -> &SkuPatchNet {
        &self.net
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// N-to-1 fused embedding of one SKU's patches.
    pub fn embed_patches(&self, patches: &[RgbImage]) -> Result<PatchEmbedding> {
        self.embed_patches_as(patches, PatchView::Colour)
    }

    /// [`Pipeline::embed_patches`] with the photos shown in `view`.
    pub fn embed_patches_as(
        &self,
        patches: &[RgbImage],
        view: PatchView,
    ) -> Result<PatchEmbedding> {
        let prepared: Vec<PreparedPatch> = patches
            .iter()
            .map(|p| self.prepare_patch_as(p, view))
            .collect();
        self.embed_prepared(prepared)
    }

    /// How the SKUs' photos are shown to the network for this scene: grey copies for a monochrome
    /// bin when the operating point says so, else as registered.
    pub fn view_for(&self, scene: &RgbImage) -> PatchView {
        if self.inference.luma_patches_for_monochrome && monochrome::is_monochrome(scene) {
            PatchView::Luma
        } else {
            PatchView::Colour
        }
    }

    /// One patch photo as the network's input and its local features: lets a caller drop each
    /// full-size photo as soon as it is converted (32 photos at the 16 MP limit are 1.5 GB decoded
    /// at once). Keypoints only when verification is on, so a registration pays for them only when
    /// they are used; an embedding stored without them is recomputed when a server that verifies
    /// first needs it ([`Pipeline::lacks_local_features`]).
    pub fn prepare_patch_as(&self, patch: &RgbImage, view: PatchView) -> PreparedPatch {
        let patch = view.apply(patch);
        PreparedPatch {
            tensor: preprocess::patch_to_tensor(&patch, self.config().patch_size),
            keypoints: self
                .inference
                .local_features
                .is_some()
                .then(|| verification::photo_keypoints(&patch)),
        }
    }

    /// True when this operating point verifies instances but `emb` was stored without its photos'
    /// keypoints (embedded while verification was off, or before embedding format 3).
    pub fn lacks_local_features(&self, emb: &PatchEmbedding) -> bool {
        self.inference.local_features.is_some() && emb.local.is_empty()
    }

    /// [`Pipeline::embed_patches`] on photos from [`Pipeline::prepare_patch_as`].
    pub fn embed_prepared(&self, patches: Vec<PreparedPatch>) -> Result<PatchEmbedding> {
        anyhow::ensure!(!patches.is_empty(), "no patches to embed");
        let (tensors, local): (Vec<Tensor>, Vec<_>) =
            patches.into_iter().map(|p| (p.tensor, p.keypoints)).unzip();
        let batch = Tensor::stack(&tensors, 0)?;
        let mut emb = self.net.embed_patches(&batch)?;
        emb.local = local.into_iter().flatten().collect();
        Ok(emb)
    }

    pub fn embedding_from_bytes(&self, bytes: &[u8]) -> Result<PatchEmbedding> {
        Ok(PatchEmbedding::from_bytes(bytes, &self.device)?)
    }

    pub fn prepare_scene(&self, image: &RgbImage) -> Result<Scene> {
        let (tensor, letterbox) = preprocess::image_to_canvas(image, self.config().canvas);
        Ok(Scene { tensor, letterbox })
    }

    /// One batched forward pass over (scene, SKU embedding) items; one result per item. The caller
    /// keeps only detections scoring at least `score_threshold` (0: all of them); queries that cannot
    /// reach it keep their coarse masks, which saves their refinement.
    pub fn infer(
        &self,
        items: &[(&Scene, &PatchEmbedding)],
        score_threshold: f32,
    ) -> Result<Vec<RawDetections>> {
        if items.is_empty() {
            return Ok(Vec::new());
        }
        // Items of one request share one Scene: its trunk pass runs once for all its SKUs.
        let mut scenes: Vec<&Scene> = Vec::new();
        let mut scene_of = Vec::with_capacity(items.len());
        for (scene, _) in items {
            let i = match scenes.iter().position(|s| std::ptr::eq(*s, *scene)) {
                Some(i) => i,
                None => {
                    scenes.push(scene);
                    scenes.len() - 1
                }
            };
            scene_of.push(i);
        }
        let images: Vec<&Tensor> = scenes.iter().map(|s| &s.tensor).collect();
        let images = Tensor::stack(&images, 0)?;
        let embeddings: Vec<&PatchEmbedding> = items.iter().map(|(_, e)| *e).collect();
        let pred = self.net.forward_scenes(
            &images,
            &scene_of,
            &embeddings,
            &self.inference.forward_options_keeping(score_threshold),
        )?;
        let rows_per_photo = ColourMatch::palette_rows(self.config().patch_size as usize);
        let scores = scoring::scores(
            &pred,
            self.inference.score,
            self.inference.colour_rescore.as_ref(),
            rows_per_photo,
        )?;
        let boxes = pred.boxes.to_vec3::<f32>()?;
        let masks = pred.masks.to_vec3::<f32>()?;
        let mut refined = match &pred.refined {
            Some(r) => soft_masks(r, scores.first().map_or(0, Vec::len))?,
            None => Vec::new(),
        }
        .into_iter();
        Ok(scores
            .into_iter()
            .zip(boxes)
            .zip(masks)
            .map(|((scores, boxes), mask_coeffs)| RawDetections {
                scores,
                boxes: boxes
                    .into_iter()
                    .map(|b| [b[0], b[1], b[2], b[3]])
                    .collect(),
                mask_coeffs,
                refined: refined.next().unwrap_or_default(),
            })
            .collect())
    }

    pub fn postprocess(
        &self,
        raw: &RawDetections,
        letterbox: &Letterbox,
        cfg: &PostprocessConfig,
    ) -> Vec<Instance> {
        postprocess::instances(raw, letterbox, &self.codec, cfg)
    }

    /// Post-processing at this checkpoint's operating point: its score and mask thresholds and mask
    /// parts, mask NMS and pixel occupancy, and the default cross-SKU arbitration.
    pub fn postprocess_defaults(&self) -> PostprocessConfig {
        PostprocessConfig {
            nms_iou: Some(self.inference.default_nms_iou()),
            score_threshold: self.inference.default_score_threshold(),
            mask_threshold: self.inference.default_mask_threshold(),
            mask_min_part: self.inference.mask_min_part,
            occupancy_decay: self.inference.occupancy_decay,
            ..PostprocessConfig::default()
        }
    }
}

/// Per item, per query (`k` of them), the refined mask as probabilities, `None` for queries the head
/// did not refine.
fn soft_masks(r: &RefinedMasks, k: usize) -> Result<Vec<Vec<Option<SoftMask>>>> {
    let (_, _, g, _) = r.logits.dims4()?;
    let query = r.query.to_vec2::<u32>()?;
    let regions = r.regions.to_vec3::<f32>()?;
    let probs = candle_nn::ops::sigmoid(&r.logits)?
        .flatten_from(2)?
        .to_vec3::<f32>()?;
    Ok(query
        .into_iter()
        .zip(regions)
        .zip(probs)
        .map(|((query, regions), probs)| {
            let mut out = vec![None; k];
            for ((q, region), probs) in query.into_iter().zip(regions).zip(probs) {
                if let Some(slot) = out.get_mut(q as usize) {
                    *slot = Some(SoftMask {
                        grid: g,
                        region: [region[0], region[1], region[2], region[3]],
                        probs,
                    });
                }
            }
            out
        })
        .collect())
}

/// The batcher's runner: owns a handle on the pipeline on the model worker thread.
pub struct SegmentRunner {
    pub pipeline: Arc<Pipeline>,
}

/// One (scene, SKU) item of a Segment call.
pub struct SegmentItem {
    pub scene: Arc<Scene>,
    pub embedding: Arc<PatchEmbedding>,
    /// The lowest score its caller keeps.
    pub score_threshold: f32,
}

impl crate::batcher::BatchRunner for SegmentRunner {
    type Item = SegmentItem;
    type Output = RawDetections;

    fn run(&mut self, items: Vec<SegmentItem>) -> Vec<Result<RawDetections>> {
        let pairs: Vec<(&Scene, &PatchEmbedding)> = items
            .iter()
            .map(|i| (i.scene.as_ref(), i.embedding.as_ref()))
            .collect();
        // One forward pass for the batch: it keeps what its most demanding caller keeps.
        let threshold = items
            .iter()
            .map(|i| i.score_threshold)
            .fold(f32::INFINITY, f32::min);
        match self.pipeline.infer(&pairs, threshold.max(0.0)) {
            Ok(v) => v.into_iter().map(Ok).collect(),
            Err(e) => {
                let msg = format!("{e:#}");
                items
                    .iter()
                    .map(|_| Err(anyhow::anyhow!(msg.clone())))
                    .collect()
            }
        }
    }
}
