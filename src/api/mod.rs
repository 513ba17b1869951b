//! The gRPC server: `SkuRegistry` and `Segmenter` (package `skupatch.v1`), server reflection (v1 and
//! v1alpha, for grpcurl 1.8), `grpc.health.v1` (NOT_SERVING until the model is loaded and warmed up,
//! and while the registry database does not answer), bearer auth, TLS, Prometheus metrics and
//! graceful shutdown.

pub mod admission;
pub mod auth;
pub mod convert;
pub mod engine;
pub mod error;
pub mod limits;
pub mod readiness;
pub mod registry;
pub mod segmenter;
pub mod validate;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Identity, ServerTlsConfig};
use tonic::{Response, Status};
use tonic_health::ServingStatus;

use crate::config::ServeConfig;
use crate::inference::config::InferenceOverrides;
use crate::inference::pipeline::Pipeline;
use crate::proto::segmenter_server::SegmenterServer;
use crate::proto::sku_registry_server::SkuRegistryServer;
use crate::store::{Store, StoreConfig};
use admission::{Admission, DecodePool};
use engine::Engine;
use error::ApiError;

/// What every handler shares.
pub struct AppState {
    pub config: ServeConfig,
    pub store: Store,
    /// Queue capacity checked before any decoding.
    pub admission: Admission,
    /// Bounds concurrent image decoding (shared with the engine).
    pub decode: Arc<DecodePool>,
    /// Set on shutdown: new calls get UNAVAILABLE while in-flight ones finish.
    draining: AtomicBool,
    engine: OnceLock<Arc<Engine>>,
}

impl AppState {
    /// The loaded model, or UNAVAILABLE while it is still loading.
    pub fn engine(&self) -> Result<Arc<Engine>, ApiError> {
        self.engine.get().cloned().ok_or_else(|| {
            ApiError::Unavailable("the model is still loading; retry shortly".into())
        })
    }

    pub fn is_draining(&self) -> bool {
        self.draining.load(Ordering::SeqCst)
    }
}

/// New calls on a draining server: UNAVAILABLE at once, so clients retry on another replica.
fn refuse_while_draining(state: &AppState) -> Result<(), Status> {
    if state.is_draining() {
        return Err(Status::unavailable(
            "the server is shutting down; retry on another replica",
        ));
    }
    Ok(())
}

/// Runs a handler body, counts the call by method and status code, and converts its error.
pub(crate) async fn observe<T>(
    method: &'static str,
    fut: impl Future<Output = Result<T, ApiError>>,
) -> Result<Response<T>, Status> {
    let started = Instant::now();
    let result = fut.await;
    let code = match &result {
        Ok(_) => "OK".to_string(),
        Err(e) => format!("{:?}", e.code()),
    };
    metrics::counter!("skupatch_requests_total", "method" => method, "code" => code.clone())
        .increment(1);
    metrics::histogram!("skupatch_request_seconds", "method" => method)
        .record(started.elapsed().as_secs_f64());
    if let Err(e) = &result {
        tracing::debug!(method, code, error = %e, "request failed");
    }
    result.map(Response::new).map_err(Status::from)
}

/// A running server (tests, `serve`): its address and a handle to stop it gracefully.
pub struct RunningServer {
    pub addr: SocketAddr,
    pub state: Arc<AppState>,
    stop: Option<oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<()>>,
}

impl RunningServer {
    /// Stops accepting calls, lets in-flight calls and queued work finish, closes the database.
    pub async fn shutdown(mut self) -> Result<()> {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        self.task.await.context("server task")?
    }

    /// Waits until the server stops by itself (its shutdown signal fired).
    pub async fn wait(self) -> Result<()> {
        self.task.await.context("server task")?
    }

    /// Waits until the model is loaded and warmed up (health SERVING).
    pub async fn ready(&self) -> Result<()> {
        for _ in 0..6000 {
            if self.state.engine.get().is_some() {
                return Ok(());
            }
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        }
        anyhow::bail!("the model did not load within 120 s")
    }
}

/// Sets the overall health status and that of both skupatch services together.
async fn set_health(reporter: &tonic_health::server::HealthReporter, status: ServingStatus) {
    reporter.set_service_status("", status).await;
    for name in [
        <SegmenterServer<segmenter::SegmenterService> as tonic::server::NamedService>::NAME,
        <SkuRegistryServer<registry::RegistryService> as tonic::server::NamedService>::NAME,
    ] {
        reporter.set_service_status(name, status).await;
    }
}

/// Binds, opens the database, starts serving (health NOT_SERVING) and loads the model in the background.
/// `shutdown` ends the server gracefully when it resolves.
pub async fn start(
    config: ServeConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<RunningServer> {
    let store = Store::open(&StoreConfig {
        url: config.database.clone(),
        max_connections: config.database_max_connections,
        embedding_cache_capacity: 4096,
    })
    .await
    .with_context(|| format!("opening the database {}", config.database))?;
    let auth = auth::BearerAuth::new(match &config.auth_token_file {
        Some(p) => Some(auth::read_token_file(p)?),
        None => None,
    });
    let tls = match (&config.tls_cert, &config.tls_key) {
        (Some(c), Some(k)) => {
            let cert =
                std::fs::read(c).with_context(|| format!("reading --tls-cert {}", c.display()))?;
            let key =
                std::fs::read(k).with_context(|| format!("reading --tls-key {}", k.display()))?;
            Some(ServerTlsConfig::new().identity(Identity::from_pem(cert, key)))
        }
        _ => None,
    };
    let listener = TcpListener::bind(config.listen)
        .await
        .with_context(|| format!("binding {}", config.listen))?;
    let addr = listener.local_addr()?;

    let decode = Arc::new(DecodePool::new(config.limits.decode_concurrency));
    tracing::info!(
        decode_concurrency = decode.size(),
        max_queue = config.batcher().max_queue,
        "admission limits"
    );
    let state = Arc::new(AppState {
        config: config.clone(),
        store: store.clone(),
        admission: Admission::new(config.batcher().max_queue),
        decode: decode.clone(),
        draining: AtomicBool::new(false),
        engine: OnceLock::new(),
    });
    let (health, health_service) = tonic_health::server::health_reporter();
    let readiness = readiness::Readiness::new(health).await;
    let db_watch = readiness.watch_database(store.clone(), config.health_check_interval());

    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(crate::proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(crate::proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;

    let max = config.max_message_bytes();
    let registry_auth = auth.clone();
    let registry_state = state.clone();
    let segmenter_state = state.clone();
    let registry = InterceptedService::new(
        SkuRegistryServer::new(registry::RegistryService {
            state: state.clone(),
        })
        .max_decoding_message_size(max)
        .max_encoding_message_size(max),
        move |r| {
            refuse_while_draining(&registry_state)?;
            registry_auth.check(r)
        },
    );
    let segmenter = InterceptedService::new(
        SegmenterServer::new(segmenter::SegmenterService {
            state: state.clone(),
        })
        .max_decoding_message_size(max)
        .max_encoding_message_size(max),
        move |r| {
            refuse_while_draining(&segmenter_state)?;
            auth.check(r)
        },
    );

    let mut builder = config
        .limits
        .apply(
            tonic::transport::Server::builder().layer(tower::util::MapResponseLayer::new(
                too_large_is_resource_exhausted,
            )),
        );
    if let Some(tls) = tls {
        builder = builder.tls_config(tls).context("TLS configuration")?;
    }
    let router = builder
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(registry)
        .add_service(segmenter);

    // Load and warm the model while the port already answers health checks.
    let loader_state = state.clone();
    let loader_readiness = readiness.clone();
    let model_dir = config.model.clone();
    let overrides = InferenceOverrides {
        refine_top: config.refine_top,
        local_features_weight: config.local_features_weight,
        luma_patches_for_monochrome: config.luma_patches_for_monochrome,
        mask_min_part: config.mask_min_part,
        occupancy_decay: config.occupancy_decay,
        ..Default::default()
    };
    let batcher_cfg = config.batcher();
    let on_the_way = state.admission.reserved_counter();
    tokio::spawn(async move {
        let loaded = tokio::task::spawn_blocking(move || -> Result<Engine> {
            let t = Instant::now();
            let mut pipeline = Pipeline::load(&model_dir)?;
            let cfg = overrides.apply(pipeline.inference())?;
            pipeline.set_inference(cfg);
            let pipeline = Arc::new(pipeline);
            let engine = Engine::new(pipeline, batcher_cfg, decode);
            // Wait for a batch to fill only while admitted calls are still decoding.
            engine.batcher.wait_only_for_arrivals(on_the_way);
            engine.warm_up()?;
            tracing::info!(
                model_id = engine.model_id(),
                ms = t.elapsed().as_millis() as u64,
                compute_threads = rayon::current_num_threads(),
                "model loaded and warmed up"
            );
            Ok(engine)
        })
        .await;
        match loaded {
            Ok(Ok(engine)) => {
                let engine = Arc::new(engine);
                let _ = loader_state.engine.set(engine.clone());
                // A server told to stop while loading stays NOT_SERVING (readiness knows).
                loader_readiness.set_model_ready().await;
                engine.backfill(loader_state.store.clone()).await;
            }
            Ok(Err(e)) => tracing::error!(
                error = format!("{e:#}"),
                "the model failed to load; health stays NOT_SERVING"
            ),
            Err(e) => tracing::error!(error = %e, "the model loader panicked"),
        }
    });

    let (stop_tx, stop_rx) = oneshot::channel::<()>();
    let task_state = state.clone();
    let (drain, grace) = (config.limits.drain(), config.limits.grace());
    let keepalive = config.limits.tcp_keepalive();
    let task = tokio::spawn(async move {
        let (closing_tx, closing_rx) = oneshot::channel::<()>();
        let signal_state = task_state.clone();
        let signal_readiness = readiness.clone();
        // Rolling restart: NOT_SERVING and UNAVAILABLE first, so a load balancer moves traffic away
        // while this replica still answers; only then the listener closes.
        let signal = async move {
            tokio::select! {
                _ = shutdown => {},
                _ = stop_rx => {},
            }
            signal_state.draining.store(true, Ordering::SeqCst);
            signal_readiness.set_draining().await;
            tracing::info!(
                drain_ms = drain.as_millis() as u64,
                "shutting down: health NOT_SERVING, new calls refused"
            );
            tokio::time::sleep(drain).await;
            tracing::info!("closing the listener; finishing in-flight calls");
            let _ = closing_tx.send(());
        };
        let serve = router.serve_with_incoming_shutdown(incoming(listener, keepalive), signal);
        let grace_over = async move {
            match closing_rx.await {
                Ok(()) => tokio::time::sleep(grace).await,
                Err(_) => std::future::pending().await,
            }
        };
        let (served, finished) = tokio::select! {
            r = serve => (r, true),
            _ = grace_over => {
                tracing::warn!(
                    grace_s = grace.as_secs(),
                    "calls still in flight after the shutdown grace period; stopping anyway"
                );
                (Ok(()), false)
            }
        };
        if let (Some(engine), true) = (task_state.engine.get(), finished) {
            let engine = engine.clone();
            tokio::task::spawn_blocking(move || engine.batcher.shutdown())
                .await
                .ok();
        }
        db_watch.abort();
        // A call cut off by the grace period may still hold a connection; do not wait for it forever.
        if tokio::time::timeout(Duration::from_secs(5), task_state.store.close())
            .await
            .is_err()
        {
            tracing::warn!("the database did not close within 5 s");
        }
        served.context("gRPC server")
    });
    tracing::info!(%addr, "listening");
    Ok(RunningServer {
        addr,
        state,
        stop: Some(stop_tx),
        task,
    })
}

/// tonic 0.14 answers a message over the receive limit with OUT_OF_RANGE; gRPC (and our contract)
/// says RESOURCE_EXHAUSTED. Such errors are trailers-only responses, so the status is in the headers.
fn too_large_is_resource_exhausted<B>(mut resp: http::Response<B>) -> http::Response<B> {
    let headers = resp.headers_mut();
    let out_of_range = headers
        .get("grpc-status")
        .is_some_and(|v| v.as_bytes() == b"11");
    let too_large = headers
        .get("grpc-message")
        .and_then(|v| v.to_str().ok())
        .is_some_and(|m| {
            m.contains("message%20length%20too%20large") || m.contains("message length too large")
        });
    if out_of_range && too_large {
        headers.insert("grpc-status", http::HeaderValue::from_static("8"));
    }
    resp
}

/// The tokio runtime the server runs on (`serve`, and the load bench so it measures the same thing).
/// Image decoding and post-processing run on the blocking pool. Left at tokio's default (up to 512
/// threads), concurrent calls each get a thread, and each thread's allocator heap keeps the pages of
/// its full-resolution buffers: the pool is sized to the cores, which that work is bound by anyway.
pub fn runtime() -> std::io::Result<tokio::runtime::Runtime> {
    let cores = std::thread::available_parallelism()
        .map_or(2, |n| n.get())
        .max(2);
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(cores)
        .max_blocking_threads(cores)
        .enable_all()
        .build()
}

/// SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}

/// Prometheus exporter on its own HTTP port.
pub fn install_metrics(addr: SocketAddr) -> Result<()> {
    let buckets = [
        0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0,
    ];
    metrics_exporter_prometheus::PrometheusBuilder::new()
        .with_http_listener(addr)
        .set_buckets_for_metric(
            metrics_exporter_prometheus::Matcher::Suffix("_seconds".into()),
            &buckets,
        )?
        .set_buckets_for_metric(
            metrics_exporter_prometheus::Matcher::Full("skupatch_batch_size".into()),
            &[1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 32.0],
        )?
        .install()
        .context("starting the metrics exporter")?;
    Ok(())
}

/// Accepted connections with Nagle's algorithm off. tonic applies its `tcp_nodelay` setting only to
/// listeners it binds itself; on ours, every reply's last small frame waited for the client's delayed
/// ACK (a constant ~40 ms on every call).
/// `keepalive`: TCP keepalive idle time (`--tcp-keepalive-s`), which finds vanished peers.
pub fn incoming(
    listener: TcpListener,
    keepalive: Option<Duration>,
) -> tonic::transport::server::TcpIncoming {
    tonic::transport::server::TcpIncoming::from(listener)
        .with_nodelay(Some(true))
        .with_keepalive(keepalive)
}

#[cfg(test)]
mod incoming_tests {
    use tokio_stream::StreamExt;

    #[tokio::test]
    async fn accepted_connections_have_nagle_off() {
        let listener = super::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let mut incoming = super::incoming(listener, None);
        let _client = tokio::net::TcpStream::connect(addr).await.unwrap();
        let accepted = incoming.next().await.unwrap().unwrap();
        assert!(accepted.nodelay().unwrap());
    }
}
