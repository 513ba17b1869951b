//! `skupatch.v1.Segmenter`: one bin image + SKU ids -> instances. The request becomes one batcher item
//! per (scene, SKU); decoding and post-processing run on blocking threads, never on the model worker.
//! Admission (queue capacity, then a decode slot) is decided before the image is decoded.

use std::sync::Arc;
use std::time::{Duration, Instant};

use tonic::{Request, Response, Status};

use super::error::ApiError;
use super::{convert, observe, validate, AppState};
use crate::imageio;
use crate::inference::job::SegmentJob;
use crate::inference::monochrome::PatchView;
use crate::inference::postprocess::PostprocessConfig;
use crate::proto;
use crate::proto::segmenter_server::Segmenter;

pub struct SegmenterService {
    pub state: Arc<AppState>,
}

/// Most instances one call may ask for.
pub const MAX_INSTANCES: u32 = 1000;

impl SegmenterService {
    async fn segment(
        &self,
        req: proto::SegmentRequest,
        deadline: Option<Instant>,
    ) -> Result<proto::SegmentResponse, ApiError> {
        let started = Instant::now();
        let cfg = &self.state.config;
        validate::segment_sku_ids(&req.sku_ids)?;
        let asked_threshold = validate::score_threshold(req.score_threshold)?;
        if req.max_instances > MAX_INSTANCES {
            return Err(ApiError::invalid(format!(
                "max_instances {} is over {MAX_INSTANCES}",
                req.max_instances
            )));
        }
        let max_instances = if req.max_instances == 0 {
            cfg.default_max_instances
        } else {
            req.max_instances
        };
        if req.image.is_empty() {
            return Err(ApiError::invalid(
                "image is empty; send the bin image as PNG or JPEG bytes",
            ));
        }
        let engine = self.state.engine()?;
        let score_threshold = asked_threshold.unwrap_or_else(|| {
            cfg.default_score_threshold
                .unwrap_or_else(|| engine.pipeline.inference().default_score_threshold())
        });
        // Capacity first: a refusal must not cost a decode. The batch being computed counts, so an
        // admitted call waits at most --max-queue items' service time.
        let n_items = req.sku_ids.len() * if req.mirror { 2 } else { 1 };
        let ahead = engine.batcher.queue_depth() + engine.batcher.computing();
        let reservation = self.state.admission.reserve(n_items, ahead)?;
        // Unknown SKUs are answered before the image is decoded.
        let embeddings = engine
            .embeddings(&self.state.store, &req.sku_ids, PatchView::Colour)
            .await?;
        let permit = self.state.decode.acquire(deadline).await?;

        let limits = imageio::DecodeLimits {
            max_pixels: cfg.max_image_pixels(),
            min_side: 8,
        };
        let pipeline = engine.pipeline.clone();
        let image = req.image;
        let mirror = req.mirror;
        let mut job = tokio::task::spawn_blocking(move || {
            let _permit = permit;
            let rgb = imageio::decode_rgb(&image, &limits)
                .map_err(|e| ApiError::invalid(format!("image {e}")))?;
            SegmentJob::prepare(&pipeline, &rgb, embeddings, mirror).map_err(ApiError::internal)
        })
        .await
        .map_err(ApiError::internal)??;
        if job.patch_view() != PatchView::Colour {
            let view = job.patch_view();
            let embeddings = engine
                .embeddings(&self.state.store, &req.sku_ids, view)
                .await?;
            job.use_embeddings(embeddings).map_err(ApiError::internal)?;
        }
        let preprocess_ms = ms(started.elapsed());
        let letterbox = *job.letterbox();
        // The reservation ends as the items enter the batcher's queue, where they count from then on.
        let ticket =
            engine
                .batcher
                .submit_releasing(job.items(score_threshold), deadline, reservation)?;
        // Answer at the deadline even while queued; dropping the ticket makes the worker skip the items.
        let results = match deadline {
            Some(d) => tokio::time::timeout_at(d.into(), ticket)
                .await
                .map_err(|_| {
                    ApiError::DeadlineExceeded(
                        "the deadline passed while the request waited for inference".into(),
                    )
                })?,
            None => ticket.await,
        }
        .map_err(|_| ApiError::Unavailable("the model worker stopped".into()))?;

        let post_started = Instant::now();
        let mut queue = Duration::ZERO;
        let mut compute = Duration::ZERO;
        let mut batch_size = 0;
        let mut raws = Vec::with_capacity(results.len());
        for r in results {
            queue = queue.max(r.queue_time);
            compute = compute.max(r.compute_time);
            batch_size = batch_size.max(r.batch_size as u32);
            raws.push(r.output?);
        }
        self.state
            .admission
            .observe_service(compute, batch_size as usize);
        let defaults = engine.pipeline.postprocess_defaults();
        let pp = PostprocessConfig {
            score_threshold,
            max_instances: max_instances as usize,
            cross_sku: defaults.cross_sku.filter(|_| !req.independent_skus),
            ..defaults
        };
        let pipeline = engine.pipeline.clone();
        let sku_ids = req.sku_ids;
        let mut instances = tokio::task::spawn_blocking(move || {
            let per_sku = job.finish(&pipeline, raws, &pp);
            let mut out = Vec::new();
            for (instances, id) in per_sku.iter().zip(&sku_ids) {
                out.extend(instances.iter().map(|inst| convert::instance(id, inst)));
            }
            out
        })
        .await
        .map_err(ApiError::internal)?;
        instances.sort_by(|a, b| b.score.total_cmp(&a.score));
        instances.truncate(max_instances as usize);
        Ok(proto::SegmentResponse {
            instances,
            image_width: letterbox.orig_width,
            image_height: letterbox.orig_height,
            model_id: engine.model_id().to_string(),
            timing: Some(proto::Timing {
                queue_ms: ms(queue),
                inference_ms: ms(compute),
                preprocess_ms,
                postprocess_ms: ms(post_started.elapsed()),
                batch_size,
            }),
        })
    }
}

fn ms(d: Duration) -> f32 {
    d.as_secs_f32() * 1000.0
}

/// The client's deadline from the `grpc-timeout` header ("<digits><H|M|S|m|u|n>").
pub fn deadline_from_metadata(md: &tonic::metadata::MetadataMap, now: Instant) -> Option<Instant> {
    let v = md.get("grpc-timeout")?.to_str().ok()?;
    if v.len() < 2 || v.len() > 9 {
        return None;
    }
    let (num, unit) = v.split_at(v.len() - 1);
    let n: u64 = num.parse().ok()?;
    let d = match unit {
        "H" => Duration::from_secs(n.saturating_mul(3600)),
        "M" => Duration::from_secs(n.saturating_mul(60)),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    };
    now.checked_add(d)
}

#[tonic::async_trait]
impl Segmenter for SegmenterService {
    async fn segment(
        &self,
        req: Request<proto::SegmentRequest>,
    ) -> Result<Response<proto::SegmentResponse>, Status> {
        let deadline = deadline_from_metadata(req.metadata(), Instant::now());
        observe("Segment", self.segment(req.into_inner(), deadline)).await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_grpc_timeout() {
        let now = Instant::now();
        let mut md = tonic::metadata::MetadataMap::new();
        assert_eq!(deadline_from_metadata(&md, now), None);
        md.insert("grpc-timeout", "250m".parse().unwrap());
        assert_eq!(
            deadline_from_metadata(&md, now),
            Some(now + Duration::from_millis(250))
        );
        md.insert("grpc-timeout", "2S".parse().unwrap());
        assert_eq!(
            deadline_from_metadata(&md, now),
            Some(now + Duration::from_secs(2))
        );
        md.insert("grpc-timeout", "x".parse().unwrap());
        assert_eq!(deadline_from_metadata(&md, now), None);
    }
}
