//! What one forward pass computes, per batch item: the final decoder layer's heads, every earlier
//! layer's (auxiliary losses), the dense proposals and the refined masks. Scores are not here: turning
//! these into detection scores is `inference::scoring`'s job.

use candle_core::{Result, Tensor};

use crate::model::heads::LayerOutput;
use crate::model::mask_refine::RefinedMasks;
use crate::model::proposals::ProposalOutput;

#[derive(Clone, Debug)]
pub struct Predictions {
    /// `[B, K]` class logits.
    pub logits: Tensor,
    /// `[B, K, 4]` `(cx, cy, w, h)` in [0, 1] of the canvas.
    pub boxes: Tensor,
    /// `[B, K, M]` mask coefficient vectors.
    pub masks: Tensor,
    pub aux: Vec<LayerOutput>,
    /// Dense encoder proposals (two-stage models), for their loss.
    pub proposals: Option<ProposalOutput>,
    /// `[B, K]` proposal logit of the token each query started from (two-stage models).
    pub query_proposal_logits: Option<Tensor>,
    /// Refined masks of the top-ranked queries (models with a refinement head, when asked to refine).
    pub refined: Option<RefinedMasks>,
}

impl Predictions {
    /// Item-wise concatenation of passes over consecutive items (optional parts: kept when every
    /// part has them).
    pub fn cat(parts: &[&Predictions]) -> Result<Predictions> {
        let cat = |f: fn(&Predictions) -> &Tensor| -> Result<Tensor> {
            Tensor::cat(&parts.iter().map(|p| f(p)).collect::<Vec<_>>(), 0)
        };
        let layers = parts.iter().map(|p| p.aux.len()).min().unwrap_or(0);
        let aux = (0..layers)
            .map(|l| LayerOutput::cat(&parts.iter().map(|p| &p.aux[l]).collect::<Vec<_>>()))
            .collect::<Result<_>>()?;
        let all = |f: fn(&Predictions) -> Option<&Tensor>| -> Option<Vec<&Tensor>> {
            parts.iter().map(|p| f(p)).collect()
        };
        let proposals: Option<Vec<&ProposalOutput>> =
            parts.iter().map(|p| p.proposals.as_ref()).collect();
        let refined: Option<Vec<&RefinedMasks>> =
            parts.iter().map(|p| p.refined.as_ref()).collect();
        Ok(Predictions {
            logits: cat(|p| &p.logits)?,
            boxes: cat(|p| &p.boxes)?,
            masks: cat(|p| &p.masks)?,
            aux,
            proposals: proposals.map(|p| ProposalOutput::cat(&p)).transpose()?,
            query_proposal_logits: all(|p| p.query_proposal_logits.as_ref())
                .map(|v| Tensor::cat(&v, 0))
                .transpose()?,
            refined: refined.map(|r| RefinedMasks::cat(&r)).transpose()?,
        })
    }

    /// The items at `index` (`[n]` u32), in that order.
    pub fn gather(&self, index: &Tensor) -> Result<Predictions> {
        Ok(Predictions {
            logits: self.logits.index_select(index, 0)?,
            boxes: self.boxes.index_select(index, 0)?,
            masks: self.masks.index_select(index, 0)?,
            aux: self
                .aux
                .iter()
                .map(|a| a.gather(index))
                .collect::<Result<_>>()?,
            proposals: self
                .proposals
                .as_ref()
                .map(|p| p.gather(index))
                .transpose()?,
            query_proposal_logits: self
                .query_proposal_logits
                .as_ref()
                .map(|t| t.index_select(index, 0))
                .transpose()?,
            refined: self.refined.as_ref().map(|r| r.gather(index)).transpose()?,
        })
    }
}
