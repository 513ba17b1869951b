//! Bipartite matching of predictions to ground truth (DETR): our own Hungarian algorithm on an f64
//! cost matrix, and the Deformable-DETR matching cost (focal class cost + L1 box + GIoU) computed on
//! detached predictions.

use anyhow::{bail, ensure, Result};
use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use super::boxes::{cxcywh_to_xyxy, giou_xyxy};

/// Minimum-cost assignment on a row-major `rows x cols` matrix. Returns `min(rows, cols)` pairs
/// `(row, col)` sorted by row, every row and column used at most once. O(n^2 m) with n = min side.
pub fn hungarian(cost: &[f64], rows: usize, cols: usize) -> Result<Vec<(usize, usize)>> {
    ensure!(
        cost.len() == rows * cols,
        "cost has {} entries, expected {rows}x{cols}",
        cost.len()
    );
    if let Some(bad) = cost.iter().find(|c| !c.is_finite()) {
        bail!("cost matrix holds a non-finite value ({bad})");
    }
    if rows == 0 || cols == 0 {
        return Ok(Vec::new());
    }
    if rows > cols {
        // The algorithm needs rows <= cols: solve the transpose.
        let mut t = vec![0.0; cost.len()];
        for r in 0..rows {
            for c in 0..cols {
                t[c * rows + r] = cost[r * cols + c];
            }
        }
        let mut pairs: Vec<(usize, usize)> = hungarian(&t, cols, rows)?
            .into_iter()
            .map(|(c, r)| (r, c))
            .collect();
        pairs.sort_unstable();
        return Ok(pairs);
    }
    let (n, m) = (rows, cols);
    let a = |i: usize, j: usize| cost[(i - 1) * m + (j - 1)];
    // Potentials u (rows), v (cols); p[j] = row matched to column j (1-based, 0 = free); way = the
    // augmenting path's predecessor columns.
    let mut u = vec![0.0f64; n + 1];
    let mut v = vec![0.0f64; m + 1];
    let mut p = vec![0usize; m + 1];
    let mut way = vec![0usize; m + 1];
    for i in 1..=n {
        p[0] = i;
        let mut j0 = 0usize;
        let mut minv = vec![f64::INFINITY; m + 1];
        let mut used = vec![false; m + 1];
        loop {
            used[j0] = true;
            let i0 = p[j0];
            let mut delta = f64::INFINITY;
            let mut j1 = 0usize;
            for j in 1..=m {
                if !used[j] {
                    let cur = a(i0, j) - u[i0] - v[j];
                    if cur < minv[j] {
                        minv[j] = cur;
                        way[j] = j0;
                    }
                    if minv[j] < delta {
                        delta = minv[j];
                        j1 = j;
                    }
                }
            }
            if j1 == 0 {
                bail!("hungarian: no augmenting column (numerical trouble)");
            }
            for j in 0..=m {
                if used[j] {
                    u[p[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if p[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            p[j0] = p[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut pairs: Vec<(usize, usize)> = (1..=m)
        .filter(|&j| p[j] != 0)
        .map(|j| (p[j] - 1, j - 1))
        .collect();
    pairs.sort_unstable();
    Ok(pairs)
}

/// Weights of the matching cost (Deformable DETR: class 2, L1 box 5, GIoU 2).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct MatchCost {
    pub class: f64,
    pub bbox: f64,
    pub giou: f64,
    pub focal_alpha: f64,
    pub focal_gamma: f64,
}

impl Default for MatchCost {
    fn default() -> Self {
        Self {
            class: 2.0,
            bbox: 5.0,
            giou: 2.0,
            focal_alpha: 0.25,
            focal_gamma: 2.0,
        }
    }
}

impl MatchCost {
    /// Cost of assigning a prediction (logit, cxcywh box) to a GT box.
    pub fn pair_cost(&self, logit: f64, pred: [f64; 4], gt: [f64; 4]) -> f64 {
        let p = 1.0 / (1.0 + (-logit).exp());
        let (a, g) = (self.focal_alpha, self.focal_gamma);
        // Focal-style class cost: the focal loss of calling it positive minus that of calling it negative.
        let pos = a * (1.0 - p).powf(g) * -(p + 1e-8).ln();
        let neg = (1.0 - a) * p.powf(g) * -(1.0 - p + 1e-8).ln();
        let l1: f64 = (0..4).map(|i| (pred[i] - gt[i]).abs()).sum();
        let giou = giou_xyxy(cxcywh_to_xyxy(pred), cxcywh_to_xyxy(gt));
        self.class * (pos - neg) + self.bbox * l1 - self.giou * giou
    }

    /// `K x G` cost matrix for one image (row-major, predictions as rows).
    pub fn matrix(&self, logits: &[f32], boxes: &[[f32; 4]], gt: &[[f32; 4]]) -> Vec<f64> {
        let mut c = Vec::with_capacity(logits.len() * gt.len());
        for (l, b) in logits.iter().zip(boxes) {
            for g in gt {
                c.push(self.pair_cost(*l as f64, b.map(f64::from), g.map(f64::from)));
            }
        }
        c
    }

    /// Optimal `(query, gt)` pairs for one image; every GT is matched when K >= G.
    pub fn match_one(
        &self,
        logits: &[f32],
        boxes: &[[f32; 4]],
        gt: &[[f32; 4]],
    ) -> Result<Vec<(usize, usize)>> {
        ensure!(
            logits.len() == boxes.len(),
            "{} logits vs {} boxes",
            logits.len(),
            boxes.len()
        );
        hungarian(&self.matrix(logits, boxes, gt), logits.len(), gt.len())
    }

    /// Matches a batch: `logits [B, K]`, `boxes [B, K, 4]` (detached here), one GT list per image.
    pub fn match_batch(
        &self,
        logits: &Tensor,
        boxes: &Tensor,
        gt: &[Vec<[f32; 4]>],
    ) -> Result<Vec<Vec<(usize, usize)>>> {
        let logits: Vec<Vec<f32>> = logits
            .detach()
            .to_dtype(candle_core::DType::F32)?
            .to_vec2()?;
        let boxes: Vec<Vec<Vec<f32>>> = boxes
            .detach()
            .to_dtype(candle_core::DType::F32)?
            .to_vec3()?;
        ensure!(
            logits.len() == gt.len(),
            "batch of {} predictions vs {} targets",
            logits.len(),
            gt.len()
        );
        logits
            .iter()
            .zip(&boxes)
            .zip(gt)
            .map(|((l, b), g)| {
                let b: Vec<[f32; 4]> = b.iter().map(|r| [r[0], r[1], r[2], r[3]]).collect();
                self.match_one(l, &b, g)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn square_known_answer() -> Result<()> {
        // Classic 3x3: optimum 5 (0->1, 1->0, 2->2).
        let c = [4.0, 1.0, 3.0, 2.0, 0.0, 5.0, 3.0, 2.0, 2.0];
        let p = hungarian(&c, 3, 3)?;
        let total: f64 = p.iter().map(|&(r, k)| c[r * 3 + k]).sum();
        assert_eq!(total, 5.0);
        assert_eq!(p.len(), 3);
        Ok(())
    }

    #[test]
    fn rejects_bad_input() {
        assert!(hungarian(&[1.0, f64::NAN], 1, 2).is_err());
        assert!(hungarian(&[1.0, 2.0, 3.0], 2, 2).is_err());
        assert!(hungarian(&[], 0, 5).unwrap().is_empty());
    }

    #[test]
    fn matcher_prefers_the_overlapping_confident_query() -> Result<()> {
        let cost = MatchCost::default();
        let gt = [[0.3f32, 0.3, 0.2, 0.2], [0.7, 0.7, 0.1, 0.1]];
        let boxes = [
            [0.9f32, 0.1, 0.1, 0.1],
            [0.69, 0.71, 0.1, 0.1],
            [0.31, 0.3, 0.2, 0.21],
        ];
        let m = cost.match_one(&[0.0, 1.0, 1.0], &boxes, &gt)?;
        assert_eq!(m, vec![(1, 1), (2, 0)]);
        Ok(())
    }
}
