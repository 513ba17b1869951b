//! A returned mask's connected parts (8-connected), found on its RLE runs: parts much smaller than the
//! mask's largest are dropped. A pasted soft mask often leaves a few stray pixels on a neighbouring item
//! of similar look; they barely move the mask's IoU but stretch its box, which is the mask's bounding
//! box (docs/TRAINING.md, "Mask parts").

use crate::rle::{Rle, RleBuilder};

/// One column's run of object pixels, rows `top..=bottom`.
#[derive(Debug, Clone, Copy)]
struct Segment {
    column: u64,
    top: u64,
    bottom: u64,
}

/// `mask` without the parts whose area is below `min_fraction` of its largest part's; the mask
/// itself, not copied, when nothing is dropped. `min_fraction` 1 keeps only the largest part (and
/// any as large).
pub fn keep_main_parts(mask: Rle, min_fraction: f32) -> Rle {
    let segments = segments(&mask);
    if segments.len() < 2 {
        return mask;
    }
    let mut parts = UnionFind::new(segments.len());
    // Segments of neighbouring columns touch when their rows overlap or meet at a corner.
    let mut prev = 0..0;
    let mut start = 0;
    while start < segments.len() {
        let column = segments[start].column;
        let end = start + segments[start..].partition_point(|s| s.column == column);
        if prev.end > prev.start && segments[prev.start].column + 1 == column {
            let mut i = prev.start;
            for j in start..end {
                let s = segments[j];
                while i < prev.end && segments[i].bottom + 1 < s.top {
                    i += 1;
                }
                let mut k = i;
                while k < prev.end && segments[k].top <= s.bottom + 1 {
                    parts.union(k, j);
                    k += 1;
                }
            }
        }
        prev = start..end;
        start = end;
    }
    let mut area = vec![0u64; segments.len()];
    for (i, s) in segments.iter().enumerate() {
        area[parts.find(i)] += s.bottom - s.top + 1;
    }
    let largest = area.iter().copied().max().unwrap_or(0);
    let min_area = (min_fraction.clamp(0.0, 1.0) as f64 * largest as f64).ceil() as u64;
    let keep = |i: usize, parts: &mut UnionFind| area[parts.find(i)] >= min_area;
    if (0..segments.len()).all(|i| keep(i, &mut parts)) {
        return mask;
    }
    let h = mask.height as u64;
    let mut out = RleBuilder::new(mask.height, mask.width);
    for (i, s) in segments.iter().enumerate() {
        if keep(i, &mut parts) {
            out.zeros_until(s.column * h + s.top);
            out.push(true, s.bottom - s.top + 1);
        }
    }
    out.finish()
}

/// The mask's object runs cut at column boundaries, in column-major order.
fn segments(mask: &Rle) -> Vec<Segment> {
    let h = mask.height as u64;
    let mut out = Vec::new();
    if h == 0 {
        return out;
    }
    let n = mask.num_pixels();
    let mut pos = 0u64;
    for (i, &c) in mask.counts.iter().enumerate() {
        let (mut from, to) = (pos, (pos + c as u64).min(n));
        pos = to;
        if i % 2 == 0 {
            continue;
        }
        while from < to {
            let column = from / h;
            let bottom = (to - 1).min(column * h + h - 1);
            out.push(Segment {
                column,
                top: from - column * h,
                bottom: bottom - column * h,
            });
            from = bottom + 1;
        }
    }
    out
}

/// Disjoint sets over `0..n` with path halving.
struct UnionFind {
    parent: Vec<usize>,
}

impl UnionFind {
    fn new(n: usize) -> Self {
        Self {
            parent: (0..n).collect(),
        }
    }

    fn find(&mut self, mut i: usize) -> usize {
        while self.parent[i] != i {
            self.parent[i] = self.parent[self.parent[i]];
            i = self.parent[i];
        }
        i
    }

    fn union(&mut self, a: usize, b: usize) {
        let (a, b) = (self.find(a), self.find(b));
        if a != b {
            self.parent[a.max(b)] = a.min(b);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `w x h` row-major mask from rows of '#' (object) and '.'.
    fn mask(rows: &[&str]) -> Rle {
        let (h, w) = (rows.len(), rows[0].len());
        let px: Vec<u8> = rows
            .iter()
            .flat_map(|r| r.bytes().map(|b| u8::from(b == b'#')))
            .collect();
        Rle::from_mask(&px, h as u32, w as u32)
    }

    /// Reference: flood fill on the pixels, 8-connected.
    fn parts_by_flood_fill(m: &Rle) -> Vec<u64> {
        let (h, w) = (m.height as i64, m.width as i64);
        let px = m.to_mask();
        let mut seen = vec![false; px.len()];
        let mut areas = Vec::new();
        for start in 0..px.len() {
            if px[start] == 0 || seen[start] {
                continue;
            }
            let (mut stack, mut area) = (vec![start], 0);
            seen[start] = true;
            while let Some(p) = stack.pop() {
                area += 1;
                let (y, x) = (p as i64 / w, p as i64 % w);
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        let (ny, nx) = (y + dy, x + dx);
                        if ny < 0 || nx < 0 || ny >= h || nx >= w {
                            continue;
                        }
                        let q = (ny * w + nx) as usize;
                        if px[q] != 0 && !seen[q] {
                            seen[q] = true;
                            stack.push(q);
                        }
                    }
                }
            }
            areas.push(area);
        }
        areas
    }

    #[test]
    fn a_stray_blob_is_dropped_and_the_box_shrinks() {
        let m = mask(&[
            "###.....", //
            "###.....", //
            "###....#", //
            "........", //
        ]);
        let kept = keep_main_parts(m.clone(), 0.5);
        assert_eq!(kept.area(), 9);
        assert_eq!(kept.bbox(), [0.0, 0.0, 3.0, 3.0]);
        assert_eq!(m.bbox(), [0.0, 0.0, 8.0, 3.0]);
        // Fraction 0 keeps everything; a single part is returned as it is.
        assert_eq!(keep_main_parts(m.clone(), 0.0), m);
        assert_eq!(keep_main_parts(kept.clone(), 1.0), kept);
    }

    #[test]
    fn corner_contact_joins_parts_and_column_wrap_does_not() {
        // Diagonal neighbours are one part (8-connectivity).
        let diagonal = mask(&["#..", ".#.", "..#"]);
        assert_eq!(keep_main_parts(diagonal.clone(), 1.0), diagonal);
        // The run from the bottom of column 0 continues at the top of column 1 in the RLE, but the
        // two pixels are not neighbours: two parts of one and three pixels.
        let wrap = mask(&[".#", ".#", "##"]);
        assert_eq!(wrap.counts, vec![2, 4]);
        assert_eq!(keep_main_parts(wrap.clone(), 1.0), wrap);
        let apart = mask(&["..#", "..#", "#.#"]);
        let kept = keep_main_parts(apart, 0.5);
        assert_eq!(kept, mask(&["..#", "..#", "..#"]));
    }

    #[test]
    fn parts_match_a_flood_fill_on_random_masks() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for _ in 0..200 {
            let (h, w) = (1 + next() % 12, 1 + next() % 12);
            let px: Vec<u8> = (0..h * w).map(|_| u8::from(next() % 3 == 0)).collect();
            let m = Rle::from_mask(&px, h as u32, w as u32);
            let areas = parts_by_flood_fill(&m);
            let largest = areas.iter().copied().max().unwrap_or(0);
            for frac in [0.0f32, 0.3, 1.0] {
                let min = (frac as f64 * largest as f64).ceil() as u64;
                let want: u64 = areas.iter().filter(|&&a| a >= min).sum();
                let kept = keep_main_parts(m.clone(), frac);
                assert_eq!(kept.area(), want, "{h}x{w} frac {frac}");
                // Only whole parts go: every kept pixel was in the mask.
                let (a, b) = (m.to_mask(), kept.to_mask());
                assert!(a.iter().zip(&b).all(|(&x, &y)| y <= x));
                assert_eq!(parts_by_flood_fill(&kept).len(), {
                    areas.iter().filter(|&&a| a >= min).count()
                });
            }
        }
    }
}
