//! Crash consistency: writers from several clients, `kill -9` of the real server at random moments,
//! restart, and a check of every SKU against what was acknowledged. On SQLite by default;
//! CRASH_DATABASE=postgres runs it on a fresh database of SKUPATCH_TEST_POSTGRES_URL's server (there
//! the kill cuts the server's connections mid-transaction). The short form runs 3 kills;
//! `scripts/crash.sh` sets CRASH_KILLS (>= 50) for the long form.
//!
//! Each writer owns its SKUs, so the expected state of a SKU is exactly its acknowledged writes. A
//! write cut off by the kill is ambiguous: after restart the SKU must be in the state before it or
//! the state after it, nothing in between.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use sha2::{Digest, Sha256};
use skupatch::proto::{AddPatchesRequest, DeleteSkuRequest};
use sqlx::sqlite::{SqliteConnectOptions, SqlitePoolOptions};
use sqlx::Connection;
use tonic::Code;

use crate::common::*;

const WRITERS: usize = 3;
const SKUS_PER_WRITER: usize = 4;
/// Keeps registrations quick; the store's own limit is 32.
const MAX_PATCHES: usize = 6;

/// A SKU as stored: absent, or its patches' hashes in order.
type SkuState = Option<Vec<[u8; 32]>>;

#[derive(Default, Clone)]
struct Expected {
    confirmed: SkuState,
    /// The state if the write in flight at the kill was applied.
    pending: Option<SkuState>,
}

fn hash(b: &[u8]) -> [u8; 32] {
    Sha256::digest(b).into()
}

#[derive(Default)]
struct Tally {
    kills: usize,
    acknowledged: usize,
    cut_off: usize,
    cut_off_applied: usize,
    lost: usize,
}

/// One writer's loop until the server dies; returns its SKUs' expectations and acknowledged writes.
async fn writer(
    addr: String,
    mut skus: BTreeMap<String, Expected>,
    seed: u64,
    next_tag: u64,
) -> (BTreeMap<String, Expected>, usize) {
    let mut rng = SmallRng::seed_from_u64(seed);
    let mut acked = 0;
    let mut tag = next_tag;
    let Ok(ch) = channel(&addr).await else {
        return (skus, acked);
    };
    let mut reg = registry(&ch);
    let ids: Vec<String> = skus.keys().cloned().collect();
    loop {
        let id = &ids[rng.random_range(0..ids.len())];
        let exp = skus.get_mut(id).unwrap();
        let mut fresh = |n: usize| -> Vec<Vec<u8>> {
            (0..n)
                .map(|_| {
                    tag += 1;
                    patch(tag)
                })
                .collect()
        };
        let (result, after) = match &exp.confirmed {
            Some(p) if p.len() < MAX_PATCHES && rng.random_bool(0.4) => {
                let new = fresh(rng.random_range(1..=2).min(MAX_PATCHES - p.len()));
                let mut after = p.clone();
                after.extend(new.iter().map(|b| hash(b)));
                let r = reg
                    .add_patches(AddPatchesRequest {
                        sku_id: id.clone(),
                        patches: new,
                    })
                    .await
                    .map(|_| ());
                (r, Some(after))
            }
            Some(_) if rng.random_bool(0.3) => {
                let r = reg
                    .delete_sku(DeleteSkuRequest { sku_id: id.clone() })
                    .await
                    .map(|_| ());
                (r, None)
            }
            _ => {
                let new = fresh(rng.random_range(1..=3));
                let after = new.iter().map(|b| hash(b)).collect();
                let r = reg.register_sku(register(id, new)).await.map(|_| ());
                (r, Some(after))
            }
        };
        match result {
            Ok(()) => {
                exp.confirmed = after;
                acked += 1;
            }
            Err(e)
                if matches!(
                    e.code(),
                    Code::Unavailable | Code::Unknown | Code::Cancelled
                ) =>
            {
                // The server died under this write: either outcome is allowed.
                exp.pending = Some(after);
                return (skus, acked);
            }
            Err(e) => panic!("write on {id} refused: {e:?}"),
        }
    }
}

/// Every SKU's patch hashes in order, as stored.
type Stored = BTreeMap<String, Vec<[u8; 32]>>;

/// The same text on both backends.
const EMPTY_SKUS: &str = "SELECT COUNT(*) FROM skus s
     WHERE NOT EXISTS (SELECT 1 FROM patches p WHERE p.sku_id = s.sku_id)";
const ALL_IDS: &str = "SELECT sku_id FROM skus";
const ALL_PATCHES: &str = "SELECT sku_id, data FROM patches ORDER BY sku_id, seq";

/// The registry under test.
enum Registry {
    Sqlite(PathBuf),
    /// A fresh database on SKUPATCH_TEST_POSTGRES_URL's server.
    Postgres(String),
}

impl Registry {
    async fn from_env(dir: &Path) -> Self {
        match std::env::var("CRASH_DATABASE").as_deref() {
            Err(_) | Ok("sqlite") => Self::Sqlite(dir.join("crash.db")),
            Ok("postgres") => {
                let admin = crate::support::postgres_admin_url("crash on PostgreSQL")
                    .expect("CRASH_DATABASE=postgres needs SKUPATCH_TEST_POSTGRES_URL");
                Self::Postgres(crate::support::fresh_database(&admin).await)
            }
            Ok(other) => panic!("CRASH_DATABASE={other}: give sqlite or postgres"),
        }
    }

    fn url(&self) -> String {
        match self {
            Self::Sqlite(db) => format!("sqlite://{}?mode=rwc", db.display()),
            Self::Postgres(url) => url.clone(),
        }
    }

    fn name(&self) -> &'static str {
        match self {
            Self::Sqlite(_) => "SQLite",
            Self::Postgres(_) => "PostgreSQL",
        }
    }

    async fn read(&self) -> Stored {
        match self {
            Self::Sqlite(db) => read_sqlite(db).await,
            Self::Postgres(url) => read_pg(url).await,
        }
    }
}

fn assemble(ids: Vec<String>, patches: Vec<(String, Vec<u8>)>) -> Stored {
    let mut out: Stored = ids.into_iter().map(|id| (id, Vec::new())).collect();
    for (id, data) in patches {
        out.get_mut(&id)
            .expect("patches of an unknown SKU")
            .push(hash(&data));
    }
    out
}

/// Every SKU as PostgreSQL holds it. Its foreign keys and page checksums are its own business; what
/// is checked here is what the service must keep: no SKU without patches, every write as acked.
async fn read_pg(url: &str) -> Stored {
    let mut conn = sqlx::PgConnection::connect(url).await.unwrap();
    let empty: i64 = sqlx::query_scalar(EMPTY_SKUS)
        .fetch_one(&mut conn)
        .await
        .unwrap();
    assert_eq!(empty, 0, "SKUs without patches");
    let ids = sqlx::query_scalar(ALL_IDS)
        .fetch_all(&mut conn)
        .await
        .unwrap();
    let patches = sqlx::query_as(ALL_PATCHES)
        .fetch_all(&mut conn)
        .await
        .unwrap();
    conn.close().await.ok();
    assemble(ids, patches)
}

/// Every SKU as the database holds it, after checking the file itself.
async fn read_sqlite(db: &Path) -> Stored {
    let opts = SqliteConnectOptions::new().filename(db).read_only(true);
    let pool = SqlitePoolOptions::new()
        .max_connections(1)
        .connect_with(opts)
        .await
        .unwrap();
    let integrity: String = sqlx::query_scalar("PRAGMA integrity_check")
        .fetch_one(&pool)
        .await
        .unwrap();
    assert_eq!(integrity, "ok", "integrity_check");
    let fk = sqlx::query("PRAGMA foreign_key_check")
        .fetch_all(&pool)
        .await
        .unwrap();
    assert!(fk.is_empty(), "{} foreign key violations", fk.len());
    let empty: i64 = sqlx::query_scalar(EMPTY_SKUS)
        .fetch_one(&pool)
        .await
        .unwrap();
    assert_eq!(empty, 0, "SKUs without patches");
    let ids = sqlx::query_scalar(ALL_IDS).fetch_all(&pool).await.unwrap();
    let patches = sqlx::query_as(ALL_PATCHES).fetch_all(&pool).await.unwrap();
    pool.close().await;
    assemble(ids, patches)
}

/// Compares the database with the expectations, resolving the writes cut off by the kill.
fn check(db: &Stored, all: &mut BTreeMap<String, Expected>, t: &mut Tally) {
    for (id, exp) in all.iter_mut() {
        let got: SkuState = db.get(id).cloned();
        let pending = exp.pending.take();
        if pending.is_some() {
            t.cut_off += 1;
        }
        if got == exp.confirmed {
            continue;
        }
        if pending.as_ref() == Some(&got) {
            t.cut_off_applied += 1;
            exp.confirmed = got;
            continue;
        }
        t.lost += 1;
        eprintln!(
            "LOST: {id}: expected {:?} patches, found {:?}",
            exp.confirmed.as_ref().map(|p| p.len()),
            got.as_ref().map(|p| p.len())
        );
        exp.confirmed = got;
    }
    for id in db.keys() {
        assert!(all.contains_key(id), "SKU {id} appeared from nowhere");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_9_loses_no_acknowledged_write() {
    let kills: usize = std::env::var("CRASH_KILLS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3);
    let seed: u64 = std::env::var("CRASH_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap()
                .as_nanos() as u64
        });
    let mut rng = SmallRng::seed_from_u64(seed);
    let dir = tempfile::tempdir().unwrap();
    let db = Registry::from_env(dir.path()).await;
    println!("crash: {kills} kills on {}, CRASH_SEED={seed}", db.name());
    let log = dir.path().join("server.log");
    let mut all: BTreeMap<String, Expected> = (0..WRITERS * SKUS_PER_WRITER)
        .map(|i| {
            (
                format!("w{}-s{}", i % WRITERS, i / WRITERS),
                Expected::default(),
            )
        })
        .collect();
    let mut t = Tally::default();
    let started = Instant::now();
    for round in 0..kills {
        let mut server = ServerProcess::spawn_on(&db.url(), &log, &[]);
        server.ready().await;
        let writers: Vec<_> = (0..WRITERS)
            .map(|w| {
                let mine = all
                    .iter()
                    .filter(|(id, _)| id.starts_with(&format!("w{w}-")))
                    .map(|(id, e)| (id.clone(), e.clone()))
                    .collect();
                let tag = ((round * WRITERS + w) as u64) << 32;
                tokio::spawn(writer(server.addr.clone(), mine, rng.random(), tag))
            })
            .collect();
        tokio::time::sleep(Duration::from_millis(rng.random_range(200..1500))).await;
        server.child.kill().unwrap();
        server.child.wait().unwrap();
        t.kills += 1;
        for w in writers {
            let (mine, acked) = w.await.unwrap();
            t.acknowledged += acked;
            all.extend(mine);
        }
        let state = db.read().await;
        check(&state, &mut all, &mut t);
    }

    // After the last restart every registered SKU segments (embeddings rebuilt where needed).
    let mut server = ServerProcess::spawn_on(&db.url(), &log, &[]);
    let ch = server.ready().await;
    let registered: Vec<String> = all
        .iter()
        .filter(|(_, e)| e.confirmed.is_some())
        .map(|(id, _)| id.clone())
        .collect();
    for id in &registered {
        segmenter(&ch)
            .segment(segment_req(scene(), std::slice::from_ref(id)))
            .await
            .unwrap_or_else(|e| panic!("Segment with {id} after the crashes: {e:?}"));
    }
    server.signal("TERM");
    server.wait_exit(Duration::from_secs(60)).await;
    let state = db.read().await;
    check(&state, &mut all, &mut t);
    println!(
        "crash ({}): {} kills, {} writes acknowledged, {} cut off by a kill ({} of them applied), \
         {} writes lost, {} SKUs segmented after the last restart, {:.0} s",
        db.name(),
        t.kills,
        t.acknowledged,
        t.cut_off,
        t.cut_off_applied,
        t.lost,
        registered.len(),
        started.elapsed().as_secs_f64()
    );
    assert_eq!(t.lost, 0, "acknowledged writes were lost");
    assert!(t.acknowledged > 0, "no write was acknowledged");
}
