//! The flow-control strategies' schedules: what tilt (and, for shaking, what offset of
//! the lip along the cup's axis) flow control commands at each step.
//!
//! - [`Tipping`]: quickly to the pre-tilt, then slowly until the flow starts, hold while
//!   it flows, tip further when it stops.
//! - [`Shaking`]: to a fixed tilt (quickly up to the pre-tilt, slowly after it, as
//!   tipping does), then shake along the cup's axis with the planned amplitude and
//!   frequency, the lip's pouring point at the middle of the stroke. What the cup
//!   holds below the lip at that tilt only comes out by being shaken: the shake's
//!   amplitude and frequency set how fast it does.

use crate::config::SceneConfig;
use std::f64::consts::TAU;
use tasklevel_task::Strategy;

/// With the cup at its tipping limit and no flow for this long, it is empty, s.
const EMPTY_AFTER: f64 = 0.5;
/// Shaking at its tilt with no grain leaving the cup for this long: nothing more comes
/// out at this tilt, s.
const SHAKE_IDLE_AFTER: f64 = 1.0;
/// Cycles over which the shake's amplitude ramps up from 0 (a sine started at full
/// amplitude would jerk the cup at its first step).
const SHAKE_RAMP_CYCLES: f64 = 1.0;

/// What flow control watches of the flow, for a schedule's next command.
#[derive(Debug, Clone, Copy)]
pub struct FlowSignal {
    /// Some grain has left the source.
    pub any_left: bool,
    /// The outflow is fast enough (or its rate not known yet).
    pub flowing: bool,
    /// A grain left the source during the last step.
    pub left_this_step: bool,
}

/// The schedule of one episode's flow control.
#[derive(Debug, Clone)]
pub enum FlowSchedule {
    /// Tipping (no actions).
    Tip(Tipping),
    /// Shaking with its amplitude and frequency.
    Shake(Shaking),
}

impl FlowSchedule {
    /// The schedule of `strategy` with its flow-control actions `a` (empty for
    /// tipping; amplitude m and frequency Hz for shaking, in bounds).
    pub fn new(strategy: Strategy, a: &[f64], sc: &SceneConfig) -> Self {
        match strategy {
            Strategy::Tip => FlowSchedule::Tip(Tipping::new(sc)),
            Strategy::Shake => FlowSchedule::Shake(Shaking::new(
                sc,
                a.first().copied().unwrap_or(0.0),
                a.get(1).copied().unwrap_or(0.0),
            )),
        }
    }

    /// The next commanded tilt (rad) and lip offset along the cup's axis (m) from the
    /// current tilt `theta`.
    pub fn next(&mut self, theta: f64, flow: FlowSignal, dt: f64) -> (f64, f64) {
        match self {
            FlowSchedule::Tip(t) => (t.next(theta, flow.any_left, flow.flowing, dt), 0.0),
            FlowSchedule::Shake(s) => s.next(theta, dt),
        }
    }

    /// Counts how long nothing has come out where nothing more will; true once flow
    /// control should stop for it (an empty cup, or a shake that no longer moves any).
    /// `theta` is the tilt commanded this step, `at_limit` whether the table held it.
    pub fn idle_too_long(&mut self, theta: f64, at_limit: bool, flow: FlowSignal, dt: f64) -> bool {
        match self {
            FlowSchedule::Tip(t) => t.idle_too_long(theta, at_limit, flow.flowing, dt),
            FlowSchedule::Shake(s) => s.idle_too_long(flow.left_this_step, dt),
        }
    }

    /// The lip offset of the step after the stop: shaking runs on until its stroke
    /// passes the middle (at most half a cycle), then `None`; tipping has none.
    pub fn wind_down(&mut self, dt: f64) -> Option<f64> {
        match self {
            FlowSchedule::Tip(_) => None,
            FlowSchedule::Shake(s) => s.wind_down(dt),
        }
    }
}

/// The tipping schedule.
#[derive(Debug, Clone)]
pub struct Tipping {
    pre_tilt: f64,
    pre_tilt_speed: f64,
    tip_speed: f64,
    tip_more_speed: f64,
    max_tilt: f64,
    flow_started: bool,
    idle_at_max: f64,
}

impl Tipping {
    fn new(sc: &SceneConfig) -> Self {
        Self {
            pre_tilt: sc.pre_tilt_deg.to_radians(),
            pre_tilt_speed: sc.pre_tilt_speed,
            tip_speed: sc.tip_speed,
            tip_more_speed: sc.tip_more_speed,
            max_tilt: sc.max_tilt_deg.to_radians(),
            flow_started: false,
            idle_at_max: 0.0,
        }
    }

    /// The next commanded tilt from the current one.
    fn next(&mut self, theta: f64, any_left: bool, flowing: bool, dt: f64) -> f64 {
        let speed = if !self.flow_started {
            self.flow_started = any_left;
            if theta < self.pre_tilt {
                self.pre_tilt_speed
            } else {
                self.tip_speed
            }
        } else if flowing {
            0.0
        } else {
            self.tip_more_speed
        };
        (theta + speed * dt).min(self.max_tilt)
    }

    /// Counts time spent at the tipping limit with no flow; true once it is too long.
    fn idle_too_long(&mut self, theta: f64, at_limit: bool, flowing: bool, dt: f64) -> bool {
        if theta >= self.max_tilt || at_limit {
            if flowing && self.flow_started {
                self.idle_at_max = 0.0;
            } else {
                self.idle_at_max += dt;
            }
        }
        self.idle_at_max > EMPTY_AFTER
    }
}

/// The shaking schedule.
#[derive(Debug, Clone)]
pub struct Shaking {
    pre_tilt: f64,
    pre_tilt_speed: f64,
    tip_speed: f64,
    tilt: f64,
    amplitude: f64,
    frequency: f64,
    /// Time since the shake started (at the tilt), s.
    phase_time: f64,
    shaking: bool,
    idle: f64,
    last_offset: f64,
}

impl Shaking {
    fn new(sc: &SceneConfig, amplitude: f64, frequency: f64) -> Self {
        Self {
            pre_tilt: sc.pre_tilt_deg.to_radians(),
            pre_tilt_speed: sc.pre_tilt_speed,
            tip_speed: sc.tip_speed,
            tilt: sc.shake_tilt_deg.to_radians(),
            amplitude,
            frequency,
            phase_time: 0.0,
            shaking: false,
            idle: 0.0,
            last_offset: 0.0,
        }
    }

    fn offset(&self) -> f64 {
        let ramp = (self.phase_time * self.frequency / SHAKE_RAMP_CYCLES).min(1.0);
        ramp * self.amplitude * (TAU * self.frequency * self.phase_time).sin()
    }

    fn next(&mut self, theta: f64, dt: f64) -> (f64, f64) {
        if !self.shaking && theta >= self.tilt {
            self.shaking = true;
        }
        if !self.shaking {
            let speed = if theta < self.pre_tilt.min(self.tilt) {
                self.pre_tilt_speed
            } else {
                self.tip_speed
            };
            return ((theta + speed * dt).min(self.tilt), 0.0);
        }
        self.phase_time += dt;
        self.last_offset = self.offset();
        (self.tilt, self.last_offset)
    }

    fn idle_too_long(&mut self, left_this_step: bool, dt: f64) -> bool {
        if !self.shaking || left_this_step {
            self.idle = 0.0;
        } else {
            self.idle += dt;
        }
        self.idle > SHAKE_IDLE_AFTER
    }

    fn wind_down(&mut self, dt: f64) -> Option<f64> {
        if !self.shaking || self.last_offset == 0.0 {
            return None;
        }
        self.phase_time += dt;
        let next = self.offset();
        if next.signum() != self.last_offset.signum() {
            self.last_offset = 0.0;
            return None;
        }
        self.last_offset = next;
        Some(next)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 1.0 / 240.0;
    const QUIET: FlowSignal = FlowSignal {
        any_left: false,
        flowing: true,
        left_this_step: false,
    };

    fn shaking(amplitude: f64, frequency: f64) -> FlowSchedule {
        FlowSchedule::new(
            Strategy::Shake,
            &[amplitude, frequency],
            &SceneConfig::default(),
        )
    }

    #[test]
    fn shaking_tilts_to_its_angle_then_oscillates_at_the_planned_amplitude_and_frequency() {
        let sc = SceneConfig::default();
        let mut s = shaking(0.01, 4.0);
        let mut theta = 0.0;
        let mut steps_to_tilt = 0;
        while theta < sc.shake_tilt_deg.to_radians() {
            let (t, off) = s.next(theta, QUIET, DT);
            assert_eq!(off, 0.0, "no shake before the tilt is reached");
            assert!(t >= theta);
            theta = t;
            steps_to_tilt += 1;
            assert!(steps_to_tilt < 10_000);
        }
        // Two seconds of shaking: 8 cycles at 4 Hz; after the one-cycle ramp the stroke
        // spans ±amplitude, and the offset crosses zero upward once per cycle.
        let mut offsets = Vec::new();
        for _ in 0..480 {
            let (t, off) = s.next(theta, QUIET, DT);
            assert_eq!(t, theta, "the tilt holds while shaking");
            offsets.push(off);
        }
        let after_ramp = &offsets[60..];
        let max = after_ramp.iter().cloned().fold(f64::MIN, f64::max);
        let min = after_ramp.iter().cloned().fold(f64::MAX, f64::min);
        assert!(
            (max - 0.01).abs() < 2e-4 && (min + 0.01).abs() < 2e-4,
            "{min} {max}"
        );
        let ups = offsets
            .windows(2)
            .filter(|w| w[0] < 0.0 && w[1] >= 0.0)
            .count();
        assert_eq!(
            ups, 7,
            "7 upward crossings in 8 cycles (the first starts at 0)"
        );
        // The ramp: the first step's offset is far below the amplitude.
        assert!(offsets[0].abs() < 1e-4);
    }

    #[test]
    fn shaking_winds_down_to_the_middle_of_its_stroke_within_half_a_cycle() {
        let mut s = shaking(0.008, 2.0);
        let mut theta = 0.0;
        for _ in 0..2000 {
            theta = s.next(theta, QUIET, DT).0;
        }
        let mut n = 0;
        let mut last = f64::NAN;
        while let Some(off) = s.wind_down(DT) {
            assert!(off.abs() <= 0.008 + 1e-12);
            last = off;
            n += 1;
        }
        assert!(n as f64 * DT <= 0.25 + DT, "{n} steps");
        assert!(
            n == 0 || last.abs() < 0.008 * TAU * 2.0 * DT * 1.01,
            "{last}"
        );
        assert_eq!(s.wind_down(DT), None);
        // Tipping has nothing to wind down.
        let mut t = FlowSchedule::new(Strategy::Tip, &[], &SceneConfig::default());
        assert_eq!(t.wind_down(DT), None);
    }

    #[test]
    fn a_shake_that_moves_nothing_for_a_second_stops() {
        let mut s = shaking(0.005, 5.0);
        let mut theta = 0.0;
        for _ in 0..1000 {
            theta = s.next(theta, QUIET, DT).0;
        }
        let moving = FlowSignal {
            left_this_step: true,
            ..QUIET
        };
        assert!(!s.idle_too_long(theta, false, moving, DT));
        let steps = (0..1000)
            .position(|_| s.idle_too_long(theta, false, QUIET, DT))
            .unwrap_or(usize::MAX);
        // A second of idle steps (± one for the rounding of the sum of steps).
        let second = (SHAKE_IDLE_AFTER / DT).round() as usize;
        assert!((second - 1..=second).contains(&steps), "{steps}");
    }
}
