//! Network predictions -> instances at the original image size: score threshold, letterbox undone, box-
//! relative DCT masks pasted into their boxes (cost ~ box area), COCO RLE, optional mask NMS, and a minimum-
//! area rotated box per mask for grasping.

use crate::inference::arbitration::CrossSkuConfig;
use crate::inference::config::{FALLBACK_MASK_THRESHOLD, FALLBACK_SCORE_THRESHOLD};
use crate::inference::instance::{Instance, RotatedBox};
use crate::model::dct::MaskCodec;
use crate::rle::{self, Rle, RleBuilder};

/// How the original image was fitted onto the model's fixed canvas: resized by `scale` (same on both axes,
/// keep aspect), placed at the top-left, rest padded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Letterbox {
    pub orig_width: u32,
    pub orig_height: u32,
    pub canvas_width: u32,
    pub canvas_height: u32,
    pub scale: f32,
}

impl Letterbox {
    /// Largest scale that fits the whole image on the canvas. A zero-sized image gets scale 1.
    pub fn fit(orig_width: u32, orig_height: u32, canvas_width: u32, canvas_height: u32) -> Self {
        let scale = if orig_width == 0 || orig_height == 0 {
            1.0
        } else {
            (canvas_width as f32 / orig_width as f32).min(canvas_height as f32 / orig_height as f32)
        };
        Letterbox {
            orig_width,
            orig_height,
            canvas_width,
            canvas_height,
            scale,
        }
    }

    /// Size of the resized image on the canvas (rounded, never larger than the canvas).
    pub fn resized_size(&self) -> (u32, u32) {
        let w = (self.orig_width as f32 * self.scale).round() as u32;
        let h = (self.orig_height as f32 * self.scale).round() as u32;
        (w.min(self.canvas_width), h.min(self.canvas_height))
    }

    /// Canvas pixels (xyxy) -> original pixels (xyxy), not clipped.
    pub fn canvas_to_orig(&self, xyxy: [f32; 4]) -> [f32; 4] {
        xyxy.map(|v| v / self.scale)
    }

    /// Original pixels (xyxy) -> canvas pixels (xyxy).
    pub fn orig_to_canvas(&self, xyxy: [f32; 4]) -> [f32; 4] {
        xyxy.map(|v| v * self.scale)
    }

    /// A network box, normalised (cx, cy, w, h) on the canvas -> original pixels (xyxy), not clipped.
    pub fn normalized_to_orig(&self, cxcywh: [f32; 4]) -> [f32; 4] {
        let [cx, cy, w, h] = cxcywh;
        let (cw, ch) = (self.canvas_width as f32, self.canvas_height as f32);
        self.canvas_to_orig([
            (cx - 0.5 * w) * cw,
            (cy - 0.5 * h) * ch,
            (cx + 0.5 * w) * cw,
            (cy + 0.5 * h) * ch,
        ])
    }

    /// Original pixels (xyxy) -> normalised (cx, cy, w, h) on the canvas (the training target form).
    pub fn orig_to_normalized(&self, xyxy: [f32; 4]) -> [f32; 4] {
        let [x0, y0, x1, y1] = self.orig_to_canvas(xyxy);
        let (cw, ch) = (self.canvas_width as f32, self.canvas_height as f32);
        [
            0.5 * (x0 + x1) / cw,
            0.5 * (y0 + y1) / ch,
            (x1 - x0) / cw,
            (y1 - y0) / ch,
        ]
    }
}

/// Raw network output for one (image, SKU) item: probabilities, boxes as normalised (cx, cy, w, h) on the
/// canvas, mask coefficient vectors (box-relative, see dct.rs) and, for the queries the refinement head
/// saw, their refined masks.
#[derive(Debug, Clone, Default)]
pub struct RawDetections {
    pub scores: Vec<f32>,
    pub boxes: Vec<[f32; 4]>,
    pub mask_coeffs: Vec<Vec<f32>>,
    /// Per query (empty: none refined), the refined mask that replaces its DCT mask.
    pub refined: Vec<Option<SoftMask>>,
}

/// A soft mask on a G x G grid over `region` (normalised (cx, cy, w, h) on the canvas), row-major
/// probabilities.
#[derive(Debug, Clone, PartialEq)]
pub struct SoftMask {
    pub grid: usize,
    pub region: [f32; 4],
    pub probs: Vec<f32>,
}

/// Mask IoU above which a lower-scored instance is dropped as a duplicate: two items of one SKU in a bin
/// rarely share half their pixels; two queries on one item often do (docs/ARCHITECTURE.md). A checkpoint
/// whose re-scoring weighs overlaps itself (pixel occupancy) sets a higher `mask_nms_iou`.
pub const DEFAULT_NMS_IOU: f32 = 0.5;

/// Instances per item when a caller sets no limit of its own (`serve --default-max-instances`,
/// `segment --max-instances`).
pub const DEFAULT_MAX_INSTANCES: usize = 100;

#[derive(Debug, Clone, Copy)]
pub struct PostprocessConfig {
    /// Keep detections with score >= this.
    pub score_threshold: f32,
    /// At most this many instances; 0 means no limit (the proto3 default of an unset field).
    pub max_instances: usize,
    /// Soft mask value at or above which a pixel is object.
    pub mask_threshold: f32,
    /// Drop an instance whose mask IoU with a higher-scored kept one exceeds this.
    pub nms_iou: Option<f32>,
    /// Drop a mask's parts smaller than this fraction of its largest ([`super::mask_parts`]); `None`:
    /// every part kept.
    pub mask_min_part: Option<f32>,
    /// Between the SKUs of one scene ([`crate::inference::arbitration`]); `None`: each SKU on its own. Applied by
    /// [`crate::inference::job::SegmentJob::finish`], not by [`instances`] (one SKU).
    pub cross_sku: Option<CrossSkuConfig>,
    /// Pixel occupancy's decay ([`crate::inference::occupancy`]); when set it replaces the cross-SKU
    /// arbitration, and `cross_sku` only says whether the SKUs weigh on each other. `None`: off.
    pub occupancy_decay: Option<f32>,
}

impl Default for PostprocessConfig {
    fn default() -> Self {
        PostprocessConfig {
            // A checkpoint carries its own thresholds: `Pipeline::postprocess_defaults`.
            score_threshold: FALLBACK_SCORE_THRESHOLD,
            max_instances: DEFAULT_MAX_INSTANCES,
            mask_threshold: FALLBACK_MASK_THRESHOLD,
            nms_iou: Some(DEFAULT_NMS_IOU),
            mask_min_part: None,
            cross_sku: Some(CrossSkuConfig::default()),
            occupancy_decay: None,
        }
    }
}

/// Predictions for one item -> instances, best first. Entries whose box or mask vector is missing or
/// degenerate are skipped rather than failing the whole item.
pub fn instances(
    raw: &RawDetections,
    letterbox: &Letterbox,
    codec: &MaskCodec,
    cfg: &PostprocessConfig,
) -> Vec<Instance> {
    let mut order: Vec<usize> = raw
        .scores
        .iter()
        .enumerate()
        .filter(|(_, s)| s.is_finite() && **s >= cfg.score_threshold)
        .map(|(i, _)| i)
        .collect();
    order.sort_by(|&a, &b| raw.scores[b].total_cmp(&raw.scores[a]));
    let limit = if cfg.max_instances == 0 {
        usize::MAX
    } else {
        cfg.max_instances
    };
    let (w, h) = (letterbox.orig_width, letterbox.orig_height);
    let r = codec.config().resolution;
    let mut out: Vec<Instance> = Vec::new();
    for i in order {
        // Sorted best first and NMS only removes: stop as soon as the list is full.
        if out.len() >= limit {
            break;
        }
        let (Some(b), Some(coeffs)) = (raw.boxes.get(i), raw.mask_coeffs.get(i)) else {
            continue;
        };
        let xyxy = letterbox.normalized_to_orig(*b);
        if !xyxy.iter().all(|v| v.is_finite()) || xyxy[2] <= xyxy[0] || xyxy[3] <= xyxy[1] {
            continue;
        }
        let mask = match raw.refined.get(i).and_then(Option::as_ref) {
            Some(m) => {
                let region = letterbox.normalized_to_orig(m.region);
                if !region.iter().all(|v| v.is_finite()) {
                    continue;
                }
                paste_mask(&m.probs, m.grid, region, w, h, cfg.mask_threshold)
            }
            None => paste_mask(&codec.decode(coeffs), r, xyxy, w, h, cfg.mask_threshold),
        };
        let mask = match cfg.mask_min_part {
            Some(f) => super::mask_parts::keep_main_parts(mask, f),
            None => mask,
        };
        if mask.area() == 0 {
            continue;
        }
        if let Some(t) = cfg.nms_iou {
            if out
                .iter()
                .any(|k| rle::iou(&mask, &k.mask, false) > t as f64)
            {
                continue;
            }
        }
        out.push(Instance::of_mask(raw.scores[i], mask));
    }
    out
}

/// Bilinear sampling position along one axis: for each output pixel in `lo..hi`, the two grid cells and
/// the weight of the second. The grid's cell k is centred at `start + (k + 0.5) * len / r`.
fn axis_samples(start: f64, len: f64, r: usize, lo: usize, hi: usize) -> Vec<(usize, usize, f32)> {
    let last = r.saturating_sub(1) as f64;
    (lo..hi)
        .map(|p| {
            let g = ((p as f64 + 0.5 - start) / len * r as f64 - 0.5).clamp(0.0, last);
            let g0 = g.floor();
            let i0 = g0 as usize;
            (i0, (i0 + 1).min(r - 1), (g - g0) as f32)
        })
        .collect()
}

/// Pixel indices whose centres fall in `[a, b)`, clipped to `0..n`.
fn pixel_span(a: f32, b: f32, n: u32) -> (usize, usize) {
    let lo = (a as f64 - 0.5).ceil().clamp(0.0, n as f64) as usize;
    let hi = (b as f64 - 0.5).ceil().clamp(0.0, n as f64) as usize;
    (lo, hi.max(lo))
}

/// Pastes an R x R soft mask (row-major) into box `xyxy` of a `width` x `height` image and thresholds it,
/// building the RLE column by column; only pixels whose centres are inside the box are visited.
pub fn paste_mask(
    soft: &[f32],
    r: usize,
    xyxy: [f32; 4],
    width: u32,
    height: u32,
    threshold: f32,
) -> Rle {
    let mut b = RleBuilder::new(height, width);
    if r == 0 || soft.len() < r * r {
        return b.finish();
    }
    let (xa, xb) = pixel_span(xyxy[0], xyxy[2], width);
    let (ya, yb) = pixel_span(xyxy[1], xyxy[3], height);
    let bw = (xyxy[2] - xyxy[0]) as f64;
    let bh = (xyxy[3] - xyxy[1]) as f64;
    let cols = axis_samples(xyxy[0] as f64, bw, r, xa, xb);
    let rows = axis_samples(xyxy[1] as f64, bh, r, ya, yb);
    // Only grid rows some output row reads.
    let (ga, gb) = match (rows.first(), rows.last()) {
        (Some(f), Some(l)) => (f.0, l.1 + 1),
        _ => return b.finish(),
    };
    // Consecutive output rows between the same two grid rows: within such a group the lerp is monotone
    // in the weight, so the threshold splits it at one point found by binary search (exactly the per-pixel
    // result, at ~R evaluations per column instead of one per pixel).
    let mut groups: Vec<(usize, usize, usize, usize)> = Vec::new(); // (v0, v1, first, end) into `rows`
    for (i, &(v0, v1, _)) in rows.iter().enumerate() {
        match groups.last_mut() {
            Some(g) if g.0 == v0 && g.1 == v1 => g.3 = i + 1,
            _ => groups.push((v0, v1, i, i + 1)),
        }
    }
    let fv: Vec<f32> = rows.iter().map(|r| r.2).collect();
    let mut col = vec![0f32; r];
    for (k, &(u0, u1, fu)) in cols.iter().enumerate() {
        // Interpolate the two grid columns once; then each output pixel is a 1-D lerp along rows.
        for g in ga..gb {
            let row = &soft[g * r..(g + 1) * r];
            col[g] = row[u0] + (row[u1] - row[u0]) * fu;
        }
        b.zeros_until((xa + k) as u64 * height as u64 + ya as u64);
        // Runs of this column are gathered locally and handed to the builder only at value changes.
        let (mut run_one, mut run_len) = (false, 0u64);
        let mut emit = |one: bool, len: usize| {
            if len == 0 {
                return;
            }
            if one != run_one {
                b.push(run_one, run_len);
                run_one = one;
                run_len = 0;
            }
            run_len += len as u64;
        };
        for &(v0, v1, first, end) in &groups {
            let (a, d) = (col[v0], col[v1] - col[v0]);
            let one = |f: &f32| a + d * *f >= threshold;
            let ws = &fv[first..end];
            // Fast paths: the whole group on one side of the threshold (the lerp is monotone).
            let (lo, hi) = (one(&ws[0]), one(&ws[ws.len() - 1]));
            if lo == hi {
                emit(lo, ws.len());
            } else if d >= 0.0 {
                let split = ws.partition_point(|f| !one(f));
                emit(false, split);
                emit(true, ws.len() - split);
            } else {
                let split = ws.partition_point(one);
                emit(true, split);
                emit(false, ws.len() - split);
            }
        }
        b.push(run_one, run_len);
    }
    b.finish()
}

/// Minimum-area rectangle enclosing every mask pixel (each pixel a unit square): convex hull of the pixel
/// corners of each column's extreme rows, then the best hull-edge orientation (rotating calipers).
/// `None` for an empty mask.
pub fn min_area_rect(mask: &Rle) -> Option<RotatedBox> {
    let h = mask.height as u64;
    let w = mask.width as usize;
    if h == 0 || w == 0 {
        return None;
    }
    // Per column: (min row, max row) of object pixels.
    let mut ext: Vec<(u64, u64)> = vec![(u64::MAX, 0); w];
    let mut pos = 0u64;
    let n = h * w as u64;
    for (i, &c) in mask.counts.iter().enumerate() {
        let end = (pos + c as u64).min(n);
        if i % 2 == 1 && end > pos {
            let (c0, c1) = (pos / h, (end - 1) / h);
            for x in c0..=c1 {
                let lo = if x == c0 { pos % h } else { 0 };
                let hi = if x == c1 { (end - 1) % h } else { h - 1 };
                let e = &mut ext[x as usize];
                e.0 = e.0.min(lo);
                e.1 = e.1.max(hi);
            }
        }
        pos = end;
    }
    let mut pts: Vec<(f64, f64)> = Vec::new();
    for (x, &(lo, hi)) in ext.iter().enumerate() {
        if lo == u64::MAX {
            continue;
        }
        let (x0, x1) = (x as f64, x as f64 + 1.0);
        let (y0, y1) = (lo as f64, hi as f64 + 1.0);
        pts.extend_from_slice(&[(x0, y0), (x0, y1), (x1, y0), (x1, y1)]);
    }
    let hull = convex_hull(pts);
    if hull.len() < 3 {
        return None;
    }
    let mut best: Option<(f64, RotatedBox)> = None;
    for k in 0..hull.len() {
        let (p, q) = (hull[k], hull[(k + 1) % hull.len()]);
        let (dx, dy) = (q.0 - p.0, q.1 - p.1);
        let len = (dx * dx + dy * dy).sqrt();
        if len == 0.0 {
            continue;
        }
        let (ex, ey) = (dx / len, dy / len);
        let (mut amin, mut amax, mut bmin, mut bmax) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for &(x, y) in &hull {
            let a = x * ex + y * ey;
            let b = -x * ey + y * ex;
            amin = amin.min(a);
            amax = amax.max(a);
            bmin = bmin.min(b);
            bmax = bmax.max(b);
        }
        let area = (amax - amin) * (bmax - bmin);
        if best.as_ref().is_none_or(|(ba, _)| area < *ba - 1e-9) {
            let (ac, bc) = (0.5 * (amin + amax), 0.5 * (bmin + bmax));
            best = Some((
                area,
                canonical_box(
                    ac * ex - bc * ey,
                    ac * ey + bc * ex,
                    amax - amin,
                    bmax - bmin,
                    ey.atan2(ex).to_degrees(),
                ),
            ));
        }
    }
    best.map(|(_, b)| b)
}

/// Longer side as width, angle folded into [-90, 90).
fn canonical_box(cx: f64, cy: f64, w: f64, h: f64, angle: f64) -> RotatedBox {
    let (w, h, angle) = if w >= h {
        (w, h, angle)
    } else {
        (h, w, angle + 90.0)
    };
    let mut a = (angle + 90.0).rem_euclid(180.0) - 90.0;
    if a >= 90.0 {
        a -= 180.0;
    }
    RotatedBox {
        center_x: cx as f32,
        center_y: cy as f32,
        width: w as f32,
        height: h as f32,
        angle_deg: a as f32,
    }
}

/// Andrew's monotone chain; counter-clockwise (in y-up terms), no collinear points.
fn convex_hull(mut pts: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    pts.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    pts.dedup();
    if pts.len() < 3 {
        return pts;
    }
    let cross = |o: (f64, f64), a: (f64, f64), b: (f64, f64)| {
        (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0)
    };
    let mut hull: Vec<(f64, f64)> = Vec::with_capacity(pts.len() + 1);
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &(f64, f64)>> = if pass == 0 {
            Box::new(pts.iter())
        } else {
            Box::new(pts.iter().rev())
        };
        for &p in iter {
            while hull.len() >= start + 2
                && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0
            {
                hull.pop();
            }
            hull.push(p);
        }
        hull.pop(); // the last point starts the other chain
    }
    hull
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::dct::{crop_to_box, MaskCodecConfig};

    /// Ellipse inscribed in `xyxy`, rasterised by pixel centres on a w x h image (row-major).
    fn ellipse_mask(w: usize, h: usize, xyxy: [f32; 4]) -> Vec<u8> {
        let (cx, cy) = (0.5 * (xyxy[0] + xyxy[2]), 0.5 * (xyxy[1] + xyxy[3]));
        let (rx, ry) = (0.5 * (xyxy[2] - xyxy[0]), 0.5 * (xyxy[3] - xyxy[1]));
        let mut m = vec![0u8; w * h];
        for y in 0..h {
            for x in 0..w {
                let dx = (x as f32 + 0.5 - cx) / rx;
                let dy = (y as f32 + 0.5 - cy) / ry;
                m[y * w + x] = (dx * dx + dy * dy <= 1.0) as u8;
            }
        }
        m
    }

    fn rotated_rect_mask(w: usize, h: usize, rb: RotatedBox) -> Vec<u8> {
        let (s, c) = rb.angle_deg.to_radians().sin_cos();
        let mut m = vec![0u8; w * h];
        for y in 0..h {
            for x in 0..w {
                let (dx, dy) = (x as f32 + 0.5 - rb.center_x, y as f32 + 0.5 - rb.center_y);
                let a = dx * c + dy * s;
                let b = -dx * s + dy * c;
                m[y * w + x] = (a.abs() <= 0.5 * rb.width && b.abs() <= 0.5 * rb.height) as u8;
            }
        }
        m
    }

    fn pixel_iou(a: &[u8], b: &[u8]) -> f64 {
        let i = a
            .iter()
            .zip(b)
            .filter(|(x, y)| **x != 0 && **y != 0)
            .count();
        let u = a
            .iter()
            .zip(b)
            .filter(|(x, y)| **x != 0 || **y != 0)
            .count();
        i as f64 / u.max(1) as f64
    }

    fn codec() -> MaskCodec {
        MaskCodec::new(MaskCodecConfig::default())
    }

    /// One detection for an object whose true box (original pixels) is `xyxy`.
    fn detection(
        lb: &Letterbox,
        codec: &MaskCodec,
        mask: &[u8],
        xyxy: [f32; 4],
    ) -> ([f32; 4], Vec<f32>) {
        let r = codec.config().resolution;
        let target = crop_to_box(
            mask,
            lb.orig_height as usize,
            lb.orig_width as usize,
            xyxy,
            r,
        );
        (lb.orig_to_normalized(xyxy), codec.encode(&target))
    }

    #[test]
    fn letterbox_mapping_exact() {
        let lb = Letterbox::fit(800, 600, 400, 400);
        assert_eq!(lb.scale, 0.5);
        assert_eq!(lb.resized_size(), (400, 300));
        // Canvas box (150, 100)-(250, 200) is (300, 200)-(500, 400) in the original.
        let orig = lb.normalized_to_orig([0.5, 0.375, 0.25, 0.25]);
        assert_eq!(orig, [300.0, 200.0, 500.0, 400.0]);
        assert_eq!(lb.orig_to_normalized(orig), [0.5, 0.375, 0.25, 0.25]);
        // Tall image: height limits.
        let lb = Letterbox::fit(1000, 2000, 512, 512);
        assert_eq!(lb.scale, 0.256);
        assert_eq!(lb.resized_size(), (256, 512));
        let fhd = Letterbox::fit(1920, 1080, 1024, 1024);
        assert_eq!(fhd.resized_size(), (1024, 576));
        let b = fhd.normalized_to_orig([0.5, 0.25, 0.5, 0.5]);
        for (got, want) in b.iter().zip([480.0f32, 0.0, 1440.0, 960.0]) {
            assert!((got - want).abs() < 1e-3, "{b:?}");
        }
    }

    #[test]
    fn mask_vector_lands_in_its_box() {
        let lb = Letterbox::fit(640, 480, 512, 512);
        let codec = codec();
        let xyxy = [200.0, 120.0, 420.0, 300.0];
        let truth = ellipse_mask(640, 480, xyxy);
        let (b, coeffs) = detection(&lb, &codec, &truth, xyxy);
        let raw = RawDetections {
            scores: vec![0.9],
            boxes: vec![b],
            mask_coeffs: vec![coeffs],
            refined: Vec::new(),
        };
        let out = instances(&raw, &lb, &codec, &PostprocessConfig::default());
        assert_eq!(out.len(), 1);
        let inst = &out[0];
        assert_eq!((inst.mask.height, inst.mask.width), (480, 640));
        let got = inst.mask.to_mask();
        let iou = pixel_iou(&got, &truth);
        println!("paste IoU {iou:.4}");
        assert!(iou >= 0.9, "IoU {iou}");
        for (g, w) in inst.bbox.iter().zip([200.0f32, 120.0, 220.0, 180.0]) {
            assert!((g - w).abs() < 1e-2, "{:?}", inst.bbox);
        }
        // Nothing outside the box.
        let mb = inst.mask.bbox();
        assert!(
            mb[0] >= 200.0 && mb[1] >= 120.0 && mb[0] + mb[2] <= 420.0 && mb[1] + mb[3] <= 300.0
        );
    }

    #[test]
    fn box_partly_outside_is_clipped() {
        let lb = Letterbox::fit(300, 200, 300, 300);
        let codec = codec();
        let raw = RawDetections {
            scores: vec![0.8],
            // Full soft mask (DC only) over a box sticking out left and bottom.
            boxes: vec![lb.orig_to_normalized([-50.0, 150.0, 100.0, 260.0])],
            mask_coeffs: vec![codec.encode(&vec![1.0; 64 * 64])],
            refined: Vec::new(),
        };
        let out = instances(&raw, &lb, &codec, &PostprocessConfig::default());
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].bbox, [0.0, 150.0, 100.0, 50.0]);
        assert_eq!(out[0].mask.area(), 100 * 50);
    }

    /// The grouped run construction must equal plain per-pixel bilinear sampling + threshold.
    #[test]
    fn paste_equals_per_pixel_reference() {
        use rand::rngs::SmallRng;
        use rand::{Rng, SeedableRng};
        let mut rng = SmallRng::seed_from_u64(17);
        let codec = MaskCodec::new(MaskCodecConfig {
            resolution: 16,
            coefficients: 30,
        });
        let r = 16;
        let (w, h) = (97u32, 83u32);
        let mut mixed = 0;
        for _ in 0..40 {
            let coeffs: Vec<f32> = (0..30)
                .map(|k| rng.random_range(-1.0..1.0f32) * 8.0 / (1.0 + k as f32))
                .collect();
            let soft = codec.decode(&coeffs);
            let x0 = rng.random_range(-30.0..90.0f32);
            let y0 = rng.random_range(-30.0..80.0f32);
            let xyxy = [
                x0,
                y0,
                x0 + rng.random_range(0.5..90.0f32),
                y0 + rng.random_range(0.5..90.0f32),
            ];
            let thr = rng.random_range(0.2..0.8f32);
            let got = paste_mask(&soft, r, xyxy, w, h, thr);
            let mut want = vec![0u8; (w * h) as usize];
            let (bw, bh) = ((xyxy[2] - xyxy[0]) as f64, (xyxy[3] - xyxy[1]) as f64);
            for py in 0..h as usize {
                for px in 0..w as usize {
                    let (cx, cy) = (px as f32 + 0.5, py as f32 + 0.5);
                    if cx < xyxy[0] || cx >= xyxy[2] || cy < xyxy[1] || cy >= xyxy[3] {
                        continue;
                    }
                    let (u0, u1, fu) = axis_samples(xyxy[0] as f64, bw, r, px, px + 1)[0];
                    let (v0, v1, fv) = axis_samples(xyxy[1] as f64, bh, r, py, py + 1)[0];
                    let at =
                        |v: usize| soft[v * r + u0] + (soft[v * r + u1] - soft[v * r + u0]) * fu;
                    let val = at(v0) + (at(v1) - at(v0)) * fv;
                    want[py * w as usize + px] = (val >= thr) as u8;
                }
            }
            assert_eq!(got, Rle::from_mask(&want, h, w), "box {xyxy:?} thr {thr}");
            let area = got.area() as usize;
            mixed += (area > 0 && area < want.len()) as usize;
        }
        assert!(mixed >= 20, "only {mixed} non-trivial masks");
    }

    #[test]
    fn threshold_sort_and_max() {
        let lb = Letterbox::fit(200, 200, 200, 200);
        let codec = codec();
        let full = codec.encode(&vec![1.0; 64 * 64]);
        let scores = vec![0.3, 0.9, 0.6, 0.95, 0.49, 0.7];
        let boxes: Vec<[f32; 4]> = (0..scores.len())
            .map(|i| lb.orig_to_normalized([i as f32 * 30.0, 10.0, i as f32 * 30.0 + 20.0, 40.0]))
            .collect();
        let raw = RawDetections {
            mask_coeffs: vec![full; scores.len()],
            scores,
            boxes,
            refined: Vec::new(),
        };
        let mut cfg = PostprocessConfig {
            score_threshold: 0.5,
            max_instances: 0,
            mask_threshold: 0.5,
            nms_iou: None,
            mask_min_part: None,
            cross_sku: None,
            occupancy_decay: None,
        };
        let got: Vec<f32> = instances(&raw, &lb, &codec, &cfg)
            .iter()
            .map(|i| i.score)
            .collect();
        assert_eq!(got, vec![0.95, 0.9, 0.7, 0.6]);
        cfg.max_instances = 2;
        let out = instances(&raw, &lb, &codec, &cfg);
        assert_eq!(
            out.iter().map(|i| i.score).collect::<Vec<_>>(),
            vec![0.95, 0.9]
        );
        // Instance 3 (score 0.95) sits at x = 90.
        assert!((out[0].bbox[0] - 90.0).abs() < 1e-3);
        // An empty mask is dropped.
        let mut raw2 = raw.clone();
        raw2.mask_coeffs[3] = vec![0.0; 256];
        cfg.max_instances = 0;
        assert_eq!(instances(&raw2, &lb, &codec, &cfg).len(), 3);
    }

    #[test]
    fn a_refined_mask_replaces_the_dct_mask_on_its_region() {
        let lb = Letterbox::fit(200, 200, 200, 200);
        let codec = codec();
        let full = codec.encode(&vec![1.0; 64 * 64]);
        let boxes = vec![
            lb.orig_to_normalized([40.0, 40.0, 120.0, 120.0]),
            lb.orig_to_normalized([140.0, 140.0, 180.0, 180.0]),
        ];
        // Query 0's refined mask: the left half of a region wider than its box (0..160 px).
        let probs: Vec<f32> = (0..16 * 16).map(|i| f32::from(i % 16 < 8)).collect();
        let region = lb.orig_to_normalized([0.0, 40.0, 160.0, 120.0]);
        let raw = RawDetections {
            scores: vec![0.9, 0.8],
            boxes,
            mask_coeffs: vec![full; 2],
            refined: vec![
                Some(SoftMask {
                    grid: 16,
                    region,
                    probs,
                }),
                None,
            ],
        };
        // At 0.5 the half-and-half grid's edge falls on a pixel boundary.
        let cfg = PostprocessConfig {
            mask_threshold: 0.5,
            ..Default::default()
        };
        let out = instances(&raw, &lb, &codec, &cfg);
        assert_eq!(out.len(), 2);
        // Refined: x in 0..80 (reaching left of its box), rows 40..120.
        let m = out[0].mask.to_mask();
        let at = |x: usize, y: usize| m[y * 200 + x];
        assert_eq!(out[0].mask.area(), 80 * 80);
        assert!(at(10, 60) == 1 && at(79, 60) == 1 && at(81, 60) == 0 && at(10, 30) == 0);
        // The box is the returned mask's (0..80 x 40..120), not the network's looser one (40..120).
        assert_eq!(out[0].bbox, [0.0, 40.0, 80.0, 80.0]);
        assert_eq!(out[0].bbox, out[0].mask.bbox());
        // Not refined: the DCT mask fills its box.
        let full_area = out[1].mask.area() as f64;
        assert!((full_area - 1600.0).abs() < 100.0, "{full_area}");
    }

    #[test]
    fn a_mask_without_its_stray_part_has_a_tight_box() {
        let lb = Letterbox::fit(200, 200, 200, 200);
        let codec = codec();
        let full = codec.encode(&vec![1.0; 64 * 64]);
        // A 16x16 grid over 0..160 px: a 6x6-cell block and one far cell (10 px a side each cell).
        let probs: Vec<f32> = (0..16 * 16)
            .map(|i| f32::from((i / 16 < 6 && i % 16 < 6) || i == 15 * 16 + 15))
            .collect();
        let raw = RawDetections {
            scores: vec![0.9],
            boxes: vec![lb.orig_to_normalized([0.0, 0.0, 160.0, 160.0])],
            mask_coeffs: vec![full],
            refined: vec![Some(SoftMask {
                grid: 16,
                region: lb.orig_to_normalized([0.0, 0.0, 160.0, 160.0]),
                probs,
            })],
        };
        let mut cfg = PostprocessConfig {
            mask_threshold: 0.5,
            ..Default::default()
        };
        let all = instances(&raw, &lb, &codec, &cfg).remove(0);
        cfg.mask_min_part = Some(0.3);
        let main = instances(&raw, &lb, &codec, &cfg).remove(0);
        // Bilinear sampling rounds the lone cell off to a few dozen pixels near (150, 150).
        assert!(all.mask.area() > 60 * 60 + 50, "{}", all.mask.area());
        assert!(all.bbox[2] > 150.0 && all.bbox[3] > 150.0, "{:?}", all.bbox);
        // What is left is exactly the block's pixels of the full mask.
        let (a, m) = (all.mask.to_mask(), main.mask.to_mask());
        let block: Vec<u8> = (0..200 * 200)
            .map(|p| {
                if p % 200 < 100 && p / 200 < 100 {
                    a[p]
                } else {
                    0
                }
            })
            .collect();
        assert_eq!(m, block);
        assert_eq!(main.bbox, [0.0, 0.0, 60.0, 60.0]);
        assert_eq!(main.bbox, main.mask.bbox());
    }

    #[test]
    fn mask_nms_drops_duplicates() {
        let lb = Letterbox::fit(200, 200, 200, 200);
        let codec = codec();
        let full = codec.encode(&vec![1.0; 64 * 64]);
        let raw = RawDetections {
            scores: vec![0.8, 0.9, 0.7],
            boxes: vec![
                lb.orig_to_normalized([10.0, 10.0, 100.0, 100.0]),
                lb.orig_to_normalized([12.0, 10.0, 100.0, 102.0]),
                lb.orig_to_normalized([120.0, 120.0, 180.0, 180.0]),
            ],
            mask_coeffs: vec![full; 3],
            refined: Vec::new(),
        };
        let mut cfg = PostprocessConfig {
            score_threshold: 0.0,
            max_instances: 10,
            mask_threshold: 0.5,
            nms_iou: Some(0.5),
            mask_min_part: None,
            cross_sku: None,
            occupancy_decay: None,
        };
        let kept: Vec<f32> = instances(&raw, &lb, &codec, &cfg)
            .iter()
            .map(|i| i.score)
            .collect();
        assert_eq!(kept, vec![0.9, 0.7]);
        cfg.nms_iou = None;
        assert_eq!(instances(&raw, &lb, &codec, &cfg).len(), 3);
    }

    #[test]
    fn rotated_rectangles() {
        let (w, h) = (600usize, 400usize);
        let cases = [
            (30.0f32, 160.0f32, 60.0f32, 30.0f32),
            (-45.0, 200.0, 80.0, -45.0),
            (120.0, 150.0, 50.0, -60.0),
            // Taller than wide: the long side becomes the width, angle turns by 90.
            (10.0, 40.0, 150.0, -80.0),
            (0.0, 100.0, 30.0, 0.0),
        ];
        for (angle, bw, bh, want_angle) in cases {
            let truth = RotatedBox {
                center_x: 300.3,
                center_y: 200.7,
                width: bw,
                height: bh,
                angle_deg: angle,
            };
            let m = rotated_rect_mask(w, h, truth);
            let rb = min_area_rect(&Rle::from_mask(&m, h as u32, w as u32)).unwrap();
            let (lw, lh) = (bw.max(bh), bw.min(bh));
            let mut da = (rb.angle_deg - want_angle).abs();
            da = da.min(180.0 - da);
            assert!(da <= 2.0, "{truth:?} -> {rb:?}");
            assert!((rb.width - lw).abs() <= 2.0, "{truth:?} -> {rb:?}");
            assert!((rb.height - lh).abs() <= 2.0, "{truth:?} -> {rb:?}");
            assert!((rb.center_x - 300.3).abs() <= 1.0 && (rb.center_y - 200.7).abs() <= 1.0);
            assert!((-90.0..90.0).contains(&rb.angle_deg));
        }
        // Axis-aligned block: exact.
        let mut m = vec![0u8; 50 * 40];
        for y in 5..15 {
            for x in 10..40 {
                m[y * 50 + x] = 1;
            }
        }
        let rb = min_area_rect(&Rle::from_mask(&m, 40, 50)).unwrap();
        assert_eq!(
            (rb.center_x, rb.center_y, rb.width, rb.height, rb.angle_deg),
            (25.0, 10.0, 30.0, 10.0, 0.0)
        );
        assert!(min_area_rect(&Rle::empty(10, 10)).is_none());
        let one = min_area_rect(&Rle::from_mask(&[0, 0, 0, 1], 2, 2)).unwrap();
        assert_eq!(
            (one.center_x, one.center_y, one.width, one.height),
            (1.5, 1.5, 1.0, 1.0)
        );
    }

    /// Their cost: `cargo bench --bench postprocess`.
    #[test]
    fn ten_separate_instances_on_full_hd_are_all_kept() {
        let lb = Letterbox::fit(1920, 1080, 1024, 1024);
        let codec = codec();
        let mut raw = RawDetections::default();
        for i in 0..10 {
            let x0 = 60.0 + 170.0 * i as f32;
            let y0 = 100.0 + 40.0 * i as f32;
            let xyxy = [
                x0,
                y0,
                x0 + 160.0 + 10.0 * i as f32,
                y0 + 300.0 + 20.0 * i as f32,
            ];
            let r = codec.config().resolution;
            // Ellipse target directly in box coordinates (cheap to build).
            let target: Vec<f32> = (0..r * r)
                .map(|k| {
                    let (u, v) = ((k % r) as f32 + 0.5, (k / r) as f32 + 0.5);
                    let (du, dv) = (u / r as f32 - 0.5, v / r as f32 - 0.5);
                    (du * du + dv * dv <= 0.25) as u8 as f32
                })
                .collect();
            raw.scores.push(0.9 - 0.01 * i as f32);
            raw.boxes.push(lb.orig_to_normalized(xyxy));
            raw.mask_coeffs.push(codec.encode(&target));
        }
        let cfg = PostprocessConfig {
            score_threshold: 0.5,
            max_instances: 100,
            mask_threshold: 0.5,
            nms_iou: Some(0.7),
            mask_min_part: None,
            cross_sku: None,
            occupancy_decay: None,
        };
        assert_eq!(instances(&raw, &lb, &codec, &cfg).len(), 10);
    }
}
