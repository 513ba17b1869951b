//! `skupatch registry export | import | verify | backup`: flags, progress on stderr, summaries on
//! stdout.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};

use super::{BackupError, ExportSummary, ImportOptions, ImportSummary, Progress, Verified};
use crate::config::DEFAULT_DATABASE;
use crate::store::{BackendKind, OnExisting, Store, StoreConfig};

#[derive(Debug, Clone, clap::Args)]
pub struct RegistryArgs {
    #[command(subcommand)]
    pub command: RegistryCommand,
}

/// The registry database, as `serve` takes it.
#[derive(Debug, Clone, clap::Args)]
pub struct DatabaseArg {
    /// Registry database: a SQLite URL or file path, or `postgres://user:password@host:port/db`.
    #[arg(long, env = "SKUPATCH_DATABASE", default_value = DEFAULT_DATABASE)]
    pub database: String,
}

#[derive(Debug, Clone, clap::Subcommand)]
pub enum RegistryCommand {
    /// Write every SKU with its patches to FILE (checksummed; imports into SQLite or PostgreSQL).
    Export {
        #[command(flatten)]
        db: DatabaseArg,
        file: PathBuf,
    },
    /// Restore the SKUs of an export FILE; the file is checked in full before anything is written.
    Import {
        #[command(flatten)]
        db: DatabaseArg,
        /// SKU ids that exist already keep the registry's version (default: refuse the import).
        #[arg(long, conflicts_with = "replace")]
        skip_existing: bool,
        /// SKU ids that exist already are overwritten with the file's (default: refuse the import).
        #[arg(long)]
        replace: bool,
        file: PathBuf,
    },
    /// Check an export FILE (structure, SHA-256, every SKU) without touching any database.
    Verify { file: PathBuf },
    /// Copy a live SQLite registry to the new file OUT (VACUUM INTO), then integrity-check the copy.
    Backup {
        #[command(flatten)]
        db: DatabaseArg,
        out: PathBuf,
    },
}

/// Runs one `skupatch registry` command to completion.
pub fn run(args: RegistryArgs) -> Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        match args.command {
            RegistryCommand::Export { db, file } => export(&db.database, file).await,
            RegistryCommand::Import {
                db,
                skip_existing,
                replace,
                file,
            } => {
                let on_existing = match (skip_existing, replace) {
                    (true, _) => OnExisting::Skip,
                    (_, true) => OnExisting::Replace,
                    _ => OnExisting::Refuse,
                };
                import(&db.database, file, ImportOptions { on_existing }).await
            }
            RegistryCommand::Verify { file } => {
                let v = super::verify(&file).await?;
                println!("{}: OK, {}", file.display(), describe(&v));
                Ok(())
            }
            RegistryCommand::Backup { db, out } => {
                let t = Instant::now();
                let s = super::backup_sqlite(&db.database, &out).await?;
                println!(
                    "backed up {} to {}: {} SKUs, {} patches, {}, integrity_check ok, {:.1} s",
                    shown(&db.database),
                    out.display(),
                    s.skus,
                    s.patches,
                    mb(s.file_bytes),
                    t.elapsed().as_secs_f64()
                );
                Ok(())
            }
        }
    })
}

async fn open(url: &str) -> Result<Store> {
    Store::open(&StoreConfig {
        url: url.to_owned(),
        max_connections: 2,
        embedding_cache_capacity: 0,
    })
    .await
    .with_context(|| format!("opening the registry {}", shown(url)))
}

/// `url` as printed: without its password.
fn shown(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_owned();
    };
    let (authority, path) = rest.split_at(rest.find('/').unwrap_or(rest.len()));
    match authority.rsplit_once('@') {
        Some((userinfo, host)) => match userinfo.split_once(':') {
            Some((user, _)) => format!("{scheme}://{user}:***@{host}{path}"),
            None => url.to_owned(),
        },
        None => url.to_owned(),
    }
}

async fn export(url: &str, file: PathBuf) -> Result<()> {
    if BackendKind::of_url(url) == BackendKind::Sqlite {
        super::existing_sqlite_file(url)?;
    }
    let store = open(url).await?;
    let t = Instant::now();
    let mut ticker = Ticker::new();
    let result = super::export(&store, &file, &mut |p| ticker.tick(p)).await;
    store.close().await;
    let ExportSummary {
        totals,
        file_bytes,
        sha256,
        vanished,
    } = result?;
    println!(
        "exported {} SKUs ({} patches, {} of images) from {} to {}: {}, sha256 {sha256}, {:.1} s",
        totals.sku_count,
        totals.patch_count,
        mb(totals.patch_bytes),
        shown(url),
        file.display(),
        mb(file_bytes),
        t.elapsed().as_secs_f64()
    );
    if vanished > 0 {
        println!("{vanished} SKUs were deleted while the export ran and are not in the file");
    }
    Ok(())
}

async fn import(url: &str, file: PathBuf, options: ImportOptions) -> Result<()> {
    let store = open(url).await?;
    let t = Instant::now();
    let mut ticker = Ticker::new();
    let result = super::import(&store, &file, options, &mut |p| ticker.tick(p)).await;
    store.close().await;
    let ImportSummary {
        verified,
        created,
        replaced,
        skipped,
    } = match result {
        Ok(summary) => summary,
        // These say themselves how much was written.
        Err(e @ (BackupError::Interrupted { .. } | BackupError::AlreadyExist { .. })) => {
            return Err(e.into())
        }
        Err(e) => anyhow::bail!("{e}. Nothing was imported"),
    };
    println!(
        "imported {} into {}: {created} SKUs created, {replaced} replaced, {skipped} skipped \
         (already there), {:.1} s",
        file.display(),
        shown(url),
        t.elapsed().as_secs_f64()
    );
    println!("  the file: {}", describe(&verified));
    println!(
        "  embeddings are not in the file: a server on this registry computes them from the \
         patches (in the background at start, or on a SKU's first Segment call)"
    );
    Ok(())
}

fn describe(v: &Verified) -> String {
    format!(
        "format {}, exported {} by skupatch {} from {}, {} SKUs, {} patches ({} of images), \
         sha256 {}",
        v.header.format_version,
        v.header.created_at,
        v.header.skupatch_version,
        v.header.source,
        v.totals.sku_count,
        v.totals.patch_count,
        mb(v.totals.patch_bytes),
        v.sha256
    )
}

fn mb(bytes: u64) -> String {
    format!("{:.1} MB", bytes as f64 / 1e6)
}

/// Progress on stderr at most every few seconds: silent for small registries, alive for large ones.
struct Ticker {
    last: Instant,
}

impl Ticker {
    const EVERY: Duration = Duration::from_secs(5);

    fn new() -> Self {
        Self {
            last: Instant::now(),
        }
    }

    fn tick(&mut self, p: Progress) {
        if self.last.elapsed() < Self::EVERY {
            return;
        }
        self.last = Instant::now();
        match p {
            Progress::Exported(n) => eprintln!("exported {n} SKUs ..."),
            Progress::Checked(n) => eprintln!("checked {n} SKUs of the file ..."),
            Progress::Imported { done, total } => eprintln!("imported {done} of {total} SKUs ..."),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::shown;

    #[test]
    fn printed_urls_carry_no_password() {
        assert_eq!(
            shown("postgres://skupatch:s3cr@t@db:5432/reg?sslmode=require"),
            "postgres://skupatch:***@db:5432/reg?sslmode=require"
        );
        for plain in [
            "postgres://skupatch@db/reg",
            "sqlite://skupatch.db?mode=rwc",
            "registry.db",
        ] {
            assert_eq!(shown(plain), plain);
        }
    }
}
