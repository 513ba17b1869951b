//! Wall time of each stage of a forward pass, read off the network's `tracing` spans (target
//! [`TARGET`]) by a subscriber layer, for benchmarks. The serving path pays nothing for the spans: its
//! log filter disables trace level, so no span is ever created there.

use std::sync::{Arc, Mutex};
use std::time::Instant;

use tracing::span::{Attributes, Id};
use tracing::Subscriber;
use tracing_subscriber::layer::{Context, Layer};
use tracing_subscriber::registry::LookupSpan;

/// Target of the stage spans.
pub const TARGET: &str = "skupatch::stage";

/// `(stage, milliseconds)` in the order the stages finished.
pub type StageTimes = Vec<(&'static str, f64)>;

/// Collects every closed stage span; [`StageRecorder::take`] hands them over.
#[derive(Clone, Default)]
pub struct StageRecorder {
    done: Arc<Mutex<StageTimes>>,
}

struct Started(Instant);

impl StageRecorder {
    /// Installs a recorder as the process's global subscriber (once per process: benchmarks).
    pub fn install_global() -> anyhow::Result<StageRecorder> {
        use tracing_subscriber::prelude::*;
        let rec = StageRecorder::default();
        tracing::subscriber::set_global_default(
            tracing_subscriber::registry().with(
                rec.clone().with_filter(
                    tracing_subscriber::filter::Targets::new()
                        .with_target(TARGET, tracing::Level::TRACE),
                ),
            ),
        )?;
        Ok(rec)
    }

    /// The stages recorded since the last call.
    pub fn take(&self) -> StageTimes {
        std::mem::take(&mut *self.done.lock().unwrap_or_else(|e| e.into_inner()))
    }
}

impl<S: Subscriber + for<'a> LookupSpan<'a>> Layer<S> for StageRecorder {
    fn on_new_span(&self, _: &Attributes<'_>, id: &Id, ctx: Context<'_, S>) {
        if let Some(span) = ctx.span(id) {
            span.extensions_mut().insert(Started(Instant::now()));
        }
    }

    fn on_close(&self, id: Id, ctx: Context<'_, S>) {
        let Some(span) = ctx.span(&id) else { return };
        let Some(ms) = span
            .extensions()
            .get::<Started>()
            .map(|s| s.0.elapsed().as_secs_f64() * 1e3)
        else {
            return;
        };
        self.done
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push((span.metadata().name(), ms));
    }
}

/// Runs `f` inside a stage span named `$name`.
#[macro_export]
macro_rules! stage {
    ($name:literal, $body:expr) => {
        tracing::trace_span!(target: "skupatch::stage", $name).in_scope(|| $body)
    };
}
