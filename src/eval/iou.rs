//! IoU matrices between the detections and ground truth of one (image, category), as pycocotools'
//! `maskUtils.iou(dt, gt, iscrowd)`: for a crowd ground truth the union is the detection's area alone.

use anyhow::{ensure, Context, Result};

use crate::dataset::CocoRle;
use crate::rle::{self, Rle};

/// A box as pycocotools reads it from JSON: xywh in f64.
pub(crate) type Box64 = [f64; 4];

/// The f64 that Python's `float()` gives for the JSON text serde_json writes for `v`: serde_json prints
/// the shortest decimal that round-trips the f32, so parsing that decimal reproduces pycocotools' double
/// exactly (a plain `as f64` differs in the low bits and can flip an IoU sitting on a threshold).
pub(crate) fn json_f64(v: f32) -> f64 {
    if !v.is_finite() {
        return v as f64;
    }
    format!("{v}").parse::<f64>().unwrap_or(v as f64)
}

pub(crate) fn box64(b: &[f32; 4]) -> Box64 {
    [
        json_f64(b[0]),
        json_f64(b[1]),
        json_f64(b[2]),
        json_f64(b[3]),
    ]
}

/// `bbIou` of `maskApi.c`, operation for operation.
pub(crate) fn box_iou(d: &Box64, g: &Box64, g_is_crowd: bool) -> f64 {
    let da = d[2] * d[3];
    let ga = g[2] * g[3];
    let w = (d[2] + d[0]).min(g[2] + g[0]) - d[0].max(g[0]);
    if w <= 0.0 {
        return 0.0;
    }
    let h = (d[3] + d[1]).min(g[3] + g[1]) - d[1].max(g[1]);
    if h <= 0.0 {
        return 0.0;
    }
    let i = w * h;
    let u = if g_is_crowd { da } else { da + ga - i };
    i / u
}

/// Decodes a COCO compressed RLE, checking it has the size of the image it belongs to (pycocotools would
/// silently give IoU -1 for mismatched sizes; for us that is malformed input).
pub(crate) fn decode_rle(seg: &CocoRle, image_hw: [u32; 2], what: &str) -> Result<Rle> {
    ensure!(
        seg.size == image_hw,
        "{what}: segmentation size {:?} differs from its image's [height, width] {:?}",
        seg.size,
        image_hw
    );
    Rle::from_compressed(&seg.counts, seg.size[0], seg.size[1])
        .with_context(|| format!("{what}: bad RLE"))
}

/// Row-major `D x G` IoU matrix: `m[d * G + g]`.
pub(crate) struct IouMatrix {
    pub cols: usize,
    pub data: Vec<f64>,
}

impl IouMatrix {
    pub fn get(&self, d: usize, g: usize) -> f64 {
        self.data[d * self.cols + g]
    }
}

pub(crate) fn box_matrix(dts: &[Box64], gts: &[Box64], crowd: &[bool]) -> IouMatrix {
    let mut data = Vec::with_capacity(dts.len() * gts.len());
    for d in dts {
        for (g, &c) in gts.iter().zip(crowd) {
            data.push(box_iou(d, g, c));
        }
    }
    IouMatrix {
        cols: gts.len(),
        data,
    }
}

pub(crate) fn mask_matrix(dts: &[Rle], gts: &[Rle], crowd: &[bool]) -> IouMatrix {
    let mut data = Vec::with_capacity(dts.len() * gts.len());
    for d in dts {
        for (g, &c) in gts.iter().zip(crowd) {
            data.push(rle::iou(d, g, c));
        }
    }
    IouMatrix {
        cols: gts.len(),
        data,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_iou_hand_values() {
        let a = [0.0, 0.0, 10.0, 10.0];
        let b = [5.0, 0.0, 10.0, 10.0];
        // Intersection 50, union 150.
        assert!((box_iou(&a, &b, false) - 1.0 / 3.0).abs() < 1e-12);
        // Crowd: intersection over the detection's area.
        assert!((box_iou(&a, &b, true) - 0.5).abs() < 1e-12);
        assert_eq!(
            box_iou(&a, &[10.0, 0.0, 5.0, 5.0], false),
            0.0,
            "touching boxes do not overlap"
        );
        assert_eq!(box_iou(&a, &a, false), 1.0);
    }

    #[test]
    fn json_f64_matches_decimal_text() {
        assert_eq!(json_f64(12.3), 12.3_f64);
        assert_ne!(12.3_f32 as f64, 12.3_f64);
        assert_eq!(json_f64(7.0), 7.0);
    }
}
