//! Swin window block and Swin-T backbone: shapes, equivalence with plain global attention, the shifted
//! window mask, and one training step. Latency figures: `cargo bench --bench kernels`.

use candle_core::Var;
use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use skupatch::model::backbone::Backbone;
use skupatch::model::swin::{gelu, SwinConfig, SwinT, WindowBlock, WindowBlockConfig};

/// The variables as plain tensors: a model built from these runs the inference path (fused LayerNorm and
/// softmax), as one loaded from a checkpoint does; one built on the VarMap runs the differentiable path.
fn freeze(vm: &VarMap) -> VarBuilder<'static> {
    let map = skupatch::model::checkpoint::frozen_tensors(vm).unwrap();
    VarBuilder::from_tensors(map, DType::F32, &Device::Cpu)
}

/// A block with random weights (inference path) and its VarMap.
fn block(cfg: WindowBlockConfig) -> (VarMap, WindowBlock) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    WindowBlock::new(vb, cfg).unwrap();
    // Default init leaves LayerNorms at identity and the bias table near 0: randomise everything so the
    // comparisons below see every parameter.
    for (name, var) in vm.data().lock().unwrap().iter() {
        let scale = if name.contains("norm") || name.contains("bias_table") {
            0.5
        } else {
            0.2
        };
        let t = (Tensor::randn(0f32, 1.0, var.shape(), &Device::Cpu).unwrap() * scale).unwrap();
        let t = if name.ends_with("norm1.weight") || name.ends_with("norm2.weight") {
            (t + 1.0).unwrap()
        } else {
            t
        };
        var.set(&t).unwrap();
    }
    let b = WindowBlock::new(freeze(&vm), cfg).unwrap();
    (vm, b)
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

fn cfg(dim: usize, heads: usize, window: usize, shift: bool) -> WindowBlockConfig {
    WindowBlockConfig {
        dim,
        heads,
        window,
        shift,
        mlp_ratio: 4.0,
    }
}

#[test]
fn block_keeps_shape_when_map_is_not_a_window_multiple() {
    for shift in [false, true] {
        let (_vm, b) = block(cfg(32, 4, 7, shift));
        let x = Tensor::randn(0f32, 1.0, (2, 10, 13, 32), &Device::Cpu).unwrap();
        let y = b.forward(&x).unwrap();
        assert_eq!(y.dims(), &[2, 10, 13, 32], "shift {shift}");
        let v = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(v.iter().all(|f| f.is_finite()));
        assert!(max_abs_diff(&x, &y) > 1e-2, "block must change its input");
    }
    // Wrong channel count is an error, not a panic.
    let (_vm, b) = block(cfg(32, 4, 7, true));
    assert!(b
        .forward(&Tensor::zeros((1, 7, 7, 16), DType::F32, &Device::Cpu).unwrap())
        .is_err());
    assert!(WindowBlock::new(
        VarBuilder::zeros(DType::F32, &Device::Cpu),
        cfg(30, 4, 7, false)
    )
    .is_err());
}

/// Plain-Rust reference for one block whose single window covers the whole map: LN, global multi-head
/// self-attention with the relative position bias, residual, LN, tanh-GELU MLP, residual.
struct Reference {
    p: std::collections::HashMap<String, Vec<f32>>,
    dim: usize,
    heads: usize,
    m: usize,
}

impl Reference {
    fn new(vm: &VarMap, dim: usize, heads: usize, m: usize) -> Self {
        let p = vm
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| {
                (
                    k.clone(),
                    v.as_tensor()
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap(),
                )
            })
            .collect();
        Self { p, dim, heads, m }
    }

    fn w(&self, name: &str) -> &[f32] {
        &self.p[name]
    }

    fn ln(&self, x: &[f32], prefix: &str) -> Vec<f32> {
        let (g, b) = (
            self.w(&format!("{prefix}.weight")),
            self.w(&format!("{prefix}.bias")),
        );
        let n = x.len() as f32;
        let mean = x.iter().sum::<f32>() / n;
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
        x.iter()
            .enumerate()
            .map(|(i, v)| (v - mean) / (var + 1e-5).sqrt() * g[i] + b[i])
            .collect()
    }

    fn linear(&self, x: &[f32], prefix: &str, out: usize) -> Vec<f32> {
        let (w, b) = (
            self.w(&format!("{prefix}.weight")),
            self.w(&format!("{prefix}.bias")),
        );
        (0..out)
            .map(|o| {
                b[o] + x
                    .iter()
                    .enumerate()
                    .map(|(i, v)| v * w[o * x.len() + i])
                    .sum::<f32>()
            })
            .collect()
    }

    /// tokens: row-major M*M tokens of C channels.
    fn forward(&self, tokens: &[Vec<f32>]) -> Vec<Vec<f32>> {
        let (c, m, nh) = (self.dim, self.m, self.heads);
        let hd = c / nh;
        let n = tokens.len();
        let qkv: Vec<Vec<f32>> = tokens
            .iter()
            .map(|t| self.linear(&self.ln(t, "norm1"), "attn.qkv", 3 * c))
            .collect();
        let table = self.w("attn.relative_position_bias_table");
        let mut attn_out = vec![vec![0f32; c]; n];
        for h in 0..nh {
            for i in 0..n {
                let q = &qkv[i][h * hd..(h + 1) * hd];
                let logits: Vec<f32> = (0..n)
                    .map(|j| {
                        let k = &qkv[j][c + h * hd..c + (h + 1) * hd];
                        let dot: f32 = q.iter().zip(k).map(|(a, b)| a * b).sum();
                        let (dy, dx) = (i / m + m - 1 - j / m, i % m + m - 1 - j % m);
                        dot / (hd as f32).sqrt() + table[(dy * (2 * m - 1) + dx) * nh + h]
                    })
                    .collect();
                let mx = logits.iter().cloned().fold(f32::MIN, f32::max);
                let e: Vec<f32> = logits.iter().map(|l| (l - mx).exp()).collect();
                let s: f32 = e.iter().sum();
                for j in 0..n {
                    for d in 0..hd {
                        attn_out[i][h * hd + d] += e[j] / s * qkv[j][2 * c + h * hd + d];
                    }
                }
            }
        }
        let hidden = self.w("mlp.fc1.bias").len();
        tokens
            .iter()
            .zip(&attn_out)
            .map(|(t, a)| {
                let x: Vec<f32> = t
                    .iter()
                    .zip(self.linear(a, "attn.proj", c))
                    .map(|(u, v)| u + v)
                    .collect();
                let hmid: Vec<f32> = self
                    .linear(&self.ln(&x, "norm2"), "mlp.fc1", hidden)
                    .iter()
                    .map(|v| {
                        0.5 * v
                            * (1.0
                                + ((2.0 / std::f32::consts::PI).sqrt()
                                    * (v + 0.044715 * v * v * v))
                                    .tanh())
                    })
                    .collect();
                x.iter()
                    .zip(self.linear(&hmid, "mlp.fc2", c))
                    .map(|(u, v)| u + v)
                    .collect()
            })
            .collect()
    }
}

#[test]
fn one_window_without_shift_is_global_self_attention() {
    let (dim, heads, m) = (16, 2, 6);
    let (vm, b) = block(cfg(dim, heads, m, false));
    let reference = Reference::new(&vm, dim, heads, m);
    let x = Tensor::randn(0f32, 1.0, (2, m, m, dim), &Device::Cpu).unwrap();
    let y = b.forward(&x).unwrap();
    // The differentiable path (weights as Vars) must agree too.
    let trainable = WindowBlock::new(
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
        cfg(dim, heads, m, false),
    )
    .unwrap();
    assert!(max_abs_diff(&y, &trainable.forward(&x).unwrap()) < 1e-4);
    for bi in 0..2 {
        let tokens = x
            .get(bi)
            .unwrap()
            .reshape((m * m, dim))
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let want = reference.forward(&tokens);
        let got = y
            .get(bi)
            .unwrap()
            .reshape((m * m, dim))
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let worst = want
            .iter()
            .flatten()
            .zip(got.iter().flatten())
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(
            worst < 1e-4,
            "batch {bi}: max |block - reference| = {worst}"
        );
    }
}

#[test]
fn shifted_mask_blocks_attention_across_the_wrap_around() {
    // 8x8 map, window 4, shift 2: after the cyclic shift the bottom-right window holds original rows
    // {6,7,0,1} x cols {6,7,0,1}; the tokens of rows {0,1} x cols {0,1} come from the opposite corner and
    // must see only each other.
    let (_vm, b) = block(cfg(16, 2, 4, true));
    let x = Tensor::randn(0f32, 1.0, (1, 8, 8, 16), &Device::Cpu).unwrap();
    let corner = |t: &Tensor| t.narrow(1, 0, 2).unwrap().narrow(2, 0, 2).unwrap();
    let y = b.forward(&x).unwrap();

    // Perturb every token outside the 2x2 corner.
    let mut keep = vec![0f32; 64];
    for r in 0..2 {
        for c in 0..2 {
            keep[r * 8 + c] = 1.0;
        }
    }
    let keep = Tensor::from_vec(keep, (1, 8, 8, 1), &Device::Cpu).unwrap();
    let noise = (Tensor::randn(0f32, 3.0, x.shape(), &Device::Cpu)
        .unwrap()
        .broadcast_mul(&(1.0 - &keep).unwrap()))
    .unwrap();
    let y2 = b.forward(&(&x + noise).unwrap()).unwrap();
    let corner_change = max_abs_diff(&corner(&y), &corner(&y2));
    assert!(
        corner_change < 1e-5,
        "masked corner changed by {corner_change}"
    );

    // Control: the same window's other region (rows 6,7 x cols 6,7) sees its own perturbed tokens.
    let far = |t: &Tensor| t.narrow(1, 6, 2).unwrap().narrow(2, 6, 2).unwrap();
    // Random noise, not a constant: LayerNorm would cancel a constant shift of a token's channels.
    let y_only_far = {
        let mut m = vec![0f32; 64];
        m[7 * 8 + 7] = 1.0;
        let m = Tensor::from_vec(m, (1, 8, 8, 1), &Device::Cpu).unwrap();
        let noise = Tensor::randn(0f32, 3.0, (1, 1, 1, 16), &Device::Cpu).unwrap();
        b.forward(&(&x + m.broadcast_mul(&noise).unwrap()).unwrap())
            .unwrap()
    };
    // Token (6,6) is not itself perturbed, so any change is attention to (7,7).
    let d66 = max_abs_diff(
        &far(&y).narrow(1, 0, 1).unwrap().narrow(2, 0, 1).unwrap(),
        &far(&y_only_far)
            .narrow(1, 0, 1)
            .unwrap()
            .narrow(2, 0, 1)
            .unwrap(),
    );
    assert!(
        d66 > 1e-3,
        "token (6,6) should attend to (7,7) in its region, change {d66}"
    );
    assert!(max_abs_diff(&corner(&y), &corner(&y_only_far)) < 1e-5);
}

#[test]
fn fast_gelu_matches_candle_tanh_gelu_and_its_gradient() {
    let mut v: Vec<f32> = Tensor::randn(0f32, 3.0, 5000, &Device::Cpu)
        .unwrap()
        .to_vec1()
        .unwrap();
    v.extend([-1e4f32, -100.0, -20.0, -1e-8, 0.0, 1e-8, 20.0, 100.0, 1e4]);
    let x = Var::from_vec(v, 5009, &Device::Cpu).unwrap();
    let ours = gelu(x.as_tensor()).unwrap();
    let theirs = x.as_tensor().gelu().unwrap();
    let d = max_abs_diff(&ours, &theirs);
    assert!(d < 1e-4, "forward differs by {d}");
    let w = Tensor::randn(0f32, 1.0, 5009, &Device::Cpu).unwrap();
    let g_ours = (ours * &w).unwrap().sum_all().unwrap().backward().unwrap();
    let g_theirs = (theirs * &w)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let (a, b) = (g_ours.get(&x).unwrap(), g_theirs.get(&x).unwrap());
    let d = max_abs_diff(a, b);
    assert!(d < 1e-4, "gradient differs by {d}");
    assert!(a.to_vec1::<f32>().unwrap().iter().all(|f| f.is_finite()));
    // Multi-dimensional, non-contiguous input keeps its shape.
    let t = Tensor::randn(0f32, 1.0, (3, 4, 5), &Device::Cpu)
        .unwrap()
        .transpose(0, 2)
        .unwrap();
    let y = gelu(&t).unwrap();
    assert_eq!(y.dims(), &[5, 4, 3]);
    assert!(max_abs_diff(&y, &t.gelu().unwrap()) < 1e-5);
}

#[test]
fn swin_tiny_shapes() {
    let vb = VarBuilder::zeros(DType::F32, &Device::Cpu);
    let net = SwinT::new(vb, &SwinConfig::tiny()).unwrap();
    assert_eq!(net.out_channels(), vec![96, 192, 384, 768]);
    assert_eq!(net.strides(), vec![4, 8, 16, 32]);
    for (h, w, want) in [
        (224, 224, [(56, 56), (28, 28), (14, 14), (7, 7)]),
        // Non-square and not a multiple of 32: sides round up at each stage.
        (100, 150, [(25, 38), (13, 19), (7, 10), (4, 5)]),
    ] {
        let x = Tensor::randn(0f32, 1.0, (1, 3, h, w), &Device::Cpu).unwrap();
        let outs = net.forward(&x).unwrap();
        assert_eq!(outs.len(), 4);
        for (l, (o, (oh, ow))) in outs.iter().zip(want).enumerate() {
            assert_eq!(
                o.dims(),
                &[1, net.out_channels()[l], oh, ow],
                "input {h}x{w} level {l}"
            );
        }
    }
    // normalize: ImageNet mean maps to 0, mean + std to 1.
    let rgb = Tensor::new(
        &[0.485f32 * 255.0, 0.456 * 255.0 + 0.224 * 255.0, 0.0],
        &Device::Cpu,
    )
    .unwrap()
    .reshape((1, 3, 1, 1))
    .unwrap();
    let n = net
        .normalize(&rgb)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert!(
        n[0].abs() < 1e-5 && (n[1] - 1.0).abs() < 1e-5 && (n[2] + 0.406 / 0.225).abs() < 1e-4,
        "{n:?}"
    );
}

#[test]
fn training_step_reaches_every_variable() {
    // Small config, same code path: padding (stage 4 is 2x2 in a window of 4), shifts, merging.
    let cfg = SwinConfig {
        embed_dim: 16,
        depths: vec![2, 2, 2, 2],
        heads: vec![1, 2, 4, 8],
        window: 4,
        mlp_ratio: 2.0,
        patch_size: 4,
    };
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let net = SwinT::new(vb, &cfg).unwrap();
    let x = Tensor::randn(0f32, 1.0, (2, 3, 64, 48), &Device::Cpu).unwrap();
    let loss_of = |outs: Vec<Tensor>| -> Tensor {
        let mut total = Tensor::zeros((), DType::F32, &Device::Cpu).unwrap();
        for o in outs {
            // Pull every level towards a fixed pattern so the loss is not trivially zero-gradient.
            total = (total + (o - 0.5).unwrap().sqr().unwrap().mean_all().unwrap()).unwrap();
        }
        total
    };
    // The inference path (fused kernels, frozen weights) and the differentiable one agree.
    let frozen = SwinT::new(freeze(&vm), &cfg).unwrap();
    let fast = frozen.forward(&x).unwrap();
    let tracked = net.forward(&x).unwrap();
    for (a, b) in fast.iter().zip(&tracked) {
        assert!(max_abs_diff(a, b) < 1e-4);
    }

    let loss = loss_of(tracked);
    let before = loss.to_scalar::<f32>().unwrap();
    let grads = loss.backward().unwrap();
    let vars = vm.data().lock().unwrap().clone();
    assert!(
        vars.len() > 50,
        "expected the whole network in the VarMap, got {}",
        vars.len()
    );
    for (name, var) in &vars {
        let g = grads
            .get(var)
            .unwrap_or_else(|| panic!("no gradient for {name}"));
        let v = g.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(
            v.iter().all(|f| f.is_finite()),
            "non-finite gradient for {name}"
        );
        // The key bias adds the same logit to every key of a query, which softmax cancels: its gradient
        // is zero in exact arithmetic, so it is exempt from this check.
        if !name.ends_with("qkv.bias") {
            assert!(v.iter().any(|f| *f != 0.0), "all-zero gradient for {name}");
        }
    }
    let mut opt = candle_nn::SGD::new(vm.all_vars(), 0.05).unwrap();
    opt.step(&grads).unwrap();
    let after = loss_of(net.forward(&x).unwrap())
        .to_scalar::<f32>()
        .unwrap();
    assert!(
        after < before,
        "one SGD step should lower the loss: {before} -> {after}"
    );
}

#[test]
fn tanh_gelu_is_close_to_erf_gelu() {
    // swin::gelu is the tanh form (tested above); it stays this close to the exact, erf form.
    let g = Tensor::randn(0f32, 2.0, (1, 48 * 48, 512), &Device::Cpu).unwrap();
    let d = max_abs_diff(&g.gelu().unwrap(), &g.gelu_erf().unwrap());
    assert!(d < 2e-3, "tanh vs erf gelu differ by {d}");
}
