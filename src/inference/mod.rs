//! Inference: everything between a request and the network, and between the network's outputs and the
//! instances a client gets. `config` (a checkpoint's operating point), `pipeline` (one loaded
//! checkpoint: patches -> embedding, scenes -> canvas, batched forward), `job` (one Segment call's steps, shared by every caller), `scoring` (the network's
//! outputs -> detection scores, colour re-scoring), `instance` (what a call returns per item), `postprocess` (raw detections -> instances at the
//! image's size), `mask_parts` (a mask's stray parts dropped), `arbitration` (cross-SKU arbitration within a request), `occupancy` (instances scaled by the pixels stronger ones claim), `verification`
//! (local-feature evidence for each instance), `mirror` (test-time mirroring), `monochrome` (grey
//! copies of the photos for monochrome bins), `offline` (the `segment` command).

pub mod arbitration;
pub mod config;
pub mod instance;
pub mod job;
pub mod mask_parts;
pub mod mirror;
pub mod monochrome;
pub mod occupancy;
pub mod offline;
pub mod pipeline;
pub mod postprocess;
pub mod scoring;
pub mod verification;
