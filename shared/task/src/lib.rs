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
//! chain from [`chain_spec`] and the end reward from [`Reward`].
//!
//! Files: `context` (what an episode asks and what it is given), `features` (feature
//! sets, the layout table, raw observations, carried components), `chain` (the
//! sub-processes and the chain as plain data), `bounds` (action bounds and the pouring
//! point's frame), `reward` (the end reward, its weights and changes), `error`.
//!
//! Units: metres, fractions of the material, seconds for the collision magnitude (how
//! long the cup or the fingers touched the receiver during the move).
//!
//! **The context is in the states.** What the robot knows before it acts — the target,
//! the receiver's mouth and height, the source cup's size, the grains' radius, friction
//! and restitution, the fill — is in `x0` and carried to every state whose sub-process
//! depends on it: the flow controller stops at the target and the flow depends on cups
//! and material, so `x2` carries all of it; what lands in the receiver and stays there
//! depends on its mouth and height and on how the grains bounce, so `x3` carries those.
//! A sub-process cannot change a carried value, so its model does not predict it
//! ([`FeatureSet::carried`], [`StageSpec::learned`]): the planner copies it through.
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
//! thirty times. So the compact `x2` has the grasp height in the collision's place, and
//! `compact_collision` keeps the collision for comparison. The observation still carries
//! it (logs, the robot protocol).
//!
//! **Spill scaling.** The state `x4 = (a_pour, s)` carries the spill as
//! `s = SPILL_SCALE · spilled_fraction` with [`SPILL_SCALE`] = 10, so the default reward
//! `R = −100 (a_trg − a_pour)² − s²` costs exactly 1 for missing the target by 0.1
//! and 1 for spilling 10 % of the material.

#![warn(missing_docs)]

pub mod bounds;
pub mod chain;
pub mod context;
pub mod error;
pub mod features;
pub mod reward;

pub use bounds::{ActionBounds, PourFrame};
pub use chain::{ChainSpec, StageSpec, SubProcess, chain_spec};
pub use context::{Context, ContextField, SOURCE_INNER_HEIGHT, fill_fraction};
pub use error::TaskError;
pub use features::{FeatureSet, FlowStats, RawObservation, features};
pub use reward::{
    Reward, RewardWeights, TargetChange, WeightChange, target_at, validate_target_changes,
    validate_weight_changes, weights_at,
};

/// Number of stage states `x0..x4`.
pub const NUM_STATES: usize = 5;
/// Number of sub-processes (state transitions).
pub const NUM_SUBPROCESSES: usize = 4;
/// Scale from spilled fraction to the spill feature: `s = SPILL_SCALE · spilled_fraction`.
pub const SPILL_SCALE: f64 = 10.0;
/// Default target amount (fraction of the material).
pub const DEFAULT_TARGET: f64 = 0.5;
