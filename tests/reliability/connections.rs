//! Hostile connections: many idle ones, uploads that stall, clients that never read their response,
//! peers that stop answering, calls cancelled midway. The server keeps serving everyone else.

use std::time::Duration;

use bytes::Bytes;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

use crate::common::*;

/// A gRPC unary request's HTTP/2 head for `method` (`/skupatch.v1.Segmenter/Segment`).
fn grpc_head(addr: &str, method: &str) -> http::Request<()> {
    http::Request::builder()
        .method("POST")
        .uri(format!("http://{addr}{method}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(())
        .unwrap()
}

/// The 5-byte gRPC frame prefix + message.
fn grpc_frame(msg: &[u8]) -> Bytes {
    let mut out = vec![0u8];
    out.extend_from_slice(&(msg.len() as u32).to_be_bytes());
    out.extend_from_slice(msg);
    Bytes::from(out)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_connections_do_not_stop_service() {
    use prost::Message;

    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(&dir.path().join("t.db"));
    // Short keepalive so a peer that stops answering pings is seen to be dropped within the test.
    cfg.limits.http2_keepalive_interval_s = 1;
    cfg.limits.http2_keepalive_timeout_s = 1;
    cfg.limits.shutdown_drain_ms = 0;
    cfg.limits.shutdown_grace_s = 2;
    let server = start(cfg).await;
    let addr = server.addr.to_string();
    let ch = channel(&addr).await.unwrap();
    registry(&ch)
        .register_sku(register("c-0", vec![patch(1)]))
        .await
        .unwrap();
    let skus = vec!["c-0".to_string()];
    let img = scene();
    let segment_bytes = segment_req(img.clone(), &skus).encode_to_vec();

    // 200 idle TCP connections that never speak, and 20 idle HTTP/2 channels.
    let mut idle_tcp = Vec::new();
    for _ in 0..200 {
        idle_tcp.push(TcpStream::connect(&addr).await.unwrap());
    }
    let mut idle_channels = Vec::new();
    for _ in 0..20 {
        idle_channels.push(channel(&addr).await.unwrap());
    }

    // A peer that completes the HTTP/2 preface and then never reads: keepalive pings go unanswered
    // and the server drops it.
    let mut frozen = TcpStream::connect(&addr).await.unwrap();
    frozen
        .write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n\x00\x00\x00\x04\x00\x00\x00\x00\x00")
        .await
        .unwrap();

    // Uploads that stall: the head and half the message, then nothing, on 3 connections x 10 streams.
    let mut stalled = Vec::new();
    for _ in 0..3 {
        let tcp = TcpStream::connect(&addr).await.unwrap();
        let (send, conn) = h2::client::handshake(tcp).await.unwrap();
        tokio::spawn(conn);
        let mut send = send.ready().await.unwrap();
        for _ in 0..10 {
            let (resp, mut body) = send
                .send_request(grpc_head(&addr, "/skupatch.v1.Segmenter/Segment"), false)
                .unwrap();
            let frame = grpc_frame(&segment_bytes);
            body.send_data(frame.slice(..frame.len() / 2), false)
                .unwrap();
            stalled.push((resp, body));
            send = send.ready().await.unwrap();
        }
    }

    // Clients that never read their responses: a zero flow-control window, so the server can send
    // no response data at all, 10 complete Segment calls each.
    let mut unread = Vec::new();
    for _ in 0..2 {
        let tcp = TcpStream::connect(&addr).await.unwrap();
        let (send, conn) = h2::client::Builder::new()
            .initial_window_size(0)
            .handshake::<_, Bytes>(tcp)
            .await
            .unwrap();
        tokio::spawn(conn);
        let mut send = send.ready().await.unwrap();
        for _ in 0..10 {
            let (resp, mut body) = send
                .send_request(grpc_head(&addr, "/skupatch.v1.Segmenter/Segment"), false)
                .unwrap();
            body.send_data(grpc_frame(&segment_bytes), true).unwrap();
            unread.push(resp);
            send = send.ready().await.unwrap();
        }
    }

    // Calls cancelled midway, at different moments.
    for i in 0..10u64 {
        let mut c = segmenter(&ch);
        let req = segment_req(img.clone(), &skus);
        let h = tokio::spawn(async move { c.segment(req).await });
        tokio::time::sleep(Duration::from_millis(3 * i)).await;
        h.abort();
    }

    // Meanwhile a well-behaved client is served, repeatedly.
    for _ in 0..3 {
        let resp = segmenter(&ch)
            .segment(segment_req(img.clone(), &skus))
            .await
            .expect("a normal call failed next to hostile clients")
            .into_inner();
        assert_eq!(resp.image_width, 640);
    }
    let fresh = channel(&addr).await.unwrap();
    registry(&fresh)
        .get_sku(skupatch::proto::GetSkuRequest {
            sku_id: "c-0".into(),
        })
        .await
        .unwrap();

    // The frozen peer was disconnected by keepalive: reading now drains the server's frames to EOF.
    let mut buf = vec![0u8; 4096];
    let closed = tokio::time::timeout(Duration::from_secs(10), async {
        loop {
            match frozen.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(_) => {}
            }
        }
    })
    .await;
    assert!(
        closed.is_ok(),
        "the server kept a peer that never answers pings"
    );

    // Cancelled calls released their queue places.
    let t = std::time::Instant::now();
    while server.state.admission.reserved() > 0 {
        assert!(t.elapsed() < Duration::from_secs(30), "reservations leaked");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    drop((idle_tcp, idle_channels, stalled, unread));
    server.shutdown().await.unwrap();
}
