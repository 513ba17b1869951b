//! Rolling restart with the real binary: SIGTERM while calls are in flight.

use std::time::{Duration, Instant};

use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;

use crate::common::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_drains_in_flight_calls_and_exits() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("server.log");
    let drain_ms = 1500;
    let mut server = ServerProcess::spawn(
        &dir.path().join("t.db"),
        &log,
        &[
            "--max-batch-size",
            "1",
            "--shutdown-drain-ms",
            &drain_ms.to_string(),
            // Generous: this test is about finishing; the next one bounds the exit.
            "--shutdown-grace-s",
            "600",
        ],
    );
    let ch = server.ready().await;
    let skus: Vec<String> = (0..2).map(|i| format!("r-{i}")).collect();
    for (i, s) in skus.iter().enumerate() {
        registry(&ch)
            .register_sku(register(s, vec![patch(i as u64)]))
            .await
            .unwrap();
    }
    // 4 calls x 2 SKUs = 8 forward passes at batch 1: seconds of work, so SIGTERM finds them running.
    let img = scene();
    let in_flight: Vec<_> = (0..4)
        .map(|_| {
            let mut c = segmenter(&ch);
            let req = segment_req(img.clone(), &skus);
            tokio::spawn(async move {
                let r = c.segment(req).await;
                (r, Instant::now())
            })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(300)).await;
    server.signal("TERM");
    let term = Instant::now();

    // While draining, the listener is still open: a new connection gets NOT_SERVING from health,
    // and new calls get UNAVAILABLE at once.
    let fresh = channel(&server.addr)
        .await
        .expect("the listener stays open while draining");
    let mut status = health(&fresh).await.unwrap();
    while status == ServingStatus::Serving && term.elapsed() < Duration::from_millis(500) {
        tokio::time::sleep(Duration::from_millis(10)).await;
        status = health(&fresh).await.unwrap();
    }
    assert_eq!(status, ServingStatus::NotServing);
    let err = segmenter(&fresh)
        .segment(segment_req(img.clone(), &skus[..1]))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Unavailable, "{err:?}");
    let err = registry(&fresh)
        .register_sku(register("r-new", vec![patch(99)]))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Unavailable, "{err:?}");
    assert!(
        term.elapsed() < Duration::from_millis(drain_ms),
        "the checks did not run inside the drain window; raise drain_ms"
    );

    // Every call in flight at SIGTERM finishes with its answer.
    let mut finished_after_term = 0;
    for c in in_flight {
        let (r, at) = c.await.unwrap();
        let resp = r.unwrap_or_else(|e| {
            let log = std::fs::read_to_string(&log).unwrap_or_default();
            panic!("an in-flight call failed during shutdown: {e:?}\n--- server log\n{log}")
        });
        assert_eq!(resp.into_inner().image_width, 640);
        if at > term {
            finished_after_term += 1;
        }
    }
    assert!(
        finished_after_term > 0,
        "no call was still in flight at SIGTERM; the test needs more work per call"
    );

    let status = server
        .wait_exit(Duration::from_secs(600))
        .await
        .expect("the server did not exit after draining");
    assert!(status.success(), "exit status {status}");
    assert!(
        channel(&server.addr).await.is_err(),
        "the listener is still open"
    );
    let log = std::fs::read_to_string(&log).unwrap();
    let drained = log.find("health NOT_SERVING").expect("drain logged");
    let closed = log.find("closing the listener").expect("close logged");
    assert!(drained < closed, "{log}");
    println!(
        "SIGTERM: {finished_after_term} of 4 calls finished after it; exited {:.2} s after it",
        term.elapsed().as_secs_f64()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_grace_period_bounds_the_exit() {
    let dir = tempfile::tempdir().unwrap();
    let mut server = ServerProcess::spawn(
        &dir.path().join("t.db"),
        &dir.path().join("server.log"),
        &[
            "--max-batch-size",
            "1",
            "--shutdown-drain-ms",
            "0",
            "--shutdown-grace-s",
            "1",
        ],
    );
    let ch = server.ready().await;
    let skus: Vec<String> = (0..16).map(|i| format!("g-{i}")).collect();
    for (i, s) in skus.iter().enumerate() {
        registry(&ch)
            .register_sku(register(s, vec![patch(i as u64)]))
            .await
            .unwrap();
    }
    // Far more work than one second: 3 calls x 16 SKUs x mirrored = 96 forward passes at batch 1.
    let img = scene();
    let calls: Vec<_> = (0..3)
        .map(|_| {
            let mut c = segmenter(&ch);
            let mut req = segment_req(img.clone(), &skus);
            req.mirror = true;
            tokio::spawn(async move { c.segment(req).await })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(300)).await;
    server.signal("TERM");
    let term = Instant::now();
    let status = server
        .wait_exit(Duration::from_secs(30))
        .await
        .expect("the server outlived its grace period by far");
    let took = term.elapsed();
    assert!(status.success(), "exit status {status}");
    let cut_off = futures_count_errors(calls).await;
    assert!(cut_off > 0, "every call finished inside the grace period");
    println!(
        "grace 1 s: exited {:.2} s after SIGTERM, {cut_off} of 3 calls cut off",
        took.as_secs_f64()
    );
}

async fn futures_count_errors<T, E>(calls: Vec<tokio::task::JoinHandle<Result<T, E>>>) -> usize {
    let mut n = 0;
    for c in calls {
        if c.await.unwrap().is_err() {
            n += 1;
        }
    }
    n
}
