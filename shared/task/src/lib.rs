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
//! Flow control has two strategies, and the chain branches after the move: tipping (no
//! action) or shaking (`a2`: amplitude and frequency), both from `x2` to the same flow
//! state `x3`, both followed by the one flow-to-amounts model ([`chain`], [`Strategy`]).
//!
//! The crate is pure: no physics, no IPC, no files. The simulator and the hardware
//! bridge both fill a [`RawObservation`] and call [`features`]; the planner reads the
//! chain from [`chain_spec`] and the end reward from [`Reward`].
//!
//! Files: `context` (what an episode asks and what it is given), `features` (feature
//! sets, the layout table, raw observations, carried components), `chain` (the
//! sub-processes and the chain as plain data), `bounds` (action bounds and the pouring
//! point's frame), `strategy` (the flow-control strategies, tipping and shaking), `reward` (the end reward, its weights and changes), `error`.
//!
//! Units: metres, fractions of the material, seconds for the collision magnitude (how
//! long the cup or the fingers touched the receiver during the move).
//!
//! **The context is in the states.** What the robot knows before it acts — the target,
//! the receiver's mouth and height, the source cup's size, the grains' radius, friction
//! and restitution, the fill — is in `x0` and carried to every state whose sub-process
//! depends on it: the flow controller stops at the target and the flow depends on cups
//! and material, so `x2` carries all of it; what lands in the receiver and stays there
//! depends on its mouth and height and on how the grains bounce, so `x3` carries those
//! (and the target: `x4`'s amounts are fractions of it).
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
//! **x3 is where the flow went.** The flow controller stops when what will end up in
//! the receiver reaches the target, or when the spill reaches its limit; which one
//! happens is decided by where the stream crosses the rim plane. So `x3` is the flow's
//! crossing centre and spread (with what decides what of it stays in the receiver),
//! and not the paper's amount that left the source: that amount is a step function of
//! the crossing point (the target when it lands inside, ~15 % of the material when the
//! spill limit stops it), which a flow-control model had to learn from the lip position
//! in every context, and the flow-to-amounts model then took it from that model's
//! blurred prediction. The crossing point is a near-linear map of the lip position
//! (residual 5 mm over 200 random pours), and the step is learned once, from it, by
//! the flow-to-amounts model. Planning on NN models relearnt from 200 random episodes
//! of `launch/generalization.toml`, 30 held-out contexts: mean |poured − target| 0.24
//! with the amount in `x3`, 0.022 without (README, "Generalization").
//!
//! **Amounts per target.** What is in the receiver (`x4`) tracks the target whenever
//! the stream lands inside, so it is a state as a fraction of the target
//! (`poured_per_target`: 1 is a pour that did what it was asked, whatever it was asked).
//! A model then learns one outcome for every target — where the stream lands, not how
//! much was asked — and a new target needs no relearning. The reward takes the target
//! back in (below).
//!
//! **Spill scaling.** The state `x4 = (a_pour / a_trg, s)` carries the spill as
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
pub mod strategy;

pub use bounds::{ActionBounds, PourFrame};
pub use chain::{ChainSpec, StageSpec, SubProcess, chain_spec, chain_spec_with};
pub use context::{Context, ContextField, SOURCE_INNER_HEIGHT, fill_fraction};
pub use error::TaskError;
pub use features::{FeatureSet, FlowStats, RawObservation, features};
pub use reward::{
    Reward, RewardWeights, TargetChange, WeightChange, target_at, validate_target_changes,
    validate_weight_changes, weights_at,
};
pub use strategy::Strategy;

/// Number of stage states `x0..x4`.
pub const NUM_STATES: usize = 5;
/// Number of sub-processes on a branch of the chain (state transitions per episode).
pub const NUM_SUBPROCESSES: usize = 4;
/// Scale from spilled fraction to the spill feature: `s = SPILL_SCALE · spilled_fraction`.
pub const SPILL_SCALE: f64 = 10.0;
/// Default target amount (fraction of the material).
pub const DEFAULT_TARGET: f64 = 0.5;
