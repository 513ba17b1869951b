//! Colour match: does this image token's colour occur on the SKU? An explicit, parameter-free
//! comparison of each scene cell's mean colour with a palette of the patches' colours, embedded by a
//! small MLP and added to the image tokens before the encoder.
//!
//! Why: after the colour tokens (`model::colour`) the largest error was still another SKU, mostly
//! recoloured look-alikes: same artwork and shape, another hue (docs/ARCHITECTURE.md). Colour tokens give the
//! network each token's colour, but it must *learn* to compare it with the patch's through attention
//! over d-dim mixtures. Here the comparison is computed: nearest palette distance in RGB and in
//! chromaticity (r, g, b over their sum: a hue shift moves it, a darker light does not) and soft
//! counts of near palette colours. The palette is the union over all N patches, so a further patch
//! (another side of the package) adds colours instead of being averaged away. The output layer starts
//! at zero: a checkpoint trained without colour match starts from the same predictions.

use candle_core::{DType, Result, Tensor};
use candle_nn::VarBuilder;

use crate::model::attention::{linear, linear_const};
use crate::model::colour::{cell_mean, fit_grid};
use crate::model::linear::Linear;
use crate::model::palette::{chroma, sq_dist};

/// Per token: min RGB distance, min chromaticity distance, two soft counts of near chromaticities,
/// the token's own saturation (distance of its chromaticity from grey) and brightness.
pub const FEATURES: usize = 6;

/// Palette cells: the patch pooled at these strides, its outer ring of cells dropped (mostly
/// background and letterbox padding: patches are tight crops with a margin).
const PALETTE_STRIDES: [usize; 2] = [16, 32];

/// Soft-count widths in chromaticity units (a 0.12-turn hue shift of a saturated colour moves it ~0.1).
const SIGMAS: [f64; 2] = [0.03, 0.08];

/// Most palette rows an embedding may carry (from_bytes guard; 40 per 128 px patch).
pub const MAX_PALETTE: usize = 4096;

#[derive(Clone, Debug)]
pub struct ColourMatch {
    hidden: Linear,
    out: Linear,
}

impl ColourMatch {
    pub fn new(vb: VarBuilder, dim: usize) -> Result<Self> {
        Ok(Self {
            hidden: linear(vb.pp("hidden"), FEATURES, dim)?,
            out: linear_const(vb.pp("out"), dim, dim, 0.0, 0.0)?,
        })
    }

    /// Raw 0..255 patches `[N, 3, P, P]` -> one palette `[C, 3]` (0..1 RGB) per patch.
    pub fn palettes(patches: &Tensor) -> Result<Vec<Tensor>> {
        let rgb = (patches.to_dtype(DType::F32)? / 255.0)?;
        let n = rgb.dim(0)?;
        let mut per_stride = Vec::with_capacity(PALETTE_STRIDES.len());
        for s in PALETTE_STRIDES {
            let m = cell_mean(&rgb, s)?;
            let (_, _, h, w) = m.dims4()?;
            // Drop the outer ring when something is left inside it.
            let m = if h > 2 && w > 2 {
                m.narrow(2, 1, h - 2)?.narrow(3, 1, w - 2)?
            } else {
                m
            };
            let (_, _, h, w) = m.dims4()?;
            per_stride.push(m.reshape((n, 3, h * w))?.transpose(1, 2)?);
        }
        let all = Tensor::cat(&per_stride, 1)?.contiguous()?;
        (0..n).map(|j| all.get(j)).collect()
    }

    /// Rows [`ColourMatch::palettes`] gives one square patch of this side: a union palette of N
    /// photos has N times as many.
    pub fn palette_rows(patch_size: usize) -> usize {
        PALETTE_STRIDES
            .iter()
            .map(|&s| {
                let h = patch_size / s.clamp(1, patch_size.max(1));
                if h > 2 {
                    (h - 2) * (h - 2)
                } else {
                    h * h
                }
            })
            .sum()
    }

    /// Mean scene colours per level: raw 0..255 scenes `[S, 3, H, W]` -> `[S, 3, h', w']` (0..1) for
    /// each stride; [`ColourMatch::cells`] fits them to the level grids.
    pub fn scene_means(scenes: &Tensor, strides: &[usize]) -> Result<Vec<Tensor>> {
        let rgb = (scenes.to_dtype(DType::F32)? / 255.0)?;
        strides.iter().map(|&s| cell_mean(&rgb, s)).collect()
    }

    /// [`ColourMatch::scene_means`] of one level cropped or edge-padded to its `h` x `w` grid, as
    /// `[S, h*w, 3]` rows.
    pub fn cells(means: &Tensor, h: usize, w: usize) -> Result<Tensor> {
        let s = means.dim(0)?;
        fit_grid(means, h, w)?
            .reshape((s, 3, h * w))?
            .transpose(1, 2)?
            .contiguous()
    }

    /// Features `[T, FEATURES]` of cells `[T, 3]` against one palette `[P, 3]`.
    pub fn features(cells: &Tensor, palette: &Tensor) -> Result<Tensor> {
        let rgb_min = sq_dist(cells, palette)?.min_keepdim(1)?.sqrt()?;
        let qc = chroma(cells)?;
        let qp = chroma(palette)?;
        let d2 = sq_dist(&qc, &qp)?;
        let chroma_min = d2.min_keepdim(1)?.sqrt()?;
        let mut feats = vec![rgb_min, chroma_min];
        for s in SIGMAS {
            feats.push((&d2 / (-2.0 * s * s))?.exp()?.mean_keepdim(1)?);
        }
        let grey = Tensor::full(1.0f32 / 3.0, (1, 3), cells.device())?;
        feats.push(qc.broadcast_sub(&grey)?.sqr()?.sum_keepdim(1)?.sqrt()?);
        feats.push(cells.mean_keepdim(1)?);
        Tensor::cat(&feats, 1)
    }

    /// Image tokens `[B, T, d]` plus the embedding of their colour-match features; `cells[i]` is item
    /// i's scene cells `[T, 3]`, `palettes[i]` its SKU's palette.
    pub fn forward(
        &self,
        tokens: &Tensor,
        cells: &[Tensor],
        palettes: &[Tensor],
    ) -> Result<Tensor> {
        let b = tokens.dim(0)?;
        if cells.len() != b || palettes.len() != b {
            candle_core::bail!(
                "colour match: {b} items, {} cell sets, {} palettes",
                cells.len(),
                palettes.len()
            );
        }
        let f = cells
            .iter()
            .zip(palettes)
            .map(|(c, p)| Self::features(c, p))
            .collect::<Result<Vec<_>>>()?;
        let f = Tensor::stack(&f, 0)?;
        let delta = self.out.forward(&self.hidden.forward(&f)?.relu()?)?;
        tokens + delta
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::VarMap;

    fn rows(v: &[[f32; 3]]) -> Tensor {
        let flat: Vec<f32> = v.iter().flatten().copied().collect();
        Tensor::from_vec(flat, (v.len(), 3), &Device::Cpu).unwrap()
    }

    #[test]
    fn features_tell_a_hue_shift_from_a_darker_light() -> Result<()> {
        let red = [0.8, 0.2, 0.1];
        let palette = rows(&[red, [0.9, 0.9, 0.9]]);
        // The same red in darker light, the red hue-shifted to green, and grey.
        let cells = rows(&[[0.4, 0.1, 0.05], [0.2, 0.8, 0.1], [0.5, 0.5, 0.5]]);
        let f: Vec<Vec<f32>> = ColourMatch::features(&cells, &palette)?.to_vec2()?;
        let (dark, shifted) = (&f[0], &f[1]);
        // In RGB the darker red is about as far as the green; chromaticity tells them apart.
        assert!(dark[1] < 0.03, "dark red chroma distance {}", dark[1]);
        assert!(shifted[1] > 0.3, "green chroma distance {}", shifted[1]);
        assert!(dark[2] > 0.3 && shifted[2] < 1e-3, "{dark:?} {shifted:?}");
        // Saturation: red and green are far from grey, the grey cell is not.
        assert!(dark[4] > 0.3 && f[2][4] < 0.02, "{f:?}");
        assert!((f[2][5] - 0.5).abs() < 1e-6);
        Ok(())
    }

    #[test]
    fn palette_rows_count_what_palettes_gives() -> Result<()> {
        for p in [128usize, 96, 40, 20] {
            let patches = Tensor::zeros((2, 3, p, p), DType::F32, &Device::Cpu)?;
            let pal = ColourMatch::palettes(&patches)?;
            assert_eq!(pal[0].dim(0)?, ColourMatch::palette_rows(p), "patch {p}");
        }
        assert_eq!(ColourMatch::palette_rows(128), 40);
        Ok(())
    }

    #[test]
    fn palettes_drop_the_border_and_scene_cells_fit_the_grid() -> Result<()> {
        let dev = Device::Cpu;
        // A 128 px patch: white border of 16 px around a red square.
        let mut v = vec![255f32; 3 * 128 * 128];
        for y in 16..112 {
            for x in 16..112 {
                v[y * 128 + x] = 204.0;
                v[128 * 128 + y * 128 + x] = 51.0;
                v[2 * 128 * 128 + y * 128 + x] = 25.5;
            }
        }
        let p = Tensor::from_vec(v, (1, 3, 128, 128), &dev)?;
        let pal = ColourMatch::palettes(&p)?;
        assert_eq!(pal.len(), 1);
        // 6x6 inner cells at stride 16, 2x2 at stride 32: all red.
        let pal: Vec<Vec<f32>> = pal[0].to_vec2()?;
        assert_eq!(pal.len(), 40);
        for c in &pal {
            assert!(
                (c[0] - 0.8).abs() < 1e-5 && (c[1] - 0.2).abs() < 1e-5,
                "{c:?}"
            );
        }
        let scenes = Tensor::zeros((2, 3, 40, 40), DType::F32, &dev)?;
        let means = ColourMatch::scene_means(&scenes, &[16, 32])?;
        assert_eq!(ColourMatch::cells(&means[0], 3, 3)?.dims3()?, (2, 9, 3));
        assert_eq!(ColourMatch::cells(&means[1], 1, 2)?.dims3()?, (2, 2, 3));
        Ok(())
    }

    #[test]
    fn zero_output_layer_leaves_tokens_unchanged() -> Result<()> {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let m = ColourMatch::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), 8)?;
        let tokens = Tensor::randn(0f32, 1.0, (2, 4, 8), &dev)?;
        let cells = vec![Tensor::rand(0f32, 1.0, (4, 3), &dev)?; 2];
        let pal = Tensor::rand(0f32, 1.0, (7, 3), &dev)?;
        let out = m.forward(&tokens, &cells, &[pal.clone(), pal.clone()])?;
        let diff: f32 = (out - &tokens)?.abs()?.max_all()?.to_scalar()?;
        assert_eq!(diff, 0.0);
        assert!(m.forward(&tokens, &cells, &[pal]).is_err());
        Ok(())
    }
}
