//! SIFT keypoints and descriptors after D. G. Lowe, "Distinctive Image
//! Features from Scale-Invariant Keypoints" (IJCV 2004).
//!
//! Pipeline: Gaussian scale space and difference-of-Gaussians (DoG) per
//! octave, 3x3x3 extrema refined with a quadratic fit, low-contrast and edge
//! rejection, gradient-orientation histograms for the dominant orientations,
//! and 4x4x8 rotated gradient histograms as descriptors.

use std::f32::consts::{FRAC_PI_2, PI, SQRT_2, TAU};

/// Pixels skipped at each octave border when searching extrema, so that
/// finite differences and refinement steps stay inside the image.
const IMG_BORDER: usize = 5;
/// Octaves are built while both sides are at least this long.
const MIN_OCTAVE_SIDE: usize = 16;
/// Blur assumed to be present in the input image (camera / antialiasing).
const INPUT_BLUR: f32 = 0.5;
/// Guard against absurd configs allocating unbounded pyramids.
const MAX_OCTAVE_LAYERS: usize = 32;

const MAX_REFINE_STEPS: usize = 5;

const ORI_BINS: usize = 36;
const ORI_SIGMA_FACTOR: f32 = 1.5;
const ORI_RADIUS_FACTOR: f32 = 3.0;
const ORI_PEAK_RATIO: f32 = 0.8;

const DESC_WIDTH: usize = 4;
const DESC_BINS: usize = 8;
const DESC_LEN: usize = DESC_WIDTH * DESC_WIDTH * DESC_BINS;
/// Cell width in units of the keypoint scale.
const DESC_SCALE_FACTOR: f32 = 3.0;
const DESC_CLIP: f32 = 0.2;
const DESC_QUANT: f32 = 512.0;
/// The descriptor histogram carries one padding cell on each spatial side so
/// that trilinear interpolation never needs bounds checks.
const DESC_PADDED: usize = DESC_WIDTH + 2;

/// A grey image, row-major, values in [0, 1].
#[derive(Clone, Debug, PartialEq)]
pub struct GreyImage {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<f32>,
}

impl GreyImage {
    /// From 8-bit RGB bytes (row-major, 3 bytes a pixel): luma 0.299 R + 0.587 G + 0.114 B, scaled to [0, 1].
    ///
    /// Pixels missing from a too-short `rgb` read as black; a size whose
    /// pixel count overflows gives an empty 0x0 image.
    pub fn from_rgb8(width: usize, height: usize, rgb: &[u8]) -> Self {
        let Some(n) = width.checked_mul(height) else {
            return Self::empty();
        };
        let mut pixels = vec![0.0f32; n];
        for (p, c) in pixels.iter_mut().zip(rgb.chunks_exact(3)) {
            let luma = 0.299 * f32::from(c[0]) + 0.587 * f32::from(c[1]) + 0.114 * f32::from(c[2]);
            *p = (luma / 255.0).min(1.0);
        }
        Self {
            width,
            height,
            pixels,
        }
    }

    fn empty() -> Self {
        Self {
            width: 0,
            height: 0,
            pixels: Vec::new(),
        }
    }

    fn blank(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            pixels: vec![0.0; width * height],
        }
    }
}

#[derive(Clone, Debug)]
pub struct SiftConfig {
    /// Scales sampled per octave (DoG layers searched for extrema).
    pub octave_layers: usize,
    /// Blur of the first layer of each octave.
    pub sigma: f32,
    /// As in OpenCV: divided by `octave_layers` for the DoG test.
    pub contrast_threshold: f32,
    /// Maximum ratio of principal curvatures (r in Lowe's edge test).
    pub edge_threshold: f32,
    /// Keep the strongest |DoG response| ones.
    pub max_keypoints: usize,
    /// Double the image first (more, smaller keypoints, ~4x slower).
    pub upsample: bool,
}

impl Default for SiftConfig {
    fn default() -> Self {
        Self {
            octave_layers: 3,
            sigma: 1.6,
            contrast_threshold: 0.04,
            edge_threshold: 10.0,
            max_keypoints: 1000,
            upsample: false,
        }
    }
}

#[derive(Clone, Debug, Default)]
pub struct Keypoints {
    /// In input-image pixel coordinates (x right, y down).
    pub xy: Vec<[f32; 2]>,
    /// One per `xy`.
    pub descriptors: Vec<[u8; 128]>,
}

impl Keypoints {
    pub fn len(&self) -> usize {
        self.xy.len()
    }

    pub fn is_empty(&self) -> bool {
        self.xy.is_empty()
    }
}

/// Detects SIFT keypoints and computes their descriptors, strongest first.
pub fn detect_and_describe(img: &GreyImage, cfg: &SiftConfig) -> Keypoints {
    let Some(params) = DetectParams::new(cfg) else {
        return Keypoints::default();
    };
    let Some(base) = base_image(img, cfg) else {
        return Keypoints::default();
    };
    let octaves = build_octaves(base, &params);

    let mut extrema = Vec::new();
    for (o, octave) in octaves.iter().enumerate() {
        find_extrema(octave, o, &params, &mut extrema);
    }
    // Refinement can move two starting points onto the same sample.
    extrema.sort_by_key(|e| (e.octave, e.layer, e.yi, e.xi));
    extrema.dedup_by_key(|e| (e.octave, e.layer, e.yi, e.xi));

    let mut oriented: Vec<(usize, f32)> = Vec::new();
    let mut angles = Vec::new();
    for (i, e) in extrema.iter().enumerate() {
        dominant_orientations(&octaves[e.octave].gauss[e.layer - 1], e, &mut angles);
        oriented.extend(angles.iter().map(|&a| (i, a)));
    }
    // Stable sort: ties keep the (deterministic) generation order.
    oriented.sort_by(|a, b| {
        let (ra, rb) = (extrema[a.0].response.abs(), extrema[b.0].response.abs());
        rb.total_cmp(&ra)
    });
    oriented.truncate(cfg.max_keypoints);

    let base_to_input = if cfg.upsample { 0.5 } else { 1.0 };
    let xy = oriented
        .iter()
        .map(|&(i, _)| {
            let e = &extrema[i];
            let to_input = base_to_input * (1u64 << e.octave.min(63)) as f32;
            [e.x * to_input, e.y * to_input]
        })
        .collect();
    // Describe in scale-space order (extrema are sorted by octave, layer, y,
    // x) so that neighbouring windows reuse cached pixels.
    let mut order: Vec<usize> = (0..oriented.len()).collect();
    order.sort_by_key(|&k| oriented[k].0);
    let mut descriptors = vec![[0u8; 128]; oriented.len()];
    for k in order {
        let (i, angle) = oriented[k];
        let e = &extrema[i];
        descriptors[k] = describe(&octaves[e.octave].gauss[e.layer - 1], e, angle);
    }
    Keypoints { xy, descriptors }
}

/// Detection settings derived from a [`SiftConfig`], in DoG units.
struct DetectParams {
    layers: usize,
    sigma: f32,
    /// Cheap pre-filter on the raw DoG sample.
    init_threshold: f32,
    /// Threshold on the interpolated response.
    contrast_threshold: f32,
    edge_ratio: f32,
}

impl DetectParams {
    fn new(cfg: &SiftConfig) -> Option<Self> {
        let finite = [cfg.sigma, cfg.contrast_threshold, cfg.edge_threshold]
            .iter()
            .all(|v| v.is_finite());
        if !finite || cfg.sigma <= 0.0 {
            return None;
        }
        let layers = cfg.octave_layers.clamp(1, MAX_OCTAVE_LAYERS);
        let contrast = cfg.contrast_threshold / layers as f32;
        Some(Self {
            layers,
            sigma: cfg.sigma,
            init_threshold: 0.5 * contrast,
            contrast_threshold: contrast,
            edge_ratio: cfg.edge_threshold,
        })
    }
}

/// The input (sanitised, optionally doubled) blurred to `sigma`, or `None`
/// for an empty or inconsistent image.
fn base_image(img: &GreyImage, cfg: &SiftConfig) -> Option<GreyImage> {
    let n = img.width.checked_mul(img.height)?;
    if n == 0 || img.pixels.len() < n {
        return None;
    }
    let pixels = img.pixels[..n]
        .iter()
        .map(|&v| if v.is_finite() { v } else { 0.0 })
        .collect();
    let mut base = GreyImage {
        width: img.width,
        height: img.height,
        pixels,
    };
    let mut present_blur = INPUT_BLUR;
    if cfg.upsample {
        base = upsample2(&base);
        present_blur *= 2.0;
    }
    let extra = (cfg.sigma * cfg.sigma - present_blur * present_blur)
        .max(0.01)
        .sqrt();
    Some(blur(&base, extra, &mut Vec::new()))
}

/// Bilinear doubling: output pixel (X, Y) samples the input at (X/2, Y/2).
fn upsample2(img: &GreyImage) -> GreyImage {
    let (w, h) = (img.width, img.height);
    let mut out = GreyImage::blank(2 * w, 2 * h);
    for (oy, row) in out.pixels.chunks_exact_mut(2 * w).enumerate() {
        let y0 = (oy / 2).min(h - 1);
        let y1 = (y0 + oy % 2).min(h - 1);
        for (ox, p) in row.iter_mut().enumerate() {
            let x0 = (ox / 2).min(w - 1);
            let x1 = (x0 + ox % 2).min(w - 1);
            let top = img.pixels[y0 * w + x0] + img.pixels[y0 * w + x1];
            let bottom = img.pixels[y1 * w + x0] + img.pixels[y1 * w + x1];
            *p = 0.25 * (top + bottom);
        }
    }
    out
}

/// Normalised Gaussian taps, radius ceil(3 sigma), capped so that a huge
/// sigma cannot allocate more than the image is wide.
fn gaussian_kernel(sigma: f32, max_radius: usize) -> Vec<f32> {
    let radius = ((3.0 * sigma).ceil() as usize).clamp(1, max_radius.max(1));
    let inv = -0.5 / (sigma * sigma);
    let mut k: Vec<f32> = (0..=2 * radius)
        .map(|i| {
            let d = i as f32 - radius as f32;
            (d * d * inv).exp()
        })
        .collect();
    let sum: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= sum);
    k
}

/// Separable Gaussian blur with replicated borders; `tmp` is scratch space
/// reused between calls.
fn blur(src: &GreyImage, sigma: f32, tmp: &mut Vec<f32>) -> GreyImage {
    let (w, h) = (src.width, src.height);
    if w == 0 || h == 0 || src.pixels.len() < w * h {
        return src.clone();
    }
    let kernel = gaussian_kernel(sigma, w.max(h));
    let r = kernel.len() / 2;

    // Rows: convolve a copy padded with the edge values.
    tmp.resize(w * h, 0.0);
    let mut padded = vec![0.0f32; w + 2 * r];
    for (src_row, tmp_row) in src.pixels.chunks_exact(w).zip(tmp.chunks_exact_mut(w)) {
        for (i, p) in padded.iter_mut().enumerate() {
            *p = src_row[i.saturating_sub(r).min(w - 1)];
        }
        convolve(&kernel, tmp_row, |j, x| &padded[x + j..]);
    }
    // Columns: tap j of output row y reads input row clamp(y + j - r).
    let mut out = GreyImage::blank(w, h);
    for (y, out_row) in out.pixels.chunks_exact_mut(w).enumerate() {
        let row_start = |j: usize| (y + j).saturating_sub(r).min(h - 1) * w;
        convolve(&kernel, out_row, |j, x| &tmp[row_start(j) + x..]);
    }
    out
}

/// Outputs per register block in [`convolve`].
const BLUR_BLOCK: usize = 8;

/// `out[x] = sum_j kernel[j] * source(j, x)[0]`, where `source(j, x)` is the
/// input slice starting at tap j's sample for output x. The kernel is
/// symmetric, so mirrored taps are added before multiplying. Outputs are done
/// `BLUR_BLOCK` at a time with the accumulators in registers.
fn convolve<'a>(kernel: &[f32], out: &mut [f32], source: impl Fn(usize, usize) -> &'a [f32]) {
    let r = kernel.len() / 2;
    let (centre, side) = (kernel[r], &kernel[r + 1..]);
    let mut blocks = out.chunks_exact_mut(BLUR_BLOCK);
    let mut x = 0;
    for block in &mut blocks {
        let mut acc = [0.0f32; BLUR_BLOCK];
        for (a, &v) in acc.iter_mut().zip(&source(r, x)[..BLUR_BLOCK]) {
            *a = centre * v;
        }
        for (j, &kv) in side.iter().enumerate() {
            let before = &source(r - 1 - j, x)[..BLUR_BLOCK];
            let after = &source(r + 1 + j, x)[..BLUR_BLOCK];
            for ((a, &u), &v) in acc.iter_mut().zip(before).zip(after) {
                *a += kv * (u + v);
            }
        }
        block.copy_from_slice(&acc);
        x += BLUR_BLOCK;
    }
    for o in blocks.into_remainder() {
        *o = kernel
            .iter()
            .enumerate()
            .map(|(j, &kv)| kv * source(j, x)[0])
            .sum();
        x += 1;
    }
}

/// Every other pixel, starting at (0, 0): octave pixel i is base pixel 2i.
fn subsample2(img: &GreyImage) -> GreyImage {
    let (w, h) = (img.width / 2, img.height / 2);
    let mut out = GreyImage::blank(w, h);
    for (y, row) in out.pixels.chunks_exact_mut(w.max(1)).enumerate() {
        let src_row = &img.pixels[2 * y * img.width..];
        for (x, p) in row.iter_mut().enumerate() {
            *p = src_row[2 * x];
        }
    }
    out
}

fn difference(a: &GreyImage, b: &GreyImage) -> GreyImage {
    GreyImage {
        width: a.width,
        height: a.height,
        pixels: a.pixels.iter().zip(&b.pixels).map(|(x, y)| x - y).collect(),
    }
}

/// One octave of the scale space.
struct Octave {
    /// `layers + 2` differences of adjacent Gaussian layers.
    dog: Vec<GreyImage>,
    /// Gaussian layers `1..=layers` (index `layer - 1`, blur
    /// sigma * 2^(layer / layers) in octave pixels), where keypoints live.
    gauss: Vec<GreyImage>,
}

/// Gradient magnitudes and directions (radians in [0, 2 pi]) along one row
/// segment, from central differences.
#[derive(Default)]
struct RowGradients {
    magnitude: Vec<f32>,
    angle: Vec<f32>,
}

impl RowGradients {
    /// Pixels `x0..x0 + n` of row `y`, all at least one pixel inside the image.
    fn compute(&mut self, img: &GreyImage, y: usize, x0: usize, n: usize) {
        let w = img.width;
        let p = &img.pixels;
        let (up, down) = (&p[(y - 1) * w + x0..][..n], &p[(y + 1) * w + x0..][..n]);
        let (left, right) = (&p[y * w + x0 - 1..][..n], &p[y * w + x0 + 1..][..n]);
        self.magnitude.resize(n, 0.0);
        self.angle.resize(n, 0.0);
        // Plain zipped slices so that the loop vectorises.
        let horizontal = right.iter().zip(left);
        let vertical = down.iter().zip(up);
        for (((m, a), (&r, &l)), (&d, &u)) in self
            .magnitude
            .iter_mut()
            .zip(self.angle.iter_mut())
            .zip(horizontal)
            .zip(vertical)
        {
            let (gx, gy) = (r - l, d - u);
            *m = (gx * gx + gy * gy).sqrt();
            *a = fast_atan2(gy, gx);
        }
    }
}

fn build_octaves(base: GreyImage, p: &DetectParams) -> Vec<Octave> {
    let k = 2f32.powf(1.0 / p.layers as f32);
    // Blur to add to layer i - 1 to reach layer i.
    let increments: Vec<f32> = (1..p.layers + 3)
        .map(|i| {
            let prev = p.sigma * k.powi(i as i32 - 1);
            let total = prev * k;
            (total * total - prev * prev).sqrt()
        })
        .collect();

    let mut octaves = Vec::new();
    let mut tmp = Vec::new();
    let mut current = base;
    while current.width.min(current.height) >= MIN_OCTAVE_SIDE {
        let mut gauss = Vec::with_capacity(p.layers + 3);
        gauss.push(current);
        for &inc in &increments {
            let next = blur(&gauss[gauss.len() - 1], inc, &mut tmp);
            gauss.push(next);
        }
        let dog = gauss.windows(2).map(|g| difference(&g[1], &g[0])).collect();
        // Layer `layers` has twice the base blur: the next octave's first layer.
        current = subsample2(&gauss[p.layers]);
        let gauss = gauss.into_iter().skip(1).take(p.layers).collect();
        octaves.push(Octave { dog, gauss });
    }
    octaves
}

/// A refined scale-space extremum.
#[derive(Clone, Copy, Debug)]
struct Extremum {
    octave: usize,
    /// Integer DoG layer after refinement; also the Gaussian layer used for
    /// orientation and description.
    layer: usize,
    xi: usize,
    yi: usize,
    /// Sub-pixel position in octave pixels.
    x: f32,
    y: f32,
    /// Keypoint scale (blur sigma) in octave pixels.
    scale: f32,
    /// Interpolated DoG value.
    response: f32,
}

fn find_extrema(oct: &Octave, octave: usize, p: &DetectParams, out: &mut Vec<Extremum>) {
    let (w, h) = (oct.dog[0].width, oct.dog[0].height);
    if w <= 2 * IMG_BORDER || h <= 2 * IMG_BORDER {
        return;
    }
    for layer in 1..=p.layers {
        let planes = [
            oct.dog[layer - 1].pixels.as_slice(),
            oct.dog[layer].pixels.as_slice(),
            oct.dog[layer + 1].pixels.as_slice(),
        ];
        for y in IMG_BORDER..h - IMG_BORDER {
            for x in IMG_BORDER..w - IMG_BORDER {
                let idx = y * w + x;
                let v = planes[1][idx];
                if v.abs() <= p.init_threshold || !is_extremum(&planes, idx, w, v) {
                    continue;
                }
                if let Some(e) = refine(oct, octave, [layer, x, y], p) {
                    out.push(e);
                }
            }
        }
    }
}

/// Whether `v` (at `idx` of the middle plane) is >= all 26 neighbours (for a
/// positive value) or <= all of them (negative).
fn is_extremum(planes: &[&[f32]; 3], idx: usize, w: usize, v: f32) -> bool {
    if v > 0.0 {
        all_neighbours(planes, idx, w, |n| v >= n)
    } else {
        all_neighbours(planes, idx, w, |n| v <= n)
    }
}

/// `ok` holds for all 26 neighbours; same-row neighbours first, as they
/// reject most samples.
fn all_neighbours(planes: &[&[f32]; 3], idx: usize, w: usize, ok: impl Fn(f32) -> bool) -> bool {
    let ring = [
        idx - 1,
        idx + 1,
        idx - w - 1,
        idx - w,
        idx - w + 1,
        idx + w - 1,
        idx + w,
        idx + w + 1,
    ];
    let [prev, cur, next] = planes;
    ring.iter().all(|&i| ok(cur[i]))
        && ok(prev[idx])
        && ok(next[idx])
        && ring.iter().all(|&i| ok(prev[i]) && ok(next[i]))
}

/// Finite-difference gradient and Hessian of the DoG in (x, y, layer).
struct DogDerivatives {
    value: f32,
    gradient: [f32; 3],
    hessian: [[f32; 3]; 3],
}

fn dog_derivatives(dog: &[GreyImage], layer: usize, x: usize, y: usize) -> DogDerivatives {
    let w = dog[layer].width;
    let (prev, cur, next) = (
        &dog[layer - 1].pixels,
        &dog[layer].pixels,
        &dog[layer + 1].pixels,
    );
    let i = y * w + x;
    let v = cur[i];
    let dx = 0.5 * (cur[i + 1] - cur[i - 1]);
    let dy = 0.5 * (cur[i + w] - cur[i - w]);
    let ds = 0.5 * (next[i] - prev[i]);
    let dxx = cur[i + 1] + cur[i - 1] - 2.0 * v;
    let dyy = cur[i + w] + cur[i - w] - 2.0 * v;
    let dss = next[i] + prev[i] - 2.0 * v;
    let dxy = 0.25 * (cur[i + w + 1] - cur[i + w - 1] - cur[i - w + 1] + cur[i - w - 1]);
    let dxs = 0.25 * (next[i + 1] - next[i - 1] - prev[i + 1] + prev[i - 1]);
    let dys = 0.25 * (next[i + w] - next[i - w] - prev[i + w] + prev[i - w]);
    DogDerivatives {
        value: v,
        gradient: [dx, dy, ds],
        hessian: [[dxx, dxy, dxs], [dxy, dyy, dys], [dxs, dys, dss]],
    }
}

/// Solves `a x = b` by Cramer's rule in f64; `None` if singular.
fn solve3(a: &[[f32; 3]; 3], b: [f32; 3]) -> Option<[f32; 3]> {
    let m = a.map(|row| row.map(f64::from));
    let det = |m: &[[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(&m);
    if !(d.is_finite() && d != 0.0) {
        return None;
    }
    let mut x = [0.0f32; 3];
    for (col, xc) in x.iter_mut().enumerate() {
        let mut mc = m;
        for (row, &bv) in mc.iter_mut().zip(&b) {
            row[col] = f64::from(bv);
        }
        *xc = (det(&mc) / d) as f32;
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// Quadratic sub-pixel / sub-scale refinement followed by the contrast and
/// edge tests. `start` is `[layer, x, y]`.
fn refine(oct: &Octave, octave: usize, start: [usize; 3], p: &DetectParams) -> Option<Extremum> {
    let (w, h) = (oct.dog[0].width, oct.dog[0].height);
    let [mut layer, mut x, mut y] = start;
    let mut converged = None;
    for _ in 0..MAX_REFINE_STEPS {
        let d = dog_derivatives(&oct.dog, layer, x, y);
        let offset = solve3(&d.hessian, d.gradient.map(|g| -g))?;
        if offset.iter().all(|o| o.abs() < 0.5) {
            converged = Some((d, offset));
            break;
        }
        // Move to the neighbouring sample the fit points at; leave if it exits.
        let nx = x as f32 + offset[0].round();
        let ny = y as f32 + offset[1].round();
        let nl = layer as f32 + offset[2].round();
        let inside = |v: f32, lo: usize, hi: usize| v >= lo as f32 && v <= hi as f32;
        if !(inside(nx, IMG_BORDER, w - IMG_BORDER - 1)
            && inside(ny, IMG_BORDER, h - IMG_BORDER - 1)
            && inside(nl, 1, p.layers))
        {
            return None;
        }
        (x, y, layer) = (nx as usize, ny as usize, nl as usize);
    }
    let (d, offset) = converged?;

    let gradient_dot: f32 = d.gradient.iter().zip(&offset).map(|(g, o)| g * o).sum();
    let response = d.value + 0.5 * gradient_dot;
    if response.is_nan() || response.abs() < p.contrast_threshold {
        return None;
    }
    // Ratio of principal curvatures from the 2x2 spatial Hessian.
    let (dxx, dyy, dxy) = (d.hessian[0][0], d.hessian[1][1], d.hessian[0][1]);
    let trace = dxx + dyy;
    let det = dxx * dyy - dxy * dxy;
    let r = p.edge_ratio;
    if det.is_nan() || det <= 0.0 || trace * trace * r >= (r + 1.0) * (r + 1.0) * det {
        return None;
    }
    let scale_layer = layer as f32 + offset[2];
    Some(Extremum {
        octave,
        layer,
        xi: x,
        yi: y,
        x: x as f32 + offset[0],
        y: y as f32 + offset[1],
        scale: p.sigma * 2f32.powf(scale_layer / p.layers as f32),
        response,
    })
}

/// atan2 mapped to [0, 2 pi], from a degree-9 odd polynomial for atan on
/// [0, 1] (Abramowitz & Stegun 4.4.49, error ~1e-5 rad): far finer than any
/// histogram bin, and branch-free so that loops over it vectorise.
fn fast_atan2(y: f32, x: f32) -> f32 {
    let (ax, ay) = (x.abs(), y.abs());
    let z = ax.min(ay) / ax.max(ay).max(f32::MIN_POSITIVE);
    let z2 = z * z;
    let a = z
        * (0.999_866
            + z2 * (-0.330_299_5 + z2 * (0.180_141 + z2 * (-0.085_133 + z2 * 0.020_835_1))));
    let a = if ay > ax { FRAC_PI_2 - a } else { a };
    let a = if x < 0.0 { PI - a } else { a };
    if y < 0.0 {
        TAU - a
    } else {
        a
    }
}

/// exp(-(start + t)^2 / (2 sigma^2)) for t in 0..len: one factor of a
/// separable 2D Gaussian weight.
fn gaussian_row(start: f32, len: usize, sigma: f32) -> Vec<f32> {
    let inv = -0.5 / (sigma * sigma);
    (0..len)
        .map(|t| {
            let d = start + t as f32;
            (d * d * inv).exp()
        })
        .collect()
}

/// Pushes onto `out` (cleared first) every orientation whose smoothed
/// histogram peak reaches `ORI_PEAK_RATIO` of the maximum.
fn dominant_orientations(img: &GreyImage, e: &Extremum, out: &mut Vec<f32>) {
    out.clear();
    let hist = orientation_histogram(img, e);
    let max = hist.iter().copied().fold(0.0f32, f32::max);
    if !(max > 0.0 && max.is_finite()) {
        return;
    }
    for (i, &c) in hist.iter().enumerate() {
        let l = hist[(i + ORI_BINS - 1) % ORI_BINS];
        let r = hist[(i + 1) % ORI_BINS];
        if c > l && c >= r && c >= ORI_PEAK_RATIO * max {
            // Vertex of the parabola through the peak and its neighbours.
            let denom = l - 2.0 * c + r;
            let offset = if denom != 0.0 {
                0.5 * (l - r) / denom
            } else {
                0.0
            };
            let angle = (i as f32 + offset) * TAU / ORI_BINS as f32;
            out.push(angle.rem_euclid(TAU));
        }
    }
}

/// 36-bin histogram of gradient orientations within radius 3 * 1.5 * scale,
/// weighted by magnitude and a Gaussian of sigma 1.5 * scale, then smoothed.
fn orientation_histogram(img: &GreyImage, e: &Extremum) -> [f32; ORI_BINS] {
    let (w, h) = (img.width as isize, img.height as isize);
    let sigma = ORI_SIGMA_FACTOR * e.scale;
    let radius = ((ORI_RADIUS_FACTOR * sigma).round() as isize).clamp(1, w.max(h));
    let weights = gaussian_row(-radius as f32, (2 * radius + 1) as usize, sigma);
    let (cx, cy) = (e.xi as isize, e.yi as isize);
    let bin_scale = ORI_BINS as f32 / TAU;

    let mut hist = [0.0f32; ORI_BINS];
    let mut grads = RowGradients::default();
    // Rows of the disc that have central differences inside the image.
    for py in (cy - radius).max(1)..=(cy + radius).min(h - 2) {
        let dy = py - cy;
        let half_width = ((radius * radius - dy * dy) as f32).sqrt() as isize;
        let (x0, x1) = ((cx - half_width).max(1), (cx + half_width).min(w - 2));
        if x0 > x1 {
            continue;
        }
        grads.compute(img, py as usize, x0 as usize, (x1 - x0 + 1) as usize);
        let wy = weights[(dy + radius) as usize];
        let wx = &weights[(x0 - cx + radius) as usize..];
        for ((&m, &a), &wxv) in grads.magnitude.iter().zip(&grads.angle).zip(wx) {
            // Rounding to the nearest bin: bin k is centred on k * 10 degrees.
            let bin = (a * bin_scale + 0.5) as usize % ORI_BINS;
            hist[bin] += wy * wxv * m;
        }
    }
    smooth_circular(&hist)
}

/// Circular [1 4 6 4 1] / 16 smoothing.
fn smooth_circular(hist: &[f32; ORI_BINS]) -> [f32; ORI_BINS] {
    let at = |i: usize, d: usize| hist[(i + ORI_BINS - d) % ORI_BINS];
    std::array::from_fn(|i| {
        let i2 = i + 2;
        (at(i2, 0) + 4.0 * at(i2, 1) + 6.0 * at(i2, 2) + 4.0 * at(i2, 3) + at(i2, 4)) / 16.0
    })
}

/// Padded 6x6x8 histogram for the 4x4x8 descriptor: [row][col][orientation].
type DescHist = [[[f32; DESC_BINS]; DESC_PADDED]; DESC_PADDED];
const EMPTY_HIST: DescHist = [[[0.0; DESC_BINS]; DESC_PADDED]; DESC_PADDED];

/// The 4x4x8 gradient histogram in a window rotated to `angle`, with cells
/// 3 * scale wide, Gaussian-weighted and trilinearly interpolated.
fn describe(img: &GreyImage, e: &Extremum, angle: f32) -> [u8; 128] {
    let (w, h) = (img.width as isize, img.height as isize);
    let d = DESC_WIDTH as f32;
    let cell = DESC_SCALE_FACTOR * e.scale;
    // Covers the rotated (d + 1)-cell square needed for interpolation.
    let radius = ((cell * SQRT_2 * (d + 1.0) * 0.5).round() as isize).clamp(1, w.max(h));
    let (sin_t, cos_t) = angle.sin_cos();
    let (sin_c, cos_c) = (sin_t / cell, cos_t / cell);
    let (cx, cy) = (e.x.round() as isize, e.y.round() as isize);
    // Pixels inside the window with central differences inside the image.
    let (y0, y1) = ((cy - radius).max(1), (cy + radius).min(h - 2));
    let (x0, x1) = ((cx - radius).max(1), (cx + radius).min(w - 2));
    if y0 > y1 || x0 > x1 {
        return finish_descriptor(&EMPTY_HIST);
    }
    // Gaussian with sigma half the window (d/2 cells); rotation does not
    // change distances, so the weight separates in pixel offsets.
    let sigma = 0.5 * d * cell;
    let wx = gaussian_row(x0 as f32 - e.x, (x1 - x0 + 1) as usize, sigma);
    let wy = gaussian_row(y0 as f32 - e.y, (y1 - y0 + 1) as usize, sigma);
    let half = 0.5 * d - 0.5;

    let mut hist = EMPTY_HIST;
    let mut samples = RowSamples::default();
    for (py, &wyv) in (y0..=y1).zip(&wy) {
        let oy = py as f32 - e.y;
        // Rotated by -angle, in cell units (+1 for the padding cell):
        // col = c_row + ox * cos, row = r_row - ox * sin.
        let (c_row, r_row) = (oy * sin_c + half, oy * cos_c + half);
        // Only the columns whose rotated position falls in the window.
        let (c_lo, c_hi) = window_span(c_row, cos_c, d);
        let (r_lo, r_hi) = window_span(r_row, -sin_c, d);
        let px_lo = x0.max((e.x + c_lo.max(r_lo)).ceil() as isize);
        let px_hi = x1.min((e.x + c_hi.min(r_hi)).floor() as isize);
        if px_lo > px_hi {
            continue;
        }
        let row = RowGeometry {
            y: py as usize,
            x: px_lo as usize,
            ox: px_lo as f32 - e.x,
            col: c_row + 1.0,
            row: r_row + 1.0,
            cos: cos_c,
            sin: sin_c,
            angle,
        };
        let weights = &wx[(px_lo - x0) as usize..=(px_hi - x0) as usize];
        samples.fill(img, &row, weights, wyv);
        for k in 0..samples.value.len() {
            let pos = [samples.row[k], samples.col[k], samples.ori[k]];
            accumulate_trilinear(&mut hist, pos, samples.value[k]);
        }
    }
    finish_descriptor(&hist)
}

/// Where one row of descriptor samples starts and how it steps.
struct RowGeometry {
    /// Pixel of the first sample.
    y: usize,
    x: usize,
    /// Its x offset from the keypoint.
    ox: f32,
    /// Padded cell coordinates at ox = 0.
    col: f32,
    row: f32,
    /// Rotation, divided by the cell width.
    cos: f32,
    sin: f32,
    /// Keypoint orientation.
    angle: f32,
}

/// Histogram coordinates and weighted magnitudes of one row of samples,
/// computed in straight-line (vectorisable) loops before the scattered
/// histogram updates.
#[derive(Default)]
struct RowSamples {
    gradients: RowGradients,
    row: Vec<f32>,
    col: Vec<f32>,
    ori: Vec<f32>,
    value: Vec<f32>,
}

impl RowSamples {
    fn fill(&mut self, img: &GreyImage, g: &RowGeometry, weights: &[f32], row_weight: f32) {
        let n = weights.len();
        self.gradients.compute(img, g.y, g.x, n);
        let (angles, magnitudes) = (&self.gradients.angle, &self.gradients.magnitude);
        // Padded coordinates stay in [0, DESC_PADDED - 1); the clamp only
        // absorbs rounding at the ends of the span.
        let top = (DESC_PADDED - 1) as f32 - 1e-3;
        let bin_scale = DESC_BINS as f32 / TAU;
        for buffer in [&mut self.row, &mut self.col, &mut self.ori, &mut self.value] {
            buffer.resize(n, 0.0);
        }
        for (k, (r, c)) in self.row.iter_mut().zip(self.col.iter_mut()).enumerate() {
            let ox = g.ox + k as f32;
            *r = (g.row - ox * g.sin).clamp(0.0, top);
            *c = (g.col + ox * g.cos).clamp(0.0, top);
        }
        for (o, &a) in self.ori.iter_mut().zip(angles) {
            let bin = (a - g.angle) * bin_scale;
            *o = if bin < 0.0 {
                bin + DESC_BINS as f32
            } else {
                bin
            };
        }
        for ((v, &m), &wx) in self.value.iter_mut().zip(magnitudes).zip(weights) {
            *v = m * wx * row_weight;
        }
    }
}

/// The open interval of `t` where `-1 < start + slope * t < d`.
fn window_span(start: f32, slope: f32, d: f32) -> (f32, f32) {
    if slope.abs() < 1e-12 {
        return if start > -1.0 && start < d {
            (f32::NEG_INFINITY, f32::INFINITY)
        } else {
            (f32::INFINITY, f32::NEG_INFINITY)
        };
    }
    let (a, b) = ((-1.0 - start) / slope, (d - start) / slope);
    (a.min(b), a.max(b))
}

/// Spreads `value` over the 2x2x2 bins around `[row, col, orientation]`
/// (padded rows / cols in [0, d + 1), orientation in [0, DESC_BINS]).
fn accumulate_trilinear(hist: &mut DescHist, pos: [f32; 3], value: f32) {
    // Padded coordinates are >= 0, so truncation is floor (and i32
    // conversion is a single instruction).
    let [r, c, o] = pos;
    let (ri, ci, oi) = (r as i32, c as i32, o as i32);
    let (fr, fc, fo) = (r - ri as f32, c - ci as f32, o - oi as f32);
    let (ri, ci) = (ri as usize, ci as usize);
    let oi = oi as usize % DESC_BINS;
    let oi1 = (oi + 1) % DESC_BINS;
    for (row, wr) in hist[ri..ri + 2].iter_mut().zip([1.0 - fr, fr]) {
        for (cell, wc) in row[ci..ci + 2].iter_mut().zip([1.0 - fc, fc]) {
            let v = value * wr * wc;
            cell[oi] += v * (1.0 - fo);
            cell[oi1] += v * fo;
        }
    }
}

/// Drops the padding, normalises, clips at 0.2 (limits the influence of
/// large gradients, e.g. from non-linear lighting), renormalises, quantises.
fn finish_descriptor(hist: &DescHist) -> [u8; 128] {
    let mut v = [0.0f32; DESC_LEN];
    let inner = hist[1..=DESC_WIDTH]
        .iter()
        .flat_map(|row| row[1..=DESC_WIDTH].iter().flatten());
    for (x, &h) in v.iter_mut().zip(inner) {
        *x = h;
    }
    let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
    let n1 = norm(&v);
    if !(n1 > 1e-12 && n1.is_finite()) {
        return [0; 128];
    }
    v.iter_mut().for_each(|x| *x = (*x / n1).min(DESC_CLIP));
    let n2 = norm(&v).max(1e-12);
    let mut out = [0u8; 128];
    for (o, &x) in out.iter_mut().zip(&v) {
        *o = (DESC_QUANT * x / n2).round().min(255.0) as u8;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::super::homography::ransac_homography;
    use super::super::matching::ratio_matches;
    use super::*;

    use crate::local_features::rng::SplitMix64 as Rng;

    /// Random Gaussian blobs plus a few rectangles, rescaled to [0, 1].
    fn textured_image(width: usize, height: usize, seed: u64) -> GreyImage {
        let mut rng = Rng(seed);
        let mut px = vec![0.0f32; width * height];
        for _ in 0..width * height / 150 {
            let (cx, cy) = (
                rng.uniform(0.0, width as f32),
                rng.uniform(0.0, height as f32),
            );
            let sigma = rng.uniform(1.5, 6.0);
            let amp = rng.uniform(-1.0, 1.0);
            let r = (3.0 * sigma).ceil() as isize;
            for y in (cy as isize - r).max(0)..(cy as isize + r).min(height as isize) {
                for x in (cx as isize - r).max(0)..(cx as isize + r).min(width as isize) {
                    let d2 = (x as f32 - cx).powi(2) + (y as f32 - cy).powi(2);
                    px[y as usize * width + x as usize] +=
                        amp * (-d2 / (2.0 * sigma * sigma)).exp();
                }
            }
        }
        for _ in 0..12 {
            let x0 = rng.uniform(0.0, width as f32) as usize;
            let y0 = rng.uniform(0.0, height as f32) as usize;
            let x1 = (x0 + rng.uniform(8.0, 60.0) as usize).min(width);
            let y1 = (y0 + rng.uniform(8.0, 60.0) as usize).min(height);
            let v = rng.uniform(-0.8, 0.8);
            for y in y0..y1 {
                for p in &mut px[y * width + x0..y * width + x1] {
                    *p += v;
                }
            }
        }
        let lo = px.iter().copied().fold(f32::INFINITY, f32::min);
        let hi = px.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        px.iter_mut().for_each(|p| *p = (*p - lo) / (hi - lo));
        GreyImage {
            width,
            height,
            pixels: px,
        }
    }

    fn apply(h: &[f64; 9], x: f64, y: f64) -> [f64; 2] {
        let w = h[6] * x + h[7] * y + h[8];
        [
            (h[0] * x + h[1] * y + h[2]) / w,
            (h[3] * x + h[4] * y + h[5]) / w,
        ]
    }

    fn inverse3(m: &[f64; 9]) -> [f64; 9] {
        let cof = [
            m[4] * m[8] - m[5] * m[7],
            m[2] * m[7] - m[1] * m[8],
            m[1] * m[5] - m[2] * m[4],
            m[5] * m[6] - m[3] * m[8],
            m[0] * m[8] - m[2] * m[6],
            m[2] * m[3] - m[0] * m[5],
            m[3] * m[7] - m[4] * m[6],
            m[1] * m[6] - m[0] * m[7],
            m[0] * m[4] - m[1] * m[3],
        ];
        let det = m[0] * cof[0] + m[1] * cof[3] + m[2] * cof[6];
        cof.map(|c| c / det)
    }

    /// Rotation 25 deg, scale 0.75 and a small translation about the image
    /// centre, plus slight perspective.
    fn test_homography(width: usize, height: usize) -> [f64; 9] {
        let (cx, cy) = (width as f64 / 2.0, height as f64 / 2.0);
        let (s, c) = 25f64.to_radians().sin_cos();
        let k = 0.75;
        // In centred coordinates: [kR | t; p^T 1].
        let hc = [k * c, -k * s, 8.0, k * s, k * c, -5.0, 2e-4, -1.5e-4, 1.0];
        // H = T(c) * Hc * T(-c).
        let t_in = [1.0, 0.0, -cx, 0.0, 1.0, -cy, 0.0, 0.0, 1.0];
        let t_out = [1.0, 0.0, cx, 0.0, 1.0, cy, 0.0, 0.0, 1.0];
        let h = mul3(&t_out, &mul3(&hc, &t_in));
        h.map(|v| v / h[8])
    }

    fn mul3(a: &[f64; 9], b: &[f64; 9]) -> [f64; 9] {
        std::array::from_fn(|i| {
            let (r, c) = (i / 3, i % 3);
            (0..3).map(|k| a[r * 3 + k] * b[k * 3 + c]).sum()
        })
    }

    /// The image seen through `h` (src -> dst), bilinear, grey 0.5 outside.
    fn warp(img: &GreyImage, h: &[f64; 9]) -> GreyImage {
        let inv = inverse3(h);
        let (w, hh) = (img.width, img.height);
        let mut out = GreyImage::blank(w, hh);
        for y in 0..hh {
            for x in 0..w {
                let [sx, sy] = apply(&inv, x as f64, y as f64);
                let (x0, y0) = (sx.floor(), sy.floor());
                let inside = x0 >= 0.0 && y0 >= 0.0 && x0 + 1.0 < w as f64 && y0 + 1.0 < hh as f64;
                out.pixels[y * w + x] = if inside {
                    let (fx, fy) = ((sx - x0) as f32, (sy - y0) as f32);
                    let i = y0 as usize * w + x0 as usize;
                    let p = &img.pixels;
                    let top = p[i] * (1.0 - fx) + p[i + 1] * fx;
                    let bottom = p[i + w] * (1.0 - fx) + p[i + w + 1] * fx;
                    top * (1.0 - fy) + bottom * fy
                } else {
                    0.5
                };
            }
        }
        out
    }

    fn descriptor_distance(a: &[u8; 128], b: &[u8; 128]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(&x, &y)| (f32::from(x) - f32::from(y)).powi(2))
            .sum::<f32>()
            .sqrt()
    }

    #[test]
    fn recovers_known_homography_between_warped_images() {
        let img = textured_image(300, 240, 7);
        let h_true = test_homography(300, 240);
        let warped = warp(&img, &h_true);
        let cfg = SiftConfig::default();
        let a = detect_and_describe(&img, &cfg);
        let b = detect_and_describe(&warped, &cfg);
        assert!(a.len() > 50 && b.len() > 50, "{} {}", a.len(), b.len());

        let matches = ratio_matches(&a.descriptors, &b.descriptors, 0.8);
        let src: Vec<[f32; 2]> = matches.iter().map(|&(i, _)| a.xy[i]).collect();
        let dst: Vec<[f32; 2]> = matches.iter().map(|&(_, j)| b.xy[j]).collect();
        let (inliers, h) = ransac_homography(&src, &dst, 3.0, 1);
        assert!(
            inliers >= 20 && 2 * inliers >= matches.len(),
            "{inliers} inliers of {} matches",
            matches.len()
        );
        let h = h.expect("model");
        let mut rng = Rng(3);
        for _ in 0..10 {
            let (x, y) = (
                f64::from(rng.uniform(60.0, 240.0)),
                f64::from(rng.uniform(50.0, 190.0)),
            );
            let [ex, ey] = apply(&h_true, x, y);
            let [gx, gy] = apply(&h, x, y);
            let err = ((ex - gx).powi(2) + (ey - gy).powi(2)).sqrt();
            assert!(err < 2.0, "({x}, {y}): error {err}");
        }
    }

    #[test]
    fn descriptors_invariant_to_affine_brightness() {
        let img = textured_image(300, 240, 11);
        let mut dim = img.clone();
        dim.pixels.iter_mut().for_each(|p| *p = *p * 0.7 + 0.1);
        let cfg = SiftConfig::default();
        let a = detect_and_describe(&img, &cfg);
        let b = detect_and_describe(&dim, &cfg);
        assert!(b.len() > 50);

        let matches = ratio_matches(&b.descriptors, &a.descriptors, 0.8);
        let same_place: Vec<_> = matches
            .iter()
            .filter(|&&(i, j)| {
                let (p, q) = (b.xy[i], a.xy[j]);
                (p[0] - q[0]).abs() < 0.05 && (p[1] - q[1]).abs() < 0.05
            })
            .collect();
        assert!(
            same_place.len() * 10 >= b.len() * 8,
            "{} of {} keypoints matched in place",
            same_place.len(),
            b.len()
        );
        for &&(i, j) in &same_place {
            let dist = descriptor_distance(&b.descriptors[i], &a.descriptors[j]);
            assert!(dist < 10.0, "descriptor distance {dist}");
        }
    }

    #[test]
    fn degenerate_images_give_no_keypoints() {
        let cfg = SiftConfig::default();
        let constant = GreyImage {
            width: 64,
            height: 48,
            pixels: vec![0.5; 64 * 48],
        };
        assert!(detect_and_describe(&constant, &cfg).is_empty());
        let upsampled = SiftConfig {
            upsample: true,
            ..SiftConfig::default()
        };
        assert!(detect_and_describe(&constant, &upsampled).is_empty());

        let small = textured_image(8, 8, 1);
        assert!(detect_and_describe(&small, &cfg).is_empty());
        for (w, h) in [(0, 0), (1, 1), (0, 10), (17, 1), (16, 16)] {
            let img = textured_image(w, h, 2);
            let k = detect_and_describe(&img, &upsampled);
            assert_eq!(k.xy.len(), k.descriptors.len());
            let k = detect_and_describe(&img, &cfg);
            assert_eq!(k.xy.len(), k.descriptors.len());
        }
        // Inconsistent pixel buffer and non-finite values.
        let short = GreyImage {
            width: 40,
            height: 40,
            pixels: vec![0.5; 100],
        };
        assert!(detect_and_describe(&short, &cfg).is_empty());
        let mut nan = textured_image(64, 64, 3);
        nan.pixels[100] = f32::NAN;
        nan.pixels[200] = f32::INFINITY;
        let k = detect_and_describe(&nan, &cfg);
        assert!(k.xy.iter().flatten().all(|v| v.is_finite()));
        let weird = SiftConfig {
            octave_layers: 0,
            sigma: f32::NAN,
            ..SiftConfig::default()
        };
        assert!(detect_and_describe(&nan, &weird).is_empty());
    }

    #[test]
    fn detection_is_deterministic_and_capped() {
        let img = textured_image(200, 160, 5);
        let cfg = SiftConfig::default();
        let a = detect_and_describe(&img, &cfg);
        let b = detect_and_describe(&img, &cfg);
        assert!(!a.is_empty());
        assert_eq!(a.xy, b.xy);
        assert_eq!(a.descriptors, b.descriptors);
        assert!(a
            .xy
            .iter()
            .all(|p| p[0] >= 0.0 && p[0] < 200.0 && p[1] >= 0.0 && p[1] < 160.0));

        let capped = SiftConfig {
            max_keypoints: 10,
            ..SiftConfig::default()
        };
        let c = detect_and_describe(&img, &capped);
        assert_eq!(c.len(), 10.min(a.len()));
        // The cap keeps the strongest: the same leading keypoints.
        assert_eq!(c.xy[..], a.xy[..c.len()]);
    }

    #[test]
    fn from_rgb8_uses_luma() {
        let rgb = [
            255, 0, 0, 0, 255, 0, 0, 0, 255, 255, 255, 255, 0, 0, 0, 10, 20, 30,
        ];
        let img = GreyImage::from_rgb8(3, 2, &rgb);
        assert_eq!((img.width, img.height, img.pixels.len()), (3, 2, 6));
        let expected = [0.299, 0.587, 0.114, 1.0, 0.0, (2.99 + 11.74 + 3.42) / 255.0];
        for (p, e) in img.pixels.iter().zip(expected) {
            assert!((p - e).abs() < 1e-6, "{p} vs {e}");
        }
        // Short input: missing pixels are black, never a panic.
        let short = GreyImage::from_rgb8(4, 4, &rgb);
        assert_eq!(short.pixels.len(), 16);
        assert_eq!(short.pixels[10], 0.0);
        assert!(GreyImage::from_rgb8(usize::MAX, 2, &rgb).pixels.is_empty());
    }

    #[test]
    fn fast_atan2_is_accurate() {
        for i in 0..3600 {
            let a = i as f32 * TAU / 3600.0;
            let (y, x) = (a.sin() * 3.0, a.cos() * 3.0);
            let expected = y.atan2(x).rem_euclid(TAU);
            let got = fast_atan2(y, x);
            let diff = (got - expected).abs();
            assert!(diff.min(TAU - diff) < 1e-4, "{a}: {got} vs {expected}");
        }
        assert_eq!(fast_atan2(0.0, 0.0), 0.0);
    }
}
