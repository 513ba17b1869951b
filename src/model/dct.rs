//! UQR mask codec (paper section III-C): a box-relative mask `S` (R x R) is represented by the first M
//! zig-zag coefficients of its 2-D DCT `F = A S Aᵀ` (A orthonormal DCT-II), and decoded by the inverse
//! `S = Aᵀ F A` with the dropped coefficients set to zero. Encoding inside the box (DCT-Mask style) keeps
//! small items as sharp as large ones.

use serde::{Deserialize, Serialize};

/// Codec size: the box-relative grid is `resolution` x `resolution`, the vector has `coefficients` values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MaskCodecConfig {
    pub resolution: usize,
    pub coefficients: usize,
}

impl Default for MaskCodecConfig {
    /// Chosen from the reconstruction IoU table of `cargo bench --bench postprocess`.
    fn default() -> Self {
        MaskCodecConfig {
            resolution: 64,
            coefficients: 256,
        }
    }
}

/// Precomputed DCT basis and zig-zag order for one [`MaskCodecConfig`].
#[derive(Debug, Clone)]
pub struct MaskCodec {
    cfg: MaskCodecConfig,
    /// Rows of the orthonormal DCT-II matrix A that the kept coefficients use: `band` x R, row-major.
    a_low: Vec<f32>,
    /// Number of low frequencies (rows/cols of F) touched by the first M zig-zag entries.
    band: usize,
    /// (row, col) of each kept coefficient in F, in zig-zag order.
    zigzag: Vec<(usize, usize)>,
}

/// Orthonormal DCT-II matrix, R x R row-major: `A[k][n] = s_k cos(pi (2n + 1) k / 2R)`.
pub fn dct_matrix(r: usize) -> Vec<f32> {
    let mut a = vec![0f32; r * r];
    for k in 0..r {
        let s = if k == 0 {
            (1.0 / r as f64).sqrt()
        } else {
            (2.0 / r as f64).sqrt()
        };
        for n in 0..r {
            let v =
                s * (std::f64::consts::PI * (2 * n + 1) as f64 * k as f64 / (2 * r) as f64).cos();
            a[k * r + n] = v as f32;
        }
    }
    a
}

/// First `m` (row, col) positions of the JPEG zig-zag scan of an `r` x `r` grid.
pub fn zigzag_order(r: usize, m: usize) -> Vec<(usize, usize)> {
    let mut out = Vec::with_capacity(m.min(r * r));
    'diag: for d in 0..(2 * r).saturating_sub(1) {
        let lo = d.saturating_sub(r - 1);
        let hi = d.min(r - 1);
        for t in lo..=hi {
            // Even diagonals run bottom-left to top-right (row decreasing), odd ones the other way.
            let row = if d % 2 == 0 { hi - (t - lo) } else { t };
            out.push((row, d - row));
            if out.len() == m {
                break 'diag;
            }
        }
    }
    out
}

impl MaskCodec {
    /// `coefficients` is clamped to `resolution²` and `resolution` to at least 1.
    pub fn new(cfg: MaskCodecConfig) -> Self {
        let r = cfg.resolution.max(1);
        let m = cfg.coefficients.min(r * r);
        let cfg = MaskCodecConfig {
            resolution: r,
            coefficients: m,
        };
        let zigzag = zigzag_order(r, m);
        let band = zigzag.iter().map(|&(i, j)| i.max(j) + 1).max().unwrap_or(0);
        let a = dct_matrix(r);
        MaskCodec {
            cfg,
            a_low: a[..band * r].to_vec(),
            band,
            zigzag,
        }
    }

    pub fn config(&self) -> MaskCodecConfig {
        self.cfg
    }

    /// The coefficients of the mask mirrored left-right in its box: reversing the columns of S flips
    /// the sign of every odd column frequency of `A S Aᵀ` (DCT-II symmetry).
    pub fn mirror_x(&self, coeffs: &mut [f32]) {
        for (c, &(_, j)) in coeffs.iter_mut().zip(&self.zigzag) {
            if j % 2 == 1 {
                *c = -*c;
            }
        }
    }

    /// R*R row-major mask (values in [0, 1]) -> the first M zig-zag coefficients of `A S Aᵀ`.
    /// Only the `band` low-frequency rows of A are used: O(band·R²) instead of O(R³).
    /// A short buffer is zero-padded.
    pub fn encode(&self, mask: &[f32]) -> Vec<f32> {
        let (r, b) = (self.cfg.resolution, self.band);
        // T = A_low S: band x R.
        let mut t = vec![0f32; b * r];
        for k in 0..b {
            let ak = &self.a_low[k * r..(k + 1) * r];
            let tk = &mut t[k * r..(k + 1) * r];
            for (n, &akn) in ak.iter().enumerate() {
                if akn == 0.0 {
                    continue;
                }
                let row = mask.get(n * r..(n + 1) * r).unwrap_or(&[]);
                for (tv, &sv) in tk.iter_mut().zip(row) {
                    *tv += akn * sv;
                }
            }
        }
        // F[i][j] = T[i] · A_low[j], only at the kept positions.
        self.zigzag
            .iter()
            .map(|&(i, j)| {
                let ti = &t[i * r..(i + 1) * r];
                let aj = &self.a_low[j * r..(j + 1) * r];
                ti.iter().zip(aj).map(|(x, y)| x * y).sum()
            })
            .collect()
    }

    /// The decoder as a matrix, M x R*R row-major: row m is the basis image `A[i]ᵀ A[j]` of the m-th
    /// kept coefficient (i, j), so `coeffs · basis` equals [`MaskCodec::decode`]. Training uses it to
    /// put a pixel-space loss on predicted coefficients.
    pub fn basis(&self) -> Vec<f32> {
        let r = self.cfg.resolution;
        let mut out = Vec::with_capacity(self.zigzag.len() * r * r);
        for &(i, j) in &self.zigzag {
            let (ai, aj) = (
                &self.a_low[i * r..(i + 1) * r],
                &self.a_low[j * r..(j + 1) * r],
            );
            for &x in ai {
                out.extend(aj.iter().map(|&y| x * y));
            }
        }
        out
    }

    /// M coefficients -> R*R row-major soft mask `Aᵀ F A` (missing coefficients count as zero).
    pub fn decode(&self, coeffs: &[f32]) -> Vec<f32> {
        let (r, b) = (self.cfg.resolution, self.band);
        let mut f = vec![0f32; b * b];
        for (&(i, j), &c) in self.zigzag.iter().zip(coeffs) {
            f[i * b + j] = c;
        }
        // U = F A_low: band x R.
        let mut u = vec![0f32; b * r];
        for i in 0..b {
            let ui = &mut u[i * r..(i + 1) * r];
            for j in 0..b {
                let fij = f[i * b + j];
                if fij == 0.0 {
                    continue;
                }
                let aj = &self.a_low[j * r..(j + 1) * r];
                for (uv, &av) in ui.iter_mut().zip(aj) {
                    *uv += fij * av;
                }
            }
        }
        // S = A_lowᵀ U: row n of S is sum_i A[i][n] U[i].
        let mut s = vec![0f32; r * r];
        for n in 0..r {
            let sn = &mut s[n * r..(n + 1) * r];
            for i in 0..b {
                let ain = self.a_low[i * r + n];
                let ui = &u[i * r..(i + 1) * r];
                for (sv, &uv) in sn.iter_mut().zip(ui) {
                    *sv += ain * uv;
                }
            }
        }
        s
    }
}

/// Box-relative training target: crop `mask` (row-major, h x w, 0/1) to `box_xyxy` (pixels, float) and
/// resample to R x R by exact area averaging (each cell is the covered fraction of its box sub-rectangle;
/// pixels outside the image count as 0), values in [0,1]. A degenerate or non-finite box gives zeros.
pub fn crop_to_box(
    mask: &[u8],
    height: usize,
    width: usize,
    box_xyxy: [f32; 4],
    resolution: usize,
) -> Vec<f32> {
    let r = resolution;
    let mut out = vec![0f32; r * r];
    let [x0, y0, x1, y1] = box_xyxy.map(|v| v as f64);
    let finite = [x0, y0, x1, y1].iter().all(|v| v.is_finite());
    if r == 0 || !finite || x1 <= x0 || y1 <= y0 || mask.len() < height * width {
        return out;
    }
    let wx = overlap_weights(x0, x1, r, width);
    let wy = overlap_weights(y0, y1, r, height);
    let cell_area = ((x1 - x0) / r as f64) * ((y1 - y0) / r as f64);
    // Row pass per output row: colsum[x] = sum_y wy * mask[y][x], then the column weights.
    let mut colsum = vec![0f64; width];
    for (i, row_w) in wy.iter().enumerate() {
        colsum.iter_mut().for_each(|v| *v = 0.0);
        let (xa, xb) = span(&wx);
        for &(y, w) in row_w {
            let line = &mask[y * width..(y + 1) * width];
            for x in xa..xb {
                if line[x] != 0 {
                    colsum[x] += w;
                }
            }
        }
        for (j, col_w) in wx.iter().enumerate() {
            let acc: f64 = col_w.iter().map(|&(x, w)| w * colsum[x]).sum();
            out[i * r + j] = (acc / cell_area).clamp(0.0, 1.0) as f32;
        }
    }
    out
}

/// For each of `r` equal cells of `[lo, hi)`, the in-image pixels it overlaps with overlap lengths.
fn overlap_weights(lo: f64, hi: f64, r: usize, n: usize) -> Vec<Vec<(usize, f64)>> {
    let step = (hi - lo) / r as f64;
    (0..r)
        .map(|k| {
            let a = lo + k as f64 * step;
            let b = a + step;
            let first = a.floor().max(0.0) as usize;
            let last = (b.ceil().min(n as f64)).max(0.0) as usize;
            (first..last)
                .filter_map(|p| {
                    let ov = (b.min(p as f64 + 1.0) - a.max(p as f64)).max(0.0);
                    (ov > 0.0).then_some((p, ov))
                })
                .collect()
        })
        .collect()
}

/// Range of pixel indices used by any cell.
fn span(w: &[Vec<(usize, f64)>]) -> (usize, usize) {
    let lo = w.iter().flatten().map(|&(p, _)| p).min().unwrap_or(0);
    let hi = w.iter().flatten().map(|&(p, _)| p + 1).max().unwrap_or(0);
    (lo, hi)
}

// Bin mask shapes, shared with the codec sweep in benches/postprocess.rs.
#[cfg(test)]
#[path = "../../tests/support/mask_shapes.rs"]
mod mask_shapes;

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::SmallRng;
    use rand::{Rng, SeedableRng};

    #[test]
    fn mirror_x_equals_encoding_the_mirrored_mask() {
        let codec = MaskCodec::new(MaskCodecConfig {
            resolution: 16,
            coefficients: 60,
        });
        let mut rng = SmallRng::seed_from_u64(9);
        let mask: Vec<f32> = (0..256).map(|_| rng.random::<f32>()).collect();
        let mirrored: Vec<f32> = mask
            .chunks(16)
            .flat_map(|row| row.iter().rev().copied())
            .collect();
        let mut coeffs = codec.encode(&mask);
        codec.mirror_x(&mut coeffs);
        let want = codec.encode(&mirrored);
        assert!(coeffs.iter().any(|&c| c < 0.0), "an odd frequency to flip");
        for (a, b) in coeffs.iter().zip(&want) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
    }

    #[test]
    fn basis_matrix_equals_decode() {
        let codec = MaskCodec::new(MaskCodecConfig {
            resolution: 16,
            coefficients: 40,
        });
        let mut rng = SmallRng::seed_from_u64(5);
        let coeffs: Vec<f32> = (0..40).map(|_| rng.random_range(-1.0..1.0)).collect();
        let basis = codec.basis();
        assert_eq!(basis.len(), 40 * 256);
        let direct = codec.decode(&coeffs);
        for p in 0..256 {
            let v: f32 = (0..40).map(|m| coeffs[m] * basis[m * 256 + p]).sum();
            assert!(
                (v - direct[p]).abs() < 1e-5,
                "pixel {p}: {v} vs {}",
                direct[p]
            );
        }
    }

    #[test]
    fn basis_is_orthonormal() {
        let r = 32;
        let a = dct_matrix(r);
        for i in 0..r {
            for j in 0..r {
                let d: f32 = (0..r).map(|n| a[i * r + n] * a[j * r + n]).sum();
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((d - want).abs() < 1e-5, "A Aᵀ[{i}][{j}] = {d}");
            }
        }
    }

    #[test]
    fn zigzag_is_jpeg_order() {
        let z = zigzag_order(8, 10);
        assert_eq!(
            z,
            vec![
                (0, 0),
                (0, 1),
                (1, 0),
                (2, 0),
                (1, 1),
                (0, 2),
                (0, 3),
                (1, 2),
                (2, 1),
                (3, 0)
            ]
        );
        // The full scan is a permutation of the grid ending at the far corner.
        let full = zigzag_order(5, 25);
        let mut seen = full.clone();
        seen.sort();
        seen.dedup();
        assert_eq!(seen.len(), 25);
        assert_eq!(full[24], (4, 4));
    }

    #[test]
    fn exact_round_trip_with_all_coefficients() {
        let mut rng = SmallRng::seed_from_u64(5);
        for r in [8usize, 64] {
            let codec = MaskCodec::new(MaskCodecConfig {
                resolution: r,
                coefficients: r * r,
            });
            let s: Vec<f32> = (0..r * r).map(|_| rng.random::<f32>()).collect();
            let f = codec.encode(&s);
            assert_eq!(f.len(), r * r);
            // DC coefficient of an orthonormal DCT is sum / R.
            let dc = s.iter().sum::<f32>() / r as f32;
            assert!((f[0] - dc).abs() < 1e-3 * dc.abs().max(1.0));
            let back = codec.decode(&f);
            let err = s
                .iter()
                .zip(&back)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(err < 1e-4, "R={r}: max error {err}");
        }
    }

    #[test]
    fn encode_matches_direct_formula() {
        // F[i][j] = sum_{n,m} A[i][n] S[n][m] A[j][m], checked naively at the kept positions.
        let r = 16;
        let codec = MaskCodec::new(MaskCodecConfig {
            resolution: r,
            coefficients: 40,
        });
        let a = dct_matrix(r);
        let mut rng = SmallRng::seed_from_u64(9);
        let s: Vec<f32> = (0..r * r)
            .map(|_| (rng.random::<f32>() > 0.5) as u8 as f32)
            .collect();
        let f = codec.encode(&s);
        for (k, &(i, j)) in zigzag_order(r, 40).iter().enumerate() {
            let mut want = 0f32;
            for n in 0..r {
                for m in 0..r {
                    want += a[i * r + n] * s[n * r + m] * a[j * r + m];
                }
            }
            assert!((f[k] - want).abs() < 1e-4, "coefficient {k}");
        }
    }

    #[test]
    fn crop_area_averages() {
        // 4x4 image, left half object; box = whole image at R = 2 -> [1, 0; 1, 0].
        let mut m = vec![0u8; 16];
        for y in 0..4 {
            m[y * 4] = 1;
            m[y * 4 + 1] = 1;
        }
        assert_eq!(
            crop_to_box(&m, 4, 4, [0.0, 0.0, 4.0, 4.0], 2),
            vec![1.0, 0.0, 1.0, 0.0]
        );
        // A box straddling the boundary column halves: x in [1, 3) -> cells [1,2) and [2,3).
        assert_eq!(
            crop_to_box(&m, 4, 4, [1.0, 0.0, 3.0, 4.0], 2),
            vec![1.0, 0.0, 1.0, 0.0]
        );
        // Half-pixel cells: x in [1.5, 2.5) at R = 1 covers half object, half background.
        let v = crop_to_box(&m, 4, 4, [1.5, 0.0, 2.5, 4.0], 1);
        assert!((v[0] - 0.5).abs() < 1e-6);
        // Outside the image counts as background; degenerate boxes give zeros.
        let v = crop_to_box(&[1u8; 16], 4, 4, [-4.0, 0.0, 4.0, 4.0], 2);
        assert_eq!(v, vec![0.0, 1.0, 0.0, 1.0]);
        assert_eq!(crop_to_box(&m, 4, 4, [2.0, 0.0, 2.0, 4.0], 2), vec![0.0; 4]);
        assert_eq!(
            crop_to_box(&m, 4, 4, [f32::NAN, 0.0, 2.0, 4.0], 2),
            vec![0.0; 4]
        );
        // Upsampling a small box: every value stays in [0, 1].
        let v = crop_to_box(&m, 4, 4, [0.3, 0.2, 3.1, 2.9], 64);
        assert!(v.iter().all(|x| (0.0..=1.0).contains(x)));
    }

    /// crop -> encode -> decode -> threshold 0.5, IoU against the thresholded crop at R x R, on the bin
    /// shape families: the default codec's ceiling. The sweep over (R, M) it was chosen from:
    /// `cargo bench --bench postprocess`.
    #[test]
    fn default_codec_reconstructs_bin_shapes() {
        let (w, h) = (400usize, 400usize);
        let shapes = mask_shapes::bin_shapes(2024, 24, w, h);
        let codec = MaskCodec::new(MaskCodecConfig::default());
        let r = codec.config().resolution;
        let mut iou = mask_shapes::IouByKind::default();
        for (k, m) in &shapes {
            let crop = crop_to_box(m, h, w, mask_shapes::tight_box(m, w), r);
            iou.add(
                *k,
                mask_shapes::binary_iou(&crop, &codec.decode(&codec.encode(&crop))),
            );
        }
        // Every family's mean clears 0.95; the single worst shape (an ellipse cut down to a 2-3 cell
        // sliver by an occluder) sits near 0.86.
        let worst = iou.worst_kind_mean();
        assert!(worst >= 0.95, "default codec: worst kind mean IoU {worst}");
        assert!(iou.mean() >= 0.97, "default codec: mean IoU {}", iou.mean());
        assert!(
            iou.min >= 0.85,
            "default codec: worst shape IoU {}",
            iou.min
        );
    }
}
