//! skupatch: the SKU-Patch network (patch-guided instance segmentation of unseen SKUs) served over gRPC.
//!
//! Layout (the data flow and a map of every module: `docs/ARCHITECTURE.md`): `api` (tonic services),
//! `store` (SQLite), `batcher` (dynamic batching), `model` (the network), `postprocess` + `rle`
//! (instances out), `train`/`eval`/`synth` (reproducible checkpoint).

pub mod api;
pub mod batcher;
pub mod config;
pub mod cpu_tuning;
pub mod dataset;
pub mod eval;
pub mod imageio;
pub mod inference;
pub mod local_features;
pub mod machine;
pub mod model;
pub mod rle;
pub mod store;
pub mod synth;
pub mod train;

/// Generated gRPC contract, package `skupatch.v1`.
pub mod proto {
    tonic::include_proto!("skupatch.v1");
    /// Encoded descriptor set for server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("skupatch_descriptor");
}
