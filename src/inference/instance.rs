//! What a Segment call returns per detected item, at the original image's size.

use crate::inference::postprocess::min_area_rect;
use crate::rle::Rle;

/// Minimum-area enclosing rectangle. `width` is the longer side, `angle_deg` its direction from the +x axis
/// in image coordinates (y down, so positive angles turn clockwise on screen), in [-90, 90).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RotatedBox {
    pub center_x: f32,
    pub center_y: f32,
    pub width: f32,
    pub height: f32,
    pub angle_deg: f32,
}

#[derive(Debug, Clone)]
pub struct Instance {
    pub score: f32,
    /// xywh px, original image: the box of `mask`, so that a gripper planner reading the box and one
    /// reading the mask see the same item (the network's own box is looser and only places the mask).
    pub bbox: [f32; 4],
    pub mask: Rle,
    pub rotated_box: RotatedBox,
}

impl Instance {
    /// The instance of `mask`: its box and minimum-area rotated box are the mask's.
    pub fn of_mask(score: f32, mask: Rle) -> Instance {
        let bbox = mask.bbox();
        let rotated_box = min_area_rect(&mask).unwrap_or(RotatedBox {
            center_x: bbox[0] + 0.5 * bbox[2],
            center_y: bbox[1] + 0.5 * bbox[3],
            width: bbox[2],
            height: bbox[3],
            angle_deg: 0.0,
        });
        Instance {
            score,
            bbox,
            mask,
            rotated_box,
        }
    }
}

/// After a step that re-scored `list`: drops what fell under the caller's cut, sorts the rest best
/// first.
pub fn cut_and_sort(list: &mut Vec<Instance>, score_threshold: f32) {
    list.retain(|i| i.score >= score_threshold);
    list.sort_by(|x, y| y.score.total_cmp(&x.score));
}

/// Instances for the tests of the steps that re-score them.
#[cfg(test)]
pub(crate) mod test_support {
    use super::Instance;
    use crate::rle::Rle;

    /// Width and height of the test scene.
    pub const W: u32 = 20;
    pub const H: u32 = 10;

    /// An instance whose mask is the column band x0..x1 (all rows) of the W x H scene.
    pub fn band(score: f32, x0: usize, x1: usize) -> Instance {
        let mut m = vec![0u8; (W * H) as usize];
        for y in 0..H as usize {
            m[y * W as usize + x0..y * W as usize + x1].fill(1);
        }
        Instance::of_mask(score, Rle::from_mask(&m, H, W))
    }

    pub fn scores(per_sku: &[Vec<Instance>]) -> Vec<Vec<f32>> {
        per_sku
            .iter()
            .map(|l| l.iter().map(|i| i.score).collect())
            .collect()
    }
}
