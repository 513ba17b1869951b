//! The SKU-Patch network (paper section III) in candle.
//!
//! `backbone` (trait) with `efficientnet` (the pretrained CPU trunk, `depthwise` kernels, `mbconv_bands` for its large
//! early blocks) and `swin`
//! (the paper's Swin-T); `encoder` (patch-image correlation, eqs. 1-3), `decoder` (pyramid fusion, eq. 4,
//! `deformable` attention eq. 5 on `sampling`), `heads`, `proposals` (two-stage query selection), `similarity` (patch-similarity prior), `colour` (colour tokens), `colour_match`
//! (scene colours against the patches' palette), `n_to_1` (eq. 6), `embedding` (a SKU's stored
//! embedding and its bytes), `dct` (UQR mask codec), `mask_refine` (pixel-reading refinement of the
//! top queries' masks, our addition; its convolution in `conv3x3`), `linear` (the linear layer) and
//! `fused` (LayerNorm, softmax and bias addition with explicit backward passes, for training),
//! `net` (the whole model; `batch_halves` runs a batch of several scenes as two halves side by side),
//! `checkpoint` (load/save, model id), `config` (presets).

pub mod attention;
pub mod backbone;
pub mod batch_halves;
pub mod checkpoint;
pub mod chunking;
pub mod colour;
pub mod colour_match;
pub mod config;
pub mod conv3x3;
pub mod dct;
pub mod decoder;
pub mod deformable;
pub mod efficientnet;
pub mod embedding;
pub mod encoder;
pub mod forward_options;
pub mod fused;
pub mod heads;
pub mod kernels;
pub mod linear;
pub mod mask_refine;
pub mod n_to_1;
pub mod net;
pub mod other_instances;
pub mod palette;
pub mod predictions;
pub mod preprocess;
pub mod proposals;
pub mod sampling;
pub mod similarity;
pub mod stage_times;
pub mod swin;
