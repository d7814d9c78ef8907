//! The pouring task as a hierarchical (sub-task level) dynamic system.
//!
//! Five stage states `x0..x4` are linked by four sub-processes:
//!
//! | sub-process            | input  | action                    | output |
//! |------------------------|--------|---------------------------|--------|
//! | grasp                  | `x0`   | `a0` grasp height ratio   | `x1`   |
//! | move to pouring point  | `x1`   | `a1` lip point (x, z)     | `x2`   |
//! | flow control           | `x2`   | —                         | `x3`   |
//! | flow to amounts        | `x3`   | —                         | `x4`   |
//!
//! The crate is pure: no physics, no IPC, no files. The simulator and the hardware
//! bridge both fill a [`RawObservation`] and call [`features`]; the planner reads the
//! chain from [`chain_spec`] and the end reward from [`reward`].
//!
//! Units: metres, fractions of the material, seconds for the collision magnitude (how
//! long the cup or the fingers touched the receiver during the move).
//!
//! **What each state must carry.** A model of the chain can only learn an effect of
//! an action if it shows in the next state. The flow-control controller holds the lip
//! at the pouring point, so where the stream lands depends on the lip position and on
//! the grasp height at its extremes: a grasp high enough that the front finger stands
//! above the rim (a0 ≳ 0.8) puts the finger in the stream, which it pushes out by
//! 1–2 cm; the lowest grasps land it about 5 mm closer. So
//! the compact `x2` carries the grasp height too.
//!
//! **No collision in the compact `x2`.** The paper's `x2` has a collision magnitude;
//! here it is how long the cup or the fingers touched the receiver during the guarded
//! descent, which stops at the first touch: 0, 1 or 2 physics steps, so a flag of "the
//! cup came down on the rim". What that touch does to the pour already shows in the
//! state: the guard lifts the cup (the achieved `lip_z`), a push moves the receiver
//! (`rcv_dx`, `rcv_dy`). As an input of the flow model it only adds a correlate (a cup
//! whose lip is outside the rim does not touch it, so every miss comes with 0) that a
//! learned model leans on; the planner then gets the touch's predicted ±1 step through
//! that steep dependence, and predicts 0.27 ± 0.26 for a pouring point that poured 0.50
//! thirty times. So the compact set is (2, 3, 5, 4, 2) — the paper's dimensions, with
//! the grasp height in the collision's place — and `compact_collision`
//! (2, 3, 6, 4, 2) keeps the collision for comparison. The observation still carries
//! it (logs, the robot protocol).
//!
//! **Spill scaling.** The state `x4 = (a_pour, s)` carries the spill as
//! `s = SPILL_SCALE · spilled_fraction` with [`SPILL_SCALE`] = 10, so the reward
//! `R = −100 (a_trg − a_pour)² − s²` costs exactly 1 for missing the target by 0.1
//! and 1 for spilling 10 % of the material.

#![warn(missing_docs)]

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Number of stage states `x0..x4`.
pub const NUM_STATES: usize = 5;
/// Number of sub-processes (state transitions).
pub const NUM_SUBPROCESSES: usize = 4;
/// Scale from spilled fraction to the spill feature: `s = SPILL_SCALE · spilled_fraction`.
pub const SPILL_SCALE: f64 = 10.0;
/// Weight of the squared target error in the reward.
pub const TARGET_WEIGHT: f64 = 100.0;
/// Default target amount (fraction of the material).
pub const DEFAULT_TARGET: f64 = 0.5;

/// From episode `from_episode` on, the reward's target amount is `target` (a run can
/// change what it asks for without relearning its models).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TargetChange {
    /// First episode with the new target.
    pub from_episode: u64,
    /// Target amount (fraction of the material).
    pub target: f64,
}

/// The target of episode `episode`: that of the last change at or before it, else
/// `initial`.
pub fn target_at(initial: f64, changes: &[TargetChange], episode: u64) -> f64 {
    changes
        .iter()
        .filter(|c| c.from_episode <= episode)
        .max_by_key(|c| c.from_episode)
        .map_or(initial, |c| c.target)
}

/// Checks target changes: each target a fraction in [0, 1], episodes strictly
/// increasing. The error names the first bad change.
pub fn validate_target_changes(changes: &[TargetChange]) -> Result<(), String> {
    for (i, c) in changes.iter().enumerate() {
        if !(c.target.is_finite() && (0.0..=1.0).contains(&c.target)) {
            return Err(format!(
                "target_changes[{i}]: target {} is not a fraction in [0, 1]",
                c.target
            ));
        }
        if i > 0 && c.from_episode <= changes[i - 1].from_episode {
            return Err(format!(
                "target_changes[{i}]: from_episode {} does not come after {}",
                c.from_episode,
                changes[i - 1].from_episode
            ));
        }
    }
    Ok(())
}

/// Errors of the task crate.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TaskError {
    /// A stage index outside `0..NUM_STATES`.
    #[error("stage index {0} out of range (0..{NUM_STATES})")]
    StageOutOfRange(usize),
    /// A raw observation or computed feature is NaN or infinite.
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
    /// A vector has the wrong length.
    #[error("{what}: expected length {expected}, got {got}")]
    Dim {
        /// What was checked.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// An unknown feature-set name.
    #[error(
        "unknown feature set {0:?} (expected \"compact\", \"compact_collision\" or \"redundant\")"
    )]
    UnknownFeatureSet(String),
    /// A bound pair that is not finite with lo < hi, or a grasp range outside [0, 1].
    #[error("bounds.{name} = [{lo}, {hi}]: {why}")]
    BadBounds {
        /// Which bound (`grasp`, `pour_x`, `pour_z`).
        name: &'static str,
        /// Lower bound given.
        lo: f64,
        /// Upper bound given.
        hi: f64,
        /// What is wrong.
        why: &'static str,
    },
    /// An action outside its bounds.
    #[error("action {index} of stage {stage} is {value}, outside [{lo}, {hi}]")]
    OutOfBounds {
        /// Sub-process index.
        stage: usize,
        /// Component index.
        index: usize,
        /// Value given.
        value: f64,
        /// Lower bound.
        lo: f64,
        /// Upper bound.
        hi: f64,
    },
}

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

/// Which state features describe the stage states.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FeatureSet {
    /// The paper's states, dimensions (2, 3, 5, 4, 2): x2 is the receiver displacement,
    /// the lip position and the grasp height, which matters because a high grasp puts
    /// the front finger into the stream (see the module docs, also for why x2 has no
    /// collision magnitude).
    #[default]
    Compact,
    /// The compact states with the collision magnitude in x2, as the paper has it:
    /// (2, 3, 6, 4, 2).
    CompactCollision,
    /// Receiver as four rim corners: (12, 13, 16, 4, 2).
    Redundant,
}

impl FeatureSet {
    /// Every feature set.
    pub const ALL: [FeatureSet; 3] = [
        FeatureSet::Compact,
        FeatureSet::CompactCollision,
        FeatureSet::Redundant,
    ];

    /// Dimension of each stage state `x0..x4`.
    pub fn dims(self) -> [usize; NUM_STATES] {
        match self {
            FeatureSet::Compact => [2, 3, 5, 4, 2],
            FeatureSet::CompactCollision => [2, 3, 6, 4, 2],
            FeatureSet::Redundant => [12, 13, 16, 4, 2],
        }
    }

    /// Name as used in configs.
    pub fn name(self) -> &'static str {
        match self {
            FeatureSet::Compact => "compact",
            FeatureSet::CompactCollision => "compact_collision",
            FeatureSet::Redundant => "redundant",
        }
    }

    /// Names of the components of stage state `stage`.
    pub fn feature_names(self, stage: usize) -> Result<Vec<String>, TaskError> {
        Ok(self.layout(stage)?.into_iter().map(Feature::name).collect())
    }

    /// The raw observation fields (as [`RawObservation`] and the robot protocol name
    /// them) that the features of stage `stage` read, in the order they first appear.
    pub fn raw_fields(self, stage: usize) -> Result<Vec<&'static str>, TaskError> {
        let mut v: Vec<&'static str> = Vec::new();
        for f in self.layout(stage)? {
            if !v.contains(&f.raw_field()) {
                v.push(f.raw_field());
            }
        }
        Ok(v)
    }

    /// The components of stage state `stage`, in order: the one table that
    /// [`features`], [`feature_names`](Self::feature_names) and
    /// [`raw_fields`](Self::raw_fields) read.
    fn layout(self, stage: usize) -> Result<Vec<Feature>, TaskError> {
        use Feature::*;
        let corners = (0..4).flat_map(|i| (0..3).map(move |c| Corner(i, c)));
        let compact = matches!(self, FeatureSet::Compact | FeatureSet::CompactCollision);
        Ok(match (self, stage) {
            (_, 0) if compact => vec![ReceiverCenter(0), ReceiverCenter(1)],
            (_, 1) if compact => vec![ReceiverCenter(0), ReceiverCenter(1), GraspHeight],
            (FeatureSet::Compact, 2) => {
                vec![
                    Displacement(0),
                    Displacement(1),
                    Lip(0),
                    Lip(2),
                    GraspHeight,
                ]
            }
            (FeatureSet::CompactCollision, 2) => vec![
                Displacement(0),
                Displacement(1),
                Collision,
                Lip(0),
                Lip(2),
                GraspHeight,
            ],
            (FeatureSet::Redundant, 0) => corners.collect(),
            (FeatureSet::Redundant, 1) => corners.chain([GraspHeight]).collect(),
            (FeatureSet::Redundant, 2) => corners
                .chain([GraspHeight, Lip(0), Lip(1), Lip(2)])
                .collect(),
            (_, 3) => vec![LeftSource, FlowCenter(0), FlowCenter(1), FlowSpread],
            (_, 4) => vec![Poured, Spill],
            (_, n) => return Err(TaskError::StageOutOfRange(n)),
        })
    }
}

/// One component of a stage state: the raw observation value it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Feature {
    /// Receiver rim centre, x (0) or y (1).
    ReceiverCenter(usize),
    /// Rim corner `i`, coordinate `c` (x, y, z).
    Corner(usize, usize),
    GraspHeight,
    /// Receiver displacement, x (0) or y (1).
    Displacement(usize),
    Collision,
    /// Lip coordinate (x, y, z).
    Lip(usize),
    LeftSource,
    /// Flow centre, x (0) or y (1).
    FlowCenter(usize),
    FlowSpread,
    Poured,
    /// The spilled fraction times [`SPILL_SCALE`].
    Spill,
}

impl Feature {
    const AXES: [&'static str; 3] = ["x", "y", "z"];

    fn name(self) -> String {
        match self {
            Feature::ReceiverCenter(c) => format!("rcv_{}", Self::AXES[c]),
            Feature::Corner(i, c) => format!("corner{i}_{}", Self::AXES[c]),
            Feature::GraspHeight => "grasp_h".into(),
            Feature::Displacement(c) => format!("rcv_d{}", Self::AXES[c]),
            Feature::Collision => "collision".into(),
            Feature::Lip(c) => format!("lip_{}", Self::AXES[c]),
            Feature::LeftSource => "left_source".into(),
            Feature::FlowCenter(c) => format!("flow_c{}", Self::AXES[c]),
            Feature::FlowSpread => "flow_spread".into(),
            Feature::Poured => "poured".into(),
            Feature::Spill => "spill".into(),
        }
    }

    fn raw_field(self) -> &'static str {
        match self {
            Feature::ReceiverCenter(_) => "receiver_center",
            Feature::Corner(..) => "receiver_corners",
            Feature::GraspHeight => "grasp_height",
            Feature::Displacement(_) => "receiver_displacement",
            Feature::Collision => "collision",
            Feature::Lip(_) => "lip",
            Feature::LeftSource | Feature::FlowCenter(_) | Feature::FlowSpread => "flow",
            Feature::Poured => "poured",
            Feature::Spill => "spilled",
        }
    }

    fn value(self, o: &RawObservation) -> f64 {
        match self {
            Feature::ReceiverCenter(c) => o.receiver_center[c],
            Feature::Corner(i, c) => o.receiver_corners[i][c],
            Feature::GraspHeight => o.grasp_height,
            Feature::Displacement(c) => o.receiver_displacement[c],
            Feature::Collision => o.collision,
            Feature::Lip(c) => o.lip[c],
            Feature::LeftSource => o.flow.left_source,
            Feature::FlowCenter(c) => o.flow.center[c],
            Feature::FlowSpread => o.flow.spread,
            Feature::Poured => o.poured,
            Feature::Spill => SPILL_SCALE * o.spilled,
        }
    }
}

impl fmt::Display for FeatureSet {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for FeatureSet {
    type Err = TaskError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "compact" => Ok(FeatureSet::Compact),
            "compact_collision" => Ok(FeatureSet::CompactCollision),
            "redundant" => Ok(FeatureSet::Redundant),
            _ => Err(TaskError::UnknownFeatureSet(s.to_string())),
        }
    }
}

/// Box bounds of the actions of all decision stages.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActionBounds {
    /// Grasp height ratio `a0` on the source cup (0 = lowest grasp, 1 = highest);
    /// default [0, 1].
    pub grasp: [f64; 2],
    /// Lip x relative to the receiver centre, m (positive = away from the source);
    /// default [-0.15, 0.15].
    pub pour_x: [f64; 2],
    /// Lip z above the receiver rim, m; default [0.0, 0.16].
    pub pour_z: [f64; 2],
}

impl Default for ActionBounds {
    fn default() -> Self {
        Self {
            grasp: [0.0, 1.0],
            pour_x: [-0.15, 0.15],
            pour_z: [0.0, 0.16],
        }
    }
}

impl ActionBounds {
    /// Checks that every pair is finite with lo < hi and the grasp range lies in [0, 1].
    pub fn validate(&self) -> Result<(), TaskError> {
        for (name, [lo, hi]) in [
            ("grasp", self.grasp),
            ("pour_x", self.pour_x),
            ("pour_z", self.pour_z),
        ] {
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(TaskError::BadBounds {
                    name,
                    lo,
                    hi,
                    why: "must be finite with lo < hi",
                });
            }
        }
        if self.grasp[0] < 0.0 || self.grasp[1] > 1.0 {
            return Err(TaskError::BadBounds {
                name: "grasp",
                lo: self.grasp[0],
                hi: self.grasp[1],
                why: "must lie within [0, 1]",
            });
        }
        Ok(())
    }

    /// Lower and upper bound vectors of the action of `sub` (empty for no action).
    pub fn of(&self, sub: SubProcess) -> (Vec<f64>, Vec<f64>) {
        match sub {
            SubProcess::Grasp => (vec![self.grasp[0]], vec![self.grasp[1]]),
            SubProcess::MoveToPour => (
                vec![self.pour_x[0], self.pour_z[0]],
                vec![self.pour_x[1], self.pour_z[1]],
            ),
            SubProcess::FlowControl | SubProcess::FlowToAmounts => (vec![], vec![]),
        }
    }

    /// Checks that `a` has the right length, is finite and lies in the bounds of `sub`.
    pub fn check(&self, sub: SubProcess, a: &[f64]) -> Result<(), TaskError> {
        let (lo, hi) = self.of(sub);
        if a.len() != lo.len() {
            return Err(TaskError::Dim {
                what: "action",
                expected: lo.len(),
                got: a.len(),
            });
        }
        for (i, ((&v, &l), &h)) in a.iter().zip(&lo).zip(&hi).enumerate() {
            if !v.is_finite() {
                return Err(TaskError::NonFinite("action"));
            }
            if v < l || v > h {
                return Err(TaskError::OutOfBounds {
                    stage: sub.index(),
                    index: i,
                    value: v,
                    lo: l,
                    hi: h,
                });
            }
        }
        Ok(())
    }

    /// Clamps `a` into the bounds of `sub` (non-finite values go to the box centre).
    pub fn clamp(&self, sub: SubProcess, a: &mut [f64]) {
        let (lo, hi) = self.of(sub);
        for ((v, &l), &h) in a.iter_mut().zip(&lo).zip(&hi) {
            *v = if v.is_finite() {
                v.clamp(l, h)
            } else {
                0.5 * (l + h)
            };
        }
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
            let (lo, hi) = bounds.of(sub);
            let names: Vec<String> = match sub {
                SubProcess::Grasp => vec!["grasp_ratio".into()],
                SubProcess::MoveToPour => vec!["pour_x".into(), "pour_z".into()],
                _ => vec![],
            };
            StageSpec {
                name: sub.name().into(),
                input_dim: dims[sub.index()],
                action_dim: lo.len(),
                action_names: names,
                action_lower: lo,
                action_upper: hi,
                output_dim: dims[sub.index() + 1],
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

/// Statistics of the flow out of the source.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct FlowStats {
    /// Fraction of the material that left the source.
    pub left_source: f64,
    /// Mean (x, y) where the outflow crossed the rim plane, relative to the receiver centre.
    pub center: [f64; 2],
    /// RMS distance of those crossing points from their mean, m.
    pub spread: f64,
}

impl FlowStats {
    /// Flow statistics from crossing points (relative to the receiver centre).
    /// With no points, the centre is `fallback` (e.g. the lip) and the spread 0.
    pub fn from_points(left_source: f64, points: &[[f64; 2]], fallback: [f64; 2]) -> Self {
        if points.is_empty() {
            return Self {
                left_source,
                center: fallback,
                spread: 0.0,
            };
        }
        let n = points.len() as f64;
        let cx = points.iter().map(|p| p[0]).sum::<f64>() / n;
        let cy = points.iter().map(|p| p[1]).sum::<f64>() / n;
        let var = points
            .iter()
            .map(|p| (p[0] - cx).powi(2) + (p[1] - cy).powi(2))
            .sum::<f64>()
            / n;
        Self {
            left_source,
            center: [cx, cy],
            spread: var.sqrt(),
        }
    }
}

/// Everything observed at a stage boundary, in raw units. Fields not yet meaningful at
/// a boundary (e.g. the lip before the move) are simply not used for that stage.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RawObservation {
    /// Receiver rim centre (x, y, z) relative to the source cup's start position (on the
    /// table, below its centre).
    pub receiver_center: [f64; 3],
    /// The receiver's four rim corners (x, y, z), same frame.
    pub receiver_corners: [[f64; 3]; 4],
    /// Achieved grasp height as a ratio of the source cup height.
    pub grasp_height: f64,
    /// Receiver displacement (x, y) since the start of the episode, m.
    pub receiver_displacement: [f64; 2],
    /// Collision magnitude: how long the source cup or the fingers touched the receiver
    /// during the move, s.
    pub collision: f64,
    /// Source lip (x, y, z) relative to the receiver rim centre.
    pub lip: [f64; 3],
    /// Flow statistics.
    pub flow: FlowStats,
    /// Fraction of the material in the receiver.
    pub poured: f64,
    /// Fraction of the material spilled (neither in source, receiver nor flight).
    pub spilled: f64,
}

impl RawObservation {
    fn check_finite(&self) -> Result<(), TaskError> {
        let mut all = vec![
            self.grasp_height,
            self.collision,
            self.flow.left_source,
            self.flow.spread,
            self.poured,
            self.spilled,
        ];
        all.extend(self.receiver_center);
        all.extend(self.receiver_corners.iter().flatten());
        all.extend(self.receiver_displacement);
        all.extend(self.lip);
        all.extend(self.flow.center);
        if all.iter().all(|v| v.is_finite()) {
            Ok(())
        } else {
            Err(TaskError::NonFinite("raw observation"))
        }
    }
}

/// The feature vector of stage state `stage` (0..=4) from a raw observation.
pub fn features(set: FeatureSet, stage: usize, o: &RawObservation) -> Result<Vec<f64>, TaskError> {
    if stage >= NUM_STATES {
        return Err(TaskError::StageOutOfRange(stage));
    }
    o.check_finite()?;
    let v: Vec<f64> = set.layout(stage)?.into_iter().map(|f| f.value(o)).collect();
    debug_assert_eq!(v.len(), set.dims()[stage]);
    Ok(v)
}

/// The end reward `R(x4) = −100 (target − x4[0])² − x4[1]²`.
pub fn reward(x4: &[f64], target: f64) -> Result<f64, TaskError> {
    let [poured, spill] = x4_parts(x4)?;
    let r = -TARGET_WEIGHT * (target - poured).powi(2) - spill * spill;
    if r.is_finite() {
        Ok(r)
    } else {
        Err(TaskError::NonFinite("reward"))
    }
}

/// Gradient of [`reward`] with respect to `x4`.
pub fn reward_gradient(x4: &[f64], target: f64) -> Result<[f64; 2], TaskError> {
    let [poured, spill] = x4_parts(x4)?;
    Ok([2.0 * TARGET_WEIGHT * (target - poured), -2.0 * spill])
}

/// Hessian of [`reward`] with respect to `x4` (constant: the reward is quadratic).
pub fn reward_hessian() -> [[f64; 2]; 2] {
    [[-2.0 * TARGET_WEIGHT, 0.0], [0.0, -2.0]]
}

/// Closed-form expected reward for `x4 ~ N(mean, diag(var))` (exact: R is quadratic).
pub fn expected_reward(mean: &[f64], var: &[f64], target: f64) -> Result<f64, TaskError> {
    let r = reward(mean, target)?;
    let [v0, v1] = x4_parts(var)?;
    Ok(r - TARGET_WEIGHT * v0 - v1)
}

fn x4_parts(x4: &[f64]) -> Result<[f64; 2], TaskError> {
    match x4 {
        [a, b] if a.is_finite() && b.is_finite() => Ok([*a, *b]),
        [_, _] => Err(TaskError::NonFinite("x4")),
        _ => Err(TaskError::Dim {
            what: "x4",
            expected: 2,
            got: x4.len(),
        }),
    }
}

/// The end reward directly from amounts (fractions).
pub fn reward_from_amounts(poured: f64, spilled: f64, target: f64) -> Result<f64, TaskError> {
    reward(&[poured, SPILL_SCALE * spilled], target)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// The layout table against the dims, the names and the raw observation's own
    /// field names (the robot protocol's keys).
    #[test]
    fn every_feature_set_layout_matches_its_dims_names_and_raw_fields() {
        let keys: Vec<String> = match serde_json::to_value(RawObservation::default()) {
            Ok(serde_json::Value::Object(m)) => m.keys().cloned().collect(),
            other => panic!("raw observation as JSON: {other:?}"),
        };
        for set in FeatureSet::ALL {
            for stage in 0..NUM_STATES {
                let names = set.feature_names(stage).unwrap();
                assert_eq!(names.len(), set.dims()[stage], "{set} x{stage}");
                let mut unique = names.clone();
                unique.sort();
                unique.dedup();
                assert_eq!(unique.len(), names.len(), "{set} x{stage}: {names:?}");
                let raw = set.raw_fields(stage).unwrap();
                assert!(!raw.is_empty());
                for f in &raw {
                    assert!(
                        keys.iter().any(|k| k == f),
                        "{set} x{stage}: {f} not a raw field"
                    );
                }
                // The features change with a raw field exactly when it is named.
                let base = RawObservation::default();
                let x = features(set, stage, &base).unwrap();
                for k in &keys {
                    let mut v = serde_json::to_value(base).unwrap();
                    bump(&mut v[k.as_str()]);
                    let o: RawObservation = serde_json::from_value(v).unwrap();
                    let changed = features(set, stage, &o).unwrap() != x;
                    assert_eq!(changed, raw.contains(&k.as_str()), "{set} x{stage}: {k}");
                }
            }
            assert!(set.raw_fields(NUM_STATES).is_err());
        }
    }

    /// Adds 0.25 to every number in `v`.
    fn bump(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Number(n) => {
                *v = serde_json::json!(n.as_f64().unwrap_or(0.0) + 0.25);
            }
            serde_json::Value::Array(a) => a.iter_mut().for_each(bump),
            serde_json::Value::Object(m) => m.values_mut().for_each(bump),
            _ => {}
        }
    }

    fn sample_obs() -> RawObservation {
        RawObservation {
            receiver_center: [0.3, 0.02, 0.07],
            receiver_corners: [
                [0.25, -0.03, 0.07],
                [0.35, -0.03, 0.07],
                [0.35, 0.07, 0.07],
                [0.25, 0.07, 0.07],
            ],
            grasp_height: 0.4,
            receiver_displacement: [0.001, 0.0],
            collision: 0.2,
            lip: [-0.02, 0.0, 0.08],
            flow: FlowStats {
                left_source: 0.5,
                center: [0.01, 0.0],
                spread: 0.01,
            },
            poured: 0.45,
            spilled: 0.05,
        }
    }

    #[test]
    fn dims_of_every_set() {
        for set in FeatureSet::ALL {
            let o = sample_obs();
            for n in 0..NUM_STATES {
                let x = features(set, n, &o).unwrap();
                assert_eq!(x.len(), set.dims()[n], "{set} stage {n}");
                assert!(x.iter().all(|v| v.is_finite()));
                assert_eq!(set.feature_names(n).unwrap().len(), x.len());
            }
        }
        assert_eq!(FeatureSet::Compact.dims(), [2, 3, 5, 4, 2]);
        assert_eq!(FeatureSet::CompactCollision.dims(), [2, 3, 6, 4, 2]);
        assert_eq!(FeatureSet::Redundant.dims(), [12, 13, 16, 4, 2]);
        assert!(features(FeatureSet::Compact, 5, &sample_obs()).is_err());
    }

    #[test]
    fn non_finite_rejected() {
        let mut o = sample_obs();
        o.lip[1] = f64::NAN;
        assert_eq!(
            features(FeatureSet::Compact, 0, &o),
            Err(TaskError::NonFinite("raw observation"))
        );
    }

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
    }

    #[test]
    fn the_target_of_an_episode_is_the_last_change_before_it() {
        let changes = [
            TargetChange {
                from_episode: 40,
                target: 0.3,
            },
            TargetChange {
                from_episode: 50,
                target: 0.7,
            },
        ];
        assert_eq!(target_at(0.5, &changes, 0), 0.5);
        assert_eq!(target_at(0.5, &changes, 39), 0.5);
        assert_eq!(target_at(0.5, &changes, 40), 0.3);
        assert_eq!(target_at(0.5, &changes, 49), 0.3);
        assert_eq!(target_at(0.5, &changes, 50), 0.7);
        assert_eq!(target_at(0.5, &[], 9), 0.5);
        assert!(validate_target_changes(&changes).is_ok());
        let back = [changes[1], changes[0]];
        assert!(validate_target_changes(&back).unwrap_err().contains("[1]"));
        let bad = [TargetChange {
            from_episode: 1,
            target: 1.5,
        }];
        assert!(validate_target_changes(&bad).unwrap_err().contains("1.5"));
    }

    #[test]
    fn reward_properties() {
        let t = 0.5;
        // Maximum 0 at the target with no spill.
        assert_eq!(reward(&[0.5, 0.0], t).unwrap(), 0.0);
        assert!(reward(&[0.4, 0.0], t).unwrap() < 0.0);
        // Missing by 0.1 costs as much as spilling 10 %.
        let miss = reward_from_amounts(0.4, 0.0, t).unwrap();
        let spill = reward_from_amounts(0.5, 0.1, t).unwrap();
        assert!((miss - spill).abs() < 1e-12);
        assert!((miss + 1.0).abs() < 1e-12);
        // Symmetric in the target error, monotone in spill.
        let a = reward(&[0.3, 0.5], t).unwrap();
        let b = reward(&[0.7, 0.5], t).unwrap();
        assert!((a - b).abs() < 1e-12);
        assert!(reward(&[0.5, 1.0], t).unwrap() < reward(&[0.5, 0.5], t).unwrap());
        // Changing the target changes the optimum, with no other change.
        assert_eq!(reward(&[0.3, 0.0], 0.3).unwrap(), 0.0);
        // Gradient by finite differences.
        let x = [0.37, 0.8];
        let g = reward_gradient(&x, t).unwrap();
        let h = 1e-6;
        for i in 0..2 {
            let mut xp = x;
            let mut xm = x;
            xp[i] += h;
            xm[i] -= h;
            let fd = (reward(&xp, t).unwrap() - reward(&xm, t).unwrap()) / (2.0 * h);
            assert!((fd - g[i]).abs() < 1e-5, "{i}: {fd} vs {}", g[i]);
        }
        assert!(reward(&[0.1], t).is_err());
        assert!(reward(&[f64::NAN, 0.0], t).is_err());
    }

    #[test]
    fn expected_reward_matches_monte_carlo() {
        // Deterministic quasi-random check of E[R] for a Gaussian x4 (Box-Muller over a
        // fixed grid of uniforms).
        let (m, v, t): ([f64; 2], [f64; 2], f64) = ([0.42, 0.3], [0.004, 0.09], 0.5);
        let n = 200;
        let mut sum = 0.0;
        let mut count = 0.0;
        for i in 0..n {
            for j in 0..n {
                let u1 = (i as f64 + 0.5) / n as f64;
                let u2 = (j as f64 + 0.5) / n as f64;
                let r = (-2.0 * u1.ln()).sqrt();
                let z0 = r * (std::f64::consts::TAU * u2).cos();
                let z1 = r * (std::f64::consts::TAU * u2).sin();
                let x = [m[0] + v[0].sqrt() * z0, m[1] + v[1].sqrt() * z1];
                sum += reward(&x, t).unwrap();
                count += 1.0;
            }
        }
        let mc = sum / count;
        let cf = expected_reward(&m, &v, t).unwrap();
        assert!((mc - cf).abs() < 0.01 * cf.abs().max(1.0), "{mc} vs {cf}");
    }

    #[test]
    fn bounds_check_and_clamp() {
        let b = ActionBounds::default();
        assert_eq!(b.validate(), Ok(()));
        for bad in [
            ActionBounds {
                pour_x: [0.1, 0.1],
                ..ActionBounds::default()
            },
            ActionBounds {
                pour_z: [0.0, f64::INFINITY],
                ..ActionBounds::default()
            },
            ActionBounds {
                grasp: [-0.1, 1.0],
                ..ActionBounds::default()
            },
        ] {
            assert!(
                matches!(bad.validate(), Err(TaskError::BadBounds { .. })),
                "{bad:?}"
            );
        }
        assert!(b.check(SubProcess::Grasp, &[0.5]).is_ok());
        assert!(b.check(SubProcess::Grasp, &[1.5]).is_err());
        assert!(b.check(SubProcess::MoveToPour, &[0.0]).is_err());
        assert!(b.check(SubProcess::FlowControl, &[]).is_ok());
        let mut a = [0.5, f64::NAN];
        b.clamp(SubProcess::MoveToPour, &mut a);
        assert_eq!(a, [0.15, 0.08]);
    }

    #[test]
    fn flow_stats() {
        let f = FlowStats::from_points(0.2, &[[0.0, 0.0], [0.02, 0.0]], [9.0, 9.0]);
        assert!((f.center[0] - 0.01).abs() < 1e-12);
        assert!((f.spread - 0.01).abs() < 1e-12);
        let e = FlowStats::from_points(0.0, &[], [0.1, 0.2]);
        assert_eq!(e.center, [0.1, 0.2]);
        assert_eq!(e.spread, 0.0);
        assert_eq!(
            "Redundant".parse::<FeatureSet>().unwrap(),
            FeatureSet::Redundant
        );
        assert!("x".parse::<FeatureSet>().is_err());
    }
}
