//! What a model's reward is: the rule ([`RewardRule`], stored in its config) that picks the
//! served `reward` from the two scores the model computes for every trajectory, the cosine
//! similarity of video and instruction and the success probability over the instruction and
//! its failure prompts.
use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// Which score a model serves as its reward. Both are computed for every trajectory and both
/// are returned beside the reward; the rule only decides which one planners and RL loops
/// optimise.
///
/// Chosen per model by measurement (README, issue 9): on the held-out episodes, the camera
/// sweep and the planner's candidate sets the success probability separated successes from
/// failures better than the similarity for most trained models, most of all away from the
/// training camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RewardRule {
    /// The cosine similarity of video and instruction features, in [-1, 1] (the paper's
    /// video-text score; manifests written before the rule was a setting).
    #[default]
    Similarity,
    /// The success probability: softmax over {instruction, failure prompts} at the model's
    /// temperature, the mass on the instruction, in [0, 1]. An instruction without a
    /// failure-prompt pool has no success probability; its reward is the similarity.
    SuccessProbability,
}

impl RewardRule {
    /// Every rule, in proto order.
    pub const ALL: [RewardRule; 2] = [RewardRule::Similarity, RewardRule::SuccessProbability];

    /// The command-line name (`similarity`, `success-probability`).
    pub fn name(self) -> &'static str {
        match self {
            RewardRule::Similarity => "similarity",
            RewardRule::SuccessProbability => "success-probability",
        }
    }

    /// True for the rule of manifests that do not name one (kept out of the manifest then,
    /// so their content hashes do not change).
    pub fn is_default(&self) -> bool {
        *self == RewardRule::default()
    }

    /// The reward of a trajectory with these scores.
    pub fn reward(self, similarity: f32, success_probability: Option<f32>) -> f32 {
        match (self, success_probability) {
            (RewardRule::SuccessProbability, Some(p)) => p,
            _ => similarity,
        }
    }
}

impl fmt::Display for RewardRule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A reward rule name that is not one of [`RewardRule::ALL`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown reward rule {0:?}; expected similarity or success-probability")]
pub struct UnknownRewardRule(pub String);

impl FromStr for RewardRule {
    type Err = UnknownRewardRule;

    /// Parses the command-line name; the manifest's snake_case spelling is accepted too.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let k = s.trim().to_ascii_lowercase().replace('_', "-");
        RewardRule::ALL
            .into_iter()
            .find(|r| r.name() == k)
            .ok_or_else(|| UnknownRewardRule(s.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rule_picks_its_score_and_falls_back_to_the_similarity() {
        use RewardRule::*;
        assert_eq!(Similarity.reward(0.3, Some(0.9)), 0.3);
        assert_eq!(SuccessProbability.reward(0.3, Some(0.9)), 0.9);
        assert_eq!(SuccessProbability.reward(0.3, None), 0.3);
        assert_eq!(Similarity.reward(0.3, None), 0.3);
    }

    #[test]
    fn names_parse_in_both_spellings_and_unknown_ones_are_named() {
        for r in RewardRule::ALL {
            assert_eq!(r.name().parse::<RewardRule>(), Ok(r));
            let snake = serde_json::to_string(&r).unwrap_or_default();
            assert_eq!(snake.trim_matches('"').parse::<RewardRule>(), Ok(r));
        }
        let e = "probability".parse::<RewardRule>().unwrap_err();
        assert!(e.to_string().contains("\"probability\""), "{e}");
    }
}
