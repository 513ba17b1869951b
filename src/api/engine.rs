//! The loaded model behind the services: the pipeline, its batcher, and how a SKU's embedding for this
//! model is found (memory LRU, SQLite) or computed from the stored patches after a checkpoint change.

use std::sync::Arc;
use std::time::Duration;

use image::RgbImage;
use tokio::sync::Semaphore;

use super::admission::DecodePool;
use super::error::ApiError;
use crate::batcher::{Batcher, BatcherConfig};
use crate::imageio::{self, DecodeLimits};
use crate::inference::monochrome::PatchView;
use crate::inference::pipeline::{Pipeline, SegmentItem, SegmentRunner};
use crate::inference::postprocess::RawDetections;
use crate::model::net::PatchEmbedding;
use crate::store::{Claim, Embedding, Store};

/// How long a claim on computing an embedding holds before another caller takes it over; well
/// above the few seconds 32 patches take to embed on 2 cores.
pub const CLAIM_TIMEOUT: Duration = Duration::from_secs(15);
/// How often a caller waiting for another's embedding looks for it.
const CLAIM_POLL: Duration = Duration::from_millis(50);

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
    /// One patch embedding at a time (RegisterSku, AddPatches, backfill): the others wait here,
    /// before decoding, holding no memory.
    embedding: Semaphore,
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
            embedding: Semaphore::new(1),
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
        self.pipeline.infer(&[(&scene, &emb)], 0.0)?;
        Ok(())
    }

    /// Decodes patch bytes (field names for messages start at `first_index`) and embeds them as
    /// `view` shows them, one SKU at a time. Decoding runs on the blocking pool holding a decode
    /// slot (32 full-size photos decoded at once are the largest allocation a client can cause);
    /// the network runs on the model worker between Segment batches, so an embedding never
    /// competes with a batch for the cores.
    pub async fn embed_encoded(
        self: &Arc<Self>,
        field: &'static str,
        patches: Vec<Vec<u8>>,
        first_index: usize,
        view: PatchView,
    ) -> Result<(Vec<Vec<u8>>, Vec<u8>), ApiError> {
        // The semaphore is never closed.
        let _turn = self.embedding.acquire().await.map_err(ApiError::internal)?;
        let engine = self.clone();
        let permit = self.decode.acquire(None).await?;
        let (patches, prepared) = tokio::task::spawn_blocking(move || {
            let _permit = permit;
            // One full-size photo decoded at a time: peak memory is the largest photo, not all 32.
            let mut prepared = Vec::with_capacity(patches.len());
            for (i, p) in patches.iter().enumerate() {
                let img = imageio::decode_rgb(p, &PATCH_LIMITS)
                    .map_err(|e| ApiError::invalid(format!("{field}[{}] {e}", i + first_index)))?;
                prepared.push(engine.pipeline.prepare_patch_as(&img, view));
            }
            Ok::<_, ApiError>((patches, prepared))
        })
        .await
        .map_err(ApiError::internal)??;
        let pipeline = self.pipeline.clone();
        let embedded = self
            .batcher
            .run_between_batches(move || {
                pipeline.embed_prepared(prepared).map(|emb| emb.to_bytes())
            })?
            .await
            .map_err(|_| ApiError::internal("the model worker dropped a patch embedding"))?;
        Ok((patches, embedded.map_err(ApiError::internal)?))
    }

    /// Embeddings of `sku_ids` for this model with their photos shown as `view` shows them,
    /// computing (and caching) any that are missing.
    pub async fn embeddings(
        self: &Arc<Self>,
        store: &Store,
        sku_ids: &[String],
        view: PatchView,
    ) -> Result<Vec<Arc<PatchEmbedding>>, ApiError> {
        let cached = store
            .get_embeddings(sku_ids, &view.model_id(self.model_id()))
            .await?;
        let mut out = Vec::with_capacity(sku_ids.len());
        for (id, bytes) in sku_ids.iter().zip(cached) {
            let bytes = match bytes {
                Some(b) => b,
                None => Arc::new(self.recompute(store, id, view).await?),
            };
            let mut emb = self
                .pipeline
                .embedding_from_bytes(&bytes)
                .map_err(ApiError::internal)?;
            if self.pipeline.lacks_local_features(&emb) {
                // Stored while verification was off: once, with the photos' keypoints.
                let bytes = self.recompute_now(store, id, view).await?;
                emb = self
                    .pipeline
                    .embedding_from_bytes(&bytes)
                    .map_err(ApiError::internal)?;
            }
            out.push(Arc::new(emb));
        }
        Ok(out)
    }

    /// Embeds a SKU's stored patches with this model and caches the result; used after a checkpoint
    /// change (first use, or the background backfill). If another caller, on any replica, holds
    /// the claim on this embedding, waits for its result (up to [`CLAIM_TIMEOUT`], then computes
    /// it here after all).
    pub async fn recompute(
        self: &Arc<Self>,
        store: &Store,
        sku_id: &str,
        view: PatchView,
    ) -> Result<Vec<u8>, ApiError> {
        let (version, patches) = self.stored_patches(store, sku_id).await?;
        let model_id = view.model_id(self.model_id());
        if !store
            .claim_embedding(claim(sku_id, version, &model_id))
            .await?
        {
            if let Some(bytes) = self.wait_for_embedding(store, sku_id, &model_id).await? {
                return Ok(bytes);
            }
        }
        self.compute_and_store(store, sku_id, version, patches, view)
            .await
    }

    /// Embeds a SKU's stored patches and stores the result whatever is cached (no claim: the cached
    /// embedding exists, it only lacks what this operating point needs).
    async fn recompute_now(
        self: &Arc<Self>,
        store: &Store,
        sku_id: &str,
        view: PatchView,
    ) -> Result<Vec<u8>, ApiError> {
        let (version, patches) = self.stored_patches(store, sku_id).await?;
        self.compute_and_store(store, sku_id, version, patches, view)
            .await
    }

    /// The backfill's step: computes the embedding unless another caller holds the claim (then
    /// that caller stores it). True if this call computed it.
    async fn recompute_unless_claimed(
        self: &Arc<Self>,
        store: &Store,
        sku_id: &str,
    ) -> Result<bool, ApiError> {
        let (version, patches) = self.stored_patches(store, sku_id).await?;
        if !store
            .claim_embedding(claim(sku_id, version, self.model_id()))
            .await?
        {
            return Ok(false);
        }
        self.compute_and_store(store, sku_id, version, patches, PatchView::Colour)
            .await?;
        Ok(true)
    }

    async fn stored_patches(
        &self,
        store: &Store,
        sku_id: &str,
    ) -> Result<(i64, Vec<Vec<u8>>), ApiError> {
        store
            .get_patches(sku_id)
            .await?
            .ok_or_else(|| ApiError::NotFound(format!("SKU {sku_id:?} is not registered")))
    }

    /// Polls the store for the embedding another caller is computing; None when it did not
    /// appear within the claim timeout.
    async fn wait_for_embedding(
        &self,
        store: &Store,
        sku_id: &str,
        model_id: &str,
    ) -> Result<Option<Vec<u8>>, ApiError> {
        let ids = [sku_id.to_owned()];
        let deadline = tokio::time::Instant::now() + CLAIM_TIMEOUT;
        while tokio::time::Instant::now() < deadline {
            tokio::time::sleep(CLAIM_POLL).await;
            if let Some(Some(bytes)) = store
                .get_embeddings(&ids, model_id)
                .await?
                .into_iter()
                .next()
            {
                return Ok(Some(bytes.as_ref().clone()));
            }
        }
        tracing::warn!(
            sku_id,
            "a claimed embedding did not appear in time; computing it here"
        );
        Ok(None)
    }

    async fn compute_and_store(
        self: &Arc<Self>,
        store: &Store,
        sku_id: &str,
        version: i64,
        patches: Vec<Vec<u8>>,
        view: PatchView,
    ) -> Result<Vec<u8>, ApiError> {
        let (_, bytes) = self
            .embed_encoded("stored patches", patches, 0, view)
            .await?;
        let emb = Embedding {
            model_id: view.model_id(self.model_id()).into_owned(),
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
                match self.recompute_unless_claimed(&store, id).await {
                    Ok(computed) => progressed |= computed,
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

fn claim<'a>(sku_id: &'a str, version: i64, model_id: &'a str) -> Claim<'a> {
    Claim {
        sku_id,
        model_id,
        patches_version: version,
        timeout: CLAIM_TIMEOUT,
    }
}
