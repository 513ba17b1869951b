//! Admission before decoding: a call that does not fit the queue is refused RESOURCE_EXHAUSTED without
//! its image being decoded, and a call whose deadline passes while it waits never reaches decoding or
//! the model. Counted by the server's own admission counters, not timed.

use std::time::{Duration, Instant};

use tonic::Code;

use crate::common::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refusals_and_expired_calls_never_decode() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(&dir.path().join("t.db"));
    cfg.max_batch_size = 1;
    cfg.max_wait_ms = 0;
    cfg.max_queue = 4;
    cfg.limits.decode_concurrency = 1;
    let server = start(cfg).await;
    let ch = channel(&server.addr.to_string()).await.unwrap();
    let (mut reg, seg) = (registry(&ch), segmenter(&ch));
    let skus: Vec<String> = (0..4).map(|i| format!("o-{i}")).collect();
    for (i, s) in skus.iter().enumerate() {
        reg.register_sku(register(s, vec![patch(i as u64)]))
            .await
            .unwrap();
    }
    let img = scene();
    let state = server.state.clone();

    // Hold the only decode slot, so an admitted call waits for it with its 4 items reserved.
    let slot = state.decode.acquire(None).await.unwrap();
    let decodes = state.decode.decodes();
    let mut waiting_client = seg.clone();
    let waiting_req = segment_req(img.clone(), &skus);
    let waiting = tokio::spawn(async move { waiting_client.segment(waiting_req).await });
    let t = Instant::now();
    while state.admission.reserved() < 4 {
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "the call never arrived"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }

    // The queue is full: refused at once, before any decoding.
    let t = Instant::now();
    let err = seg
        .clone()
        .segment(segment_req(img.clone(), &skus[..1]))
        .await
        .unwrap_err();
    let refusal = t.elapsed();
    assert_eq!(err.code(), Code::ResourceExhausted, "{err:?}");
    assert!(err.message().contains("queue is full"), "{err:?}");
    // It tells the client how long to back off (gRPC's retry pushback trailer).
    let pushback: u64 = err
        .metadata()
        .get(skupatch::api::error::RETRY_PUSHBACK)
        .and_then(|v| v.to_str().ok()?.parse().ok())
        .unwrap_or_else(|| panic!("no retry pushback on {err:?}"));
    assert!((1..=10_000).contains(&pushback), "pushback {pushback} ms");
    assert_eq!(state.admission.refused(), 1);
    assert_eq!(
        state.decode.decodes(),
        decodes,
        "a refused call was decoded"
    );
    println!(
        "refusal with the queue full: {:.2} ms",
        refusal.as_secs_f64() * 1e3
    );

    // Releasing the slot lets the admitted call run to the end.
    drop(slot);
    let ok = waiting.await.unwrap().unwrap().into_inner();
    assert_eq!(ok.image_width, 640);
    assert_eq!(state.decode.decodes(), decodes + 1);
    assert_eq!(state.admission.reserved(), 0);

    // A deadline that passes while the call waits for a decode slot: never decoded, counted.
    let slot = state.decode.acquire(None).await.unwrap();
    let decodes = state.decode.decodes();
    let mut late = tonic::Request::new(segment_req(img.clone(), &skus[..1]));
    late.set_timeout(Duration::from_millis(100));
    let err = seg.clone().segment(late).await.unwrap_err();
    // tonic's client timer fires at the same moment as the server's answer and may win the race.
    assert!(
        matches!(err.code(), Code::DeadlineExceeded | Code::Cancelled),
        "{err:?}"
    );
    // Either the server's deadline fires (counted as expired) or the client's cancellation drops the
    // call first (not counted): in both cases its places come back and it is never decoded.
    let t = Instant::now();
    while state.admission.reserved() > 0 {
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "the expired call neither counted nor released"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    drop(slot);
    assert_eq!(
        state.decode.decodes(),
        decodes,
        "an expired call was decoded"
    );
    assert_eq!(
        state.admission.reserved(),
        0,
        "the expired call kept its places"
    );

    // A burst from 12 clients at once: every call is answered OK or RESOURCE_EXHAUSTED, and every
    // refusal came from the capacity check (none after a decode).
    let (refused, decodes) = (state.admission.refused(), state.decode.decodes());
    let calls: Vec<_> = (0..12)
        .map(|_| {
            let mut c = seg.clone();
            let req = segment_req(img.clone(), &skus);
            tokio::spawn(async move {
                let t = Instant::now();
                (c.segment(req).await, t.elapsed())
            })
        })
        .collect();
    let (mut ok, mut exhausted, mut refusal_ms) = (0u64, 0u64, Vec::new());
    for c in calls {
        match c.await.unwrap() {
            (Ok(_), _) => ok += 1,
            (Err(e), took) if e.code() == Code::ResourceExhausted => {
                exhausted += 1;
                refusal_ms.push(took.as_secs_f64() * 1e3);
            }
            (Err(e), _) => panic!("unexpected status {e:?}"),
        }
    }
    assert!(ok >= 1 && exhausted >= 1, "ok {ok}, refused {exhausted}");
    assert_eq!(state.admission.refused() - refused, exhausted);
    assert_eq!(state.decode.decodes() - decodes, ok);
    refusal_ms.sort_by(f64::total_cmp);
    println!(
        "burst of 12: {ok} served, {exhausted} refused, refusal max {:.1} ms",
        refusal_ms.last().unwrap()
    );

    // And it serves normally right after.
    seg.clone()
        .segment(segment_req(img, &skus[..1]))
        .await
        .unwrap();
    server.shutdown().await.unwrap();
}
