//! `skupatch.v1.SkuRegistry`: register, extend, read, list and delete SKUs. Every write is one SQLite
//! transaction that includes the SKU's embedding for the serving model.

use std::sync::Arc;

use tonic::{Request, Response, Status};

use super::error::ApiError;
use super::{convert, observe, validate, AppState};
use crate::inference::monochrome::PatchView;
use crate::proto;
use crate::proto::sku_registry_server::SkuRegistry;
use crate::store::{AddPatches, Embedding, RegisterSku};

pub struct RegistryService {
    pub state: Arc<AppState>,
}

impl RegistryService {
    async fn register(&self, req: proto::RegisterSkuRequest) -> Result<proto::Sku, ApiError> {
        validate::sku_id("sku_id", &req.sku_id)?;
        validate::display_name(&req.display_name)?;
        validate::patch_count("patches", req.patches.len(), 1)?;
        let engine = self.state.engine()?;
        let (patches, bytes) = engine
            .embed_encoded("patches", req.patches, 0, PatchView::Colour)
            .await?;
        let record = self
            .state
            .store
            .register_sku(RegisterSku {
                sku_id: &req.sku_id,
                display_name: &req.display_name,
                patches: &patches,
                embedding: Some(Embedding {
                    model_id: engine.model_id().to_string(),
                    data: bytes,
                }),
            })
            .await?;
        tracing::info!(sku_id = %record.sku_id, patches = record.patch_count, "registered SKU");
        Ok(convert::sku(&record))
    }

    async fn add(&self, req: proto::AddPatchesRequest) -> Result<proto::Sku, ApiError> {
        validate::sku_id("sku_id", &req.sku_id)?;
        validate::patch_count("patches", req.patches.len(), 1)?;
        let engine = self.state.engine()?;
        let store = &self.state.store;
        let (version, mut all) = store
            .get_patches(&req.sku_id)
            .await?
            .ok_or_else(|| ApiError::NotFound(format!("SKU {:?} is not registered", req.sku_id)))?;
        let existing = all.len();
        if existing + req.patches.len() > validate::MAX_PATCHES {
            return Err(ApiError::invalid(format!(
                "SKU {:?} has {existing} patches; adding {} would pass the limit of {}",
                req.sku_id,
                req.patches.len(),
                validate::MAX_PATCHES
            )));
        }
        all.extend(req.patches);
        let (all, bytes) = engine
            .embed_encoded("patches", all, 0, PatchView::Colour)
            .await
            .map_err(|e| match e {
                // Messages index the new patches as the client sent them.
                ApiError::InvalidArgument(m) => ApiError::InvalidArgument(reindex(&m, existing)),
                other => other,
            })?;
        let record = store
            .add_patches(AddPatches {
                sku_id: &req.sku_id,
                patches: &all[existing..],
                expected_version: version,
                max_total: validate::MAX_PATCHES as u32,
                embedding: Some(Embedding {
                    model_id: engine.model_id().to_string(),
                    data: bytes,
                }),
            })
            .await?;
        Ok(convert::sku(&record))
    }
}

/// "patches[7] ..." -> "patches[2] ..." when 5 patches were stored before.
fn reindex(msg: &str, offset: usize) -> String {
    let parse = || -> Option<String> {
        let rest = msg.strip_prefix("patches[")?;
        let end = rest.find(']')?;
        let i: usize = rest[..end].parse().ok()?;
        if i < offset {
            return Some(format!("stored patch {i}{}", &rest[end + 1..]));
        }
        Some(format!("patches[{}]{}", i - offset, &rest[end + 1..]))
    };
    parse().unwrap_or_else(|| msg.to_string())
}

#[tonic::async_trait]
impl SkuRegistry for RegistryService {
    async fn register_sku(
        &self,
        req: Request<proto::RegisterSkuRequest>,
    ) -> Result<Response<proto::Sku>, Status> {
        observe("RegisterSku", self.register(req.into_inner())).await
    }

    async fn add_patches(
        &self,
        req: Request<proto::AddPatchesRequest>,
    ) -> Result<Response<proto::Sku>, Status> {
        observe("AddPatches", self.add(req.into_inner())).await
    }

    async fn get_sku(
        &self,
        req: Request<proto::GetSkuRequest>,
    ) -> Result<Response<proto::Sku>, Status> {
        observe("GetSku", async {
            let req = req.into_inner();
            validate::sku_id("sku_id", &req.sku_id)?;
            let record = self.state.store.get_sku(&req.sku_id).await?;
            let record = record.ok_or_else(|| {
                ApiError::NotFound(format!("SKU {:?} is not registered", req.sku_id))
            })?;
            Ok(convert::sku(&record))
        })
        .await
    }

    async fn list_skus(
        &self,
        req: Request<proto::ListSkusRequest>,
    ) -> Result<Response<proto::ListSkusResponse>, Status> {
        observe("ListSkus", async {
            let req = req.into_inner();
            let limit = validate::page_size(req.page_size)?;
            let after = validate::decode_page_token(&req.page_token)?;
            let (records, more) = self.state.store.list_skus(after.as_deref(), limit).await?;
            let next_page_token = match (more, records.last()) {
                (true, Some(last)) => validate::encode_page_token(&last.sku_id),
                _ => String::new(),
            };
            Ok(proto::ListSkusResponse {
                skus: records.iter().map(convert::sku).collect(),
                next_page_token,
            })
        })
        .await
    }

    async fn delete_sku(
        &self,
        req: Request<proto::DeleteSkuRequest>,
    ) -> Result<Response<proto::DeleteSkuResponse>, Status> {
        observe("DeleteSku", async {
            let req = req.into_inner();
            validate::sku_id("sku_id", &req.sku_id)?;
            let deleted = self.state.store.delete_sku(&req.sku_id).await?;
            if deleted {
                tracing::info!(sku_id = %req.sku_id, "deleted SKU");
            }
            Ok(proto::DeleteSkuResponse {
                sku_id: req.sku_id,
                deleted,
            })
        })
        .await
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn reindexes_messages() {
        assert_eq!(
            super::reindex("patches[7] is empty", 5),
            "patches[2] is empty"
        );
        assert_eq!(
            super::reindex("patches[1] is empty", 5),
            "stored patch 1 is empty"
        );
        assert_eq!(super::reindex("other", 5), "other");
    }
}
