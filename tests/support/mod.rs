//! Helpers shared by test crates that need a real PostgreSQL (see `.ci/run`, which starts one and
//! exports its URL).

use std::sync::atomic::{AtomicU32, Ordering};

use sqlx::Connection;

/// The variable `.ci/run` exports: a superuser URL of a throwaway server, e.g.
/// `postgres://postgres@127.0.0.1:55432/postgres`.
pub const POSTGRES_URL_VAR: &str = "SKUPATCH_TEST_POSTGRES_URL";

/// The admin URL, or None (after saying so) to skip the test. In CI (`CI=true`) a missing URL is a
/// failure: a PostgreSQL test must never pass by not running.
pub fn postgres_admin_url(test: &str) -> Option<String> {
    match std::env::var(POSTGRES_URL_VAR) {
        Ok(url) if !url.is_empty() => Some(url),
        _ if std::env::var("CI").is_ok_and(|v| v == "true") => {
            panic!("{test}: CI=true but {POSTGRES_URL_VAR} is not set; .ci/run starts PostgreSQL")
        }
        _ => {
            eprintln!(
                "SKIPPED {test}: set {POSTGRES_URL_VAR} to a PostgreSQL superuser URL to run it"
            );
            None
        }
    }
}

/// Creates an empty database on the admin URL's server and returns its URL: every test gets its
/// own, so tests run in parallel without seeing each other's SKUs.
pub async fn fresh_database(admin_url: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos());
    let name = format!(
        "skupatch_test_{}_{}_{nanos}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    );
    let mut admin = sqlx::PgConnection::connect(admin_url)
        .await
        .unwrap_or_else(|e| panic!("connecting to {admin_url}: {e}"));
    sqlx::raw_sql(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}")))
        .execute(&mut admin)
        .await
        .expect("CREATE DATABASE");
    admin.close().await.ok();
    with_database(admin_url, &name)
}

/// `admin_url` with its database path replaced by `name` (query parameters kept).
pub fn with_database(admin_url: &str, name: &str) -> String {
    let (base, query) = match admin_url.split_once('?') {
        Some((b, q)) => (b, Some(q)),
        None => (admin_url, None),
    };
    let scheme_end = base.find("://").map_or(0, |i| i + 3);
    let host_end = base[scheme_end..]
        .find('/')
        .map_or(base.len(), |i| scheme_end + i);
    let mut url = format!("{}/{name}", &base[..host_end]);
    if let Some(q) = query {
        url.push('?');
        url.push_str(q);
    }
    url
}
