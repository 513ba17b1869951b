//! One Segment job, the same steps for the gRPC handler, the `segment` command and `eval`: the scene
//! (and, mirroring, its mirror) fitted onto the canvas, and how the SKUs' photos must be shown for it
//! (grey for a monochrome bin); one network item per (view, SKU); raw detections merged back per
//! SKU, post-processed and arbitrated between the SKUs.

use std::sync::Arc;

use anyhow::Result;
use image::RgbImage;

use crate::inference::instance::Instance;
use crate::inference::monochrome::PatchView;
use crate::inference::pipeline::{Pipeline, Scene, SegmentItem};
use crate::inference::postprocess::{Letterbox, PostprocessConfig, RawDetections};
use crate::inference::verification::{self, ImageFeatures};
use crate::inference::{arbitration, mirror, occupancy};
use crate::model::net::PatchEmbedding;

pub struct SegmentJob {
    /// The scene, then (mirroring) the scene mirrored left-right.
    views: Vec<Arc<Scene>>,
    embeddings: Vec<Arc<PatchEmbedding>>,
    /// The scene's keypoints, when the operating point verifies instances and a SKU has photos' ones.
    features: Option<ImageFeatures>,
    /// How the SKUs' photos must be shown for this scene ([`Pipeline::view_for`]).
    patch_view: PatchView,
}

impl SegmentJob {
    /// Fits `image` onto the canvas (and its mirror with `mirror`) for these SKUs, in this order,
    /// embedded in the view the scene needs ([`Pipeline::view_for`], kept as
    /// [`SegmentJob::patch_view`]). A caller that fetched them before it saw the image (the gRPC
    /// handler answers unknown SKUs before decoding) swaps in that view's embeddings with
    /// [`SegmentJob::use_embeddings`] before taking the items.
    pub fn prepare(
        pipeline: &Pipeline,
        image: &RgbImage,
        embeddings: Vec<Arc<PatchEmbedding>>,
        mirror: bool,
    ) -> Result<Self> {
        let mut views = vec![Arc::new(pipeline.prepare_scene(image)?)];
        if mirror {
            let flipped = image::imageops::flip_horizontal(image);
            views.push(Arc::new(pipeline.prepare_scene(&flipped)?));
        }
        let verifies = pipeline.inference().local_features.is_some()
            && embeddings.iter().any(|e| !e.local.is_empty());
        let features = verifies.then(|| ImageFeatures::of_scene(image));
        Ok(Self {
            views,
            embeddings,
            features,
            patch_view: pipeline.view_for(image),
        })
    }

    /// How the SKUs' photos must be shown to the network for this scene.
    pub fn patch_view(&self) -> PatchView {
        self.patch_view
    }

    /// The same SKUs' embeddings in [`SegmentJob::patch_view`], in the same order.
    pub fn use_embeddings(&mut self, embeddings: Vec<Arc<PatchEmbedding>>) -> Result<()> {
        anyhow::ensure!(
            embeddings.len() == self.embeddings.len(),
            "{} embeddings for {} SKUs",
            embeddings.len(),
            self.embeddings.len()
        );
        self.embeddings = embeddings;
        Ok(())
    }

    /// Network items: every SKU on the scene, then every SKU on the mirror. Each is one item of work,
    /// so a batcher's sizes and queue bound count the real cost. `score_threshold`: the lowest score
    /// [`SegmentJob::finish`] will keep.
    pub fn items(&self, score_threshold: f32) -> Vec<SegmentItem> {
        self.views
            .iter()
            .flat_map(|v| {
                self.embeddings.iter().map(move |e| SegmentItem {
                    scene: v.clone(),
                    embedding: e.clone(),
                    score_threshold,
                })
            })
            .collect()
    }

    pub fn letterbox(&self) -> &Letterbox {
        &self.views[0].letterbox
    }

    /// Raw detections of [`SegmentJob::items`], in that order -> instances per SKU in the order the
    /// SKUs were given, best first, re-scored by pixel occupancy when `cfg.occupancy_decay` is set
    /// (between SKUs when `cfg.cross_sku` is set too), else arbitrated between SKUs when that is.
    pub fn finish(
        &self,
        pipeline: &Pipeline,
        raws: Vec<RawDetections>,
        cfg: &PostprocessConfig,
    ) -> Vec<Vec<Instance>> {
        let raws = self.merge_views(pipeline, raws);
        // Instances weigh on each other before the cap: one pushed down makes room for the next, so a
        // caller that asks for the best N gets the first N of the whole answer.
        let competes = cfg.occupancy_decay.is_some() || cfg.cross_sku.is_some();
        let each = PostprocessConfig {
            max_instances: if competes { 0 } else { cfg.max_instances },
            ..*cfg
        };
        let mut per_sku: Vec<Vec<Instance>> = raws
            .iter()
            .map(|r| pipeline.postprocess(r, self.letterbox(), &each))
            .collect();
        match (cfg.occupancy_decay, &cfg.cross_sku) {
            (Some(decay), c) => {
                occupancy::rescore(&mut per_sku, decay, c.is_some(), cfg.score_threshold)
            }
            (None, Some(c)) => arbitration::arbitrate(&mut per_sku, c, cfg.score_threshold),
            (None, None) => {}
        }
        if cfg.max_instances > 0 {
            for list in per_sku.iter_mut() {
                list.truncate(cfg.max_instances);
            }
        }
        if let (Some(scene), Some(c)) = (&self.features, &pipeline.inference().local_features) {
            for (instances, sku) in per_sku.iter_mut().zip(&self.embeddings) {
                verification::verify(instances, sku, scene, c, cfg.score_threshold);
            }
        }
        per_sku
    }

    /// The whole job on `pipeline` directly (no batcher), `skus_per_pass` SKUs per forward pass with
    /// their mirrored views.
    pub fn run(
        &self,
        pipeline: &Pipeline,
        cfg: &PostprocessConfig,
        skus_per_pass: usize,
    ) -> Result<Vec<Vec<Instance>>> {
        let n = self.embeddings.len();
        let mut per_view: Vec<Vec<RawDetections>> = vec![Vec::with_capacity(n); self.views.len()];
        for start in (0..n).step_by(skus_per_pass.max(1)) {
            let skus = &self.embeddings[start..n.min(start + skus_per_pass.max(1))];
            let items: Vec<(&Scene, &PatchEmbedding)> = self
                .views
                .iter()
                .flat_map(|v| skus.iter().map(move |e| (v.as_ref(), e.as_ref())))
                .collect();
            let mut raws = pipeline.infer(&items, cfg.score_threshold)?.into_iter();
            for view in per_view.iter_mut() {
                view.extend(raws.by_ref().take(skus.len()));
            }
        }
        Ok(self.finish(pipeline, per_view.concat(), cfg))
    }

    /// One list per SKU on the scene: the mirror's detections mapped back and joined to the scene's.
    fn merge_views(&self, pipeline: &Pipeline, mut raws: Vec<RawDetections>) -> Vec<RawDetections> {
        let n = self.embeddings.len();
        if raws.len() <= n {
            return raws;
        }
        let letterbox = self.letterbox();
        let extent = letterbox.resized_size().0 as f32 / letterbox.canvas_width.max(1) as f32;
        let mirrored = raws.split_off(n);
        raws.into_iter()
            .zip(mirrored)
            .map(|(a, mut b)| {
                mirror::unmirror(&mut b, extent, pipeline.codec());
                mirror::join(a, b)
            })
            .collect()
    }
}
