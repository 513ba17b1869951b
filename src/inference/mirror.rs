//! Test-time mirroring: a scene also goes through the network mirrored left-right, the mirrored view's
//! detections are mapped back onto the image, and the SKU's two lists are joined before
//! post-processing, whose mask NMS then keeps one mask per item where the views agree and both where
//! they segment it differently.
//!
//! Why a plain union rather than pairing the views' queries: the gain is the second view's other mask
//! for the same box (one view separates two touching items the other merged), not agreement between
//! views (docs/ARCHITECTURE.md, "Measured choices"). The cost: twice the network's work, and both
//! views' false positives.
//!
//! Everything here works on [`RawDetections`] in the canvas's normalised coordinates; the scene sits at
//! the canvas's left edge ([`crate::inference::postprocess::Letterbox`]), so mirroring the image maps
//! `x -> extent - x`, where `extent` is the image's share of the canvas width.

use crate::inference::postprocess::RawDetections;
use crate::model::dct::MaskCodec;

/// Maps the detections of the mirrored view back onto the original image: box and refined-region
/// centres mirrored, refined grids reversed along x, DCT mask vectors mirrored in their (mirrored) box.
pub fn unmirror(raw: &mut RawDetections, extent: f32, codec: &MaskCodec) {
    for b in &mut raw.boxes {
        b[0] = extent - b[0];
    }
    for c in &mut raw.mask_coeffs {
        codec.mirror_x(c);
    }
    for m in raw.refined.iter_mut().flatten() {
        m.region[0] = extent - m.region[0];
        for row in m.probs.chunks_mut(m.grid.max(1)) {
            row.reverse();
        }
    }
}

/// One SKU's detections on the scene and (already [`unmirror`]ed) on its mirror -> one list, `a`'s
/// queries first.
pub fn join(mut a: RawDetections, b: RawDetections) -> RawDetections {
    // `refined` is empty (no head) or one entry per query: keep it aligned with the scores.
    let mut b_refined = b.refined;
    if !a.refined.is_empty() || !b_refined.is_empty() {
        a.refined.resize(a.scores.len(), None);
        b_refined.resize(b.scores.len(), None);
    }
    a.scores.extend(b.scores);
    a.boxes.extend(b.boxes);
    a.mask_coeffs.extend(b.mask_coeffs);
    a.refined.extend(b_refined);
    a
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inference::postprocess::SoftMask;
    use crate::model::dct::MaskCodecConfig;

    fn raw(scores: &[f32], boxes: &[[f32; 4]]) -> RawDetections {
        RawDetections {
            scores: scores.to_vec(),
            boxes: boxes.to_vec(),
            mask_coeffs: vec![vec![0.5, 0.25, -0.125]; scores.len()],
            refined: Vec::new(),
        }
    }

    #[test]
    fn unmirror_maps_boxes_grids_and_vectors_back() {
        let codec = MaskCodec::new(MaskCodecConfig {
            resolution: 4,
            coefficients: 3,
        });
        let mut r = raw(&[0.9], &[[0.2, 0.3, 0.1, 0.2]]);
        r.refined = vec![Some(SoftMask {
            grid: 2,
            region: [0.25, 0.3, 0.2, 0.2],
            probs: vec![1.0, 0.0, 0.5, 0.25],
        })];
        unmirror(&mut r, 0.8, &codec);
        assert!((r.boxes[0][0] - 0.6).abs() < 1e-6);
        assert_eq!(&r.boxes[0][1..], &[0.3, 0.1, 0.2]);
        let m = r.refined[0].as_ref().unwrap();
        assert!((m.region[0] - 0.55).abs() < 1e-6);
        assert_eq!(m.probs, vec![0.0, 1.0, 0.25, 0.5]);
        // Zig-zag (0,0), (0,1), (1,0): only the column frequency 1 changes sign.
        assert_eq!(r.mask_coeffs[0], vec![0.5, -0.25, -0.125]);
    }

    #[test]
    fn join_keeps_refined_aligned_when_one_view_has_none() {
        let mut a = raw(&[0.8], &[[0.2, 0.2, 0.1, 0.1]]);
        a.refined = vec![Some(SoftMask {
            grid: 1,
            region: [0.2, 0.2, 0.1, 0.1],
            probs: vec![1.0],
        })];
        let b = raw(&[0.5, 0.4], &[[0.6, 0.6, 0.1, 0.1], [0.8, 0.8, 0.1, 0.1]]);
        let f = join(a, b);
        assert_eq!(f.refined.len(), 3);
        assert!(f.refined[0].is_some() && f.refined[1].is_none());
        assert_eq!(f.scores, vec![0.8, 0.5, 0.4]);
    }
}
