//! The fleet backend: one PostgreSQL database shared by any number of replicas.
//!
//! Concurrency (READ COMMITTED, the default): a write locks its SKU's row first (the upsert of
//! RegisterSku, `SELECT ... FOR UPDATE` in AddPatches) and draws its new patches_version only
//! then, so writers of one SKU from any replicas run one after the other, each sees the committed
//! result of the previous, and the SKU's versions grow in commit order. AddPatches then
//! compares the version it was given with the one it locked: a writer that lost the race gets
//! Conflict (ABORTED to the client), never a lost update. put_embedding holds a share lock on the
//! row while it checks the version, so a concurrent patch change waits for it (and then deletes
//! the embedding it stored) rather than racing it.

use std::collections::HashMap;
use std::str::FromStr;

use sqlx::postgres::{PgConnectOptions, PgConnection, PgPoolOptions, PgRow};
use sqlx::{PgPool, Row};

use super::{
    check_append, claim_cutoff, exists_conflict, sql, AddPatches, Backend, Claim, Embedding,
    OnExisting, RegisterSku, RestoreSku, Restored, SkuRecord, StoreConfig, StoreError,
    VersionedPatches, ACQUIRE_TIMEOUT,
};

pub(crate) struct PgBackend {
    pool: PgPool,
}

/// Create, or (keeping created_at) rename and move to a new version, drawn inside the statement:
/// in the update branch, after the row lock is held.
const REGISTER_SKU: &str =
    "INSERT INTO skus (sku_id, display_name, patches_version, created_at_ms, updated_at_ms)
     VALUES ($1, $2, nextval('patches_version_seq'), $3, $3)
     ON CONFLICT (sku_id) DO UPDATE SET display_name = excluded.display_name,
       patches_version = nextval('patches_version_seq'), updated_at_ms = excluded.updated_at_ms
     RETURNING patches_version";
/// A SKU from a backup, with the timestamps it had there; no row if the id exists (a concurrent
/// insert of it is waited for first).
const RESTORE_INSERT: &str =
    "INSERT INTO skus (sku_id, display_name, patches_version, created_at_ms, updated_at_ms)
     VALUES ($1, $2, nextval('patches_version_seq'), $3, $4)
     ON CONFLICT (sku_id) DO NOTHING RETURNING patches_version";
/// Overwrites an existing SKU; the version is drawn once the row lock is held, as in REGISTER_SKU.
const RESTORE_UPDATE: &str = "UPDATE skus SET display_name = $2,
       patches_version = nextval('patches_version_seq'), created_at_ms = $3, updated_at_ms = $4
     WHERE sku_id = $1 RETURNING patches_version";
const LOCK_FOR_UPDATE: &str = "SELECT patches_version FROM skus WHERE sku_id = $1 FOR UPDATE";
const LOCK_FOR_SHARE: &str = "SELECT patches_version FROM skus WHERE sku_id = $1 FOR SHARE";

impl PgBackend {
    pub(crate) async fn open(cfg: &StoreConfig) -> Result<Self, StoreError> {
        let options =
            PgConnectOptions::from_str(&cfg.url).map_err(|e| StoreError::Url(e.to_string()))?;
        let pool = PgPoolOptions::new()
            .max_connections(cfg.max_connections.max(1) + 1)
            // A call waits this long for a connection, then fails as Unavailable: while the
            // database is down, clients get an answer rather than a hang.
            .acquire_timeout(ACQUIRE_TIMEOUT)
            .connect_with(options)
            .await?;
        // sqlx holds a PostgreSQL advisory lock while it migrates: replicas starting together
        // apply each migration once, the others wait and then find nothing pending.
        sqlx::migrate!("./migrations/postgres").run(&pool).await?;
        Ok(Self { pool })
    }

    async fn finish_write(
        mut tx: sqlx::Transaction<'static, sqlx::Postgres>,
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

impl Backend for PgBackend {
    async fn register_sku(&self, req: &RegisterSku<'_>, now: i64) -> Result<SkuRecord, StoreError> {
        let mut tx = self.pool.begin().await?;
        // The upsert takes the row lock (waiting for a concurrent writer of this SKU to commit)
        // and only then draws the version: versions of one SKU grow in commit order.
        let version: i64 = sqlx::query_scalar(REGISTER_SKU)
            .bind(req.sku_id)
            .bind(req.display_name)
            .bind(now)
            .fetch_one(&mut *tx)
            .await?;
        for stmt in [sql::DELETE_PATCHES, sql::DELETE_EMBEDDINGS] {
            sqlx::query(stmt).bind(req.sku_id).execute(&mut *tx).await?;
        }
        insert_patches(&mut tx, req.sku_id, 0, req.patches).await?;
        Self::finish_write(tx, req.sku_id, version, req.embedding.as_ref(), now).await
    }

    async fn add_patches(&self, req: &AddPatches<'_>, now: i64) -> Result<SkuRecord, StoreError> {
        let mut tx = self.pool.begin().await?;
        // Lock first, then read the state: the counts below are those of the latest commit.
        sqlx::query(LOCK_FOR_UPDATE)
            .bind(req.sku_id)
            .fetch_optional(&mut *tx)
            .await?
            .ok_or_else(|| StoreError::NotFound(req.sku_id.to_owned()))?;
        let row = sqlx::query(sql::APPEND_STATE)
            .bind(req.sku_id)
            .fetch_optional(&mut *tx)
            .await?
            .ok_or_else(|| StoreError::NotFound(req.sku_id.to_owned()))?;
        let current: i64 = row.try_get("patches_version")?;
        let next_seq: i64 = row.try_get("next_seq")?;
        check_append(req, current, row.try_get("n")?)?;
        let version = if req.patches.is_empty() {
            current
        } else {
            let version = next_version(&mut tx).await?;
            sqlx::query(sql::SET_VERSION)
                .bind(req.sku_id)
                .bind(version)
                .bind(now)
                .execute(&mut *tx)
                .await?;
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
        let mut tx = self.pool.begin().await?;
        let inserted: Option<i64> = sqlx::query_scalar(RESTORE_INSERT)
            .bind(req.sku_id)
            .bind(req.display_name)
            .bind(req.created_at_ms)
            .bind(req.updated_at_ms)
            .fetch_optional(&mut *tx)
            .await?;
        let version = match (inserted, req.on_existing) {
            (Some(version), _) => version,
            (None, OnExisting::Refuse) => return Err(exists_conflict(req.sku_id)),
            (None, OnExisting::Skip) => return Ok(Restored::Skipped),
            (None, OnExisting::Replace) => {
                let version: Option<i64> = sqlx::query_scalar(RESTORE_UPDATE)
                    .bind(req.sku_id)
                    .bind(req.display_name)
                    .bind(req.created_at_ms)
                    .bind(req.updated_at_ms)
                    .fetch_optional(&mut *tx)
                    .await?;
                version.ok_or_else(|| {
                    StoreError::Conflict(format!(
                        "SKU {} was deleted while it was being replaced; run the import again",
                        req.sku_id
                    ))
                })?
            }
        };
        if inserted.is_none() {
            for stmt in [sql::DELETE_PATCHES, sql::DELETE_EMBEDDINGS] {
                sqlx::query(stmt).bind(req.sku_id).execute(&mut *tx).await?;
            }
        }
        insert_patches(&mut tx, req.sku_id, 0, req.patches).await?;
        let record = Self::finish_write(tx, req.sku_id, version, None, req.updated_at_ms).await?;
        Ok(if inserted.is_some() {
            Restored::Created(record)
        } else {
            Restored::Replaced(record)
        })
    }

    async fn get_sku(&self, sku_id: &str) -> Result<Option<SkuRecord>, StoreError> {
        let mut conn = self.pool.acquire().await?;
        Ok(fetch_record(&mut conn, sku_id).await?)
    }

    async fn list_skus(
        &self,
        after: Option<&str>,
        fetch: i64,
    ) -> Result<Vec<SkuRecord>, StoreError> {
        let rows = match after {
            Some(after) => {
                sqlx::query(sql::LIST_AFTER)
                    .bind(after)
                    .bind(fetch)
                    .fetch_all(&self.pool)
                    .await?
            }
            None => {
                sqlx::query(sql::LIST_FIRST)
                    .bind(fetch)
                    .fetch_all(&self.pool)
                    .await?
            }
        };
        Ok(rows
            .iter()
            .map(record_from_row)
            .collect::<Result<Vec<_>, _>>()?)
    }

    async fn delete_sku(&self, sku_id: &str) -> Result<bool, StoreError> {
        Ok(sqlx::query(sql::DELETE_SKU)
            .bind(sku_id)
            .execute(&self.pool)
            .await?
            .rows_affected()
            > 0)
    }

    async fn get_patches(&self, sku_id: &str) -> Result<Option<VersionedPatches>, StoreError> {
        let rows = sqlx::query_as::<_, (i64, Option<Vec<u8>>)>(sql::PATCHES_OF)
            .bind(sku_id)
            .fetch_all(&self.pool)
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
        let mut tx = self.pool.begin().await?;
        let current = sqlx::query_scalar::<_, i64>(LOCK_FOR_SHARE)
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
            "SELECT sku_id, patches_version FROM skus WHERE sku_id = ANY($1)",
        )
        .bind(sku_ids)
        .fetch_all(&self.pool)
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
             WHERE e.model_id = $2 AND e.sku_id = ANY($1)",
        )
        .bind(sku_ids)
        .bind(model_id)
        .fetch_all(&self.pool)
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
            .fetch_all(&self.pool)
            .await?)
    }

    async fn count_skus(&self) -> Result<i64, StoreError> {
        Ok(sqlx::query_scalar(sql::COUNT_SKUS)
            .fetch_one(&self.pool)
            .await?)
    }

    async fn claim_embedding(&self, claim: &Claim<'_>, now: i64) -> Result<bool, StoreError> {
        // One statement: the upsert's row lock makes exactly one concurrent claimer win.
        Ok(sqlx::query(sql::CLAIM)
            .bind(claim.sku_id)
            .bind(claim.model_id)
            .bind(claim.patches_version)
            .bind(now)
            .bind(claim_cutoff(claim, now))
            .execute(&self.pool)
            .await?
            .rows_affected()
            == 1)
    }

    async fn ping(&self) -> Result<(), StoreError> {
        sqlx::query(sql::PING).execute(&self.pool).await?;
        Ok(())
    }

    async fn close(&self) {
        self.pool.close().await;
    }
}

/// A fresh, fleet-wide unique patches_version. Sequences are not transactional: a rolled-back
/// write leaves a gap, which is harmless (versions need only be unique and increasing).
async fn next_version(conn: &mut PgConnection) -> Result<i64, sqlx::Error> {
    sqlx::query_scalar("SELECT nextval('patches_version_seq')")
        .fetch_one(conn)
        .await
}

super::dialect_helpers!(PgConnection, PgRow);
