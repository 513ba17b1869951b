//! Pixel occupancy between the instances of one request: an instance whose pixels higher-scored
//! instances already claim is scaled by `exp(-decay * occupancy)`, where occupancy is the mean, over
//! its mask's pixels, of the score of the best higher-scored instance covering each pixel (0 where
//! none does). A soft, per-pixel form of NMS across every asked SKU (after SOLOv2's Matrix NMS).
//!
//! Why: on hard bins a query that lands on an item another, stronger instance already explains (a
//! neighbour's half, a look-alike's claim, an item split in two) ranked above true detections of
//! items no one claims. The cross-SKU arbitration ([`super::arbitration`]) caught whole-item claims
//! between SKUs at one IoU; occupancy weighs every partial claim by how strong it is, within a SKU
//! as well, and replaces the arbitration where a checkpoint sets it (docs/TRAINING.md, "Pixel
//! occupancy").
//!
//! Scores are compared as they come in, so the order SKUs are named in does not matter, and
//! instances with equal scores do not weigh on each other.

use std::collections::BTreeMap;

use crate::inference::instance::{cut_and_sort, Instance};

/// Checks a decay (`occupancy_decay` in `inference.json`, `--occupancy-decay`): finite, positive.
pub fn check_decay(decay: f32) -> Result<(), String> {
    if decay.is_finite() && decay > 0.0 {
        Ok(())
    } else {
        Err(format!(
            "occupancy_decay {decay} must be a positive number (leave it out to turn occupancy off)"
        ))
    }
}

/// Re-scores the instances of one scene (`per_sku[k]`: SKU k's instances); with `across_skus` all
/// of them weigh on each other, otherwise each SKU's on its own. Instances whose new score falls below
/// `score_threshold` are dropped; each list ends sorted best first.
pub fn rescore(per_sku: &mut [Vec<Instance>], decay: f32, across_skus: bool, score_threshold: f32) {
    if across_skus {
        scale(per_sku, decay);
    } else {
        for list in per_sku.iter_mut() {
            scale(std::slice::from_mut(list), decay);
        }
    }
    for list in per_sku.iter_mut() {
        cut_and_sort(list, score_threshold);
    }
}

/// Each instance's occupancy among `per_sku`, in the lists' shape.
pub fn occupancies(per_sku: &[Vec<Instance>]) -> Vec<Vec<f32>> {
    let mut out: Vec<Vec<f32>> = per_sku.iter().map(|l| vec![0.0; l.len()]).collect();
    let mut order: Vec<(f32, usize, usize)> = per_sku
        .iter()
        .enumerate()
        .flat_map(|(k, l)| {
            l.iter()
                .enumerate()
                .map(move |(i, inst)| (inst.score, k, i))
        })
        .collect();
    order.sort_by(|a, b| b.0.total_cmp(&a.0).then((a.1, a.2).cmp(&(b.1, b.2))));
    let Some(&(_, k0, i0)) = order.first() else {
        return out;
    };
    let size = {
        let m = &per_sku[k0][i0].mask;
        (m.height, m.width)
    };
    let mut claims = Claims::default();
    let mut start = 0;
    while start < order.len() {
        // A group of equal scores is measured before any of it claims pixels.
        let score = order[start].0;
        let end = start
            + order[start..]
                .iter()
                .take_while(|o| o.0.total_cmp(&score).is_eq())
                .count();
        // Masks of another size (none in one request's answer) neither weigh nor are weighed.
        let group: Vec<(usize, usize, Runs)> = order[start..end]
            .iter()
            .map(|&(_, k, i)| (k, i, &per_sku[k][i].mask))
            .filter(|(_, _, m)| (m.height, m.width) == size)
            .map(|(k, i, m)| (k, i, one_runs(&m.counts)))
            .collect();
        for (k, i, runs) in &group {
            let area: u64 = runs.iter().map(|(a, b)| b - a).sum();
            if area > 0 {
                out[*k][*i] = (claims.weight(runs) / area as f64) as f32;
            }
        }
        for (_, _, runs) in &group {
            claims.claim(runs, score);
        }
        start = end;
    }
    out
}

fn scale(per_sku: &mut [Vec<Instance>], decay: f32) {
    let occ = occupancies(per_sku);
    for (list, occ) in per_sku.iter_mut().zip(occ) {
        for (inst, o) in list.iter_mut().zip(occ) {
            inst.score *= (-decay * o).exp();
        }
    }
}

/// `[start, end)` pixel ranges in a COCO RLE's (column-major) order.
type Runs = Vec<(u64, u64)>;

/// A COCO RLE's runs of ones.
fn one_runs(counts: &[u32]) -> Runs {
    let mut pos = 0u64;
    let mut out = Vec::with_capacity(counts.len() / 2);
    for (j, &c) in counts.iter().enumerate() {
        let next = pos + c as u64;
        if j % 2 == 1 && c > 0 {
            out.push((pos, next));
        }
        pos = next;
    }
    out
}

/// Pixels already claimed, as disjoint `[start, end)` ranges keyed by start, each with the score of
/// the instance that claimed it first (the best, as instances come best first).
#[derive(Default)]
struct Claims {
    ranges: BTreeMap<u64, (u64, f32)>,
}

impl Claims {
    /// The claimed ranges meeting `[s, e)`, descending.
    fn meeting(&self, s: u64, e: u64) -> impl Iterator<Item = (u64, u64, f32)> + '_ {
        self.ranges
            .range(..e)
            .rev()
            .take_while(move |(_, &(end, _))| end > s)
            .map(|(&a, &(b, score))| (a, b, score))
    }

    /// Sum over the pixels of `runs` of the score that claimed each (0 where unclaimed).
    fn weight(&self, runs: &[(u64, u64)]) -> f64 {
        let mut w = 0.0;
        for &(s, e) in runs {
            for (a, b, score) in self.meeting(s, e) {
                w += score as f64 * (b.min(e) - a.max(s)) as f64;
            }
        }
        w
    }

    /// Claims the pixels of `runs` no one has claimed yet for `score`.
    fn claim(&mut self, runs: &[(u64, u64)], score: f32) {
        let mut gaps = Vec::new();
        for &(s, e) in runs {
            // Walking down from `e`: each gap lies between a claimed range's end and the one above.
            let mut top = e;
            for (a, b, _) in self.meeting(s, e) {
                if b < top {
                    gaps.push((b.max(s), top));
                }
                top = a;
                if top <= s {
                    break;
                }
            }
            if top > s {
                gaps.push((s, top));
            }
        }
        for (a, b) in gaps.drain(..) {
            self.ranges.insert(a, (b, score));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inference::instance::test_support::{band as inst, scores, H, W};
    use crate::rle::Rle;

    fn from_pixels(m: &[u8], score: f32) -> Instance {
        Instance::of_mask(score, Rle::from_mask(m, H, W))
    }

    /// Per pixel, the best strictly higher score covering it, averaged over each mask: the reference
    /// the run-based claims are checked against.
    fn dense_reference(per_sku: &[Vec<Instance>]) -> Vec<Vec<f32>> {
        let all: Vec<(f32, Vec<u8>)> = per_sku
            .iter()
            .flatten()
            .map(|i| (i.score, i.mask.to_mask()))
            .collect();
        per_sku
            .iter()
            .map(|l| {
                l.iter()
                    .map(|inst| {
                        let m = inst.mask.to_mask();
                        let (mut sum, mut area) = (0.0f64, 0u64);
                        for p in 0..m.len() {
                            if m[p] == 0 {
                                continue;
                            }
                            area += 1;
                            let best = all
                                .iter()
                                .filter(|(s, o)| *s > inst.score && o[p] != 0)
                                .map(|(s, _)| *s)
                                .fold(0.0f32, f32::max);
                            sum += best as f64;
                        }
                        if area == 0 {
                            0.0
                        } else {
                            (sum / area as f64) as f32
                        }
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn occupancy_is_the_mean_best_higher_score_over_the_mask() {
        // x 0..10 at 0.8; x 5..15 at 0.6 (half under 0.8); x 0..20 at 0.4 (half under 0.8, a quarter
        // under 0.6 only).
        let per_sku = vec![
            vec![inst(0.8, 0, 10)],
            vec![inst(0.6, 5, 15), inst(0.4, 0, 20)],
        ];
        let occ = occupancies(&per_sku);
        assert_eq!(occ[0], vec![0.0]);
        assert!((occ[1][0] - 0.4).abs() < 1e-6, "{occ:?}");
        assert!(
            (occ[1][1] - (0.8 * 10.0 + 0.6 * 5.0) / 20.0).abs() < 1e-6,
            "{occ:?}"
        );
    }

    #[test]
    fn runs_agree_with_the_per_pixel_reference_on_random_masks() {
        let mut state = 0x2545_f491_u64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for _ in 0..20 {
            let per_sku: Vec<Vec<Instance>> = (0..3)
                .map(|_| {
                    (0..4)
                        .map(|_| {
                            let m: Vec<u8> =
                                (0..W * H).map(|_| u8::from(next() % 3 == 0)).collect();
                            // Few distinct scores, so ties happen too.
                            from_pixels(&m, (1 + next() % 5) as f32 / 5.0)
                        })
                        .collect()
                })
                .collect();
            let got = occupancies(&per_sku);
            let want = dense_reference(&per_sku);
            for (g, w) in got.iter().flatten().zip(want.iter().flatten()) {
                assert!((g - w).abs() < 1e-5, "{got:?} vs {want:?}");
            }
        }
    }

    #[test]
    fn scores_scale_by_occupancy_whatever_the_sku_order_and_ties_do_not_count() {
        let make = || {
            vec![
                vec![inst(0.9, 0, 10)],
                vec![inst(0.5, 0, 10), inst(0.7, 12, 18)],
                vec![inst(0.7, 12, 18)],
            ]
        };
        let mut a = make();
        rescore(&mut a, 4.0, true, 0.0);
        let mut b = make();
        b.reverse();
        rescore(&mut b, 4.0, true, 0.0);
        b.reverse();
        let expect = vec![vec![0.9], vec![0.7, 0.5 * (-4.0f32 * 0.9).exp()], vec![0.7]];
        assert_eq!(scores(&a), expect);
        assert_eq!(scores(&b), expect);
    }

    #[test]
    fn skus_on_their_own_weigh_only_within_a_sku() {
        let make = || {
            vec![
                vec![inst(0.9, 0, 10), inst(0.6, 5, 10)],
                vec![inst(0.8, 0, 10)],
            ]
        };
        let mut per_sku = make();
        rescore(&mut per_sku, 2.0, false, 0.0);
        assert_eq!(
            scores(&per_sku),
            vec![vec![0.9, 0.6 * (-2.0f32 * 0.9).exp()], vec![0.8]]
        );
        let mut across = make();
        rescore(&mut across, 2.0, true, 0.0);
        assert_eq!(
            scores(&across),
            vec![
                vec![0.9, 0.6 * (-2.0f32 * 0.9).exp()],
                vec![0.8 * (-2.0f32 * 0.9).exp()]
            ]
        );
    }

    #[test]
    fn scaled_below_the_cut_is_dropped_and_lists_resorted() {
        // 0.6 wholly under 0.9: 0.6 * exp(-0.9) = 0.24.
        let make = || {
            vec![
                vec![inst(0.9, 0, 10)],
                vec![inst(0.6, 0, 10), inst(0.3, 12, 18)],
            ]
        };
        let mut per_sku = make();
        rescore(&mut per_sku, 1.0, true, 0.25);
        assert_eq!(scores(&per_sku), vec![vec![0.9], vec![0.3]]);
        let mut per_sku = make();
        rescore(&mut per_sku, 1.0, true, 0.1);
        assert_eq!(
            scores(&per_sku),
            vec![vec![0.9], vec![0.3, 0.6 * (-0.9f32).exp()]]
        );
    }

    #[test]
    fn empty_masks_and_lists_are_left_alone() {
        let empty = from_pixels(&vec![0u8; (W * H) as usize], 0.5);
        let mut per_sku = vec![vec![inst(0.9, 0, 20), empty], vec![]];
        rescore(&mut per_sku, 4.0, true, 0.0);
        assert_eq!(scores(&per_sku), vec![vec![0.9, 0.5], vec![]]);
        let mut none: Vec<Vec<Instance>> = Vec::new();
        rescore(&mut none, 4.0, true, 0.0);
        assert!(none.is_empty());
    }

    #[test]
    fn decays_are_checked() {
        assert!(check_decay(4.0).is_ok());
        for d in [0.0, -1.0, f32::NAN, f32::INFINITY] {
            assert!(check_decay(d).unwrap_err().contains("occupancy_decay"));
        }
    }
}
