//! Online backup of a live SQLite registry: `VACUUM INTO` writes a consistent copy from one read
//! transaction (under WAL the server's writes go on meanwhile and nothing waits for the copy), and
//! the copy is checked before it gets its name.

use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Duration;

use sqlx::sqlite::SqliteConnectOptions;
use sqlx::{ConnectOptions, Connection};

use super::{partial_path, persist, BackupError};
use crate::store::{BackendKind, StoreError};

/// How long the copy waits for a lock held by another process (a writer's checkpoint) before failing.
const BUSY_TIMEOUT: Duration = Duration::from_secs(30);

/// What a backup holds, read back from the copy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SnapshotSummary {
    pub skus: u64,
    pub patches: u64,
    pub file_bytes: u64,
}

/// The file of a SQLite registry URL, which must exist: a backup or export of a mistyped path
/// must fail, not create an empty registry and copy that.
pub fn existing_sqlite_file(url: &str) -> Result<PathBuf, BackupError> {
    let options = SqliteConnectOptions::from_str(url).map_err(StoreError::Database)?;
    let file = options.get_filename().to_path_buf();
    if file.is_file() {
        Ok(file)
    } else {
        Err(BackupError::Refused(format!(
            "there is no registry at {}: the file does not exist (check --database or \
             SKUPATCH_DATABASE)",
            file.display()
        )))
    }
}

/// Copies the SQLite registry at `url` to the new file `out`, consistent as of one moment while the
/// registry stays in use, and checks the copy (`PRAGMA integrity_check`, foreign keys) before it is
/// renamed to `out`. Never overwrites `out`; refuses PostgreSQL.
pub async fn backup_sqlite(url: &str, out: &Path) -> Result<SnapshotSummary, BackupError> {
    if BackendKind::of_url(url) == BackendKind::Postgres {
        return Err(BackupError::Refused(
            "`registry backup` copies a SQLite file; for PostgreSQL use pg_dump (a consistent \
             snapshot of the whole database) or `skupatch registry export FILE` (portable to \
             either backend)"
                .into(),
        ));
    }
    let source = existing_sqlite_file(url)?;
    if out.exists() {
        return Err(BackupError::Refused(format!(
            "{} already exists; a backup never overwrites a file, give a new name",
            out.display()
        )));
    }
    let partial = partial_path(out);
    // Left by a backup that was killed; nothing else has this name.
    remove_if_present(&partial)?;
    let partial_str = partial.to_str().ok_or_else(|| {
        BackupError::Refused(format!("{}: the path is not UTF-8", partial.display()))
    })?;

    // Read-write (never created): a read-only connection cannot open a WAL database whose -shm file
    // is missing. VACUUM INTO writes only the new file.
    let options = SqliteConnectOptions::from_str(url)
        .map_err(StoreError::Database)?
        .create_if_missing(false)
        .read_only(false)
        .busy_timeout(BUSY_TIMEOUT)
        .disable_statement_logging();
    let mut conn = options.connect().await.map_err(StoreError::Database)?;
    let is_registry: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM sqlite_master WHERE type = 'table' AND name = 'skus'",
    )
    .fetch_one(&mut conn)
    .await
    .map_err(StoreError::Database)?;
    if is_registry == 0 {
        return Err(BackupError::Refused(format!(
            "{} is not a skupatch registry (it has no skus table)",
            source.display()
        )));
    }
    let copied = sqlx::query("VACUUM INTO $1")
        .bind(partial_str)
        .execute(&mut conn)
        .await;
    conn.close().await.ok();
    if let Err(e) = copied {
        remove_if_present(&partial)?;
        return Err(StoreError::Database(e).into());
    }
    match check_copy(&partial).await {
        Ok(summary) => {
            persist(&partial, out)?;
            Ok(summary)
        }
        Err(e) => {
            remove_if_present(&partial)?;
            Err(e)
        }
    }
}

/// `PRAGMA integrity_check` and `foreign_key_check` of the copy, and what it holds.
async fn check_copy(path: &Path) -> Result<SnapshotSummary, BackupError> {
    let mut conn = SqliteConnectOptions::new()
        .filename(path)
        .read_only(true)
        .disable_statement_logging()
        .connect()
        .await
        .map_err(StoreError::Database)?;
    let result = async {
        let integrity: Vec<String> = sqlx::query_scalar("PRAGMA integrity_check")
            .fetch_all(&mut conn)
            .await?;
        let fk_violations = sqlx::query("PRAGMA foreign_key_check")
            .fetch_all(&mut conn)
            .await?
            .len();
        let skus: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM skus")
            .fetch_one(&mut conn)
            .await?;
        let patches: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM patches")
            .fetch_one(&mut conn)
            .await?;
        Ok::<_, sqlx::Error>((integrity, fk_violations, skus, patches))
    }
    .await;
    conn.close().await.ok();
    let (integrity, fk_violations, skus, patches) = result.map_err(StoreError::Database)?;
    if integrity != ["ok"] || fk_violations > 0 {
        return Err(BackupError::Refused(format!(
            "the copy failed its check (integrity_check: {}; {fk_violations} foreign-key \
             violations) and was removed; the registry itself was only read",
            integrity.join("; ")
        )));
    }
    let file_bytes = std::fs::metadata(path)
        .map_err(|problem| BackupError::Io {
            path: path.to_path_buf(),
            problem,
        })?
        .len();
    Ok(SnapshotSummary {
        skus: u64::try_from(skus).unwrap_or(0),
        patches: u64::try_from(patches).unwrap_or(0),
        file_bytes,
    })
}

fn remove_if_present(path: &Path) -> Result<(), BackupError> {
    match std::fs::remove_file(path) {
        Err(problem) if problem.kind() != std::io::ErrorKind::NotFound => Err(BackupError::Io {
            path: path.to_path_buf(),
            problem,
        }),
        _ => Ok(()),
    }
}
