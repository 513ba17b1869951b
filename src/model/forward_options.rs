//! What one forward pass is told besides its inputs: the run-time choices the network itself makes
//! (which encoder tokens become queries, which queries get a refined mask). They come from the
//! checkpoint's operating point (`inference::config`), not from its architecture.

use candle_core::{Result, Tensor};
use serde::{Deserialize, Serialize};

/// How a query's detection probability is formed from the heads.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
#[value(rename_all = "snake_case")]
pub enum ScoreRule {
    /// The final decoder layer's class probability.
    Class,
    /// Geometric mean of that and the probability of the encoder proposal the query started from
    /// (two-stage models; others fall back to `Class`): the dense proposal head learns "this token is
    /// on the target SKU" far sooner than the set-matched class head (docs/TRAINING.md, stage 5).
    #[default]
    ClassProposalMean,
}

impl ScoreRule {
    /// `[B, K]` probabilities in [0, 1] from the class logits and, for two-stage models, the proposal
    /// logit of the token each query started from.
    pub fn probability(
        self,
        logits: &Tensor,
        query_proposal_logits: Option<&Tensor>,
    ) -> Result<Tensor> {
        let p = candle_nn::ops::sigmoid(logits)?;
        match (query_proposal_logits, self) {
            (Some(l), ScoreRule::ClassProposalMean) => (p * candle_nn::ops::sigmoid(l)?)?.sqrt(),
            _ => Ok(p),
        }
    }
}

#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct ForwardOptions {
    /// Ranks the queries whose masks the refinement head refines.
    pub score: ScoreRule,
    /// Two-stage selection skips a token whose proposal box overlaps a chosen one by more than this IoU
    /// (`ProposalHead::select`); 1 keeps plain top-K.
    pub selection_nms: f32,
    /// Queries per item the refinement head refines, best first (0: none, DCT masks only).
    pub refine_top: usize,
    /// Of those, the ones scoring below this keep their DCT mask (`RefineInput::min_score`): set by
    /// a caller that drops them anyway. 0: all are refined.
    #[serde(default)]
    pub refine_min_score: f32,
}

impl Default for ForwardOptions {
    /// What checkpoints without an operating point were run with: plain top-K, ten refined masks.
    fn default() -> Self {
        Self {
            score: ScoreRule::ClassProposalMean,
            selection_nms: 1.0,
            refine_top: 10,
            refine_min_score: 0.0,
        }
    }
}
