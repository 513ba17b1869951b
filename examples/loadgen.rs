//! A light load generator for `scripts/overload.sh`: Segment calls against a running server, closed
//! loop (N clients, back to back) or open loop (a fixed arrival rate, whatever the answers), on one
//! tokio thread so it takes as little of the server's cores as it can.
//!
//! `loadgen --addr 127.0.0.1:50051 --register` once, then e.g.
//! `loadgen --addr ... --mode open --rate 60 --seconds 60` or `--mode closed --clients 64`.
//! Prints one line: calls, accepted/s, accepted and refusal latency p50/p99, other errors.
//! Hostile sizes: `--image-megapixels 40` (a scene at the pixel limit), `--skus 16` (registered with
//! `--register`, all asked in every call), `--mode register --patches 32 --patch-megapixels 16`
//! (closed-loop RegisterSku calls with full-size photos). `--pushback`: closed-loop clients wait the
//! server's `grpc-retry-pushback-ms` (with +-25 % jitter) after a refusal, as gRPC's retry policy does.

use std::io::Cursor;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use image::{ImageFormat, Rgb, RgbImage};
use skupatch::proto::segmenter_client::SegmenterClient;
use skupatch::proto::sku_registry_client::SkuRegistryClient;
use skupatch::proto::{RegisterSkuRequest, SegmentRequest};
use tonic::transport::Channel;
use tonic::Code;

struct Args {
    addr: String,
    mode: String,
    clients: usize,
    rate: f64,
    seconds: f64,
    register: bool,
    channels: usize,
    skus: usize,
    patches: usize,
    patch_megapixels: f64,
    image_megapixels: f64,
    score_threshold: f32,
    pushback: bool,
}

fn args() -> Args {
    let mut a = Args {
        addr: "127.0.0.1:50051".into(),
        mode: "closed".into(),
        clients: 8,
        rate: 10.0,
        seconds: 20.0,
        register: false,
        channels: 4,
        skus: 1,
        patches: 5,
        patch_megapixels: 0.0,
        image_megapixels: 0.0,
        score_threshold: 0.0,
        pushback: false,
    };
    let argv: Vec<String> = std::env::args().skip(1).collect();
    let mut i = 0;
    while i < argv.len() {
        let next = || argv.get(i + 1).cloned().unwrap_or_default();
        match argv[i].as_str() {
            "--addr" => a.addr = next(),
            "--mode" => a.mode = next(),
            "--clients" => a.clients = next().parse().expect("--clients N"),
            "--rate" => a.rate = next().parse().expect("--rate CALLS_PER_S"),
            "--seconds" => a.seconds = next().parse().expect("--seconds S"),
            "--channels" => a.channels = next().parse().expect("--channels N"),
            "--skus" => a.skus = next().parse().expect("--skus N"),
            "--patches" => a.patches = next().parse().expect("--patches N"),
            "--patch-megapixels" => a.patch_megapixels = next().parse().expect("MP"),
            "--image-megapixels" => a.image_megapixels = next().parse().expect("MP"),
            "--score-threshold" => a.score_threshold = next().parse().expect("T"),
            "--register" => {
                a.register = true;
                i += 1;
                continue;
            }
            "--pushback" => {
                a.pushback = true;
                i += 1;
                continue;
            }
            other => panic!("unknown argument {other}"),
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

fn product(w: u32, h: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        if (x / 9 + y / 9) % 2 == 0 {
            Rgb([200, 120, 40])
        } else {
            Rgb([20, 90, 220])
        }
    })
}

/// (w, h) of about `mp` megapixels at 4:3; `mp` 0 gives `default`.
fn dims(mp: f64, default: (u32, u32)) -> (u32, u32) {
    if mp <= 0.0 {
        return default;
    }
    let w = (mp * 1e6 * 4.0 / 3.0).sqrt();
    (w as u32, (w * 0.75) as u32)
}

/// The 640x480 bin of benches/load.rs, or a flat bin of that look at `mp` megapixels (flat so the
/// PNG stays small: the point is the decoded size).
fn scene(mp: f64) -> Vec<u8> {
    let (w, h) = dims(mp, (640, 480));
    let mut img = RgbImage::from_pixel(w, h, Rgb([60, 70, 85]));
    let s = w as f64 / 640.0;
    for (x, y) in [(30, 40), (250, 60), (420, 200), (100, 300), (300, 330)] {
        let item = product((110.0 * s) as u32, (80.0 * s) as u32);
        image::imageops::overlay(
            &mut img,
            &item,
            (x as f64 * s) as i64,
            (y as f64 * s) as i64,
        );
    }
    png(&img)
}

fn patches(n: usize, mp: f64, salt: usize) -> Vec<Vec<u8>> {
    (0..n)
        .map(|i| {
            let (w, h) = dims(mp, (100 + 6 * i as u32, 90));
            let mut p = product(w, h);
            // Distinct bytes per SKU.
            p.put_pixel(0, 0, Rgb([salt as u8, i as u8, 0]));
            png(&p)
        })
        .collect()
}

fn sku_ids(n: usize) -> Vec<String> {
    (0..n).map(|i| format!("load-sku-{i}")).collect()
}

#[derive(Default)]
struct Stats {
    ok_ms: Vec<f64>,
    refused_ms: Vec<f64>,
    other: std::collections::BTreeMap<String, usize>,
}

impl Stats {
    fn record(&mut self, r: Result<(), Code>, ms: f64) {
        match r {
            Ok(()) => self.ok_ms.push(ms),
            Err(Code::ResourceExhausted) => self.refused_ms.push(ms),
            Err(c) => *self.other.entry(format!("{c:?}")).or_default() += 1,
        }
    }
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// One call of the run's kind: Segment, or (`--mode register`) RegisterSku.
#[derive(Clone)]
enum Call {
    Segment(SegmentRequest),
    Register(RegisterSkuRequest),
}

/// The call's outcome, its latency in ms, and the server's retry pushback if it sent one.
async fn call(ch: Channel, what: Call) -> (Result<(), Code>, f64, Option<Duration>) {
    let t = Instant::now();
    let r = match what {
        Call::Segment(req) => SegmenterClient::new(ch)
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20)
            .segment(req)
            .await
            .map(|_| ()),
        Call::Register(req) => SkuRegistryClient::new(ch)
            .max_encoding_message_size(64 << 20)
            .register_sku(req)
            .await
            .map(|_| ()),
    };
    let ms = t.elapsed().as_secs_f64() * 1e3;
    let pushback = r.as_ref().err().and_then(|e| {
        let v = e.metadata().get("grpc-retry-pushback-ms")?;
        Some(Duration::from_millis(v.to_str().ok()?.parse().ok()?))
    });
    (r.map(|_| ()).map_err(|e| e.code()), ms, pushback)
}

/// `d` scaled by a factor in [0.75, 1.25), so clients refused together do not come back together.
fn jittered(d: Duration, state: &mut u64) -> Duration {
    *state = state
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    d.mul_f64(0.75 + 0.5 * ((*state >> 11) as f64 / (1u64 << 53) as f64))
}

fn main() {
    let a = args();
    // One thread: the generator must not compete with the server for more than one core.
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(run(a));
}

async fn run(a: Args) {
    let mut channels = Vec::new();
    for _ in 0..a.channels.max(1) {
        let ch = Channel::from_shared(format!("http://{}", a.addr))
            .unwrap()
            .connect()
            .await
            .expect("connecting");
        channels.push(ch);
    }
    if a.register {
        for (i, id) in sku_ids(a.skus).into_iter().enumerate() {
            let req = RegisterSkuRequest {
                sku_id: id,
                patches: patches(5, 0.0, i),
                display_name: String::new(),
            };
            let (r, _, _) = call(channels[0].clone(), Call::Register(req)).await;
            if let Err(c) = r {
                eprintln!("RegisterSku: {c:?}");
                std::process::exit(1);
            }
        }
        println!("registered {} SKUs", a.skus);
        return;
    }
    let what = if a.mode == "register" {
        Call::Register(RegisterSkuRequest {
            sku_id: "load-big".into(),
            patches: patches(a.patches, a.patch_megapixels, 255),
            display_name: String::new(),
        })
    } else {
        Call::Segment(SegmentRequest {
            image: scene(a.image_megapixels),
            sku_ids: sku_ids(a.skus),
            score_threshold: a.score_threshold,
            ..Default::default()
        })
    };
    let stats = Arc::new(Mutex::new(Stats::default()));
    let start = Instant::now();
    let end = start + Duration::from_secs_f64(a.seconds);
    let mut tasks = Vec::new();
    match a.mode.as_str() {
        "closed" | "register" => {
            for i in 0..a.clients {
                let c = channels[i % channels.len()].clone();
                let (what, stats) = (what.clone(), stats.clone());
                let pushback = a.pushback;
                let mut rng = i as u64 + 1;
                tasks.push(tokio::spawn(async move {
                    while Instant::now() < end {
                        let (r, ms, wait) = call(c.clone(), what.clone()).await;
                        stats.lock().unwrap().record(r, ms);
                        if let (true, Some(wait)) = (pushback, wait) {
                            tokio::time::sleep(jittered(wait, &mut rng)).await;
                        }
                    }
                }));
            }
        }
        "open" => {
            let mut n = 0u64;
            loop {
                let at = start + Duration::from_secs_f64(n as f64 / a.rate);
                if at >= end {
                    break;
                }
                tokio::time::sleep_until(at.into()).await;
                let c = channels[n as usize % channels.len()].clone();
                let (what, stats) = (what.clone(), stats.clone());
                tasks.push(tokio::spawn(async move {
                    let (r, ms, _) = call(c, what).await;
                    stats.lock().unwrap().record(r, ms);
                }));
                n += 1;
            }
        }
        other => panic!("--mode {other}: closed, open or register"),
    }
    for t in tasks {
        t.await.unwrap();
    }
    let wall = start.elapsed().as_secs_f64();
    let mut s = stats.lock().unwrap();
    let (ok, refused) = (s.ok_ms.len(), s.refused_ms.len());
    let offered = match a.mode.as_str() {
        "open" => format!("rate {:.1}/s", a.rate),
        _ if a.pushback => format!("{} clients pushback", a.clients),
        _ => format!("{} clients", a.clients),
    };
    println!(
        "mode={} {offered} seconds={wall:.1} calls={} accepted={ok} accepted_per_s={:.2} \
         accepted_p50_ms={:.1} accepted_p99_ms={:.1} refused={refused} refusal_p50_ms={:.2} \
         refusal_p99_ms={:.2} other={:?}",
        a.mode,
        ok + refused + s.other.values().sum::<usize>(),
        ok as f64 / wall,
        pct(&mut s.ok_ms, 0.5),
        pct(&mut s.ok_ms, 0.99),
        pct(&mut s.refused_ms, 0.5),
        pct(&mut s.refused_ms, 0.99),
        s.other
    );
}
