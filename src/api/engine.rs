//! The loaded model behind the services: the pipeline, its batcher, and how a SKU's embedding for this
//! model is found (memory LRU, SQLite) or computed from the stored patches after a checkpoint change.

use std::sync::Arc;

use image::RgbImage;

use super::admission::DecodePool;
use super::error::ApiError;
use crate::batcher::{Batcher, BatcherConfig};
use crate::imageio::{self, DecodeLimits};
use crate::model::net::PatchEmbedding;
use crate::pipeline::{Pipeline, SegmentItem, SegmentRunner};
use crate::postprocess::RawDetections;
use crate::store::{Embedding, Store};

/// Limits for patch photos: a product photo, not a scene.
pub const PATCH_LIMITS: DecodeLimits = DecodeLimits {
    max_pixels: 16_000_000,
    min_side: 8,
};

pub struct Engine {
    pub pipeline: Arc<Pipeline>,
    pub batcher: Batcher<SegmentItem, RawDetections>,
    /// Patch photos decode in the same bounded pool as scenes.
    decode: Arc<DecodePool>,
}

impl Engine {
    pub fn new(pipeline: Arc<Pipeline>, cfg: BatcherConfig, decode: Arc<DecodePool>) -> Self {
        let batcher = Batcher::new(
            cfg,
            SegmentRunner {
                pipeline: pipeline.clone(),
            },
        );
        Self {
            pipeline,
            batcher,
            decode,
        }
    }

    pub fn model_id(&self) -> &str {
        self.pipeline.model_id()
    }

    /// Runs the model once so the first client call does not pay for lazy initialisation.
    pub fn warm_up(&self) -> anyhow::Result<()> {
        let canvas = self.pipeline.config().canvas;
        let patch = RgbImage::from_pixel(64, 64, image::Rgb([128, 128, 128]));
        let emb = self.pipeline.embed_patches(&[patch])?;
        let scene = self.pipeline.prepare_scene(&RgbImage::from_pixel(
            canvas[0],
            canvas[1],
            image::Rgb([90, 90, 90]),
        ))?;
        self.pipeline.infer(&[(&scene, &emb)])?;
        Ok(())
    }

    /// Decodes patch bytes (field names for messages start at `first_index`) and embeds them, off the
    /// async threads, holding a decode slot: 32 full-size photos decoded at once are the largest
    /// allocation a client can cause.
    pub async fn embed_encoded(
        self: &Arc<Self>,
        field: &'static str,
        patches: Vec<Vec<u8>>,
        first_index: usize,
    ) -> Result<(Vec<Vec<u8>>, Vec<u8>), ApiError> {
        let engine = self.clone();
        let permit = self.decode.acquire(None).await?;
        tokio::task::spawn_blocking(move || {
            let _permit = permit;
            // One full-size photo decoded at a time: peak memory is the largest photo, not all 32.
            let mut tensors = Vec::with_capacity(patches.len());
            for (i, p) in patches.iter().enumerate() {
                let img = imageio::decode_rgb(p, &PATCH_LIMITS)
                    .map_err(|e| ApiError::invalid(format!("{field}[{}] {e}", i + first_index)))?;
                tensors.push(engine.pipeline.patch_tensor(&img));
            }
            let emb = engine
                .pipeline
                .embed_patch_tensors(&tensors)
                .map_err(ApiError::internal)?;
            Ok((patches, emb.to_bytes()))
        })
        .await
        .map_err(ApiError::internal)?
    }

    /// Embeddings of `sku_ids` for this model, computing (and caching) any that are missing.
    pub async fn embeddings(
        self: &Arc<Self>,
        store: &Store,
        sku_ids: &[String],
    ) -> Result<Vec<Arc<PatchEmbedding>>, ApiError> {
        let cached = store.get_embeddings(sku_ids, self.model_id()).await?;
        let mut out = Vec::with_capacity(sku_ids.len());
        for (id, bytes) in sku_ids.iter().zip(cached) {
            let bytes = match bytes {
                Some(b) => b,
                None => Arc::new(self.recompute(store, id).await?),
            };
            let emb = self
                .pipeline
                .embedding_from_bytes(&bytes)
                .map_err(ApiError::internal)?;
            out.push(Arc::new(emb));
        }
        Ok(out)
    }

    /// Embeds a SKU's stored patches with this model and caches the result; used after a checkpoint
    /// change (first use, or the background backfill).
    pub async fn recompute(
        self: &Arc<Self>,
        store: &Store,
        sku_id: &str,
    ) -> Result<Vec<u8>, ApiError> {
        let (version, patches) = store
            .get_patches(sku_id)
            .await?
            .ok_or_else(|| ApiError::NotFound(format!("SKU {sku_id:?} is not registered")))?;
        let (_, bytes) = self.embed_encoded("stored patches", patches, 0).await?;
        let emb = Embedding {
            model_id: self.model_id().to_string(),
            data: bytes.clone(),
        };
        // A concurrent patch change makes this embedding stale; the store refuses it then, and the
        // bytes still answer this one request consistently with the patches it read.
        store.put_embedding(sku_id, version, emb).await?;
        Ok(bytes)
    }

    /// Background: embed every SKU that has no embedding for this model yet.
    pub async fn backfill(self: Arc<Self>, store: Store) {
        loop {
            let ids = match store.skus_missing_embedding(self.model_id(), 32).await {
                Ok(ids) => ids,
                Err(e) => {
                    tracing::warn!(error = %e, "embedding backfill stopped");
                    return;
                }
            };
            if ids.is_empty() {
                return;
            }
            let mut progressed = false;
            for id in &ids {
                match self.recompute(&store, id).await {
                    Ok(_) => progressed = true,
                    Err(e) => {
                        tracing::warn!(sku_id = %id, error = %e, "could not embed stored patches")
                    }
                }
            }
            if !progressed {
                return;
            }
            tracing::info!(
                count = ids.len(),
                model_id = self.model_id(),
                "re-embedded SKUs for the serving model"
            );
        }
    }
}
