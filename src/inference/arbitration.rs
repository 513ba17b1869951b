//! Cross-SKU arbitration: one physical item is one SKU. When a request names several SKUs of one bin,
//! an instance of SKU A whose mask covers (IoU > `iou`) an instance of another SKU B that scored higher
//! has its score multiplied by `factor`, then the score cut applies again.
//!
//! Why: an item found under the wrong SKU (look-alikes: cans with the same lid, recoloured variants) was
//! the largest error on hard bins. The network scores each (scene, SKU) item on its own, so it cannot
//! see that another asked SKU claims the same pixels more strongly. A soft factor rather than a drop,
//! since the stronger claim is sometimes the wrong one (docs/ARCHITECTURE.md, "Measured choices").
//!
//! Only SKUs named in the same request compete, so a controller that asks for one SKU gets what it got
//! before; `SegmentRequest.independent_skus` turns it off for ids that name one product twice.

use crate::inference::instance::{cut_and_sort, Instance};
use crate::rle;

/// Settings; the defaults were the best of a grid on validation draws (docs/ARCHITECTURE.md).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CrossSkuConfig {
    /// Mask IoU above which two instances are taken to be one item.
    pub iou: f32,
    /// Score multiplier of the weaker claim, in (0, 1]; 1 changes nothing.
    pub factor: f32,
}

impl Default for CrossSkuConfig {
    fn default() -> Self {
        CrossSkuConfig {
            iou: 0.3,
            factor: 0.6,
        }
    }
}

impl CrossSkuConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.iou >= 0.0 && self.iou < 1.0) {
            return Err(format!("cross-SKU IoU {} is not in [0, 1)", self.iou));
        }
        if !(self.factor > 0.0 && self.factor <= 1.0) {
            return Err(format!("cross-SKU factor {} is not in (0, 1]", self.factor));
        }
        Ok(())
    }
}

/// Arbitrates between the instances of the SKUs of one scene (`per_sku[k]`: SKU k's instances, best
/// first). Claims are compared on the scores before arbitration, so the order SKUs are named in does not
/// matter. Instances whose new score falls below `score_threshold` are dropped; each list stays sorted.
pub fn arbitrate(per_sku: &mut [Vec<Instance>], cfg: &CrossSkuConfig, score_threshold: f32) {
    if per_sku.len() < 2 || cfg.factor >= 1.0 {
        return;
    }
    // All instances in one list, with tight mask boxes: two masks whose boxes do not meet cannot
    // overlap, which skips most pairs.
    let all: Vec<(usize, &Instance, [f32; 4])> = per_sku
        .iter()
        .enumerate()
        .flat_map(|(k, list)| list.iter().map(move |i| (k, i, i.mask.bbox())))
        .collect();
    let weaker: Vec<bool> = all
        .iter()
        .map(|(k, inst, bx)| {
            all.iter().any(|(k2, o, bx2)| {
                k2 != k
                    && o.score > inst.score
                    && boxes_meet(bx, bx2)
                    && rle::iou(&inst.mask, &o.mask, false) > cfg.iou as f64
            })
        })
        .collect();
    let mut weaker = weaker.into_iter();
    for list in per_sku.iter_mut() {
        for inst in list.iter_mut() {
            if weaker.next() == Some(true) {
                inst.score *= cfg.factor;
            }
        }
        cut_and_sort(list, score_threshold);
    }
}

/// Whether two `[x, y, w, h]` boxes share any area.
fn boxes_meet(a: &[f32; 4], b: &[f32; 4]) -> bool {
    a[0] < b[0] + b[2] && b[0] < a[0] + a[2] && a[1] < b[1] + b[3] && b[1] < a[1] + a[3]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inference::instance::test_support::{band as inst, scores};

    #[test]
    fn the_weaker_claim_on_one_item_is_scaled() {
        // SKU 0 and SKU 1 claim the same item (x 0..10); SKU 1 also has an item of its own (x 12..18).
        let mut per_sku = vec![
            vec![inst(0.8, 0, 10)],
            vec![inst(0.7, 12, 18), inst(0.5, 1, 10)],
        ];
        arbitrate(&mut per_sku, &CrossSkuConfig::default(), 0.1);
        assert_eq!(scores(&per_sku), vec![vec![0.8], vec![0.7, 0.5 * 0.6]]);
    }

    #[test]
    fn comparisons_use_the_scores_before_arbitration_whatever_the_order() {
        // Three SKUs on one item, 0.9 > 0.8 > 0.7: both weaker ones are scaled once, in either order.
        let make = || {
            vec![
                vec![inst(0.7, 0, 10)],
                vec![inst(0.9, 0, 10)],
                vec![inst(0.8, 0, 9)],
            ]
        };
        let mut a = make();
        arbitrate(&mut a, &CrossSkuConfig::default(), 0.0);
        let mut b = make();
        b.reverse();
        arbitrate(&mut b, &CrossSkuConfig::default(), 0.0);
        b.reverse();
        let expect = vec![vec![0.7 * 0.6], vec![0.9], vec![0.8 * 0.6]];
        assert_eq!(scores(&a), expect);
        assert_eq!(scores(&b), expect);
    }

    #[test]
    fn small_overlaps_one_sku_and_factor_one_change_nothing() {
        // IoU of x 0..10 and x 8..18 is 2 / 18 < 0.3.
        let mut per_sku = vec![vec![inst(0.9, 0, 10)], vec![inst(0.5, 8, 18)]];
        arbitrate(&mut per_sku, &CrossSkuConfig::default(), 0.0);
        assert_eq!(scores(&per_sku), vec![vec![0.9], vec![0.5]]);
        // Two instances of one SKU never compete here (that is the mask NMS's job).
        let mut one = vec![vec![inst(0.9, 0, 10), inst(0.5, 0, 10)]];
        arbitrate(&mut one, &CrossSkuConfig::default(), 0.0);
        assert_eq!(scores(&one), vec![vec![0.9, 0.5]]);
        let off = CrossSkuConfig {
            factor: 1.0,
            ..CrossSkuConfig::default()
        };
        let mut same = vec![vec![inst(0.9, 0, 10)], vec![inst(0.5, 0, 10)]];
        arbitrate(&mut same, &off, 0.0);
        assert_eq!(scores(&same), vec![vec![0.9], vec![0.5]]);
    }

    #[test]
    fn scaled_below_the_cut_is_dropped_and_lists_resorted() {
        let make = || {
            vec![
                vec![inst(0.9, 0, 10)],
                vec![inst(0.6, 0, 10), inst(0.5, 12, 18)],
            ]
        };
        let mut per_sku = make();
        // 0.6 * 0.6 = 0.36 < 0.4: dropped; 0.5 stays.
        arbitrate(&mut per_sku, &CrossSkuConfig::default(), 0.4);
        assert_eq!(scores(&per_sku), vec![vec![0.9], vec![0.5]]);
        // With a low cut it stays, now after the other item.
        let mut per_sku = make();
        arbitrate(&mut per_sku, &CrossSkuConfig::default(), 0.1);
        assert_eq!(scores(&per_sku), vec![vec![0.9], vec![0.5, 0.6 * 0.6]]);
    }

    #[test]
    fn settings_are_validated() {
        assert!(CrossSkuConfig::default().validate().is_ok());
        for (iou, factor) in [
            (1.0, 0.5),
            (-0.1, 0.5),
            (0.3, 0.0),
            (0.3, 1.5),
            (f32::NAN, 0.5),
        ] {
            assert!(CrossSkuConfig { iou, factor }.validate().is_err());
        }
    }
}
