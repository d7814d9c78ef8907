//! Deterministic synthetic transitions of the right dimensions, for tests and
//! measurements: smooth functions of the episode index, so that a model can learn them.

use tasklevel_msgs::{ActionVec, Header, StateVec, Transition};
use tasklevel_task::ChainSpec;

/// The transition of stage `seq % stages` of episode `seq / stages`, from `source`.
/// Values depend only on (`seq`, dims), so every call gives the same bits.
pub fn transition(spec: &ChainSpec, source: u32, seq: u64) -> Transition {
    let stages = spec.stages.len().max(1) as u64;
    let stage = (seq % stages) as usize;
    let episode = seq / stages;
    let s = &spec.stages[stage];
    let e = episode as f64;
    let state: Vec<f64> = (0..s.input_dim)
        .map(|i| (0.7 * e + 1.3 * i as f64 + stage as f64).sin())
        .collect();
    let action: Vec<f64> = (0..s.action_dim)
        .map(|i| {
            let (lo, hi) = (s.action_lower[i], s.action_upper[i]);
            let u = 0.5 + 0.45 * (1.1 * e + 2.0 * i as f64).sin();
            lo + u * (hi - lo)
        })
        .collect();
    let drive: f64 = state.iter().chain(&action).sum();
    let next_state: Vec<f64> = (0..s.output_dim)
        .map(|j| (0.3 * (j + 1) as f64 * drive + 0.1 * j as f64).tanh())
        .collect();
    Transition {
        header: Header::new(source, seq, episode, stage as u32, 0.5 * (stage + 1) as f64),
        state: StateVec::from_slice(&state).unwrap_or_default(),
        action: ActionVec::from_slice(&action).unwrap_or_default(),
        next_state: StateVec::from_slice(&next_state).unwrap_or_default(),
    }
}
