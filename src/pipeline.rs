//! The whole inference path on one loaded checkpoint, shared by the service, `segment` and `eval`:
//! patches -> embedding; scene -> canvas tensor; batched forward -> raw detections -> instances.

use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use image::RgbImage;

use crate::model::checkpoint;
use crate::model::config::ModelConfig;
use crate::model::dct::MaskCodec;
use crate::model::mask_refine::RefinedMasks;
use crate::model::net::{PatchEmbedding, SkuPatchNet};
use crate::model::preprocess;
use crate::postprocess::{self, Instance, Letterbox, PostprocessConfig, RawDetections, SoftMask};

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
}

impl Pipeline {
    pub fn load(dir: &Path) -> Result<Self> {
        let device = Device::Cpu;
        let loaded = checkpoint::load(dir, &device)
            .with_context(|| format!("loading the checkpoint in {}", dir.display()))?;
        Ok(Self::from_parts(loaded.net, loaded.model_id, device))
    }

    pub fn from_parts(net: SkuPatchNet, model_id: String, device: Device) -> Self {
        let codec = MaskCodec::new(net.config().mask);
        Self {
            net,
            model_id,
            codec,
            device,
        }
    }

    pub fn model_id(&self) -> &str {
        &self.model_id
    }

    /// See [`SkuPatchNet::set_score_rule`].
    pub fn set_score_rule(&mut self, rule: crate::model::config::ScoreRule) {
        self.net.set_score_rule(rule);
    }

    /// See [`SkuPatchNet::set_refine_top`].
    pub fn set_refine_top(&mut self, top: usize) {
        self.net.set_refine_top(top);
    }

    /// See [`SkuPatchNet::set_colour_rescore`].
    pub fn set_colour_rescore(
        &mut self,
        rescore: Option<crate::model::colour_rescore::ColourRescoreConfig>,
    ) {
        self.net.set_colour_rescore(rescore);
    }

    /// See [`SkuPatchNet::set_selection_nms`].
    pub fn set_selection_nms(&mut self, iou: f32) {
        self.net.set_selection_nms(iou);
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
        let tensors: Vec<Tensor> = patches.iter().map(|p| self.patch_tensor(p)).collect();
        self.embed_patch_tensors(&tensors)
    }

    /// One patch photo as the network's input: lets a caller drop each full-size photo as soon as it
    /// is converted (32 photos at the 16 MP limit are 1.5 GB decoded at once).
    pub fn patch_tensor(&self, patch: &RgbImage) -> Tensor {
        preprocess::patch_to_tensor(patch, self.config().patch_size)
    }

    /// [`Pipeline::embed_patches`] on tensors from [`Pipeline::patch_tensor`].
    pub fn embed_patch_tensors(&self, tensors: &[Tensor]) -> Result<PatchEmbedding> {
        anyhow::ensure!(!tensors.is_empty(), "no patches to embed");
        let batch = Tensor::stack(tensors, 0)?;
        Ok(self.net.embed_patches(&batch)?)
    }

    pub fn embedding_to_bytes(&self, e: &PatchEmbedding) -> Vec<u8> {
        e.to_bytes()
    }

    pub fn embedding_from_bytes(&self, bytes: &[u8]) -> Result<PatchEmbedding> {
        Ok(PatchEmbedding::from_bytes(bytes, &self.device)?)
    }

    pub fn prepare_scene(&self, image: &RgbImage) -> Result<Scene> {
        let (tensor, letterbox) = preprocess::image_to_canvas(image, self.config().canvas);
        Ok(Scene { tensor, letterbox })
    }

    /// The scene and, for test-time mirroring ([`crate::tta`]), the scene mirrored left-right: run
    /// the mirror like the scene itself and merge each SKU's two results with
    /// [`Pipeline::merge_mirrored`].
    pub fn prepare_views(&self, image: &RgbImage, mirror: bool) -> Result<(Scene, Option<Scene>)> {
        let scene = self.prepare_scene(image)?;
        let mirrored = match mirror {
            true => Some(self.prepare_scene(&image::imageops::flip_horizontal(image))?),
            false => None,
        };
        Ok((scene, mirrored))
    }

    /// Detections of `n` SKUs on a scene, followed (when mirroring) by the same SKUs' on its mirror
    /// ([`Pipeline::prepare_views`]) -> one list per SKU on the scene ([`crate::tta`]).
    pub fn merge_mirrored(
        &self,
        mut raws: Vec<RawDetections>,
        n: usize,
        letterbox: &Letterbox,
    ) -> Vec<RawDetections> {
        if raws.len() <= n {
            return raws;
        }
        let extent = letterbox.resized_size().0 as f32 / letterbox.canvas_width.max(1) as f32;
        let views = raws.split_off(n);
        raws.into_iter()
            .zip(views)
            .map(|(a, mut b)| {
                crate::tta::unmirror(&mut b, extent, &self.codec);
                crate::tta::join(a, b)
            })
            .collect()
    }

    /// One batched forward pass over (scene, SKU embedding) items; one result per item.
    pub fn infer(&self, items: &[(&Scene, &PatchEmbedding)]) -> Result<Vec<RawDetections>> {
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
        let pred = self.net.forward_scenes(&images, &scene_of, &embeddings)?;
        let scores = self.net.scores(&pred)?.to_vec2::<f32>()?;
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

    /// Post-processing at this checkpoint's operating point: its score and mask thresholds, the
    /// default NMS and cross-SKU arbitration.
    pub fn postprocess_defaults(&self) -> PostprocessConfig {
        PostprocessConfig {
            score_threshold: self.config().default_score_threshold(),
            mask_threshold: self.config().default_mask_threshold(),
            ..PostprocessConfig::default()
        }
    }

    /// The raw detections of one scene's SKUs (one per SKU) -> instances per SKU, in the same order, with
    /// cross-SKU arbitration ([`crate::arbitration`]) when `cfg.cross_sku` is set.
    pub fn postprocess_scene(
        &self,
        raws: &[RawDetections],
        letterbox: &Letterbox,
        cfg: &PostprocessConfig,
    ) -> Vec<Vec<Instance>> {
        let mut per_sku: Vec<Vec<Instance>> = raws
            .iter()
            .map(|r| self.postprocess(r, letterbox, cfg))
            .collect();
        if let Some(c) = &cfg.cross_sku {
            crate::arbitration::arbitrate(&mut per_sku, c, cfg.score_threshold);
        }
        per_sku
    }

    /// Raw detections of several SKUs on one scene in one pass; with `mirrored` (the scene's
    /// mirror, [`Pipeline::prepare_views`]) each SKU also on the mirror, merged back per SKU.
    pub fn infer_scene(
        &self,
        scene: &Scene,
        mirrored: Option<&Scene>,
        embeddings: &[&PatchEmbedding],
    ) -> Result<Vec<RawDetections>> {
        let mut items: Vec<_> = embeddings.iter().map(|e| (scene, *e)).collect();
        if let Some(m) = mirrored {
            items.extend(embeddings.iter().map(|e| (m, *e)));
        }
        let raws = self.infer(&items)?;
        Ok(self.merge_mirrored(raws, embeddings.len(), &scene.letterbox))
    }

    /// Scene + several SKUs, whole pipeline, instances per SKU in the order given; `mirror`: also on
    /// the mirrored scene ([`crate::tta`]).
    pub fn segment(
        &self,
        image: &RgbImage,
        embeddings: &[&PatchEmbedding],
        cfg: &PostprocessConfig,
        mirror: bool,
    ) -> Result<Vec<Vec<Instance>>> {
        let (scene, mirrored) = self.prepare_views(image, mirror)?;
        let raws = self.infer_scene(&scene, mirrored.as_ref(), embeddings)?;
        Ok(self.postprocess_scene(&raws, &scene.letterbox, cfg))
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
}

impl crate::batcher::BatchRunner for SegmentRunner {
    type Item = SegmentItem;
    type Output = RawDetections;

    fn run(&mut self, items: Vec<SegmentItem>) -> Vec<Result<RawDetections>> {
        let pairs: Vec<(&Scene, &PatchEmbedding)> = items
            .iter()
            .map(|i| (i.scene.as_ref(), i.embedding.as_ref()))
            .collect();
        match self.pipeline.infer(&pairs) {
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

/// `SegmentResponse` in proto3's JSON mapping (what grpcurl prints), for the offline `segment` command.
pub fn response_json(
    sku_id: &str,
    instances: &[Instance],
    image: &RgbImage,
    model_id: &str,
) -> serde_json::Value {
    let instances: Vec<serde_json::Value> = instances
        .iter()
        .map(|i| {
            serde_json::json!({
                "skuId": sku_id,
                "score": i.score,
                "box": {"x": i.bbox[0], "y": i.bbox[1], "width": i.bbox[2], "height": i.bbox[3]},
                "mask": {"height": i.mask.height, "width": i.mask.width, "counts": i.mask.to_compressed(), "area": i.mask.area()},
                "rotatedBox": {
                    "centerX": i.rotated_box.center_x, "centerY": i.rotated_box.center_y,
                    "width": i.rotated_box.width, "height": i.rotated_box.height, "angleDeg": i.rotated_box.angle_deg,
                },
            })
        })
        .collect();
    serde_json::json!({
        "instances": instances,
        "imageWidth": image.width(),
        "imageHeight": image.height(),
        "modelId": model_id,
    })
}

/// The scene with each instance's mask tinted in its own colour and its box outlined, for a person to check.
pub fn overlay(image: &RgbImage, instances: &[Instance]) -> RgbImage {
    const COLOURS: [[u8; 3]; 8] = [
        [255, 64, 64],
        [64, 220, 64],
        [64, 128, 255],
        [255, 200, 0],
        [255, 0, 255],
        [0, 230, 230],
        [255, 128, 0],
        [160, 90, 255],
    ];
    let mut out = image.clone();
    let (w, h) = image.dimensions();
    for (k, inst) in instances.iter().enumerate() {
        let c = COLOURS[k % COLOURS.len()];
        let mask = inst.mask.to_mask();
        for (idx, &m) in mask.iter().enumerate() {
            if m != 0 {
                let p = out.get_pixel_mut(idx as u32 % w, idx as u32 / w);
                for (v, &t) in p.0.iter_mut().zip(&c) {
                    *v = ((*v as u16 + t as u16) / 2) as u8;
                }
            }
        }
        let [x, y, bw, bh] = inst.bbox;
        let (x0, y0) = (x.max(0.0) as u32, y.max(0.0) as u32);
        let (x1, y1) = (((x + bw) as u32).min(w - 1), ((y + bh) as u32).min(h - 1));
        for xx in x0..=x1 {
            out.put_pixel(xx, y0.min(h - 1), image::Rgb(c));
            out.put_pixel(xx, y1, image::Rgb(c));
        }
        for yy in y0..=y1 {
            out.put_pixel(x0.min(w - 1), yy, image::Rgb(c));
            out.put_pixel(x1, yy, image::Rgb(c));
        }
    }
    out
}
