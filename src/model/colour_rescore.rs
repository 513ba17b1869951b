//! Colour re-scoring, our addition to the paper: a refined query's score times the share of its mask
//! whose colour occurs on the SKU, `score * (share + FLOOR)^power`.
//!
//! Why: at stage 11, 11 % of hard-bin detections at the operating threshold lay on another SKU
//! (mostly recoloured look-alikes) and most right-box misses were masks spilling onto a neighbour.
//! The class score judges the query's token; this judges the pixels it claims. The share is read off
//! the refinement head's grid, where each cell's chromaticity distance to the SKU palette is already
//! computed for the head's input: cells the mask covers (probability >= 0.5) whose distance is under
//! `chroma_radius`, over all cells it covers. Parameter-free apart from the two numbers below, which
//! were chosen on a validation set of unseen SKUs (`data/val`, seed 3001), not on `data/heldout`.
//!
//! Queries the head did not refine have no such share; they are scaled by their item's smallest
//! factor, so they stay below the refined queries they ranked below.

use candle_core::Result;
use serde::{Deserialize, Serialize};

use crate::model::mask_refine::RefinedMasks;

/// Added to the share so that a mask with no matching cell keeps a trace of its class score
/// (ordering among such queries) instead of all tying at zero.
pub const FLOOR: f32 = 0.02;

#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct ColourRescoreConfig {
    /// A cell's colour occurs on the SKU when its chromaticity is within this of a palette colour.
    pub chroma_radius: f32,
    /// Exponent on the share.
    pub power: f32,
    /// Exponent on the other direction, the share of the palette's colours found in the mask
    /// ([`palette_coverage`]): a look-alike with the SKU's neutral colours but not its own hue covers
    /// little of it. 0 (and absent before it): unused.
    #[serde(default)]
    pub coverage_power: f32,
}

impl Default for ColourRescoreConfig {
    /// Best of chroma radius 0.02-0.06 and power 0.5-2 on `data/val` (stage 11, 5 patches); coverage
    /// power best of 0.5-4 there (stage 12, 5 patches: hard mask mAP50 0.677 -> 0.685 / 0.690 / 0.692 /
    /// 0.688 / 0.684 at 0.5 / 1 / 2 / 3 / 4).
    fn default() -> Self {
        Self {
            chroma_radius: 0.04,
            power: 1.0,
            coverage_power: 2.0,
        }
    }
}

impl ColourRescoreConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        let radius_ok = self.chroma_radius > 0.0 && self.chroma_radius <= 1.0;
        let power_ok =
            (0.0..=8.0).contains(&self.power) && (0.0..=8.0).contains(&self.coverage_power);
        if !(radius_ok && power_ok) {
            return Err(format!(
                "colour_rescore: chroma_radius {} must be in (0, 1], power {} and coverage_power {} \
                 in [0, 8]",
                self.chroma_radius, self.power, self.coverage_power
            ));
        }
        Ok(())
    }
}

/// Share of the covered cells (logit >= 0) whose chromaticity distance is within `radius`; 0 for an
/// empty mask.
pub fn colour_share(logits: &[f32], chroma: &[f32], radius: f32) -> f32 {
    let (mut covered, mut matched) = (0usize, 0usize);
    for (&l, &d) in logits.iter().zip(chroma) {
        if l >= 0.0 {
            covered += 1;
            matched += usize::from(d < radius);
        }
    }
    if covered == 0 {
        0.0
    } else {
        matched as f32 / covered as f32
    }
}

/// Share of the palette's colours (rows of 0..1 RGB) whose chromaticity lies within `radius` of a
/// covered cell's (logit >= 0; `cells_rgb` row-major RGB per cell); 0 for an empty mask or palette.
pub fn palette_coverage(cells_rgb: &[f32], logits: &[f32], palette: &[f32], radius: f32) -> f32 {
    let chroma = crate::model::colour_match::chroma_rgb;
    let covered: Vec<[f32; 3]> = cells_rgb
        .chunks_exact(3)
        .zip(logits)
        .filter(|(_, &l)| l >= 0.0)
        .map(|(c, _)| chroma(c))
        .collect();
    let colours = palette.len() / 3;
    if covered.is_empty() || colours == 0 {
        return 0.0;
    }
    let r2 = radius * radius;
    let found = palette
        .chunks_exact(3)
        .filter(|p| {
            let q = chroma(p);
            covered.iter().any(|c| {
                (c[0] - q[0]) * (c[0] - q[0])
                    + (c[1] - q[1]) * (c[1] - q[1])
                    + (c[2] - q[2]) * (c[2] - q[2])
                    < r2
            })
        })
        .count();
    found as f32 / colours as f32
}

/// Scores `[B][K]` re-scored in place from the refined masks; unchanged when the head measured no
/// colours (a head without palette inputs).
pub fn rescore(
    scores: &mut [Vec<f32>],
    refined: &RefinedMasks,
    cfg: &ColourRescoreConfig,
) -> Result<()> {
    let Some(share) = &refined.colour_share else {
        return Ok(());
    };
    let query = refined.query.to_vec2::<u32>()?;
    let share = share.to_vec2::<f32>()?;
    let coverage = match (&refined.palette_coverage, cfg.coverage_power > 0.0) {
        (Some(c), true) => Some(c.to_vec2::<f32>()?),
        _ => None,
    };
    for (i, ((row, q), sh)) in scores.iter_mut().zip(&query).zip(&share).enumerate() {
        if q.is_empty() {
            continue;
        }
        let factors: Vec<f32> = sh
            .iter()
            .enumerate()
            .map(|(t, &v)| {
                let share = (v + FLOOR).powf(cfg.power);
                let covered = coverage
                    .as_ref()
                    .and_then(|v| v.get(i)?.get(t).copied())
                    .filter(|v| v.is_finite()) // NaN: not measured (one photo)
                    .map_or(1.0, |v| (v + FLOOR).powf(cfg.coverage_power));
                share * covered
            })
            .collect();
        let least = factors.iter().copied().fold(f32::INFINITY, f32::min);
        let mut refined_here = vec![None; row.len()];
        for (&k, &f) in q.iter().zip(&factors) {
            if let Some(slot) = refined_here.get_mut(k as usize) {
                *slot = Some(f);
            }
        }
        for (s, f) in row.iter_mut().zip(refined_here) {
            *s *= f.unwrap_or(least);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Tensor};

    #[test]
    fn coverage_counts_palette_colours_found_in_the_mask() {
        // Cells: red (covered), green (covered), blue (not covered).
        let cells = [0.8f32, 0.1, 0.1, 0.1, 0.8, 0.1, 0.1, 0.1, 0.8];
        let logits = [1.0f32, 0.5, -1.0];
        // Palette: a darker red (same chromaticity), blue (only outside the mask), yellow.
        let palette = [0.4f32, 0.05, 0.05, 0.1, 0.1, 0.8, 0.8, 0.8, 0.1];
        let c = palette_coverage(&cells, &logits, &palette, 0.04);
        assert!((c - 1.0 / 3.0).abs() < 1e-6, "{c}");
        assert_eq!(palette_coverage(&cells, &[-1.0; 3], &palette, 0.04), 0.0);
        assert_eq!(palette_coverage(&cells, &logits, &[], 0.04), 0.0);
    }

    #[test]
    fn share_counts_covered_cells_only() {
        let logits = [1.0f32, 2.0, -1.0, 0.0];
        let chroma = [0.01f32, 0.5, 0.0, 0.03];
        // Covered: cells 0, 1, 3; matching: 0 and 3.
        assert!((colour_share(&logits, &chroma, 0.04) - 2.0 / 3.0).abs() < 1e-6);
        assert_eq!(colour_share(&[-1.0; 4], &chroma, 0.04), 0.0);
    }

    #[test]
    fn refined_queries_scale_by_their_share_the_rest_by_the_least() -> Result<()> {
        let dev = Device::Cpu;
        // One item, K = 4 queries, queries 2 and 0 refined on a 2-cell grid.
        let refined = RefinedMasks {
            query: Tensor::from_slice(&[2u32, 0], (1, 2), &dev)?,
            boxes: Tensor::zeros((1, 2, 4), DType::F32, &dev)?,
            regions: Tensor::zeros((1, 2, 4), DType::F32, &dev)?,
            logits: Tensor::from_slice(&[1f32, 1.0, 1.0, -1.0], (1, 2, 1, 2), &dev)?,
            // Query 2: half its mask on SKU colours, query 0 all of it.
            colour_share: Some(Tensor::from_slice(&[0.5f32, 1.0], (1, 2), &dev)?),
            // Palette coverage: query 2 a quarter, query 0 all of it.
            palette_coverage: Some(Tensor::from_slice(&[0.25f32, 1.0], (1, 2), &dev)?),
        };
        let mut scores = vec![vec![0.8f32, 0.5, 0.9, 0.1]];
        let cfg = ColourRescoreConfig {
            chroma_radius: 0.04,
            power: 1.0,
            coverage_power: 0.0,
        };
        rescore(&mut scores, &refined, &cfg)?;
        let want = [0.8 * 1.02, 0.5 * 0.52, 0.9 * 0.52, 0.1 * 0.52];
        for (g, w) in scores[0].iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{scores:?}");
        }
        // Power 0: scores unchanged.
        let mut same = vec![vec![0.8f32, 0.5, 0.9, 0.1]];
        rescore(
            &mut same,
            &refined,
            &ColourRescoreConfig { power: 0.0, ..cfg },
        )?;
        assert_eq!(same, vec![vec![0.8f32, 0.5, 0.9, 0.1]]);
        // With the coverage too: query 2's factor x 0.27, query 0's x 1.02; the unrefined follow the least.
        let mut both = vec![vec![0.8f32, 0.5, 0.9, 0.1]];
        rescore(
            &mut both,
            &refined,
            &ColourRescoreConfig {
                coverage_power: 1.0,
                ..cfg
            },
        )?;
        let least = 0.52 * 0.27;
        let want = [0.8 * 1.02 * 1.02, 0.5 * least, 0.9 * least, 0.1 * least];
        for (g, w) in both[0].iter().zip(want) {
            assert!((g - w).abs() < 1e-5, "{both:?}");
        }
        // Coverage not measured (NaN: a one-photo SKU): the share alone, as without coverage.
        let unmeasured = RefinedMasks {
            palette_coverage: Some(Tensor::from_slice(&[f32::NAN, f32::NAN], (1, 2), &dev)?),
            ..refined.clone()
        };
        let mut one = vec![vec![0.8f32, 0.5, 0.9, 0.1]];
        rescore(
            &mut one,
            &unmeasured,
            &ColourRescoreConfig {
                coverage_power: 1.0,
                ..cfg
            },
        )?;
        let want = [0.8 * 1.02, 0.5 * 0.52, 0.9 * 0.52, 0.1 * 0.52];
        for (g, w) in one[0].iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{one:?}");
        }
        Ok(())
    }

    #[test]
    fn bad_settings_are_refused() {
        for (chroma_radius, power, coverage_power) in [
            (0.0, 1.0, 0.0),
            (f32::NAN, 1.0, 0.0),
            (0.04, -1.0, 0.0),
            (0.04, 100.0, 0.0),
            (0.04, 1.0, f32::NAN),
        ] {
            let cfg = ColourRescoreConfig {
                chroma_radius,
                power,
                coverage_power,
            };
            assert!(cfg.validate().is_err(), "{cfg:?}");
        }
        ColourRescoreConfig::default().validate().unwrap();
    }
}
