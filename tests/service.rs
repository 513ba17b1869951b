//! The real server on an ephemeral loopback port, a temporary SQLite file, the shipped checkpoint, and a
//! tonic client: registry lifecycle, segmentation, every bad-input row, restart persistence, batching,
//! deadlines, cancellation and auth.

use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::time::Duration;

use image::{ImageFormat, Rgb, RgbImage};
use skupatch::api::{self, RunningServer};
use skupatch::config::ServeConfig;
use skupatch::proto::segmenter_client::SegmenterClient;
use skupatch::proto::sku_registry_client::SkuRegistryClient;
use skupatch::proto::*;
use skupatch::rle::Rle;
use tonic::transport::Channel;
use tonic::Code;

#[path = "support/images.rs"]
mod images;
use images::{patches, png, scene};

fn model_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("models/cpu")
}

fn config(db: &Path) -> ServeConfig {
    let mut cfg = ServeConfig::defaults();
    cfg.listen = "127.0.0.1:0".parse().unwrap();
    cfg.database = format!("sqlite://{}?mode=rwc", db.display());
    cfg.model = model_dir();
    cfg
}

async fn start(cfg: ServeConfig) -> RunningServer {
    let server = api::start(cfg, std::future::pending())
        .await
        .expect("server starts");
    server.ready().await.expect("model loads");
    server
}

/// The test's SQLite file opened directly, no cache, to look at what the server stored.
async fn open_store(db: &Path) -> skupatch::store::Store {
    skupatch::store::Store::open(&skupatch::store::StoreConfig {
        url: format!("sqlite://{}", db.display()),
        max_connections: 1,
        embedding_cache_capacity: 0,
    })
    .await
    .unwrap()
}

async fn clients(server: &RunningServer) -> (SkuRegistryClient<Channel>, SegmenterClient<Channel>) {
    let ch = Channel::from_shared(format!("http://{}", server.addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    (
        SkuRegistryClient::new(ch.clone())
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20),
        SegmenterClient::new(ch)
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20),
    )
}

fn register(sku: &str, n: usize) -> RegisterSkuRequest {
    RegisterSkuRequest {
        sku_id: sku.into(),
        patches: patches(n, 200),
        display_name: format!("SKU {sku}"),
    }
}

fn segment_req(image: Vec<u8>, skus: &[&str]) -> SegmentRequest {
    SegmentRequest {
        image,
        sku_ids: skus.iter().map(|s| s.to_string()).collect(),
        score_threshold: 0.01,
        max_instances: 0,
        independent_skus: false,
        mirror: false,
    }
}

/// Easy synthetic bins of unseen (test-split) SKUs, 5 photos each, from a fixed seed, under `dir/bin`.
fn synth_bins(dir: &Path, scenes: usize, skus: usize) -> skupatch::dataset::DatasetDir {
    use skupatch::synth::{generate, Split, SynthConfig};
    let data = dir.join("bin");
    generate(&SynthConfig {
        out_dir: data.clone(),
        scenes,
        skus,
        patches_per_sku: 5,
        seed: 11,
        split: Split::Test,
        hard_fraction: 0.0,
        ..SynthConfig::default()
    })
    .unwrap();
    skupatch::dataset::DatasetDir::open(&data).unwrap()
}

/// The image's largest visible (non-crowd) instance.
fn largest_visible(
    ds: &skupatch::dataset::DatasetDir,
    image_id: u64,
) -> &skupatch::dataset::CocoAnnotation {
    ds.coco
        .annotations
        .iter()
        .filter(|a| a.image_id == image_id && a.iscrowd == 0)
        .max_by(|a, b| a.area.total_cmp(&b.area))
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn registry_lifecycle_with_pagination() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(config(&dir.path().join("t.db"))).await;
    let (mut reg, _) = clients(&server).await;

    let sku = reg
        .register_sku(register("ACME-1", 3))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((sku.sku_id.as_str(), sku.patch_count), ("ACME-1", 3));
    assert!(
        !sku.model_id.is_empty(),
        "registration must cache the embedding"
    );
    assert!(sku.create_time.is_some());

    // Replace: same id, new patches.
    let sku = reg
        .register_sku(register("ACME-1", 2))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(sku.patch_count, 2);
    let sku = reg
        .add_patches(AddPatchesRequest {
            sku_id: "ACME-1".into(),
            patches: patches(3, 90),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(sku.patch_count, 5);
    assert_eq!(
        reg.get_sku(GetSkuRequest {
            sku_id: "ACME-1".into()
        })
        .await
        .unwrap()
        .into_inner()
        .patch_count,
        5
    );

    for i in 0..11 {
        reg.register_sku(register(&format!("bulk-{i:02}"), 1))
            .await
            .unwrap();
    }
    let mut seen = Vec::new();
    let mut token = String::new();
    loop {
        let page = reg
            .list_skus(ListSkusRequest {
                page_size: 4,
                page_token: token.clone(),
            })
            .await
            .unwrap()
            .into_inner();
        assert!(page.skus.len() <= 4);
        seen.extend(page.skus.into_iter().map(|s| s.sku_id));
        if page.next_page_token.is_empty() {
            break;
        }
        token = page.next_page_token;
    }
    let mut expected: Vec<String> = (0..11).map(|i| format!("bulk-{i:02}")).collect();
    expected.insert(0, "ACME-1".into());
    assert_eq!(seen, expected, "every SKU exactly once, in sku_id order");

    let del = reg
        .delete_sku(DeleteSkuRequest {
            sku_id: "ACME-1".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(del.deleted);
    let del = reg
        .delete_sku(DeleteSkuRequest {
            sku_id: "ACME-1".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(!del.deleted, "deleting twice is idempotent");
    let err = reg
        .get_sku(GetSkuRequest {
            sku_id: "ACME-1".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn segment_returns_decodable_instances() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(config(&dir.path().join("t.db"))).await;
    let (mut reg, mut seg) = clients(&server).await;
    reg.register_sku(register("can-1", 5)).await.unwrap();
    reg.register_sku(RegisterSkuRequest {
        sku_id: "box-2".into(),
        patches: patches(2, 30),
        display_name: String::new(),
    })
    .await
    .unwrap();
    let img = scene(200);
    let resp = seg
        .segment(segment_req(png(&img), &["can-1", "box-2"]))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((resp.image_width, resp.image_height), (640, 480));
    assert!(!resp.model_id.is_empty());
    let timing = resp.timing.unwrap();
    assert!(timing.inference_ms > 0.0 && timing.batch_size >= 1);
    assert!(
        resp.instances.windows(2).all(|w| w[0].score >= w[1].score),
        "sorted by score"
    );
    for inst in &resp.instances {
        assert!(inst.sku_id == "can-1" || inst.sku_id == "box-2");
        assert!((0.01..=1.0).contains(&inst.score));
        let m = inst.mask.as_ref().unwrap();
        assert_eq!((m.width, m.height), (640, 480));
        let rle = Rle::from_compressed(&m.counts, m.height, m.width).expect("valid counts");
        assert_eq!(rle.area(), m.area as u64);
        assert!(m.area > 0);
        let b = inst.r#box.as_ref().unwrap();
        assert!(
            b.x >= 0.0 && b.y >= 0.0 && b.x + b.width <= 640.5 && b.y + b.height <= 480.5,
            "{b:?}"
        );
        assert!(inst.rotated_box.is_some());
    }
    // JPEG works too.
    let mut jpg = Vec::new();
    img.write_to(&mut Cursor::new(&mut jpg), ImageFormat::Jpeg)
        .unwrap();
    seg.segment(segment_req(jpg, &["can-1"])).await.unwrap();
    server.shutdown().await.unwrap();
}

/// End to end on three synthetic auto-store bins of SKUs the model never saw: register their photos,
/// ask each bin for its most visible SKU; in every bin some answer must cover one of its visible
/// instances (mask IoU >= 0.5), and in at least two the top-scored answer must. Guards the whole path
/// (decode, letterbox, forward, mask paste-back, RLE, ranking) against geometry slips that the format
/// checks above would pass. Deterministic: the scenes come from a fixed synth seed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn segment_finds_unseen_skus_in_synthetic_bins() {
    const SCENES: usize = 3;
    let dir = tempfile::tempdir().unwrap();
    let ds = synth_bins(dir.path(), SCENES, 4);
    let server = start(config(&dir.path().join("t.db"))).await;
    let (mut reg, mut seg) = clients(&server).await;
    let sku_name = |id: u64| {
        ds.coco
            .categories
            .iter()
            .find(|c| c.id == id)
            .unwrap()
            .name
            .clone()
    };
    for c in &ds.coco.categories {
        let patches = ds
            .patch_paths(&c.name)
            .unwrap()
            .iter()
            .map(|p| std::fs::read(p).unwrap())
            .collect();
        reg.register_sku(RegisterSkuRequest {
            sku_id: c.name.clone(),
            patches,
            display_name: String::new(),
        })
        .await
        .unwrap();
    }
    let shipped = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/cpu");
    let cut = skupatch::inference::config::InferenceConfig::load(&shipped)
        .unwrap()
        .default_score_threshold();
    let mut top_hits = 0;
    for image in &ds.coco.images {
        // Per bin, the SKU with the largest visible instance, and all of its visible instances.
        let target = largest_visible(&ds, image.id);
        let sku = sku_name(target.category_id);
        let gts: Vec<Rle> = ds
            .coco
            .annotations
            .iter()
            .filter(|a| {
                a.image_id == image.id && a.category_id == target.category_id && a.iscrowd == 0
            })
            .map(|a| {
                let [h, w] = a.segmentation.size;
                Rle::from_compressed(&a.segmentation.counts, h, w).unwrap()
            })
            .collect();
        let bytes = std::fs::read(ds.image_path(image)).unwrap();
        let resp = seg
            .segment(segment_req(bytes.clone(), &[sku.as_str()]))
            .await
            .unwrap()
            .into_inner();
        let ious: Vec<f64> = resp
            .instances
            .iter()
            .map(|inst| {
                let m = inst.mask.as_ref().unwrap();
                let rle = Rle::from_compressed(&m.counts, m.height, m.width).unwrap();
                gts.iter()
                    .map(|g| skupatch::rle::iou(&rle, g, false))
                    .fold(0.0, f64::max)
            })
            .collect();
        let best = ious.iter().copied().fold(0.0, f64::max);
        // Answers come sorted by score: the first is the service's best guess.
        let top = ious.first().copied().unwrap_or(0.0);
        eprintln!(
            "{}: {} answers, best mask IoU with one of {} visible {sku} instances {best:.3}, top-scored {top:.3}",
            image.file_name,
            resp.instances.len(),
            gts.len()
        );
        assert!(
            best >= 0.5,
            "{}: best mask IoU with a visible {sku} instance: {best:.3} over {} answers",
            image.file_name,
            resp.instances.len()
        );
        top_hits += usize::from(top >= 0.5);
        // Leaving the threshold 0 applies the checkpoint's measured operating threshold: fewer answers,
        // all above it, and still at least one.
        let mut req = segment_req(bytes, &[sku.as_str()]);
        req.score_threshold = 0.0;
        let kept = seg.segment(req).await.unwrap().into_inner().instances;
        assert!(
            !kept.is_empty(),
            "{}: nothing above the operating threshold {cut}",
            image.file_name
        );
        assert!(kept.len() <= resp.instances.len());
        assert!(kept.iter().all(|i| i.score >= cut), "{cut}: {kept:?}");
    }
    assert!(
        top_hits + 1 >= SCENES,
        "the top-scored answer hit a visible instance in only {top_hits} of {SCENES} bins"
    );
    server.shutdown().await.unwrap();
}

/// SKUs competing for an item through the service: one synthetic product registered twice from
/// different photos ("twin-a" from photos 0-2, "twin-b" from 2-4), so both ids find the same items with
/// different scores. With `independent_skus` the answer is each SKU's own (as asked alone). Otherwise
/// the SKUs weigh on each other: with `--occupancy-decay 0` the cross-SKU arbitration scales the weaker
/// claim on an item (mask IoU > 0.3 with a higher-scored instance of the other id) by 0.6; with the
/// shipped checkpoint's pixel occupancy every instance is scaled by `exp(-decay x occupancy)` among
/// all the request's instances, and among its own SKU's when independent. Nothing else changes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn skus_of_one_request_compete_for_an_item_unless_independent() {
    use skupatch::inference::arbitration::CrossSkuConfig;
    use skupatch::inference::config::InferenceConfig;
    use skupatch::inference::instance::Instance as Found;
    use skupatch::inference::occupancy;
    let dir = tempfile::tempdir().unwrap();
    let ds = synth_bins(dir.path(), 1, 3);
    let image = &ds.coco.images[0];
    let target = largest_visible(&ds, image.id);
    let name = &ds
        .coco
        .categories
        .iter()
        .find(|c| c.id == target.category_id)
        .unwrap()
        .name;
    let photos: Vec<Vec<u8>> = ds
        .patch_paths(name)
        .unwrap()
        .iter()
        .map(|p| std::fs::read(p).unwrap())
        .collect();
    let bytes = std::fs::read(ds.image_path(image)).unwrap();
    let rle = |i: &Instance| {
        let m = i.mask.as_ref().unwrap();
        Rle::from_compressed(&m.counts, m.height, m.width).unwrap()
    };
    // The same SKU's instance with the most similar mask: a batch of two SKUs may move a pixel at the
    // mask threshold against a batch of one (float sums in another order).
    let same = |inst: &Instance, among: &[Instance]| -> Option<(f32, f64)> {
        among
            .iter()
            .filter(|o| o.sku_id == inst.sku_id)
            .map(|o| (o.score, skupatch::rle::iou(&rle(inst), &rle(o), false)))
            .filter(|(_, iou)| *iou > 0.98)
            .max_by(|a, b| a.1.total_cmp(&b.1))
    };
    // Each instance of `before` has its `want` score in `answer`, or fell under the request's cut
    // (0.01) by being scaled; returns how many were scaled.
    let check = |before: &[&Instance], want: &[f32], answer: &[Instance]| -> usize {
        let mut scaled = 0;
        for (inst, &want) in before.iter().zip(want) {
            let lowered = want < inst.score;
            match same(inst, answer) {
                Some((score, _)) => assert!((score - want).abs() < 1e-5, "{score} vs {want}"),
                None => assert!(lowered && want < 0.01, "{inst:?} disappeared"),
            }
            scaled += usize::from(lowered);
        }
        assert!(answer.len() <= before.len());
        assert!(answer.windows(2).all(|w| w[0].score >= w[1].score));
        scaled
    };
    // Asks on a fresh server; `occupancy_decay` Some(0) turns occupancy off.
    let answers = |occupancy_decay: Option<f32>, db: &'static str| {
        let mut cfg = config(&dir.path().join(db));
        cfg.occupancy_decay = occupancy_decay;
        let (bytes, photos) = (bytes.clone(), photos.clone());
        async move {
            let server = start(cfg).await;
            let (mut reg, seg) = clients(&server).await;
            for (id, range) in [("twin-a", 0..3), ("twin-b", 2..5)] {
                reg.register_sku(RegisterSkuRequest {
                    sku_id: id.into(),
                    patches: photos[range].to_vec(),
                    display_name: String::new(),
                })
                .await
                .unwrap();
            }
            let mut out = Vec::new();
            for (skus, independent) in [
                (&["twin-a"][..], false),
                (&["twin-b"][..], false),
                (&["twin-a", "twin-b"][..], true),
                (&["twin-a", "twin-b"][..], false),
            ] {
                let mut req = segment_req(bytes.clone(), skus);
                req.independent_skus = independent;
                out.push(
                    seg.clone()
                        .segment(req)
                        .await
                        .unwrap()
                        .into_inner()
                        .instances,
                );
            }
            server.shutdown().await.unwrap();
            out
        }
    };

    // Occupancy off: independent is the raw answer of each SKU, the arbitration scales.
    let off = answers(Some(0.0), "off.db").await;
    let (alone_a, alone_b, raw, arbitrated) = (&off[0], &off[1], &off[2], &off[3]);
    assert_eq!(raw.len(), alone_a.len() + alone_b.len());
    let alone: Vec<Instance> = alone_a.iter().chain(alone_b).cloned().collect();
    for inst in raw {
        let (score, _) =
            same(inst, &alone).expect("an independent instance is its SKU's answer alone");
        assert!(
            (score - inst.score).abs() < 1e-3,
            "{score} vs {}",
            inst.score
        );
    }
    let cross = CrossSkuConfig::default();
    let want: Vec<f32> = raw
        .iter()
        .map(|inst| {
            let beaten = raw.iter().any(|o| {
                o.sku_id != inst.sku_id
                    && o.score > inst.score
                    && skupatch::rle::iou(&rle(inst), &rle(o), false) > cross.iou as f64
            });
            inst.score * if beaten { cross.factor } else { 1.0 }
        })
        .collect();
    assert!(
        check(&raw.iter().collect::<Vec<_>>(), &want, arbitrated) > 0,
        "two ids of one product never claimed the same item: {raw:?}"
    );

    // The shipped checkpoint's occupancy, on the same raw scores and masks.
    let decay = InferenceConfig::load(&model_dir())
        .unwrap()
        .occupancy_decay
        .expect("the shipped checkpoint re-scores by pixel occupancy");
    let shipped = answers(None, "shipped.db").await;
    let found = |i: &Instance| Found::of_mask(i.score, rle(i));
    let lists: Vec<Vec<Found>> = ["twin-a", "twin-b"]
        .iter()
        .map(|id| raw.iter().filter(|i| i.sku_id == *id).map(found).collect())
        .collect();
    let scaled = |occ: Vec<f32>, of: &[&Instance]| -> Vec<f32> {
        of.iter()
            .zip(occ)
            .map(|(i, o)| i.score * (-decay * o).exp())
            .collect()
    };
    let by_sku: Vec<&Instance> = ["twin-a", "twin-b"]
        .iter()
        .flat_map(|id| raw.iter().filter(move |i| i.sku_id == *id))
        .collect();
    let own: Vec<f32> = lists
        .iter()
        .flat_map(|l| occupancy::occupancies(std::slice::from_ref(l)).remove(0))
        .collect();
    let all: Vec<f32> = occupancy::occupancies(&lists).concat();
    check(&by_sku, &scaled(own, &by_sku), &shipped[2]);
    assert!(
        check(&by_sku, &scaled(all, &by_sku), &shipped[3]) > 0,
        "no instance of one id lay under the other's: {raw:?}"
    );
}

/// A capped answer is the first N of the whole one even where the competition between SKUs pushes an
/// SKU's best instances down: SKU B's two instances under SKU A's item fall below B's third, which a
/// cap of two taken before the competition would have dropped. Raw detections are set by hand and
/// finished by the real pipeline (paste, NMS, occupancy).
#[test]
fn a_capped_answer_is_the_head_of_the_whole_answer() {
    use skupatch::inference::job::SegmentJob;
    use skupatch::inference::pipeline::Pipeline;
    use skupatch::inference::postprocess::{PostprocessConfig, RawDetections};
    use std::sync::Arc;
    let pipeline = Pipeline::load(&model_dir()).unwrap();
    let photos: Vec<RgbImage> = patches(2, 40)
        .iter()
        .map(|p| image::load_from_memory(p).unwrap().to_rgb8())
        .collect();
    let emb = Arc::new(pipeline.embed_patches(&photos).unwrap());
    let job = SegmentJob::prepare(&pipeline, &scene(40), vec![emb.clone(), emb], false).unwrap();
    let r = pipeline.codec().config().resolution;
    let full_box = pipeline.codec().encode(&vec![1.0; r * r]);
    let raw = |dets: &[([f32; 4], f32)]| {
        let mut raw = RawDetections::default();
        for &(xyxy, score) in dets {
            raw.scores.push(score);
            raw.boxes.push(job.letterbox().orig_to_normalized(xyxy));
            raw.mask_coeffs.push(full_box.clone());
        }
        raw
    };
    let raws = || {
        vec![
            raw(&[([0.0, 0.0, 200.0, 200.0], 0.9)]),
            raw(&[
                ([0.0, 0.0, 200.0, 140.0], 0.8),
                ([0.0, 60.0, 200.0, 200.0], 0.7),
                ([300.0, 0.0, 400.0, 100.0], 0.5),
            ]),
        ]
    };
    let answer = |max_instances: usize| -> Vec<(usize, f32)> {
        let cfg = PostprocessConfig {
            score_threshold: 0.01,
            max_instances,
            ..pipeline.postprocess_defaults()
        };
        let mut all: Vec<(usize, f32)> = job
            .finish(&pipeline, raws(), &cfg)
            .iter()
            .enumerate()
            .flat_map(|(k, l)| l.iter().map(move |i| (k, i.score)))
            .collect();
        all.sort_by(|a, b| b.1.total_cmp(&a.1));
        if max_instances > 0 {
            all.truncate(max_instances);
        }
        all
    };
    let whole = answer(0);
    assert_eq!(whole.len(), 4, "{whole:?}");
    assert_eq!(whole[1], (1, 0.5), "B's free item ranks second: {whole:?}");
    for n in 1..=4 {
        assert_eq!(answer(n), whole[..n], "max_instances {n}");
    }
}

/// Test-time mirroring merges a scene's two views, so asking for the mirrored image must give the
/// mirror image of the answer: the same scores and left-right mirrored masks. That pins the mapping of
/// the mirrored view back onto the image (boxes, refined grids, DCT mask vectors). The mirrored
/// request also still finds the bin's largest item.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_mirrored_request_answers_the_mirrored_image_with_the_mirrored_answer() {
    let dir = tempfile::tempdir().unwrap();
    let ds = synth_bins(dir.path(), 1, 3);
    let image = &ds.coco.images[0];
    let target = largest_visible(&ds, image.id);
    let name = ds
        .coco
        .categories
        .iter()
        .find(|c| c.id == target.category_id)
        .unwrap()
        .name
        .clone();
    let server = start(config(&dir.path().join("t.db"))).await;
    let (mut reg, seg) = clients(&server).await;
    let photos = ds.patch_paths(&name).unwrap();
    reg.register_sku(RegisterSkuRequest {
        sku_id: name.clone(),
        patches: photos.iter().map(|p| std::fs::read(p).unwrap()).collect(),
        display_name: String::new(),
    })
    .await
    .unwrap();
    let rgb = image::open(ds.image_path(image)).unwrap().to_rgb8();
    let ask = |img: &RgbImage, mirror: bool| {
        let mut req = segment_req(png(img), &[name.as_str()]);
        req.score_threshold = 0.2;
        req.mirror = mirror;
        let mut seg = seg.clone();
        async move { seg.segment(req).await.unwrap().into_inner().instances }
    };
    let rle = |i: &Instance| {
        let m = i.mask.as_ref().unwrap();
        Rle::from_compressed(&m.counts, m.height, m.width).unwrap()
    };
    let flip = |r: &Rle| {
        let mut m = r.to_mask();
        m.chunks_mut(r.width as usize).for_each(|row| row.reverse());
        Rle::from_mask(&m, r.height, r.width)
    };
    let plain = ask(&rgb, false).await;
    let both = ask(&rgb, true).await;
    let mirrored = ask(&image::imageops::flip_horizontal(&rgb), true).await;
    assert!(!both.is_empty());
    assert_eq!(both.len(), mirrored.len(), "{both:?} vs {mirrored:?}");
    for (a, b) in both.iter().zip(&mirrored) {
        assert!(
            (a.score - b.score).abs() < 1e-3,
            "{} vs {}",
            a.score,
            b.score
        );
        let iou = skupatch::rle::iou(&rle(a), &flip(&rle(b)), false);
        assert!(iou > 0.95, "mirrored masks IoU {iou}");
    }
    let [h, w] = target.segmentation.size;
    let gt = Rle::from_compressed(&target.segmentation.counts, h, w).unwrap();
    let best = |v: &[Instance]| {
        v.iter()
            .map(|i| skupatch::rle::iou(&rle(i), &gt, false))
            .fold(0.0, f64::max)
    };
    assert!(
        best(&plain) >= 0.5 && best(&both) >= 0.5,
        "{} / {}",
        best(&plain),
        best(&both)
    );
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_gets_clear_statuses_and_changes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(&dir.path().join("t.db"));
    cfg.max_image_megapixels = 1.0;
    cfg.max_message_mb = 2;
    let server = start(cfg).await;
    let (mut reg, mut seg) = clients(&server).await;
    reg.register_sku(register("ok-1", 2)).await.unwrap();
    let good = png(&scene(200));

    let expect =
        |r: Result<tonic::Response<SegmentResponse>, tonic::Status>, code: Code, needle: &str| {
            let s = r.expect_err("must fail");
            assert_eq!(s.code(), code, "{s:?}");
            assert!(
                s.message().contains(needle),
                "message {:?} lacks {needle:?}",
                s.message()
            );
        };
    expect(
        seg.segment(segment_req(vec![], &["ok-1"])).await,
        Code::InvalidArgument,
        "image",
    );
    expect(
        seg.segment(segment_req(b"not an image".to_vec(), &["ok-1"]))
            .await,
        Code::InvalidArgument,
        "image",
    );
    expect(
        seg.segment(segment_req(b"GIF89a\x01\x00".to_vec(), &["ok-1"]))
            .await,
        Code::InvalidArgument,
        "PNG or JPEG",
    );
    expect(
        seg.segment(segment_req(good[..good.len() / 3].to_vec(), &["ok-1"]))
            .await,
        Code::InvalidArgument,
        "image",
    );
    let mut jpg = Vec::new();
    scene(1)
        .write_to(&mut Cursor::new(&mut jpg), ImageFormat::Jpeg)
        .unwrap();
    expect(
        seg.segment(segment_req(jpg[..jpg.len() / 2].to_vec(), &["ok-1"]))
            .await,
        Code::InvalidArgument,
        "image",
    );
    // 2000 x 1000 = 2 MP over the 1 MP limit (and a bomb claims far more in its header).
    let big = png(&RgbImage::from_pixel(2000, 1000, Rgb([1, 2, 3])));
    expect(
        seg.segment(segment_req(big, &["ok-1"])).await,
        Code::InvalidArgument,
        "over the limit",
    );
    let mut bomb = png(&RgbImage::from_pixel(16, 16, Rgb([0, 0, 0])));
    bomb[16..20].copy_from_slice(&60_000u32.to_be_bytes());
    bomb[20..24].copy_from_slice(&60_000u32.to_be_bytes());
    expect(
        seg.segment(segment_req(bomb, &["ok-1"])).await,
        Code::InvalidArgument,
        "image",
    );

    // Bad SKU lists: (ids, expected code, words the message must contain).
    let many: Vec<String> = (0..17).map(|i| format!("s{i}")).collect();
    let long = "x".repeat(129);
    let id_cases: Vec<(Vec<&str>, Code, &str)> = vec![
        (vec![], Code::InvalidArgument, "sku_ids"),
        (
            many.iter().map(String::as_str).collect(),
            Code::InvalidArgument,
            "at most 16",
        ),
        (vec!["ok-1", "ok-1"], Code::InvalidArgument, "duplicate"),
        (vec![""], Code::InvalidArgument, "empty"),
        (vec![long.as_str()], Code::InvalidArgument, "128"),
        (vec!["bad id!"], Code::InvalidArgument, "allowed characters"),
        (vec!["ok-1", "ghost-7"], Code::NotFound, "ghost-7"),
    ];
    for (ids, code, needle) in id_cases {
        expect(
            seg.segment(segment_req(good.clone(), &ids)).await,
            code,
            needle,
        );
    }
    for t in [-0.5f32, 1.5, f32::NAN] {
        let mut r = segment_req(good.clone(), &["ok-1"]);
        r.score_threshold = t;
        expect(
            seg.segment(r).await,
            Code::InvalidArgument,
            "score_threshold",
        );
    }
    // Over the 2 MiB receive limit: tonic's own RESOURCE_EXHAUSTED.
    let huge = vec![0u8; 3 << 20];
    expect(
        seg.segment(segment_req(huge, &["ok-1"])).await,
        Code::ResourceExhausted,
        "",
    );

    let reg_err = |r: Result<tonic::Response<Sku>, tonic::Status>, needle: &str| {
        let s = r.expect_err("must fail");
        assert_eq!(s.code(), Code::InvalidArgument, "{s:?}");
        assert!(
            s.message().contains(needle),
            "message {:?} lacks {needle:?}",
            s.message()
        );
    };
    reg_err(reg.register_sku(register("ok-1", 0)).await, "patches");
    reg_err(reg.register_sku(register("ok-1", 33)).await, "at most 32");
    let mut tiny = register("ok-1", 1);
    tiny.patches
        .push(png(&RgbImage::from_pixel(7, 7, Rgb([9, 9, 9]))));
    reg_err(reg.register_sku(tiny).await, "patches[1]");
    let mut junk = register("ok-1", 1);
    junk.patches.push(b"junk".to_vec());
    reg_err(reg.register_sku(junk).await, "patches[1]");
    reg_err(
        reg.register_sku(register("no spaces", 1)).await,
        "allowed characters",
    );
    let full = AddPatchesRequest {
        sku_id: "ok-1".into(),
        patches: patches(31, 5),
    };
    let s = reg.add_patches(full).await.unwrap_err();
    assert_eq!(s.code(), Code::InvalidArgument);
    let s = reg
        .add_patches(AddPatchesRequest {
            sku_id: "ghost".into(),
            patches: patches(1, 5),
        })
        .await
        .unwrap_err();
    assert_eq!(s.code(), Code::NotFound);

    // Nothing above changed the stored SKU.
    let sku = reg
        .get_sku(GetSkuRequest {
            sku_id: "ok-1".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(sku.patch_count, 2);
    let listed = reg
        .list_skus(ListSkusRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.skus.len(), 1);
    // And the server still serves.
    seg.segment(segment_req(good, &["ok-1"])).await.unwrap();
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn restart_keeps_everything() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("t.db");
    let server = start(config(&db)).await;
    let (mut reg, mut seg) = clients(&server).await;
    reg.register_sku(register("keep-1", 4)).await.unwrap();
    let before = seg
        .segment(segment_req(png(&scene(200)), &["keep-1"]))
        .await
        .unwrap()
        .into_inner();
    server.shutdown().await.unwrap();

    let server = start(config(&db)).await;
    let (mut reg, mut seg) = clients(&server).await;
    let sku = reg
        .get_sku(GetSkuRequest {
            sku_id: "keep-1".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(sku.patch_count, 4);
    assert_eq!(sku.display_name, "SKU keep-1");
    let after = seg
        .segment(segment_req(png(&scene(200)), &["keep-1"]))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(before.instances.len(), after.instances.len());
    for (a, b) in before.instances.iter().zip(&after.instances) {
        assert_eq!(
            a.mask.as_ref().unwrap().counts,
            b.mask.as_ref().unwrap().counts
        );
    }
    server.shutdown().await.unwrap();
}

/// A new operating point (what `eval --write-threshold` writes) keeps the model id, so every stored
/// embedding stays valid and nothing is re-embedded; the new cut applies to the next calls.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_new_operating_threshold_re_embeds_nothing() {
    use skupatch::inference::config::InferenceConfig;
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    std::fs::create_dir(&model).unwrap();
    for f in ["config.json", "inference.json", "model.safetensors"] {
        std::fs::copy(model_dir().join(f), model.join(f)).unwrap();
    }
    let db = dir.path().join("t.db");
    let mut cfg = config(&db);
    cfg.model = model.clone();
    let server = start(cfg.clone()).await;
    let (mut reg, mut seg) = clients(&server).await;
    reg.register_sku(register("op-1", 3)).await.unwrap();
    let mut req = segment_req(png(&scene(120)), &["op-1"]);
    req.score_threshold = 0.0;
    let before = seg.segment(req.clone()).await.unwrap().into_inner();
    server.shutdown().await.unwrap();

    let mut op = InferenceConfig::load(&model).unwrap();
    op.score_threshold = Some(0.9);
    op.mask_threshold = Some(0.4);
    op.save(&model).unwrap();

    let store = open_store(&db).await;
    let missing = store
        .skus_missing_embedding(&before.model_id, 10)
        .await
        .unwrap();
    assert!(missing.is_empty(), "would re-embed {missing:?}");
    store.close().await;
    let server = start(cfg).await;
    let (_, mut seg) = clients(&server).await;
    let after = seg.segment(req).await.unwrap().into_inner();
    assert_eq!(after.model_id, before.model_id);
    // The checkpoint's new cut (0.9) applies to requests that leave theirs 0.
    assert!(
        after.instances.iter().all(|i| i.score >= 0.9),
        "{:?}",
        after.instances.iter().map(|i| i.score).collect::<Vec<_>>()
    );
    server.shutdown().await.unwrap();
}

/// Concurrent calls form real batches, and batched answers equal one-at-a-time answers.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_calls_batch_and_match_single_runs() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("t.db");
    let mut cfg = config(&db);
    cfg.max_batch_size = 1;
    let server = start(cfg).await;
    let (mut reg, mut seg) = clients(&server).await;
    for (i, hue) in [200u8, 30, 120, 60].iter().enumerate() {
        let req = RegisterSkuRequest {
            sku_id: format!("c-{i}"),
            patches: patches(2, *hue),
            display_name: String::new(),
        };
        reg.register_sku(req).await.unwrap();
    }
    let scenes: Vec<Vec<u8>> = [200u8, 30, 120, 60]
        .iter()
        .map(|h| png(&scene(*h)))
        .collect();
    let mut single = Vec::new();
    for (i, s) in scenes.iter().enumerate() {
        let sku = format!("c-{i}");
        single.push(
            seg.segment(segment_req(s.clone(), &[&sku]))
                .await
                .unwrap()
                .into_inner(),
        );
    }
    server.shutdown().await.unwrap();

    let mut cfg = config(&db);
    cfg.max_batch_size = 8;
    cfg.max_wait_ms = 300;
    let server = start(cfg).await;
    let (_, seg) = clients(&server).await;
    let calls = scenes.iter().enumerate().map(|(i, s)| {
        let mut seg = seg.clone();
        let req = segment_req(s.clone(), &[&format!("c-{i}")]);
        tokio::spawn(async move { seg.segment(req).await.unwrap().into_inner() })
    });
    let batched: Vec<SegmentResponse> = futures_join(calls.collect()).await;
    let max_batch = batched
        .iter()
        .map(|r| r.timing.unwrap().batch_size)
        .max()
        .unwrap();
    assert!(
        max_batch > 1,
        "concurrent calls did not batch (max batch {max_batch})"
    );
    for (a, b) in single.iter().zip(&batched) {
        assert_eq!(a.instances.len(), b.instances.len());
        for (x, y) in a.instances.iter().zip(&b.instances) {
            assert!(
                (x.score - y.score).abs() < 1e-3,
                "{} vs {}",
                x.score,
                y.score
            );
            let (mx, my) = (x.mask.as_ref().unwrap(), y.mask.as_ref().unwrap());
            let (rx, ry) = (
                Rle::from_compressed(&mx.counts, mx.height, mx.width).unwrap(),
                Rle::from_compressed(&my.counts, my.height, my.width).unwrap(),
            );
            assert!(skupatch::rle::iou(&rx, &ry, false) > 0.98);
        }
    }
    server.shutdown().await.unwrap();
}

async fn futures_join<T>(handles: Vec<tokio::task::JoinHandle<T>>) -> Vec<T> {
    let mut out = Vec::new();
    for h in handles {
        out.push(h.await.unwrap());
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deadlines_cancellation_and_queue_limits() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(&dir.path().join("t.db"));
    cfg.max_batch_size = 1;
    cfg.max_wait_ms = 0;
    cfg.max_queue = 4;
    let server = start(cfg).await;
    let (mut reg, seg) = clients(&server).await;
    let skus: Vec<String> = (0..4).map(|i| format!("q-{i}")).collect();
    for s in &skus {
        reg.register_sku(register(s, 1)).await.unwrap();
    }
    let img = png(&scene(200));
    let sku_refs: Vec<&str> = skus.iter().map(|s| s.as_str()).collect();

    // Fill the worker with a 4-item call, then a call with a deadline shorter than that work.
    let mut busy_client = seg.clone();
    let busy_req = segment_req(img.clone(), &sku_refs);
    let busy = tokio::spawn(async move { busy_client.segment(busy_req).await });
    tokio::time::sleep(Duration::from_millis(30)).await;
    // Queue is now (nearly) full: 4 more items are refused at once.
    let mut full_client = seg.clone();
    let full = full_client
        .segment(segment_req(img.clone(), &sku_refs))
        .await;
    assert_eq!(full.unwrap_err().code(), Code::ResourceExhausted);

    busy.await.unwrap().unwrap();
    let mut late_client = seg.clone();
    let busy_req = segment_req(img.clone(), &sku_refs[..3]);
    let mut busy_client = seg.clone();
    let busy = tokio::spawn(async move { busy_client.segment(busy_req).await });
    tokio::time::sleep(Duration::from_millis(20)).await;
    let mut late = tonic::Request::new(segment_req(img.clone(), &["q-0"]));
    late.set_timeout(Duration::from_millis(50));
    let err = late_client.segment(late).await.unwrap_err();
    // The server answers DEADLINE_EXCEEDED at the deadline; tonic's client timer fires at the same
    // moment and may win the race (CANCELLED "Timeout expired"). That an expired call never reaches
    // the model or a decoder: batcher::tests and tests/reliability (overload).
    assert!(
        matches!(err.code(), Code::DeadlineExceeded | Code::Cancelled),
        "{err:?}"
    );
    busy.await.unwrap().unwrap();

    // A cancelled call (client gives up) does not break the server.
    let mut cancel_client = seg.clone();
    let req = segment_req(img.clone(), &sku_refs);
    let h = tokio::spawn(async move { cancel_client.segment(req).await });
    // The call's items, wherever they are: reserved (arrived, decoding), queued, or being computed.
    let engine = server.state.engine().unwrap();
    let in_flight = || {
        server.state.admission.reserved()
            + engine.batcher.queue_depth()
            + engine.batcher.computing()
    };
    // Abort only once the server has the call: aborted before it arrives, it may still reach the
    // server after the check below and fill the queue under the next call.
    let t = std::time::Instant::now();
    while in_flight() == 0 {
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "the call never reached the server"
        );
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    h.abort();
    // Its queue places (reserved on arrival, before decoding) are released once the server sees the
    // cancellation, or once the worker has passed its items; until then the 4-item queue is full.
    let t = std::time::Instant::now();
    while in_flight() > 0 {
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "cancelled call kept its places"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    drop(engine);
    let mut after = seg.clone();
    after.segment(segment_req(img, &["q-1"])).await.unwrap();
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bearer_auth_guards_the_services() {
    let dir = tempfile::tempdir().unwrap();
    let token = dir.path().join("token");
    std::fs::write(&token, "wms-secret\n").unwrap();
    let mut cfg = config(&dir.path().join("t.db"));
    cfg.auth_token_file = Some(token);
    let server = start(cfg).await;
    let (mut reg, _) = clients(&server).await;
    let err = reg.list_skus(ListSkusRequest::default()).await.unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);
    let mut bad = tonic::Request::new(ListSkusRequest::default());
    bad.metadata_mut()
        .insert("authorization", "Bearer nope".parse().unwrap());
    assert_eq!(
        reg.list_skus(bad).await.unwrap_err().code(),
        Code::Unauthenticated
    );
    let mut ok = tonic::Request::new(ListSkusRequest::default());
    ok.metadata_mut()
        .insert("authorization", "Bearer wms-secret".parse().unwrap());
    reg.list_skus(ok).await.unwrap();
    server.shutdown().await.unwrap();
}

/// A monochrome bin is matched against grey copies of a SKU's colour photos: the answer over gRPC
/// is the one the pipeline gives with grey photos, not the colour embedding's, and the grey
/// embedding is stored beside the colour one under its own key.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_monochrome_bin_is_matched_against_grey_photos() {
    use skupatch::inference::job::SegmentJob;
    use skupatch::inference::monochrome::{luma, PatchView};
    use skupatch::inference::pipeline::Pipeline;
    use std::sync::Arc;

    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("t.db");
    let server = start(config(&db)).await;
    let (mut reg, mut seg) = clients(&server).await;
    let photos = patches(3, 200);
    reg.register_sku(RegisterSkuRequest {
        sku_id: "mono-1".into(),
        patches: photos.clone(),
        display_name: String::new(),
    })
    .await
    .unwrap();
    let grey_bin = luma(&scene(200));
    let got = seg
        .segment(segment_req(png(&grey_bin), &["mono-1"]))
        .await
        .unwrap()
        .into_inner();
    server.shutdown().await.unwrap();

    let pipeline = Pipeline::load(&model_dir()).unwrap();
    let decoded: Vec<RgbImage> = photos
        .iter()
        .map(|p| image::load_from_memory(p).unwrap().to_rgb8())
        .collect();
    // The request's cut and the server's default instance cap (the defaults' 100).
    let pp = skupatch::inference::postprocess::PostprocessConfig {
        score_threshold: 0.01,
        ..pipeline.postprocess_defaults()
    };
    let answer = |view: PatchView| -> Vec<f32> {
        let emb = Arc::new(pipeline.embed_patches_as(&decoded, view).unwrap());
        let job = SegmentJob::prepare(&pipeline, &grey_bin, vec![emb], false).unwrap();
        assert_eq!(job.patch_view(), PatchView::Luma);
        job.run(&pipeline, &pp, 1).unwrap()[0]
            .iter()
            .map(|i| i.score)
            .collect::<Vec<f32>>()
    };
    let grey = answer(PatchView::Luma);
    let scores: Vec<f32> = got.instances.iter().map(|i| i.score).collect();
    assert!(!scores.is_empty());
    assert_eq!(scores.len(), grey.len(), "{scores:?} vs {grey:?}");
    for (a, b) in scores.iter().zip(&grey) {
        assert!((a - b).abs() < 1e-4, "{scores:?} vs {grey:?}");
    }
    let colour = answer(PatchView::Colour);
    assert!(
        colour.len() != grey.len() || colour.iter().zip(&grey).any(|(a, b)| (a - b).abs() > 1e-3),
        "the colour photos would give the same answer: {colour:?}"
    );

    let store = open_store(&db).await;
    let ids = ["mono-1".to_string()];
    for view in [PatchView::Colour, PatchView::Luma] {
        let key = view.model_id(&got.model_id);
        let stored = store.get_embeddings(&ids, &key).await.unwrap();
        assert!(stored[0].is_some(), "no embedding under {key}");
    }
    store.close().await;
}

#[tokio::test]
async fn serve_flags_override_the_checkpoints_operating_point() {
    let dir = tempfile::tempdir().unwrap();
    let operating_point = |cfg: ServeConfig| async move {
        let server = start(cfg).await;
        let inference = server.state.engine().unwrap().pipeline.inference().clone();
        server.shutdown().await.unwrap();
        inference
    };
    // Unset: the shipped checkpoint's own inference.json.
    let shipped = skupatch::inference::config::InferenceConfig::load(&model_dir()).unwrap();
    let default = operating_point(config(&dir.path().join("a.db"))).await;
    assert_eq!(default, shipped);
    let mut cfg = config(&dir.path().join("b.db"));
    cfg.mask_min_part = Some(1.0);
    cfg.luma_patches_for_monochrome = Some(!shipped.luma_patches_for_monochrome);
    let changed = operating_point(cfg).await;
    assert_eq!(changed.mask_min_part, Some(1.0));
    assert_eq!(
        changed.luma_patches_for_monochrome,
        !shipped.luma_patches_for_monochrome
    );
    // 0 keeps every part of a mask.
    let mut cfg = config(&dir.path().join("c.db"));
    cfg.mask_min_part = Some(0.0);
    assert_eq!(operating_point(cfg).await.mask_min_part, None);
}
