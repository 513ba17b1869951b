//! Hand-computed COCOeval cases (the comparison with pycocotools itself is `tests/eval_pycocotools.rs`).

use super::*;
use crate::dataset::{CocoAnnotation, CocoCategory, CocoImage, CocoRle};
use crate::rle::Rle;

const H: u32 = 40;
const W: u32 = 50;

/// A filled rectangle mask `[x, y, w, h]` as COCO RLE.
fn rect(b: [u32; 4]) -> CocoRle {
    let mut m = vec![0u8; (H * W) as usize];
    for y in b[1]..b[1] + b[3] {
        for x in b[0]..b[0] + b[2] {
            m[(y * W + x) as usize] = 1;
        }
    }
    CocoRle {
        size: [H, W],
        counts: Rle::from_mask(&m, H, W).to_compressed(),
    }
}

fn fbox(b: [u32; 4]) -> [f32; 4] {
    b.map(|v| v as f32)
}

fn dataset(num_images: u64, cats: &[u64]) -> CocoDataset {
    CocoDataset {
        images: (1..=num_images)
            .map(|id| CocoImage {
                id,
                file_name: format!("{id}.png"),
                width: W,
                height: H,
                difficulty: None,
            })
            .collect(),
        annotations: Vec::new(),
        categories: cats
            .iter()
            .map(|&id| CocoCategory {
                id,
                name: format!("sku{id}"),
                supercategory: None,
            })
            .collect(),
    }
}

fn add_gt(ds: &mut CocoDataset, image_id: u64, category_id: u64, b: [u32; 4], iscrowd: u8) {
    let id = ds.annotations.len() as u64 + 1;
    ds.annotations.push(CocoAnnotation {
        id,
        image_id,
        category_id,
        segmentation: rect(b),
        bbox: fbox(b),
        area: (b[2] * b[3]) as f32,
        iscrowd,
        visible_fraction: None,
    });
}

fn det(image_id: u64, category_id: u64, b: [u32; 4], score: f32) -> CocoDetection {
    CocoDetection {
        image_id,
        category_id,
        segmentation: rect(b),
        bbox: fbox(b),
        score,
    }
}

fn eval(gt: &CocoDataset, dets: &[CocoDetection], iou_type: IouType) -> Metrics {
    evaluate(gt, dets, &EvalParams::new(iou_type)).unwrap()
}

fn assert_metrics(got: Metrics, want: [f64; 4]) {
    let g = [got.map, got.map50, got.map75, got.ar100];
    for (a, b) in g.iter().zip(want) {
        assert!((a - b).abs() < 1e-12, "got {got:?}, want {want:?}");
    }
}

fn two_objects() -> CocoDataset {
    let mut gt = dataset(2, &[1, 2]);
    add_gt(&mut gt, 1, 1, [2, 3, 10, 12], 0);
    add_gt(&mut gt, 2, 2, [20, 5, 15, 20], 0);
    gt
}

#[test]
fn perfect_detections_score_one() {
    let gt = two_objects();
    let dets: Vec<_> = gt
        .annotations
        .iter()
        .map(|a| det(a.image_id, a.category_id, a.bbox.map(|v| v as u32), 0.7))
        .collect();
    for t in [IouType::Segm, IouType::Bbox] {
        assert_metrics(eval(&gt, &dets, t), [1.0; 4]);
    }
}

#[test]
fn no_detections_score_zero_and_no_ground_truth_gives_minus_one() {
    assert_metrics(eval(&two_objects(), &[], IouType::Segm), [0.0; 4]);
    let empty = dataset(2, &[1]);
    assert_metrics(
        eval(&empty, &[det(1, 1, [0, 0, 5, 5], 0.5)], IouType::Bbox),
        [-1.0; 4],
    );
}

#[test]
fn false_positive_above_true_positive_halves_precision() {
    let mut gt = dataset(1, &[1]);
    add_gt(&mut gt, 1, 1, [0, 0, 10, 10], 0);
    let tp = det(1, 1, [0, 0, 10, 10], 0.8);
    let fp = det(1, 1, [30, 20, 10, 10], 0.9);
    // Ranked FP, TP: recall [0, 1], precision [0, 1/2] -> envelope 1/2 at every recall threshold.
    assert_metrics(
        eval(&gt, &[tp.clone(), fp.clone()], IouType::Segm),
        [0.5, 0.5, 0.5, 1.0],
    );
    // Ranked TP, FP: precision 1 up to full recall.
    let fp_low = CocoDetection { score: 0.7, ..fp };
    assert_metrics(eval(&gt, &[fp_low, tp], IouType::Bbox), [1.0; 4]);
}

#[test]
fn half_recall_gives_51_of_101_points() {
    let mut gt = dataset(1, &[1]);
    add_gt(&mut gt, 1, 1, [0, 0, 10, 10], 0);
    add_gt(&mut gt, 1, 1, [20, 20, 10, 10], 0);
    let ap = 51.0 / 101.0; // recall thresholds 0.00..=0.50 reached with precision 1
    assert_metrics(
        eval(&gt, &[det(1, 1, [20, 20, 10, 10], 0.3)], IouType::Segm),
        [ap, ap, ap, 0.5],
    );
}

#[test]
fn iou_exactly_on_a_threshold_matches_it() {
    let mut gt = dataset(1, &[1]);
    add_gt(&mut gt, 1, 1, [0, 0, 10, 10], 0);
    // IoU 80/100 = 0.8: a match at thresholds 0.50..=0.80 (7 of 10), none above.
    let d = [det(1, 1, [0, 0, 10, 8], 0.9)];
    for t in [IouType::Segm, IouType::Bbox] {
        assert_metrics(eval(&gt, &d, t), [0.7, 1.0, 1.0, 0.7]);
    }
}

#[test]
fn detections_matching_crowd_are_ignored() {
    let mut gt = dataset(1, &[1]);
    add_gt(&mut gt, 1, 1, [0, 0, 10, 10], 0);
    add_gt(&mut gt, 1, 1, [20, 10, 30, 30], 1);
    let tp = det(1, 1, [0, 0, 10, 10], 0.5);
    // Two detections inside the crowd region (IoU = intersection / det area = 1), ranked above the TP:
    // both match the crowd (it can match many) and are ignored, so the TP alone sets precision 1.
    let in_crowd = [
        det(1, 1, [22, 12, 8, 8], 0.9),
        det(1, 1, [35, 25, 10, 10], 0.8),
    ];
    let dets = [in_crowd[0].clone(), in_crowd[1].clone(), tp.clone()];
    for t in [IouType::Segm, IouType::Bbox] {
        assert_metrics(eval(&gt, &dets, t), [1.0; 4]);
    }
    // The same detections without the crowd: two false positives above the TP -> precision 1/3.
    gt.annotations.pop();
    let third = 1.0 / (3.0 + f64::EPSILON);
    assert_metrics(eval(&gt, &dets, IouType::Segm), [third, third, third, 1.0]);
}

#[test]
fn non_crowd_ground_truth_is_preferred_over_crowd() {
    let mut gt = dataset(1, &[1]);
    // Crowd first in the file: matching must still take the regular ground truth it overlaps.
    add_gt(&mut gt, 1, 1, [0, 0, 40, 40], 1);
    add_gt(&mut gt, 1, 1, [0, 0, 10, 10], 0);
    let d = [det(1, 1, [0, 0, 10, 10], 0.9)];
    assert_metrics(eval(&gt, &d, IouType::Bbox), [1.0; 4]);
}

#[test]
fn categories_without_ground_truth_are_not_averaged() {
    let gt = two_objects();
    let mut dets: Vec<_> = gt
        .annotations
        .iter()
        .map(|a| det(a.image_id, a.category_id, a.bbox.map(|v| v as u32), 0.7))
        .collect();
    let mut gt3 = gt.clone();
    gt3.categories.push(CocoCategory {
        id: 3,
        name: "sku3".into(),
        supercategory: None,
    });
    // Detections of a category with no ground truth, and of one not in the dataset at all.
    dets.push(det(1, 3, [30, 20, 10, 10], 0.99));
    dets.push(det(1, 9, [30, 20, 10, 10], 0.99));
    assert_metrics(eval(&gt3, &dets, IouType::Segm), [1.0; 4]);
}

#[test]
fn duplicate_detection_is_a_false_positive_and_max_dets_truncates() {
    let mut gt = dataset(1, &[1]);
    add_gt(&mut gt, 1, 1, [0, 0, 10, 10], 0);
    add_gt(&mut gt, 1, 1, [20, 20, 10, 10], 0);
    // Order by score: dup of A (0.9, TP), A again (0.8, FP: A is taken), B (0.7, TP).
    let dets = [
        det(1, 1, [0, 0, 10, 10], 0.8),
        det(1, 1, [0, 0, 10, 10], 0.9),
        det(1, 1, [20, 20, 10, 10], 0.7),
    ];
    // recall [.5, .5, 1], precision [1, 1/2, 2/3] -> envelope [1, 2/3, 2/3]: 51 points at 1, 50 at 2/3.
    let ap = (51.0 + 50.0 * (2.0 / (3.0 + f64::EPSILON))) / 101.0;
    assert_metrics(eval(&gt, &dets, IouType::Segm), [ap, ap, ap, 1.0]);
    // max_dets = 1 keeps only the 0.9 detection.
    let p = EvalParams {
        max_dets: 1,
        ..EvalParams::new(IouType::Segm)
    };
    let half = 51.0 / 101.0;
    assert_metrics(evaluate(&gt, &dets, &p).unwrap(), [half, half, half, 0.5]);
}

#[test]
fn image_subset_restricts_ground_truth_and_detections() {
    let gt = two_objects();
    // Image 1 detected perfectly, image 2 missed.
    let dets = [det(1, 1, [2, 3, 10, 12], 0.6)];
    assert_metrics(eval(&gt, &dets, IouType::Segm), [0.5, 0.5, 0.5, 0.5]);
    let only1 = EvalParams {
        image_ids: Some(vec![1]),
        ..EvalParams::new(IouType::Segm)
    };
    assert_metrics(evaluate(&gt, &dets, &only1).unwrap(), [1.0; 4]);
    let only2 = EvalParams {
        image_ids: Some(vec![2, 2]),
        ..EvalParams::new(IouType::Segm)
    };
    assert_metrics(evaluate(&gt, &dets, &only2).unwrap(), [0.0; 4]);
}

#[test]
fn bad_input_is_an_error() {
    let gt = two_objects();
    let p = EvalParams::new(IouType::Segm);
    assert!(
        evaluate(&gt, &[det(7, 1, [0, 0, 5, 5], 0.5)], &p).is_err(),
        "unknown image"
    );
    assert!(
        evaluate(&gt, &[det(1, 1, [0, 0, 5, 5], f32::NAN)], &p).is_err(),
        "NaN score"
    );
    let unknown = EvalParams {
        image_ids: Some(vec![42]),
        ..p.clone()
    };
    assert!(
        evaluate(&gt, &[], &unknown).is_err(),
        "unknown subset image"
    );
    let empty = EvalParams {
        image_ids: Some(vec![]),
        ..p.clone()
    };
    assert!(evaluate(&gt, &[], &empty).is_err(), "empty subset");
    let mut bad = det(1, 1, [0, 0, 5, 5], 0.5);
    bad.segmentation.size = [H + 1, W];
    assert!(
        evaluate(&gt, &[bad.clone()], &p).is_err(),
        "mask size differs from image"
    );
    bad.segmentation = CocoRle {
        size: [H, W],
        counts: "\u{7f}".into(),
    };
    assert!(evaluate(&gt, &[bad], &p).is_err(), "corrupt RLE");
}

#[test]
fn report_groups_by_patches_and_difficulty() {
    let mut gt = two_objects();
    gt.images[0].difficulty = Some("easy".into());
    gt.images[1].difficulty = Some("hard".into());
    let one = PatchRun {
        num_patches: 1,
        detections: vec![det(1, 1, [2, 3, 10, 12], 0.6)],
    };
    let five = PatchRun {
        num_patches: 5,
        detections: gt
            .annotations
            .iter()
            .map(|a| det(a.image_id, a.category_id, a.bbox.map(|v| v as u32), 0.7))
            .collect(),
    };
    let report = EvalReport::from_runs(&gt, &[one, five], 100).unwrap();
    assert_eq!(report.by_patches.keys().collect::<Vec<_>>(), ["1", "5"]);
    let easy1 = report.get(1, "easy").unwrap();
    assert_eq!(easy1.images, 1);
    assert_metrics(easy1.segm, [1.0; 4]);
    assert_metrics(report.get(1, "hard").unwrap().bbox, [0.0; 4]);
    assert_metrics(report.get(1, "all").unwrap().segm, [0.5; 4]);
    assert_metrics(report.get(5, "hard").unwrap().segm, [1.0; 4]);
    let back: EvalReport = serde_json::from_str(&report.to_json_pretty().unwrap()).unwrap();
    // serde_json's default float parsing may differ in the last bit: compare with a tolerance.
    assert_eq!(back.max_dets, report.max_dets);
    for (k, subsets) in &report.by_patches {
        for (name, m) in subsets {
            let b = &back.by_patches[k][name];
            assert_eq!(b.images, m.images);
            assert_metrics(
                b.segm,
                [m.segm.map, m.segm.map50, m.segm.map75, m.segm.ar100],
            );
            assert_metrics(
                b.bbox,
                [m.bbox.map, m.bbox.map50, m.bbox.map75, m.bbox.ar100],
            );
        }
    }
    assert!(report.to_string().contains("hard"));
}
