//! `skupatch segment`: one SKU's patch photos and one scene -> the Segment response as JSON (proto3's
//! JSON mapping, what grpcurl prints) and, optionally, an overlay PNG for a person to check.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};
use image::RgbImage;

use crate::inference::instance::Instance;
use crate::inference::job::SegmentJob;
use crate::inference::pipeline::Pipeline;
use crate::inference::postprocess::PostprocessConfig;

#[derive(clap::Args, Debug)]
pub struct SegmentArgs {
    #[arg(long, default_value = crate::config::DEFAULT_MODEL_DIR)]
    pub model: PathBuf,
    /// Folder of one SKU's patch photos (PNG/JPEG).
    #[arg(long)]
    pub patches: PathBuf,
    #[arg(long)]
    pub image: PathBuf,
    #[arg(long, default_value = "result.json")]
    pub out: PathBuf,
    #[arg(long)]
    pub overlay: Option<PathBuf>,
    /// The SKU id written into the result.
    #[arg(long, default_value = "sku")]
    pub sku_id: String,
    /// Keep instances scoring at least this (default: the checkpoint's operating threshold, else 0.3).
    #[arg(long, value_parser = crate::inference::config::parse_unit_interval)]
    pub score_threshold: Option<f32>,
    #[arg(long, default_value_t = crate::inference::postprocess::DEFAULT_MAX_INSTANCES)]
    pub max_instances: usize,
    /// Also look at the image mirrored left-right and merge both views (`SegmentRequest.mirror`)
    #[arg(long)]
    pub mirror: bool,
}

fn read_rgb(path: &std::path::Path) -> Result<RgbImage> {
    Ok(image::open(path)
        .with_context(|| format!("reading {}", path.display()))?
        .to_rgb8())
}

/// Runs the command; returns a one-line summary for the terminal.
pub fn run(a: &SegmentArgs) -> Result<String> {
    let pipeline = Pipeline::load(&a.model)?;
    let paths = crate::dataset::list_images(&a.patches)?;
    anyhow::ensure!(
        !paths.is_empty(),
        "no PNG/JPEG patches in {}",
        a.patches.display()
    );
    let patches = paths
        .iter()
        .map(|p| read_rgb(p))
        .collect::<Result<Vec<_>>>()?;
    let scene = read_rgb(&a.image)?;
    let t = std::time::Instant::now();
    let emb = Arc::new(pipeline.embed_patches_as(&patches, pipeline.view_for(&scene))?);
    let defaults = pipeline.postprocess_defaults();
    let pp = PostprocessConfig {
        score_threshold: a.score_threshold.unwrap_or(defaults.score_threshold),
        max_instances: a.max_instances,
        ..defaults
    };
    let job = SegmentJob::prepare(&pipeline, &scene, vec![emb], a.mirror)?;
    let instances = job.run(&pipeline, &pp, usize::MAX)?.remove(0);
    let ms = t.elapsed().as_secs_f64() * 1e3;
    let json = response_json(&a.sku_id, &instances, &scene, pipeline.model_id());
    std::fs::write(&a.out, serde_json::to_string_pretty(&json)?)
        .with_context(|| format!("writing {}", a.out.display()))?;
    if let Some(path) = &a.overlay {
        overlay(&scene, &instances)
            .save(path)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(format!(
        "{} instances of {} in {} ({ms:.0} ms) -> {}",
        instances.len(),
        a.sku_id,
        a.image.display(),
        a.out.display()
    ))
}

/// `SegmentResponse` in proto3's JSON mapping (what grpcurl prints), for the offline `segment` command.
pub fn response_json(
    sku_id: &str,
    instances: &[Instance],
    image: &RgbImage,
    model_id: &str,
) -> serde_json::Value {
    let instances: Vec<serde_json::Value> = instances
        .iter()
        .map(|i| {
            serde_json::json!({
                "skuId": sku_id,
                "score": i.score,
                "box": {"x": i.bbox[0], "y": i.bbox[1], "width": i.bbox[2], "height": i.bbox[3]},
                "mask": {"height": i.mask.height, "width": i.mask.width, "counts": i.mask.to_compressed(), "area": i.mask.area()},
                "rotatedBox": {
                    "centerX": i.rotated_box.center_x, "centerY": i.rotated_box.center_y,
                    "width": i.rotated_box.width, "height": i.rotated_box.height, "angleDeg": i.rotated_box.angle_deg,
                },
            })
        })
        .collect();
    serde_json::json!({
        "instances": instances,
        "imageWidth": image.width(),
        "imageHeight": image.height(),
        "modelId": model_id,
    })
}

/// The scene with each instance's mask tinted in its own colour and its box outlined, for a person to check.
pub fn overlay(image: &RgbImage, instances: &[Instance]) -> RgbImage {
    const COLOURS: [[u8; 3]; 8] = [
        [255, 64, 64],
        [64, 220, 64],
        [64, 128, 255],
        [255, 200, 0],
        [255, 0, 255],
        [0, 230, 230],
        [255, 128, 0],
        [160, 90, 255],
    ];
    let mut out = image.clone();
    let (w, h) = image.dimensions();
    for (k, inst) in instances.iter().enumerate() {
        let c = COLOURS[k % COLOURS.len()];
        let mask = inst.mask.to_mask();
        for (idx, &m) in mask.iter().enumerate() {
            if m != 0 {
                let p = out.get_pixel_mut(idx as u32 % w, idx as u32 / w);
                for (v, &t) in p.0.iter_mut().zip(&c) {
                    *v = ((*v as u16 + t as u16) / 2) as u8;
                }
            }
        }
        let [x, y, bw, bh] = inst.bbox;
        let (x0, y0) = (x.max(0.0) as u32, y.max(0.0) as u32);
        let (x1, y1) = (((x + bw) as u32).min(w - 1), ((y + bh) as u32).min(h - 1));
        for xx in x0..=x1 {
            out.put_pixel(xx, y0.min(h - 1), image::Rgb(c));
            out.put_pixel(xx, y1, image::Rgb(c));
        }
        for yy in y0..=y1 {
            out.put_pixel(x0.min(w - 1), yy, image::Rgb(c));
            out.put_pixel(x1, yy, image::Rgb(c));
        }
    }
    out
}
