//! Robust planar homography estimation: RANSAC over 4-point samples solved
//! by the normalised DLT (Hartley normalisation, h33 = 1), then a
//! least-squares re-fit on the inliers of the best model.

use super::rng::SplitMix64;

const MAX_ITERATIONS: usize = 2000;
const CONFIDENCE: f64 = 0.995;
const SAMPLE_SIZE: usize = 4;
/// A triangle counts as collinear when its height is below this fraction of
/// its longest side (twice its area below this times the side squared).
const COLLINEAR_TOLERANCE: f64 = 1e-2;
/// Pivots below this (on Hartley-normalised data, entries are O(1)) mean the
/// point configuration does not determine a homography.
const PIVOT_EPSILON: f64 = 1e-10;

type Point = [f64; 2];
type Pair = (Point, Point);
type Mat3 = [f64; 9];

/// RANSAC homography from src -> dst point pairs (same length). `threshold` is the reprojection
/// error in dst pixels for an inlier. Deterministic for a given `seed` (use your own small PRNG, e.g.
/// splitmix64/xorshift). Returns the inlier count of the best model (re-fitted on its inliers with
/// least squares, then inliers recounted) and the model as a row-major 3x3 with h[8] = 1, or
/// (0, None) with fewer than 4 pairs or when no non-degenerate model exists.
///
/// Extra points of the longer slice are ignored, and so are pairs with a
/// non-finite coordinate. The re-fit replaces the sampled model only when it
/// keeps at least as many inliers.
pub fn ransac_homography(
    src: &[[f32; 2]],
    dst: &[[f32; 2]],
    threshold: f32,
    seed: u64,
) -> (usize, Option<[f64; 9]>) {
    let pairs: Vec<Pair> = src
        .iter()
        .zip(dst)
        .filter(|(s, d)| s.iter().chain(d.iter()).all(|v| v.is_finite()))
        .map(|(s, d)| (s.map(f64::from), d.map(f64::from)))
        .collect();
    if pairs.len() < SAMPLE_SIZE || !(threshold.is_finite() && threshold >= 0.0) {
        return (0, None);
    }
    let threshold2 = f64::from(threshold) * f64::from(threshold);

    let mut rng = SplitMix64(seed);
    let mut best: Option<(usize, Mat3)> = None;
    let mut needed = MAX_ITERATIONS;
    let mut iteration = 0;
    while iteration < needed {
        iteration += 1;
        let sample = distinct4(&mut rng, pairs.len()).map(|i| pairs[i]);
        if is_degenerate(&sample) {
            continue;
        }
        let Some(h) = fit_minimal(&sample) else {
            continue;
        };
        let count = count_inliers(&h, &pairs, threshold2);
        if best.is_none_or(|(c, _)| count > c) {
            best = Some((count, h));
            needed = needed.min(required_iterations(count, pairs.len()));
        }
    }
    let Some((count, h)) = best else {
        return (0, None);
    };

    let inliers: Vec<Pair> = pairs
        .iter()
        .filter(|p| transfer_error2(&h, p) <= threshold2)
        .copied()
        .collect();
    if let Some(refit) = fit_least_squares(&inliers) {
        let refit_count = count_inliers(&refit, &pairs, threshold2);
        if refit_count >= count {
            return (refit_count, Some(refit));
        }
    }
    (count, Some(h))
}

/// Four distinct indices below `n` (`n >= 4`).
fn distinct4(rng: &mut SplitMix64, n: usize) -> [usize; SAMPLE_SIZE] {
    let mut out = [0; SAMPLE_SIZE];
    let mut filled = 0;
    while filled < SAMPLE_SIZE {
        let candidate = rng.below(n);
        if !out[..filled].contains(&candidate) {
            out[filled] = candidate;
            filled += 1;
        }
    }
    out
}

/// Iterations needed to draw one all-inlier sample with probability
/// `CONFIDENCE` at the current inlier ratio.
fn required_iterations(inliers: usize, total: usize) -> usize {
    let ratio = inliers as f64 / total as f64;
    let p_good = ratio.powi(SAMPLE_SIZE as i32);
    if p_good >= 1.0 {
        return 1;
    }
    // ln_1p keeps tiny p_good from rounding to ln(1) = 0.
    let denominator = (-p_good).ln_1p();
    if denominator.is_nan() || denominator >= 0.0 {
        return MAX_ITERATIONS;
    }
    let n = ((1.0 - CONFIDENCE).ln() / denominator).ceil();
    if n.is_finite() {
        (n.max(1.0) as usize).min(MAX_ITERATIONS)
    } else {
        MAX_ITERATIONS
    }
}

/// Whether any three of the four points are (nearly) collinear in src or dst.
fn is_degenerate(sample: &[Pair; SAMPLE_SIZE]) -> bool {
    const TRIPLES: [[usize; 3]; 4] = [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]];
    let collinear = |a: Point, b: Point, c: Point| {
        let (ab, ac, bc) = (sub(b, a), sub(c, a), sub(c, b));
        let longest2 = norm2(ab).max(norm2(ac)).max(norm2(bc));
        let twice_area = (ab[0] * ac[1] - ab[1] * ac[0]).abs();
        longest2.is_nan() || longest2 <= 1e-12 || twice_area <= COLLINEAR_TOLERANCE * longest2
    };
    TRIPLES.iter().any(|&[i, j, k]| {
        collinear(sample[i].0, sample[j].0, sample[k].0)
            || collinear(sample[i].1, sample[j].1, sample[k].1)
    })
}

fn sub(a: Point, b: Point) -> Point {
    [a[0] - b[0], a[1] - b[1]]
}

fn norm2(a: Point) -> f64 {
    a[0] * a[0] + a[1] * a[1]
}

fn count_inliers(h: &Mat3, pairs: &[Pair], threshold2: f64) -> usize {
    pairs
        .iter()
        .filter(|p| transfer_error2(h, p) <= threshold2)
        .count()
}

/// Squared distance between H * src and dst (infinite near the horizon).
fn transfer_error2(h: &Mat3, (s, d): &Pair) -> f64 {
    let w = h[6] * s[0] + h[7] * s[1] + h[8];
    if w.is_nan() || w.abs() <= 1e-12 {
        return f64::INFINITY;
    }
    let u = (h[0] * s[0] + h[1] * s[1] + h[2]) / w;
    let v = (h[3] * s[0] + h[4] * s[1] + h[5]) / w;
    (u - d[0]).powi(2) + (v - d[1]).powi(2)
}

/// Hartley normalisation: translate the centroid to the origin and scale so
/// that the mean distance from it is sqrt(2).
#[derive(Clone, Copy)]
struct Normaliser {
    cx: f64,
    cy: f64,
    scale: f64,
}

impl Normaliser {
    fn new(points: impl Iterator<Item = Point> + Clone) -> Option<Self> {
        let n = points.clone().count() as f64;
        let (sx, sy) = points
            .clone()
            .fold((0.0, 0.0), |a, p| (a.0 + p[0], a.1 + p[1]));
        let (cx, cy) = (sx / n, sy / n);
        let mean = points.map(|p| norm2(sub(p, [cx, cy])).sqrt()).sum::<f64>() / n;
        (mean > 1e-12 && mean.is_finite()).then(|| Self {
            cx,
            cy,
            scale: std::f64::consts::SQRT_2 / mean,
        })
    }

    fn apply(&self, p: Point) -> Point {
        [(p[0] - self.cx) * self.scale, (p[1] - self.cy) * self.scale]
    }

    fn matrix(&self) -> Mat3 {
        let s = self.scale;
        [s, 0.0, -s * self.cx, 0.0, s, -s * self.cy, 0.0, 0.0, 1.0]
    }

    fn inverse_matrix(&self) -> Mat3 {
        let s = 1.0 / self.scale;
        [s, 0.0, self.cx, 0.0, s, self.cy, 0.0, 0.0, 1.0]
    }
}

/// The two DLT equations of one correspondence with h33 = 1:
/// rows of `A h = b` for h = (h11 .. h32).
fn dlt_rows(s: Point, d: Point) -> [([f64; 8], f64); 2] {
    let [x, y] = s;
    let [u, v] = d;
    [
        ([x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y], u),
        ([0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y], v),
    ]
}

/// Exact homography through four correspondences (8x8 system).
fn fit_minimal(sample: &[Pair; SAMPLE_SIZE]) -> Option<Mat3> {
    let (ns, nd) = normalisers(sample)?;
    let mut a = [[0.0; 8]; 8];
    let mut b = [0.0; 8];
    for (k, &(s, d)) in sample.iter().enumerate() {
        for (r, (row, rhs)) in dlt_rows(ns.apply(s), nd.apply(d)).into_iter().enumerate() {
            a[2 * k + r] = row;
            b[2 * k + r] = rhs;
        }
    }
    let h = solve(a, b)?;
    denormalise(&h, &ns, &nd)
}

/// Least-squares homography (normal equations of the normalised DLT).
fn fit_least_squares(pairs: &[Pair]) -> Option<Mat3> {
    if pairs.len() < SAMPLE_SIZE {
        return None;
    }
    let (ns, nd) = normalisers(pairs)?;
    let mut ata = [[0.0; 8]; 8];
    let mut atb = [0.0; 8];
    for &(s, d) in pairs {
        for (row, rhs) in dlt_rows(ns.apply(s), nd.apply(d)) {
            for (i, ata_row) in ata.iter_mut().enumerate() {
                for (j, v) in ata_row.iter_mut().enumerate() {
                    *v += row[i] * row[j];
                }
                atb[i] += row[i] * rhs;
            }
        }
    }
    let h = solve(ata, atb)?;
    denormalise(&h, &ns, &nd)
}

fn normalisers(pairs: &[Pair]) -> Option<(Normaliser, Normaliser)> {
    let ns = Normaliser::new(pairs.iter().map(|p| p.0))?;
    let nd = Normaliser::new(pairs.iter().map(|p| p.1))?;
    Some((ns, nd))
}

/// H = Td^-1 * Hn * Ts, scaled to h33 = 1; `None` if degenerate.
fn denormalise(h8: &[f64; 8], ns: &Normaliser, nd: &Normaliser) -> Option<Mat3> {
    let hn = [h8[0], h8[1], h8[2], h8[3], h8[4], h8[5], h8[6], h8[7], 1.0];
    let h = mul3(&nd.inverse_matrix(), &mul3(&hn, &ns.matrix()));
    let largest = h.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if !(h[8].abs() > 1e-12 * largest && largest.is_finite()) {
        return None;
    }
    let h = h.map(|v| v / h[8]);
    let det = h[0] * (h[4] * h[8] - h[5] * h[7]) - h[1] * (h[3] * h[8] - h[5] * h[6])
        + h[2] * (h[3] * h[7] - h[4] * h[6]);
    (det.is_finite() && det.abs() > 1e-12 && h.iter().all(|v| v.is_finite())).then_some(h)
}

fn mul3(a: &Mat3, b: &Mat3) -> Mat3 {
    std::array::from_fn(|i| {
        let (r, c) = (i / 3, i % 3);
        a[r * 3] * b[c] + a[r * 3 + 1] * b[3 + c] + a[r * 3 + 2] * b[6 + c]
    })
}

/// Gaussian elimination with partial pivoting; `None` if (nearly) singular.
fn solve<const N: usize>(mut a: [[f64; N]; N], mut b: [f64; N]) -> Option<[f64; N]> {
    for col in 0..N {
        let pivot = (col..N).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        let magnitude = a[pivot][col].abs();
        if magnitude.is_nan() || magnitude <= PIVOT_EPSILON {
            return None;
        }
        a.swap(col, pivot);
        b.swap(col, pivot);
        let pivot_row = a[col];
        for row in col + 1..N {
            let factor = a[row][col] / pivot_row[col];
            for (v, &p) in a[row][col..].iter_mut().zip(&pivot_row[col..]) {
                *v -= factor * p;
            }
            b[row] -= factor * b[col];
        }
    }
    let mut x = [0.0; N];
    for row in (0..N).rev() {
        let tail: f64 = (row + 1..N).map(|j| a[row][j] * x[j]).sum();
        x[row] = (b[row] - tail) / a[row][row];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn apply(h: &Mat3, p: [f32; 2]) -> [f32; 2] {
        let (x, y) = (f64::from(p[0]), f64::from(p[1]));
        let w = h[6] * x + h[7] * y + h[8];
        [
            ((h[0] * x + h[1] * y + h[2]) / w) as f32,
            ((h[3] * x + h[4] * y + h[5]) / w) as f32,
        ]
    }

    const TRUTH: Mat3 = [0.9, -0.3, 25.0, 0.35, 1.1, -12.0, 3e-4, -2e-4, 1.0];

    #[test]
    fn finds_inliers_among_outliers() {
        let mut rng = SplitMix64(5);
        let mut src = Vec::new();
        let mut dst = Vec::new();
        for _ in 0..40 {
            let p = [rng.uniform(0.0, 640.0), rng.uniform(0.0, 480.0)];
            src.push(p);
            dst.push(apply(&TRUTH, p));
        }
        for _ in 0..60 {
            src.push([rng.uniform(0.0, 640.0), rng.uniform(0.0, 480.0)]);
            dst.push([rng.uniform(0.0, 640.0), rng.uniform(0.0, 480.0)]);
        }
        // Interleave so inliers are not a prefix.
        let order: Vec<usize> = (0..100).map(|i| (i * 37) % 100).collect();
        let src: Vec<_> = order.iter().map(|&i| src[i]).collect();
        let dst: Vec<_> = order.iter().map(|&i| dst[i]).collect();

        let (count, h) = ransac_homography(&src, &dst, 2.0, 17);
        assert!(count >= 38, "{count}");
        let h = h.expect("model");
        assert_eq!(h[8], 1.0);
        for p in [
            [0.0, 0.0],
            [640.0, 0.0],
            [320.0, 240.0],
            [0.0, 480.0],
            [640.0, 480.0],
        ] {
            let (a, b) = (apply(&h, p), apply(&TRUTH, p));
            assert!(
                (a[0] - b[0]).abs() < 0.1 && (a[1] - b[1]).abs() < 0.1,
                "{a:?} {b:?}"
            );
        }
        // Same seed, same answer.
        assert_eq!(ransac_homography(&src, &dst, 2.0, 17), (count, Some(h)));
    }

    #[test]
    fn degenerate_inputs_never_panic() {
        let pts = [[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]];
        assert_eq!(ransac_homography(&pts, &pts, 3.0, 1), (0, None));
        assert_eq!(ransac_homography(&[], &[], 3.0, 1), (0, None));

        let line: Vec<[f32; 2]> = (0..30).map(|i| [i as f32, 2.0 * i as f32 + 1.0]).collect();
        let (count, h) = ransac_homography(&line, &line, 3.0, 1);
        assert!(h.is_none(), "{count}");

        let same = vec![[5.0, 5.0]; 10];
        assert_eq!(ransac_homography(&same, &same, 3.0, 1).1, None);

        // Mismatched lengths use the shorter; non-finite pairs are ignored.
        let square = [
            [0.0, 0.0],
            [100.0, 0.0],
            [100.0, 100.0],
            [0.0, 100.0],
            [50.0, 30.0],
        ];
        let mut moved: Vec<[f32; 2]> = square.iter().map(|&p| apply(&TRUTH, p)).collect();
        moved.push([1.0, 1.0]);
        moved.push([7.0, 3.0]);
        let (count, h) = ransac_homography(&square, &moved, 1.0, 3);
        assert_eq!(count, 5);
        assert!(h.is_some());
        let mut with_nan = square.to_vec();
        with_nan.push([f32::NAN, 0.0]);
        assert_eq!(ransac_homography(&with_nan, &moved, 1.0, 3).0, 5);
        assert_eq!(ransac_homography(&square, &moved, f32::NAN, 3), (0, None));
    }

    #[test]
    fn solver_and_iteration_count() {
        let x = solve([[2.0, 1.0], [1.0, 3.0]], [3.0, 5.0]).unwrap();
        assert!((x[0] - 0.8).abs() < 1e-12 && (x[1] - 1.4).abs() < 1e-12);
        assert!(solve([[1.0, 2.0], [2.0, 4.0]], [1.0, 2.0]).is_none());
        assert_eq!(required_iterations(100, 100), 1);
        assert_eq!(required_iterations(0, 100), MAX_ITERATIONS);
        assert_eq!(required_iterations(1, 1_000_000), MAX_ITERATIONS);
        // ln(0.005) / ln(1 - 0.5^4) = 82.4
        assert_eq!(required_iterations(50, 100), 83);
    }
}
