//! The entry points ([`run_episode`], [`run_episode_with`], [`run_episode_io`]) and the
//! runner that drives the scene through the stages: grasp, move to the pouring point,
//! flow control (tipping or shaking about the lip, `episode/schedule.rs`) and settle.

use super::io::Split;
use super::schedule::{FlowSchedule, FlowSignal};
use super::{
    ActionSource, BoxError, EpisodeIo, EpisodeSummary, StopReason, Transition, TransitionSink,
};
use crate::config::SimConfig;
use crate::flow::FlowMonitor;
use crate::record::Recorder;
use crate::scene::{Counts, Scene, SceneError, pitch};
use crate::variation::EpisodeSetup;
use rapier3d::prelude::*;
use std::path::Path;
use std::time::{Duration, Instant};
use tasklevel_episode::EpisodeRecord;
use tasklevel_task::{
    ActionBounds, FlowStats, NUM_STATES, PourFrame, RawObservation, Reward, Strategy, SubProcess,
    TaskError, features,
};

/// Errors of an episode.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The scene could not be built.
    #[error(transparent)]
    Scene(#[from] SceneError),
    /// Feature computation or reward failed (non-finite observation).
    #[error(transparent)]
    Task(#[from] TaskError),
    /// The action source failed.
    #[error("action source: {0}")]
    Action(BoxError),
    /// The transition sink failed.
    #[error("transition sink: {0}")]
    Sink(BoxError),
    /// Recording failed.
    #[error("recording: {0}")]
    Record(#[from] std::io::Error),
}

/// Options of one episode beyond the config.
#[derive(Debug, Clone, Default)]
pub struct EpisodeOptions<'a> {
    /// Episode index (for messages and sinks).
    pub index: u64,
    /// Write per-frame positions into this directory.
    pub record_dir: Option<&'a Path>,
}

/// Runs one episode with `seed` (episode index 0, no recording).
pub fn run_episode(
    cfg: &SimConfig,
    seed: u64,
    source: &mut dyn ActionSource,
    sink: &mut dyn TransitionSink,
) -> Result<EpisodeSummary, SimError> {
    run_episode_with(cfg, seed, &EpisodeOptions::default(), source, sink)
}

/// Runs one episode with options.
pub fn run_episode_with(
    cfg: &SimConfig,
    seed: u64,
    opts: &EpisodeOptions<'_>,
    source: &mut dyn ActionSource,
    sink: &mut dyn TransitionSink,
) -> Result<EpisodeSummary, SimError> {
    run_episode_io(cfg, seed, opts, &mut Split { source, sink })
}

/// Runs one episode talking to a single [`EpisodeIo`] (e.g. a bus client).
pub fn run_episode_io(
    cfg: &SimConfig,
    seed: u64,
    opts: &EpisodeOptions<'_>,
    io: &mut dyn EpisodeIo,
) -> Result<EpisodeSummary, SimError> {
    let wall = Instant::now();
    let setup = cfg.setup(seed);
    let scene = Scene::new(cfg, &setup, seed)?;
    let recorder = match opts.record_dir {
        Some(dir) => Some(Recorder::create(dir, &scene, cfg)?),
        None => None,
    };
    let reward = Reward {
        target: setup.context.target,
        weights: cfg.reward,
    };
    io.begin(opts.index, &reward).map_err(SimError::Action)?;
    let mut ep = Runner::new(cfg, &setup, scene, recorder);
    let result = ep.run(opts.index, io);
    if let Some(r) = ep.recorder.take() {
        r.finish()?;
    }
    let (states, actions, counts, raw, stop_reason) = result?;
    let x4 = &raw[NUM_STATES - 1];
    let ret = reward.of_amounts(x4.poured, x4.spilled)?;
    let total = ep.scene.particles.len();
    let conserved = counts
        .iter()
        .all(|c| c.lost == 0 && c.in_walls == 0 && c.accounted() == total);
    let summary = EpisodeSummary {
        record: EpisodeRecord {
            episode: opts.index,
            ret,
            poured: x4.poured,
            spilled: x4.spilled,
            target: reward.target,
            weights: reward.weights,
            initial_state: states.first().cloned().unwrap_or_default(),
            duration: ep.scene.time,
            wall_time: wall.elapsed().as_secs_f64(),
            particles_conserved: conserved,
            actions,
            aborted: false,
            strategy: ep.strategy,
        },
        seed,
        states,
        counts,
        raw,
        stop_reason,
        strategy: ep.strategy,
        guard_stopped: ep.guard_stopped,
        lip_deviation: ep.lip_deviation,
        spill_at_stop: ep.spill_at_stop,
        physics_time: ep.physics_time.as_secs_f64(),
    };
    io.episode_end(&summary).map_err(SimError::Sink)?;
    Ok(summary)
}

type RunOutput = (
    Vec<Vec<f64>>,
    Vec<Vec<f64>>,
    Vec<Counts>,
    Vec<RawObservation>,
    StopReason,
);

/// Minimum height of the source cup above the table, m: the controller's workspace
/// limit. The cup is kinematic and the table fixed, so nothing else stops the cup from
/// passing through the table and pressing spheres through it.
const TABLE_CLEARANCE: f64 = 0.008;

/// Stage labels in recordings.
pub const STAGE_LABELS: [&str; 6] = ["fill", "grasp", "move", "flow", "settle", "done"];

struct Runner<'c> {
    cfg: &'c SimConfig,
    /// The target the flow controller stops at (the episode's context's).
    target: f64,
    /// How flow control gets the material out.
    strategy: Strategy,
    scene: Scene,
    recorder: Option<Recorder>,
    stage_label: u8,
    tilt: f64,
    dt: f64,
    steps: u64,
    /// Wall time spent in physics steps.
    physics_time: Duration,
    // Flow tracking.
    track_flow: bool,
    flow: FlowMonitor,
    // Lip servo while tipping about the lip.
    lip_correction: Vec3,
    grip_deflection: f64,
    lip_deviation: f64,
    spill_at_stop: f64,
    // Collision tracking.
    track_collision: bool,
    /// Time the cup or a finger touched the receiver while tracked, s.
    contact_time: f64,
    last_force: f64,
    guard_stopped: bool,
    src_start: Vec3,
    rim_start: Vec3,
    obs: RawObservation,
}

impl<'c> Runner<'c> {
    fn new(
        cfg: &'c SimConfig,
        setup: &EpisodeSetup,
        scene: Scene,
        recorder: Option<Recorder>,
    ) -> Self {
        let n = scene.particles.len();
        Self {
            cfg,
            target: setup.context.target,
            strategy: Strategy::Tip,
            dt: cfg.dt,
            scene,
            recorder,
            stage_label: 0,
            tilt: 0.0,
            steps: 0,
            physics_time: Duration::ZERO,
            track_flow: false,
            flow: FlowMonitor::new(n, FLOW_RATE_WINDOW),
            lip_correction: Vec3::ZERO,
            grip_deflection: 0.0,
            lip_deviation: 0.0,
            spill_at_stop: 0.0,
            track_collision: false,
            contact_time: 0.0,
            last_force: 0.0,
            guard_stopped: false,
            src_start: Vec3::ZERO,
            rim_start: Vec3::ZERO,
            obs: RawObservation {
                context: setup.context,
                ..RawObservation::default()
            },
        }
    }

    fn tick(&mut self) -> Result<(), SimError> {
        let start = Instant::now();
        self.scene.step();
        self.physics_time += start.elapsed();
        self.steps += 1;
        if self.track_collision {
            let imp = self.scene.receiver_contact_impulse();
            self.last_force = imp / self.dt;
            if imp > 0.0 {
                self.contact_time += self.dt;
            }
        }
        if self.track_flow {
            self.flow.update(&self.scene);
        }
        if let Some(rec) = self.recorder.as_mut()
            && self.steps.is_multiple_of(self.cfg.record_every as u64)
        {
            rec.frame(&self.scene, self.stage_label, self.tilt as f32)?;
        }
        Ok(())
    }

    fn hold(&mut self, seconds: f64) -> Result<(), SimError> {
        let n = (seconds / self.dt).round() as usize;
        for _ in 0..n {
            self.tick()?;
        }
        Ok(())
    }

    /// Moves the wrist in a straight line with a smooth (cubic) profile whose peak speed
    /// is `speed`. With `guard`, stops when the receiver contact force exceeds the
    /// guard force; returns whether it stopped.
    fn move_to(&mut self, target: Vec3, speed: f64, guard: bool) -> Result<bool, SimError> {
        let p0 = self.scene.wrist_pose.translation;
        let d = (target - p0).length() as f64;
        let t = (1.5 * d / speed).max(0.05);
        let n = (t / self.dt).ceil().max(1.0) as usize;
        for k in 1..=n {
            let u = k as f32 / n as f32;
            let s = u * u * (3.0 - 2.0 * u);
            self.scene.wrist_pose.translation = p0 + (target - p0) * s;
            self.tick()?;
            if guard && self.last_force > self.cfg.scene.guard_force {
                return Ok(true);
            }
        }
        Ok(false)
    }

    /// Commands the wrist so that the cup is tipped by `theta` about its lip held at
    /// `pivot` (the pouring point), as a robot's pouring controller does. The grip is
    /// compliant, so the cup's tilt differs from the wrist's by the grip's deflection;
    /// the wrist position uses a low-passed estimate of it, and a slow integral of the
    /// lip's position error takes out what remains.
    ///
    /// While the cup or a finger touches the receiver the servo holds still: pushing
    /// the lip toward the point would press the cup into the receiver.
    fn tip_about_lip(&mut self, theta: f64, pivot: Vec3) {
        let arm = self.scene.geom.lip_local() - self.scene.grip_anchor;
        if self.last_force <= 0.0 {
            let deflection = self.scene.source_tilt() - pitch(&self.scene.wrist_pose.rotation);
            self.grip_deflection += DEFLECTION_FILTER * (deflection - self.grip_deflection);
            let err = pivot - self.scene.lip();
            self.lip_correction = (self.lip_correction + err * LIP_SERVO_GAIN)
                .clamp_length_max(LIP_SERVO_MAX_CORRECTION);
        }
        let cup = Rotation::from_rotation_y((theta + self.grip_deflection) as f32);
        self.tilt = theta;
        self.scene.wrist_pose.rotation = Rotation::from_rotation_y(theta as f32);
        self.scene.wrist_pose.translation = pivot - cup * arm + self.lip_correction;
    }

    fn observe_receiver(&mut self) {
        let rim = self.scene.receiver_rim_center();
        let rel = rim - self.src_start;
        self.obs.receiver_center = [rel.x as f64, rel.y as f64, rel.z as f64];
        let pose = self.scene.receiver_pose();
        for (k, c) in self.scene.geom.rcv_corners_local().iter().enumerate() {
            let w = pose.transform_point(*c) - self.src_start;
            self.obs.receiver_corners[k] = [w.x as f64, w.y as f64, w.z as f64];
        }
        let d = rim - self.rim_start;
        self.obs.receiver_displacement = [d.x as f64, d.y as f64];
        let lip = self.scene.lip() - rim;
        self.obs.lip = [lip.x as f64, lip.y as f64, lip.z as f64];
    }

    fn fractions(&self, c: &Counts) -> (f64, f64) {
        let n = self.scene.particles.len().max(1) as f64;
        (c.receiver as f64 / n, c.spilled as f64 / n)
    }

    fn run(&mut self, episode: u64, io: &mut dyn EpisodeIo) -> Result<RunOutput, SimError> {
        let cfg = self.cfg;
        let set = cfg.feature_set;
        let bounds = &cfg.bounds;
        let mut states: Vec<Vec<f64>> = Vec::with_capacity(NUM_STATES);
        let mut actions: Vec<Vec<f64>> = Vec::new();
        let mut counts = Vec::with_capacity(NUM_STATES);
        let mut raws = Vec::with_capacity(NUM_STATES);

        // Fill: the material settles in the source, the receiver on the table.
        self.stage_label = 0;
        self.hold(0.35)?;
        self.src_start = self.scene.source_pose().translation;
        self.rim_start = self.scene.receiver_rim_center();
        self.observe_receiver();
        let x0 = features(set, 0, &self.obs)?;
        io.observed(episode, 0, &self.obs, self.scene.time)
            .map_err(SimError::Sink)?;
        counts.push(self.scene.boundary_counts());
        raws.push(self.obs);
        states.push(x0);

        // Sub-process 0: grasp at height a0 and lift.
        self.stage_label = 1;
        let a0 = stage_actions(io, episode, &states[0], SubProcess::Grasp, bounds)?;
        let g = self.scene.geom;
        let zg = g.grasp_z(a0[0]);
        let src0 = self.scene.source_pose().translation;
        let grasp_point = src0 + Vec3::new(0.0, 0.0, zg as f32);
        let above = Vec3::new(
            grasp_point.x,
            grasp_point.y,
            self.scene.wrist_pose.translation.z,
        );
        self.move_to(above, 0.4, false)?;
        self.move_to(grasp_point, 0.4, false)?;
        let open0 = self.scene.finger_opening;
        let n_close = (0.08 / self.dt).round().max(1.0) as usize;
        for k in 1..=n_close {
            self.scene.finger_opening = open0 * (1.0 - k as f64 / n_close as f64);
            self.tick()?;
        }
        self.scene
            .attach_grip(cfg.scene.grip_stiffness, cfg.scene.grip_damping);
        let lift = grasp_point + Vec3::new(0.0, 0.0, 0.08);
        self.move_to(lift, cfg.scene.move_speed, false)?;
        self.hold(0.15)?;
        let src = self.scene.source_pose();
        let wrist_local = src.inverse_transform_point(self.scene.wrist_pose.translation);
        self.obs.grasp_height = wrist_local.z as f64 / g.src_height;
        self.observe_receiver();
        let x1 = features(set, 1, &self.obs)?;
        io.observed(episode, 1, &self.obs, self.scene.time)
            .map_err(SimError::Sink)?;
        self.emit(io, episode, 0, &states[0], &a0, &x1)?;
        counts.push(self.scene.boundary_counts());
        raws.push(self.obs);
        states.push(x1);
        actions.push(a0);

        // Sub-process 1: move the lip to the pouring point a1, approaching from above.
        self.stage_label = 2;
        let a1 = stage_actions(io, episode, &states[1], SubProcess::MoveToPour, bounds)?;
        let rim = self.scene.receiver_rim_center();
        let mut lip_target = match cfg.pour_frame {
            PourFrame::Receiver => rim + Vec3::new(a1[0] as f32, 0.0, a1[1] as f32),
            // x from the source's start, z above the table (z = 0), y the receiver's.
            PourFrame::Table => Vec3::new(self.src_start.x + a1[0] as f32, rim.y, a1[1] as f32),
        };
        // A pouring point so low that the upright cup would reach into the table (the
        // source cup is taller than the receiver) is raised to the workspace limit.
        lip_target.z += self.scene.table_intrusion(lip_target, 0.0, TABLE_CLEARANCE);
        // Offset from the wrist to the lip in the upright cup.
        let lip_off = g.lip_local() - wrist_local;
        let wrist_target = lip_target - lip_off;
        let safe_z = (rim.z + 0.04 + wrist_local.z).max(wrist_target.z + 0.03);
        self.track_collision = true;
        let cur = self.scene.wrist_pose.translation;
        let speed = cfg.scene.move_speed;
        self.move_to(Vec3::new(cur.x, cur.y, safe_z.max(cur.z)), speed, false)?;
        self.move_to(
            Vec3::new(wrist_target.x, wrist_target.y, safe_z.max(cur.z)),
            speed,
            false,
        )?;
        self.guard_stopped = self.move_to(wrist_target, 0.5 * speed, true)?;
        if self.guard_stopped {
            // Collision detected: back off upwards a little, as a robot would.
            let up = self.scene.wrist_pose.translation + Vec3::new(0.0, 0.0, 0.01);
            self.move_to(up, 0.1, false)?;
        }
        self.hold(0.25)?;
        self.track_collision = false;
        // The contact impulse against a heavy receiver standing on the table is a solver
        // artefact (the kinematic gripper has infinite mass): one step can report
        // hundreds of N. How long the contact lasted is what a robot's force sensor
        // reliably tells, and it stays bounded by the move.
        self.obs.collision = self.contact_time;
        self.observe_receiver();
        let x2 = features(set, 2, &self.obs)?;
        io.observed(episode, 2, &self.obs, self.scene.time)
            .map_err(SimError::Sink)?;
        self.emit(io, episode, 1, &states[1], &a1, &x2)?;
        counts.push(self.scene.boundary_counts());
        raws.push(self.obs);
        states.push(x2);
        actions.push(a1);

        // Sub-process 2: flow control, by the episode's strategy.
        self.stage_label = 3;
        self.strategy = io.strategy(episode, &states[2]).map_err(SimError::Action)?;
        if !cfg.strategies.contains(&self.strategy) {
            return Err(SimError::Action(
                format!(
                    "asked to pour by {}, which is not among this robot's strategies {:?}",
                    self.strategy,
                    cfg.strategies.iter().map(|s| s.name()).collect::<Vec<_>>()
                )
                .into(),
            ));
        }
        let flow_sub = self.strategy.chain()[2];
        let a2 = match flow_sub {
            SubProcess::Shake => stage_actions(io, episode, &states[2], flow_sub, bounds)?,
            _ => Vec::new(),
        };
        let stop = self.flow_control(FlowSchedule::new(self.strategy, &a2, &cfg.scene))?;
        let rim = self.scene.receiver_rim_center();
        let c = self.scene.boundary_counts();
        let n = self.scene.particles.len().max(1) as f64;
        let points = self.flow.crossing_points();
        let lip = self.scene.lip() - rim;
        self.obs.flow = FlowStats::from_points(
            1.0 - c.source as f64 / n,
            &points,
            [lip.x as f64, lip.y as f64],
        );
        self.observe_receiver();
        let x3 = features(set, 3, &self.obs)?;
        io.observed(episode, 3, &self.obs, self.scene.time)
            .map_err(SimError::Sink)?;
        self.emit(io, episode, flow_sub.index(), &states[2], &a2, &x3)?;
        counts.push(c);
        raws.push(self.obs);
        states.push(x3);
        if !a2.is_empty() {
            // Actions are kept by sub-process id: shaking's is 4.
            actions.resize(flow_sub.index(), Vec::new());
            actions.push(a2);
        }

        // Sub-process 3: flow to amounts (settle).
        self.stage_label = 4;
        self.hold(cfg.settle_time)?;
        let c = self.scene.boundary_counts();
        let (poured, spilled) = self.fractions(&c);
        self.obs.poured = poured;
        self.obs.spilled = spilled;
        self.observe_receiver();
        let x4 = features(set, 4, &self.obs)?;
        io.observed(episode, 4, &self.obs, self.scene.time)
            .map_err(SimError::Sink)?;
        self.emit(io, episode, 3, &states[3], &[], &x4)?;
        counts.push(c);
        raws.push(self.obs);
        states.push(x4);
        self.stage_label = 5;
        Ok((states, actions, counts, raws, stop))
    }

    fn emit(
        &self,
        io: &mut dyn EpisodeIo,
        episode: u64,
        stage: usize,
        x: &[f64],
        a: &[f64],
        y: &[f64],
    ) -> Result<(), SimError> {
        let t = Transition {
            episode,
            stage,
            x: x.to_vec(),
            a: a.to_vec(),
            y: y.to_vec(),
            sim_time: self.scene.time,
        };
        io.transition(&t).map_err(SimError::Sink)
    }

    /// Runs `schedule` (tipping or shaking) about the lip until the forecast of what
    /// ends up in the receiver reaches the target, the spill limit, a timeout, or
    /// nothing more coming out; winds a shake down to the middle of its stroke and
    /// rotates back about the lip.
    fn flow_control(&mut self, mut schedule: FlowSchedule) -> Result<StopReason, SimError> {
        let cfg = self.cfg;
        let sc = &cfg.scene;
        let mut pivot = self.scene.lip();
        self.flow = FlowMonitor::new(self.scene.particles.len(), FLOW_RATE_WINDOW);
        self.track_flow = true;
        // Contacts with the receiver while tipping lift the pouring point (the
        // original's height control) instead of pushing the receiver over.
        self.track_collision = true;
        self.last_force = 0.0;
        let start = self.scene.time;
        let mut offset = 0.0;
        let mut left_before = 0;
        let stop = loop {
            if let Some(reason) = self.stop_reason(start) {
                break reason;
            }
            let signal = FlowSignal {
                any_left: self.flow.left_count() > 0,
                flowing: !self.flow.rate_known(self.scene.time)
                    || self.flow.rate() >= sc.min_flow_rate,
                left_this_step: self.flow.left_count() > left_before,
            };
            left_before = self.flow.left_count();
            let touching = self.last_force > sc.guard_force;
            let mut theta = if touching {
                pivot.z += (LIFT_ON_CONTACT_SPEED * self.dt) as f32;
                self.tilt
            } else {
                let (theta, next_offset) = schedule.next(self.tilt, signal, self.dt);
                offset = next_offset;
                theta
            };
            // Kinematic safety: never tip the cup into the table.
            let at_limit = theta > self.tilt
                && self.scene.cup_min_z_tipped_about(pivot, theta) < TABLE_CLEARANCE;
            if at_limit {
                theta = self.tilt;
            }
            if schedule.idle_too_long(theta, at_limit, signal, self.dt) {
                break StopReason::Empty;
            }
            let target = self.shaken(pivot, theta, offset);
            self.tip_about_lip(theta, target);
            self.tick()?;
            if self.steps.is_multiple_of(6) {
                tracing::trace!(
                    t = format!("{:.3}", self.scene.time - start),
                    tilt_deg = format!("{:.1}", theta.to_degrees()),
                    offset_mm = format!("{:.1}", offset * 1e3),
                    left = self.flow.left_count(),
                    rate = format!("{:.3}", self.flow.rate()),
                    spill = format!("{:.3}", self.flow.spilled_fraction(&self.scene)),
                    forecast = format!(
                        "{:.3}",
                        self.flow.forecast_poured(&self.scene, cfg.stop_lead)
                    ),
                    "flow control"
                );
            }
            let dev = (self.scene.lip() - target).length() as f64;
            self.lip_deviation = self.lip_deviation.max(dev);
        };
        self.spill_at_stop = self.flow.spilled_fraction(&self.scene);
        while let Some(offset) = schedule.wind_down(self.dt) {
            let target = self.shaken(pivot, self.tilt, offset);
            self.tip_about_lip(self.tilt, target);
            self.tick()?;
        }
        let mut theta = self.tilt;
        while theta > 0.0 {
            if self.last_force > sc.guard_force {
                pivot.z += (LIFT_ON_CONTACT_SPEED * self.dt) as f32;
            } else {
                theta = (theta - sc.rotate_back_speed * self.dt).max(0.0);
            }
            // Righting the cup about a low lip swings its bottom down: lift the lip
            // rather than press the cup into the table.
            pivot.z += self.scene.table_intrusion(pivot, theta, TABLE_CLEARANCE);
            self.tip_about_lip(theta, pivot);
            self.tick()?;
        }
        self.track_collision = false;
        self.last_force = 0.0;
        self.hold(0.1)?;
        Ok(stop)
    }

    /// The lip's commanded point: `pivot` moved by `offset` along the axis of the cup
    /// tipped by `theta`, and lifted where that would put the cup into the table.
    fn shaken(&self, pivot: Vec3, theta: f64, offset: f64) -> Vec3 {
        if offset == 0.0 {
            return pivot;
        }
        let axis = Rotation::from_rotation_y(theta as f32) * Vec3::Z;
        let mut p = pivot + axis * offset as f32;
        p.z += self.scene.table_intrusion(p, theta, TABLE_CLEARANCE);
        p
    }

    /// Why flow control should stop now, if it should.
    fn stop_reason(&self, start: f64) -> Option<StopReason> {
        let cfg = self.cfg;
        if self.flow.forecast_poured(&self.scene, cfg.stop_lead) >= self.target {
            Some(StopReason::Target)
        } else if self.flow.spilled_fraction(&self.scene) >= cfg.spill_limit {
            Some(StopReason::SpillLimit)
        } else if self.scene.time - start >= cfg.flow_timeout {
            Some(StopReason::Timeout)
        } else {
            None
        }
    }
}

/// The actions `io` chooses for decision stage `sub` from `state`, checked to be as many
/// as the stage takes and clamped into the bounds.
fn stage_actions(
    io: &mut dyn EpisodeIo,
    episode: u64,
    state: &[f64],
    sub: SubProcess,
    bounds: &ActionBounds,
) -> Result<Vec<f64>, SimError> {
    let what = match sub {
        SubProcess::Grasp => "a0",
        SubProcess::MoveToPour => "a1",
        SubProcess::Shake => "a2",
        SubProcess::FlowControl | SubProcess::FlowToAmounts => {
            unreachable!("{} takes no actions", sub.name())
        }
    };
    let stage = sub.index();
    let expected = bounds.of(sub).0.len();
    let mut a = io
        .actions(episode, stage, state)
        .map_err(SimError::Action)?;
    if a.len() != expected {
        return Err(TaskError::Dim {
            what,
            expected,
            got: a.len(),
        }
        .into());
    }
    bounds.clamp(sub, &mut a);
    Ok(a)
}

/// Window over which the outflow rate is measured, s.
const FLOW_RATE_WINDOW: f64 = 0.15;
/// Per-step gain of the low-pass estimate of the grip's deflection.
const DEFLECTION_FILTER: f64 = 0.05;
/// Per-step gain of the lip position error integral.
const LIP_SERVO_GAIN: f32 = 0.02;
/// Largest correction the lip servo applies, m.
const LIP_SERVO_MAX_CORRECTION: f32 = 0.02;
/// How fast the pouring point rises while the cup touches the receiver, m/s.
const LIFT_ON_CONTACT_SPEED: f64 = 0.05;
