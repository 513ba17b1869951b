//! Load benchmark over loopback: the real server (shipped checkpoint, temp SQLite), C concurrent
//! Segment clients for T seconds, batching on (max_batch_size 8) vs off (1) in the same run.
//!
//! `cargo bench --bench load -- [--clients 8] [--seconds 20] [--model models/cpu]`
//! Prints throughput, p50/p95/p99 latency, batch sizes, the share of each call spent outside the model
//! (gRPC + decode + post-processing + RLE), RegisterSku latency with 5 patches, and peak RSS.

// The same allocator as the `skupatch` binary, so the figures are the server's.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use std::io::Cursor;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use image::{ImageFormat, Rgb, RgbImage};
use skupatch::api;
use skupatch::config::ServeConfig;
use skupatch::proto::segmenter_client::SegmenterClient;
use skupatch::proto::sku_registry_client::SkuRegistryClient;
use skupatch::proto::{RegisterSkuRequest, SegmentRequest};
use tonic::transport::Channel;

struct Args {
    clients: usize,
    seconds: f64,
    model: PathBuf,
    skus_per_call: usize,
}

fn args() -> Args {
    let mut a = Args {
        clients: 8,
        seconds: 20.0,
        model: PathBuf::from("models/cpu"),
        skus_per_call: 1,
    };
    let argv: Vec<String> = std::env::args().collect();
    let mut i = 1;
    while i < argv.len() {
        let next = argv.get(i + 1).cloned().unwrap_or_default();
        match argv[i].as_str() {
            "--clients" => a.clients = next.parse().expect("--clients N"),
            "--seconds" => a.seconds = next.parse().expect("--seconds S"),
            "--model" => a.model = PathBuf::from(next),
            "--skus-per-call" => a.skus_per_call = next.parse().expect("--skus-per-call N"),
            _ => {
                i += 1;
                continue;
            }
        }
        i += 2;
    }
    a
}

fn png(img: &RgbImage) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), ImageFormat::Png)
        .unwrap();
    out
}

/// A 640x480 bin scene and product patches from the synthetic generator's look (kept simple here).
fn scene_and_patches(seed: u8) -> (Vec<u8>, Vec<Vec<u8>>) {
    let product = |w: u32, h: u32| {
        RgbImage::from_fn(w, h, |x, y| {
            if (x / 9 + y / 9) % 2 == 0 {
                Rgb([200, seed, 40])
            } else {
                Rgb([20, 90, 220])
            }
        })
    };
    let mut img = RgbImage::from_pixel(640, 480, Rgb([60, 70, 85]));
    for (x, y) in [(30, 40), (250, 60), (420, 200), (100, 300), (300, 330)] {
        image::imageops::overlay(&mut img, &product(110, 80), x, y);
    }
    let patches = (0..5).map(|i| png(&product(100 + 6 * i, 90))).collect();
    (png(&img), patches)
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn peak_rss_mb() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|kb| kb.parse::<f64>().ok())
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}

/// One Segment call as the client saw it, with the server's timing.
struct Sample {
    total_ms: f64,
    queue_ms: f64,
    inference_ms: f64,
    batch_size: f64,
    preprocess_ms: f64,
    postprocess_ms: f64,
}

struct RunResult {
    label: String,
    calls: usize,
    secs: f64,
    lat_ms: Vec<f64>,
    outside_model_share: f64,
    /// Medians of the server's own timing: decode + letterbox, and post-processing + RLE.
    preprocess_ms: f64,
    postprocess_ms: f64,
    mean_batch: f64,
    register_ms: Vec<f64>,
}

async fn run(a: &Args, max_batch: usize) -> RunResult {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = ServeConfig::defaults();
    cfg.listen = "127.0.0.1:0".parse().unwrap();
    cfg.database = format!(
        "sqlite://{}?mode=rwc",
        dir.path().join("bench.db").display()
    );
    cfg.model = a.model.clone();
    cfg.max_batch_size = max_batch;
    cfg.max_queue = 1024;
    let server = api::start(cfg, std::future::pending())
        .await
        .expect("server");
    server.ready().await.expect("model");
    let ch = Channel::from_shared(format!("http://{}", server.addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut reg = SkuRegistryClient::new(ch.clone());
    let (scene, patches) = scene_and_patches(200);
    let mut register_ms = Vec::new();
    // Ten registrations at least, so the RegisterSku median means something.
    let skus: Vec<String> = (0..(a.skus_per_call * 2).max(10))
        .map(|i| format!("bench-{i}"))
        .collect();
    for s in &skus {
        let t = Instant::now();
        reg.register_sku(RegisterSkuRequest {
            sku_id: s.clone(),
            patches: patches.clone(),
            display_name: String::new(),
        })
        .await
        .unwrap();
        register_ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    // Warm-up calls, not measured.
    let mut seg = SegmenterClient::new(ch.clone()).max_decoding_message_size(64 << 20);
    for _ in 0..3 {
        let req = SegmentRequest {
            image: scene.clone(),
            sku_ids: vec![skus[0].clone()],
            score_threshold: 0.3,
            ..Default::default()
        };
        seg.segment(req).await.unwrap();
    }
    let deadline = Instant::now() + Duration::from_secs_f64(a.seconds);
    let started = Instant::now();
    let mut tasks = Vec::new();
    for c in 0..a.clients {
        let mut seg = SegmenterClient::new(ch.clone()).max_decoding_message_size(64 << 20);
        let scene = scene.clone();
        let ids: Vec<String> = (0..a.skus_per_call)
            .map(|k| skus[(c + k) % skus.len()].clone())
            .collect();
        tasks.push(tokio::spawn(async move {
            let mut out = Vec::new();
            while Instant::now() < deadline {
                let t = Instant::now();
                let req = SegmentRequest {
                    image: scene.clone(),
                    sku_ids: ids.clone(),
                    score_threshold: 0.3,
                    ..Default::default()
                };
                let resp = seg.segment(req).await.expect("segment").into_inner();
                let total = t.elapsed().as_secs_f64() * 1e3;
                let timing = resp.timing.unwrap_or_default();
                out.push(Sample {
                    total_ms: total,
                    queue_ms: timing.queue_ms as f64,
                    inference_ms: timing.inference_ms as f64,
                    batch_size: timing.batch_size as f64,
                    preprocess_ms: timing.preprocess_ms as f64,
                    postprocess_ms: timing.postprocess_ms as f64,
                });
            }
            out
        }));
    }
    let mut samples = Vec::new();
    for t in tasks {
        samples.extend(t.await.unwrap());
    }
    let secs = started.elapsed().as_secs_f64();
    server.shutdown().await.unwrap();
    let sorted = |f: fn(&Sample) -> f64| -> Vec<f64> {
        let mut v: Vec<f64> = samples.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        v
    };
    let lat = sorted(|s| s.total_ms);
    // Outside the model: what a call costs beyond queueing and the forward pass it shared.
    let outside = sorted(|s| ((s.total_ms - s.queue_ms - s.inference_ms) / s.total_ms).max(0.0));
    let preprocess_ms = percentile(&sorted(|s| s.preprocess_ms), 0.5);
    let postprocess_ms = percentile(&sorted(|s| s.postprocess_ms), 0.5);
    let mean_batch =
        samples.iter().map(|s| s.batch_size).sum::<f64>() / samples.len().max(1) as f64;
    register_ms.sort_by(f64::total_cmp);
    RunResult {
        label: format!("max_batch_size {max_batch}"),
        calls: samples.len(),
        secs,
        lat_ms: lat,
        outside_model_share: percentile(&outside, 0.5),
        preprocess_ms,
        postprocess_ms,
        mean_batch,
        register_ms,
    }
}

fn main() {
    skupatch::cpu_tuning::tune_process(0);
    let a = args();
    // The server's runtime; the in-process clients share it, as before (2 workers on these machines).
    let rt = skupatch::api::runtime().unwrap();
    let results: Vec<RunResult> = rt.block_on(async { vec![run(&a, 8).await, run(&a, 1).await] });
    println!(
        "\nload: {} clients x {:.0} s, {} SKU(s) per call, 640x480 PNG scene, model {}\nmachine: {}",
        a.clients,
        a.seconds,
        a.skus_per_call,
        a.model.display(),
        skupatch::machine::describe()
    );
    println!(
        "| {:<16} | {:>6} | {:>8} | {:>8} | {:>8} | {:>8} | {:>10} | {:>13} | {:>10} | {:>11} | {:>14} |",
        "run",
        "calls",
        "calls/s",
        "p50 ms",
        "p95 ms",
        "p99 ms",
        "mean batch",
        "outside model",
        "pre p50 ms",
        "post p50 ms",
        "register p50 ms"
    );
    println!("|{}|", ["-"; 11].map(|_| "---------").join("|"));
    for r in &results {
        println!(
            "| {:<16} | {:>6} | {:>8.2} | {:>8.1} | {:>8.1} | {:>8.1} | {:>10.2} | {:>12.1}% | {:>10.1} | {:>11.1} | {:>14.1} |",
            r.label,
            r.calls,
            r.calls as f64 / r.secs,
            percentile(&r.lat_ms, 0.5),
            percentile(&r.lat_ms, 0.95),
            percentile(&r.lat_ms, 0.99),
            r.mean_batch,
            100.0 * r.outside_model_share,
            r.preprocess_ms,
            r.postprocess_ms,
            percentile(&r.register_ms, 0.5),
        );
    }
    let on = results[0].calls as f64 / results[0].secs;
    let off = results[1].calls as f64 / results[1].secs;
    println!("\nthroughput batching on / off: {:.2}x", on / off);
    println!(
        "peak RSS (server + clients, one process): {:.0} MB",
        peak_rss_mb()
    );
}
