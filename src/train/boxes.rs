//! Box geometry shared by the matcher (f64 on the CPU, detached) and the loss (candle tensors, with
//! gradients). Boxes are `cxcywh` normalised to the canvas, as the box head predicts them.

use candle_core::{Result, Tensor};

/// `cxcywh` to `xyxy`.
pub fn cxcywh_to_xyxy(b: [f64; 4]) -> [f64; 4] {
    let [cx, cy, w, h] = b;
    [cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h]
}

/// Intersection and union areas of two `xyxy` boxes.
fn overlap(a: [f64; 4], b: [f64; 4]) -> (f64, f64) {
    let area = |r: [f64; 4]| (r[2] - r[0]).max(0.0) * (r[3] - r[1]).max(0.0);
    let iw = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let ih = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = iw * ih;
    (inter, area(a) + area(b) - inter)
}

/// IoU of two `xyxy` boxes (0 for degenerate ones).
pub fn iou_xyxy(a: [f64; 4], b: [f64; 4]) -> f64 {
    let (inter, union) = overlap(a, b);
    inter / (union + 1e-9)
}

/// Generalised IoU of two `xyxy` boxes, in [-1, 1] (1 for identical boxes).
pub fn giou_xyxy(a: [f64; 4], b: [f64; 4]) -> f64 {
    let (inter, union) = overlap(a, b);
    let ew = a[2].max(b[2]) - a[0].min(b[0]);
    let eh = a[3].max(b[3]) - a[1].min(b[1]);
    let enclose = (ew * eh).max(0.0);
    // The epsilon keeps degenerate (zero-area) predictions finite.
    let iou = inter / (union + 1e-9);
    iou - (enclose - union) / (enclose + 1e-9)
}

/// `[n, 4]` `cxcywh` to `[n, 4]` `xyxy`.
pub fn cxcywh_to_xyxy_t(b: &Tensor) -> Result<Tensor> {
    let cx = b.narrow(1, 0, 1)?;
    let cy = b.narrow(1, 1, 1)?;
    let hw = (b.narrow(1, 2, 1)? * 0.5)?;
    let hh = (b.narrow(1, 3, 1)? * 0.5)?;
    Tensor::cat(&[(&cx - &hw)?, (&cy - &hh)?, (&cx + &hw)?, (&cy + &hh)?], 1)
}

/// Elementwise GIoU of two `[n, 4]` `xyxy` tensors: `[n]`.
pub fn giou_xyxy_t(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let col = |t: &Tensor, i: usize| t.narrow(1, i, 1);
    let (ax0, ay0, ax1, ay1) = (col(a, 0)?, col(a, 1)?, col(a, 2)?, col(a, 3)?);
    let (bx0, by0, bx1, by1) = (col(b, 0)?, col(b, 1)?, col(b, 2)?, col(b, 3)?);
    let area_a = ((&ax1 - &ax0)?.relu()? * (&ay1 - &ay0)?.relu()?)?;
    let area_b = ((&bx1 - &bx0)?.relu()? * (&by1 - &by0)?.relu()?)?;
    let iw = (ax1.minimum(&bx1)? - ax0.maximum(&bx0)?)?.relu()?;
    let ih = (ay1.minimum(&by1)? - ay0.maximum(&by0)?)?.relu()?;
    let inter = (iw * ih)?;
    let union = ((area_a + area_b)? - &inter)?;
    let ew = (ax1.maximum(&bx1)? - ax0.minimum(&bx0)?)?;
    let eh = (ay1.maximum(&by1)? - ay0.minimum(&by0)?)?;
    let enclose = (ew * eh)?.relu()?;
    let iou = (inter / (&union + 1e-7)?)?;
    let penalty = ((&enclose - &union)? / (enclose + 1e-7)?)?;
    (iou - penalty)?.squeeze(1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn giou_scalar_cases() {
        let a = [0.0, 0.0, 1.0, 1.0];
        assert!((giou_xyxy(a, a) - 1.0).abs() < 1e-6);
        // Half overlap: IoU 1/3, enclosing box equals the union.
        assert!((giou_xyxy(a, [0.5, 0.0, 1.5, 1.0]) - 1.0 / 3.0).abs() < 1e-6);
        // Disjoint, gap of 1: IoU 0, union 2, enclosure 3 -> -1/3.
        assert!((giou_xyxy(a, [2.0, 0.0, 3.0, 1.0]) + 1.0 / 3.0).abs() < 1e-6);
        let xyxy = cxcywh_to_xyxy([0.3, 0.4, 0.2, 0.1]);
        for (got, want) in xyxy.iter().zip([0.2, 0.35, 0.4, 0.45]) {
            assert!((got - want).abs() < 1e-12, "{xyxy:?}");
        }
    }

    #[test]
    fn giou_tensor_matches_scalar() -> anyhow::Result<()> {
        let a = [
            [0.2f32, 0.3, 0.2, 0.4],
            [0.5, 0.5, 0.1, 0.1],
            [0.1, 0.1, 0.05, 0.3],
        ];
        let b = [
            [0.25f32, 0.3, 0.1, 0.4],
            [0.8, 0.8, 0.2, 0.1],
            [0.1, 0.1, 0.05, 0.3],
        ];
        let ta = Tensor::from_iter(a.iter().flatten().copied(), &Device::Cpu)?.reshape((3, 4))?;
        let tb = Tensor::from_iter(b.iter().flatten().copied(), &Device::Cpu)?.reshape((3, 4))?;
        let g = giou_xyxy_t(&cxcywh_to_xyxy_t(&ta)?, &cxcywh_to_xyxy_t(&tb)?)?.to_vec1::<f32>()?;
        for i in 0..3 {
            let f = |r: [f32; 4]| cxcywh_to_xyxy(r.map(f64::from));
            let want = giou_xyxy(f(a[i]), f(b[i]));
            assert!((g[i] as f64 - want).abs() < 1e-5, "{i}: {} vs {want}", g[i]);
        }
        Ok(())
    }
}
