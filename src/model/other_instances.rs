//! Where the item's other instances lie, as seen from one refined query: an input of the mask
//! refinement head (`mask_refine`, config `others`). Masks with the right box spilled onto a touching
//! instance of the same SKU, which colour cannot tell apart (docs/TRAINING.md, stage 12). The other
//! queries of the same item already say where those instances are; this module samples their DCT
//! masks on a query's grid.

use rayon::prelude::*;

use crate::model::proposals::cxcywh_iou;

/// Features per grid cell from [`other_instances`].
pub const FEATURES: usize = 2;

/// Queries whose boxes overlap this much are taken for the same instance (duplicates NMS would
/// remove), not for another one.
pub const DUPLICATE_IOU: f32 = 0.5;

/// The refined queries of a batch: `items * per_item` of them, item-major.
pub struct QueryMasks<'a> {
    pub per_item: usize,
    /// `(cx, cy, w, h)` per query, canvas-normalised.
    pub boxes: &'a [f32],
    /// Box-relative soft masks, `resolution * resolution` row-major per query, in [0, 1].
    pub masks: &'a [f32],
    pub resolution: usize,
    /// Detection score per query, in [0, 1].
    pub scores: &'a [f32],
}

/// Bilinear sample of an `r x r` map at box-relative `(u, v)` in [0, 1] (pixel centres at
/// `(i + 0.5) / r`, zero outside), as `sampling::bilinear_sample` reads maps.
fn sample(map: &[f32], r: usize, u: f32, v: f32) -> f32 {
    let x = u * r as f32 - 0.5;
    let y = v * r as f32 - 0.5;
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let at = |yy: f32, xx: f32| -> f32 {
        if xx < 0.0 || yy < 0.0 || xx >= r as f32 || yy >= r as f32 {
            0.0
        } else {
            map[yy as usize * r + xx as usize]
        }
    };
    (1.0 - fy) * ((1.0 - fx) * at(y0, x0) + fx * at(y0, x0 + 1.0))
        + fy * ((1.0 - fx) * at(y0 + 1.0, x0) + fx * at(y0 + 1.0, x0 + 1.0))
}

/// For each of the first `targets` queries of each item and each of its `points_per_query` points
/// (`(x, y)` canvas-normalised, target-major), over the other queries of the same item that are not
/// its duplicates (box IoU below [`DUPLICATE_IOU`]): the largest score-weighted mask value there, and
/// the largest mask value of those that score higher than this query (the item's surer finds,
/// usually the ones on top). Returns `[items * targets, points_per_query, FEATURES]` row-major.
pub fn other_instances(
    q: &QueryMasks,
    targets: usize,
    points: &[f32],
    points_per_query: usize,
) -> Vec<f32> {
    let n = q.scores.len();
    let rr = q.resolution * q.resolution;
    let t = q.per_item.max(1);
    let targets = targets.min(t);
    let items = n / t;
    let boxes: Vec<&[f32]> = q.boxes.chunks_exact(4).collect();
    let mut out = vec![0f32; items * targets * points_per_query * FEATURES];
    out.par_chunks_mut(points_per_query * FEATURES)
        .enumerate()
        .for_each(|(row, dst)| {
            let (item, slot) = (row / targets, row % targets);
            let i = item * t + slot;
            let others: Vec<usize> = (item * t..((item + 1) * t).min(n))
                .filter(|&j| j != i && cxcywh_iou(boxes[i], boxes[j]) < DUPLICATE_IOU)
                .collect();
            let pts = &points[row * points_per_query * 2..(row + 1) * points_per_query * 2];
            for &j in &others {
                let [cx, cy, w, h] = [boxes[j][0], boxes[j][1], boxes[j][2], boxes[j][3]];
                if w <= 0.0 || h <= 0.0 {
                    continue;
                }
                let (x0, y0) = (cx - w / 2.0, cy - h / 2.0);
                let map = &q.masks[j * rr..(j + 1) * rr];
                let (s, surer) = (q.scores[j], q.scores[j] > q.scores[i]);
                for (o, p) in dst.chunks_exact_mut(FEATURES).zip(pts.chunks_exact(2)) {
                    let m = sample(map, q.resolution, (p[0] - x0) / w, (p[1] - y0) / h);
                    o[0] = o[0].max(s * m);
                    if surer {
                        o[1] = o[1].max(m);
                    }
                }
            }
        });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn others_are_seen_duplicates_and_other_items_are_not() {
        // Item 0: query 0 on the left, query 1 on the right (scores higher), query 2 a duplicate of
        // query 0. Item 1: one query where item 0's query 1 is.
        let boxes = [
            0.25f32, 0.5, 0.3, 0.3, //
            0.75, 0.5, 0.3, 0.3, //
            0.26, 0.5, 0.3, 0.3, //
            0.75, 0.5, 0.3, 0.3,
        ];
        let r = 4;
        let masks = vec![1.0f32; 4 * r * r];
        let scores = [0.5f32, 0.8, 0.4, 0.9];
        let q = QueryMasks {
            per_item: 3,
            boxes: &boxes,
            masks: &masks,
            resolution: r,
            scores: &scores,
        };
        // Every query looks at the centre of query 1's box and at the centre of query 0's.
        let points: Vec<f32> = (0..4).flat_map(|_| [0.75f32, 0.5, 0.25, 0.5]).collect();
        let f = other_instances(&q, 3, &points, 2);
        let at = |i: usize, p: usize, k: usize| f[(i * 2 + p) * FEATURES + k];
        // Query 0 sees query 1 (score 0.8, surer) on the right, and not its duplicate on the left.
        assert!((at(0, 0, 0) - 0.8).abs() < 1e-6 && (at(0, 0, 1) - 1.0).abs() < 1e-6);
        assert_eq!((at(0, 1, 0), at(0, 1, 1)), (0.0, 0.0));
        // Query 1 sees queries 0 and 2 on the left, weighted by the larger score; neither is surer.
        assert!((at(1, 1, 0) - 0.5).abs() < 1e-6 && at(1, 1, 1) == 0.0);
        assert_eq!(at(1, 0, 0), 0.0);
        // Item 1's only query sees nothing of item 0.
        assert!(f[3 * 2 * FEATURES..].iter().all(|&v| v == 0.0));
        // Two queries per item, only the first of each a target: the same features as when all are.
        let q2 = QueryMasks { per_item: 2, ..q };
        let all = other_instances(&q2, 2, &points, 2);
        let first: Vec<f32> = [0usize, 1, 2, 3]
            .iter()
            .step_by(2)
            .flat_map(|&i| points[i * 4..i * 4 + 4].to_vec())
            .collect();
        let targets = other_instances(&q2, 1, &first, 2);
        let per = 2 * FEATURES;
        assert_eq!(&targets[..per], &all[..per]);
        assert_eq!(&targets[per..], &all[2 * per..3 * per]);
    }

    #[test]
    fn sampling_is_zero_outside_and_interpolates_inside() {
        let map = [0.0f32, 1.0, 0.0, 1.0];
        // Between the columns: half; on a column centre: its value; past the box: zero.
        assert!((sample(&map, 2, 0.5, 0.25) - 0.5).abs() < 1e-6);
        assert!((sample(&map, 2, 0.75, 0.25) - 1.0).abs() < 1e-6);
        assert_eq!(sample(&map, 2, 1.5, 0.5), 0.0);
        assert_eq!(sample(&map, 2, -0.6, 0.5), 0.0);
    }
}
