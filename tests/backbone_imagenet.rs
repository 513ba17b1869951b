//! The pretrained EfficientNet-Lite0 trunk against real photos: a port that is off by a padding side, a
//! folded batch norm or a channel order does not classify a cat as a cat.
//!
//! Needs `pretrained/` from `scripts/fetch_pretrained.sh`. Timings: `cargo bench --bench kernels`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor, D};
use candle_nn::VarBuilder;
use image::imageops::FilterType;
use skupatch::model::backbone::Backbone;
use skupatch::model::efficientnet::EfficientNetLite0;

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
