//! `skupatch::eval::evaluate` against pycocotools' COCOeval (`scripts/cocoeval_ref.py`) on synthetic
//! ground truth and detections: every metric must agree within 1e-3 for segm, bbox and an image subset.
//!
//! Needs `python3` with pycocotools (`pip install pycocotools`); CI installs it before the tests. Set
//! `PYTHON` to use another interpreter.

use std::path::Path;
use std::process::Command;

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use skupatch::dataset::{
    CocoAnnotation, CocoCategory, CocoDataset, CocoDetection, CocoImage, CocoRle,
};
use skupatch::eval::{evaluate, EvalParams, IouType, Metrics};
use skupatch::rle::Rle;

const TOLERANCE: f64 = 1e-3;

/// One synthetic evaluation problem.
#[derive(Debug, Clone)]
struct Scenario {
    seed: u64,
    images: usize,
    /// Categories 1..=n; the last one never has ground truth (but gets false positives).
    categories: u64,
    height: u32,
    width: u32,
    max_objects: usize,
    crowd_prob: f64,
    /// A category whose ground truth is all crowd (so it has no counted ground truth).
    crowd_only_category: Option<u64>,
    detect_prob: f64,
    duplicate_prob: f64,
    false_positives_per_image: usize,
    /// Scores on a 0.1 grid, so ties exercise the stable sorts.
    tied_scores: bool,
    /// Extra false positives on the first image and category, to exceed maxDets = 100.
    flood: usize,
}

#[derive(Debug, Clone, Copy)]
enum Shape {
    Rect { x: f64, y: f64, w: f64, h: f64 },
    Ellipse { cx: f64, cy: f64, rx: f64, ry: f64 },
}

impl Shape {
    fn random(rng: &mut SmallRng, h: u32, w: u32) -> Shape {
        let (fw, fh) = (w as f64, h as f64);
        let sw = rng.random_range(0.08..0.4) * fw;
        let sh = rng.random_range(0.08..0.4) * fh;
        let x = rng.random_range(0.0..fw - sw);
        let y = rng.random_range(0.0..fh - sh);
        if rng.random_bool(0.5) {
            Shape::Rect { x, y, w: sw, h: sh }
        } else {
            Shape::Ellipse {
                cx: x + sw / 2.0,
                cy: y + sh / 2.0,
                rx: sw / 2.0,
                ry: sh / 2.0,
            }
        }
    }

    /// A localisation error: shifted by up to `shift` of its size and rescaled by up to `scale`.
    fn jitter(&self, rng: &mut SmallRng, shift: f64, scale: f64) -> Shape {
        let mut j = |v: f64, size: f64| v + rng.random_range(-shift..=shift) * size;
        match *self {
            Shape::Rect { x, y, w, h } => {
                let (nx, ny) = (j(x, w), j(y, h));
                let s = 1.0 + rng.random_range(-scale..=scale);
                Shape::Rect {
                    x: nx,
                    y: ny,
                    w: w * s,
                    h: h * s,
                }
            }
            Shape::Ellipse { cx, cy, rx, ry } => {
                let (nx, ny) = (j(cx, 2.0 * rx), j(cy, 2.0 * ry));
                let s = 1.0 + rng.random_range(-scale..=scale);
                Shape::Ellipse {
                    cx: nx,
                    cy: ny,
                    rx: rx * s,
                    ry: ry * s,
                }
            }
        }
    }

    fn render(&self, h: u32, w: u32) -> Rle {
        let mut m = vec![0u8; (h * w) as usize];
        for yy in 0..h {
            for xx in 0..w {
                let (px, py) = (xx as f64 + 0.5, yy as f64 + 0.5);
                let inside = match *self {
                    Shape::Rect { x, y, w, h } => px >= x && px < x + w && py >= y && py < y + h,
                    Shape::Ellipse { cx, cy, rx, ry } => {
                        ((px - cx) / rx).powi(2) + ((py - cy) / ry).powi(2) <= 1.0
                    }
                };
                m[(yy * w + xx) as usize] = inside as u8;
            }
        }
        Rle::from_mask(&m, h, w)
    }
}

fn coco_rle(r: &Rle) -> CocoRle {
    CocoRle {
        size: [r.height, r.width],
        counts: r.to_compressed(),
    }
}

struct Problem {
    gt: CocoDataset,
    dets: Vec<CocoDetection>,
    /// The "hard" images (every other one), for the subset comparison.
    subset: Vec<u64>,
}

fn build(s: &Scenario) -> Problem {
    let mut rng = SmallRng::seed_from_u64(s.seed);
    let (h, w) = (s.height, s.width);
    // Non-contiguous, unsorted ids: evaluation must sort them as pycocotools does.
    let mut image_ids: Vec<u64> = (0..s.images as u64).map(|i| 7 * i + 3).collect();
    image_ids.reverse();
    let mut gt = CocoDataset {
        images: image_ids
            .iter()
            .enumerate()
            .map(|(i, &id)| CocoImage {
                id,
                file_name: format!("{id}.png"),
                width: w,
                height: h,
                difficulty: Some(if i % 2 == 1 { "hard" } else { "easy" }.into()),
            })
            .collect(),
        annotations: Vec::new(),
        categories: (1..=s.categories)
            .map(|id| CocoCategory {
                id,
                name: format!("sku{id}"),
                supercategory: None,
            })
            .collect(),
    };
    let gt_cats = s.categories - 1;
    let mut dets = Vec::new();
    let score = |rng: &mut SmallRng| -> f32 {
        if s.tied_scores {
            rng.random_range(1..=10) as f32 / 10.0
        } else {
            rng.random_range(0.01f32..1.0)
        }
    };
    let det_of =
        |rng: &mut SmallRng, image_id: u64, category_id: u64, shape: &Shape, score: f32| {
            let r = shape.render(h, w);
            // Boxes with sub-pixel offsets, so box IoU is not only the masks' integer boxes.
            let b = r.bbox();
            let mut bbox = b;
            for v in &mut bbox {
                *v += rng.random_range(-0.4f32..0.4);
            }
            CocoDetection {
                image_id,
                category_id,
                segmentation: coco_rle(&r),
                bbox,
                score,
            }
        };
    for (i, &image_id) in image_ids.iter().enumerate() {
        // Every fourth image has no ground truth at all.
        let n = if i % 4 == 2 {
            0
        } else {
            rng.random_range(0..=s.max_objects)
        };
        for _ in 0..n {
            let category_id = rng.random_range(1..=gt_cats);
            let shape = Shape::random(&mut rng, h, w);
            let iscrowd =
                s.crowd_only_category == Some(category_id) || rng.random_bool(s.crowd_prob);
            let r = shape.render(h, w);
            gt.annotations.push(CocoAnnotation {
                id: gt.annotations.len() as u64 + 1,
                image_id,
                category_id,
                segmentation: coco_rle(&r),
                bbox: r.bbox(),
                area: r.area() as f32,
                iscrowd: iscrowd as u8,
                visible_fraction: None,
            });
            // Crowd regions get detections too (which must then be ignored); others may be missed.
            if rng.random_bool(s.detect_prob) {
                let sc = score(&mut rng);
                let j = shape.jitter(&mut rng, 0.12, 0.2);
                dets.push(det_of(&mut rng, image_id, category_id, &j, sc));
            }
            if rng.random_bool(s.duplicate_prob) {
                let sc = score(&mut rng);
                let j = shape.jitter(&mut rng, 0.2, 0.3);
                dets.push(det_of(&mut rng, image_id, category_id, &j, sc));
            }
            // Right place, wrong category.
            if rng.random_bool(0.1) {
                let other = rng.random_range(1..=s.categories);
                let sc = score(&mut rng);
                let j = shape.jitter(&mut rng, 0.05, 0.05);
                dets.push(det_of(&mut rng, image_id, other, &j, sc));
            }
        }
        for _ in 0..rng.random_range(0..=s.false_positives_per_image) {
            let category_id = rng.random_range(1..=s.categories);
            let shape = Shape::random(&mut rng, h, w);
            let sc = score(&mut rng);
            dets.push(det_of(&mut rng, image_id, category_id, &shape, sc));
        }
    }
    let first = image_ids[image_ids.len() - 1];
    for _ in 0..s.flood {
        let shape = Shape::random(&mut rng, h, w);
        let sc = score(&mut rng);
        dets.push(det_of(&mut rng, first, 1, &shape, sc));
    }
    // Detections in a random file order (pycocotools breaks score ties by it, as we must).
    for i in (1..dets.len()).rev() {
        dets.swap(i, rng.random_range(0..=i));
    }
    let subset = gt
        .images
        .iter()
        .filter(|im| im.difficulty.as_deref() == Some("hard"))
        .map(|im| im.id)
        .collect();
    Problem { gt, dets, subset }
}

/// What a scenario exercises, so the comparison provably covers the tricky paths.
#[derive(Debug, Default)]
struct Coverage {
    crowd_gt: usize,
    /// Detections whose mask covers a crowd region of their category (IoU over det area >= 0.5).
    dets_on_crowd: usize,
    /// Images without ground truth that have detections.
    dets_on_empty_images: usize,
    /// (image, category) cells with more than 100 detections.
    over_max_dets: usize,
    /// Pairs of detections with equal scores.
    score_ties: usize,
}

fn coverage(p: &Problem) -> Coverage {
    let decode = |r: &CocoRle| Rle::from_compressed(&r.counts, r.size[0], r.size[1]).unwrap();
    let mut c = Coverage {
        crowd_gt: p.gt.annotations.iter().filter(|a| a.iscrowd != 0).count(),
        ..Default::default()
    };
    let mut cells = std::collections::BTreeMap::new();
    let mut scores = std::collections::BTreeMap::new();
    let with_gt: std::collections::BTreeSet<u64> =
        p.gt.annotations.iter().map(|a| a.image_id).collect();
    for d in &p.dets {
        *cells.entry((d.image_id, d.category_id)).or_insert(0usize) += 1;
        *scores.entry(d.score.to_bits()).or_insert(0usize) += 1;
        c.dets_on_empty_images += !with_gt.contains(&d.image_id) as usize;
        let dm = decode(&d.segmentation);
        c.dets_on_crowd += p.gt.annotations.iter().any(|a| {
            a.iscrowd != 0
                && a.image_id == d.image_id
                && a.category_id == d.category_id
                && skupatch::rle::iou(&dm, &decode(&a.segmentation), true) >= 0.5
        }) as usize;
    }
    c.over_max_dets = cells.values().filter(|&&n| n > 100).count();
    c.score_ties = scores.values().map(|&n| n * (n - 1) / 2).sum();
    c
}

fn python() -> String {
    std::env::var("PYTHON").unwrap_or_else(|_| "python3".into())
}

fn reference(dir: &Path, iou_type: IouType, subset: Option<&[u64]>) -> Metrics {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/cocoeval_ref.py");
    let mut cmd = Command::new(python());
    cmd.arg(&script)
        .arg(dir.join("gt.json"))
        .arg(dir.join("dets.json"));
    cmd.arg(match iou_type {
        IouType::Segm => "segm",
        IouType::Bbox => "bbox",
    });
    for id in subset.unwrap_or_default() {
        cmd.arg(id.to_string());
    }
    let out = cmd.output().unwrap_or_else(|e| {
        panic!(
            "cannot run {} ({e}): install Python 3 and `pip install pycocotools`",
            python()
        )
    });
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "{} failed ({}); it needs pycocotools: `pip install pycocotools`\n{stderr}",
        script.display(),
        out.status
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "bad output of cocoeval_ref.py ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

fn max_diff(a: &Metrics, b: &Metrics) -> f64 {
    [
        (a.map, b.map),
        (a.map50, b.map50),
        (a.map75, b.map75),
        (a.ar100, b.ar100),
    ]
    .iter()
    .map(|(x, y)| (x - y).abs())
    .fold(0.0, f64::max)
}

fn scenarios() -> Vec<Scenario> {
    let base = Scenario {
        seed: 1,
        images: 12,
        categories: 4,
        height: 64,
        width: 80,
        max_objects: 5,
        crowd_prob: 0.1,
        crowd_only_category: None,
        detect_prob: 0.85,
        duplicate_prob: 0.25,
        false_positives_per_image: 3,
        tied_scores: false,
        flood: 0,
    };
    vec![
        base.clone(),
        Scenario {
            seed: 2,
            images: 20,
            categories: 6,
            max_objects: 8,
            crowd_prob: 0.2,
            ..base.clone()
        },
        Scenario {
            seed: 3,
            tied_scores: true,
            crowd_only_category: Some(2),
            ..base.clone()
        },
        Scenario {
            seed: 4,
            images: 6,
            height: 90,
            width: 70,
            detect_prob: 0.5,
            false_positives_per_image: 8,
            ..base.clone()
        },
        Scenario {
            seed: 5,
            images: 5,
            flood: 130,
            tied_scores: true,
            ..base
        },
    ]
}

#[test]
fn matches_pycocotools_cocoeval() {
    let mut worst = 0.0f64;
    let mut compared = 0;
    let mut total = Coverage::default();
    for s in scenarios() {
        let p = build(&s);
        let c = coverage(&p);
        eprintln!("seed {}: {c:?}", s.seed);
        total.crowd_gt += c.crowd_gt;
        total.dets_on_crowd += c.dets_on_crowd;
        total.dets_on_empty_images += c.dets_on_empty_images;
        total.over_max_dets += c.over_max_dets;
        total.score_ties += c.score_ties;
        let dir = tempfile::tempdir().unwrap();
        p.gt.save_json(&dir.path().join("gt.json")).unwrap();
        std::fs::write(
            dir.path().join("dets.json"),
            serde_json::to_string(&p.dets).unwrap(),
        )
        .unwrap();
        for iou_type in [IouType::Segm, IouType::Bbox] {
            for subset in [None, Some(p.subset.as_slice())] {
                let params = EvalParams {
                    iou_type,
                    image_ids: subset.map(<[u64]>::to_vec),
                    max_dets: 100,
                };
                let ours = evaluate(&p.gt, &p.dets, &params).unwrap();
                let theirs = reference(dir.path(), iou_type, subset);
                let d = max_diff(&ours, &theirs);
                eprintln!(
                    "seed {} {iou_type:?} subset={} ({} gt, {} dets): ours {ours:?} pycocotools {theirs:?} diff {d:.2e}",
                    s.seed,
                    subset.is_some(),
                    p.gt.annotations.len(),
                    p.dets.len()
                );
                assert!(
                    d <= TOLERANCE,
                    "seed {} {iou_type:?}: ours {ours:?} vs pycocotools {theirs:?}",
                    s.seed
                );
                // A degenerate problem (everything 0 or -1) would prove little.
                assert!(
                    ours.map > 0.05 && ours.map < 0.95,
                    "seed {}: uninformative mAP {}",
                    s.seed,
                    ours.map
                );
                worst = worst.max(d);
                compared += 1;
            }
        }
    }
    eprintln!("{compared} comparisons, largest difference {worst:.3e}; {total:?}");
    assert!(
        total.dets_on_crowd >= 5 && total.crowd_gt >= 5,
        "too few crowd cases: {total:?}"
    );
    assert!(
        total.dets_on_empty_images > 0 && total.over_max_dets > 0 && total.score_ties > 20,
        "{total:?}"
    );
}
