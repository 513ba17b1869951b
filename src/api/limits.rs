//! Connection, decode and shutdown limits: flags of `serve` (each also `SKUPATCH_<NAME>`), applied to
//! tonic's server builder and to admission. Defaults keep a server up under idle, dead, slow and
//! cancelling clients; see docs/RELIABILITY.md for what each bounds.

use std::time::Duration;

use clap::Args;
use tonic::transport::Server;

#[derive(Debug, Clone, Args)]
pub struct ServerLimits {
    /// Calls decoding images at once (scenes and patch photos; 0: one per core). Peak decode memory is
    /// this many calls' images, whatever the number of clients.
    #[arg(long, env = "SKUPATCH_DECODE_CONCURRENCY", default_value_t = 0)]
    pub decode_concurrency: usize,
    /// Most concurrent calls (HTTP/2 streams) one connection may open; the client queues the rest.
    #[arg(long, env = "SKUPATCH_MAX_CONCURRENT_STREAMS", default_value_t = 128)]
    pub max_concurrent_streams: u32,
    /// Seconds between HTTP/2 pings on a connection (0: off); a peer that does not answer within
    /// --http2-keepalive-timeout-s is disconnected, so dead and frozen clients release their streams.
    #[arg(
        long,
        env = "SKUPATCH_HTTP2_KEEPALIVE_INTERVAL_S",
        default_value_t = 30
    )]
    pub http2_keepalive_interval_s: u64,
    #[arg(long, env = "SKUPATCH_HTTP2_KEEPALIVE_TIMEOUT_S", default_value_t = 10)]
    pub http2_keepalive_timeout_s: u64,
    /// TCP keepalive idle time in seconds (0: off): finds peers that vanished without a FIN.
    #[arg(long, env = "SKUPATCH_TCP_KEEPALIVE_S", default_value_t = 60)]
    pub tcp_keepalive_s: u64,
    /// Close connections after this many seconds (0: never), e.g. to rebalance clients across
    /// replicas; in-flight calls get --max-connection-age-grace-s to finish.
    #[arg(long, env = "SKUPATCH_MAX_CONNECTION_AGE_S", default_value_t = 0)]
    pub max_connection_age_s: u64,
    #[arg(
        long,
        env = "SKUPATCH_MAX_CONNECTION_AGE_GRACE_S",
        default_value_t = 30
    )]
    pub max_connection_age_grace_s: u64,
    /// Server-side cap on one call, in seconds (0: none; a shorter client deadline still applies).
    #[arg(long, env = "SKUPATCH_REQUEST_TIMEOUT_S", default_value_t = 120)]
    pub request_timeout_s: u64,
    /// On SIGTERM: health reports NOT_SERVING and new calls get UNAVAILABLE for this long before the
    /// listener closes, so load balancers stop sending calls here first.
    #[arg(long, env = "SKUPATCH_SHUTDOWN_DRAIN_MS", default_value_t = 1000)]
    pub shutdown_drain_ms: u64,
    /// After the listener closes, in-flight calls get this long to finish before the process exits.
    #[arg(long, env = "SKUPATCH_SHUTDOWN_GRACE_S", default_value_t = 30)]
    pub shutdown_grace_s: u64,
}

fn secs(s: u64) -> Option<Duration> {
    (s > 0).then(|| Duration::from_secs(s))
}

impl ServerLimits {
    pub fn drain(&self) -> Duration {
        Duration::from_millis(self.shutdown_drain_ms)
    }

    pub fn grace(&self) -> Duration {
        Duration::from_secs(self.shutdown_grace_s)
    }

    /// TCP keepalive for accepted connections ([`super::incoming`]: tonic's own setting only reaches
    /// listeners it binds itself).
    pub fn tcp_keepalive(&self) -> Option<Duration> {
        secs(self.tcp_keepalive_s)
    }

    /// The connection settings on tonic's server builder.
    pub fn apply<L>(&self, builder: Server<L>) -> Server<L> {
        let mut b = builder
            .max_concurrent_streams(self.max_concurrent_streams.max(1))
            .http2_keepalive_interval(secs(self.http2_keepalive_interval_s))
            .http2_keepalive_timeout(secs(self.http2_keepalive_timeout_s));
        if let Some(age) = secs(self.max_connection_age_s) {
            b = b
                .max_connection_age(age)
                .max_connection_age_grace(Duration::from_secs(self.max_connection_age_grace_s));
        }
        if let Some(t) = secs(self.request_timeout_s) {
            b = b.timeout(t);
        }
        b
    }
}
