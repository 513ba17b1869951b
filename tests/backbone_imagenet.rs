//! The pretrained EfficientNet-Lite0 trunk against real photos: a port that is off by a padding side, a
//! folded batch norm or a channel order does not classify a cat as a cat.
//!
//! Needs `pretrained/` from `scripts/fetch_pretrained.sh`. Timings: `cargo test --test backbone_imagenet
//! -- --ignored --nocapture` (printed, never asserted).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor, D};
use candle_nn::VarBuilder;
use image::imageops::FilterType;
use skupatch::model::backbone::Backbone;
use skupatch::model::efficientnet::EfficientNetLite0;
use skupatch::model::kernels::depthwise::{
    dense_conv2d, depthwise_conv2d, pointwise_conv2d, Activation, DepthwiseConfig, Padding,
};

fn pretrained(rel: &str) -> Result<PathBuf> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("pretrained")
        .join(rel);
    if !p.exists() {
        bail!(
            "{} is missing: run scripts/fetch_pretrained.sh",
            p.display()
        );
    }
    Ok(p)
}

fn load_model() -> Result<EfficientNetLite0> {
    let path = pretrained("efficientnet-lite0.safetensors")?;
    // SAFETY: the file is not modified while mapped (it is written once by the fetch script).
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[path], DType::F32, &Device::Cpu)? };
    Ok(EfficientNetLite0::new(vb)?)
}

/// Short side to 256 (bilinear), centre crop 224, `[1, 3, 224, 224]` RGB in [0, 255].
fn load_photo(name: &str) -> Result<Tensor> {
    let path = pretrained(&format!("photos/{name}"))?;
    let img = image::open(&path)
        .with_context(|| format!("decoding {}", path.display()))?
        .to_rgb8();
    let (w, h) = img.dimensions();
    let scale = 256.0 / w.min(h) as f32;
    let (nw, nh) = (
        ((w as f32 * scale).round() as u32).max(224),
        ((h as f32 * scale).round() as u32).max(224),
    );
    let resized = image::imageops::resize(&img, nw, nh, FilterType::Triangle);
    let crop =
        image::imageops::crop_imm(&resized, (nw - 224) / 2, (nh - 224) / 2, 224, 224).to_image();
    let hwc = Tensor::from_vec(crop.into_raw(), (224, 224, 3), &Device::Cpu)?;
    Ok(hwc.permute((2, 0, 1))?.to_dtype(DType::F32)?.unsqueeze(0)?)
}

/// Top-5 (class, probability) of one photo.
fn top5(model: &EfficientNetLite0, name: &str) -> Result<Vec<(usize, f32)>> {
    let x = model.normalize(&load_photo(name)?)?;
    let logits = model.classify(&x)?;
    assert_eq!(logits.dims(), &[1, 1000]);
    let probs: Vec<f32> = candle_nn::ops::softmax(&logits, D::Minus1)?
        .squeeze(0)?
        .to_vec1()?;
    let mut idx: Vec<usize> = (0..probs.len()).collect();
    idx.sort_by(|&a, &b| probs[b].total_cmp(&probs[a]));
    let top: Vec<(usize, f32)> = idx.iter().take(5).map(|&i| (i, probs[i])).collect();
    println!(
        "{name}: top-5 {}",
        top.iter()
            .map(|(i, p)| format!("{i} ({p:.3})"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(top)
}

#[test]
fn classifies_imagenet_photos() -> Result<()> {
    let model = load_model()?;
    let cat = top5(&model, "chelsea.png")?;
    assert!(
        (281..=285).contains(&cat[0].0),
        "chelsea: top-1 {:?} is not a cat class (281..=285)",
        cat[0]
    );
    assert!(
        cat[0].1 > 0.2,
        "chelsea: cat with low confidence {:?}",
        cat[0]
    );
    let coffee = top5(&model, "coffee.png")?;
    assert!(
        [967, 968, 504].contains(&coffee[0].0),
        "coffee: top-1 {:?} is not espresso/cup/mug",
        coffee[0]
    );
    Ok(())
}

#[test]
fn features_are_batch_independent_and_shaped() -> Result<()> {
    // A batch of two different photos gives each photo's single-item features.
    let model = load_model()?;
    let a = model.normalize(&load_photo("chelsea.png")?)?;
    let b = model.normalize(&load_photo("coffee.png")?)?;
    let both = model.forward_features(&Tensor::cat(&[&a, &b], 0)?)?;
    let single = model.forward_features(&b)?;
    for ((f, s), (c, st)) in both
        .iter()
        .zip(&single)
        .zip(model.out_channels().into_iter().zip(model.strides()))
    {
        assert_eq!(f.dims(), &[2, c, 224 / st, 224 / st]);
        let d = (f.get(1)? - s.squeeze(0)?)?
            .abs()?
            .flatten_all()?
            .max(0)?
            .to_scalar::<f32>()?;
        assert!(d < 1e-3, "batched vs single features differ by {d}");
    }
    Ok(())
}

/// Best and median wall time of `reps` runs after a warm-up (the best is the least disturbed by
/// other work on this shared 2-core machine).
fn time_ms(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<(f64, f64)> {
    f()?; // warm-up: first-touch allocations, thread pool start
    let mut runs = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t = Instant::now();
        f()?;
        runs.push(t.elapsed().as_secs_f64() * 1e3);
    }
    runs.sort_by(f64::total_cmp);
    Ok((runs[0], runs[reps / 2]))
}

#[test]
#[ignore = "timing report, run with --ignored --nocapture"]
fn timing_report() -> Result<()> {
    let model = load_model()?;
    println!("rayon threads: {}", rayon::current_num_threads());
    for size in [384usize, 512] {
        let x = Tensor::randn(0f32, 1., (1, 3, size, size), &Device::Cpu)?;
        let (best, med) = time_ms(10, || {
            model.forward_features(&x).map(|_| ()).map_err(Into::into)
        })?;
        println!("forward_features batch 1 {size}x{size}: best {best:.1} ms, median {med:.1} ms");
    }
    // A typical layer: block 4's depthwise 5x5, 240 channels at stride 8 of a 384 input (48 x 48).
    let x = Tensor::randn(0f32, 1., (1, 240, 48, 48), &Device::Cpu)?;
    let w = Tensor::randn(0f32, 1., (240, 1, 5, 5), &Device::Cpu)?;
    let cfg = DepthwiseConfig {
        stride: 1,
        padding: Padding::symmetric(2),
        activation: Activation::Identity,
    };
    let (ours, _) = time_ms(20, || {
        depthwise_conv2d(&x, &w, None, &cfg)
            .map(|_| ())
            .map_err(Into::into)
    })?;
    let (candle, _) = time_ms(3, || {
        x.conv2d(&w, 2, 1, 1, 240).map(|_| ()).map_err(Into::into)
    })?;
    println!(
        "depthwise 5x5 240ch 48x48 (block 4 at 384 px): ours {ours:.3} ms, candle grouped conv2d {candle:.1} ms ({:.0}x)",
        candle / ours
    );
    Ok(())
}

/// Per-layer times of the Lite0 layer shapes at 384 px (random weights): where the trunk spends time.
#[test]
#[ignore = "timing report, run with --ignored --nocapture"]
fn layer_breakdown() -> Result<()> {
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
        let (b, _) = time_ms(5, || f().map(|_| ()))?;
        Ok((out, b))
    };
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
            println!("k{k} s{stride} {cin:>3}->{mid:>4}->{c:>3} at {hh:>3}px: expand {t_exp:.2} dw {t_dw:.2} project {t_proj:.2} ms");
            pw_total += t_exp + t_proj;
            dw_total += t_dw;
            h = out;
            cin = c;
        }
    }
    println!("sum of best times: stem {stem:.1} ms, pointwise {pw_total:.1} ms, depthwise {dw_total:.1} ms");
    Ok(())
}
