//! Simulator configuration: a TOML file (serde, `deny_unknown_fields`) whose every key
//! has a documented default; the CLI overrides single keys.
//!
//! `simulator print-config` writes the defaults as TOML, `simulator --print-config` the
//! configuration with `--config` and the flags applied; `simulator.example.toml` in the
//! crate lists every key.

use crate::variation::{EpisodeSetup, Variation};
use serde::{Deserialize, Serialize};
use tasklevel_process::ProcessConfig;
use tasklevel_task::{ActionBounds, FeatureSet, PourFrame, RewardWeights, Strategy, WeightChange};

/// A value of the configuration is out of its valid range (the message names the key).
#[derive(Debug, thiserror::Error)]
#[error("invalid config: {0}")]
pub struct InvalidConfig(pub String);

/// How the standalone action source chooses actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionMode {
    /// Uniform random actions in bounds, seeded from the run seed.
    #[default]
    Random,
    /// The fixed actions of `[actions]`.
    Fixed,
}

/// Standalone actions (`[actions]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActionsConfig {
    /// `"random"` (default) or `"fixed"`.
    pub mode: ActionMode,
    /// Fixed grasp height ratio a0 (default 0.5).
    pub grasp: f64,
    /// Fixed pouring point x relative to the receiver centre, m (default 0.0).
    pub pour_x: f64,
    /// Fixed pouring point z above the receiver rim, m (default 0.11).
    pub pour_z: f64,
    /// Fixed flow-control strategy: "tip" (default) or "shake" (must be one of the
    /// `strategies`).
    pub strategy: Strategy,
    /// Fixed shaking amplitude along the cup's axis, m (default 0.006).
    pub shake_amplitude: f64,
    /// Fixed shaking frequency, Hz (default 5).
    pub shake_frequency: f64,
}

impl Default for ActionsConfig {
    fn default() -> Self {
        Self {
            mode: ActionMode::Random,
            grasp: 0.5,
            pour_x: 0.0,
            pour_z: 0.11,
            strategy: Strategy::Tip,
            shake_amplitude: 0.006,
            shake_frequency: 5.0,
        }
    }
}

/// Physical parameters of the scene (`[scene]`). Geometry is in `scene.rs`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SceneConfig {
    /// Total mass of the material, kg (default 0.15), split evenly over the spheres of
    /// `particles` and `radius`: its density (a varied fill or grain size keeps it).
    pub material_mass: f64,
    /// Mass of the receiver cup, kg (default 2.0): heavy, but a collision can push it.
    pub receiver_mass: f64,
    /// Mass of the source cup, kg (default 0.2).
    pub source_mass: f64,
    /// Angular stiffness of the grip about the tipping axis, N·m/rad (default 1.0):
    /// the cup swings in the fingers.
    pub grip_stiffness: f64,
    /// Angular damping of the grip, N·m·s/rad (default 0.01).
    pub grip_damping: f64,
    /// Friction coefficient of the spheres (default 0.3).
    pub particle_friction: f64,
    /// Restitution of the spheres (default 0.1).
    pub particle_restitution: f64,
    /// Angular damping of the spheres, 1/s (default 5.0): rolling resistance, so
    /// spilled grains come to rest on the table.
    pub particle_angular_damping: f64,
    /// Soft-CCD prediction distance of the spheres, in radii (default 1.0; 0 = off).
    pub particle_soft_ccd: f64,
    /// Flow below this rate (fraction of the material per second) is too slow, so the
    /// controller tips further; at or above it, it holds the tilt (default 0.2: half
    /// the material in about 2.5 s).
    pub min_flow_rate: f64,
    /// Gripper travel speed, m/s (default 0.4).
    pub move_speed: f64,
    /// Tilt reached quickly before the careful tipping starts, degrees (default 75;
    /// the full cup starts to flow near 90°).
    pub pre_tilt_deg: f64,
    /// Tipping speed up to `pre_tilt_deg`, rad/s (default 2.0).
    pub pre_tilt_speed: f64,
    /// Tipping speed from `pre_tilt_deg` until flow starts, rad/s (default 0.3: slow
    /// enough that the flow starts as a trickle, not an avalanche).
    pub tip_speed: f64,
    /// Tipping speed when the flow has stopped, rad/s (default 0.3).
    pub tip_more_speed: f64,
    /// Rotate-back speed, rad/s (default 4.0).
    pub rotate_back_speed: f64,
    /// Maximum tipping angle, degrees (default 150).
    pub max_tilt_deg: f64,
    /// Shaking's fixed tilt, degrees (default 90): reached as tipping reaches its
    /// pre-tilt (quickly to `pre_tilt_deg`, at `tip_speed` after it), then held while the
    /// cup is shaken along its axis.
    pub shake_tilt_deg: f64,
    /// Contact force between gripper/source and receiver that stops the descent, N
    /// (default 2): a guarded move, as a robot's collision detection would. While the
    /// cup tips, a contact above it lifts the pouring point until the cup is free.
    pub guard_force: f64,
    /// Finger centre height above the source cup's bottom at grasp ratio 0 and at 1, m
    /// (default [0.012, 0.086]: from the bottom to a finger standing above the rim).
    /// Another gripper, finger length or mounting maps the grasp action elsewhere;
    /// the fingers must reach the cup (0.012 ≤ lo < hi ≤ 0.09).
    pub grasp_range: [f64; 2],
}

impl Default for SceneConfig {
    fn default() -> Self {
        Self {
            material_mass: 0.15,
            receiver_mass: 2.0,
            source_mass: 0.2,
            grip_stiffness: 1.0,
            grip_damping: 0.01,
            particle_friction: 0.3,
            particle_restitution: 0.1,
            particle_angular_damping: 5.0,
            particle_soft_ccd: 1.0,
            min_flow_rate: 0.2,
            move_speed: 0.4,
            pre_tilt_deg: 75.0,
            pre_tilt_speed: 2.0,
            tip_speed: 0.3,
            tip_more_speed: 0.3,
            rotate_back_speed: 4.0,
            max_tilt_deg: 150.0,
            shake_tilt_deg: 90.0,
            guard_force: 2.0,
            grasp_range: crate::scene::Geometry::default().grasp_range,
        }
    }
}

/// The whole simulator configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Number of spheres (default 250; 1000 works).
    pub particles: usize,
    /// Sphere radius, m (default: absent = automatic, 4 mm at 250 spheres, scaled by
    /// (250/n)^(1/3) so the material keeps its volume).
    pub radius: Option<f64>,
    /// Time step, s (default 1/240).
    pub dt: f64,
    /// rapier `IntegrationParameters::length_unit` (default 0.03, cm-scale scene).
    pub length_unit: f64,
    /// Solver iterations per step (default 4).
    pub solver_iterations: usize,
    /// Target amount a_trg, fraction of the material (default 0.5).
    pub target: f64,
    /// Changes of the target during the run (`[[target_changes]]` with `from_episode`
    /// and `target`; default none).
    pub target_changes: Vec<tasklevel_task::TargetChange>,
    /// Weights of the end reward (`[reward]`: `target_weight` 100, `spill_weight` 1).
    pub reward: RewardWeights,
    /// Changes of the reward's weights during the run (`[[reward_changes]]` with
    /// `from_episode` and `target_weight` and/or `spill_weight`; default none).
    pub reward_changes: Vec<WeightChange>,
    /// Frame of the pouring point a1: "receiver" (default; x from the receiver centre,
    /// z above its rim) or "table" (x from the source's start, z above the table, the
    /// lip's y following the receiver's).
    pub pour_frame: PourFrame,
    /// Flow control stops once this fraction is spilled (default 0.03). A grain counts as spilled the moment it crosses the receiver's
    /// rim plane outside the opening, or once it rests outside both cups.
    pub spill_limit: f64,
    /// Flow control stops when what is in the receiver, plus what is falling toward its
    /// opening, plus the outflow of the next `stop_lead` seconds (the outflow while the
    /// cup rotates back) reaches the target, s (default 0.1).
    pub stop_lead: f64,
    /// Flow control timeout, simulated s (default 4.0).
    pub flow_timeout: f64,
    /// Settling time of the last sub-process, s (default 0.6).
    pub settle_time: f64,
    /// Run seed (default 1); episode k uses seed + k.
    pub seed: u64,
    /// Episodes to run (default 3; 0 = forever).
    pub episodes: u64,
    /// State features: "compact" (default) or "redundant".
    pub feature_set: FeatureSet,
    /// Record every k-th step when recording (default 4 = 60 frames/s).
    pub record_every: usize,
    /// Action bounds (`[bounds]`, defaults in `tasklevel_task::ActionBounds`).
    pub bounds: ActionBounds,
    /// The flow-control strategies this robot has (default ["tip"]; "tip", "shake"): in
    /// bus mode the planner chooses among them, standalone random actions draw one per
    /// episode (fixed actions use `[actions] strategy`).
    pub strategies: Vec<Strategy>,
    /// Standalone actions (`[actions]`).
    pub actions: ActionsConfig,
    /// Scene physics (`[scene]`).
    pub scene: SceneConfig,
    /// What changes from episode to episode (`[variation]`): receiver position, cups,
    /// target, material, fill.
    pub variation: Variation,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            particles: 250,
            radius: None,
            dt: 1.0 / 240.0,
            length_unit: 0.03,
            solver_iterations: 4,
            target: tasklevel_task::DEFAULT_TARGET,
            target_changes: Vec::new(),
            reward: RewardWeights::default(),
            reward_changes: Vec::new(),
            pour_frame: PourFrame::Receiver,
            spill_limit: 0.03,
            stop_lead: 0.1,
            flow_timeout: 4.0,
            settle_time: 0.6,
            seed: 1,
            episodes: 3,
            feature_set: FeatureSet::Compact,
            record_every: 4,
            bounds: ActionBounds::default(),
            strategies: vec![Strategy::Tip],
            actions: ActionsConfig::default(),
            scene: SceneConfig::default(),
            variation: Variation::default(),
        }
    }
}

impl SimConfig {
    /// The target amount of episode `episode` (after the target changes up to it).
    pub fn target_at(&self, episode: u64) -> f64 {
        tasklevel_task::target_at(self.target, &self.target_changes, episode)
    }

    /// This config as episode `episode` runs it (its target in `target`, its reward
    /// weights in `reward`).
    pub fn for_episode(&self, episode: u64) -> SimConfig {
        SimConfig {
            target: self.target_at(episode),
            reward: tasklevel_task::weights_at(self.reward, &self.reward_changes, episode),
            ..self.clone()
        }
    }

    /// Seed of episode `episode` of a run: the run seed + the episode index (wrapping).
    pub fn episode_seed(&self, episode: u64) -> u64 {
        self.seed.wrapping_add(episode)
    }

    /// What episode `episode` is dealt: this config's episode config drawn at the
    /// episode's seed (see [`Variation::draw`]).
    pub fn setup(&self, seed: u64) -> EpisodeSetup {
        self.variation.draw(self, seed)
    }

    /// In the table frame every receiver position must be reachable: the pouring
    /// point's x bounds cover the receiver's x range, and its z bounds reach above the
    /// highest rim.
    fn check_pour_frame(&self) -> Result<(), InvalidConfig> {
        if self.pour_frame != PourFrame::Table {
            return Ok(());
        }
        let (x_lo, x_hi) = self.variation.receiver_x.span();
        let (_, h_hi) = self.variation.receiver_height.span();
        let [px_lo, px_hi] = self.bounds.pour_x;
        if px_lo > x_lo || px_hi < x_hi {
            return Err(InvalidConfig(format!(
                "bounds.pour_x = [{px_lo}, {px_hi}] does not cover the receiver positions \
                 variation.receiver_x = {} of the table frame (pour_frame = \"table\": x is \
                 measured from the source's start)",
                self.variation.receiver_x
            )));
        }
        if self.bounds.pour_z[1] <= h_hi {
            return Err(InvalidConfig(format!(
                "bounds.pour_z = {:?} does not reach above the highest rim ({h_hi} m) in the \
                 table frame (pour_frame = \"table\": z is measured from the table)",
                self.bounds.pour_z
            )));
        }
        Ok(())
    }

    /// The sphere radius actually used.
    pub fn particle_radius(&self) -> f64 {
        self.radius
            .unwrap_or_else(|| 0.004 * (250.0 / self.particles.max(1) as f64).cbrt())
    }
}

impl ProcessConfig for SimConfig {
    type Invalid = InvalidConfig;

    /// Checks ranges.
    fn validate(&self) -> Result<(), InvalidConfig> {
        let bad = |m: String| Err(InvalidConfig(m));
        if self.particles == 0 || self.particles > 20_000 {
            return bad(format!("particles = {} (1..=20000)", self.particles));
        }
        let r = self.particle_radius();
        if !(0.0005..=0.01).contains(&r) {
            return bad(format!("radius = {r} m (0.0005..=0.01)"));
        }
        if !(self.dt > 0.0 && self.dt <= 1.0 / 60.0) {
            return bad(format!("dt = {} (0 < dt <= 1/60)", self.dt));
        }
        if !(self.length_unit > 0.0 && self.length_unit.is_finite()) {
            return bad(format!("length_unit = {}", self.length_unit));
        }
        if self.solver_iterations == 0 {
            return bad("solver_iterations = 0".into());
        }
        let min = tasklevel_task::reward::MIN_TARGET;
        if !(min..=1.0).contains(&self.target) {
            return bad(format!("target = {} ({min}..=1)", self.target));
        }
        tasklevel_task::validate_target_changes(&self.target_changes).or_else(bad)?;
        tasklevel_task::validate_weight_changes(self.reward, &self.reward_changes).or_else(bad)?;
        if !(0.0..=1.0).contains(&self.spill_limit) {
            return bad(format!("spill_limit = {} (0..=1)", self.spill_limit));
        }
        self.variation.validate(self)?;
        self.check_pour_frame()?;
        if !(self.stop_lead >= 0.0 && self.stop_lead <= 2.0) {
            return bad(format!("stop_lead = {} (0..=2 s)", self.stop_lead));
        }
        if !(self.flow_timeout > 0.0 && self.settle_time >= 0.0) {
            return bad("flow_timeout must be > 0 and settle_time >= 0".into());
        }
        if self.record_every == 0 {
            return bad("record_every = 0".into());
        }
        self.bounds
            .validate()
            .map_err(|e| InvalidConfig(e.to_string()))?;
        let s = &self.scene;
        for (name, v) in [
            ("material_mass", s.material_mass),
            ("receiver_mass", s.receiver_mass),
            ("source_mass", s.source_mass),
            ("grip_stiffness", s.grip_stiffness),
            ("move_speed", s.move_speed),
            ("tip_speed", s.tip_speed),
            ("pre_tilt_speed", s.pre_tilt_speed),
            ("tip_more_speed", s.tip_more_speed),
            ("rotate_back_speed", s.rotate_back_speed),
            ("max_tilt_deg", s.max_tilt_deg),
            ("guard_force", s.guard_force),
            ("particle_angular_damping", s.particle_angular_damping),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return bad(format!("scene.{name} = {v} (must be > 0)"));
            }
        }
        if !(0.0..=s.max_tilt_deg).contains(&s.pre_tilt_deg) {
            return bad(format!(
                "scene.pre_tilt_deg = {} (0..=max_tilt_deg)",
                s.pre_tilt_deg
            ));
        }
        if self.strategies.is_empty() {
            return bad("strategies = [] (at least one of \"tip\", \"shake\")".into());
        }
        if self.actions.mode == ActionMode::Fixed
            && !self.strategies.contains(&self.actions.strategy)
        {
            return bad(format!(
                "actions.strategy = \"{}\" is not among strategies",
                self.actions.strategy
            ));
        }
        if !(s.shake_tilt_deg > 0.0 && s.shake_tilt_deg <= s.max_tilt_deg) {
            return bad(format!(
                "scene.shake_tilt_deg = {} (0 < shake_tilt_deg <= max_tilt_deg)",
                s.shake_tilt_deg
            ));
        }
        if s.particle_soft_ccd < 0.0 || s.min_flow_rate < 0.0 {
            return bad("scene: particle_soft_ccd and min_flow_rate must be >= 0".into());
        }
        if s.grip_damping < 0.0 || s.particle_friction < 0.0 || s.particle_restitution < 0.0 {
            return bad("scene: damping, friction and restitution must be >= 0".into());
        }
        let [lo, hi] = s.grasp_range;
        if !((0.012..0.09).contains(&lo) && lo < hi && hi <= 0.09) {
            return bad(format!(
                "scene.grasp_range = [{lo}, {hi}] (0.012 <= lo < hi <= 0.09 m: the fingers \
                 must grasp the 8 cm cup)"
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn defaults_round_trip_and_unknown_keys_fail() {
        let d = SimConfig::default();
        let t = d.to_toml();
        assert_eq!(SimConfig::parse(&t, "t").unwrap(), d);
        assert!(SimConfig::parse("partikles = 3", "t").is_err());
        assert!(SimConfig::parse("[scene]\nfoo = 1", "t").is_err());
        let c = SimConfig::parse("particles = 1000\nfeature_set = \"redundant\"", "t").unwrap();
        assert_eq!(c.particles, 1000);
        assert!((c.particle_radius() - 0.0025198).abs() < 1e-6);
        assert!(SimConfig::parse("target = 2.0", "t").is_err());
        let c = SimConfig::parse("[scene]\ngrasp_range = [0.03, 0.07]", "t").unwrap();
        assert_eq!(c.scene.grasp_range, [0.03, 0.07]);
        for bad in ["[0.07, 0.03]", "[0.0, 0.05]", "[0.03, 0.2]"] {
            let err = SimConfig::parse(&format!("[scene]\ngrasp_range = {bad}"), "t")
                .unwrap_err()
                .to_string();
            assert!(err.contains("grasp_range"), "{bad}: {err}");
        }
    }

    #[test]
    fn example_file_parses() {
        let text = include_str!("../simulator.example.toml");
        assert_eq!(
            SimConfig::parse(text, "example").unwrap(),
            SimConfig::default()
        );
    }
}
