//! Backup and restore of the SKU registry (`skupatch registry ...`, docs/RELIABILITY.md):
//!
//! * **export / import**: every SKU with its display name, timestamps and the original encoded
//!   bytes of its patches, in a versioned, checksummed file ([`format`]) that either backend
//!   writes and either reads. Embeddings are not exported: they are a cache keyed by model id,
//!   which a server recomputes from the patches (backfill at start, or on first use).
//! * **backup**: a consistent copy of a live SQLite file ([`snapshot`]).
//!
//! Both directions stream one SKU at a time: memory holds one page of SKU records and one SKU's
//! patches, whatever the size of the registry. File I/O is blocking, inside async code: these run
//! on the command's own runtime, where nothing else waits for the thread.

mod cli;
pub mod format;
mod snapshot;

use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom};
use std::path::{Path, PathBuf};

pub use cli::{run, RegistryArgs, RegistryCommand};
pub use format::{FormatError, Header, SkuEntry, SkuMeta, Totals, FORMAT_VERSION};
pub use snapshot::{backup_sqlite, existing_sqlite_file, SnapshotSummary};

use super::{BackendKind, OnExisting, RestoreSku, Restored, SkuRecord, Store, StoreError};
use crate::api::validate;

/// SKU records listed per page while exporting.
const PAGE: u32 = 100;
/// Re-reads of one SKU whose version keeps moving between reading its record and its patches.
const MAX_REREADS: usize = 20;
/// Ids named in the refusal of an import whose SKUs already exist.
const EXAMPLES: usize = 5;

#[derive(Debug, thiserror::Error)]
pub enum BackupError {
    // No #[source]s: each message already says everything, and anyhow would print it twice.
    #[error("{}: {problem}", path.display())]
    File { path: PathBuf, problem: FormatError },
    #[error("{}: {problem}", path.display())]
    Io {
        path: PathBuf,
        problem: std::io::Error,
    },
    #[error("registry: {0}")]
    Store(StoreError),
    #[error("{}: SKU #{index} {sku_id:?} cannot be registered: {reason}", path.display())]
    InvalidSku {
        path: PathBuf,
        index: u64,
        sku_id: String,
        reason: String,
    },
    #[error(
        "{count} of the file's SKUs already exist in the registry ({examples}); nothing was \
         imported. Give --skip-existing to keep the registry's versions of them, or --replace to \
         overwrite them with the file's"
    )]
    AlreadyExist { count: u64, examples: String },
    #[error(
        "the import stopped after {done} of {total} SKUs: {cause}. Every SKU it wrote is complete \
         (each is one transaction); run the same import again with --skip-existing (or --replace) \
         to finish it"
    )]
    Interrupted {
        done: u64,
        total: u64,
        cause: Box<BackupError>,
    },
    /// Cannot be done as asked (the message says why and what to do instead).
    #[error("{0}")]
    Refused(String),
}

impl From<StoreError> for BackupError {
    fn from(e: StoreError) -> Self {
        Self::Store(e)
    }
}

impl BackupError {
    fn io(path: &Path) -> impl FnOnce(std::io::Error) -> Self + '_ {
        |problem| Self::Io {
            path: path.to_path_buf(),
            problem,
        }
    }

    fn file(path: &Path) -> impl FnOnce(FormatError) -> Self + '_ {
        |problem| Self::File {
            path: path.to_path_buf(),
            problem,
        }
    }
}

/// How far a long export or import has come, for an operator watching it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Progress {
    Exported(u64),
    /// Pass 1 of an import: SKUs read, checked and looked up in the registry.
    Checked(u64),
    /// Pass 2: SKUs written, of the file's total.
    Imported {
        done: u64,
        total: u64,
    },
}

#[derive(Debug, Clone)]
pub struct ExportSummary {
    pub totals: Totals,
    pub file_bytes: u64,
    pub sha256: String,
    /// SKUs listed but deleted before their patches were read (a live registry).
    pub vanished: u64,
}

/// Writes every SKU of `store` to `path`: first to `path.partial`, renamed once complete and on
/// disk, so `path` is never a half-written file. Each SKU is as it was at one moment; a registry
/// written to meanwhile is not one snapshot as a whole (for that on SQLite: [`backup_sqlite`]).
pub async fn export(
    store: &Store,
    path: &Path,
    progress: &mut dyn FnMut(Progress),
) -> Result<ExportSummary, BackupError> {
    let partial = partial_path(path);
    let result = export_to(store, &partial, progress).await;
    match result {
        Ok(summary) => {
            persist(&partial, path)?;
            Ok(summary)
        }
        Err(e) => {
            std::fs::remove_file(&partial).ok();
            Err(e)
        }
    }
}

async fn export_to(
    store: &Store,
    path: &Path,
    progress: &mut dyn FnMut(Progress),
) -> Result<ExportSummary, BackupError> {
    let file = File::create(path).map_err(BackupError::io(path))?;
    let header = Header {
        format_version: FORMAT_VERSION,
        created_at: prost_types::Timestamp::from(std::time::SystemTime::now()).to_string(),
        created_at_ms: super::now_ms(),
        skupatch_version: env!("CARGO_PKG_VERSION").into(),
        source: match store.kind() {
            BackendKind::Sqlite => "sqlite",
            BackendKind::Postgres => "postgres",
        }
        .into(),
    };
    let mut writer = format::Writer::new(BufWriter::with_capacity(1 << 20, file), &header)
        .map_err(BackupError::io(path))?;
    let mut after: Option<String> = None;
    let mut vanished = 0;
    let mut exported = 0;
    loop {
        let (page, more) = store.list_skus(after.as_deref(), PAGE).await?;
        for record in page {
            after = Some(record.sku_id.clone());
            match read_consistent(store, record).await? {
                Some(entry) => {
                    writer.write_sku(&entry).map_err(BackupError::io(path))?;
                    exported += 1;
                    progress(Progress::Exported(exported));
                }
                None => vanished += 1,
            }
        }
        if !more {
            break;
        }
    }
    let (out, totals, sha) = writer.finish().map_err(BackupError::io(path))?;
    let file = out
        .into_inner()
        .map_err(|e| BackupError::io(path)(e.into_error()))?;
    let file_bytes = file.metadata().map_err(BackupError::io(path))?.len();
    Ok(ExportSummary {
        totals,
        file_bytes,
        sha256: hex::encode(sha),
        vanished,
    })
}

/// The SKU's record and patches as of one moment: reads again while a write moves its version
/// between the two reads. None if it was deleted meanwhile.
async fn read_consistent(
    store: &Store,
    mut record: SkuRecord,
) -> Result<Option<SkuEntry>, StoreError> {
    for _ in 0..MAX_REREADS {
        let Some((version, patches)) = store.get_patches(&record.sku_id).await? else {
            return Ok(None);
        };
        if version == record.patches_version {
            return Ok(Some(SkuEntry {
                meta: SkuMeta {
                    patches: u32::try_from(patches.len()).unwrap_or(u32::MAX),
                    sku_id: record.sku_id,
                    display_name: record.display_name,
                    created_at_ms: record.created_at_ms,
                    updated_at_ms: record.updated_at_ms,
                },
                patches,
            }));
        }
        match store.get_sku(&record.sku_id).await? {
            Some(newer) => record = newer,
            None => return Ok(None),
        }
    }
    Err(StoreError::Conflict(format!(
        "SKU {} changed on each of {MAX_REREADS} reads; export again once its writes calm down",
        record.sku_id
    )))
}

/// A file read in full and found sound (pass 1 of an import, or `registry verify`).
#[derive(Debug, Clone)]
pub struct Verified {
    pub header: Header,
    pub totals: Totals,
    pub sha256: String,
    /// SKUs of the file that already exist in the registry it was checked against.
    pub existing: u64,
    /// The first few of them.
    pub existing_examples: Vec<String>,
}

/// Reads `path` in full: structure, checksum, and every SKU valid for the service (id, display
/// name, 1-32 PNG or JPEG patches). Nothing is written anywhere.
pub async fn verify(path: &Path) -> Result<Verified, BackupError> {
    let mut file = File::open(path).map_err(BackupError::io(path))?;
    check_file(&mut file, path, None, &mut |_| {}).await
}

async fn check_file(
    file: &mut File,
    path: &Path,
    against: Option<&Store>,
    progress: &mut dyn FnMut(Progress),
) -> Result<Verified, BackupError> {
    let mut reader = format::Reader::new(&mut *file).map_err(BackupError::file(path))?;
    let mut existing = 0;
    let mut existing_examples = Vec::new();
    while let Some(entry) = reader.next_sku().map_err(BackupError::file(path))? {
        let index = reader.totals().sku_count;
        check_entry(&entry).map_err(|reason| BackupError::InvalidSku {
            path: path.to_path_buf(),
            index,
            sku_id: entry.meta.sku_id.clone(),
            reason,
        })?;
        if let Some(store) = against {
            if store.get_sku(&entry.meta.sku_id).await?.is_some() {
                existing += 1;
                if existing_examples.len() < EXAMPLES {
                    existing_examples.push(entry.meta.sku_id);
                }
            }
        }
        progress(Progress::Checked(index));
    }
    Ok(Verified {
        header: reader.header().clone(),
        totals: reader.totals(),
        sha256: reader.sha256().map(hex::encode).unwrap_or_default(),
        existing,
        existing_examples,
    })
}

/// The rules RegisterSku applies, so an import never writes a SKU the service would have refused.
fn check_entry(entry: &SkuEntry) -> Result<(), String> {
    validate::sku_id("sku_id", &entry.meta.sku_id).map_err(|e| e.to_string())?;
    validate::display_name(&entry.meta.display_name).map_err(|e| e.to_string())?;
    validate::patch_count("patches", entry.patches.len(), 1).map_err(|e| e.to_string())?;
    match entry
        .patches
        .iter()
        .position(|p| crate::imageio::sniff(p).is_none())
    {
        Some(i) => Err(format!("patch {} is not a PNG or JPEG image", i + 1)),
        None => Ok(()),
    }
}

#[derive(Debug, Clone, Copy, Default)]
pub struct ImportOptions {
    pub on_existing: OnExisting,
}

#[derive(Debug, Clone)]
pub struct ImportSummary {
    pub verified: Verified,
    pub created: u64,
    pub replaced: u64,
    pub skipped: u64,
}

/// Restores `path` into `store` in two passes over the file. Pass 1 reads it all (checksum,
/// structure, every SKU valid) and looks each id up in the registry: a damaged or truncated file,
/// or (under [`OnExisting::Refuse`]) any id that exists, fails here with nothing written. Pass 2
/// writes each SKU in its own transaction ([`Store::restore_sku`]): atomic per SKU, not for the
/// whole file, so an import never holds SQLite's single write lock (or a PostgreSQL transaction)
/// for the length of a large registry while servers use it. With the file already checked, what
/// can stop pass 2 is the database; the same import with --skip-existing then finishes it.
pub async fn import(
    store: &Store,
    path: &Path,
    options: ImportOptions,
    progress: &mut dyn FnMut(Progress),
) -> Result<ImportSummary, BackupError> {
    let mut file = File::open(path).map_err(BackupError::io(path))?;
    let verified = check_file(&mut file, path, Some(store), progress).await?;
    if options.on_existing == OnExisting::Refuse && verified.existing > 0 {
        return Err(BackupError::AlreadyExist {
            count: verified.existing,
            examples: verified.existing_examples.join(", "),
        });
    }
    let total = verified.totals.sku_count;
    let mut summary = ImportSummary {
        verified,
        created: 0,
        replaced: 0,
        skipped: 0,
    };
    let interrupted = |done, cause: BackupError| BackupError::Interrupted {
        done,
        total,
        cause: Box::new(cause),
    };
    file.seek(SeekFrom::Start(0))
        .map_err(BackupError::io(path))?;
    let mut reader = format::Reader::new(&mut file).map_err(BackupError::file(path))?;
    let mut done = 0;
    loop {
        // The file is read again, and checked again: it could have been changed since pass 1.
        let entry = match reader.next_sku() {
            Ok(Some(entry)) => entry,
            Ok(None) => break,
            Err(e) => return Err(interrupted(done, BackupError::file(path)(e))),
        };
        let restored = store
            .restore_sku(RestoreSku {
                sku_id: &entry.meta.sku_id,
                display_name: &entry.meta.display_name,
                patches: &entry.patches,
                created_at_ms: entry.meta.created_at_ms,
                updated_at_ms: entry.meta.updated_at_ms,
                on_existing: options.on_existing,
            })
            .await
            .map_err(|e| interrupted(done, e.into()))?;
        match restored {
            Restored::Created(_) => summary.created += 1,
            Restored::Replaced(_) => summary.replaced += 1,
            Restored::Skipped => summary.skipped += 1,
        }
        done += 1;
        progress(Progress::Imported { done, total });
    }
    Ok(summary)
}

/// `path` with `.partial` appended: where a file is written before it gets its name.
fn partial_path(path: &Path) -> PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(".partial");
    PathBuf::from(name)
}

/// Makes the finished `partial` durable under its final name (the file, then the rename).
fn persist(partial: &Path, path: &Path) -> Result<(), BackupError> {
    File::open(partial)
        .and_then(|f| f.sync_all())
        .map_err(BackupError::io(partial))?;
    std::fs::rename(partial, path).map_err(BackupError::io(path))?;
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(BackupError::io(dir))
}
