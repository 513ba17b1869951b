//! COCO run-length encoding, bit-compatible with pycocotools (`maskApi.c`).
//!
//! Runs are taken over the mask in column-major (Fortran) order and always start with a run of zeros
//! (possibly of length 0). The compressed string form is pycocotools' `rleToString`: each count (after the
//! first two, as a delta from the count two positions back) is written as little-endian 5-bit groups with a
//! continuation bit, offset by ASCII 48.

use thiserror::Error;

/// Why a mask or compressed RLE string was rejected.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum RleError {
    #[error("invalid character {byte:#04x} at byte {pos} of compressed RLE (allowed: '0'..='o')")]
    InvalidChar { pos: usize, byte: u8 },
    #[error("compressed RLE ends inside a count (continuation bit set on the last character)")]
    Truncated,
    #[error("compressed RLE count {index} does not fit in 32 bits")]
    Overflow { index: usize },
    #[error("compressed RLE count {index} is negative ({value})")]
    NegativeCount { index: usize, value: i64 },
    #[error("RLE counts sum to {got} but the mask has {expected} pixels")]
    SizeMismatch { expected: u64, got: u64 },
}

/// An uncompressed COCO RLE: alternating zero/one run lengths in column-major order, zeros first.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rle {
    pub height: u32,
    pub width: u32,
    pub counts: Vec<u32>,
}

/// Largest number of 5-bit groups we accept for one count: 7 groups hold any i32 delta; more is garbage.
const MAX_GROUPS: u32 = 12;

impl Rle {
    /// Encodes a row-major mask (nonzero = object). A buffer shorter than `height * width` is treated as
    /// zero-padded and extra values are ignored; use [`Rle::try_from_mask`] to reject such buffers.
    pub fn from_mask(mask: &[u8], height: u32, width: u32) -> Rle {
        let (h, w) = (height as usize, width as usize);
        let mut b = RleBuilder::new(height, width);
        for x in 0..w {
            for y in 0..h {
                let v = mask.get(y * w + x).is_some_and(|&v| v != 0);
                b.push(v, 1);
            }
        }
        b.finish()
    }

    /// An all-zero mask, encoded as pycocotools does (one zero run covering everything).
    pub fn empty(height: u32, width: u32) -> Rle {
        Rle {
            height,
            width,
            // Saturates rather than overflowing: u32 counts cannot describe more pixels anyway.
            counts: vec![height.saturating_mul(width)],
        }
    }

    /// Number of pixels `height * width`.
    pub fn num_pixels(&self) -> u64 {
        self.height as u64 * self.width as u64
    }

    /// Decodes to a row-major 0/1 mask of `height * width` values. Runs past the end are clipped.
    pub fn to_mask(&self) -> Vec<u8> {
        let (h, w) = (self.height as usize, self.width as usize);
        let n = h * w;
        let mut out = vec![0u8; n];
        let mut pos = 0usize;
        for (i, &c) in self.counts.iter().enumerate() {
            let end = (pos + c as usize).min(n);
            if i % 2 == 1 {
                for p in pos..end {
                    // Column-major index p -> (row p % h, column p / h).
                    out[(p % h) * w + p / h] = 1;
                }
            }
            pos = end;
            if pos >= n {
                break;
            }
        }
        out
    }

    /// pycocotools `rleToString`.
    pub fn to_compressed(&self) -> String {
        let mut s = Vec::with_capacity(self.counts.len() * 2);
        for (i, &c) in self.counts.iter().enumerate() {
            let mut x = c as i64;
            if i > 2 {
                x -= self.counts[i - 2] as i64;
            }
            loop {
                let mut ch = (x & 0x1f) as u8;
                x >>= 5; // arithmetic shift, as on C `long`
                let more = if ch & 0x10 != 0 { x != -1 } else { x != 0 };
                if more {
                    ch |= 0x20;
                }
                s.push(ch + 48);
                if !more {
                    break;
                }
            }
        }
        // Every byte is in 48..=111, plain ASCII.
        String::from_utf8(s).unwrap_or_default()
    }

    /// pycocotools `rleFrString`, validated: bad characters, truncated counts, negative or oversized
    /// counts and counts that do not sum to `height * width` are errors.
    pub fn from_compressed(counts: &str, height: u32, width: u32) -> Result<Rle, RleError> {
        let bytes = counts.as_bytes();
        let mut cnts: Vec<u32> = Vec::with_capacity(bytes.len());
        let mut p = 0usize;
        let mut total: u64 = 0;
        while p < bytes.len() {
            let mut x: i64 = 0;
            let mut k: u32 = 0;
            loop {
                let Some(&byte) = bytes.get(p) else {
                    return Err(RleError::Truncated);
                };
                if !(48..=111).contains(&byte) {
                    return Err(RleError::InvalidChar { pos: p, byte });
                }
                if k >= MAX_GROUPS {
                    return Err(RleError::Overflow { index: cnts.len() });
                }
                let c = (byte - 48) as i64;
                x |= (c & 0x1f) << (5 * k);
                p += 1;
                k += 1;
                if c & 0x20 == 0 {
                    if c & 0x10 != 0 {
                        x |= -1i64 << (5 * k);
                    }
                    break;
                }
            }
            let m = cnts.len();
            if m > 2 {
                x += cnts[m - 2] as i64;
            }
            if x < 0 {
                return Err(RleError::NegativeCount { index: m, value: x });
            }
            let v = u32::try_from(x).map_err(|_| RleError::Overflow { index: m })?;
            total += v as u64;
            cnts.push(v);
        }
        let expected = height as u64 * width as u64;
        if total != expected {
            return Err(RleError::SizeMismatch {
                expected,
                got: total,
            });
        }
        Ok(Rle {
            height,
            width,
            counts: cnts,
        })
    }

    /// Foreground pixel count (pycocotools `area`).
    pub fn area(&self) -> u64 {
        self.counts
            .iter()
            .skip(1)
            .step_by(2)
            .map(|&c| c as u64)
            .sum()
    }

    /// Tight box `[x, y, w, h]` in pixels, exactly as pycocotools `toBbox` (zeros for an empty mask).
    pub fn bbox(&self) -> [f32; 4] {
        let h = self.height as u64;
        if h == 0 {
            return [0.0; 4];
        }
        let (mut xs, mut ys) = (u64::MAX, u64::MAX);
        let (mut xe, mut ye) = (0u64, 0u64);
        let mut cc: u64 = 0;
        let mut any = false;
        // (zero run, one run) pairs; a trailing zero run is ignored, as in pycocotools.
        for pair in self.counts.chunks_exact(2) {
            cc += pair[0] as u64;
            let len = pair[1] as u64;
            if len == 0 {
                // Only malformed RLEs have empty one-runs; pycocotools would read pixel -1 here.
                continue;
            }
            any = true;
            let (first, last) = (cc, cc + len - 1);
            cc += len;
            let (x0, y0) = (first / h, first % h);
            let (x1, y1) = (last / h, last % h);
            if x0 < x1 {
                // The run wraps over a column boundary: pycocotools then takes every row.
                ys = 0;
                ye = h - 1;
            }
            xs = xs.min(x0);
            xe = xe.max(x1);
            ys = ys.min(y0.min(y1));
            ye = ye.max(y0.max(y1));
        }
        if !any {
            return [0.0; 4];
        }
        [
            xs as f32,
            ys as f32,
            (xe + 1 - xs) as f32,
            (ye + 1 - ys) as f32,
        ]
    }
}

/// Builds an RLE run by run in column-major order, merging equal neighbours; what is not pushed is zero.
/// This lets callers that know where the object can be (e.g. inside a box) skip the rest of the image.
#[derive(Debug, Clone)]
pub struct RleBuilder {
    height: u32,
    width: u32,
    counts: Vec<u32>,
    /// Value of the last run in `counts` (runs alternate, starting with zeros).
    last_one: bool,
    total: u64,
}

impl RleBuilder {
    pub fn new(height: u32, width: u32) -> Self {
        RleBuilder {
            height,
            width,
            counts: vec![0],
            last_one: false,
            total: 0,
        }
    }

    /// Appends `len` pixels of value `one` (clipped at the end of the mask).
    pub fn push(&mut self, one: bool, len: u64) {
        let room = (self.height as u64 * self.width as u64).saturating_sub(self.total);
        let len = len.min(room);
        if len == 0 {
            return;
        }
        if one != self.last_one {
            self.counts.push(0);
            self.last_one = one;
        }
        if let Some(last) = self.counts.last_mut() {
            *last += len as u32;
        }
        self.total += len;
    }

    /// Zero-fills up to column-major index `pos` (no-op if already past it).
    pub fn zeros_until(&mut self, pos: u64) {
        let len = pos.saturating_sub(self.total);
        self.push(false, len);
    }

    /// Pads the rest with zeros and returns the RLE.
    pub fn finish(mut self) -> Rle {
        let n = self.height as u64 * self.width as u64;
        self.zeros_until(n);
        Rle {
            height: self.height,
            width: self.width,
            counts: self.counts,
        }
    }
}

/// Mask IoU like `pycocotools.mask.iou(a, b, [b_is_crowd])`: `a` is the detection, `b` the ground truth.
/// With `b_is_crowd` the union is the area of `a`. Masks of different sizes give -1, as in pycocotools.
pub fn iou(a: &Rle, b: &Rle, b_is_crowd: bool) -> f64 {
    if a.height != b.height || a.width != b.width {
        return -1.0;
    }
    let (inter, union) = intersection_union(a, b);
    if inter == 0 {
        return 0.0;
    }
    let union = if b_is_crowd { a.area() } else { union };
    inter as f64 / union as f64
}

/// Intersection and union pixel counts by merging the two run lists.
fn intersection_union(a: &Rle, b: &Rle) -> (u64, u64) {
    let (mut ia, mut ib) = (0usize, 0usize);
    let (mut ra, mut rb) = (0u64, 0u64); // remaining length of the current run
    let (mut va, mut vb) = (true, true); // value of the current run (flipped before first use)
    let (mut inter, mut union) = (0u64, 0u64);
    loop {
        while ra == 0 && ia < a.counts.len() {
            ra = a.counts[ia] as u64;
            ia += 1;
            va = !va;
        }
        while rb == 0 && ib < b.counts.len() {
            rb = b.counts[ib] as u64;
            ib += 1;
            vb = !vb;
        }
        if ra == 0 && rb == 0 {
            break;
        }
        // A list that ran out is zeros from there on.
        let c = match (ra, rb) {
            (0, r) | (r, 0) => r,
            (x, y) => x.min(y),
        };
        let (oa, ob) = (ra > 0 && va, rb > 0 && vb);
        if oa || ob {
            union += c;
        }
        if oa && ob {
            inter += c;
        }
        ra = ra.saturating_sub(c);
        rb = rb.saturating_sub(c);
    }
    (inter, union)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::SmallRng;
    use rand::{Rng, SeedableRng};

    fn random_mask(rng: &mut SmallRng, h: usize, w: usize, p: f32) -> Vec<u8> {
        (0..h * w)
            .map(|_| (rng.random::<f32>() < p) as u8)
            .collect()
    }

    fn naive_iou(a: &[u8], b: &[u8]) -> f64 {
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
        if i == 0 {
            0.0
        } else {
            i as f64 / u as f64
        }
    }

    fn naive_bbox(m: &[u8], h: usize, w: usize) -> [f32; 4] {
        let mut b = [usize::MAX, usize::MAX, 0, 0];
        let mut any = false;
        for y in 0..h {
            for x in 0..w {
                if m[y * w + x] != 0 {
                    any = true;
                    b = [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)];
                }
            }
        }
        if !any {
            return [0.0; 4];
        }
        [
            b[0] as f32,
            b[1] as f32,
            (b[2] - b[0] + 1) as f32,
            (b[3] - b[1] + 1) as f32,
        ]
    }

    #[test]
    fn random_round_trips() {
        let mut rng = SmallRng::seed_from_u64(7);
        for _ in 0..300 {
            let h = rng.random_range(1..40usize);
            let w = rng.random_range(1..40usize);
            let p = rng.random::<f32>();
            let m = random_mask(&mut rng, h, w, p);
            let r = Rle::from_mask(&m, h as u32, w as u32);
            assert_eq!(r.counts.iter().map(|&c| c as usize).sum::<usize>(), h * w);
            assert_eq!(r.to_mask(), m);
            let s = r.to_compressed();
            let back = Rle::from_compressed(&s, h as u32, w as u32).unwrap();
            assert_eq!(back, r);
            assert_eq!(
                r.area(),
                m.iter().filter(|&&v| v != 0).count() as u64,
                "area"
            );
            // pycocotools' toBbox is not tight in y when a run wraps a column; compare only x and sizes
            // where no wrap happens (single column masks or those where the naive box is full height).
            let nb = naive_bbox(&m, h, w);
            let rb = r.bbox();
            assert_eq!(rb[0], nb[0]);
            assert_eq!(rb[2], nb[2]);
        }
    }

    #[test]
    fn large_counts_round_trip() {
        // Deltas far beyond one 5-bit group, both signs.
        let r = Rle {
            height: 1000,
            width: 1000,
            counts: vec![5, 400_000, 3, 1, 599_991],
        };
        let s = r.to_compressed();
        assert_eq!(Rle::from_compressed(&s, 1000, 1000).unwrap(), r);
    }

    #[test]
    fn edge_cases() {
        // Empty mask: a single zero run.
        let e = Rle::from_mask(&[0; 21], 7, 3);
        assert_eq!(e, Rle::empty(7, 3));
        assert_eq!(e.to_compressed(), "e0");
        assert_eq!(e.bbox(), [0.0; 4]);
        assert_eq!(e.area(), 0);
        // Full mask starts with a zero-length zero run.
        let f = Rle::from_mask(&[1; 21], 7, 3);
        assert_eq!(f.counts, vec![0, 21]);
        assert_eq!(f.to_compressed(), "0e0");
        assert_eq!(f.bbox(), [0.0, 0.0, 3.0, 7.0]);
        // 1x1.
        let one = Rle::from_mask(&[1], 1, 1);
        assert_eq!(one.to_compressed(), "01");
        assert_eq!(one.bbox(), [0.0, 0.0, 1.0, 1.0]);
        assert_eq!(Rle::from_mask(&[0], 1, 1).counts, vec![1]);
        // Single column: column-major equals row-major.
        let col = [0u8, 1, 1, 0, 1];
        let r = Rle::from_mask(&col, 5, 1);
        assert_eq!(r.counts, vec![1, 2, 1, 1]);
        assert_eq!(r.to_mask(), col);
        assert_eq!(r.bbox(), [0.0, 1.0, 1.0, 4.0]);
        // Malformed empty one-runs (accepted by from_compressed: the sum is right) do not upset bbox.
        let odd = Rle::from_compressed("0050", 1, 5).unwrap();
        assert_eq!(odd.counts, vec![0, 0, 5, 0]);
        assert_eq!(odd.bbox(), [0.0; 4]);
        assert_eq!(odd.to_mask(), vec![0; 5]);
        let odd = Rle {
            height: 1,
            width: 5,
            counts: vec![2, 0, 1, 2],
        };
        assert_eq!(odd.bbox(), [3.0, 0.0, 2.0, 1.0]);
        // Zero-sized mask.
        let z = Rle::from_mask(&[], 0, 5);
        assert_eq!(z.counts, vec![0]);
        assert_eq!(Rle::from_compressed(&z.to_compressed(), 0, 5).unwrap(), z);
        assert!(z.to_mask().is_empty());
    }

    #[test]
    fn column_major_order() {
        // 2x3 mask, row-major [[1,0,0],[1,1,0]]: columns are (1,1), (0,1), (0,0).
        let r = Rle::from_mask(&[1, 0, 0, 1, 1, 0], 2, 3);
        assert_eq!(r.counts, vec![0, 2, 1, 1, 2]);
    }

    /// Strings produced by pycocotools 2.0.11 (`mask.encode` of the same numpy arrays).
    #[test]
    fn known_strings() {
        let mut m = vec![0u8; 4 * 5];
        for y in 1..3 {
            for x in 1..4 {
                m[y * 5 + x] = 1;
            }
        }
        let r = Rle::from_mask(&m, 4, 5);
        assert_eq!(r.to_compressed(), "5220003");
        assert_eq!(r.bbox(), [1.0, 1.0, 3.0, 2.0]);
        assert_eq!(r.area(), 6);

        let (h, w) = (100usize, 120usize);
        let mut m = vec![0u8; h * w];
        for y in (10..90).filter(|y| !(40..50).contains(y)) {
            for x in 5..115 {
                m[y * w + x] = 1;
            }
        }
        let r = Rle::from_mask(&m, h as u32, w as u32);
        let expected = format!("n?n0:::{}FF:d?", "FF::".repeat(108));
        assert_eq!(r.to_compressed(), expected);
        assert_eq!(r.bbox(), [5.0, 10.0, 110.0, 80.0]);
        assert_eq!(r.area(), 7700);

        // 3x3 with pixels (row 2, col 0) and (row 0, col 1): one run wrapping a column boundary, which
        // pycocotools' toBbox widens to full height.
        let r = Rle::from_mask(&[0, 1, 0, 0, 0, 0, 1, 0, 0], 3, 3);
        assert_eq!(r.to_compressed(), "225");
        assert_eq!(r.bbox(), [0.0, 0.0, 2.0, 3.0]);

        // Polygon RLE from pycocotools frPyObjects, decodes and re-encodes identically.
        let s = "U3<h2i0WO<D1O001O001O001O001O001O1O001O001O010O001O001O001O001O001O001O1O001O001O02O3L4M3L3N3L4M3L4M3L4M3L4M3M2M4M3L4M3L4Maj3";
        let r = Rle::from_compressed(s, 100, 100).unwrap();
        assert_eq!(r.to_compressed(), s);
        assert_eq!(Rle::from_mask(&r.to_mask(), 100, 100), r);
    }

    #[test]
    fn malformed_strings_are_errors() {
        assert!(matches!(
            Rle::from_compressed("e0", 7, 4),
            Err(RleError::SizeMismatch {
                expected: 28,
                got: 21
            })
        ));
        assert!(matches!(
            Rle::from_compressed("5 20003", 4, 5),
            Err(RleError::InvalidChar { pos: 1, byte: b' ' })
        ));
        assert!(matches!(
            Rle::from_compressed("5220003p", 4, 5),
            Err(RleError::InvalidChar { .. })
        ));
        // 'o' = 63: continuation bit set, then the string ends.
        assert_eq!(Rle::from_compressed("0o", 4, 5), Err(RleError::Truncated));
        assert!(matches!(
            Rle::from_compressed(&"o".repeat(40), 4, 5),
            Err(RleError::Overflow { .. })
        ));
        // First count negative ('?' = 15 | sign bit 16 -> 31 = -1).
        assert!(matches!(
            Rle::from_compressed("O", 4, 5),
            Err(RleError::NegativeCount { index: 0, .. })
        ));
        // Fuzz: random strings never panic.
        let mut rng = SmallRng::seed_from_u64(3);
        for _ in 0..2000 {
            let n = rng.random_range(0..12);
            let s: String = (0..n)
                .map(|_| rng.random_range(40u8..120) as char)
                .collect();
            let _ = Rle::from_compressed(&s, 10, 10);
        }
    }

    #[test]
    fn iou_matches_naive() {
        let mut rng = SmallRng::seed_from_u64(11);
        for _ in 0..200 {
            let h = rng.random_range(1..30usize);
            let w = rng.random_range(1..30usize);
            let (pa, pb) = (rng.random::<f32>(), rng.random::<f32>());
            let a = random_mask(&mut rng, h, w, pa);
            let b = random_mask(&mut rng, h, w, pb);
            let ra = Rle::from_mask(&a, h as u32, w as u32);
            let rb = Rle::from_mask(&b, h as u32, w as u32);
            let want = naive_iou(&a, &b);
            assert!((iou(&ra, &rb, false) - want).abs() < 1e-12);
            assert!((iou(&rb, &ra, false) - want).abs() < 1e-12);
            let inter = a
                .iter()
                .zip(&b)
                .filter(|(x, y)| **x != 0 && **y != 0)
                .count();
            let crowd = if inter == 0 {
                0.0
            } else {
                inter as f64 / ra.area() as f64
            };
            assert!((iou(&ra, &rb, true) - crowd).abs() < 1e-12);
        }
        assert_eq!(iou(&Rle::empty(3, 3), &Rle::empty(3, 4), false), -1.0);
        assert_eq!(iou(&Rle::empty(3, 3), &Rle::empty(3, 3), false), 0.0);
    }

    #[test]
    fn builder_merges_runs() {
        let mut b = RleBuilder::new(4, 2);
        b.push(false, 0);
        b.push(true, 2);
        b.push(true, 1);
        b.zeros_until(5);
        b.push(true, 100); // clipped at 8 pixels
        let r = b.finish();
        assert_eq!(r.counts, vec![0, 3, 2, 3]);
    }
}
