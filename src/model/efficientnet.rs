//! EfficientNet-Lite0 (Tan & Le 2019, the "Lite" variant: ReLU6, no squeeze-excite, fixed 32-channel
//! stem and 1280-channel head), the pretrained ImageNet trunk of the CPU preset.
//!
//! Weights are the PyTorch port's state dict converted by `scripts/convert_efficientnet.py`; tensor
//! names are kept as in that file (`_conv_stem.weight`, `_blocks.{i}._expand_conv.weight`, `_bn0.*`, ...)
//! relative to the given `VarBuilder`. The trunk is inference-only: every batch norm (eps 1e-3) is folded
//! into the preceding convolution at load time and the folded weights are detached, so nothing here
//! trains. Padding is TF "same" (asymmetric, computed from each input size), as the weights were trained.

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use crate::model::backbone::Backbone;
use crate::model::kernels::depthwise::{
    dense_conv2d, depthwise_conv2d, pointwise_conv2d, Activation, DepthwiseConfig, Padding,
};
use crate::model::kernels::mbconv_bands::{BandedMbConv, ConvRef, BAND_FLOATS};

const BN_EPS: f64 = 1e-3;
const STEM_CHANNELS: usize = 32;
const HEAD_CHANNELS: usize = 1280;
const NUM_CLASSES: usize = 1000;

/// One stage of the Lite0 table: (kernel, stride, expand ratio, output channels, repeats).
struct Stage {
    kernel: usize,
    stride: usize,
    expand: usize,
    channels: usize,
    repeats: usize,
}

/// The EfficientNet-B0 / Lite0 stage table (width and depth multipliers 1.0).
#[rustfmt::skip]
const STAGES: [Stage; 7] = [
    Stage { kernel: 3, stride: 1, expand: 1, channels: 16, repeats: 1 },
    Stage { kernel: 3, stride: 2, expand: 6, channels: 24, repeats: 2 },
    Stage { kernel: 5, stride: 2, expand: 6, channels: 40, repeats: 2 },
    Stage { kernel: 3, stride: 2, expand: 6, channels: 80, repeats: 3 },
    Stage { kernel: 5, stride: 1, expand: 6, channels: 112, repeats: 3 },
    Stage { kernel: 5, stride: 2, expand: 6, channels: 192, repeats: 4 },
    Stage { kernel: 3, stride: 1, expand: 6, channels: 320, repeats: 1 },
];

/// Stages whose last block output is returned by `forward_features` (strides 8, 16, 32).
const FEATURE_STAGES: [usize; 3] = [2, 4, 6];

/// A convolution with its batch norm folded in: `y = conv(x, weight) + bias`.
#[derive(Debug, Clone)]
struct FoldedConv {
    weight: Tensor,
    bias: Tensor,
}

impl FoldedConv {
    /// Loads `{conv}.weight` (no bias in the checkpoint) and folds `{bn}.{weight,bias,running_*}`.
    fn load(
        vb: &VarBuilder,
        conv: &str,
        bn: &str,
        shape: (usize, usize, usize, usize),
    ) -> Result<Self> {
        let w = vb.get(shape, &format!("{conv}.weight"))?;
        let c = shape.0;
        let gamma = vb.get(c, &format!("{bn}.weight"))?;
        let beta = vb.get(c, &format!("{bn}.bias"))?;
        let mean = vb.get(c, &format!("{bn}.running_mean"))?;
        let var = vb.get(c, &format!("{bn}.running_var"))?;
        let scale = gamma.broadcast_div(&(var + BN_EPS)?.sqrt()?)?;
        let weight = w.broadcast_mul(&scale.reshape((c, 1, 1, 1))?)?;
        let bias = (beta - mean.mul(&scale)?)?;
        Ok(Self {
            weight: weight.to_dtype(DType::F32)?.detach().contiguous()?,
            bias: bias.to_dtype(DType::F32)?.detach().contiguous()?,
        })
    }

    fn as_ref(&self) -> ConvRef<'_> {
        ConvRef::new(&self.weight, &self.bias)
    }

    fn pointwise(&self, x: &Tensor, residual: Option<&Tensor>, act: Activation) -> Result<Tensor> {
        pointwise_conv2d(x, &self.weight, Some(&self.bias), residual, act)
    }

    fn depthwise(&self, x: &Tensor, stride: usize) -> Result<Tensor> {
        let (_, _, h, w) = x.dims4()?;
        let k = self.weight.dim(3)?;
        let cfg = DepthwiseConfig {
            stride,
            padding: Padding::same_tf(h, w, k, stride),
            activation: Activation::Relu6,
        };
        depthwise_conv2d(x, &self.weight, Some(&self.bias), &cfg)
    }

    /// Dense k x k convolution with TF "same" padding (the stem).
    fn dense(&self, x: &Tensor, stride: usize, act: Activation) -> Result<Tensor> {
        let (_, _, h, w) = x.dims4()?;
        let k = self.weight.dim(3)?;
        let cfg = DepthwiseConfig {
            stride,
            padding: Padding::same_tf(h, w, k, stride),
            activation: act,
        };
        dense_conv2d(x, &self.weight, Some(&self.bias), &cfg)
    }
}

/// Mobile inverted bottleneck without squeeze-excite: expand 1x1, depthwise k x k, project 1x1.
#[derive(Debug, Clone)]
struct MbConv {
    expand: Option<FoldedConv>,
    depthwise: FoldedConv,
    project: FoldedConv,
    stride: usize,
    residual: bool,
}

impl MbConv {
    fn load(
        vb: &VarBuilder,
        cin: usize,
        cout: usize,
        kernel: usize,
        stride: usize,
        expand: usize,
    ) -> Result<Self> {
        let mid = cin * expand;
        let expand = if expand != 1 {
            Some(FoldedConv::load(
                vb,
                "_expand_conv",
                "_bn0",
                (mid, cin, 1, 1),
            )?)
        } else {
            None
        };
        Ok(Self {
            expand,
            depthwise: FoldedConv::load(vb, "_depthwise_conv", "_bn1", (mid, 1, kernel, kernel))?,
            project: FoldedConv::load(vb, "_project_conv", "_bn2", (cout, mid, 1, 1))?,
            stride,
            residual: stride == 1 && cin == cout,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let banded = BandedMbConv {
            expand: self.expand.as_ref().map(FoldedConv::as_ref),
            depthwise: self.depthwise.as_ref(),
            project: self.project.as_ref(),
            stride: self.stride,
            residual: self.residual,
            band_floats: BAND_FLOATS,
        };
        // Large early maps run in row bands (cache-resident expansions); small late ones layer by
        // layer, where splitting channels keeps both cores busy.
        if x.device().is_cpu() && banded.worth_it(x)? {
            return banded.forward(x);
        }
        let h = match &self.expand {
            Some(e) => e.pointwise(x, None, Activation::Relu6)?,
            None => x.clone(),
        };
        let h = self.depthwise.depthwise(&h, self.stride)?;
        // The skip connection is added inside the projection's epilogue.
        let skip = self.residual.then_some(x);
        self.project.pointwise(&h, skip, Activation::Identity)
    }
}

/// The classification head: 1x1 conv to 1280, global average pool, linear to 1000 ImageNet classes.
#[derive(Debug, Clone)]
struct Head {
    conv: FoldedConv,
    fc: candle_nn::Linear,
}

/// EfficientNet-Lite0 trunk (+ optional ImageNet head). `Send + Sync`, cheap to clone.
#[derive(Debug, Clone)]
pub struct EfficientNetLite0 {
    stem: FoldedConv,
    /// Blocks grouped by stage, in order.
    stages: Vec<Vec<MbConv>>,
    head: Option<Head>,
}

impl EfficientNetLite0 {
    /// Loads the trunk from the converted checkpoint's names, relative to `vb`. The ImageNet head
    /// (`_conv_head`, `_bn1`, `_fc`) is loaded when present; without it only `classify` fails.
    pub fn new(vb: VarBuilder) -> Result<Self> {
        let stem = FoldedConv::load(&vb, "_conv_stem", "_bn0", (STEM_CHANNELS, 3, 3, 3))?;
        let mut stages = Vec::with_capacity(STAGES.len());
        let mut cin = STEM_CHANNELS;
        let mut index = 0;
        for st in &STAGES {
            let mut blocks = Vec::with_capacity(st.repeats);
            for r in 0..st.repeats {
                let stride = if r == 0 { st.stride } else { 1 };
                let bvb = vb.pp(format!("_blocks.{index}"));
                blocks.push(MbConv::load(
                    &bvb,
                    cin,
                    st.channels,
                    st.kernel,
                    stride,
                    st.expand,
                )?);
                cin = st.channels;
                index += 1;
            }
            stages.push(blocks);
        }
        let head = if vb.contains_tensor("_conv_head.weight") {
            let conv = FoldedConv::load(&vb, "_conv_head", "_bn1", (HEAD_CHANNELS, cin, 1, 1))?;
            let fc_w = vb.get((NUM_CLASSES, HEAD_CHANNELS), "_fc.weight")?.detach();
            let fc_b = vb.get(NUM_CLASSES, "_fc.bias")?.detach();
            Some(Head {
                conv,
                fc: candle_nn::Linear::new(fc_w, Some(fc_b)),
            })
        } else {
            None
        };
        Ok(Self { stem, stages, head })
    }

    /// Runs the stem and all stages; returns every stage output (7 maps).
    fn run_stages(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        let mut h = self.stem.dense(x, 2, Activation::Relu6)?;
        let mut outs = Vec::with_capacity(self.stages.len());
        for blocks in &self.stages {
            for b in blocks {
                h = b.forward(&h)?;
            }
            outs.push(h.clone());
        }
        Ok(outs)
    }

    /// Feature maps at strides 8, 16, 32 (channels 40, 112, 320) of a normalised `[B, 3, H, W]` input
    /// (see [`Backbone::normalize`]). Any `H, W` works (TF "same" padding rounds up).
    pub fn forward_features(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        let outs = self.run_stages(x)?;
        Ok(FEATURE_STAGES.iter().map(|&i| outs[i].clone()).collect())
    }

    /// ImageNet logits `[B, 1000]` of a normalised `[B, 3, H, W]` input (224 x 224 in training).
    pub fn classify(&self, x: &Tensor) -> Result<Tensor> {
        let Some(head) = &self.head else {
            candle_core::bail!("EfficientNetLite0::classify: the checkpoint has no ImageNet head (_conv_head, _fc)");
        };
        let outs = self.run_stages(x)?;
        let last = outs
            .last()
            .ok_or_else(|| candle_core::Error::Msg("no stages".into()))?;
        let h = head.conv.pointwise(last, None, Activation::Relu6)?;
        let pooled = h.flatten_from(2)?.mean(D::Minus1)?;
        head.fc.forward(&pooled)
    }
}

impl Backbone for EfficientNetLite0 {
    fn forward(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        self.forward_features(x)
    }

    fn out_channels(&self) -> Vec<usize> {
        FEATURE_STAGES.iter().map(|&i| STAGES[i].channels).collect()
    }

    fn strides(&self) -> Vec<usize> {
        vec![8, 16, 32]
    }

    /// `(x - 127) / 128`, the EfficientNet-Lite input scaling (inputs RGB in [0, 255]).
    fn normalize(&self, rgb: &Tensor) -> Result<Tensor> {
        rgb.affine(1.0 / 128.0, -127.0 / 128.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::VarMap;

    /// Zero-initialised weights through a VarMap (which has no `_conv_head` yet, so no head): checks
    /// shapes and feature geometry without the pretrained file (`tests/backbone_imagenet.rs` checks
    /// the numbers against real photos).
    fn zero_model() -> EfficientNetLite0 {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        EfficientNetLite0::new(vb).unwrap()
    }

    #[test]
    fn missing_weights_are_an_error() {
        let vb = VarBuilder::from_tensors(Default::default(), DType::F32, &Device::Cpu);
        let err = EfficientNetLite0::new(vb).unwrap_err().to_string();
        assert!(err.contains("_conv_stem.weight"), "{err}");
    }

    #[test]
    fn feature_shapes_strides_and_channels() {
        let model = zero_model();
        assert_eq!(model.out_channels(), vec![40, 112, 320]);
        assert_eq!(model.strides(), vec![8, 16, 32]);
        assert_eq!(model.stages.iter().map(|s| s.len()).sum::<usize>(), 16);
        for &(h, w) in &[(64usize, 64usize), (70, 45)] {
            let x = Tensor::zeros((2, 3, h, w), DType::F32, &Device::Cpu).unwrap();
            let feats = model.forward_features(&x).unwrap();
            assert_eq!(feats.len(), 3);
            for ((f, c), s) in feats.iter().zip([40, 112, 320]).zip([8, 16, 32]) {
                assert_eq!(f.dims(), &[2, c, h.div_ceil(s), w.div_ceil(s)]);
            }
        }
        let x = Tensor::zeros((1, 3, 32, 32), DType::F32, &Device::Cpu).unwrap();
        assert!(
            model.classify(&x).is_err(),
            "no head: classify must be an error"
        );
    }

    #[test]
    fn normalize_maps_0_255_to_lite_range() {
        let model = zero_model();
        let rgb = Tensor::new(&[0f32, 127., 255.], &Device::Cpu).unwrap();
        let v: Vec<f32> = model.normalize(&rgb).unwrap().to_vec1().unwrap();
        assert!(
            (v[0] + 127.0 / 128.0).abs() < 1e-6 && v[1].abs() < 1e-6 && (v[2] - 1.0).abs() < 1e-6
        );
    }

    #[test]
    fn batch_norm_is_folded_exactly() {
        // conv(x, w) followed by BN (running stats, eps 1e-3) must equal conv(x, folded w) + folded bias.
        let dev = Device::Cpu;
        let randn = |shape: &[usize]| Tensor::randn(0f32, 1., shape, &dev).unwrap();
        let w = randn(&[4, 3, 1, 1]);
        let (g, be, m) = (randn(&[4]), randn(&[4]), randn(&[4]));
        let v = Tensor::rand(0.2f32, 2.0, 4, &dev).unwrap();
        let tensors: std::collections::HashMap<String, Tensor> = [
            ("c.weight", &w),
            ("b.weight", &g),
            ("b.bias", &be),
            ("b.running_mean", &m),
            ("b.running_var", &v),
        ]
        .into_iter()
        .map(|(k, t)| (k.to_string(), t.clone()))
        .collect();
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &dev);
        let folded = FoldedConv::load(&vb, "c", "b", (4, 3, 1, 1)).unwrap();
        let x = randn(&[1, 3, 5, 5]);
        let r = |t: &Tensor| t.reshape((1, 4, 1, 1)).unwrap();
        let std = (&v + BN_EPS).unwrap().sqrt().unwrap();
        let want = x
            .conv2d(&w, 0, 1, 1, 1)
            .unwrap()
            .broadcast_sub(&r(&m))
            .unwrap()
            .broadcast_div(&r(&std))
            .unwrap()
            .broadcast_mul(&r(&g))
            .unwrap()
            .broadcast_add(&r(&be))
            .unwrap();
        let got = folded.pointwise(&x, None, Activation::Identity).unwrap();
        let scale: f32 = want
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap();
        assert!(scale > 0.1, "degenerate test data");
        let d = (want - got)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap();
        assert!(d.to_scalar::<f32>().unwrap() < 1e-4);
    }
}
