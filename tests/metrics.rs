//! The Prometheus exporter on its own port reports the service's metrics after real calls.

use std::io::{Read, Write};
use std::path::Path;

use skupatch::api;
use skupatch::config::ServeConfig;
use skupatch::proto::segmenter_client::SegmenterClient;
use skupatch::proto::sku_registry_client::SkuRegistryClient;
use skupatch::proto::{GetSkuRequest, ListSkusRequest, RegisterSkuRequest, SegmentRequest};

fn png(w: u32, h: u32, c: [u8; 3]) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        if (x / 8 + y / 8) % 2 == 0 {
            image::Rgb(c)
        } else {
            image::Rgb([20, 20, 20])
        }
    });
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .unwrap();
    out
}

fn http_get(addr: std::net::SocketAddr, path: &str) -> String {
    let mut s = std::net::TcpStream::connect(addr).expect("metrics port");
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_endpoint_reports_requests_and_queue() {
    let dir = tempfile::tempdir().unwrap();
    let metrics_addr = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap()
    };
    api::install_metrics(metrics_addr).expect("exporter");
    let mut cfg = ServeConfig::defaults();
    cfg.listen = "127.0.0.1:0".parse().unwrap();
    cfg.database = format!("sqlite://{}?mode=rwc", dir.path().join("m.db").display());
    cfg.model = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/cpu");
    let server = api::start(cfg, std::future::pending()).await.unwrap();
    server.ready().await.unwrap();
    let mut reg = SkuRegistryClient::connect(format!("http://{}", server.addr))
        .await
        .unwrap();
    reg.list_skus(ListSkusRequest::default()).await.unwrap();
    let missing = reg
        .get_sku(GetSkuRequest {
            sku_id: "nope".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(missing.code(), tonic::Code::NotFound);
    let patches = vec![png(96, 96, [200, 40, 40])];
    reg.register_sku(RegisterSkuRequest {
        sku_id: "m-1".into(),
        patches,
        display_name: String::new(),
    })
    .await
    .unwrap();
    let mut seg = SegmenterClient::connect(format!("http://{}", server.addr))
        .await
        .unwrap();
    let req = SegmentRequest {
        image: png(320, 240, [40, 200, 40]),
        sku_ids: vec!["m-1".into()],
        ..Default::default()
    };
    seg.segment(req).await.unwrap();

    let body = tokio::task::spawn_blocking(move || http_get(metrics_addr, "/metrics"))
        .await
        .unwrap();
    assert!(body.starts_with("HTTP/1.1 200"), "{body}");
    for needle in [
        r#"skupatch_requests_total{method="ListSkus",code="OK"} 1"#,
        r#"skupatch_requests_total{method="GetSku",code="NotFound"} 1"#,
        "skupatch_request_seconds_bucket",
        "skupatch_inference_seconds",
        "skupatch_batch_size",
    ] {
        assert!(body.contains(needle), "metrics lack {needle:?}:\n{body}");
    }
    server.shutdown().await.unwrap();
}
