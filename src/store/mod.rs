//! Durable SKU registry: SQLite through sqlx (runtime queries, embedded migrations), with an
//! in-memory LRU of embeddings in front of it.
//!
//! Concurrency: all writes go through a dedicated one-connection pool and `BEGIN IMMEDIATE`, so
//! writers queue in-process instead of failing with `SQLITE_BUSY`, and a transaction never has to
//! upgrade a read lock mid-way. Reads use their own pool; under WAL they never block on the writer,
//! and multi-statement reads run in one read transaction so they see one snapshot.

mod cache;

use std::collections::HashMap;
use std::str::FromStr;
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use sqlx::sqlite::{
    SqliteConnectOptions, SqliteConnection, SqliteJournalMode, SqlitePoolOptions, SqliteRow,
    SqliteSynchronous,
};
use sqlx::{Row, SqlitePool};

pub use cache::CacheStats;
use cache::EmbeddingCache;

/// How long a connection waits for another process's lock before failing with SQLITE_BUSY.
const BUSY_TIMEOUT: Duration = Duration::from_secs(5);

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
    #[error("database error: {0}")]
    Database(#[from] sqlx::Error),
    #[error("database migration failed: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
}

#[derive(Debug, Clone)]
pub struct StoreConfig {
    /// `sqlite://path?mode=rwc`, `sqlite:path` or a plain path; the file is created if missing.
    pub url: String,
    /// Reader connections (writes use one extra connection of their own).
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

#[derive(Clone)]
pub struct Store {
    inner: Arc<Inner>,
}

struct Inner {
    reader: SqlitePool,
    /// Exactly one connection: the in-process write queue.
    writer: SqlitePool,
    cache: EmbeddingCache,
}

/// `SELECT <SkuRecord columns> FROM skus s <tail>`, as one literal (sqlx wants `&'static str`).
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

impl Store {
    /// Opens (creating if missing) the database and applies pending migrations.
    pub async fn open(cfg: &StoreConfig) -> Result<Store, StoreError> {
        let options = SqliteConnectOptions::from_str(&cfg.url)?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            // Under WAL, NORMAL loses no committed transaction on a crash of the process, only
            // possibly the last ones on a power loss; it avoids an fsync per commit.
            .synchronous(SqliteSynchronous::Normal)
            .foreign_keys(true)
            .busy_timeout(BUSY_TIMEOUT);
        // sqlx exposes no getter for this; these are the two spellings its URL parser accepts.
        let in_memory = cfg.url.contains(":memory:") || cfg.url.contains("mode=memory");

        let writer = SqlitePoolOptions::new()
            .min_connections(1)
            .max_connections(1)
            .connect_with(options.clone())
            .await?;
        sqlx::migrate!("./migrations").run(&writer).await?;
        // A shared-cache in-memory database has no WAL and locks per table: one connection for all.
        let reader = if in_memory {
            writer.clone()
        } else {
            SqlitePoolOptions::new()
                .max_connections(cfg.max_connections.max(1))
                .connect_with(options)
                .await?
        };
        Ok(Store {
            inner: Arc::new(Inner {
                reader,
                writer,
                cache: EmbeddingCache::new(cfg.embedding_cache_capacity),
            }),
        })
    }

    /// Create, or replace all patches of an existing SKU (keeps created_at, bumps patches_version,
    /// drops old embeddings), and store `embedding` (for the new patch set) in the same transaction.
    pub async fn register_sku(&self, req: RegisterSku<'_>) -> Result<SkuRecord, StoreError> {
        let now = now_ms();
        let mut tx = self.inner.writer.begin_with("BEGIN IMMEDIATE").await?;
        let version = next_version(&mut tx).await?;
        let existed = sqlx::query(
            "UPDATE skus SET display_name = ?2, patches_version = ?3, updated_at_ms = ?4
             WHERE sku_id = ?1",
        )
        .bind(req.sku_id)
        .bind(req.display_name)
        .bind(version)
        .bind(now)
        .execute(&mut *tx)
        .await?
        .rows_affected()
            > 0;
        if existed {
            sqlx::query("DELETE FROM patches WHERE sku_id = ?1")
                .bind(req.sku_id)
                .execute(&mut *tx)
                .await?;
            sqlx::query("DELETE FROM embeddings WHERE sku_id = ?1")
                .bind(req.sku_id)
                .execute(&mut *tx)
                .await?;
        } else {
            sqlx::query(
                "INSERT INTO skus (sku_id, display_name, patches_version, created_at_ms,
                                   updated_at_ms)
                 VALUES (?1, ?2, ?3, ?4, ?4)",
            )
            .bind(req.sku_id)
            .bind(req.display_name)
            .bind(version)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        }
        insert_patches(&mut tx, req.sku_id, 0, req.patches).await?;
        self.finish_write(tx, req.sku_id, version, req.embedding, now)
            .await
    }

    /// Append patches. Fails with NotFound, Conflict (the SKU's patches_version is not
    /// `expected_version`: it changed since the caller read the patches it embedded), or
    /// TooManyPatches (existing + adding > max_total). A failure changes nothing.
    pub async fn add_patches(&self, req: AddPatches<'_>) -> Result<SkuRecord, StoreError> {
        let now = now_ms();
        let mut tx = self.inner.writer.begin_with("BEGIN IMMEDIATE").await?;
        let row = sqlx::query(
            "SELECT s.patches_version,
                    (SELECT COUNT(*) FROM patches p WHERE p.sku_id = s.sku_id) AS n,
                    (SELECT COALESCE(MAX(seq) + 1, 0) FROM patches p WHERE p.sku_id = s.sku_id)
                      AS next_seq
             FROM skus s WHERE s.sku_id = ?1",
        )
        .bind(req.sku_id)
        .fetch_optional(&mut *tx)
        .await?
        .ok_or_else(|| StoreError::NotFound(req.sku_id.to_owned()))?;
        let current: i64 = row.try_get("patches_version")?;
        let existing: i64 = row.try_get("n")?;
        let next_seq: i64 = row.try_get("next_seq")?;
        if current != req.expected_version {
            return Err(StoreError::Conflict(format!(
                "SKU {} is at patches_version {current}, not the expected {}",
                req.sku_id, req.expected_version
            )));
        }
        let existing = u32::try_from(existing).unwrap_or(u32::MAX);
        let adding = u32::try_from(req.patches.len()).unwrap_or(u32::MAX);
        if u64::from(existing) + u64::from(adding) > u64::from(req.max_total) {
            return Err(StoreError::TooManyPatches {
                sku_id: req.sku_id.to_owned(),
                existing,
                adding,
                max: req.max_total,
            });
        }
        let version = if req.patches.is_empty() {
            // Same patch set: the version and any current embeddings stay valid.
            current
        } else {
            let version = next_version(&mut tx).await?;
            sqlx::query(
                "UPDATE skus SET patches_version = ?2, updated_at_ms = ?3 WHERE sku_id = ?1",
            )
            .bind(req.sku_id)
            .bind(version)
            .bind(now)
            .execute(&mut *tx)
            .await?;
            // Embeddings of the old patch set can never be current again.
            sqlx::query("DELETE FROM embeddings WHERE sku_id = ?1")
                .bind(req.sku_id)
                .execute(&mut *tx)
                .await?;
            insert_patches(&mut tx, req.sku_id, next_seq, req.patches).await?;
            version
        };
        self.finish_write(tx, req.sku_id, version, req.embedding, now)
            .await
    }

    /// Stores the optional embedding for `version`, reads the record back, commits, and only then
    /// touches the cache (so a rolled-back transaction leaves the cache as it was).
    async fn finish_write(
        &self,
        mut tx: sqlx::Transaction<'static, sqlx::Sqlite>,
        sku_id: &str,
        version: i64,
        embedding: Option<Embedding>,
        now: i64,
    ) -> Result<SkuRecord, StoreError> {
        let embedding = match embedding {
            Some(e) => {
                upsert_embedding(&mut tx, sku_id, version, &e.model_id, &e.data, now).await?;
                Some((e.model_id, Arc::new(e.data)))
            }
            None => None,
        };
        let record = fetch_record(&mut tx, sku_id)
            .await?
            .ok_or_else(|| StoreError::NotFound(sku_id.to_owned()))?;
        tx.commit().await?;
        self.inner.cache.invalidate(sku_id);
        if let Some((model_id, data)) = embedding {
            self.inner.cache.insert(sku_id, &model_id, version, data);
        }
        Ok(record)
    }

    pub async fn get_sku(&self, sku_id: &str) -> Result<Option<SkuRecord>, StoreError> {
        let mut conn = self.inner.reader.acquire().await?;
        Ok(fetch_record(&mut conn, sku_id).await?)
    }

    /// Keyset pagination in ascending sku_id: SKUs with sku_id > `after`, at most `limit`; the
    /// bool says more exist.
    pub async fn list_skus(
        &self,
        after: Option<&str>,
        limit: u32,
    ) -> Result<(Vec<SkuRecord>, bool), StoreError> {
        // One row more than asked tells whether another page exists.
        let fetch = i64::from(limit) + 1;
        let rows = match after {
            // Two statements rather than `?1 IS NULL OR ...`, so both seek the primary-key index.
            Some(after) => {
                sqlx::query(record_sql!(
                    "WHERE s.sku_id > ?1 ORDER BY s.sku_id LIMIT ?2"
                ))
                .bind(after)
                .bind(fetch)
                .fetch_all(&self.inner.reader)
                .await?
            }
            None => {
                sqlx::query(record_sql!("ORDER BY s.sku_id LIMIT ?1"))
                    .bind(fetch)
                    .fetch_all(&self.inner.reader)
                    .await?
            }
        };
        let mut records = rows
            .iter()
            .map(record_from_row)
            .collect::<Result<Vec<_>, _>>()?;
        let more = records.len() > limit as usize;
        records.truncate(limit as usize);
        Ok((records, more))
    }

    /// Deletes the SKU with its patches and embeddings; false if it did not exist.
    pub async fn delete_sku(&self, sku_id: &str) -> Result<bool, StoreError> {
        let mut tx = self.inner.writer.begin_with("BEGIN IMMEDIATE").await?;
        let deleted = sqlx::query("DELETE FROM skus WHERE sku_id = ?1")
            .bind(sku_id)
            .execute(&mut *tx)
            .await?
            .rows_affected()
            > 0;
        tx.commit().await?;
        self.inner.cache.invalidate(sku_id);
        Ok(deleted)
    }

    /// The current patches_version and the patches in insertion order, or None if unknown.
    pub async fn get_patches(
        &self,
        sku_id: &str,
    ) -> Result<Option<(i64, Vec<Vec<u8>>)>, StoreError> {
        // One read transaction: the version and the patches come from the same snapshot.
        let mut tx = self.inner.reader.begin().await?;
        let Some(version) =
            sqlx::query_scalar::<_, i64>("SELECT patches_version FROM skus WHERE sku_id = ?1")
                .bind(sku_id)
                .fetch_optional(&mut *tx)
                .await?
        else {
            return Ok(None);
        };
        let patches = sqlx::query_scalar::<_, Vec<u8>>(
            "SELECT data FROM patches WHERE sku_id = ?1 ORDER BY seq",
        )
        .bind(sku_id)
        .fetch_all(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(Some((version, patches)))
    }

    /// Cache a (re)computed embedding, only if the SKU still has patches_version == `version`
    /// (else Ok(false), also when the SKU does not exist).
    pub async fn put_embedding(
        &self,
        sku_id: &str,
        version: i64,
        emb: Embedding,
    ) -> Result<bool, StoreError> {
        let mut tx = self.inner.writer.begin_with("BEGIN IMMEDIATE").await?;
        let current =
            sqlx::query_scalar::<_, i64>("SELECT patches_version FROM skus WHERE sku_id = ?1")
                .bind(sku_id)
                .fetch_optional(&mut *tx)
                .await?;
        if current != Some(version) {
            return Ok(false);
        }
        upsert_embedding(&mut tx, sku_id, version, &emb.model_id, &emb.data, now_ms()).await?;
        tx.commit().await?;
        self.inner.cache.invalidate(sku_id);
        self.inner
            .cache
            .insert(sku_id, &emb.model_id, version, Arc::new(emb.data));
        Ok(true)
    }

    /// Current embedding of each id for `model_id` (memory LRU first, then SQLite; stale versions
    /// are never returned): Some(bytes), or None if the SKU exists without a current embedding.
    /// NotFound lists the unknown ids.
    pub async fn get_embeddings(
        &self,
        sku_ids: &[String],
        model_id: &str,
    ) -> Result<Vec<Option<Arc<Vec<u8>>>>, StoreError> {
        if sku_ids.is_empty() {
            return Ok(Vec::new());
        }
        let ids_json = serde_json::to_string(sku_ids)
            .map_err(|e| StoreError::Database(sqlx::Error::Encode(Box::new(e))))?;
        // The current versions are always read from SQLite (one indexed lookup per id): that is
        // what makes a cache hit safe without trusting invalidation, and it finds unknown ids.
        let mut tx = self.inner.reader.begin().await?;
        let versions: HashMap<String, i64> = sqlx::query_as::<_, (String, i64)>(
            "SELECT sku_id, patches_version FROM skus
             WHERE sku_id IN (SELECT value FROM json_each(?1))",
        )
        .bind(&ids_json)
        .fetch_all(&mut *tx)
        .await?
        .into_iter()
        .collect();
        let mut unknown: Vec<&str> = Vec::new();
        for id in sku_ids {
            if !versions.contains_key(id) && !unknown.contains(&id.as_str()) {
                unknown.push(id);
            }
        }
        if !unknown.is_empty() {
            return Err(StoreError::NotFound(unknown.join(", ")));
        }

        let cache = &self.inner.cache;
        let mut out: Vec<Option<Arc<Vec<u8>>>> = sku_ids
            .iter()
            .map(|id| cache.get(id, model_id, versions[id]))
            .collect();
        let misses: Vec<&String> = sku_ids
            .iter()
            .zip(&out)
            .filter(|(_, hit)| hit.is_none())
            .map(|(id, _)| id)
            .collect();
        cache.record((sku_ids.len() - misses.len()) as u64, misses.len() as u64);
        if misses.is_empty() {
            tx.commit().await?;
            return Ok(out);
        }

        let miss_json = serde_json::to_string(&misses)
            .map_err(|e| StoreError::Database(sqlx::Error::Encode(Box::new(e))))?;
        // Same snapshot as the versions above, and only rows of the current version.
        let rows = sqlx::query_as::<_, (String, i64, Vec<u8>)>(
            "SELECT e.sku_id, e.patches_version, e.data FROM embeddings e
             JOIN skus s ON s.sku_id = e.sku_id AND s.patches_version = e.patches_version
             WHERE e.model_id = ?2 AND e.sku_id IN (SELECT value FROM json_each(?1))",
        )
        .bind(&miss_json)
        .bind(model_id)
        .fetch_all(&mut *tx)
        .await?;
        tx.commit().await?;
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
        Ok(sqlx::query_scalar::<_, String>(
            "SELECT s.sku_id FROM skus s
             WHERE NOT EXISTS (SELECT 1 FROM embeddings e
                               WHERE e.model_id = ?1 AND e.sku_id = s.sku_id
                                 AND e.patches_version = s.patches_version)
             ORDER BY s.sku_id LIMIT ?2",
        )
        .bind(model_id)
        .bind(i64::from(limit))
        .fetch_all(&self.inner.reader)
        .await?)
    }

    pub async fn count_skus(&self) -> Result<u64, StoreError> {
        let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM skus")
            .fetch_one(&self.inner.reader)
            .await?;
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

    /// Closes both pools, waiting for connections in use to be returned (checkpoints the WAL).
    pub async fn close(&self) {
        self.inner.reader.close().await;
        self.inner.writer.close().await;
    }
}

fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| i64::try_from(d.as_millis()).unwrap_or(i64::MAX))
}

/// Takes the next globally unique patches_version (never reused, even after a delete).
async fn next_version(conn: &mut SqliteConnection) -> Result<i64, sqlx::Error> {
    sqlx::query_scalar("UPDATE version_seq SET last = last + 1 WHERE id = 0 RETURNING last")
        .fetch_one(conn)
        .await
}

async fn insert_patches(
    conn: &mut SqliteConnection,
    sku_id: &str,
    first_seq: i64,
    patches: &[Vec<u8>],
) -> Result<(), sqlx::Error> {
    for (seq, data) in (first_seq..).zip(patches) {
        sqlx::query("INSERT INTO patches (sku_id, seq, data) VALUES (?1, ?2, ?3)")
            .bind(sku_id)
            .bind(seq)
            .bind(data.as_slice())
            .execute(&mut *conn)
            .await?;
    }
    Ok(())
}

async fn upsert_embedding(
    conn: &mut SqliteConnection,
    sku_id: &str,
    version: i64,
    model_id: &str,
    data: &[u8],
    now: i64,
) -> Result<(), sqlx::Error> {
    sqlx::query(
        "INSERT INTO embeddings (sku_id, model_id, patches_version, data, created_at_ms)
         VALUES (?1, ?2, ?3, ?4, ?5)
         ON CONFLICT (sku_id, model_id) DO UPDATE SET
           patches_version = excluded.patches_version, data = excluded.data,
           created_at_ms = excluded.created_at_ms",
    )
    .bind(sku_id)
    .bind(model_id)
    .bind(version)
    .bind(data)
    .bind(now)
    .execute(conn)
    .await?;
    Ok(())
}

async fn fetch_record(
    conn: &mut SqliteConnection,
    sku_id: &str,
) -> Result<Option<SkuRecord>, sqlx::Error> {
    sqlx::query(record_sql!("WHERE s.sku_id = ?1"))
        .bind(sku_id)
        .fetch_optional(conn)
        .await?
        .as_ref()
        .map(record_from_row)
        .transpose()
}

fn record_from_row(row: &SqliteRow) -> Result<SkuRecord, sqlx::Error> {
    let patch_count: i64 = row.try_get("patch_count")?;
    Ok(SkuRecord {
        sku_id: row.try_get("sku_id")?,
        display_name: row.try_get("display_name")?,
        patch_count: u32::try_from(patch_count).unwrap_or(u32::MAX),
        patches_version: row.try_get("patches_version")?,
        model_id: row.try_get("model_id")?,
        created_at_ms: row.try_get("created_at_ms")?,
        updated_at_ms: row.try_get("updated_at_ms")?,
    })
}
