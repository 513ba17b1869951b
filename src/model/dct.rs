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
    /// Chosen from the IoU table in this module's tests (see `codec_iou_table`).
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
