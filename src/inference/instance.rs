//! What a Segment call returns per detected item, at the original image's size.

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
