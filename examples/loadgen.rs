//! A light load generator for `scripts/overload.sh`: Segment calls against a running server, closed
//! loop (N clients, back to back) or open loop (a fixed arrival rate, whatever the answers), on one
//! tokio thread so it takes as little of the server's cores as it can.
//!
//! `loadgen --addr 127.0.0.1:50051 --register` once, then e.g.
//! `loadgen --addr ... --mode open --rate 60 --seconds 60` or `--mode closed --clients 64`.
//! Prints one line: calls, accepted/s, accepted and refusal latency p50/p99, other errors.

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
            "--register" => {
                a.register = true;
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

/// The 640x480 bin of benches/load.rs.
fn scene() -> Vec<u8> {
    let mut img = RgbImage::from_pixel(640, 480, Rgb([60, 70, 85]));
    for (x, y) in [(30, 40), (250, 60), (420, 200), (100, 300), (300, 330)] {
        image::imageops::overlay(&mut img, &product(110, 80), x, y);
    }
    png(&img)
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

async fn call(mut c: SegmenterClient<Channel>, image: Vec<u8>) -> (Result<(), Code>, f64) {
    let req = SegmentRequest {
        image,
        sku_ids: vec!["load-sku".into()],
        ..Default::default()
    };
    let t = Instant::now();
    let r = c.segment(req).await.map(|_| ()).map_err(|e| e.code());
    (r, t.elapsed().as_secs_f64() * 1e3)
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
        channels.push(SegmenterClient::new(ch).max_decoding_message_size(64 << 20));
    }
    if a.register {
        let ch = Channel::from_shared(format!("http://{}", a.addr))
            .unwrap()
            .connect()
            .await
            .unwrap();
        SkuRegistryClient::new(ch)
            .register_sku(RegisterSkuRequest {
                sku_id: "load-sku".into(),
                patches: (0..5).map(|i| png(&product(100 + 6 * i, 90))).collect(),
                display_name: String::new(),
            })
            .await
            .expect("RegisterSku");
        println!("registered load-sku");
        return;
    }
    let image = scene();
    let stats = Arc::new(Mutex::new(Stats::default()));
    let start = Instant::now();
    let end = start + Duration::from_secs_f64(a.seconds);
    let mut tasks = Vec::new();
    match a.mode.as_str() {
        "closed" => {
            for i in 0..a.clients {
                let c = channels[i % channels.len()].clone();
                let (image, stats) = (image.clone(), stats.clone());
                tasks.push(tokio::spawn(async move {
                    while Instant::now() < end {
                        let (r, ms) = call(c.clone(), image.clone()).await;
                        stats.lock().unwrap().record(r, ms);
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
                let (image, stats) = (image.clone(), stats.clone());
                tasks.push(tokio::spawn(async move {
                    let (r, ms) = call(c, image).await;
                    stats.lock().unwrap().record(r, ms);
                }));
                n += 1;
            }
        }
        other => panic!("--mode {other}: closed or open"),
    }
    for t in tasks {
        t.await.unwrap();
    }
    let wall = start.elapsed().as_secs_f64();
    let mut s = stats.lock().unwrap();
    let (ok, refused) = (s.ok_ms.len(), s.refused_ms.len());
    let offered = match a.mode.as_str() {
        "open" => format!("rate {:.1}/s", a.rate),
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
