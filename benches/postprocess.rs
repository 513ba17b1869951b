//! Instances out: the time `postprocess::instances` takes for ten detections at three scene sizes (with
//! and without dropping stray mask parts), the SKUs of a call weighing on each other (cross-SKU
//! arbitration against pixel occupancy), the monochrome check every Segment call makes on its bin,
//! decoding and letterboxing a bin (images in), and the mask codec's reconstruction IoU over
//! (resolution R, coefficients M), the table `MaskCodecConfig::default()` was chosen from.
//!
//! `cargo bench --bench postprocess -- [--iters 20]`

// The same allocator as the `skupatch` binary, so the figures are the server's.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[path = "../tests/support/mask_shapes.rs"]
mod mask_shapes;

use image::{Rgb, RgbImage};
use skupatch::inference::arbitration::{arbitrate, CrossSkuConfig};
use skupatch::inference::config::DEFAULT_MASK_MIN_PART;
use skupatch::inference::instance::Instance;
use skupatch::inference::monochrome::is_monochrome;
use skupatch::inference::occupancy;
use skupatch::inference::postprocess::{
    instances, Letterbox, PostprocessConfig, RawDetections, DEFAULT_NMS_IOU,
};
use skupatch::model::dct::{crop_to_box, MaskCodec, MaskCodecConfig};

/// Ten ellipse detections of one SKU, side by side across the image and not overlapping, with
/// scores above any threshold.
fn ten_detections(lb: &Letterbox, codec: &MaskCodec) -> RawDetections {
    let r = codec.config().resolution;
    // An ellipse filling its box, directly in box coordinates.
    let target: Vec<f32> = (0..r * r)
        .map(|k| {
            let (u, v) = ((k % r) as f32 + 0.5, (k / r) as f32 + 0.5);
            let (du, dv) = (u / r as f32 - 0.5, v / r as f32 - 0.5);
            (du * du + dv * dv <= 0.25) as u8 as f32
        })
        .collect();
    let coeffs = codec.encode(&target);
    let (w, h) = (lb.orig_width as f32, lb.orig_height as f32);
    let mut raw = RawDetections::default();
    for i in 0..10 {
        let x0 = w * (0.03 + 0.095 * i as f32);
        let y0 = h * (0.1 + 0.03 * i as f32);
        let xyxy = [x0, y0, x0 + w * 0.085, y0 + h * (0.25 + 0.02 * i as f32)];
        raw.scores.push(0.9 - 0.01 * i as f32);
        raw.boxes.push(lb.orig_to_normalized(xyxy));
        raw.mask_coeffs.push(coeffs.clone());
    }
    raw
}

#[path = "support/timing.rs"]
mod timing;
use timing::{median_ms, time_ms};

fn postprocess_table(iters: usize) {
    let codec = MaskCodec::new(MaskCodecConfig::default());
    let cfg = PostprocessConfig {
        score_threshold: 0.5,
        nms_iou: Some(DEFAULT_NMS_IOU),
        cross_sku: None,
        ..PostprocessConfig::default()
    };
    println!("\npostprocess::instances, 10 detections, mask NMS {DEFAULT_NMS_IOU}, {iters} runs");
    println!(
        "| {:<11} | {:<9} | {:<10} | {:>9} | {:>9} | {:>7} | {:>9} |",
        "scene", "canvas", "mask parts", "median ms", "best ms", "kept", "mask px"
    );
    println!("|{}|", ["-"; 7].map(|_| "-----------").join("|"));
    for (w, h, cw, ch) in [
        (640, 480, 512, 384),
        (1920, 1080, 1024, 1024),
        (4032, 3024, 512, 384),
    ] {
        let lb = Letterbox::fit(w, h, cw, ch);
        let raw = ten_detections(&lb, &codec);
        // Every part kept, and the shipped cut (which walks each mask's runs once more).
        for min_part in [None, Some(DEFAULT_MASK_MIN_PART)] {
            let cfg = PostprocessConfig {
                mask_min_part: min_part,
                ..cfg
            };
            let out = instances(&raw, &lb, &codec, &cfg);
            let area: u64 = out.iter().map(|i| i.mask.area()).sum();
            let (median, best) = time_ms(iters, || {
                instances(&raw, &lb, &codec, &cfg);
            });
            println!(
                "| {:<11} | {:<9} | {:<10} | {median:>9.2} | {best:>9.2} | {:>7} | {area:>9} |",
                format!("{w}x{h}"),
                format!("{cw}x{ch}"),
                min_part.map_or("all".to_string(), |f| format!(">= {f}")),
                out.len()
            );
        }
    }
}

/// crop -> encode -> decode -> threshold 0.5, IoU against the thresholded crop at R x R, over the bin
/// shape families of `tests/support/mask_shapes.rs` (the test of the default codec uses the same).
fn codec_table() {
    let (w, h) = (400usize, 400usize);
    let shapes = mask_shapes::bin_shapes(2024, 24, w, h);
    let default = MaskCodecConfig::default();
    println!(
        "\nmask codec reconstruction IoU, {} shapes on {w}x{h} (* the default)",
        shapes.len()
    );
    println!(
        "| {:<5} | {:>4} | {:>6} | {:>6} | {:>15} | {} |",
        "R",
        "M",
        "mean",
        "min",
        "worst kind mean",
        mask_shapes::KIND_NAMES.join(" / ")
    );
    println!("|{}|", ["-"; 6].map(|_| "--------").join("|"));
    for r in [64usize, 128] {
        let crops: Vec<(usize, Vec<f32>)> = shapes
            .iter()
            .map(|(k, m)| (*k, crop_to_box(m, h, w, mask_shapes::tight_box(m, w), r)))
            .collect();
        for m in [64usize, 128, 200, 256, 300] {
            let cfg = MaskCodecConfig {
                resolution: r,
                coefficients: m,
            };
            let codec = MaskCodec::new(cfg);
            let mut iou = mask_shapes::IouByKind::default();
            for (k, crop) in &crops {
                iou.add(
                    *k,
                    mask_shapes::binary_iou(crop, &codec.decode(&codec.encode(crop))),
                );
            }
            let mark = if cfg == default { "*" } else { " " };
            println!(
                "| {r:<4}{mark} | {m:>4} | {:>6.4} | {:>6.4} | {:>15.4} | {} |",
                iou.mean(),
                iou.min,
                iou.worst_kind_mean(),
                iou.kind_means()
                    .iter()
                    .map(|v| format!("{v:.3}"))
                    .collect::<Vec<_>>()
                    .join(" / ")
            );
        }
    }
}

/// Images in, as a Segment call takes them: decoding the bytes (`imageio::decode_rgb`) and
/// letterboxing onto the 512x384 canvas (`preprocess::image_to_canvas`), on a shared dev-set bin
/// (PNG as shipped, and the same pixels as JPEG at quality 90) when it is there, and on a flat
/// synthetic 640x480 PNG like the load benchmark's.
fn input_table(iters: usize) {
    use skupatch::imageio::{decode_rgb, DecodeLimits};
    use skupatch::model::preprocess::image_to_canvas;
    let limits = DecodeLimits {
        max_pixels: 1 << 26,
        min_side: 8,
    };
    let mut inputs: Vec<(String, Vec<u8>)> = Vec::new();
    let dev = std::path::Path::new("../shared/devset/skupatch_dev_v1/images/00000.png");
    if let Ok(png) = std::fs::read(dev) {
        let rgb = decode_rgb(&png, &limits).expect("dev-set bin decodes");
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90)
            .encode_image(&rgb)
            .expect("JPEG encodes");
        inputs.push(("dev-set bin, PNG".into(), png));
        inputs.push(("dev-set bin, JPEG q90".into(), jpeg));
    }
    let flat = RgbImage::from_fn(640, 480, |x, y| {
        if (x / 9 + y / 9) % 2 == 0 {
            Rgb([200, 60, 40])
        } else {
            Rgb([60, 70, 85])
        }
    });
    let mut png = Vec::new();
    flat.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .expect("PNG encodes");
    inputs.push(("flat synthetic, PNG".into(), png));
    println!("\nimages in per Segment call (640x480 bin onto the 512x384 canvas)");
    println!(
        "| {:<21} | {:>8} | {:>16} | {:>16} |",
        "bytes", "KiB", "decode median ms", "canvas median ms"
    );
    println!("|{}|", ["-"; 4].map(|_| "------------------").join("|"));
    for (name, bytes) in &inputs {
        let decode = median_ms(iters, || {
            std::hint::black_box(decode_rgb(bytes, &limits).unwrap());
        });
        let rgb = decode_rgb(bytes, &limits).unwrap();
        let canvas = median_ms(iters, || {
            std::hint::black_box(image_to_canvas(&rgb, [512, 384]));
        });
        println!(
            "| {name:<21} | {:>8.0} | {decode:>16.2} | {canvas:>16.2} |",
            bytes.len() as f64 / 1024.0
        );
    }
}

/// `per_sku` SKUs with `each` overlapping ellipse instances apiece on a `w x h` bin, scores falling.
fn crowded_bin(w: u32, h: u32, per_sku: usize, each: usize) -> Vec<Vec<Instance>> {
    let n = per_sku * each;
    (0..per_sku)
        .map(|k| {
            (0..each)
                .map(|i| {
                    let j = i * per_sku + k;
                    // A 10 x 10 lattice of centres, each ellipse a little wider than its cell, so
                    // neighbours overlap as a heap's items do.
                    let (cx, cy) = (
                        (j % 10) as f32 * w as f32 / 10.0 + w as f32 / 20.0,
                        (j / 10 % 10) as f32 * h as f32 / 10.0 + h as f32 / 20.0,
                    );
                    let (rx, ry) = (w as f32 / 12.0, h as f32 / 12.0);
                    let m: Vec<u8> = (0..w * h)
                        .map(|p| {
                            let (x, y) = ((p % w) as f32 - cx, (p / w) as f32 - cy);
                            u8::from((x / rx).powi(2) + (y / ry).powi(2) <= 1.0)
                        })
                        .collect();
                    Instance::of_mask(
                        0.95 - 0.9 * j as f32 / n as f32,
                        skupatch::rle::Rle::from_mask(&m, h, w),
                    )
                })
                .collect()
        })
        .collect()
}

/// One call's per-SKU instance lists, changed in place.
type Step = dyn Fn(&mut Vec<Vec<Instance>>);

/// The SKUs of one call weighing on each other after post-processing: the cross-SKU arbitration
/// (pairwise mask IoU) against pixel occupancy (each mask's runs against those already claimed).
fn competition_table(iters: usize) {
    println!(
        "
SKUs of a call weighing on each other (4 SKUs, overlapping instances)"
    );
    println!(
        "| {:<11} | {:>9} | {:<12} | {:>9} | {:>9} |",
        "scene", "instances", "step", "median ms", "best ms"
    );
    println!("|{}|", ["-"; 5].map(|_| "-----------").join("|"));
    for (w, h) in [(640, 480), (1920, 1080)] {
        for each in [5, 25] {
            let bin = crowded_bin(w, h, 4, each);
            let steps: [(&str, &Step); 2] = [
                ("arbitration", &|l| {
                    arbitrate(l, &CrossSkuConfig::default(), 0.0)
                }),
                ("occupancy", &|l| occupancy::rescore(l, 3.0, true, 0.0)),
            ];
            for (name, step) in steps {
                let (median, best) = time_ms(iters, || {
                    let mut l = bin.clone();
                    step(&mut l);
                    std::hint::black_box(l);
                });
                println!(
                    "| {:<11} | {:>9} | {name:<12} | {median:>9.3} | {best:>9.3} |",
                    format!("{w}x{h}"),
                    4 * each
                );
            }
        }
    }
}

/// `inference::monochrome::is_monochrome` on grey bins (every pixel read) and colour ones (it stops
/// at the first 0.2 % of coloured pixels).
fn monochrome_table(iters: usize) {
    println!("\nmonochrome check per bin (`is_monochrome`)");
    println!(
        "| {:<11} | {:<7} | {:>9} | {:>9} |",
        "scene", "kind", "median ms", "best ms"
    );
    println!("|{}|", ["-"; 4].map(|_| "-----------").join("|"));
    for (w, h) in [(640, 480), (1920, 1080)] {
        for grey in [true, false] {
            let img = RgbImage::from_fn(w, h, |x, y| {
                let v = ((x * 7 + y * 3) % 256) as u8;
                if grey {
                    Rgb([v, v, v])
                } else {
                    Rgb([v, v / 2, 255 - v])
                }
            });
            assert_eq!(is_monochrome(&img), grey);
            let (median, best) = time_ms(iters, || {
                std::hint::black_box(is_monochrome(&img));
            });
            let kind = if grey { "grey" } else { "colour" };
            println!(
                "| {:<11} | {kind:<7} | {median:>9.3} | {best:>9.3} |",
                format!("{w}x{h}")
            );
        }
    }
}

fn main() {
    let iters = timing::flag("--iters", 20);
    println!("machine: {}", skupatch::machine::describe());
    postprocess_table(iters);
    competition_table(iters);
    monochrome_table(iters);
    input_table(iters);
    codec_table();
}
