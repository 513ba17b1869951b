//! Training of the SKU-Patch network on the dataset format of `crate::dataset`.
//!
//! `matcher` (Hungarian, matching cost), `loss` (focal + L1 + GIoU + mask vector, auxiliary layers),
//! `boxes` (box geometry), `optim` (AdamW with groups, clipping, schedule), `data` (sampling,
//! augmentation, prefetch).

pub mod boxes;
pub mod loss;
pub mod matcher;
pub mod optim;
