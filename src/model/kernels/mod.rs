//! Hand-written CPU kernels for the frozen EfficientNet-Lite0 trunk: `depthwise` (fused depthwise and
//! pointwise convolutions, forward only) and `mbconv_bands` (the large early MBConv blocks in
//! horizontal bands, so their expanded activations stay in cache).

pub mod depthwise;
pub mod mbconv_bands;
