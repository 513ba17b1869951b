//! Health follows both halves of serving: the model (loaded and warmed up) and the registry database
//! (answering). A load balancer or Kubernetes then routes around a replica that cannot reach the
//! database, and routes to it again once the database is back, without a restart.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tonic_health::server::HealthReporter;
use tonic_health::ServingStatus;

use crate::store::Store;

/// A health entry that is SERVING whenever the process answers at all: for liveness probes, which
/// must not restart a replica because the database (or the model load) is not ready.
pub const LIVENESS_SERVICE: &str = "liveness";

pub struct Readiness {
    reporter: HealthReporter,
    model_ready: AtomicBool,
    database_ok: AtomicBool,
    /// Shutting down: NOT_SERVING for good, whatever the model and the database do.
    draining: AtomicBool,
    /// One publish at a time, so a late one cannot overwrite a newer state.
    publishing: tokio::sync::Mutex<()>,
}

impl Readiness {
    /// Starts NOT_SERVING: no model yet; the database was reachable when the store opened.
    pub async fn new(reporter: HealthReporter) -> Arc<Self> {
        let r = Arc::new(Self {
            reporter,
            model_ready: AtomicBool::new(false),
            database_ok: AtomicBool::new(true),
            draining: AtomicBool::new(false),
            publishing: tokio::sync::Mutex::new(()),
        });
        r.reporter
            .set_service_status(LIVENESS_SERVICE, ServingStatus::Serving)
            .await;
        r.publish().await;
        r
    }

    pub async fn set_model_ready(&self) {
        self.model_ready.store(true, Ordering::SeqCst);
        self.publish().await;
    }

    /// Rolling restart: NOT_SERVING from now on, so a load balancer drains this replica.
    pub async fn set_draining(&self) {
        self.draining.store(true, Ordering::SeqCst);
        self.publish().await;
    }

    async fn set_database_ok(&self, ok: bool) {
        let was = self.database_ok.swap(ok, Ordering::SeqCst);
        if was != ok {
            if ok {
                tracing::info!("the registry database answers again");
            } else {
                tracing::warn!("the registry database does not answer; health is NOT_SERVING");
            }
            self.publish().await;
        }
    }

    async fn publish(&self) {
        let _one_at_a_time = self.publishing.lock().await;
        let serving = self.model_ready.load(Ordering::SeqCst)
            && self.database_ok.load(Ordering::SeqCst)
            && !self.draining.load(Ordering::SeqCst);
        let status = if serving {
            ServingStatus::Serving
        } else {
            ServingStatus::NotServing
        };
        super::set_health(&self.reporter, status).await;
    }

    /// Pings the database every `interval` (each ping bounded by the same) until aborted. The
    /// store remembers the outcome, so calls fail fast with UNAVAILABLE between a failed ping and
    /// the next good one.
    pub fn watch_database(
        self: &Arc<Self>,
        store: Store,
        interval: Duration,
    ) -> tokio::task::JoinHandle<()> {
        let this = self.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(interval);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            loop {
                tick.tick().await;
                let result = store.ping(interval).await;
                if let Err(e) = &result {
                    tracing::debug!(error = %e, "database ping failed");
                }
                this.set_database_ok(result.is_ok()).await;
            }
        })
    }
}
