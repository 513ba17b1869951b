//! Scoring: the network's outputs -> one detection score per query. The score rule's probability
//! (`model::forward_options::ScoreRule`), then colour re-scoring, our addition to the paper: a refined
//! query's score times the share of its mask whose colour occurs on the SKU and the share of the SKU's
//! palette found in its mask, `score * (share + FLOOR)^power * (coverage + FLOOR)^coverage_power`,
//! and by the mask's own confidence, `(confidence + FLOOR)^confidence_power`.
//!
//! Why: the class score judges the query's token; this judges the pixels it claims. Recoloured
//! look-alikes and masks spilling onto a neighbour were the largest errors when it was added
//! (docs/TRAINING.md, stages 11-12). The shares are read off the refinement head's grid, whose cells'
//! chromaticity distances to the palette the head has already computed for its own input. A true
//! match's mask settles on one item; a doubtful one's logits stay near the threshold (docs/TRAINING.md,
//! "Mask confidence").
//!
//! Queries the head did not refine have no share; they are scaled by their item's smallest factor, so
//! they stay below the refined queries they ranked below.

use candle_core::{DType, Result};
use serde::{Deserialize, Serialize};

use crate::model::forward_options::ScoreRule;
use crate::model::mask_refine::RefinedMasks;
use crate::model::palette;
use crate::model::predictions::Predictions;

/// Photos a palette must pool before its coverage re-scores: one photo shows one side, and whether
/// its colours are in the mask depends on the pose more than on the SKU.
pub const MIN_COVERAGE_PHOTOS: usize = 2;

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
    /// Exponent on the refined mask's confidence, the mean probability of its covered cells
    /// ([`mask_confidence`]): a mask the head is unsure of marks a query whose pixels do not settle
    /// on one item. 0 (and absent before it): unused.
    #[serde(default)]
    pub confidence_power: f32,
}

impl Default for ColourRescoreConfig {
    /// Chosen on validation draws of unseen SKUs (docs/TRAINING.md, stages 11-12); the shipped
    /// checkpoint's operating point sets its own.
    fn default() -> Self {
        Self {
            chroma_radius: 0.04,
            power: 1.0,
            coverage_power: 2.0,
            confidence_power: 0.0,
        }
    }
}

impl ColourRescoreConfig {
    /// The largest factor re-scoring can apply (every cell and palette colour matched): a query
    /// scoring below `t / max_gain()` ends below `t`.
    pub fn max_gain(&self) -> f32 {
        (1.0 + FLOOR).powf(self.power)
            * (1.0 + FLOOR).powf(self.coverage_power.max(0.0))
            * (1.0 + FLOOR).powf(self.confidence_power.max(0.0))
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        let radius_ok = self.chroma_radius > 0.0 && self.chroma_radius <= 1.0;
        let power_ok = [self.power, self.coverage_power, self.confidence_power]
            .iter()
            .all(|p| (0.0..=8.0).contains(p));
        if !(radius_ok && power_ok) {
            return Err(format!(
                "colour_rescore: chroma_radius {} must be in (0, 1], power {}, coverage_power {} \
                 and confidence_power {} in [0, 8]",
                self.chroma_radius, self.power, self.coverage_power, self.confidence_power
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

/// Mean probability of the covered cells (logit >= 0), in [0.5, 1]; 0 for an empty mask.
pub fn mask_confidence(logits: &[f32]) -> f32 {
    let (mut covered, mut sum) = (0usize, 0f32);
    for &l in logits.iter().filter(|&&l| l >= 0.0) {
        covered += 1;
        sum += 1.0 / (1.0 + (-l).exp());
    }
    if covered == 0 {
        0.0
    } else {
        sum / covered as f32
    }
}

/// Share of the palette's colours (rows of 0..1 RGB) whose chromaticity lies within `radius` of a
/// covered cell's (logit >= 0; `cells_rgb` row-major RGB per cell); 0 for an empty mask or palette.
pub fn palette_coverage(cells_rgb: &[f32], logits: &[f32], palette: &[f32], radius: f32) -> f32 {
    let chroma = palette::chroma_rgb;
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
            covered.iter().any(|&c| palette::sq_dist3(c, q) < r2)
        })
        .count();
    found as f32 / colours as f32
}

/// Per item and refined query, what the re-scoring reads: the share of the mask on SKU colours and,
/// when the config uses it, the share of the palette found in the mask (NaN: not measured, a SKU
/// with fewer than [`MIN_COVERAGE_PHOTOS`] photos).
#[derive(Clone, Debug, PartialEq)]
pub struct ColourEvidence {
    pub share: Vec<Vec<f32>>,
    pub coverage: Option<Vec<Vec<f32>>>,
    /// [`mask_confidence`] per refined query, when the config uses it.
    pub confidence: Option<Vec<Vec<f32>>>,
}

/// [`ColourEvidence`] of the refined masks; `None` when the head compared no colours.
/// `palette_rows_per_photo`: rows one photo adds to a palette (`ColourMatch::palette_rows`).
pub fn colour_evidence(
    refined: &RefinedMasks,
    cfg: &ColourRescoreConfig,
    palette_rows_per_photo: usize,
) -> Result<Option<ColourEvidence>> {
    use rayon::prelude::*;
    let Some(cells) = &refined.colours else {
        return Ok(None);
    };
    let (b, t, g, _) = refined.logits.dims4()?;
    let cells_per_query = g * g;
    let l = refined
        .logits
        .detach()
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let query = |row: usize| row * cells_per_query..(row + 1) * cells_per_query;
    let within = |ti: usize| ti * cells_per_query..(ti + 1) * cells_per_query;
    let share: Vec<Vec<f32>> = (0..b)
        .map(|i| {
            (0..t)
                .map(|ti| {
                    let chroma = &cells.chroma_distance[i][within(ti)];
                    colour_share(&l[query(i * t + ti)], chroma, cfg.chroma_radius)
                })
                .collect()
        })
        .collect();
    let confidence = (cfg.confidence_power > 0.0).then(|| {
        (0..b)
            .map(|i| {
                (0..t)
                    .map(|ti| mask_confidence(&l[query(i * t + ti)]))
                    .collect()
            })
            .collect()
    });
    if cfg.coverage_power <= 0.0 {
        return Ok(Some(ColourEvidence {
            share,
            coverage: None,
            confidence,
        }));
    }
    let measured: Vec<bool> = cells
        .palettes
        .iter()
        .map(|p| p.len() / 3 / palette_rows_per_photo.max(1) >= MIN_COVERAGE_PHOTOS)
        .collect();
    // Queries in parallel: a palette colour absent from the mask is compared with every covered cell.
    let flat: Vec<f32> = (0..b * t)
        .into_par_iter()
        .map(|row| {
            let (i, ti) = (row / t, row % t);
            if !measured[i] {
                return f32::NAN;
            }
            let rgb = &cells.rgb[i][ti * cells_per_query * 3..(ti + 1) * cells_per_query * 3];
            palette_coverage(rgb, &l[query(row)], &cells.palettes[i], cfg.chroma_radius)
        })
        .collect();
    let coverage = flat.chunks(t.max(1)).take(b).map(<[f32]>::to_vec).collect();
    Ok(Some(ColourEvidence {
        share,
        coverage: Some(coverage),
        confidence,
    }))
}

/// Scores `[B][K]` re-scored in place; `query[i]`: item i's refined queries, in the order of the
/// evidence's rows.
pub fn rescore(
    scores: &mut [Vec<f32>],
    query: &[Vec<u32>],
    evidence: &ColourEvidence,
    cfg: &ColourRescoreConfig,
) {
    let coverage = evidence
        .coverage
        .as_ref()
        .filter(|_| cfg.coverage_power > 0.0);
    let confidence = evidence
        .confidence
        .as_ref()
        .filter(|_| cfg.confidence_power > 0.0);
    for (i, ((row, q), sh)) in scores
        .iter_mut()
        .zip(query)
        .zip(&evidence.share)
        .enumerate()
    {
        // Slots the head left unrefined (UNREFINED, past the row) have no factor.
        let factors: Vec<Option<f32>> = sh
            .iter()
            .zip(q)
            .enumerate()
            .map(|(t, (&v, &k))| {
                ((k as usize) < row.len()).then(|| {
                    let share = (v + FLOOR).powf(cfg.power);
                    let covered = coverage
                        .and_then(|v| v.get(i)?.get(t).copied())
                        .filter(|v| v.is_finite()) // NaN: not measured (one photo)
                        .map_or(1.0, |v| (v + FLOOR).powf(cfg.coverage_power));
                    let sure = confidence
                        .and_then(|v| v.get(i)?.get(t).copied())
                        .map_or(1.0, |v| (v + FLOOR).powf(cfg.confidence_power));
                    share * covered * sure
                })
            })
            .collect();
        let least = factors
            .iter()
            .flatten()
            .copied()
            .fold(f32::INFINITY, f32::min);
        if least == f32::INFINITY {
            // Nothing refined in this item: its scores stay as they are.
            continue;
        }
        let mut refined_here = vec![None; row.len()];
        for (&k, f) in q.iter().zip(&factors) {
            if let (Some(slot), Some(f)) = (refined_here.get_mut(k as usize), f) {
                *slot = Some(*f);
            }
        }
        for (s, f) in row.iter_mut().zip(refined_here) {
            *s *= f.unwrap_or(least);
        }
    }
}

/// `[B][K]` detection scores in [0, 1] of a forward pass: the rule's probability, re-scored by the
/// refined masks' colours when `colour_rescore` is set and the head compared colours.
pub fn scores(
    pred: &Predictions,
    rule: ScoreRule,
    colour_rescore: Option<&ColourRescoreConfig>,
    palette_rows_per_photo: usize,
) -> Result<Vec<Vec<f32>>> {
    let p = rule.probability(&pred.logits, pred.query_proposal_logits.as_ref())?;
    let mut s = p.to_dtype(DType::F32)?.to_vec2::<f32>()?;
    if let (Some(rc), Some(refined)) = (colour_rescore, &pred.refined) {
        if let Some(evidence) = colour_evidence(refined, rc, palette_rows_per_photo)? {
            rescore(&mut s, &refined.query.to_vec2::<u32>()?, &evidence, rc);
        }
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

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
    fn confidence_is_the_mean_probability_of_covered_cells() {
        // Covered: logits 0 (p 0.5) and ln 3 (p 0.75); the negative one is outside the mask.
        let c = mask_confidence(&[0.0, 3f32.ln(), -2.0]);
        assert!((c - 0.625).abs() < 1e-6, "{c}");
        assert_eq!(mask_confidence(&[-1.0; 3]), 0.0);
        // Checkpoints from before the field re-score as they did.
        let old: ColourRescoreConfig =
            serde_json::from_str(r#"{"chroma_radius": 0.04, "power": 0.5, "coverage_power": 1.0}"#)
                .unwrap();
        assert_eq!(old.confidence_power, 0.0);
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
    fn refined_queries_scale_by_their_share_the_rest_by_the_least() {
        // One item, K = 4 queries, queries 2 and 0 refined. Query 2: half its mask on SKU colours and a
        // quarter of the palette covered; query 0 all of both.
        let query = vec![vec![2u32, 0]];
        let evidence = ColourEvidence {
            share: vec![vec![0.5, 1.0]],
            coverage: Some(vec![vec![0.25, 1.0]]),
            confidence: Some(vec![vec![0.6, 0.9]]),
        };
        let cfg = ColourRescoreConfig {
            chroma_radius: 0.04,
            power: 1.0,
            coverage_power: 0.0,
            confidence_power: 0.0,
        };
        let rescored = |evidence: &ColourEvidence, cfg: &ColourRescoreConfig| {
            let mut s = vec![vec![0.8f32, 0.5, 0.9, 0.1]];
            rescore(&mut s, &query, evidence, cfg);
            s
        };
        let close = |got: &[Vec<f32>], want: [f32; 4]| {
            for (g, w) in got[0].iter().zip(want) {
                assert!((g - w).abs() < 1e-5, "{got:?} vs {want:?}");
            }
        };
        close(
            &rescored(&evidence, &cfg),
            [0.8 * 1.02, 0.5 * 0.52, 0.9 * 0.52, 0.1 * 0.52],
        );
        // Power 0: scores unchanged.
        assert_eq!(
            rescored(&evidence, &ColourRescoreConfig { power: 0.0, ..cfg }),
            vec![vec![0.8f32, 0.5, 0.9, 0.1]]
        );
        // With the coverage too: query 2's factor x 0.27, query 0's x 1.02; the unrefined follow the least.
        let with_coverage = ColourRescoreConfig {
            coverage_power: 1.0,
            ..cfg
        };
        let least = 0.52 * 0.27;
        close(
            &rescored(&evidence, &with_coverage),
            [0.8 * 1.02 * 1.02, 0.5 * least, 0.9 * least, 0.1 * least],
        );
        // With the masks' confidence: query 2's factor x 0.62, query 0's x 0.92.
        let with_confidence = ColourRescoreConfig {
            confidence_power: 1.0,
            ..cfg
        };
        let least = 0.52 * 0.62;
        close(
            &rescored(&evidence, &with_confidence),
            [0.8 * 1.02 * 0.92, 0.5 * least, 0.9 * least, 0.1 * least],
        );
        // Coverage not measured (NaN: a one-photo SKU): the share alone, as without coverage.
        let unmeasured = ColourEvidence {
            coverage: Some(vec![vec![f32::NAN, f32::NAN]]),
            ..evidence.clone()
        };
        close(
            &rescored(&unmeasured, &with_coverage),
            [0.8 * 1.02, 0.5 * 0.52, 0.9 * 0.52, 0.1 * 0.52],
        );
        // A slot left unrefined (the gate) has no factor: query 0 alone sets the least, and no slot
        // refined leaves the scores as they are.
        let gated = |query: Vec<Vec<u32>>| {
            let mut s = vec![vec![0.8f32, 0.5, 0.9, 0.1]];
            rescore(&mut s, &query, &evidence, &cfg);
            s
        };
        use crate::model::mask_refine::UNREFINED;
        close(
            &gated(vec![vec![UNREFINED, 0]]),
            [0.8 * 1.02, 0.5 * 1.02, 0.9 * 1.02, 0.1 * 1.02],
        );
        assert_eq!(
            gated(vec![vec![UNREFINED, UNREFINED]]),
            vec![vec![0.8f32, 0.5, 0.9, 0.1]]
        );
        // The most any factor can be, with both shares whole.
        let gain = with_coverage.max_gain();
        assert!((gain - 1.02f32 * 1.02).abs() < 1e-6, "{gain}");
    }

    #[test]
    fn bad_settings_are_refused() {
        for (chroma_radius, power, coverage_power, confidence_power) in [
            (0.0, 1.0, 0.0, 0.0),
            (f32::NAN, 1.0, 0.0, 0.0),
            (0.04, -1.0, 0.0, 0.0),
            (0.04, 100.0, 0.0, 0.0),
            (0.04, 1.0, f32::NAN, 0.0),
            (0.04, 1.0, 0.0, f32::NAN),
            (0.04, 1.0, 0.0, -2.0),
        ] {
            let cfg = ColourRescoreConfig {
                chroma_radius,
                power,
                coverage_power,
                confidence_power,
            };
            assert!(cfg.validate().is_err(), "{cfg:?}");
        }
        ColourRescoreConfig::default().validate().unwrap();
    }
}
