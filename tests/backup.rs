//! Backup and restore of the registry (`skupatch registry ...`): export and import round trips on
//! SQLite and across SQLite -> PostgreSQL -> SQLite, damaged files refused with nothing written, and
//! an online SQLite backup taken while a real server writes, restored and segmented with. The
//! PostgreSQL test needs SKUPATCH_TEST_POSTGRES_URL (see tests/support).

mod support;

#[path = "support/images.rs"]
mod images;
use images::png;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use image::{Rgb, RgbImage};
use skupatch::api::{self, RunningServer};
use skupatch::config::ServeConfig;
use skupatch::proto::segmenter_client::SegmenterClient;
use skupatch::proto::sku_registry_client::SkuRegistryClient;
use skupatch::proto::{RegisterSkuRequest, SegmentRequest};
use skupatch::store::backup::{
    self, format, BackupError, FormatError, Header, ImportOptions, SkuEntry, SkuMeta,
};
use skupatch::store::{AddPatches, OnExisting, RegisterSku, Store, StoreConfig};
use tempfile::TempDir;
use tonic::transport::Channel;

/// Writes of the fast writer in the online backup test: enough to overlap the copy, few enough
/// for the restored server's embedding backfill to take a moment.
const FAST_WRITES: u64 = 120;

fn sqlite_url(path: &Path) -> String {
    format!("sqlite://{}?mode=rwc", path.display())
}

async fn open(url: &str) -> Store {
    Store::open(&StoreConfig {
        url: url.to_owned(),
        max_connections: 2,
        embedding_cache_capacity: 64,
    })
    .await
    .unwrap_or_else(|e| panic!("opening {url}: {e}"))
}

/// A boxed product, checkered in two colours that `hue` shifts; its bytes differ for every
/// (hue, width).
fn product(w: u32, h: u32, hue: u8) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        if (x / 6 + y / 6) % 2 == 0 {
            Rgb([hue, 60, 255 - hue])
        } else {
            Rgb([30, 255 - hue / 2, 90])
        }
    })
}

fn patches(n: usize, hue: u8) -> Vec<Vec<u8>> {
    (0..n)
        .map(|i| png(&product(40 + 8 * i as u32, 40, hue)))
        .collect()
}

/// A 640x480 bin with three items of the product.
fn scene(hue: u8) -> Vec<u8> {
    let mut img = RgbImage::from_pixel(640, 480, Rgb([70, 80, 95]));
    let item = product(120, 90, hue);
    for (x0, y0) in [(40, 50), (300, 80), (150, 300)] {
        image::imageops::overlay(&mut img, &item, x0, y0);
    }
    png(&img)
}

/// Everything an export must carry, SKU by SKU in id order: (id, display name, created, updated,
/// patches).
type Contents = Vec<(String, String, i64, i64, Vec<Vec<u8>>)>;

async fn contents(store: &Store) -> Contents {
    let (records, more) = store.list_skus(None, 1000).await.unwrap();
    assert!(!more);
    let mut out = Vec::new();
    for r in records {
        let (_, patches) = store.get_patches(&r.sku_id).await.unwrap().unwrap();
        out.push((
            r.sku_id,
            r.display_name,
            r.created_at_ms,
            r.updated_at_ms,
            patches,
        ));
    }
    out
}

/// A registry with what a WMS does to one: SKUs of 1-5 patches, an append, a rename by
/// re-registering, a delete, a name outside ASCII. `hue` 200 is the one `scene(200)` shows.
async fn fill(store: &Store) {
    for (i, id) in ["ACME-1", "ACME-2", "can/330ml", "box:7", "Z.9"]
        .iter()
        .enumerate()
    {
        let hue = 200 - 30 * i as u8;
        store
            .register_sku(RegisterSku {
                sku_id: id,
                display_name: &format!("SKU {id}"),
                patches: &patches(i + 1, hue),
                embedding: None,
            })
            .await
            .unwrap();
    }
    let v = store
        .get_sku("ACME-2")
        .await
        .unwrap()
        .unwrap()
        .patches_version;
    store
        .add_patches(AddPatches {
            sku_id: "ACME-2",
            patches: &patches(2, 17),
            expected_version: v,
            max_total: 32,
            embedding: None,
        })
        .await
        .unwrap();
    store
        .register_sku(RegisterSku {
            sku_id: "box:7",
            display_name: "Küchenrolle 4 × 150 Blatt",
            patches: &patches(3, 99),
            embedding: None,
        })
        .await
        .unwrap();
    assert!(store.delete_sku("Z.9").await.unwrap());
}

async fn versions(store: &Store) -> Vec<i64> {
    let (records, _) = store.list_skus(None, 1000).await.unwrap();
    records.into_iter().map(|r| r.patches_version).collect()
}

/// `skupatch registry ARGS`, the real binary.
fn registry_cli(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_skupatch"))
        .arg("registry")
        .args(args)
        .env_remove("SKUPATCH_DATABASE")
        .output()
        .expect("running skupatch registry")
}

fn succeeded(out: &Output) -> String {
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{}\nstdout: {stdout}\nstderr: {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

fn server_config(db: &Path) -> ServeConfig {
    let mut cfg = ServeConfig::defaults();
    cfg.listen = "127.0.0.1:0".parse().unwrap();
    cfg.database = sqlite_url(db);
    cfg.model = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/cpu");
    cfg
}

async fn start_server(db: &Path) -> (RunningServer, Channel) {
    let server = api::start(server_config(db), std::future::pending())
        .await
        .expect("server starts");
    server.ready().await.expect("model loads");
    let ch = Channel::from_shared(format!("http://{}", server.addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    (server, ch)
}

/// Instances of `sku` the server finds in `scene(hue)`: a real forward pass.
async fn segment(ch: &Channel, sku: &str, hue: u8) -> usize {
    SegmenterClient::new(ch.clone())
        .max_encoding_message_size(64 << 20)
        .segment(SegmentRequest {
            image: scene(hue),
            sku_ids: vec![sku.into()],
            score_threshold: 0.01,
            max_instances: 0,
            independent_skus: false,
            mirror: false,
        })
        .await
        .unwrap_or_else(|e| panic!("Segment {sku}: {e}"))
        .into_inner()
        .instances
        .len()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn export_import_round_trip_on_sqlite_through_the_cli() {
    let dir = TempDir::new().unwrap();
    let (a, b) = (dir.path().join("a.db"), dir.path().join("b.db"));
    let file = dir.path().join("registry.skureg");
    let source = open(&sqlite_url(&a)).await;
    fill(&source).await;
    let expected = contents(&source).await;
    assert_eq!(expected.len(), 4);
    source.close().await;

    let out = succeeded(&registry_cli(&[
        "export",
        "--database",
        &sqlite_url(&a),
        file.to_str().unwrap(),
    ]));
    assert!(out.contains("exported 4 SKUs (11 patches"), "{out}");
    let out = succeeded(&registry_cli(&["verify", file.to_str().unwrap()]));
    assert!(out.contains("OK, format 1"), "{out}");
    let out = succeeded(&registry_cli(&[
        "import",
        "--database",
        &sqlite_url(&b),
        file.to_str().unwrap(),
    ]));
    assert!(
        out.contains("4 SKUs created, 0 replaced, 0 skipped"),
        "{out}"
    );

    let restored = open(&sqlite_url(&b)).await;
    assert_eq!(contents(&restored).await, expected, "byte for byte");
    for (id, ..) in &expected {
        let r = restored.get_sku(id).await.unwrap().unwrap();
        assert_eq!(r.model_id, None, "{id}: embeddings are not exported");
    }
    let before = versions(&restored).await;

    // Importing into a registry that has these ids: refused as a whole by default.
    let refused = registry_cli(&[
        "import",
        "--database",
        &sqlite_url(&b),
        file.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success());
    assert!(
        stderr.contains("4 of the file's SKUs already exist") && stderr.contains("nothing was"),
        "{stderr}"
    );
    assert_eq!(
        versions(&restored).await,
        before,
        "a refused import writes nothing"
    );

    let skip = ImportOptions {
        on_existing: OnExisting::Skip,
    };
    let s = backup::import(&restored, &file, skip, &mut |_| {})
        .await
        .unwrap();
    assert_eq!((s.created, s.replaced, s.skipped), (0, 0, 4));
    assert_eq!(versions(&restored).await, before);
    let replace = ImportOptions {
        on_existing: OnExisting::Replace,
    };
    let s = backup::import(&restored, &file, replace, &mut |_| {})
        .await
        .unwrap();
    assert_eq!((s.created, s.replaced, s.skipped), (0, 4, 0));
    assert_eq!(contents(&restored).await, expected);
    let after = versions(&restored).await;
    assert!(
        after.iter().zip(&before).all(|(n, o)| n > o),
        "a replaced SKU takes a fresh version: {before:?} -> {after:?}"
    );
    restored.close().await;

    // A server on the imported registry computes the embedding from the imported patches.
    let (server, ch) = start_server(&b).await;
    assert!(segment(&ch, "ACME-1", 200).await > 0);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn export_import_across_sqlite_postgres_sqlite() {
    let test = "export_import_across_sqlite_postgres_sqlite";
    let Some(admin) = support::postgres_admin_url(test) else {
        return;
    };
    let dir = TempDir::new().unwrap();
    let source = open(&sqlite_url(&dir.path().join("a.db"))).await;
    fill(&source).await;
    let expected = contents(&source).await;
    let (f1, f2) = (dir.path().join("1.skureg"), dir.path().join("2.skureg"));
    backup::export(&source, &f1, &mut |_| {}).await.unwrap();

    let pg = open(&support::fresh_database(&admin).await).await;
    let s = backup::import(&pg, &f1, ImportOptions::default(), &mut |_| {})
        .await
        .unwrap();
    assert_eq!(s.created, 4);
    assert_eq!(contents(&pg).await, expected, "SQLite -> PostgreSQL");
    let e = backup::export(&pg, &f2, &mut |_| {}).await.unwrap();
    assert_eq!(e.totals.sku_count, 4);
    pg.close().await;

    let back = open(&sqlite_url(&dir.path().join("c.db"))).await;
    backup::import(&back, &f2, ImportOptions::default(), &mut |_| {})
        .await
        .unwrap();
    assert_eq!(
        contents(&back).await,
        expected,
        "SQLite -> PostgreSQL -> SQLite"
    );
    let v = backup::verify(&f2).await.unwrap();
    assert_eq!(v.header.source, "postgres");
}

/// `bytes` written to a fresh file in `dir`.
fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn damaged_files_are_refused_and_nothing_is_written() {
    let dir = TempDir::new().unwrap();
    let source = open(&sqlite_url(&dir.path().join("a.db"))).await;
    fill(&source).await;
    let good = dir.path().join("good.skureg");
    backup::export(&source, &good, &mut |_| {}).await.unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let last_patch = contents(&source).await.pop().unwrap().4.pop().unwrap();
    let last_patch_at = bytes
        .windows(last_patch.len())
        .rposition(|w| w == last_patch.as_slice())
        .unwrap();
    let target_db = dir.path().join("target.db");
    let target = open(&sqlite_url(&target_db)).await;

    let flipped = |at: usize| {
        let mut b = bytes.clone();
        b[at] ^= 0x01;
        b
    };
    let mut appended = bytes.clone();
    appended.extend_from_slice(b"more");
    // In the last patch: only the checksum at the very end can tell.
    let late = last_patch_at + last_patch.len() / 2;
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("half", bytes[..bytes.len() / 2].to_vec()),
        ("no checksum", bytes[..bytes.len() - 37].to_vec()),
        ("last byte missing", bytes[..bytes.len() - 1].to_vec()),
        ("header only", bytes[..60].to_vec()),
        ("bit flip in the last patch", flipped(late)),
        ("bit flip in the checksum", flipped(bytes.len() - 1)),
        ("data after the end", appended),
        ("a PNG", patches(1, 0).remove(0)),
    ];
    for (name, damaged) in &cases {
        let path = write(dir.path(), "damaged.skureg", damaged);
        let err = backup::import(&target, &path, ImportOptions::default(), &mut |_| {})
            .await
            .expect_err(name);
        let BackupError::File { problem, .. } = &err else {
            panic!("{name}: {err}");
        };
        match *name {
            "bit flip in the last patch" | "bit flip in the checksum" => {
                assert!(
                    matches!(problem, FormatError::Checksum { .. }),
                    "{name}: {err}"
                )
            }
            "data after the end" => assert!(matches!(problem, FormatError::Corrupt { .. })),
            "a PNG" => assert!(matches!(problem, FormatError::NotAnExport), "{err}"),
            _ => assert!(
                matches!(problem, FormatError::Truncated { .. }),
                "{name}: {err}"
            ),
        }
        assert!(backup::verify(&path).await.is_err(), "{name}");
        assert_eq!(target.count_skus().await.unwrap(), 0, "{name}: wrote SKUs");
    }

    // Sound files with a SKU the service would have refused: caught in pass 1 as well.
    let header = Header {
        format_version: format::FORMAT_VERSION,
        created_at: "2025-01-01T00:00:00Z".into(),
        created_at_ms: 0,
        skupatch_version: "test".into(),
        source: "sqlite".into(),
    };
    let sku = |id: &str, patches: Vec<Vec<u8>>| SkuEntry {
        meta: SkuMeta {
            sku_id: id.into(),
            display_name: String::new(),
            created_at_ms: 1,
            updated_at_ms: 1,
            patches: patches.len() as u32,
        },
        patches,
    };
    for (name, entries) in [
        (
            "bad id",
            vec![sku("A", patches(1, 1)), sku("b a d", patches(1, 2))],
        ),
        (
            "no patches",
            vec![sku("A", patches(1, 1)), sku("B", vec![])],
        ),
        ("not an image", vec![sku("A", vec![b"hello".to_vec()])]),
    ] {
        let mut w = format::Writer::new(Vec::new(), &header).unwrap();
        for e in &entries {
            w.write_sku(e).unwrap();
        }
        let path = write(dir.path(), "invalid.skureg", &w.finish().unwrap().0);
        let err = backup::import(&target, &path, ImportOptions::default(), &mut |_| {})
            .await
            .expect_err(name);
        assert!(
            matches!(err, BackupError::InvalidSku { .. }),
            "{name}: {err}"
        );
        assert_eq!(target.count_skus().await.unwrap(), 0, "{name}: wrote SKUs");
    }
    target.close().await;

    // What an operator sees.
    let path = write(dir.path(), "cut.skureg", &bytes[..bytes.len() / 2]);
    let out = registry_cli(&[
        "import",
        "--database",
        &sqlite_url(&target_db),
        path.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("cut.skureg: ends after"), "{stderr}");
    assert!(stderr.contains("truncated"), "{stderr}");
    assert_eq!(
        open(&sqlite_url(&target_db))
            .await
            .count_skus()
            .await
            .unwrap(),
        0
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn backup_refuses_postgres_an_existing_output_and_a_missing_registry() {
    let dir = TempDir::new().unwrap();
    let out = dir.path().join("out.db");
    let err = backup::backup_sqlite("postgres://skupatch@127.0.0.1:1/registry", &out)
        .await
        .unwrap_err();
    assert!(err.to_string().contains("pg_dump"), "{err}");

    let missing = sqlite_url(&dir.path().join("typo.db"));
    let err = backup::backup_sqlite(&missing, &out).await.unwrap_err();
    assert!(err.to_string().contains("does not exist"), "{err}");
    assert!(
        !dir.path().join("typo.db").exists(),
        "no empty registry created"
    );
    let export = registry_cli(&["export", "--database", &missing, "x.skureg"]);
    assert!(!export.status.success());
    assert!(
        !dir.path().join("typo.db").exists(),
        "no empty registry created"
    );

    let live = dir.path().join("live.db");
    open(&sqlite_url(&live)).await.close().await;
    std::fs::write(&out, b"yesterday's backup").unwrap();
    let err = backup::backup_sqlite(&sqlite_url(&live), &out)
        .await
        .unwrap_err();
    assert!(err.to_string().contains("already exists"), "{err}");
    assert_eq!(std::fs::read(&out).unwrap(), b"yesterday's backup");
}

/// The patches a writer registers as its `n`th SKU.
fn writer_patches(n: u64) -> Vec<Vec<u8>> {
    let hue = (n % 200) as u8;
    (0..2)
        .map(|i| png(&product(32 + i + (n % 16) as u32, 32, hue)))
        .collect()
}

/// Counts the writes a writer had acknowledged; `stop` ends it.
#[derive(Clone, Default)]
struct Writes {
    acked: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
}

impl Writes {
    fn acked(&self) -> u64 {
        self.acked.load(Ordering::SeqCst)
    }

    async fn wait_for(&self, n: u64) {
        while self.acked() < n {
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
    }

    /// Registers `<prefix>00000`, `<prefix>00001`, ... one after the other until stopped or `cap`.
    fn spawn<F, Fut>(&self, cap: u64, write: F) -> tokio::task::JoinHandle<()>
    where
        F: Fn(u64) -> Fut + Send + 'static,
        Fut: std::future::Future<Output = ()> + Send,
    {
        let this = self.clone();
        tokio::spawn(async move {
            let mut n = 0;
            while n < cap && !this.stop.load(Ordering::SeqCst) {
                write(n).await;
                n += 1;
                this.acked.store(n, Ordering::SeqCst);
            }
        })
    }
}

/// The writer's SKUs in a registry's contents: `<prefix>00000..` without a gap, each with exactly
/// the patches written; how many.
fn check_prefix(c: &Contents, prefix: &str) -> u64 {
    let written: Vec<_> = c.iter().filter(|e| e.0.starts_with(prefix)).collect();
    for (i, (id, _, _, _, p)) in written.iter().enumerate() {
        assert_eq!(id, &format!("{prefix}{i:05}"), "a gap: not one moment");
        assert_eq!(p, &writer_patches(i as u64), "{id}");
    }
    written.len() as u64
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn online_backup_while_a_server_writes_restores_and_segments() {
    let dir = TempDir::new().unwrap();
    let live = dir.path().join("live.db");
    let (server, ch) = start_server(&live).await;
    let registry = SkuRegistryClient::new(ch.clone()).max_encoding_message_size(64 << 20);
    registry
        .clone()
        .register_sku(RegisterSkuRequest {
            sku_id: "BIN-1".into(),
            patches: patches(3, 200),
            display_name: "the SKU in the bin".into(),
        })
        .await
        .unwrap();

    // Two writers on the live file: a client through the server (each write embeds its patches),
    // and a second store on the same file, as another process would be, writing far faster.
    let (slow, fast) = (Writes::default(), Writes::default());
    let slow_task = slow.spawn(u64::MAX, move |n| {
        let mut registry = registry.clone();
        async move {
            registry
                .register_sku(RegisterSkuRequest {
                    sku_id: format!("W-{n:05}"),
                    patches: writer_patches(n),
                    display_name: String::new(),
                })
                .await
                .unwrap();
        }
    });
    slow.wait_for(3).await;
    let other = open(&sqlite_url(&live)).await;
    let fast_task = fast.spawn(FAST_WRITES, {
        let other = other.clone();
        move |n| {
            let other = other.clone();
            async move {
                other
                    .register_sku(RegisterSku {
                        sku_id: &format!("F-{n:05}"),
                        display_name: "",
                        patches: &writer_patches(n),
                        embedding: None,
                    })
                    .await
                    .unwrap();
            }
        }
    });
    fast.wait_for(20).await;

    let out = dir.path().join("backup.db");
    let before = (slow.acked(), fast.acked());
    let cmd = {
        let (url, out) = (sqlite_url(&live), out.to_str().unwrap().to_owned());
        tokio::task::spawn_blocking(move || registry_cli(&["backup", "--database", &url, &out]))
    };
    let stdout = succeeded(&cmd.await.unwrap());
    let after = (slow.acked(), fast.acked());
    assert!(stdout.contains("integrity_check ok"), "{stdout}");
    slow.wait_for(after.0 + 2).await;
    for w in [&slow, &fast] {
        w.stop.store(true, Ordering::SeqCst);
    }
    slow_task.await.unwrap();
    fast_task.await.unwrap();
    other.close().await;
    server.shutdown().await.unwrap();

    // The copy is one moment of the registry: BIN-1 and a prefix of each writer's SKUs, holding
    // every write acknowledged before the backup started and none after the write in flight when
    // it ended, each SKU with exactly its patches.
    let restored = dir.path().join("restored.db");
    std::fs::copy(&out, &restored).unwrap();
    let store = open(&sqlite_url(&restored)).await;
    let c = contents(&store).await;
    store.close().await;
    let got = (check_prefix(&c, "W-"), check_prefix(&c, "F-"));
    assert!(
        (before.0..=after.0 + 1).contains(&got.0) && (before.1..=after.1 + 1).contains(&got.1),
        "(server, store) writes: {before:?} acknowledged before the backup, {got:?} in it, \
         {after:?} after it"
    );
    assert_eq!(c.len() as u64, got.0 + got.1 + 1);
    eprintln!(
        "online backup: (server, store) writes {before:?} acknowledged before, {got:?} in it, \
         {after:?} after"
    );

    let (server, ch) = start_server(&restored).await;
    assert!(segment(&ch, "BIN-1", 200).await > 0);
    server.shutdown().await.unwrap();
}
