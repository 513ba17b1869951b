//! The embedded backend: one SQLite file (WAL), one process.
//!
//! Concurrency: all writes go through a dedicated one-connection pool and `BEGIN IMMEDIATE`, so
//! writers queue in-process instead of failing with `SQLITE_BUSY`, and a transaction never has to
//! upgrade a read lock mid-way. Reads use their own pool; under WAL they never block on the writer.

use std::collections::HashMap;
use std::str::FromStr;
use std::time::Duration;

use sqlx::sqlite::{
    SqliteConnectOptions, SqliteConnection, SqliteJournalMode, SqlitePoolOptions, SqliteRow,
    SqliteSynchronous,
};
use sqlx::{Row, SqlitePool};

use super::{
    check_append, claim_cutoff, exists_conflict, sql, AddPatches, Backend, Claim, Embedding,
    OnExisting, RegisterSku, RestoreSku, Restored, SkuRecord, StoreConfig, StoreError,
    VersionedPatches, ACQUIRE_TIMEOUT,
};

/// Create, or (keeping created_at) rename and move to the new version. (PostgreSQL draws the
/// version inside its own form of this statement.)
const UPSERT_SKU: &str =
    "INSERT INTO skus (sku_id, display_name, patches_version, created_at_ms, updated_at_ms)
     VALUES ($1, $2, $3, $4, $4)
     ON CONFLICT (sku_id) DO UPDATE SET display_name = excluded.display_name,
       patches_version = excluded.patches_version, updated_at_ms = excluded.updated_at_ms";

/// A SKU from a backup, with the timestamps it had there.
const RESTORE_INSERT: &str =
    "INSERT INTO skus (sku_id, display_name, patches_version, created_at_ms, updated_at_ms)
     VALUES ($1, $2, $3, $4, $5)";
const RESTORE_UPDATE: &str = "UPDATE skus SET display_name = $2, patches_version = $3,
       created_at_ms = $4, updated_at_ms = $5 WHERE sku_id = $1";

/// How long a connection waits for another process's lock before failing with SQLITE_BUSY.
const BUSY_TIMEOUT: Duration = Duration::from_secs(5);

pub(crate) struct SqliteBackend {
    reader: SqlitePool,
    /// Exactly one connection: the in-process write queue.
    writer: SqlitePool,
}

impl SqliteBackend {
    pub(crate) async fn open(cfg: &StoreConfig) -> Result<Self, StoreError> {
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
            // Writers queue here behind each other: wait as long as SQLite itself would.
            .acquire_timeout(BUSY_TIMEOUT + ACQUIRE_TIMEOUT)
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
        Ok(Self { reader, writer })
    }

    async fn write_tx(&self) -> Result<sqlx::Transaction<'static, sqlx::Sqlite>, sqlx::Error> {
        self.writer.begin_with("BEGIN IMMEDIATE").await
    }

    /// Stores the optional embedding for `version`, reads the record back and commits.
    async fn finish_write(
        mut tx: sqlx::Transaction<'static, sqlx::Sqlite>,
        sku_id: &str,
        version: i64,
        embedding: Option<&Embedding>,
        now: i64,
    ) -> Result<SkuRecord, StoreError> {
        if let Some(e) = embedding {
            upsert_embedding(&mut tx, sku_id, version, e, now).await?;
        }
        let record = fetch_record(&mut tx, sku_id)
            .await?
            .ok_or_else(|| StoreError::NotFound(sku_id.to_owned()))?;
        tx.commit().await?;
        Ok(record)
    }
}

impl Backend for SqliteBackend {
    async fn register_sku(&self, req: &RegisterSku<'_>, now: i64) -> Result<SkuRecord, StoreError> {
        let mut tx = self.write_tx().await?;
        let version = next_version(&mut tx).await?;
        sqlx::query(UPSERT_SKU)
            .bind(req.sku_id)
            .bind(req.display_name)
            .bind(version)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        for stmt in [sql::DELETE_PATCHES, sql::DELETE_EMBEDDINGS] {
            sqlx::query(stmt).bind(req.sku_id).execute(&mut *tx).await?;
        }
        insert_patches(&mut tx, req.sku_id, 0, req.patches).await?;
        Self::finish_write(tx, req.sku_id, version, req.embedding.as_ref(), now).await
    }

    async fn add_patches(&self, req: &AddPatches<'_>, now: i64) -> Result<SkuRecord, StoreError> {
        let mut tx = self.write_tx().await?;
        let row = sqlx::query(sql::APPEND_STATE)
            .bind(req.sku_id)
            .fetch_optional(&mut *tx)
            .await?
            .ok_or_else(|| StoreError::NotFound(req.sku_id.to_owned()))?;
        let current: i64 = row.try_get("patches_version")?;
        let next_seq: i64 = row.try_get("next_seq")?;
        check_append(req, current, row.try_get("n")?)?;
        let version = if req.patches.is_empty() {
            // Same patch set: the version and any current embeddings stay valid.
            current
        } else {
            let version = next_version(&mut tx).await?;
            sqlx::query(sql::SET_VERSION)
                .bind(req.sku_id)
                .bind(version)
                .bind(now)
                .execute(&mut *tx)
                .await?;
            // Embeddings of the old patch set can never be current again.
            sqlx::query(sql::DELETE_EMBEDDINGS)
                .bind(req.sku_id)
                .execute(&mut *tx)
                .await?;
            insert_patches(&mut tx, req.sku_id, next_seq, req.patches).await?;
            version
        };
        Self::finish_write(tx, req.sku_id, version, req.embedding.as_ref(), now).await
    }

    async fn restore_sku(&self, req: &RestoreSku<'_>) -> Result<Restored, StoreError> {
        // BEGIN IMMEDIATE holds the write lock from here: nothing can create the id in between.
        let mut tx = self.write_tx().await?;
        let exists = sqlx::query_scalar::<_, i64>(sql::VERSION_OF)
            .bind(req.sku_id)
            .fetch_optional(&mut *tx)
            .await?
            .is_some();
        let stmt = match (exists, req.on_existing) {
            (false, _) => RESTORE_INSERT,
            (true, OnExisting::Refuse) => return Err(exists_conflict(req.sku_id)),
            (true, OnExisting::Skip) => return Ok(Restored::Skipped),
            (true, OnExisting::Replace) => RESTORE_UPDATE,
        };
        let version = next_version(&mut tx).await?;
        sqlx::query(stmt)
            .bind(req.sku_id)
            .bind(req.display_name)
            .bind(version)
            .bind(req.created_at_ms)
            .bind(req.updated_at_ms)
            .execute(&mut *tx)
            .await?;
        if exists {
            for stmt in [sql::DELETE_PATCHES, sql::DELETE_EMBEDDINGS] {
                sqlx::query(stmt).bind(req.sku_id).execute(&mut *tx).await?;
            }
        }
        insert_patches(&mut tx, req.sku_id, 0, req.patches).await?;
        let record = Self::finish_write(tx, req.sku_id, version, None, req.updated_at_ms).await?;
        Ok(if exists {
            Restored::Replaced(record)
        } else {
            Restored::Created(record)
        })
    }

    async fn get_sku(&self, sku_id: &str) -> Result<Option<SkuRecord>, StoreError> {
        let mut conn = self.reader.acquire().await?;
        Ok(fetch_record(&mut conn, sku_id).await?)
    }

    async fn list_skus(
        &self,
        after: Option<&str>,
        fetch: i64,
    ) -> Result<Vec<SkuRecord>, StoreError> {
        // Two statements rather than `$1 IS NULL OR ...`, so both seek the primary-key index.
        let rows = match after {
            Some(after) => {
                sqlx::query(sql::LIST_AFTER)
                    .bind(after)
                    .bind(fetch)
                    .fetch_all(&self.reader)
                    .await?
            }
            None => {
                sqlx::query(sql::LIST_FIRST)
                    .bind(fetch)
                    .fetch_all(&self.reader)
                    .await?
            }
        };
        Ok(rows
            .iter()
            .map(record_from_row)
            .collect::<Result<Vec<_>, _>>()?)
    }

    async fn delete_sku(&self, sku_id: &str) -> Result<bool, StoreError> {
        let mut tx = self.write_tx().await?;
        let deleted = sqlx::query(sql::DELETE_SKU)
            .bind(sku_id)
            .execute(&mut *tx)
            .await?
            .rows_affected()
            > 0;
        tx.commit().await?;
        Ok(deleted)
    }

    async fn get_patches(&self, sku_id: &str) -> Result<Option<VersionedPatches>, StoreError> {
        let rows = sqlx::query_as::<_, (i64, Option<Vec<u8>>)>(sql::PATCHES_OF)
            .bind(sku_id)
            .fetch_all(&self.reader)
            .await?;
        Ok(rows
            .first()
            .map(|(v, _)| (*v, rows.iter().filter_map(|(_, d)| d.clone()).collect())))
    }

    async fn put_embedding(
        &self,
        sku_id: &str,
        version: i64,
        emb: &Embedding,
        now: i64,
    ) -> Result<bool, StoreError> {
        let mut tx = self.write_tx().await?;
        let current = sqlx::query_scalar::<_, i64>(sql::VERSION_OF)
            .bind(sku_id)
            .fetch_optional(&mut *tx)
            .await?;
        if current != Some(version) {
            return Ok(false);
        }
        upsert_embedding(&mut tx, sku_id, version, emb, now).await?;
        tx.commit().await?;
        Ok(true)
    }

    async fn current_versions(&self, sku_ids: &[&str]) -> Result<HashMap<String, i64>, StoreError> {
        Ok(sqlx::query_as::<_, (String, i64)>(
            "SELECT sku_id, patches_version FROM skus
             WHERE sku_id IN (SELECT value FROM json_each($1))",
        )
        .bind(ids_json(sku_ids)?)
        .fetch_all(&self.reader)
        .await?
        .into_iter()
        .collect())
    }

    async fn current_embeddings(
        &self,
        sku_ids: &[&str],
        model_id: &str,
    ) -> Result<Vec<(String, i64, Vec<u8>)>, StoreError> {
        Ok(sqlx::query_as::<_, (String, i64, Vec<u8>)>(
            "SELECT e.sku_id, e.patches_version, e.data FROM embeddings e
             JOIN skus s ON s.sku_id = e.sku_id AND s.patches_version = e.patches_version
             WHERE e.model_id = $2 AND e.sku_id IN (SELECT value FROM json_each($1))",
        )
        .bind(ids_json(sku_ids)?)
        .bind(model_id)
        .fetch_all(&self.reader)
        .await?)
    }

    async fn skus_missing_embedding(
        &self,
        model_id: &str,
        limit: i64,
    ) -> Result<Vec<String>, StoreError> {
        Ok(sqlx::query_scalar::<_, String>(sql::MISSING_EMBEDDING)
            .bind(model_id)
            .bind(limit)
            .fetch_all(&self.reader)
            .await?)
    }

    async fn count_skus(&self) -> Result<i64, StoreError> {
        Ok(sqlx::query_scalar(sql::COUNT_SKUS)
            .fetch_one(&self.reader)
            .await?)
    }

    async fn claim_embedding(&self, claim: &Claim<'_>, now: i64) -> Result<bool, StoreError> {
        let mut tx = self.write_tx().await?;
        let won = sqlx::query(sql::CLAIM)
            .bind(claim.sku_id)
            .bind(claim.model_id)
            .bind(claim.patches_version)
            .bind(now)
            .bind(claim_cutoff(claim, now))
            .execute(&mut *tx)
            .await?
            .rows_affected()
            == 1;
        tx.commit().await?;
        Ok(won)
    }

    async fn ping(&self) -> Result<(), StoreError> {
        sqlx::query(sql::PING).execute(&self.reader).await?;
        Ok(())
    }

    async fn close(&self) {
        self.reader.close().await;
        self.writer.close().await;
    }
}

/// SQLite has no arrays: an id list travels as one JSON text, expanded by `json_each`.
fn ids_json(sku_ids: &[&str]) -> Result<String, StoreError> {
    serde_json::to_string(sku_ids)
        .map_err(|e| StoreError::Database(sqlx::Error::Encode(Box::new(e))))
}

/// Takes the next globally unique patches_version (never reused, even after a delete).
async fn next_version(conn: &mut SqliteConnection) -> Result<i64, sqlx::Error> {
    sqlx::query_scalar("UPDATE version_seq SET last = last + 1 WHERE id = 0 RETURNING last")
        .fetch_one(conn)
        .await
}

super::dialect_helpers!(SqliteConnection, SqliteRow);
