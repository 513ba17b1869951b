//! TLS: with --tls-cert/--tls-key the server speaks only TLS; a client trusting the certificate works,
//! a plaintext client does not. The certificate is made by `openssl` for this test.

use std::path::Path;
use std::process::Command;

use skupatch::api;
use skupatch::config::ServeConfig;
use skupatch::proto::sku_registry_client::SkuRegistryClient;
use skupatch::proto::ListSkusRequest;
use tonic::transport::{Certificate, Channel, ClientTlsConfig};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_serves_trusting_clients_only() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (ca, cert, key) = (d.join("ca.pem"), d.join("cert.pem"), d.join("key.pem"));
    std::fs::write(d.join("ext.cnf"), "subjectAltName=DNS:localhost\n").unwrap();
    // A throwaway CA, and a leaf certificate for localhost signed by it.
    let ec = [
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:prime256v1",
        "-nodes",
    ];
    openssl(
        d,
        &[
            "req",
            "-x509",
            "-days",
            "1",
            "-subj",
            "/CN=skupatch test CA",
            "-keyout",
            "ca.key",
            "-out",
            "ca.pem",
        ],
        &ec,
    );
    openssl(
        d,
        &[
            "req",
            "-subj",
            "/CN=localhost",
            "-keyout",
            "key.pem",
            "-out",
            "leaf.csr",
        ],
        &ec,
    );
    openssl(
        d,
        &[
            "x509",
            "-req",
            "-in",
            "leaf.csr",
            "-CA",
            "ca.pem",
            "-CAkey",
            "ca.key",
            "-CAcreateserial",
            "-days",
            "1",
        ],
        &["-extfile", "ext.cnf", "-out", "cert.pem"],
    );

    let mut cfg = ServeConfig::defaults();
    cfg.listen = "127.0.0.1:0".parse().unwrap();
    cfg.database = format!("sqlite://{}?mode=rwc", dir.path().join("t.db").display());
    cfg.model = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/cpu");
    cfg.tls_cert = Some(cert.clone());
    cfg.tls_key = Some(key);
    let server = api::start(cfg, std::future::pending()).await.unwrap();
    server.ready().await.unwrap();

    let tls = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(std::fs::read(&ca).unwrap()))
        .domain_name("localhost");
    let ch = Channel::from_shared(format!("https://{}", server.addr))
        .unwrap()
        .tls_config(tls)
        .unwrap()
        .connect()
        .await
        .expect("TLS connection");
    SkuRegistryClient::new(ch)
        .list_skus(ListSkusRequest::default())
        .await
        .expect("call over TLS");

    let plain = Channel::from_shared(format!("http://{}", server.addr))
        .unwrap()
        .connect()
        .await;
    let refused = match plain {
        Err(_) => true,
        Ok(ch) => SkuRegistryClient::new(ch)
            .list_skus(ListSkusRequest::default())
            .await
            .is_err(),
    };
    assert!(
        refused,
        "a plaintext client must not get an answer from a TLS server"
    );
    server.shutdown().await.unwrap();
}

fn openssl(dir: &Path, args: &[&str], more: &[&str]) {
    let out = Command::new("openssl")
        .current_dir(dir)
        .args(args)
        .args(more)
        .output()
        .expect("openssl is needed to make test certificates");
    assert!(
        out.status.success(),
        "openssl {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}
