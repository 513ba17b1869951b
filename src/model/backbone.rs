//! The image/patch tokenizer interface: both presets (EfficientNet-Lite0, Swin-T) implement it, so the
//! encoder, decoder and heads are one code path.

use candle_core::{Result, Tensor};

pub trait Backbone: Send + Sync {
    /// Multi-scale feature maps, finest first, each `[B, C_l, H_l, W_l]`.
    /// Input is `[B, 3, H, W]` already normalised by [`Backbone::normalize`].
    fn forward(&self, x: &Tensor) -> Result<Vec<Tensor>>;
    /// Channels of each returned level, finest first.
    fn out_channels(&self) -> Vec<usize>;
    /// Stride (in input pixels) of each returned level, finest first.
    fn strides(&self) -> Vec<usize>;
    /// Maps raw RGB values in [0, 255] (`[B, 3, H, W]`, f32) to the input this trunk was trained on.
    fn normalize(&self, rgb: &Tensor) -> Result<Tensor>;
}
