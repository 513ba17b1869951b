//! Hand-written CPU kernels for the frozen EfficientNet-Lite0 trunk: `depthwise` (fused depthwise and
//! pointwise convolutions, forward only) and `mbconv_bands` (the large early MBConv blocks in
//! horizontal bands, so their expanded activations stay in cache); and `shifted_conv`, the refinement
//! head's 3x3 convolutions as nine shifted matmuls when nothing needs a gradient.

pub mod depthwise;
pub mod mbconv_bands;
pub mod shifted_conv;
