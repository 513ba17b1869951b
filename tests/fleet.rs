//! Fleet mode end to end: two real `skupatch serve` processes on one real PostgreSQL, then behind a
//! real nginx as gRPC proxy, then with the database stopped and started under them.
//!
//! Needs SKUPATCH_TEST_POSTGRES_URL (a superuser URL), and for the restart phase
//! SKUPATCH_TEST_POSTGRES_DIR (the directory `scripts/pg_tmp.sh init` made); the proxy phase needs
//! nginx on the PATH (or /usr/sbin) and grpcurl at target/tools/grpcurl. `.ci/run` provides all
//! of them; under CI=true a missing one fails the test instead of skipping it.

mod support;

#[path = "support/images.rs"]
mod images;
use images::{patches, png, scene};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use base64::Engine as _;
use skupatch::proto::segmenter_client::SegmenterClient;
use skupatch::proto::sku_registry_client::SkuRegistryClient;
use skupatch::proto::*;
use sqlx::Connection;
use tempfile::TempDir;
use tonic::transport::Channel;
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

fn in_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v == "true")
}

/// Something a phase needs; None (after saying so) to skip the phase locally, a panic in CI.
fn required<T>(what: &str, found: Option<T>) -> Option<T> {
    if found.is_none() {
        if in_ci() {
            panic!("CI=true but {what} is missing");
        }
        eprintln!("SKIPPED phase: {what} is missing");
    }
    found
}

/// One `skupatch serve` child process; killed on drop.
struct Replica {
    name: &'static str,
    addr: String,
    child: Child,
    log: PathBuf,
}

impl Replica {
    fn spawn(name: &'static str, database: &str, dir: &Path) -> Replica {
        let port = free_port();
        let addr = format!("127.0.0.1:{port}");
        let log = dir.join(format!("{name}.log"));
        let out = std::fs::File::create(&log).unwrap();
        let child = Command::new(env!("CARGO_BIN_EXE_skupatch"))
            .args(["serve", "--listen", &addr, "--database", database])
            .arg("--model")
            .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("models/cpu"))
            .args(["--health-check-interval-ms", "200", "--threads", "1"])
            .env_remove("SKUPATCH_DATABASE")
            .stdout(out.try_clone().unwrap())
            .stderr(out)
            .spawn()
            .expect("spawn skupatch serve");
        Replica {
            name,
            addr,
            child,
            log,
        }
    }

    fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    fn log_tail(&self) -> String {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(30)..].join("\n")
    }

    async fn channel(&self) -> Channel {
        channel(&self.url()).await
    }

    async fn health(&self) -> Option<ServingStatus> {
        let mut client = HealthClient::new(self.channel().await);
        let resp = client
            .check(HealthCheckRequest {
                service: String::new(),
            })
            .await
            .ok()?;
        ServingStatus::try_from(resp.into_inner().status).ok()
    }

    /// Waits until health reports `want`; how long that took.
    async fn wait_health(&mut self, want: ServingStatus, within: Duration) -> Duration {
        let started = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                panic!("{} exited ({status}):\n{}", self.name, self.log_tail());
            }
            if self.health().await == Some(want) {
                return started.elapsed();
            }
            assert!(
                started.elapsed() < within,
                "{} not {want:?} within {within:?}:\n{}",
                self.name,
                self.log_tail()
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    async fn registry(&self) -> SkuRegistryClient<Channel> {
        SkuRegistryClient::new(self.channel().await).max_encoding_message_size(64 << 20)
    }

    async fn segmenter(&self) -> SegmenterClient<Channel> {
        SegmenterClient::new(self.channel().await).max_decoding_message_size(64 << 20)
    }
}

impl Drop for Replica {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A lazily connecting channel: a replica that is down yields an error per call, not here.
async fn channel(url: &str) -> Channel {
    Channel::from_shared(url.to_owned())
        .unwrap()
        .connect_timeout(Duration::from_secs(2))
        .connect_lazy()
}

/// The bin image, as PNG.
fn scene_png() -> Vec<u8> {
    png(&scene(200))
}

fn segment_req(image: &[u8], sku: &str) -> SegmentRequest {
    SegmentRequest {
        image: image.to_vec(),
        sku_ids: vec![sku.to_owned()],
        score_threshold: 0.01,
        max_instances: 0,
        independent_skus: false,
        mirror: false,
    }
}

/// What identifies a Segment answer: the model and every instance's score and box, bit for bit.
fn fingerprint(r: &SegmentResponse) -> (String, Vec<(String, u32, [u32; 4])>) {
    let inst = r
        .instances
        .iter()
        .map(|i| {
            let b = i.r#box.unwrap_or_default();
            (
                i.sku_id.clone(),
                i.score.to_bits(),
                [b.x, b.y, b.width, b.height].map(f32::to_bits),
            )
        })
        .collect();
    (r.model_id.clone(), inst)
}

async fn segment(replica: &Replica, image: &[u8], sku: &str) -> SegmentResponse {
    replica
        .segmenter()
        .await
        .segment(segment_req(image, sku))
        .await
        .unwrap_or_else(|e| panic!("Segment on {}: {e}", replica.name))
        .into_inner()
}

async fn get_sku(replica: &Replica, sku: &str) -> Result<Sku, tonic::Status> {
    replica
        .registry()
        .await
        .get_sku(GetSkuRequest { sku_id: sku.into() })
        .await
        .map(|r| r.into_inner())
}

/// The database's own view: (patches_version of the SKU, versions of its embeddings).
async fn db_versions(url: &str, sku: &str) -> (i64, Vec<i64>) {
    let mut conn = sqlx::PgConnection::connect(url).await.unwrap();
    let v: i64 = sqlx::query_scalar("SELECT patches_version FROM skus WHERE sku_id = $1")
        .bind(sku)
        .fetch_one(&mut conn)
        .await
        .unwrap();
    let e: Vec<i64> =
        sqlx::query_scalar("SELECT patches_version FROM embeddings WHERE sku_id = $1")
            .bind(sku)
            .fetch_all(&mut conn)
            .await
            .unwrap();
    (v, e)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn two_replicas_share_one_postgres_registry() {
    let Some(admin) = support::postgres_admin_url("two_replicas_share_one_postgres_registry")
    else {
        return;
    };
    let db = support::fresh_database(&admin).await;
    let dir = TempDir::new().unwrap();
    let mut a = Replica::spawn("replica-a", &db, dir.path());
    let mut b = Replica::spawn("replica-b", &db, dir.path());
    let ready_a = a
        .wait_health(ServingStatus::Serving, Duration::from_secs(240))
        .await;
    let ready_b = b
        .wait_health(ServingStatus::Serving, Duration::from_secs(240))
        .await;
    println!("both replicas SERVING (a after {ready_a:?}, b {ready_b:?} later)");
    let image = scene_png();

    // Register on A, segment on B (B never saw the SKU before: it reads it from PostgreSQL).
    let sku = a
        .registry()
        .await
        .register_sku(RegisterSkuRequest {
            sku_id: "fleet-sku".into(),
            patches: patches(3, 200),
            display_name: "fleet SKU".into(),
        })
        .await
        .expect("RegisterSku on A")
        .into_inner();
    assert_eq!(sku.patch_count, 3);
    let on_b = segment(&b, &image, "fleet-sku").await;
    assert_eq!(on_b.model_id, sku.model_id);
    assert!(!on_b.instances.is_empty(), "instances at threshold 0.01");
    let before = fingerprint(&on_b);
    // A answers the same (same embedding), and now holds it in its memory cache.
    assert_eq!(fingerprint(&segment(&a, &image, "fleet-sku").await), before);

    // AddPatches on B; A must answer with the new patch count and the new embedding at once,
    // although its cache still holds the old one.
    let added = b
        .registry()
        .await
        .add_patches(AddPatchesRequest {
            sku_id: "fleet-sku".into(),
            patches: patches(2, 90),
        })
        .await
        .expect("AddPatches on B")
        .into_inner();
    assert_eq!(added.patch_count, 5);
    assert_eq!(get_sku(&a, "fleet-sku").await.unwrap().patch_count, 5);
    let after_on_a = fingerprint(&segment(&a, &image, "fleet-sku").await);
    let after_on_b = fingerprint(&segment(&b, &image, "fleet-sku").await);
    assert_eq!(
        after_on_a, after_on_b,
        "both replicas use the same embedding"
    );
    assert_ne!(after_on_a, before, "A no longer uses the 3-patch embedding");
    let (version, embedded) = db_versions(&db, "fleet-sku").await;
    assert_eq!(
        embedded,
        vec![version],
        "one embedding row, of the current patch set"
    );
    let mut conn = sqlx::PgConnection::connect(&db).await.unwrap();
    let bytes: i32 = sqlx::query_scalar("SELECT octet_length(data) FROM embeddings")
        .fetch_one(&mut conn)
        .await
        .unwrap();
    println!("one SKU's embedding in PostgreSQL: {bytes} bytes");

    // Two replicas appending to one SKU at the same moment: no lost update; a loser gets ABORTED.
    let (mut ra, mut rb) = (a.registry().await, b.registry().await);
    let req = |hue| AddPatchesRequest {
        sku_id: "fleet-sku".into(),
        patches: patches(1, hue),
    };
    let (res_a, res_b) = tokio::join!(ra.add_patches(req(30)), rb.add_patches(req(160)));
    let ok = [&res_a, &res_b].iter().filter(|r| r.is_ok()).count();
    for r in [&res_a, &res_b] {
        if let Err(e) = r {
            assert_eq!(e.code(), Code::Aborted, "{e}");
        }
    }
    assert!(ok >= 1, "{res_a:?} {res_b:?}");
    println!(
        "concurrent AddPatches on A and B: {ok} succeeded, {} ABORTED",
        2 - ok
    );
    let count = get_sku(&b, "fleet-sku").await.unwrap().patch_count;
    assert_eq!(
        count as usize,
        5 + ok,
        "every successful append is there, nothing else"
    );
    let (version, embedded) = db_versions(&db, "fleet-sku").await;
    assert_eq!(embedded, vec![version]);

    // DeleteSku on A; B answers NOT_FOUND at once, for reads and for Segment.
    let deleted = a
        .registry()
        .await
        .delete_sku(DeleteSkuRequest {
            sku_id: "fleet-sku".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(deleted.deleted);
    assert_eq!(
        get_sku(&b, "fleet-sku").await.unwrap_err().code(),
        Code::NotFound
    );
    let gone = b
        .segmenter()
        .await
        .segment(segment_req(&image, "fleet-sku"))
        .await
        .unwrap_err();
    assert_eq!(gone.code(), Code::NotFound, "{gone}");

    // A SKU for the next phases.
    a.registry()
        .await
        .register_sku(RegisterSkuRequest {
            sku_id: "bin-sku".into(),
            patches: patches(2, 200),
            display_name: "bin SKU".into(),
        })
        .await
        .expect("RegisterSku");

    behind_nginx(&a, &b, &image, dir.path()).await;
    database_restart(&mut a, &mut b, &image).await;
}

/// Both replicas behind a real nginx (`grpc_pass`): grpcurl lists the services and runs Segment
/// through it, and nginx's log shows that both replicas answered.
async fn behind_nginx(a: &Replica, b: &Replica, image: &[u8], dir: &Path) {
    let nginx = ["/usr/sbin/nginx", "/usr/local/sbin/nginx"]
        .into_iter()
        .map(PathBuf::from)
        .find(|p| p.exists());
    let Some(nginx) = required("nginx (apt-get install nginx-light)", nginx) else {
        return;
    };
    let grpcurl = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/tools/grpcurl");
    let Some(grpcurl) = required(
        "target/tools/grpcurl (scripts/fetch_grpcurl.sh)",
        Some(grpcurl).filter(|p| p.exists()),
    ) else {
        return;
    };
    let ngx = dir.join("nginx");
    std::fs::create_dir_all(ngx.join("tmp")).unwrap();
    // Workers run as an unprivileged user when nginx starts as root: let them write temp files.
    use std::os::unix::fs::PermissionsExt;
    for d in [ngx.clone(), ngx.join("tmp")] {
        std::fs::set_permissions(&d, std::fs::Permissions::from_mode(0o777)).unwrap();
    }
    let port = free_port();
    let conf = ngx.join("nginx.conf");
    let d = ngx.display();
    std::fs::write(
        &conf,
        format!(
            "daemon off;
worker_processes 1;
pid {d}/nginx.pid;
error_log {d}/error.log info;
events {{ worker_connections 256; }}
http {{
    log_format upstream '$request $status upstream=$upstream_addr';
    access_log {d}/access.log upstream;
    client_body_temp_path {d}/tmp;
    proxy_temp_path {d}/tmp;
    fastcgi_temp_path {d}/tmp;
    uwsgi_temp_path {d}/tmp;
    scgi_temp_path {d}/tmp;
    client_max_body_size 64m;
    upstream skupatch {{
        server {};
        server {};
    }}
    server {{
        listen 127.0.0.1:{port} http2;
        location / {{
            grpc_pass grpc://skupatch;
        }}
    }}
}}
",
            a.addr, b.addr
        ),
    )
    .unwrap();
    let mut proxy = Command::new(&nginx)
        .arg("-c")
        .arg(&conf)
        .arg("-p")
        .arg(&ngx)
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start nginx");
    let proxy_addr = format!("127.0.0.1:{port}");
    let grpcurl_run = |args: &[&str], stdin: Option<String>| -> (bool, String) {
        let mut cmd = Command::new(&grpcurl);
        cmd.args(["-plaintext", "-max-msg-sz", "67108864"]);
        cmd.args(args);
        cmd.stdin(if stdin.is_some() {
            Stdio::piped()
        } else {
            Stdio::null()
        });
        cmd.stdout(Stdio::piped()).stderr(Stdio::piped());
        let mut child = cmd.spawn().expect("run grpcurl");
        if let Some(body) = stdin {
            use std::io::Write;
            child
                .stdin
                .take()
                .unwrap()
                .write_all(body.as_bytes())
                .unwrap();
        }
        let out = child.wait_with_output().unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        (out.status.success(), text)
    };

    let mut listed = (false, String::new());
    for _ in 0..50 {
        listed = grpcurl_run(&[&proxy_addr, "list"], None);
        if listed.0 {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(listed.0, "grpcurl list through nginx: {}", listed.1);
    for service in [
        "skupatch.v1.SkuRegistry",
        "skupatch.v1.Segmenter",
        "grpc.health.v1.Health",
    ] {
        assert!(
            listed.1.lines().any(|l| l.trim() == service),
            "{service} not listed through nginx:\n{}",
            listed.1
        );
    }
    let health = grpcurl_run(&[&proxy_addr, "grpc.health.v1.Health/Check"], None);
    assert!(health.0 && health.1.contains("SERVING"), "{}", health.1);

    let body = serde_json::json!({
        "image": base64::engine::general_purpose::STANDARD.encode(image),
        "sku_ids": ["bin-sku"],
        "score_threshold": 0.01,
    })
    .to_string();
    for i in 0..2 {
        let (ok, out) = grpcurl_run(
            &["-d", "@", &proxy_addr, "skupatch.v1.Segmenter/Segment"],
            Some(body.clone()),
        );
        assert!(ok, "grpcurl Segment {i} through nginx: {out}");
        let resp: serde_json::Value = serde_json::from_str(&out).expect("grpcurl prints JSON");
        assert_eq!(resp["imageWidth"], 640, "{out}");
        assert!(
            resp["instances"].as_array().is_some_and(|v| !v.is_empty()),
            "{out}"
        );
    }
    // A gRPC client on one HTTP/2 connection to nginx: its calls (streams) are balanced one by
    // one, so consecutive Segment calls reach both replicas, and all answer alike.
    let mut through_proxy = SegmenterClient::new(channel(&format!("http://{proxy_addr}")).await)
        .max_decoding_message_size(64 << 20);
    let mut answers = Vec::new();
    for _ in 0..4 {
        let r = through_proxy
            .segment(segment_req(image, "bin-sku"))
            .await
            .expect("Segment through nginx")
            .into_inner();
        answers.push(fingerprint(&r));
    }
    assert!(
        answers.windows(2).all(|w| w[0] == w[1]),
        "replicas disagree"
    );
    let _ = proxy.kill();
    let _ = proxy.wait();
    let log = std::fs::read_to_string(ngx.join("access.log")).unwrap_or_default();
    let segment_lines: Vec<&str> = log.lines().filter(|l| l.contains("/Segment ")).collect();
    assert_eq!(segment_lines.len(), 6, "{log}");
    assert!(segment_lines.iter().all(|l| l.contains(" 200 ")), "{log}");
    for r in [a, b] {
        assert!(
            segment_lines.iter().any(|l| l.contains(&r.addr)),
            "{} answered no Segment through nginx:\n{log}",
            r.name
        );
    }
    println!("nginx: grpcurl list, health and Segment; 4 client calls spread over both replicas");
}

/// The database stopped under both replicas: health NOT_SERVING and calls UNAVAILABLE within
/// seconds (no hang); started again: both recover by themselves.
async fn database_restart(a: &mut Replica, b: &mut Replica, image: &[u8]) {
    let pg_dir = std::env::var("SKUPATCH_TEST_POSTGRES_DIR").ok();
    let Some(pg_dir) = required(
        "SKUPATCH_TEST_POSTGRES_DIR (the scripts/pg_tmp.sh directory)",
        pg_dir,
    ) else {
        return;
    };
    let stopped = StoppedDatabase::stop(&pg_dir);
    for r in [&mut *a, &mut *b] {
        let t = r
            .wait_health(ServingStatus::NotServing, Duration::from_secs(10))
            .await;
        println!("{}: NOT_SERVING {t:?} after the database stopped", r.name);
    }
    for r in [&*a, &*b] {
        let t = Instant::now();
        let e = get_sku(r, "bin-sku").await.unwrap_err();
        assert_eq!(e.code(), Code::Unavailable, "{e}");
        let e = r
            .segmenter()
            .await
            .segment(segment_req(image, "bin-sku"))
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::Unavailable, "{e}");
        let took = t.elapsed();
        assert!(took < Duration::from_secs(3), "{}: {took:?}", r.name);
        println!("{}: GetSku and Segment UNAVAILABLE in {took:?}", r.name);
    }
    drop(stopped);
    for r in [&mut *a, &mut *b] {
        let t = r
            .wait_health(ServingStatus::Serving, Duration::from_secs(15))
            .await;
        println!("{}: SERVING again {t:?} after the database started", r.name);
    }
    assert_eq!(get_sku(a, "bin-sku").await.unwrap().patch_count, 2);
    assert!(!segment(b, image, "bin-sku").await.instances.is_empty());
}

/// The test database stopped; started again when dropped, also when the test panics.
struct StoppedDatabase<'a> {
    dir: &'a str,
}

impl<'a> StoppedDatabase<'a> {
    fn stop(dir: &'a str) -> Self {
        pg_tmp("stop", dir);
        Self { dir }
    }
}

impl Drop for StoppedDatabase<'_> {
    fn drop(&mut self) {
        pg_tmp("start", self.dir);
    }
}

fn pg_tmp(cmd: &str, dir: &str) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/pg_tmp.sh");
    let status = Command::new("bash")
        .arg(script)
        .args([cmd, dir])
        .status()
        .expect("run scripts/pg_tmp.sh");
    assert!(status.success(), "pg_tmp.sh {cmd} {dir}: {status}");
}
