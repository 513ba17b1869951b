//! Trunk and Swin building blocks on this machine: EfficientNet-Lite0 `forward_features` at 384 and
//! 512 px, its layer shapes one by one, our depthwise 5x5 against candle's grouped conv2d, the GELU
//! forms, a Swin window block and Swin-T tiny.
//!
//! `cargo bench --bench kernels -- [--iters 9]`
//! Lite0 uses `pretrained/efficientnet-lite0.safetensors` when present (scripts/fetch_pretrained.sh),
//! random weights otherwise (timing does not depend on the values). Best and median of the runs after
//! one warm-up; the best is the least disturbed by other work on a shared machine.

// The same allocator as the `skupatch` binary, so the figures are the server's.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use std::path::Path;
use std::time::Instant;

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use skupatch::model::efficientnet::EfficientNetLite0;
use skupatch::model::kernels::depthwise::{
    dense_conv2d, depthwise_conv2d, pointwise_conv2d, Activation, DepthwiseConfig, Padding,
};
use skupatch::model::swin::{gelu, SwinConfig, SwinT, WindowBlock, WindowBlockConfig};

#[path = "support/timing.rs"]
mod timing;

/// (best, median) wall time in ms of `reps` runs after a warm-up, of a fallible step.
fn time_ms(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<(f64, f64)> {
    f()?;
    let mut runs = Vec::with_capacity(reps);
    for _ in 0..reps.max(1) {
        let t = Instant::now();
        f()?;
        runs.push(t.elapsed().as_secs_f64() * 1e3);
    }
    runs.sort_by(f64::total_cmp);
    Ok((runs[0], runs[runs.len() / 2]))
}

/// Random variables as plain tensors: a model built on them runs the inference path, as one loaded
/// from a checkpoint does (a VarMap-backed one takes the slower differentiable path).
fn frozen<T>(build: impl Fn(VarBuilder) -> candle_core::Result<T>) -> Result<T> {
    let vm = VarMap::new();
    build(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))?;
    let plain = skupatch::model::checkpoint::frozen_tensors(&vm)?;
    Ok(build(VarBuilder::from_tensors(
        plain,
        DType::F32,
        &Device::Cpu,
    ))?)
}

fn lite0() -> Result<(EfficientNetLite0, &'static str)> {
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("pretrained/efficientnet-lite0.safetensors");
    if path.exists() {
        // SAFETY: the file is not modified while mapped (it is written once by the fetch script).
        let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[path], DType::F32, &Device::Cpu)? };
        return Ok((EfficientNetLite0::new(vb)?, "pretrained weights"));
    }
    Ok((frozen(EfficientNetLite0::new)?, "random weights"))
}

/// A row of the table.
fn row(what: &str, (best, median): (f64, f64)) {
    println!("| {what:<58} | {best:>9.2} | {median:>9.2} |");
}

fn trunk(iters: usize) -> Result<()> {
    let (model, weights) = lite0()?;
    println!(
        "\n### EfficientNet-Lite0 ({weights}), rayon threads {}",
        rayon::current_num_threads()
    );
    println!("| {:<58} | {:>9} | {:>9} |", "what", "best ms", "median ms");
    println!("|{}|{}|{}|", "-".repeat(60), "-".repeat(11), "-".repeat(11));
    for size in [384usize, 512] {
        let x = Tensor::randn(0f32, 1., (1, 3, size, size), &Device::Cpu)?;
        let t = time_ms(iters, || Ok(model.forward_features(&x).map(|_| ())?))?;
        row(&format!("forward_features batch 1, {size}x{size}"), t);
    }
    // A typical layer: block 4's depthwise 5x5, 240 channels at stride 8 of a 384 input (48 x 48).
    let x = Tensor::randn(0f32, 1., (1, 240, 48, 48), &Device::Cpu)?;
    let w = Tensor::randn(0f32, 1., (240, 1, 5, 5), &Device::Cpu)?;
    let cfg = DepthwiseConfig {
        stride: 1,
        padding: Padding::symmetric(2),
        activation: Activation::Identity,
    };
    let ours = time_ms(2 * iters, || {
        Ok(depthwise_conv2d(&x, &w, None, &cfg).map(|_| ())?)
    })?;
    row("depthwise 5x5, 240 ch, 48x48: ours", ours);
    let candle = time_ms(iters.min(3), || {
        Ok(x.conv2d(&w, 2, 1, 1, 240).map(|_| ())?)
    })?;
    row(
        "depthwise 5x5, 240 ch, 48x48: candle grouped conv2d",
        candle,
    );
    Ok(())
}

/// Per-layer times of the Lite0 layer shapes at 384 px (random weights): where the trunk spends time.
fn layer_breakdown(iters: usize) -> Result<()> {
    let dev = Device::Cpu;
    let size = 384;
    // (kernel, stride, expand, out channels, repeats): the Lite0 stage table.
    let stages = [
        (3, 1, 1, 16, 1),
        (3, 2, 6, 24, 2),
        (5, 2, 6, 40, 2),
        (3, 2, 6, 80, 3),
        (5, 1, 6, 112, 3),
        (5, 2, 6, 192, 4),
        (3, 1, 6, 320, 1),
    ];
    let best = |f: &mut dyn FnMut() -> Result<Tensor>| -> Result<(Tensor, f64)> {
        let out = f()?;
        let (b, _) = time_ms(iters, || f().map(|_| ()))?;
        Ok((out, b))
    };
    println!("\n### Lite0 layer shapes at {size} px, best ms");
    println!(
        "| {:<6} | {:>4} | {:<16} | {:>5} | {:>8} | {:>8} | {:>8} |",
        "kernel", "s", "channels", "px", "expand", "dw", "project"
    );
    println!("|{}|", ["-"; 7].map(|_| "--------").join("|"));
    let x = Tensor::randn(0f32, 1., (1, 3, size, size), &dev)?;
    let w = Tensor::randn(0f32, 0.1, (32, 3, 3, 3), &dev)?;
    let stem_cfg = DepthwiseConfig {
        stride: 2,
        padding: Padding::same_tf(size, size, 3, 2),
        activation: Activation::Relu6,
    };
    let (mut h, stem) = best(&mut || Ok(dense_conv2d(&x, &w, None, &stem_cfg)?))?;
    let (mut pw_total, mut dw_total) = (0.0, 0.0);
    let mut cin = 32;
    for &(k, s, e, c, r) in &stages {
        for i in 0..r {
            let stride = if i == 0 { s } else { 1 };
            let mid = cin * e;
            let (hx, t_exp) = if e != 1 {
                let we = Tensor::randn(0f32, 0.1, (mid, cin, 1, 1), &dev)?;
                best(&mut || Ok(pointwise_conv2d(&h, &we, None, None, Activation::Relu6)?))?
            } else {
                (h.clone(), 0.0)
            };
            let (_, _, hh, ww) = hx.dims4()?;
            let wd = Tensor::randn(0f32, 0.1, (mid, 1, k, k), &dev)?;
            let cfg = DepthwiseConfig {
                stride,
                padding: Padding::same_tf(hh, ww, k, stride),
                activation: Activation::Relu6,
            };
            let (hd, t_dw) = best(&mut || Ok(depthwise_conv2d(&hx, &wd, None, &cfg)?))?;
            let wp = Tensor::randn(0f32, 0.1, (c, mid, 1, 1), &dev)?;
            let skip = (stride == 1 && cin == c).then_some(&h);
            let (out, t_proj) = best(&mut || {
                Ok(pointwise_conv2d(
                    &hd,
                    &wp,
                    None,
                    skip,
                    Activation::Identity,
                )?)
            })?;
            println!(
                "| {:<6} | {stride:>4} | {:<16} | {hh:>5} | {t_exp:>8.2} | {t_dw:>8.2} | {t_proj:>8.2} |",
                format!("{k}x{k}"),
                format!("{cin}->{mid}->{c}")
            );
            pw_total += t_exp + t_proj;
            dw_total += t_dw;
            h = out;
            cin = c;
        }
    }
    println!(
        "sum of best times: stem {stem:.1} ms, pointwise {pw_total:.1} ms, depthwise {dw_total:.1} ms"
    );
    Ok(())
}

fn swin(iters: usize) -> Result<()> {
    let dev = Device::Cpu;
    println!("\n### Swin pieces");
    println!("| {:<58} | {:>9} | {:>9} |", "what", "best ms", "median ms");
    println!("|{}|{}|{}|", "-".repeat(60), "-".repeat(11), "-".repeat(11));
    let g = Tensor::randn(0f32, 2.0, (1, 48 * 48, 512), &dev)?;
    row(
        "add, 1.18M elements (reference)",
        time_ms(iters, || Ok((&g + &g).map(|_| ())?))?,
    );
    row(
        "candle gelu (tanh), 1.18M elements",
        time_ms(iters, || Ok(g.gelu().map(|_| ())?))?,
    );
    row(
        "candle gelu_erf, 1.18M elements",
        time_ms(iters, || Ok(g.gelu_erf().map(|_| ())?))?,
    );
    row(
        "swin::gelu, 1.18M elements",
        time_ms(iters, || Ok(gelu(&g).map(|_| ())?))?,
    );
    for shift in [false, true] {
        let cfg = WindowBlockConfig {
            dim: 128,
            heads: 4,
            window: 8,
            shift,
            mlp_ratio: 4.0,
        };
        let b = frozen(|vb| WindowBlock::new(vb, cfg))?;
        let x = Tensor::randn(0f32, 1.0, (1, 48, 48, 128), &dev)?;
        row(
            &format!("WindowBlock dim 128, 48x48, window 8, heads 4, shift {shift}"),
            time_ms(iters, || Ok(b.forward(&x).map(|_| ())?))?,
        );
    }
    let net = frozen(|vb| SwinT::new(vb, &SwinConfig::tiny()))?;
    let x = Tensor::randn(0f32, 1.0, (1, 3, 224, 224), &dev)?;
    row(
        "SwinT tiny, 224x224, batch 1",
        time_ms(iters.min(5), || {
            Ok(skupatch::model::backbone::Backbone::forward(&net, &x).map(|_| ())?)
        })?,
    );
    Ok(())
}

fn main() -> Result<()> {
    skupatch::cpu_tuning::tune_process(0);
    let iters = timing::flag("--iters", 9);
    trunk(iters)?;
    layer_breakdown(iters.min(5))?;
    swin(iters)
}
