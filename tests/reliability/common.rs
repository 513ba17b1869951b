//! Shared by the suites: images, clients, an in-process server and the real binary as a child process.

use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use image::{ImageFormat, Rgb, RgbImage};
use skupatch::api::{self, RunningServer};
use skupatch::config::ServeConfig;
use skupatch::proto::segmenter_client::SegmenterClient;
use skupatch::proto::sku_registry_client::SkuRegistryClient;
use skupatch::proto::{RegisterSkuRequest, SegmentRequest};
use tonic::transport::Channel;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

pub fn model_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("models/cpu")
}

pub fn config(db: &Path) -> ServeConfig {
    let mut cfg = ServeConfig::defaults();
    cfg.listen = "127.0.0.1:0".parse().unwrap();
    cfg.database = format!("sqlite://{}?mode=rwc", db.display());
    cfg.model = model_dir();
    cfg
}

/// The server in this process (its counters are then readable through `RunningServer::state`).
pub async fn start(cfg: ServeConfig) -> RunningServer {
    let server = api::start(cfg, std::future::pending())
        .await
        .expect("server starts");
    server.ready().await.expect("model loads");
    server
}

pub fn png(img: &RgbImage) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), ImageFormat::Png)
        .unwrap();
    out
}

/// A product photo; `tag` makes the bytes unique (the crash suite tells patches apart by hash).
pub fn patch(tag: u64) -> Vec<u8> {
    let b = tag.to_le_bytes();
    png(&RgbImage::from_fn(48, 40, |x, y| {
        if y == 0 && (x as usize) < b.len() {
            Rgb([b[x as usize], 0, 0])
        } else if (x / 6 + y / 6) % 2 == 0 {
            Rgb([210, 60, 40])
        } else {
            Rgb([30, 90, 220])
        }
    }))
}

/// A 640x480 bin with a few products.
pub fn scene() -> Vec<u8> {
    let mut img = RgbImage::from_pixel(640, 480, Rgb([70, 80, 95]));
    let item = RgbImage::from_fn(120, 90, |x, y| {
        if (x / 6 + y / 6) % 2 == 0 {
            Rgb([210, 60, 40])
        } else {
            Rgb([30, 90, 220])
        }
    });
    for (x0, y0) in [(40, 50), (300, 80), (150, 300)] {
        image::imageops::overlay(&mut img, &item, x0, y0);
    }
    png(&img)
}

pub fn register(sku: &str, patches: Vec<Vec<u8>>) -> RegisterSkuRequest {
    RegisterSkuRequest {
        sku_id: sku.into(),
        patches,
        display_name: String::new(),
    }
}

pub fn segment_req(image: Vec<u8>, skus: &[String]) -> SegmentRequest {
    SegmentRequest {
        image,
        sku_ids: skus.to_vec(),
        score_threshold: 0.01,
        max_instances: 0,
        independent_skus: false,
        mirror: false,
    }
}

pub async fn channel(addr: &str) -> Result<Channel, tonic::transport::Error> {
    Channel::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect_timeout(Duration::from_secs(2))
        .connect()
        .await
}

pub fn registry(ch: &Channel) -> SkuRegistryClient<Channel> {
    SkuRegistryClient::new(ch.clone()).max_encoding_message_size(64 << 20)
}

pub fn segmenter(ch: &Channel) -> SegmenterClient<Channel> {
    SegmenterClient::new(ch.clone())
        .max_encoding_message_size(64 << 20)
        .max_decoding_message_size(64 << 20)
}

pub async fn health(ch: &Channel) -> Result<ServingStatus, tonic::Status> {
    let r = HealthClient::new(ch.clone())
        .check(HealthCheckRequest {
            service: String::new(),
        })
        .await?;
    Ok(r.into_inner().status())
}

/// A port free a moment ago (the child binds it itself).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// `skupatch serve` as a child process on a registry database, its log in `log`.
pub struct ServerProcess {
    pub child: Child,
    pub addr: String,
}

impl ServerProcess {
    /// On the SQLite file `db`.
    pub fn spawn(db: &Path, log: &Path, extra: &[&str]) -> Self {
        Self::spawn_on(&format!("sqlite://{}?mode=rwc", db.display()), log, extra)
    }

    /// On any registry URL, SQLite or PostgreSQL.
    pub fn spawn_on(database: &str, log: &Path, extra: &[&str]) -> Self {
        let addr = format!("127.0.0.1:{}", free_port());
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log)
            .unwrap();
        let child = Command::new(env!("CARGO_BIN_EXE_skupatch"))
            .arg("serve")
            .args(["--listen", &addr])
            .args(["--database", database])
            .arg("--model")
            .arg(model_dir())
            .args(extra)
            .env(
                "RUST_LOG",
                std::env::var("SKUPATCH_TEST_LOG").unwrap_or_else(|_| "info".into()),
            )
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("spawning skupatch serve");
        Self { child, addr }
    }

    /// Connects and waits for health SERVING (model loaded), up to two minutes.
    pub async fn ready(&mut self) -> Channel {
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(120) {
            if let Some(status) = self.child.try_wait().unwrap() {
                panic!("the server exited while starting: {status}");
            }
            if let Ok(ch) = channel(&self.addr).await {
                if matches!(health(&ch).await, Ok(ServingStatus::Serving)) {
                    return ch;
                }
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        panic!("the server did not become SERVING within 120 s");
    }

    pub fn signal(&self, name: &str) {
        let ok = Command::new("kill")
            .args([&format!("-{name}"), &self.child.id().to_string()])
            .status()
            .unwrap()
            .success();
        assert!(ok, "kill -{name} failed");
    }

    /// Waits for the process to exit, at most `limit`.
    pub async fn wait_exit(&mut self, limit: Duration) -> Option<std::process::ExitStatus> {
        let t = Instant::now();
        while t.elapsed() < limit {
            if let Some(s) = self.child.try_wait().unwrap() {
                return Some(s);
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        None
    }
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
