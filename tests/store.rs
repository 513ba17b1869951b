//! SKU registry storage on both backends (embedded SQLite and PostgreSQL): durability,
//! replace/append semantics, pagination, the version-tagged embedding cache, and writers from
//! several store instances (replicas) on one database. Every test runs once per backend
//! (`<test>::sqlite`, `<test>::postgres`); the PostgreSQL half needs SKUPATCH_TEST_POSTGRES_URL.

mod support;

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use skupatch::store::{
    AddPatches, BackendKind, Claim, Embedding, OnExisting, RegisterSku, RestoreSku, Restored,
    SkuRecord, Store, StoreConfig, StoreError,
};
use sqlx::Connection;
use tempfile::TempDir;

/// One empty database of either backend, and raw access to it that bypasses the store.
enum TestDb {
    Sqlite(TempDir),
    Postgres(String),
}

impl TestDb {
    fn sqlite() -> Self {
        Self::Sqlite(TempDir::new().unwrap())
    }

    async fn postgres(test: &str) -> Option<Self> {
        let admin = support::postgres_admin_url(test)?;
        Some(Self::Postgres(support::fresh_database(&admin).await))
    }

    fn kind(&self) -> BackendKind {
        match self {
            Self::Sqlite(_) => BackendKind::Sqlite,
            Self::Postgres(_) => BackendKind::Postgres,
        }
    }

    fn sqlite_file(&self) -> Option<PathBuf> {
        match self {
            Self::Sqlite(dir) => Some(dir.path().join("registry.db")),
            Self::Postgres(_) => None,
        }
    }

    /// SQLite as a plain path (the store also accepts that).
    fn url(&self) -> String {
        match self {
            Self::Sqlite(_) => self.sqlite_file().unwrap().display().to_string(),
            Self::Postgres(url) => url.clone(),
        }
    }

    fn config(&self, cache: usize) -> StoreConfig {
        StoreConfig {
            url: self.url(),
            max_connections: 4,
            embedding_cache_capacity: cache,
        }
    }

    /// A new store instance on this database: its own pools and cache, like another process.
    async fn open(&self) -> Store {
        self.open_with_cache(1024).await
    }

    async fn open_with_cache(&self, cache: usize) -> Store {
        let store = Store::open(&self.config(cache)).await.expect("open store");
        assert_eq!(store.kind(), self.kind());
        store
    }

    /// `sql` (one `$1` parameter: a sku_id) -> one scalar, on a raw connection.
    async fn scalar<T>(&self, sql: &'static str, sku_id: &str) -> T
    where
        T: Send + Unpin,
        T: for<'r> sqlx::Decode<'r, sqlx::Sqlite> + sqlx::Type<sqlx::Sqlite>,
        T: for<'r> sqlx::Decode<'r, sqlx::Postgres> + sqlx::Type<sqlx::Postgres>,
    {
        match self {
            Self::Sqlite(_) => {
                let url = format!("sqlite://{}", self.url());
                let mut conn = sqlx::SqliteConnection::connect(&url).await.unwrap();
                sqlx::query_scalar(sql)
                    .bind(sku_id)
                    .fetch_one(&mut conn)
                    .await
                    .expect(sql)
            }
            Self::Postgres(url) => {
                let mut conn = sqlx::PgConnection::connect(url).await.unwrap();
                sqlx::query_scalar(sql)
                    .bind(sku_id)
                    .fetch_one(&mut conn)
                    .await
                    .expect(sql)
            }
        }
    }

    async fn count(&self, sql: &'static str, sku_id: &str) -> i64 {
        self.scalar::<i64>(sql, sku_id).await
    }
}

/// `name::sqlite` and `name::postgres`, each running `async fn name(db: &TestDb)` on an empty
/// database of its backend.
macro_rules! on_both_backends {
    ($($name:ident),* $(,)?) => {$(
        mod $name {
            #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
            async fn sqlite() {
                super::$name(&super::TestDb::sqlite()).await;
            }

            #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
            async fn postgres() {
                let test = concat!(stringify!($name), "::postgres");
                if let Some(db) = super::TestDb::postgres(test).await {
                    super::$name(&db).await;
                }
            }
        }
    )*};
}

fn emb(model_id: &str, data: &[u8]) -> Embedding {
    Embedding {
        model_id: model_id.to_owned(),
        data: data.to_vec(),
    }
}

fn patches(tag: &str, n: usize) -> Vec<Vec<u8>> {
    (0..n)
        .map(|i| format!("{tag}-patch-{i}").into_bytes())
        .collect()
}

async fn register(
    store: &Store,
    sku_id: &str,
    patches: &[Vec<u8>],
    embedding: Option<Embedding>,
) -> SkuRecord {
    store
        .register_sku(RegisterSku {
            sku_id,
            display_name: &format!("name of {sku_id}"),
            patches,
            embedding,
        })
        .await
        .expect("register_sku")
}

fn ids(list: &[&str]) -> Vec<String> {
    list.iter().map(|s| s.to_string()).collect()
}

/// Bytes of each embedding as a list, for comparisons.
fn bytes(v: Vec<Option<Arc<Vec<u8>>>>) -> Vec<Option<Vec<u8>>> {
    v.into_iter()
        .map(|o| o.map(|a| a.as_ref().clone()))
        .collect()
}

async fn lifecycle_register_get_list_delete(db: &TestDb) {
    let store = db.open().await;
    assert_eq!(store.count_skus().await.unwrap(), 0);
    assert_eq!(store.get_sku("a").await.unwrap(), None);

    let p = patches("a", 2);
    let rec = register(&store, "a", &p, Some(emb("m1", b"EMB-A"))).await;
    assert_eq!(rec.sku_id, "a");
    assert_eq!(rec.display_name, "name of a");
    assert_eq!(rec.patch_count, 2);
    assert_eq!(rec.model_id.as_deref(), Some("m1"));
    assert!(rec.patches_version > 0);
    assert_eq!(rec.created_at_ms, rec.updated_at_ms);
    assert!(rec.created_at_ms > 1_700_000_000_000, "epoch milliseconds");

    assert_eq!(store.get_sku("a").await.unwrap(), Some(rec.clone()));
    assert_eq!(
        store.get_patches("a").await.unwrap(),
        Some((rec.patches_version, p.clone()))
    );
    assert_eq!(
        bytes(store.get_embeddings(&ids(&["a"]), "m1").await.unwrap()),
        vec![Some(b"EMB-A".to_vec())]
    );
    // Another model has no embedding yet: None, and the work list says so.
    assert_eq!(
        bytes(store.get_embeddings(&ids(&["a"]), "m2").await.unwrap()),
        vec![None]
    );
    assert_eq!(
        store.skus_missing_embedding("m2", 10).await.unwrap(),
        ids(&["a"])
    );
    assert!(store
        .skus_missing_embedding("m1", 10)
        .await
        .unwrap()
        .is_empty());

    let b = register(&store, "b", &patches("b", 1), None).await;
    assert_eq!(b.model_id, None);
    assert_eq!(store.count_skus().await.unwrap(), 2);
    let (page, more) = store.list_skus(None, 10).await.unwrap();
    assert_eq!(page, vec![rec.clone(), b.clone()]);
    assert!(!more);

    assert!(store.delete_sku("a").await.unwrap());
    assert!(
        !store.delete_sku("a").await.unwrap(),
        "second delete finds nothing"
    );
    assert_eq!(store.get_sku("a").await.unwrap(), None);
    assert_eq!(store.get_patches("a").await.unwrap(), None);
    assert_eq!(store.count_skus().await.unwrap(), 1);
    match store
        .get_embeddings(&ids(&["b", "a", "zz", "a"]), "m1")
        .await
    {
        Err(StoreError::NotFound(msg)) => {
            assert!(msg.contains('a') && msg.contains("zz"), "{msg}");
            assert!(!msg.contains('b'), "known id listed as unknown: {msg}");
        }
        other => panic!("expected NotFound, got {other:?}"),
    }
    assert!(store.get_embeddings(&[], "m1").await.unwrap().is_empty());
    store.close().await;
}

async fn register_again_replaces_patches_keeps_created_at_and_drops_embeddings(db: &TestDb) {
    let store = db.open().await;
    let first = register(
        &store,
        "sku",
        &patches("old", 3),
        Some(emb("m1", b"old-m1")),
    )
    .await;
    assert!(store
        .put_embedding("sku", first.patches_version, emb("m2", b"old-m2"))
        .await
        .unwrap());
    // Warm the cache with both old embeddings.
    let warmed = store.get_embeddings(&ids(&["sku"]), "m1").await.unwrap();
    assert_eq!(bytes(warmed), vec![Some(b"old-m1".to_vec())]);
    tokio::time::sleep(Duration::from_millis(5)).await;

    let new_patches = patches("new", 1);
    let second = store
        .register_sku(RegisterSku {
            sku_id: "sku",
            display_name: "renamed",
            patches: &new_patches,
            embedding: None,
        })
        .await
        .unwrap();
    assert_eq!(second.created_at_ms, first.created_at_ms);
    assert!(second.updated_at_ms > first.updated_at_ms);
    assert!(second.patches_version > first.patches_version);
    assert_eq!(second.display_name, "renamed");
    assert_eq!(second.patch_count, 1);
    assert_eq!(second.model_id, None);
    assert_eq!(
        store.get_patches("sku").await.unwrap(),
        Some((second.patches_version, new_patches.clone()))
    );
    for model in ["m1", "m2"] {
        assert_eq!(
            bytes(store.get_embeddings(&ids(&["sku"]), model).await.unwrap()),
            vec![None],
            "old {model} embedding must be gone"
        );
    }
    let rows = db
        .count("SELECT COUNT(*) FROM embeddings WHERE sku_id = $1", "sku")
        .await;
    assert_eq!(rows, 0, "old embedding rows deleted, not just hidden");
    assert_eq!(store.count_skus().await.unwrap(), 1);

    // Replacing with an embedding stores it for the new version in the same call.
    let third = register(&store, "sku", &patches("newer", 2), Some(emb("m3", b"m3"))).await;
    assert!(third.patches_version > second.patches_version);
    assert_eq!(third.model_id.as_deref(), Some("m3"));
    assert_eq!(
        bytes(store.get_embeddings(&ids(&["sku"]), "m3").await.unwrap()),
        vec![Some(b"m3".to_vec())]
    );
}

async fn add_patches_enforces_limit_version_and_existence(db: &TestDb) {
    let store = db.open().await;
    let old = patches("old", 2);
    let rec = register(&store, "sku", &old, None).await;
    let v = rec.patches_version;
    let extra = patches("extra", 3);

    let err = store
        .add_patches(AddPatches {
            sku_id: "sku",
            patches: &extra,
            expected_version: v,
            max_total: 4,
            embedding: None,
        })
        .await
        .unwrap_err();
    match err {
        StoreError::TooManyPatches {
            ref sku_id,
            existing,
            adding,
            max,
        } => assert_eq!((sku_id.as_str(), existing, adding, max), ("sku", 2, 3, 4)),
        other => panic!("expected TooManyPatches, got {other:?}"),
    }

    let err = store
        .add_patches(AddPatches {
            sku_id: "sku",
            patches: &extra[..1],
            expected_version: v + 1000,
            max_total: 32,
            embedding: None,
        })
        .await
        .unwrap_err();
    assert!(
        matches!(err, StoreError::Conflict(ref m) if m.contains("sku")),
        "{err:?}"
    );

    let err = store
        .add_patches(AddPatches {
            sku_id: "ghost",
            patches: &extra,
            expected_version: v,
            max_total: 32,
            embedding: None,
        })
        .await
        .unwrap_err();
    assert!(
        matches!(err, StoreError::NotFound(ref m) if m.contains("ghost")),
        "{err:?}"
    );

    let added = store
        .add_patches(AddPatches {
            sku_id: "sku",
            patches: &extra[..2],
            expected_version: v,
            max_total: 4,
            embedding: Some(emb("m1", b"all-four")),
        })
        .await
        .unwrap();
    assert_eq!(added.patch_count, 4);
    assert!(added.patches_version > v);
    assert_eq!(added.created_at_ms, rec.created_at_ms);
    assert_eq!(added.model_id.as_deref(), Some("m1"));
    let (v2, all) = store.get_patches("sku").await.unwrap().unwrap();
    assert_eq!(v2, added.patches_version);
    assert_eq!(
        all,
        [old.clone(), extra[..2].to_vec()].concat(),
        "appended in order"
    );
    assert_eq!(
        bytes(store.get_embeddings(&ids(&["sku"]), "m1").await.unwrap()),
        vec![Some(b"all-four".to_vec())]
    );

    // Full now; and the version the caller read before the append is stale.
    let full = store
        .add_patches(AddPatches {
            sku_id: "sku",
            patches: &extra[2..],
            expected_version: v2,
            max_total: 4,
            embedding: None,
        })
        .await
        .unwrap_err();
    assert!(matches!(
        full,
        StoreError::TooManyPatches {
            existing: 4,
            adding: 1,
            ..
        }
    ));
    let stale = store
        .add_patches(AddPatches {
            sku_id: "sku",
            patches: &extra[2..],
            expected_version: v,
            max_total: 32,
            embedding: None,
        })
        .await
        .unwrap_err();
    assert!(matches!(stale, StoreError::Conflict(_)), "{stale:?}");
}

async fn failed_add_patches_leaves_data_and_cache_intact(db: &TestDb) {
    let store = db.open().await;
    let p = patches("p", 3);
    let before = register(&store, "sku", &p, Some(emb("m1", b"good"))).await;
    // Cache the embedding, so a wrongly applied write would have to go through the cache too.
    store.get_embeddings(&ids(&["sku"]), "m1").await.unwrap();

    let failures = [
        (p.clone(), before.patches_version, 4u32), // 3 + 3 > 4
        (p[..1].to_vec(), before.patches_version - 1, 32), // stale version
    ];
    for (adding, expected_version, max_total) in failures {
        let res = store
            .add_patches(AddPatches {
                sku_id: "sku",
                patches: &adding,
                expected_version,
                max_total,
                embedding: Some(emb("m1", b"bad")),
            })
            .await;
        assert!(res.is_err());
        assert_eq!(store.get_sku("sku").await.unwrap(), Some(before.clone()));
        assert_eq!(
            store.get_patches("sku").await.unwrap(),
            Some((before.patches_version, p.clone()))
        );
        assert_eq!(
            bytes(store.get_embeddings(&ids(&["sku"]), "m1").await.unwrap()),
            vec![Some(b"good".to_vec())]
        );
    }
    // And on disk, seen from a store with a cold cache.
    store.close().await;
    drop(store);
    let reopened = db.open().await;
    assert_eq!(reopened.get_sku("sku").await.unwrap(), Some(before.clone()));
    assert_eq!(
        bytes(reopened.get_embeddings(&ids(&["sku"]), "m1").await.unwrap()),
        vec![Some(b"good".to_vec())]
    );
    let n = db
        .count("SELECT COUNT(*) FROM patches WHERE sku_id = $1", "sku")
        .await;
    assert_eq!(n, 3);
}

async fn pagination_visits_each_sku_once_in_order_while_inserting(db: &TestDb) {
    let store = db.open().await;
    let name = |i: u32| format!("s-{i:03}");
    let mut initial = BTreeSet::new();
    for i in (0..60).step_by(2) {
        register(&store, &name(i), &patches("x", 1), None).await;
        initial.insert(name(i));
    }

    let mut seen: Vec<String> = Vec::new();
    let mut inserted_ahead = BTreeSet::new();
    let mut inserted_behind = BTreeSet::new();
    let mut cursor: Option<String> = None;
    let mut pages = 0;
    for page_size in [3u32, 5, 7, 1].into_iter().cycle() {
        let (page, more) = store.list_skus(cursor.as_deref(), page_size).await.unwrap();
        pages += 1;
        assert!(page.len() <= page_size as usize);
        seen.extend(page.iter().map(|r| r.sku_id.clone()));
        let Some(last) = page.last() else {
            assert!(!more);
            break;
        };
        let k: u32 = last.sku_id[2..].parse().unwrap();
        // Concurrent writers: one SKU behind the cursor (must not show up), one ahead (must).
        if k > 0 && k.is_multiple_of(2) && !inserted_ahead.contains(&name(k - 1)) {
            register(&store, &name(k - 1), &patches("y", 1), None).await;
            inserted_behind.insert(name(k - 1));
        }
        if k + 3 < 60 && (k + 3) % 2 == 1 {
            register(&store, &name(k + 3), &patches("z", 1), None).await;
            inserted_ahead.insert(name(k + 3));
        }
        cursor = Some(last.sku_id.clone());
        if !more {
            break;
        }
        assert!(pages < 100, "pagination does not terminate");
    }
    assert!(
        seen.windows(2).all(|w| w[0] < w[1]),
        "strictly ascending, no repeats: {seen:?}"
    );
    let seen_set: BTreeSet<String> = seen.iter().cloned().collect();
    assert!(
        initial.is_subset(&seen_set),
        "every pre-existing SKU visited"
    );
    assert!(
        inserted_ahead.is_subset(&seen_set),
        "SKUs inserted ahead of the cursor visited"
    );
    assert!(
        inserted_behind.is_disjoint(&seen_set),
        "keyset pages never step back"
    );
    assert!(!inserted_ahead.is_empty() && !inserted_behind.is_empty());
    assert_eq!(
        seen_set.len(),
        initial.len() + inserted_ahead.len(),
        "nothing else visited"
    );

    // Edges: limit 0 still reports that more exist; a cursor past the end gives an empty last page.
    let (empty, more) = store.list_skus(None, 0).await.unwrap();
    assert!(empty.is_empty() && more);
    let (tail, more) = store.list_skus(Some("s-999"), 5).await.unwrap();
    assert!(tail.is_empty() && !more);
    let total = store.count_skus().await.unwrap() as u32;
    let (all, more) = store.list_skus(None, total).await.unwrap();
    assert_eq!((all.len() as u32, more), (total, false));
}

async fn everything_survives_reopening_the_file(db: &TestDb) {
    // SQLite: first through a `sqlite://...?mode=rwc` URL, reopened below through a plain path.
    let first = match db.sqlite_file() {
        Some(file) => StoreConfig {
            url: format!("sqlite://{}?mode=rwc", file.display()),
            ..db.config(1024)
        },
        None => db.config(1024),
    };
    let store = Store::open(&first).await.unwrap();
    register(
        &store,
        "a",
        &patches("a", 2),
        Some(emb("m1", &[1, 2, 3, 255])),
    )
    .await;
    let b = register(&store, "b", &patches("b", 1), None).await;
    assert!(store
        .put_embedding("b", b.patches_version, emb("m2", &[9; 4096]))
        .await
        .unwrap());
    register(&store, "c", &patches("c", 3), None).await;
    let v_c = store.get_patches("c").await.unwrap().unwrap().0;
    store
        .add_patches(AddPatches {
            sku_id: "c",
            patches: &patches("c2", 2),
            expected_version: v_c,
            max_total: 32,
            embedding: Some(emb("m1", b"c-five")),
        })
        .await
        .unwrap();
    if let Some(file) = db.sqlite_file() {
        let wal = format!("{}-wal", file.display());
        assert!(std::path::Path::new(&wal).exists(), "journal_mode=WAL");
    }

    let (before, _) = store.list_skus(None, 100).await.unwrap();
    let mut patches_before = Vec::new();
    for r in &before {
        patches_before.push(store.get_patches(&r.sku_id).await.unwrap());
    }
    let all = ids(&["a", "b", "c"]);
    let m1_before = bytes(store.get_embeddings(&all, "m1").await.unwrap());
    let m2_before = bytes(store.get_embeddings(&all, "m2").await.unwrap());
    store.close().await;
    drop(store);

    let store = db.open().await; // SQLite: a plain path this time
    let (after, more) = store.list_skus(None, 100).await.unwrap();
    assert!(!more);
    assert_eq!(after, before);
    for (r, p) in after.iter().zip(&patches_before) {
        assert_eq!(&store.get_patches(&r.sku_id).await.unwrap(), p);
    }
    let m1_after = bytes(store.get_embeddings(&all, "m1").await.unwrap());
    assert_eq!(
        store.cache_stats().hits,
        0,
        "served from the database, not memory"
    );
    assert_eq!(m1_after, m1_before);
    assert_eq!(
        m1_after,
        vec![Some(vec![1, 2, 3, 255]), None, Some(b"c-five".to_vec())]
    );
    assert_eq!(
        bytes(store.get_embeddings(&all, "m2").await.unwrap()),
        m2_before
    );
    assert_eq!(m2_before[1].as_ref().map(Vec::len), Some(4096));
    assert_eq!(store.count_skus().await.unwrap(), 3);
}

async fn delete_cascades_to_patches_and_embeddings(db: &TestDb) {
    let store = db.open().await;
    let rec = register(&store, "gone", &patches("g", 4), Some(emb("m1", b"e1"))).await;
    store
        .put_embedding("gone", rec.patches_version, emb("m2", b"e2"))
        .await
        .unwrap();
    register(&store, "kept", &patches("k", 2), Some(emb("m1", b"k1"))).await;
    store
        .get_embeddings(&ids(&["gone", "kept"]), "m1")
        .await
        .unwrap();

    assert!(store.delete_sku("gone").await.unwrap());
    for sql in [
        "SELECT COUNT(*) FROM patches WHERE sku_id = $1",
        "SELECT COUNT(*) FROM embeddings WHERE sku_id = $1",
    ] {
        assert_eq!(db.count(sql, "gone").await, 0, "{sql}");
    }
    assert_eq!(
        db.count("SELECT COUNT(*) FROM patches WHERE sku_id = $1", "kept")
            .await,
        2
    );
    assert!(matches!(
        store.get_embeddings(&ids(&["gone"]), "m1").await,
        Err(StoreError::NotFound(ref m)) if m.contains("gone")
    ));
    // A re-registered SKU of the same id starts clean: no old patch or embedding comes back.
    let again = register(&store, "gone", &patches("new", 1), None).await;
    assert_eq!((again.patch_count, again.model_id), (1, None));
    assert!(
        again.patches_version > rec.patches_version,
        "versions are never reused"
    );
    assert_eq!(
        bytes(
            store
                .get_embeddings(&ids(&["gone", "kept"]), "m1")
                .await
                .unwrap()
        ),
        vec![None, Some(b"k1".to_vec())]
    );
}

async fn stale_embedding_never_served_after_patch_change(db: &TestDb) {
    let store = db.open().await;
    // A second store on the same file: its own cache, never invalidated by `store`'s writes, like
    // a second server process. Only the version check can keep it correct.
    let other = db.open().await;
    let rec = register(&store, "sku", &patches("a", 2), Some(emb("m1", b"E1"))).await;
    let one = ids(&["sku"]);
    for s in [&store, &other] {
        assert_eq!(
            bytes(s.get_embeddings(&one, "m1").await.unwrap()),
            vec![Some(b"E1".to_vec())]
        );
        assert_eq!(
            bytes(s.get_embeddings(&one, "m1").await.unwrap()),
            vec![Some(b"E1".to_vec())]
        );
        assert!(s.cache_stats().hits >= 1, "second read is a cache hit");
    }

    let added = store
        .add_patches(AddPatches {
            sku_id: "sku",
            patches: &patches("b", 1),
            expected_version: rec.patches_version,
            max_total: 32,
            embedding: None,
        })
        .await
        .unwrap();
    assert_eq!(added.model_id, None);
    for s in [&store, &other] {
        assert_eq!(
            bytes(s.get_embeddings(&one, "m1").await.unwrap()),
            vec![None]
        );
    }
    // A late write of an embedding of the old patch set is refused...
    assert!(!store
        .put_embedding("sku", rec.patches_version, emb("m1", b"late-E1"))
        .await
        .unwrap());
    assert_eq!(
        bytes(other.get_embeddings(&one, "m1").await.unwrap()),
        vec![None]
    );
    assert!(!store
        .put_embedding("ghost", 1, emb("m1", b"x"))
        .await
        .unwrap());
    // ...one of the current set is stored and served everywhere.
    assert!(store
        .put_embedding("sku", added.patches_version, emb("m1", b"E2"))
        .await
        .unwrap());
    for s in [&store, &other] {
        assert_eq!(
            bytes(s.get_embeddings(&one, "m1").await.unwrap()),
            vec![Some(b"E2".to_vec())]
        );
    }
    assert_eq!(
        store
            .get_sku("sku")
            .await
            .unwrap()
            .unwrap()
            .model_id
            .as_deref(),
        Some("m1")
    );

    // Same through a replace done by the other instance, with `store`'s cache warm.
    register(&other, "sku", &patches("c", 1), None).await;
    assert_eq!(
        bytes(store.get_embeddings(&one, "m1").await.unwrap()),
        vec![None]
    );
    assert_eq!(store.skus_missing_embedding("m1", 10).await.unwrap(), one);
}

async fn concurrent_registrations_all_succeed(db: &TestDb) {
    let store = db.open().await;
    let started = Instant::now();
    let mut tasks = Vec::new();
    for t in 0..8 {
        let store = store.clone();
        tasks.push(tokio::spawn(async move {
            let (mut versions, mut shared) = (Vec::new(), Vec::new());
            for i in 0..5 {
                let tag = format!("t{t}");
                let rec = register(
                    &store,
                    &format!("{tag}-{i}"),
                    &patches(&tag, 3),
                    Some(emb("m1", tag.as_bytes())),
                )
                .await;
                versions.push(rec.patches_version);
                // Every task also replaces one shared SKU: writers contend on the same rows.
                let rec = register(
                    &store,
                    "shared",
                    &patches(&tag, t + 1),
                    Some(emb("m1", tag.as_bytes())),
                )
                .await;
                shared.push(rec.patches_version);
            }
            (versions, shared)
        }));
    }
    let (mut versions, mut shared_versions) = (Vec::new(), Vec::new());
    for t in tasks {
        let (own, shared) = t.await.expect("task panicked");
        versions.extend(own);
        shared_versions.extend(shared);
    }
    let elapsed = started.elapsed();
    println!("80 concurrent register_sku calls (8 tasks): {elapsed:?}");
    assert_eq!(store.count_skus().await.unwrap(), 41);
    let unique: BTreeSet<i64> = versions.iter().chain(&shared_versions).copied().collect();
    assert_eq!(unique.len(), 80, "every write got its own version");

    // The shared SKU is one writer's complete state: its patches and embedding agree.
    let (v, shared_patches) = store.get_patches("shared").await.unwrap().unwrap();
    let last_shared = shared_versions.iter().max().copied();
    assert_eq!(Some(v), last_shared, "the last committed replace wins");
    let tag = String::from_utf8(shared_patches[0].clone()).unwrap();
    let tag = tag.split('-').next().unwrap().to_owned();
    let t: usize = tag[1..].parse().unwrap();
    assert_eq!(shared_patches, patches(&tag, t + 1));
    assert_eq!(
        bytes(store.get_embeddings(&ids(&["shared"]), "m1").await.unwrap()),
        vec![Some(tag.into_bytes())]
    );
    for t in 0..8 {
        let rec = store.get_sku(&format!("t{t}-4")).await.unwrap().unwrap();
        assert_eq!((rec.patch_count, rec.model_id.as_deref()), (3, Some("m1")));
    }
}

async fn cache_returns_bytes_identical_to_database(db: &TestDb) {
    let store = db.open().await;
    let mut expected = Vec::new();
    let mut sku_ids = Vec::new();
    for i in 0..10u32 {
        // Different sizes, including empty and larger than a SQLite page (overflow pages).
        let data: Vec<u8> = (0..i * 1500).map(|j| (j * 31 + i) as u8).collect();
        let id = format!("sku-{i}");
        register(&store, &id, &patches(&id, 1), Some(emb("m1", &data))).await;
        expected.push(Some(data));
        sku_ids.push(id);
    }
    // Writes seed the cache; a fresh store on the same file reads through SQLite first.
    let cold = db.open().await;
    let t0 = Instant::now();
    let from_db = bytes(cold.get_embeddings(&sku_ids, "m1").await.unwrap());
    let miss_time = t0.elapsed();
    assert_eq!(cold.cache_stats().misses, 10);
    let t1 = Instant::now();
    let from_cache = bytes(cold.get_embeddings(&sku_ids, "m1").await.unwrap());
    let hit_time = t1.elapsed();
    assert_eq!(cold.cache_stats().hits, 10);
    println!("get_embeddings of 10 SKUs (0-13.5 KB): cold {miss_time:?}, cached {hit_time:?}");
    assert_eq!(from_db, expected);
    assert_eq!(from_cache, expected);
    assert_eq!(
        bytes(store.get_embeddings(&sku_ids, "m1").await.unwrap()),
        expected
    );

    // Byte-for-byte against the table itself.
    for (id, want) in sku_ids.iter().zip(&expected) {
        let raw_bytes: Vec<u8> = db
            .scalar(
                "SELECT data FROM embeddings WHERE sku_id = $1 AND model_id = 'm1'",
                id,
            )
            .await;
        assert_eq!(Some(&raw_bytes), want.as_ref());
    }

    // Duplicates and order follow the request; a cache smaller than the request stays correct.
    let tiny = db.open_with_cache(3).await;
    let order = ids(&["sku-9", "sku-0", "sku-9", "sku-4"]);
    let want = vec![
        expected[9].clone(),
        expected[0].clone(),
        expected[9].clone(),
        expected[4].clone(),
    ];
    for _ in 0..3 {
        assert_eq!(
            bytes(tiny.get_embeddings(&order, "m1").await.unwrap()),
            want
        );
        assert_eq!(
            bytes(tiny.get_embeddings(&sku_ids, "m1").await.unwrap()),
            expected
        );
    }
    assert!(tiny.cache_len() <= 3);
}

async fn concurrent_appends_from_two_instances_one_wins_the_other_conflicts(db: &TestDb) {
    // Two instances (replicas) read the same version, embed, and append at the same moment.
    let a = db.open().await;
    let b = db.open().await;
    let rec = register(&a, "sku", &patches("base", 2), Some(emb("m1", b"base"))).await;
    for round in 0..5 {
        let (version, before) = a.get_patches("sku").await.unwrap().unwrap();
        let (pa, pb) = (
            patches(&format!("a{round}"), 1),
            patches(&format!("b{round}"), 1),
        );
        let append = |store: &Store, p: &[Vec<u8>], tag: &'static str| {
            let store = store.clone();
            let p = p.to_vec();
            tokio::spawn(async move {
                store
                    .add_patches(AddPatches {
                        sku_id: "sku",
                        patches: &p,
                        expected_version: version,
                        max_total: 32,
                        embedding: Some(emb("m1", tag.as_bytes())),
                    })
                    .await
            })
        };
        let (ra, rb) = (append(&a, &pa, "A"), append(&b, &pb, "B"));
        let (ra, rb) = (ra.await.unwrap(), rb.await.unwrap());
        let (winner, winner_tag) = match (&ra, &rb) {
            (Ok(_), Err(StoreError::Conflict(_))) => (&pa, "A"),
            (Err(StoreError::Conflict(_)), Ok(_)) => (&pb, "B"),
            other => panic!("round {round}: want exactly one Ok and one Conflict, got {other:?}"),
        };
        // No lost update, no half-written SKU: the winner's patch on top of the old set, and
        // the winner's embedding, seen the same through both instances.
        let (v2, after) = b.get_patches("sku").await.unwrap().unwrap();
        assert!(v2 > version);
        assert_eq!(after, [before, winner.clone()].concat(), "round {round}");
        for s in [&a, &b] {
            assert_eq!(
                bytes(s.get_embeddings(&ids(&["sku"]), "m1").await.unwrap()),
                vec![Some(winner_tag.as_bytes().to_vec())]
            );
        }
    }
    let end = b.get_sku("sku").await.unwrap().unwrap();
    assert_eq!(end.patch_count, 2 + 5);
    assert_eq!(end.created_at_ms, rec.created_at_ms);
}

async fn instances_opening_at_once_migrate_once(db: &TestDb) {
    // Replicas starting together on an empty database: every one opens, the schema exists once.
    // SQLite serves one process (sqlx takes no migration lock there): its instances open in turn.
    if db.kind() == BackendKind::Sqlite {
        db.open().await.close().await;
    }
    let opened = futures_join_all((0..4).map(|_| {
        let cfg = db.config(16);
        tokio::spawn(async move { Store::open(&cfg).await })
    }))
    .await;
    let stores: Vec<Store> = opened
        .into_iter()
        .map(|r| r.unwrap().expect("concurrent open"))
        .collect();
    register(&stores[0], "x", &patches("x", 1), None).await;
    for s in &stores {
        assert_eq!(s.count_skus().await.unwrap(), 1);
    }
    let applied = db
        .count("SELECT COUNT(*) FROM _sqlx_migrations WHERE $1 <> ''", "-")
        .await;
    let expected = match db.kind() {
        BackendKind::Sqlite => 2,
        BackendKind::Postgres => 1,
    };
    assert_eq!(applied, expected, "each migration recorded once");
}

/// Awaits every handle in order (tokio has no join_all and this crate does not pull `futures`).
async fn futures_join_all<T>(
    handles: impl Iterator<Item = tokio::task::JoinHandle<T>>,
) -> Vec<Result<T, tokio::task::JoinError>> {
    let handles: Vec<_> = handles.collect();
    let mut out = Vec::with_capacity(handles.len());
    for h in handles {
        out.push(h.await);
    }
    out
}

async fn embedding_claims_go_to_one_caller_until_they_expire(db: &TestDb) {
    let a = db.open().await;
    let b = db.open().await;
    let rec = register(&a, "sku", &patches("p", 1), None).await;
    let claim = |timeout_ms: u64, version: i64| Claim {
        sku_id: "sku",
        model_id: "m-new",
        patches_version: version,
        timeout: Duration::from_millis(timeout_ms),
    };
    let v = rec.patches_version;
    assert!(a.claim_embedding(claim(60_000, v)).await.unwrap());
    assert!(!b.claim_embedding(claim(60_000, v)).await.unwrap(), "held");
    assert!(
        !a.claim_embedding(claim(60_000, v)).await.unwrap(),
        "held, also for its holder"
    );
    // Another model is another claim.
    assert!(b
        .claim_embedding(Claim {
            model_id: "m-other",
            ..claim(60_000, v)
        })
        .await
        .unwrap());
    // Expired: the next caller takes it over.
    tokio::time::sleep(Duration::from_millis(20)).await;
    assert!(
        b.claim_embedding(claim(10, v)).await.unwrap(),
        "expired claim taken over"
    );
    assert!(!a.claim_embedding(claim(60_000, v)).await.unwrap());
    // A new patch set makes the old claim moot.
    let rec2 = register(&b, "sku", &patches("q", 2), None).await;
    assert!(a
        .claim_embedding(claim(60_000, rec2.patches_version))
        .await
        .unwrap());
    // Unknown SKUs cannot be claimed; deleting a SKU drops its claims.
    assert!(!a
        .claim_embedding(Claim {
            sku_id: "ghost",
            ..claim(60_000, 1)
        })
        .await
        .unwrap());
    assert!(a.delete_sku("sku").await.unwrap());
    assert_eq!(
        db.count(
            "SELECT COUNT(*) FROM embedding_claims WHERE sku_id = $1",
            "sku"
        )
        .await,
        0
    );
}

/// A backup's SKU restored as it was (timestamps kept, fresh version, no embedding); an existing
/// id refused, skipped or replaced, the replaced one's embeddings gone from database and cache.
async fn restore_keeps_timestamps_takes_fresh_versions_and_honours_on_existing(db: &TestDb) {
    let store = db.open().await;
    let old = register(&store, "a", &patches("old", 2), Some(emb("m1", b"EMB"))).await;
    let new = patches("new", 3);
    let restore = |sku_id, on_existing| RestoreSku {
        sku_id,
        display_name: "restored",
        patches: &new,
        created_at_ms: 1_600_000_000_000,
        updated_at_ms: 1_600_000_000_500,
        on_existing,
    };

    let Restored::Created(b) = store
        .restore_sku(restore("b", OnExisting::Refuse))
        .await
        .unwrap()
    else {
        panic!("b is new")
    };
    assert_eq!(
        (
            b.display_name.as_str(),
            b.patch_count,
            b.model_id.as_deref()
        ),
        ("restored", 3, None)
    );
    assert_eq!(
        (b.created_at_ms, b.updated_at_ms),
        (1_600_000_000_000, 1_600_000_000_500)
    );
    assert!(b.patches_version > old.patches_version, "a fresh version");
    assert_eq!(
        store.get_patches("b").await.unwrap(),
        Some((b.patches_version, patches("new", 3)))
    );

    let err = store
        .restore_sku(restore("a", OnExisting::Refuse))
        .await
        .unwrap_err();
    assert!(matches!(err, StoreError::Conflict(_)), "{err}");
    assert_eq!(
        store
            .restore_sku(restore("a", OnExisting::Skip))
            .await
            .unwrap(),
        Restored::Skipped
    );
    assert_eq!(store.get_sku("a").await.unwrap(), Some(old.clone()));

    let Restored::Replaced(a) = store
        .restore_sku(restore("a", OnExisting::Replace))
        .await
        .unwrap()
    else {
        panic!("a exists")
    };
    assert!(a.patches_version > b.patches_version);
    assert_eq!(
        (a.display_name.as_str(), a.created_at_ms),
        ("restored", 1_600_000_000_000)
    );
    assert_eq!(
        store.get_patches("a").await.unwrap().unwrap().1,
        patches("new", 3)
    );
    assert_eq!(
        bytes(store.get_embeddings(&ids(&["a"]), "m1").await.unwrap()),
        vec![None],
        "the replaced patch set's embedding is gone, cache included"
    );
    assert_eq!(
        db.count("SELECT COUNT(*) FROM embeddings WHERE sku_id = $1", "a")
            .await,
        0
    );
}

on_both_backends!(
    lifecycle_register_get_list_delete,
    register_again_replaces_patches_keeps_created_at_and_drops_embeddings,
    add_patches_enforces_limit_version_and_existence,
    failed_add_patches_leaves_data_and_cache_intact,
    pagination_visits_each_sku_once_in_order_while_inserting,
    everything_survives_reopening_the_file,
    delete_cascades_to_patches_and_embeddings,
    stale_embedding_never_served_after_patch_change,
    concurrent_registrations_all_succeed,
    cache_returns_bytes_identical_to_database,
    concurrent_appends_from_two_instances_one_wins_the_other_conflicts,
    instances_opening_at_once_migrate_once,
    embedding_claims_go_to_one_caller_until_they_expire,
    restore_keeps_timestamps_takes_fresh_versions_and_honours_on_existing,
);
