//! The task as plain data: the sub-processes, the branches the chain takes after the
//! move (one per flow-control strategy), and per sub-process its state and action
//! dimensions, bounds and which output components its model learns.
//!
//! ```text
//!                                        ┌─ flow control: tipping ──────┐
//! x0 ─grasp(a0)─► x1 ─move(a1)─► x2 ─────┤                              ├─► x3 ─flow to amounts─► x4
//!                                        └─ flow control: shaking(a2) ──┘
//! ```
//!
//! Each sub-process has a model of its own, numbered by [`SubProcess::id`]: the tipping
//! branch's four are 0–3 (the line the task had before it branched, so its data and
//! models keep their numbers), shaking is 4. Both branches end in the one
//! flow-to-amounts model (3), trained on the samples of both.

use crate::bounds::ActionBounds;
use crate::features::FeatureSet;
use crate::strategy::Strategy;
use crate::{NUM_STATES, NUM_SUBPROCESSES};
use serde::{Deserialize, Serialize};

/// The sub-processes of the pouring behaviour, in id order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum SubProcess {
    /// Grasp the source cup at height `a0` and lift it.
    Grasp,
    /// Move the lip to the pouring point `a1`, approaching from above.
    MoveToPour,
    /// Flow control by tipping: tip until flow starts, hold, tip more, stop, rotate back.
    FlowControl,
    /// Let the material settle into amounts.
    FlowToAmounts,
    /// Flow control by shaking: tilt to the shaking angle, shake along the cup's axis
    /// with amplitude and frequency `a2`, stop, rotate back.
    Shake,
}

impl SubProcess {
    /// All sub-processes in id order.
    pub const ALL: [SubProcess; 5] = [
        SubProcess::Grasp,
        SubProcess::MoveToPour,
        SubProcess::FlowControl,
        SubProcess::FlowToAmounts,
        SubProcess::Shake,
    ];

    /// Short name.
    pub fn name(self) -> &'static str {
        match self {
            SubProcess::Grasp => "grasp",
            SubProcess::MoveToPour => "move_to_pour",
            SubProcess::FlowControl => "flow_control",
            SubProcess::FlowToAmounts => "flow_to_amounts",
            SubProcess::Shake => "shake",
        }
    }

    /// The sub-process's id: the number of its model, of its transitions' stage on the
    /// bus and in the transitions log (0–3 the tipping branch in order, 4 shaking).
    pub fn index(self) -> usize {
        self as usize
    }

    /// The index of its input stage state (`x_n`): its position in its branch.
    pub fn position(self) -> usize {
        match self {
            SubProcess::Shake => 2,
            s => s as usize,
        }
    }

    /// The flow-control strategy it is, if it is one.
    pub fn strategy(self) -> Option<Strategy> {
        match self {
            SubProcess::FlowControl => Some(Strategy::Tip),
            SubProcess::Shake => Some(Strategy::Shake),
            _ => None,
        }
    }
}

impl Strategy {
    /// The sub-processes of the strategy's branch, in chain order.
    pub fn chain(self) -> [SubProcess; NUM_SUBPROCESSES] {
        let flow = match self {
            Strategy::Tip => SubProcess::FlowControl,
            Strategy::Shake => SubProcess::Shake,
        };
        [
            SubProcess::Grasp,
            SubProcess::MoveToPour,
            flow,
            SubProcess::FlowToAmounts,
        ]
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

/// The whole task as plain data: stage dims, the sub-processes with their actions and
/// bounds, the strategies it branches into (no planner types).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChainSpec {
    /// Feature set the dims belong to.
    pub feature_set: FeatureSet,
    /// Dimensions of `x0..x4`.
    pub state_dims: Vec<usize>,
    /// The sub-processes by id: the tipping branch's four, and shaking when the task has
    /// it (see [`chain_spec_with`]).
    pub stages: Vec<StageSpec>,
    /// The flow-control strategies the task may take, tipping first when it has it.
    pub strategies: Vec<Strategy>,
    /// Index of the stage state that carries the end reward (`x4`).
    pub reward_stage: usize,
}

impl ChainSpec {
    /// Ids of the sub-processes that take an action (0 and 1; 4 with shaking).
    pub fn decision_stages(&self) -> Vec<usize> {
        (0..self.stages.len())
            .filter(|&i| self.stages[i].action_dim > 0)
            .collect()
    }

    /// The ids of the sub-processes of `strategy`'s branch, in chain order; `None` when
    /// the task does not have the strategy.
    pub fn branch(&self, strategy: Strategy) -> Option<[usize; NUM_SUBPROCESSES]> {
        self.strategies
            .contains(&strategy)
            .then(|| strategy.chain().map(SubProcess::index))
            .filter(|ids| ids.iter().all(|&id| id < self.stages.len()))
    }
}

/// Describes the tipping-only chain for `set` with the given action bounds.
pub fn chain_spec(set: FeatureSet, bounds: &ActionBounds) -> ChainSpec {
    chain_spec_with(set, bounds, &[Strategy::Tip])
}

/// Describes the task for `set` with the given bounds and flow-control strategies: the
/// tipping branch's four sub-processes (ids 0–3; the flow-control one unused in a
/// shaking-only task), and shaking (id 4) when `strategies` has it.
pub fn chain_spec_with(
    set: FeatureSet,
    bounds: &ActionBounds,
    strategies: &[Strategy],
) -> ChainSpec {
    let dims = set.dims();
    let with_shake = strategies.contains(&Strategy::Shake);
    let stages = SubProcess::ALL
        .iter()
        .filter(|&&sub| sub != SubProcess::Shake || with_shake)
        .map(|&sub| {
            let n = sub.position();
            let (lo, hi) = bounds.of(sub);
            let names: Vec<String> = match sub {
                SubProcess::Grasp => vec!["grasp_ratio".into()],
                SubProcess::MoveToPour => vec!["pour_x".into(), "pour_z".into()],
                SubProcess::Shake => Strategy::Shake
                    .action_names()
                    .iter()
                    .map(|&n| n.into())
                    .collect(),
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
    let mut strategies: Vec<Strategy> = Strategy::ALL
        .into_iter()
        .filter(|s| strategies.contains(s))
        .collect();
    if strategies.is_empty() {
        strategies.push(Strategy::Tip);
    }
    ChainSpec {
        feature_set: set,
        state_dims: dims.to_vec(),
        stages,
        strategies,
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
            assert_eq!(c.branch(Strategy::Tip), Some([0, 1, 2, 3]));
            assert_eq!(c.branch(Strategy::Shake), None);
            // With shaking: a fifth sub-process from x2 to x3 with two actions, the
            // same carried and learned components as tipping's.
            let both = chain_spec_with(set, &ActionBounds::default(), &Strategy::ALL);
            assert_eq!(both.stages.len(), 5);
            assert_eq!(both.stages[..4], c.stages[..]);
            let shake = &both.stages[4];
            assert_eq!(shake.name, "shake");
            assert_eq!(
                (shake.input_dim, shake.output_dim),
                (c.state_dims[2], c.state_dims[3])
            );
            assert_eq!(shake.action_dim, 2);
            assert_eq!(shake.action_names, ["shake_amplitude", "shake_frequency"]);
            assert_eq!(
                (&shake.carried, &shake.learned),
                (&c.stages[2].carried, &c.stages[2].learned)
            );
            assert_eq!(both.branch(Strategy::Shake), Some([0, 1, 4, 3]));
            assert_eq!(both.decision_stages(), vec![0, 1, 4]);
            assert_eq!(both.strategies, Strategy::ALL);
            let shake_only = chain_spec_with(set, &ActionBounds::default(), &[Strategy::Shake]);
            assert_eq!(shake_only.branch(Strategy::Tip), None);
            assert_eq!(shake_only.branch(Strategy::Shake), Some([0, 1, 4, 3]));
        }
        for sub in SubProcess::ALL {
            let on_its_branch = sub
                .strategy()
                .map_or(Strategy::Tip, |s| s)
                .chain()
                .iter()
                .position(|&s| s == sub);
            assert_eq!(on_its_branch, Some(sub.position()), "{sub:?}");
        }
        let c = chain_spec(FeatureSet::Compact, &ActionBounds::default());
        assert_eq!(c.stages[3].learned_part(&[0.4, 0.1]), vec![0.4, 0.1]);
        assert_eq!(c.stages[0].model_dims(), (11, 1));
    }
}
