//! Durable SKU registry through sqlx: embedded SQLite (the default) or PostgreSQL (a fleet of
//! replicas sharing one registry), with an in-memory LRU of embeddings in front of either.
//!
//! The two backends ([`sqlite`], [`postgres`]) implement one trait, [`Backend`], run the same SQL
//! text where the dialects agree (both accept `$N` placeholders, `ON CONFLICT` upserts and
//! `RETURNING`) and are held to the same behaviour by one test suite (`tests/store.rs` runs every
//! test on both).
//!
//! Staleness across replicas: every patch-set change takes a fresh, never reused
//! `patches_version`, and every read of embeddings first reads the SKUs' current versions from the
//! database (one indexed lookup per id, which also finds unknown ids). A cached or stored embedding
//! is used only when its version equals the current one. Correctness therefore depends on no
//! invalidation message reaching this replica in time: a write on another replica is seen by the
//! very next read here.

pub mod backup;
mod cache;
mod postgres;
mod sqlite;

use std::collections::HashMap;
use std::future::Future;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

pub use cache::CacheStats;
use cache::EmbeddingCache;

#[derive(Debug, Clone, PartialEq)]
pub struct SkuRecord {
    pub sku_id: String,
    pub display_name: String,
    pub patch_count: u32,
    /// Changes (to a fresh, larger value) whenever the patch set changes.
    pub patches_version: i64,
    /// Model with an embedding of the current patch set, if any (the latest if several).
    pub model_id: Option<String>,
    pub created_at_ms: i64,
    pub updated_at_ms: i64,
}

/// A SKU's patches_version and its patches in insertion order, read from one snapshot.
pub type VersionedPatches = (i64, Vec<Vec<u8>>);

/// An embedding of a SKU's patch set by one model; `data` is opaque to the store.
#[derive(Debug, Clone, PartialEq)]
pub struct Embedding {
    pub model_id: String,
    pub data: Vec<u8>,
}

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("SKU not found: {0}")]
    NotFound(String),
    #[error(
        "SKU {sku_id} has {existing} patches; adding {adding} would exceed the maximum of {max}"
    )]
    TooManyPatches {
        sku_id: String,
        existing: u32,
        adding: u32,
        max: u32,
    },
    #[error("conflict: {0}")]
    Conflict(String),
    /// The database cannot be reached (refused, closed, pool timed out): retrying later may work.
    #[error("the registry database is unreachable: {0}")]
    Unavailable(String),
    #[error("database error: {0}")]
    Database(#[from] sqlx::Error),
    #[error("database migration failed: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("invalid database URL: {0}")]
    Url(String),
}

impl StoreError {
    /// True for failures of reaching the database rather than of the statement itself.
    pub fn is_unavailable(&self) -> bool {
        match self {
            Self::Unavailable(_) => true,
            Self::Database(e) => is_connection_error(e),
            _ => false,
        }
    }
}

fn is_connection_error(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::Io(_)
        | sqlx::Error::Tls(_)
        | sqlx::Error::PoolTimedOut
        | sqlx::Error::PoolClosed
        | sqlx::Error::WorkerCrashed
        | sqlx::Error::Protocol(_) => true,
        // PostgreSQL's class 08 (connection exception) and 57P01-57P03 (admin shutdown, crash
        // shutdown, cannot connect now: the server is stopping or starting).
        sqlx::Error::Database(db) => db
            .code()
            .is_some_and(|c| c.starts_with("08") || c.starts_with("57P")),
        _ => false,
    }
}

/// Which database a URL selects.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BackendKind {
    Sqlite,
    Postgres,
}

impl BackendKind {
    /// `postgres://` or `postgresql://`: PostgreSQL; anything else (`sqlite:`, a plain path): SQLite.
    pub fn of_url(url: &str) -> Self {
        if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            Self::Postgres
        } else {
            Self::Sqlite
        }
    }
}

#[derive(Debug, Clone)]
pub struct StoreConfig {
    /// `postgres://user:pass@host:port/db`, or SQLite: `sqlite://path?mode=rwc`, `sqlite:path` or a
    /// plain path (the file is created if missing).
    pub url: String,
    /// Reader connections (SQLite: writes use one extra connection of their own; PostgreSQL: the
    /// whole pool).
    pub max_connections: u32,
    /// Entries (sku_id, model_id) kept in memory; 0 disables the cache.
    pub embedding_cache_capacity: usize,
}

/// Create an SKU, or replace all patches of an existing one.
#[derive(Debug, Clone)]
pub struct RegisterSku<'a> {
    pub sku_id: &'a str,
    pub display_name: &'a str,
    pub patches: &'a [Vec<u8>],
    /// Embedding of exactly `patches`, stored in the same transaction.
    pub embedding: Option<Embedding>,
}

/// Append patches to an existing SKU.
#[derive(Debug, Clone)]
pub struct AddPatches<'a> {
    pub sku_id: &'a str,
    pub patches: &'a [Vec<u8>],
    /// The `patches_version` the caller read (and embedded, together with `patches`).
    pub expected_version: i64,
    /// Most patches the SKU may have after the append.
    pub max_total: u32,
    /// Embedding of the old patches followed by `patches`, stored in the same transaction.
    pub embedding: Option<Embedding>,
}

/// What [`Store::restore_sku`] does when the SKU id already exists in this database.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OnExisting {
    /// Fail with Conflict and change nothing.
    #[default]
    Refuse,
    /// Keep the existing SKU as it is.
    Skip,
    /// Overwrite it (name, patches, timestamps) and drop its embeddings.
    Replace,
}

/// A SKU brought back from a backup: its name, patches and timestamps as they were. The
/// patches_version is always drawn fresh here: versions are per database, and one taken over from
/// elsewhere could equal a version this database already used.
#[derive(Debug, Clone)]
pub struct RestoreSku<'a> {
    pub sku_id: &'a str,
    pub display_name: &'a str,
    pub patches: &'a [Vec<u8>],
    pub created_at_ms: i64,
    pub updated_at_ms: i64,
    pub on_existing: OnExisting,
}

/// What [`Store::restore_sku`] did.
#[derive(Debug, Clone, PartialEq)]
pub enum Restored {
    Created(SkuRecord),
    Replaced(SkuRecord),
    /// The id existed and [`OnExisting::Skip`] kept it.
    Skipped,
}

/// A claim on computing one embedding (see [`Store::claim_embedding`]).
#[derive(Debug, Clone, Copy)]
pub struct Claim<'a> {
    pub sku_id: &'a str,
    pub model_id: &'a str,
    pub patches_version: i64,
    /// A claim older than this is taken over: its holder died or stalled.
    pub timeout: Duration,
}

/// What a backend does; the [`Store`] adds the cache and the reachability gate on top. Writes
/// return the record as committed; failures change nothing.
pub(crate) trait Backend {
    /// Create or replace (keeps created_at, fresh patches_version, drops old embeddings), storing
    /// the embedding of the new patch set in the same transaction.
    fn register_sku(
        &self,
        req: &RegisterSku<'_>,
        now: i64,
    ) -> impl Future<Output = Result<SkuRecord, StoreError>> + Send;
    /// Append; NotFound, Conflict (version moved on) or TooManyPatches.
    fn add_patches(
        &self,
        req: &AddPatches<'_>,
        now: i64,
    ) -> impl Future<Output = Result<SkuRecord, StoreError>> + Send;
    /// Writes a SKU from a backup in one transaction, without embeddings; Conflict if it exists
    /// under [`OnExisting::Refuse`].
    fn restore_sku(
        &self,
        req: &RestoreSku<'_>,
    ) -> impl Future<Output = Result<Restored, StoreError>> + Send;
    fn get_sku(
        &self,
        sku_id: &str,
    ) -> impl Future<Output = Result<Option<SkuRecord>, StoreError>> + Send;
    /// Up to `fetch` SKUs with sku_id > `after`, ascending.
    fn list_skus(
        &self,
        after: Option<&str>,
        fetch: i64,
    ) -> impl Future<Output = Result<Vec<SkuRecord>, StoreError>> + Send;
    fn delete_sku(&self, sku_id: &str) -> impl Future<Output = Result<bool, StoreError>> + Send;
    /// The version and the patches from one snapshot.
    fn get_patches(
        &self,
        sku_id: &str,
    ) -> impl Future<Output = Result<Option<VersionedPatches>, StoreError>> + Send;
    /// Stores `emb` only while the SKU is still at `version`.
    fn put_embedding(
        &self,
        sku_id: &str,
        version: i64,
        emb: &Embedding,
        now: i64,
    ) -> impl Future<Output = Result<bool, StoreError>> + Send;
    /// patches_version of each id that exists.
    fn current_versions(
        &self,
        sku_ids: &[&str],
    ) -> impl Future<Output = Result<HashMap<String, i64>, StoreError>> + Send;
    /// (sku_id, patches_version, data) of the ids' embeddings for `model_id` that match their
    /// SKU's current version.
    fn current_embeddings(
        &self,
        sku_ids: &[&str],
        model_id: &str,
    ) -> impl Future<Output = Result<Vec<(String, i64, Vec<u8>)>, StoreError>> + Send;
    fn skus_missing_embedding(
        &self,
        model_id: &str,
        limit: i64,
    ) -> impl Future<Output = Result<Vec<String>, StoreError>> + Send;
    fn count_skus(&self) -> impl Future<Output = Result<i64, StoreError>> + Send;
    /// True if this caller now holds the claim.
    fn claim_embedding(
        &self,
        claim: &Claim<'_>,
        now: i64,
    ) -> impl Future<Output = Result<bool, StoreError>> + Send;
    /// One round trip to the database.
    fn ping(&self) -> impl Future<Output = Result<(), StoreError>> + Send;
    fn close(&self) -> impl Future<Output = ()> + Send;
}

enum Db {
    Sqlite(sqlite::SqliteBackend),
    Postgres(postgres::PgBackend),
}

/// `$call` on whichever backend this store has, bounded by [`OPERATION_TIMEOUT`].
macro_rules! on_backend {
    ($self:ident, $b:ident => $call:expr) => {
        $self
            .bounded(async {
                match &$self.inner.db {
                    Db::Sqlite($b) => $call,
                    Db::Postgres($b) => $call,
                }
            })
            .await
    };
}

#[derive(Clone)]
pub struct Store {
    inner: Arc<Inner>,
}

struct Inner {
    db: Db,
    cache: EmbeddingCache,
    /// False after a failed [`Store::ping`] until a successful one: calls then fail fast with
    /// Unavailable instead of each waiting out the pool's connect timeout.
    reachable: AtomicBool,
}

/// Longest any one store operation may take. A connection whose peer vanished without a reset (a
/// network partition) would otherwise hold its caller until TCP gives up, minutes later.
pub const OPERATION_TIMEOUT: Duration = Duration::from_secs(10);

/// How long one call waits for a pooled connection (PostgreSQL: including connecting) before the
/// store reports the database unavailable.
pub const ACQUIRE_TIMEOUT: Duration = Duration::from_secs(2);

/// `SELECT <SkuRecord columns> FROM skus s <tail>`, as one literal (sqlx wants `&'static str`).
/// The same text runs on both backends.
macro_rules! record_sql {
    ($tail:literal) => {
        concat!(
            "SELECT s.sku_id, s.display_name, s.patches_version, s.created_at_ms, s.updated_at_ms,
                (SELECT COUNT(*) FROM patches p WHERE p.sku_id = s.sku_id) AS patch_count,
                (SELECT e.model_id FROM embeddings e
                  WHERE e.sku_id = s.sku_id AND e.patches_version = s.patches_version
                  ORDER BY e.created_at_ms DESC, e.model_id DESC LIMIT 1) AS model_id
             FROM skus s ",
            $tail
        )
    };
}
/// The helpers both backends share line for line, for one sqlx connection and row type: writing a
/// SKU's patches and its embedding, and reading its record.
macro_rules! dialect_helpers {
    ($conn:ty, $row:ty) => {
        async fn insert_patches(
            conn: &mut $conn,
            sku_id: &str,
            first_seq: i64,
            patches: &[Vec<u8>],
        ) -> Result<(), sqlx::Error> {
            for (seq, data) in (first_seq..).zip(patches) {
                sqlx::query($crate::store::sql::INSERT_PATCH)
                    .bind(sku_id)
                    .bind(seq)
                    .bind(data.as_slice())
                    .execute(&mut *conn)
                    .await?;
            }
            Ok(())
        }

        async fn upsert_embedding(
            conn: &mut $conn,
            sku_id: &str,
            version: i64,
            emb: &$crate::store::Embedding,
            now: i64,
        ) -> Result<(), sqlx::Error> {
            sqlx::query($crate::store::sql::UPSERT_EMBEDDING)
                .bind(sku_id)
                .bind(&emb.model_id)
                .bind(version)
                .bind(emb.data.as_slice())
                .bind(now)
                .execute(conn)
                .await?;
            Ok(())
        }

        async fn fetch_record(
            conn: &mut $conn,
            sku_id: &str,
        ) -> Result<Option<$crate::store::SkuRecord>, sqlx::Error> {
            sqlx::query($crate::store::sql::RECORD_BY_ID)
                .bind(sku_id)
                .fetch_optional(conn)
                .await?
                .as_ref()
                .map(record_from_row)
                .transpose()
        }

        fn record_from_row(row: &$row) -> Result<$crate::store::SkuRecord, sqlx::Error> {
            use sqlx::Row as _;
            Ok($crate::store::SkuRecord {
                sku_id: row.try_get("sku_id")?,
                display_name: row.try_get("display_name")?,
                patch_count: $crate::store::count_u32(row.try_get("patch_count")?),
                patches_version: row.try_get("patches_version")?,
                model_id: row.try_get("model_id")?,
                created_at_ms: row.try_get("created_at_ms")?,
                updated_at_ms: row.try_get("updated_at_ms")?,
            })
        }
    };
}
pub(crate) use dialect_helpers;

/// SQL both backends run verbatim.
pub(crate) mod sql {
    pub const RECORD_BY_ID: &str = record_sql!("WHERE s.sku_id = $1");
    pub const LIST_AFTER: &str = record_sql!("WHERE s.sku_id > $1 ORDER BY s.sku_id LIMIT $2");
    pub const LIST_FIRST: &str = record_sql!("ORDER BY s.sku_id LIMIT $1");
    pub const SET_VERSION: &str =
        "UPDATE skus SET patches_version = $2, updated_at_ms = $3 WHERE sku_id = $1";
    pub const DELETE_PATCHES: &str = "DELETE FROM patches WHERE sku_id = $1";
    pub const DELETE_EMBEDDINGS: &str = "DELETE FROM embeddings WHERE sku_id = $1";
    pub const INSERT_PATCH: &str = "INSERT INTO patches (sku_id, seq, data) VALUES ($1, $2, $3)";
    /// The state an append is checked against.
    pub const APPEND_STATE: &str = "SELECT s.patches_version,
            (SELECT COUNT(*) FROM patches p WHERE p.sku_id = s.sku_id) AS n,
            (SELECT COALESCE(MAX(seq) + 1, 0) FROM patches p WHERE p.sku_id = s.sku_id) AS next_seq
         FROM skus s WHERE s.sku_id = $1";
    pub const VERSION_OF: &str = "SELECT patches_version FROM skus WHERE sku_id = $1";
    /// Never replaces an embedding of a newer patch set with one of an older.
    pub const UPSERT_EMBEDDING: &str =
        "INSERT INTO embeddings (sku_id, model_id, patches_version, data, created_at_ms)
         VALUES ($1, $2, $3, $4, $5)
         ON CONFLICT (sku_id, model_id) DO UPDATE SET
           patches_version = excluded.patches_version, data = excluded.data,
           created_at_ms = excluded.created_at_ms
         WHERE embeddings.patches_version <= excluded.patches_version";
    /// One statement, so the version and the patches come from one snapshot.
    pub const PATCHES_OF: &str = "SELECT s.patches_version, p.data FROM skus s
         LEFT JOIN patches p ON p.sku_id = s.sku_id WHERE s.sku_id = $1 ORDER BY p.seq";
    pub const DELETE_SKU: &str = "DELETE FROM skus WHERE sku_id = $1";
    pub const MISSING_EMBEDDING: &str = "SELECT s.sku_id FROM skus s
         WHERE NOT EXISTS (SELECT 1 FROM embeddings e
                           WHERE e.model_id = $1 AND e.sku_id = s.sku_id
                             AND e.patches_version = s.patches_version)
         ORDER BY s.sku_id LIMIT $2";
    pub const COUNT_SKUS: &str = "SELECT COUNT(*) FROM skus";
    /// Takes the claim if free, expired ($5 is the cut-off time) or for another patch set; the row
    /// count says whether this caller got it. The SELECT form skips SKUs that no longer exist.
    pub const CLAIM: &str =
        "INSERT INTO embedding_claims (sku_id, model_id, patches_version, claimed_at_ms)
         SELECT $1, $2, $3, $4 WHERE EXISTS (SELECT 1 FROM skus WHERE sku_id = $1)
         ON CONFLICT (sku_id, model_id) DO UPDATE SET
           patches_version = excluded.patches_version, claimed_at_ms = excluded.claimed_at_ms
         WHERE embedding_claims.claimed_at_ms < $5
            OR embedding_claims.patches_version <> excluded.patches_version";
    pub const PING: &str = "SELECT 1";
}

impl Store {
    /// Connects (SQLite: creating the file if missing) and applies pending migrations; several
    /// processes may do this at once (SQLite: the write lock; PostgreSQL: sqlx's advisory lock).
    pub async fn open(cfg: &StoreConfig) -> Result<Store, StoreError> {
        let db = match BackendKind::of_url(&cfg.url) {
            BackendKind::Sqlite => Db::Sqlite(sqlite::SqliteBackend::open(cfg).await?),
            BackendKind::Postgres => Db::Postgres(postgres::PgBackend::open(cfg).await?),
        };
        Ok(Store {
            inner: Arc::new(Inner {
                db,
                cache: EmbeddingCache::new(cfg.embedding_cache_capacity),
                reachable: AtomicBool::new(true),
            }),
        })
    }

    pub fn kind(&self) -> BackendKind {
        match self.inner.db {
            Db::Sqlite(_) => BackendKind::Sqlite,
            Db::Postgres(_) => BackendKind::Postgres,
        }
    }

    /// `fut`, or Unavailable after [`OPERATION_TIMEOUT`] (then calls fail fast until a ping
    /// succeeds again).
    async fn bounded<T>(
        &self,
        fut: impl Future<Output = Result<T, StoreError>>,
    ) -> Result<T, StoreError> {
        match tokio::time::timeout(OPERATION_TIMEOUT, fut).await {
            Ok(result) => result,
            Err(_) => {
                self.inner.reachable.store(false, Ordering::Relaxed);
                Err(StoreError::Unavailable(format!(
                    "no answer within {} s",
                    OPERATION_TIMEOUT.as_secs()
                )))
            }
        }
    }

    /// Fails fast while the last ping failed.
    fn gate(&self) -> Result<(), StoreError> {
        if self.inner.reachable.load(Ordering::Relaxed) {
            Ok(())
        } else {
            Err(StoreError::Unavailable(
                "the last health check could not reach it; retry shortly".into(),
            ))
        }
    }

    /// One round trip to the database, bounded by `timeout`; records the outcome for the fast
    /// failure of other calls (see [`StoreError::Unavailable`]).
    pub async fn ping(&self, timeout: Duration) -> Result<(), StoreError> {
        let ping = async {
            match &self.inner.db {
                Db::Sqlite(b) => b.ping().await,
                Db::Postgres(b) => b.ping().await,
            }
        };
        let result = match tokio::time::timeout(timeout, ping).await {
            Ok(r) => r,
            Err(_) => Err(StoreError::Unavailable(format!(
                "no answer within {} ms",
                timeout.as_millis()
            ))),
        };
        self.inner
            .reachable
            .store(result.is_ok(), Ordering::Relaxed);
        result
    }

    /// Create, or replace all patches of an existing SKU (keeps created_at, bumps patches_version,
    /// drops old embeddings), and store `embedding` (for the new patch set) in the same transaction.
    /// Concurrent replaces of one SKU (from any replica) run one after the other; the last wins.
    pub async fn register_sku(&self, req: RegisterSku<'_>) -> Result<SkuRecord, StoreError> {
        self.gate()?;
        let record = on_backend!(self, b => b.register_sku(&req, now_ms()).await)?;
        self.after_write(&record, req.embedding);
        Ok(record)
    }

    /// Append patches. Fails with NotFound, Conflict (the SKU's patches_version is not
    /// `expected_version`: it changed since the caller read the patches it embedded, also when
    /// another replica appended first), or TooManyPatches (existing + adding > max_total). A
    /// failure changes nothing.
    pub async fn add_patches(&self, req: AddPatches<'_>) -> Result<SkuRecord, StoreError> {
        self.gate()?;
        let record = on_backend!(self, b => b.add_patches(&req, now_ms()).await)?;
        self.after_write(&record, req.embedding);
        Ok(record)
    }

    /// Writes one SKU from a backup, atomically: its name, patches in order and timestamps as given,
    /// a fresh patches_version, no embedding (the server computes those from the patches). An
    /// existing id is refused (Conflict), skipped or replaced, as `req.on_existing` says.
    pub async fn restore_sku(&self, req: RestoreSku<'_>) -> Result<Restored, StoreError> {
        self.gate()?;
        let restored = on_backend!(self, b => b.restore_sku(&req).await)?;
        if let Restored::Created(r) | Restored::Replaced(r) = &restored {
            self.after_write(r, None);
        }
        Ok(restored)
    }

    /// Only after the commit: a rolled-back transaction leaves the cache as it was.
    fn after_write(&self, record: &SkuRecord, embedding: Option<Embedding>) {
        self.inner.cache.invalidate(&record.sku_id);
        if let Some(e) = embedding {
            self.inner.cache.insert(
                &record.sku_id,
                &e.model_id,
                record.patches_version,
                Arc::new(e.data),
            );
        }
    }

    pub async fn get_sku(&self, sku_id: &str) -> Result<Option<SkuRecord>, StoreError> {
        self.gate()?;
        on_backend!(self, b => b.get_sku(sku_id).await)
    }

    /// Keyset pagination in ascending sku_id (byte order on both backends): SKUs with sku_id >
    /// `after`, at most `limit`; the bool says more exist.
    pub async fn list_skus(
        &self,
        after: Option<&str>,
        limit: u32,
    ) -> Result<(Vec<SkuRecord>, bool), StoreError> {
        self.gate()?;
        // One row more than asked tells whether another page exists.
        let fetch = i64::from(limit) + 1;
        let mut records = on_backend!(self, b => b.list_skus(after, fetch).await)?;
        let more = records.len() > limit as usize;
        records.truncate(limit as usize);
        Ok((records, more))
    }

    /// Deletes the SKU with its patches and embeddings; false if it did not exist.
    pub async fn delete_sku(&self, sku_id: &str) -> Result<bool, StoreError> {
        self.gate()?;
        let deleted = on_backend!(self, b => b.delete_sku(sku_id).await)?;
        self.inner.cache.invalidate(sku_id);
        Ok(deleted)
    }

    /// The current patches_version and the patches in insertion order, or None if unknown.
    pub async fn get_patches(&self, sku_id: &str) -> Result<Option<VersionedPatches>, StoreError> {
        self.gate()?;
        on_backend!(self, b => b.get_patches(sku_id).await)
    }

    /// Cache a (re)computed embedding, only if the SKU still has patches_version == `version`
    /// (else Ok(false), also when the SKU does not exist).
    pub async fn put_embedding(
        &self,
        sku_id: &str,
        version: i64,
        emb: Embedding,
    ) -> Result<bool, StoreError> {
        self.gate()?;
        let stored =
            on_backend!(self, b => b.put_embedding(sku_id, version, &emb, now_ms()).await)?;
        if stored {
            self.inner.cache.invalidate(sku_id);
            self.inner
                .cache
                .insert(sku_id, &emb.model_id, version, Arc::new(emb.data));
        }
        Ok(stored)
    }

    /// Takes the fleet-wide claim on computing (sku_id, model_id) for one patch set: true if this
    /// caller should compute it, false if another caller (any replica) claimed it within
    /// `claim.timeout` and is presumably computing it now (or the SKU no longer exists).
    pub async fn claim_embedding(&self, claim: Claim<'_>) -> Result<bool, StoreError> {
        self.gate()?;
        on_backend!(self, b => b.claim_embedding(&claim, now_ms()).await)
    }

    /// Current embedding of each id for `model_id` (memory LRU first, then the database; stale
    /// versions are never returned): Some(bytes), or None if the SKU exists without a current
    /// embedding. NotFound lists the unknown ids.
    pub async fn get_embeddings(
        &self,
        sku_ids: &[String],
        model_id: &str,
    ) -> Result<Vec<Option<Arc<Vec<u8>>>>, StoreError> {
        if sku_ids.is_empty() {
            return Ok(Vec::new());
        }
        self.gate()?;
        let mut distinct: Vec<&str> = Vec::with_capacity(sku_ids.len());
        for id in sku_ids {
            if !distinct.contains(&id.as_str()) {
                distinct.push(id);
            }
        }
        // The current versions are always read from the database: that is what makes a cache
        // hit safe without trusting invalidation (another replica may have written), and it
        // finds unknown ids.
        let versions = on_backend!(self, b => b.current_versions(&distinct).await)?;
        let unknown: Vec<&str> = distinct
            .iter()
            .copied()
            .filter(|id| !versions.contains_key(*id))
            .collect();
        if !unknown.is_empty() {
            return Err(StoreError::NotFound(unknown.join(", ")));
        }

        let cache = &self.inner.cache;
        let mut out: Vec<Option<Arc<Vec<u8>>>> = sku_ids
            .iter()
            .map(|id| versions.get(id).and_then(|v| cache.get(id, model_id, *v)))
            .collect();
        let mut misses: Vec<&str> = Vec::new();
        for (id, hit) in sku_ids.iter().zip(&out) {
            if hit.is_none() && !misses.contains(&id.as_str()) {
                misses.push(id);
            }
        }
        let missed = out.iter().filter(|o| o.is_none()).count() as u64;
        cache.record(sku_ids.len() as u64 - missed, missed);
        if misses.is_empty() {
            return Ok(out);
        }

        // Only rows of the current version. A write between the two reads can only make these
        // newer than `versions`, never older: each is cached under the version it carries.
        let rows = on_backend!(self, b => b.current_embeddings(&misses, model_id).await)?;
        let fetched: HashMap<String, Arc<Vec<u8>>> = rows
            .into_iter()
            .map(|(id, version, data)| {
                let data = Arc::new(data);
                cache.insert(&id, model_id, version, Arc::clone(&data));
                (id, data)
            })
            .collect();
        for (id, slot) in sku_ids.iter().zip(out.iter_mut()) {
            if slot.is_none() {
                *slot = fetched.get(id).cloned();
            }
        }
        Ok(out)
    }

    /// SKUs (ascending id, at most `limit`) without an embedding of their current patch set for
    /// `model_id`: the work list of a background re-embedding job.
    pub async fn skus_missing_embedding(
        &self,
        model_id: &str,
        limit: u32,
    ) -> Result<Vec<String>, StoreError> {
        self.gate()?;
        on_backend!(self, b => b.skus_missing_embedding(model_id, i64::from(limit)).await)
    }

    pub async fn count_skus(&self) -> Result<u64, StoreError> {
        self.gate()?;
        let n = on_backend!(self, b => b.count_skus().await)?;
        Ok(u64::try_from(n).unwrap_or(0))
    }

    /// Embedding cache hits and misses since open.
    pub fn cache_stats(&self) -> CacheStats {
        self.inner.cache.stats()
    }

    /// Entries currently held by the embedding cache.
    pub fn cache_len(&self) -> usize {
        self.inner.cache.len()
    }

    /// Closes the pools, waiting for connections in use to be returned (SQLite: checkpoints the
    /// WAL).
    pub async fn close(&self) {
        match &self.inner.db {
            Db::Sqlite(b) => b.close().await,
            Db::Postgres(b) => b.close().await,
        }
    }
}

fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| i64::try_from(d.as_millis()).unwrap_or(i64::MAX))
}

/// Milliseconds of a claim timeout, for the SQL cut-off.
pub(crate) fn claim_cutoff(claim: &Claim<'_>, now: i64) -> i64 {
    now.saturating_sub(i64::try_from(claim.timeout.as_millis()).unwrap_or(i64::MAX))
}

/// The Conflict [`OnExisting::Refuse`] fails with.
pub(crate) fn exists_conflict(sku_id: &str) -> StoreError {
    StoreError::Conflict(format!("SKU {sku_id} already exists in this registry"))
}

/// Row count to u32, saturating.
pub(crate) fn count_u32(n: i64) -> u32 {
    u32::try_from(n).unwrap_or(u32::MAX)
}

/// The checks an append makes before it writes, the same on both backends.
pub(crate) fn check_append(
    req: &AddPatches<'_>,
    current: i64,
    existing: i64,
) -> Result<(), StoreError> {
    if current != req.expected_version {
        return Err(StoreError::Conflict(format!(
            "SKU {} is at patches_version {current}, not the expected {} (it changed since it \
             was read, possibly through another replica)",
            req.sku_id, req.expected_version
        )));
    }
    let existing = count_u32(existing);
    let adding = u32::try_from(req.patches.len()).unwrap_or(u32::MAX);
    if u64::from(existing) + u64::from(adding) > u64::from(req.max_total) {
        return Err(StoreError::TooManyPatches {
            sku_id: req.sku_id.to_owned(),
            existing,
            adding,
            max: req.max_total,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn url_selects_backend() {
        for pg in [
            "postgres://u@h/db",
            "postgresql://u:p@127.0.0.1:5432/x?sslmode=disable",
        ] {
            assert_eq!(BackendKind::of_url(pg), BackendKind::Postgres, "{pg}");
        }
        for lite in [
            "sqlite://x.db?mode=rwc",
            "sqlite::memory:",
            "registry.db",
            "/a/b.db",
        ] {
            assert_eq!(BackendKind::of_url(lite), BackendKind::Sqlite, "{lite}");
        }
    }

    #[test]
    fn connection_failures_are_unavailable_and_statement_errors_are_not() {
        let io = sqlx::Error::Io(std::io::Error::from(std::io::ErrorKind::ConnectionRefused));
        assert!(StoreError::Database(io).is_unavailable());
        assert!(StoreError::Database(sqlx::Error::PoolTimedOut).is_unavailable());
        assert!(StoreError::Unavailable("x".into()).is_unavailable());
        assert!(!StoreError::Database(sqlx::Error::RowNotFound).is_unavailable());
        assert!(!StoreError::Conflict("x".into()).is_unavailable());
        assert!(!StoreError::NotFound("x".into()).is_unavailable());
    }
}
