//! The chain as plain data: the four sub-processes, and per sub-process its state and
//! action dimensions, bounds and which output components its model learns.

use crate::bounds::ActionBounds;
use crate::features::FeatureSet;
use crate::{NUM_STATES, NUM_SUBPROCESSES};
use serde::{Deserialize, Serialize};

/// The four sub-processes of the pouring behaviour, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum SubProcess {
    /// Grasp the source cup at height `a0` and lift it.
    Grasp,
    /// Move the lip to the pouring point `a1`, approaching from above.
    MoveToPour,
    /// Tip until flow starts, hold, tip more, stop, rotate back.
    FlowControl,
    /// Let the material settle into amounts.
    FlowToAmounts,
}

impl SubProcess {
    /// All sub-processes in chain order.
    pub const ALL: [SubProcess; NUM_SUBPROCESSES] = [
        SubProcess::Grasp,
        SubProcess::MoveToPour,
        SubProcess::FlowControl,
        SubProcess::FlowToAmounts,
    ];

    /// Short name.
    pub fn name(self) -> &'static str {
        match self {
            SubProcess::Grasp => "grasp",
            SubProcess::MoveToPour => "move_to_pour",
            SubProcess::FlowControl => "flow_control",
            SubProcess::FlowToAmounts => "flow_to_amounts",
        }
    }

    /// Index in the chain (the input stage state index).
    pub fn index(self) -> usize {
        self as usize
    }
}

/// One transition of the chain, as a planner sees it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageSpec {
    /// Sub-process name.
    pub name: String,
    /// Input state dimension (`x_n`).
    pub input_dim: usize,
    /// Action dimension (0 = no action).
    pub action_dim: usize,
    /// Action names.
    pub action_names: Vec<String>,
    /// Action lower bounds.
    pub action_lower: Vec<f64>,
    /// Action upper bounds.
    pub action_upper: Vec<f64>,
    /// Output state dimension (`x_{n+1}`).
    pub output_dim: usize,
    /// Components of `x_{n+1}` that are copies of components of `x_n`, as (output
    /// index, input index) pairs ([`FeatureSet::carried`]).
    pub carried: Vec<(usize, usize)>,
    /// Components of `x_{n+1}` the stage's model predicts, in order: the model maps
    /// `[x_n; a_n]` to `x_{n+1}[learned]`.
    pub learned: Vec<usize>,
}

impl StageSpec {
    /// Input and output dimensions of the stage's model: `([x_n; a_n], x_{n+1}[learned])`.
    pub fn model_dims(&self) -> (usize, usize) {
        (self.input_dim + self.action_dim, self.learned.len())
    }

    /// The components of `y` (an `x_{n+1}`) the model learns.
    pub fn learned_part(&self, y: &[f64]) -> Vec<f64> {
        self.learned
            .iter()
            .map(|&j| y.get(j).copied().unwrap_or(f64::NAN))
            .collect()
    }
}

/// The whole chain as plain data: stage dims, actions, bounds (no planner types).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChainSpec {
    /// Feature set the dims belong to.
    pub feature_set: FeatureSet,
    /// Dimensions of `x0..x4`.
    pub state_dims: Vec<usize>,
    /// The four sub-processes.
    pub stages: Vec<StageSpec>,
    /// Index of the stage state that carries the end reward (`x4`).
    pub reward_stage: usize,
}

impl ChainSpec {
    /// Indices of the sub-processes that take an action.
    pub fn decision_stages(&self) -> Vec<usize> {
        (0..self.stages.len())
            .filter(|&i| self.stages[i].action_dim > 0)
            .collect()
    }
}

/// Describes the chain for `set` with the given action bounds.
pub fn chain_spec(set: FeatureSet, bounds: &ActionBounds) -> ChainSpec {
    let dims = set.dims();
    let stages = SubProcess::ALL
        .iter()
        .map(|&sub| {
            let n = sub.index();
            let (lo, hi) = bounds.of(sub);
            let names: Vec<String> = match sub {
                SubProcess::Grasp => vec!["grasp_ratio".into()],
                SubProcess::MoveToPour => vec!["pour_x".into(), "pour_z".into()],
                _ => vec![],
            };
            StageSpec {
                name: sub.name().into(),
                input_dim: dims[n],
                action_dim: lo.len(),
                action_names: names,
                action_lower: lo,
                action_upper: hi,
                output_dim: dims[n + 1],
                // Stages 0..4 are in the layout table, so these cannot fail.
                carried: set.carried(n).unwrap_or_default(),
                learned: set
                    .learned(n)
                    .unwrap_or_else(|_| (0..dims[n + 1]).collect()),
            }
        })
        .collect();
    ChainSpec {
        feature_set: set,
        state_dims: dims.to_vec(),
        stages,
        reward_stage: NUM_STATES - 1,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chain_spec_matches_dims() {
        for set in FeatureSet::ALL {
            let c = chain_spec(set, &ActionBounds::default());
            assert_eq!(c.stages.len(), NUM_SUBPROCESSES);
            for (i, s) in c.stages.iter().enumerate() {
                assert_eq!(s.input_dim, c.state_dims[i]);
                assert_eq!(s.output_dim, c.state_dims[i + 1]);
                assert_eq!(s.action_lower.len(), s.action_dim);
                assert_eq!(s.action_names.len(), s.action_dim);
                assert_eq!(s.carried.len() + s.learned.len(), s.output_dim);
                assert_eq!(
                    s.model_dims(),
                    (s.input_dim + s.action_dim, s.learned.len())
                );
                assert!(
                    s.action_lower
                        .iter()
                        .zip(&s.action_upper)
                        .all(|(l, h)| l < h)
                );
            }
            assert_eq!(c.decision_stages(), vec![0, 1]);
            assert_eq!(c.stages[1].action_dim, 2);
        }
        let c = chain_spec(FeatureSet::Compact, &ActionBounds::default());
        assert_eq!(c.stages[3].learned_part(&[0.4, 0.1]), vec![0.4, 0.1]);
        assert_eq!(c.stages[0].model_dims(), (11, 1));
    }
}
