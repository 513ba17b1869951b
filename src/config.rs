//! Server settings: command-line flags, each also read from `SKUPATCH_<NAME>`, with embedded defaults
//! (a SQLite file in the working directory, the shipped checkpoint in `models/`).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::{Args, ValueEnum};

use crate::batcher::BatcherConfig;
use crate::inference::postprocess::DEFAULT_MAX_INSTANCES;

/// The checkpoint the service loads when `--model` is not given.
pub const DEFAULT_MODEL_DIR: &str = "models/cpu";
pub const DEFAULT_DATABASE: &str = "sqlite://skupatch.db?mode=rwc";

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

#[derive(Debug, Clone, Args)]
pub struct ServeConfig {
    /// gRPC listen address.
    #[arg(long, env = "SKUPATCH_LISTEN", default_value = "127.0.0.1:50051")]
    pub listen: SocketAddr,
    /// Registry database: a SQLite URL or plain file path (embedded, one process), or
    /// `postgres://user:password@host:port/db` (shared by a fleet of replicas).
    #[arg(long, env = "SKUPATCH_DATABASE", default_value = DEFAULT_DATABASE)]
    pub database: String,
    /// Database connections this process keeps at most (PostgreSQL: budget replicas x this under
    /// the server's max_connections).
    #[arg(long, env = "SKUPATCH_DATABASE_MAX_CONNECTIONS", default_value_t = 4)]
    pub database_max_connections: u32,
    /// How often health pings the database (NOT_SERVING while it does not answer).
    #[arg(
        long,
        env = "SKUPATCH_HEALTH_CHECK_INTERVAL_MS",
        default_value_t = 1000
    )]
    pub health_check_interval_ms: u64,
    /// Checkpoint directory (config.json + model.safetensors).
    #[arg(long, env = "SKUPATCH_MODEL", default_value = DEFAULT_MODEL_DIR)]
    pub model: PathBuf,
    /// Prometheus metrics HTTP listen address; metrics are off when not set.
    #[arg(long, env = "SKUPATCH_METRICS_LISTEN")]
    pub metrics_listen: Option<SocketAddr>,
    /// Most (scene, SKU) items in one forward pass; 1 turns batching off.
    #[arg(
        long,
        env = "SKUPATCH_MAX_BATCH_SIZE",
        default_value_t = BatcherConfig::DEFAULT_MAX_BATCH_SIZE
    )]
    pub max_batch_size: usize,
    /// Longest wait for a batch to fill once its first item is queued.
    #[arg(
        long,
        env = "SKUPATCH_MAX_WAIT_MS",
        default_value_t = BatcherConfig::DEFAULT_MAX_WAIT_MS
    )]
    pub max_wait_ms: u64,
    /// Most items waiting for the model; more are refused with RESOURCE_EXHAUSTED.
    #[arg(
        long,
        env = "SKUPATCH_MAX_QUEUE",
        default_value_t = BatcherConfig::DEFAULT_MAX_QUEUE
    )]
    pub max_queue: usize,
    /// File holding the bearer token clients must send (`authorization: Bearer <token>`); auth is off when not set.
    #[arg(long, env = "SKUPATCH_AUTH_TOKEN_FILE")]
    pub auth_token_file: Option<PathBuf>,
    /// PEM certificate chain; TLS is on when both --tls-cert and --tls-key are given.
    #[arg(long, env = "SKUPATCH_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    #[arg(long, env = "SKUPATCH_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    #[arg(long, env = "SKUPATCH_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
    /// Largest gRPC message accepted, in MiB (scene images are bigger than tonic's 4 MiB default).
    #[arg(long, env = "SKUPATCH_MAX_MESSAGE_MB", default_value_t = 32)]
    pub max_message_mb: usize,
    /// Largest decoded image, in megapixels (a decompression bomb is refused before it is decoded).
    #[arg(long, env = "SKUPATCH_MAX_IMAGE_MEGAPIXELS", default_value_t = 40.0)]
    pub max_image_megapixels: f64,
    /// Score threshold when a request leaves it 0 (unset: the checkpoint's measured operating
    /// threshold, `score_threshold` in its config.json, else 0.3).
    #[arg(long, env = "SKUPATCH_DEFAULT_SCORE_THRESHOLD", value_parser = crate::inference::config::parse_unit_interval)]
    pub default_score_threshold: Option<f32>,
    /// Queries per item the checkpoint's mask refinement head refines (unset: the checkpoint's, 10;
    /// 0: off, DCT masks only, a faster forward pass, coarser masks).
    #[arg(long, env = "SKUPATCH_REFINE_TOP")]
    pub refine_top: Option<usize>,
    /// Local-feature verification of every instance against its SKU's photos, at this weight
    /// (unset: the checkpoint's, off for the shipped one; 0: off). Its accuracy and its cost in calls
    /// a second: README, "Operating it".
    #[arg(long, env = "SKUPATCH_LOCAL_FEATURES_WEIGHT")]
    pub local_features_weight: Option<f32>,
    /// Monochrome bins matched against grey copies of the SKUs' photos, computed once per SKU on
    /// first use and stored beside its embedding (unset: the checkpoint's, on; false: the photos
    /// as registered).
    #[arg(long, env = "SKUPATCH_LUMA_PATCHES_FOR_MONOCHROME")]
    pub luma_patches_for_monochrome: Option<bool>,
    /// A returned mask's connected parts smaller than this fraction of its largest are dropped
    /// before its box is taken (unset: the checkpoint's, 0.3 for the shipped one; 0: every part; 1:
    /// only the largest).
    #[arg(long, env = "SKUPATCH_MASK_MIN_PART")]
    pub mask_min_part: Option<f32>,
    /// Pixel occupancy's decay: an instance is scaled by how much of its mask stronger ones of the
    /// request claim (unset: the checkpoint's, 3 for the shipped one; 0: off, the cross-SKU
    /// arbitration instead).
    #[arg(long, env = "SKUPATCH_OCCUPANCY_DECAY")]
    pub occupancy_decay: Option<f32>,
    /// Instances per request when a request leaves max_instances 0.
    #[arg(
        long,
        env = "SKUPATCH_DEFAULT_MAX_INSTANCES",
        default_value_t = DEFAULT_MAX_INSTANCES as u32
    )]
    pub default_max_instances: u32,
    /// Threads the model computes on (0: `RAYON_NUM_THREADS`, else one per physical core): rayon's
    /// pool and the split of every matmul (Segment batches, patch embeddings).
    /// Applied at process start (`cpu_tuning::tune_process`): a server started in-process (tests,
    /// benches) keeps its process's setting. Decoding and post-processing are not counted: they run
    /// on the tokio blocking pool.
    #[arg(long, env = "SKUPATCH_THREADS", default_value_t = 0)]
    pub threads: usize,
    /// Decode pool, connection and shutdown limits.
    #[command(flatten)]
    pub limits: crate::api::limits::ServerLimits,
}

impl ServeConfig {
    pub fn batcher(&self) -> BatcherConfig {
        BatcherConfig {
            max_batch_size: self.max_batch_size.max(1),
            max_wait: Duration::from_millis(self.max_wait_ms),
            max_queue: self.max_queue.max(1),
        }
    }

    pub fn health_check_interval(&self) -> Duration {
        Duration::from_millis(self.health_check_interval_ms.max(50))
    }

    pub fn max_message_bytes(&self) -> usize {
        self.max_message_mb.max(1) * 1024 * 1024
    }

    pub fn max_image_pixels(&self) -> u64 {
        (self.max_image_megapixels.max(0.001) * 1e6) as u64
    }

    /// Defaults as `serve` would see them with no flags (and no SKUPATCH_* env), for tests and tools.
    pub fn defaults() -> Self {
        #[derive(clap::Parser)]
        struct Wrapper {
            #[command(flatten)]
            inner: ServeConfig,
        }
        <Wrapper as clap::Parser>::parse_from(["skupatch"]).inner
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inference::config::FALLBACK_SCORE_THRESHOLD;
    use crate::inference::postprocess::PostprocessConfig;

    #[test]
    fn flag_defaults_are_the_library_defaults() {
        let cfg = ServeConfig::defaults();
        assert_eq!(cfg.batcher(), BatcherConfig::default());
        let pp = PostprocessConfig::default();
        assert_eq!(cfg.default_max_instances as usize, pp.max_instances);
        // Unset, requests get the checkpoint's threshold, else the one PostprocessConfig falls back to.
        assert_eq!(cfg.default_score_threshold, None);
        assert_eq!(pp.score_threshold, FALLBACK_SCORE_THRESHOLD);
        assert_eq!(cfg.threads, 0);
    }
}
