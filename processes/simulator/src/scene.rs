//! The rapier3d scene: table, heavy dynamic receiver cup, source cup held by a
//! kinematic two-finger gripper through a compliant revolute grip, and the spheres.
//!
//! Frame: z up, SI units, gravity −9.81; the source cup starts on the table at the
//! origin, the receiver stands at +x. Each cup's body origin is the centre of its outer
//! bottom face. rapier uses f32 glam types; this module converts to f64 at its edge.

use crate::config::SimConfig;
use crate::variation::EpisodeSetup;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rapier3d::prelude::*;

/// Errors while building the scene.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    /// The spheres do not fit into the source cup.
    #[error("{n} spheres of radius {r} m do not fit into the source cup (at most {max})")]
    TooManyParticles {
        /// Requested count.
        n: usize,
        /// Radius.
        r: f64,
        /// How many fit.
        max: usize,
    },
}

/// Fixed scene geometry, m. Walls are 6 mm (≥ 5 mm keeps spheres from tunnelling).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Geometry {
    /// Source cup outer half width (square cup).
    pub src_half: f64,
    /// Source cup outer height.
    pub src_height: f64,
    /// Wall and bottom thickness of both cups.
    pub wall: f64,
    /// Receiver outer half width.
    pub rcv_half: f64,
    /// Receiver outer height (rim height above the table).
    pub rcv_height: f64,
    /// Finger thickness (along x, the pouring direction).
    pub finger_thick: f64,
    /// Finger half height.
    pub finger_half_height: f64,
    /// Finger half width (along y).
    pub finger_half_width: f64,
    /// Finger centre height above the source bottom at grasp ratio 0 and 1.
    pub grasp_range: [f64; 2],
    /// Finger opening clearance when open.
    pub finger_open: f64,
}

impl Default for Geometry {
    fn default() -> Self {
        Self {
            src_half: 0.036,
            src_height: 0.08,
            wall: 0.006,
            rcv_half: 0.051,
            rcv_height: 0.07,
            finger_thick: 0.01,
            finger_half_height: 0.012,
            finger_half_width: 0.041,
            grasp_range: [0.012, 0.086],
            finger_open: 0.012,
        }
    }
}

impl Geometry {
    /// Finger centre height above the source bottom for grasp ratio `a0`.
    pub fn grasp_z(&self, a0: f64) -> f64 {
        self.grasp_range[0] + a0.clamp(0.0, 1.0) * (self.grasp_range[1] - self.grasp_range[0])
    }
    /// The lip (top of the front wall, outer edge, mid width) in the source frame.
    pub fn lip_local(&self) -> Vec3 {
        Vec3::new(self.src_half as f32, 0.0, self.src_height as f32)
    }
    /// The four rim corners of the receiver in its frame.
    pub fn rcv_corners_local(&self) -> [Vec3; 4] {
        let a = self.rcv_half as f32;
        let h = self.rcv_height as f32;
        [
            Vec3::new(-a, -a, h),
            Vec3::new(a, -a, h),
            Vec3::new(a, a, h),
            Vec3::new(-a, a, h),
        ]
    }
}

/// The lattice the spheres start in: spacing 4 % above their diameter.
struct Lattice {
    spacing: f64,
    per_row: usize,
}

impl Lattice {
    fn new(radius: f64, inner_half: f64) -> Self {
        let spacing = 2.0 * radius * 1.04;
        let per_row = ((2.0 * inner_half - 2.0 * radius) / spacing)
            .floor()
            .max(-1.0)
            + 1.0;
        Self {
            spacing,
            per_row: per_row as usize,
        }
    }
}

/// How many spheres of `radius` the starting lattice fits into a square cup of inner
/// half-width `inner_half` and inner height `inner_height`.
pub fn lattice_capacity(radius: f64, inner_half: f64, inner_height: f64) -> usize {
    let l = Lattice::new(radius, inner_half);
    let layers = ((inner_height - 2.0 * radius) / l.spacing)
        .floor()
        .max(-1.0)
        + 1.0;
    l.per_row * l.per_row * layers as usize
}

/// Rotation angle about y of `rot`, rad (from where it sends the x axis; exact for a
/// pure rotation about y, the dominant part otherwise).
pub fn pitch(rot: &Rotation) -> f64 {
    let x = *rot * Vec3::X;
    f64::from((-x.z).atan2(x.x))
}

/// Collision groups.
const G_TABLE: Group = Group::GROUP_1;
const G_RCV: Group = Group::GROUP_2;
const G_SRC: Group = Group::GROUP_3;
const G_FINGER: Group = Group::GROUP_4;
const G_PART: Group = Group::GROUP_5;

fn groups(member: Group, filter: Group) -> InteractionGroups {
    InteractionGroups::new(member, filter, InteractionTestMode::And)
}

/// Where a particle is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Place {
    /// Inside the source cup.
    Source,
    /// Inside the receiver.
    Receiver,
    /// Outside both and still moving.
    Flight,
    /// Outside both and at rest (or on the table).
    Spilled,
    /// Non-finite or below the table plane outside both cups (tunnelled).
    Lost,
}

/// Counts of particles by place.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct Counts {
    /// In the source.
    pub source: usize,
    /// In the receiver.
    pub receiver: usize,
    /// In flight.
    pub flight: usize,
    /// Spilled.
    pub spilled: usize,
    /// Lost (should be 0).
    pub lost: usize,
    /// Sphere centres inside a wall, cup bottom or the table (tunnelled; should be 0).
    /// Counted only at stage boundaries (see [`Scene::boundary_counts`]).
    pub in_walls: usize,
}

impl Counts {
    /// Sum of the four legitimate places.
    pub fn accounted(&self) -> usize {
        self.source + self.receiver + self.flight + self.spilled
    }
}

/// The physics world and handles of its parts.
pub struct Scene {
    /// rapier state.
    pub world: PhysicsWorld,
    /// Geometry.
    pub geom: Geometry,
    /// Sphere radius, m.
    pub radius: f64,
    /// Source cup body (dynamic).
    pub source: RigidBodyHandle,
    /// Source cup colliders.
    pub source_colliders: Vec<ColliderHandle>,
    /// Receiver body (dynamic, heavy).
    pub receiver: RigidBodyHandle,
    /// Receiver colliders.
    pub receiver_colliders: Vec<ColliderHandle>,
    /// Wrist (kinematic, no collider): the grip's pivot.
    pub wrist: RigidBodyHandle,
    /// Front (+x, lip side) and back finger bodies (kinematic).
    pub fingers: [RigidBodyHandle; 2],
    /// Finger colliders.
    pub finger_colliders: [ColliderHandle; 2],
    /// Wall colliders whose interior no sphere may enter (cups and table).
    pub solid_colliders: Vec<ColliderHandle>,
    /// The spheres.
    pub particles: Vec<RigidBodyHandle>,
    /// The grip joint once grasped.
    pub grip: Option<ImpulseJointHandle>,
    /// The grip point in the source cup's frame (set by [`Scene::attach_grip`]).
    pub grip_anchor: Vec3,
    /// Commanded wrist pose (applied at every step).
    pub wrist_pose: Pose,
    /// Finger opening beyond contact, m (0 = closed on the cup).
    pub finger_opening: f64,
    /// Simulated time, s.
    pub time: f64,
}

impl std::fmt::Debug for Scene {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Scene")
            .field("particles", &self.particles.len())
            .field("radius", &self.radius)
            .field("time", &self.time)
            .finish_non_exhaustive()
    }
}

fn cup_colliders(half: f32, height: f32, wall: f32, density: f32) -> Vec<ColliderBuilder> {
    let t = wall;
    let hz = (height - t) / 2.0;
    let zc = t + hz;
    vec![
        ColliderBuilder::cuboid(half, half, t / 2.0).translation(Vec3::new(0.0, 0.0, t / 2.0)),
        ColliderBuilder::cuboid(t / 2.0, half, hz).translation(Vec3::new(half - t / 2.0, 0.0, zc)),
        ColliderBuilder::cuboid(t / 2.0, half, hz).translation(Vec3::new(
            -(half - t / 2.0),
            0.0,
            zc,
        )),
        ColliderBuilder::cuboid(half - t, t / 2.0, hz).translation(Vec3::new(
            0.0,
            half - t / 2.0,
            zc,
        )),
        ColliderBuilder::cuboid(half - t, t / 2.0, hz).translation(Vec3::new(
            0.0,
            -(half - t / 2.0),
            zc,
        )),
    ]
    .into_iter()
    .map(|c| c.density(density).friction(0.5).restitution(0.05))
    .collect()
}

fn cup_volume(half: f64, height: f64, wall: f64) -> f64 {
    let outer = (2.0 * half).powi(2) * height;
    let inner = (2.0 * (half - wall)).powi(2) * (height - wall);
    outer - inner
}

impl Scene {
    /// Builds the scene an episode was dealt (receiver position, cup sizes, grains) with
    /// the spheres in a lattice (seeded jitter) inside the source cup.
    pub fn new(cfg: &SimConfig, setup: &EpisodeSetup, seed: u64) -> Result<Self, SceneError> {
        let geom = setup.geometry;
        let [rx, ry] = setup.receiver;
        let material = &setup.context;
        let r = material.grain_radius;
        let mut world = PhysicsWorld::new();
        world.gravity = Vec3::new(0.0, 0.0, -9.81);
        let ip = &mut world.integration_parameters;
        ip.dt = cfg.dt as f32;
        ip.length_unit = cfg.length_unit as f32;
        ip.num_solver_iterations = cfg.solver_iterations;

        // Table: large enough that nothing falls off it, top at z = 0.
        let table_body = world.insert_body(RigidBodyBuilder::fixed());
        let table = world.insert_collider(
            ColliderBuilder::cuboid(1.5, 1.5, 0.05)
                .translation(Vec3::new(0.2, 0.0, -0.05))
                .friction(0.6)
                .collision_groups(groups(G_TABLE, G_RCV | G_SRC | G_PART)),
            Some(table_body),
        );

        let (sh, sht, w) = (geom.src_half, geom.src_height, geom.wall);
        let src_density = (cfg.scene.source_mass / cup_volume(sh, sht, w)) as f32;
        let source = world.insert_body(
            RigidBodyBuilder::dynamic()
                .soft_ccd_prediction(0.01)
                .can_sleep(false),
        );
        let mut source_colliders = Vec::new();
        for c in cup_colliders(sh as f32, sht as f32, w as f32, src_density) {
            source_colliders.push(world.insert_collider(
                c.collision_groups(groups(G_SRC, G_TABLE | G_RCV | G_PART)),
                Some(source),
            ));
        }

        let (rh, rht) = (geom.rcv_half, geom.rcv_height);
        let rcv_density = (cfg.scene.receiver_mass / cup_volume(rh, rht, w)) as f32;
        let receiver = world.insert_body(
            RigidBodyBuilder::dynamic().translation(Vec3::new(rx as f32, ry as f32, 0.0)),
        );
        let mut receiver_colliders = Vec::new();
        for c in cup_colliders(rh as f32, rht as f32, w as f32, rcv_density) {
            receiver_colliders.push(world.insert_collider(
                c.collision_groups(groups(G_RCV, G_TABLE | G_SRC | G_FINGER | G_PART)),
                Some(receiver),
            ));
        }

        // Gripper: parked above the source, fingers open.
        let wrist_pose = Pose::from_translation(Vec3::new(0.0, 0.0, (sht + 0.03) as f32));
        let wrist =
            world.insert_body(RigidBodyBuilder::kinematic_position_based().pose(wrist_pose));
        let mut fingers = Vec::new();
        let mut finger_colliders = Vec::new();
        for _ in 0..2 {
            let f = world.insert_body(RigidBodyBuilder::kinematic_position_based());
            let c = world.insert_collider(
                ColliderBuilder::cuboid(
                    (geom.finger_thick / 2.0) as f32,
                    geom.finger_half_width as f32,
                    geom.finger_half_height as f32,
                )
                .friction(0.5)
                .collision_groups(groups(G_FINGER, G_RCV | G_PART)),
                Some(f),
            );
            fingers.push(f);
            finger_colliders.push(c);
        }
        let fingers = [fingers[0], fingers[1]];
        let finger_colliders = [finger_colliders[0], finger_colliders[1]];

        // Spheres in a lattice inside the source.
        let inner = sh - w;
        let Lattice { spacing, per_row } = Lattice::new(r, inner);
        let per_layer = per_row * per_row;
        let n = setup.particles;
        let max = lattice_capacity(r, inner, sht - w);
        if n > max {
            return Err(SceneError::TooManyParticles { n, r, max });
        }
        let mut rng = StdRng::seed_from_u64(seed ^ 0x5eed_0f5a_1100);
        // The material's density is the base config's (its mass over its grains), so more
        // grains are more material and larger grains heavier ones.
        let sphere_volume = |r: f64| 4.0 / 3.0 * std::f64::consts::PI * r.powi(3);
        let density = (cfg.scene.material_mass
            / (cfg.particles.max(1) as f64 * sphere_volume(cfg.particle_radius())))
            as f32;
        let x0 = -inner + r;
        let mut particles = Vec::with_capacity(n);
        for k in 0..n {
            let layer = k / per_layer;
            let i = (k % per_layer) / per_row;
            let j = k % per_row;
            let jitter = 0.02 * r;
            let p = Vec3::new(
                (x0 + i as f64 * spacing + rng.random_range(-jitter..jitter)) as f32,
                (x0 + j as f64 * spacing + rng.random_range(-jitter..jitter)) as f32,
                (w + r * 1.02 + layer as f64 * spacing) as f32,
            );
            let b = world.insert_body(
                RigidBodyBuilder::dynamic()
                    .translation(p)
                    // Rolling resistance of grains: spheres would roll off the table.
                    .angular_damping(cfg.scene.particle_angular_damping as f32)
                    .soft_ccd_prediction((cfg.scene.particle_soft_ccd * r) as f32),
            );
            world.insert_collider(
                ColliderBuilder::ball(r as f32)
                    .density(density)
                    .friction(material.grain_friction as f32)
                    .restitution(material.grain_restitution as f32)
                    .collision_groups(groups(G_PART, G_TABLE | G_RCV | G_SRC | G_FINGER | G_PART)),
                Some(b),
            );
            particles.push(b);
        }

        let mut solid_colliders = source_colliders.clone();
        solid_colliders.extend(&receiver_colliders);
        solid_colliders.push(table);
        let mut scene = Self {
            world,
            geom,
            radius: r,
            source,
            source_colliders,
            receiver,
            receiver_colliders,
            wrist,
            fingers,
            finger_colliders,
            solid_colliders,
            particles,
            grip: None,
            grip_anchor: Vec3::ZERO,
            wrist_pose,
            finger_opening: geom.finger_open,
            time: 0.0,
        };
        scene.place_fingers(true);
        Ok(scene)
    }

    fn finger_poses(&self) -> [Pose; 2] {
        let off = (self.geom.src_half + self.geom.finger_thick / 2.0 + self.finger_opening) as f32;
        [
            self.wrist_pose * Pose::from_translation(Vec3::new(off, 0.0, 0.0)),
            self.wrist_pose * Pose::from_translation(Vec3::new(-off, 0.0, 0.0)),
        ]
    }

    /// Sets the kinematic targets of the wrist and fingers (`teleport` sets the pose
    /// directly, for the initial placement).
    fn place_fingers(&mut self, teleport: bool) {
        let poses = self.finger_poses();
        let wp = self.wrist_pose;
        if let Some(b) = self.world.bodies.get_mut(self.wrist) {
            if teleport {
                b.set_position(wp, true);
            } else {
                b.set_next_kinematic_position(wp);
            }
        }
        for (h, p) in self.fingers.iter().zip(poses) {
            if let Some(b) = self.world.bodies.get_mut(*h) {
                if teleport {
                    b.set_position(p, true);
                } else {
                    b.set_next_kinematic_position(p);
                }
            }
        }
    }

    /// Advances the simulation by one step with the commanded gripper pose.
    pub fn step(&mut self) {
        self.place_fingers(false);
        self.world.step();
        self.time += self.world.integration_parameters.dt as f64;
    }

    /// Attaches the source cup to the wrist with a compliant revolute grip about y at
    /// the wrist's current position.
    pub fn attach_grip(&mut self, stiffness: f64, damping: f64) {
        let Some(src) = self.world.bodies.get(self.source) else {
            return;
        };
        let anchor2 = src
            .position()
            .inverse_transform_point(self.wrist_pose.translation);
        self.grip_anchor = anchor2;
        let joint = RevoluteJointBuilder::new(Vec3::Y)
            .local_anchor1(Vec3::ZERO)
            .local_anchor2(anchor2)
            .motor_model(MotorModel::ForceBased)
            .motor_position(0.0, stiffness as f32, damping as f32)
            .limits([-0.6, 0.6])
            .contacts_enabled(false);
        let h = self
            .world
            .impulse_joints
            .insert(self.wrist, self.source, joint, true);
        self.grip = Some(h);
    }

    /// Lowest z of the source cup's outer corners if the cup were tipped by `theta`
    /// about its lip held at `pivot` (rigid grip assumed): the controller's
    /// table-clearance check.
    pub fn cup_min_z_tipped_about(&self, pivot: Vec3, theta: f64) -> f64 {
        let rot = Rotation::from_rotation_y(theta as f32);
        let (a, h) = (self.geom.src_half as f32, self.geom.src_height as f32);
        let lip = self.geom.lip_local();
        let mut lo = f32::INFINITY;
        for x in [-a, a] {
            for z in [0.0, h] {
                lo = lo.min(pivot.z + (rot * (Vec3::new(x, 0.0, z) - lip)).z);
            }
        }
        lo as f64
    }

    /// How far (m, ≥ 0) the pivot must rise so that the cup tipped by `theta` about it
    /// keeps `clearance` above the table.
    pub fn table_intrusion(&self, pivot: Vec3, theta: f64, clearance: f64) -> f32 {
        (clearance - self.cup_min_z_tipped_about(pivot, theta)).max(0.0) as f32
    }

    /// Tilt of the source cup about y (its pitch), rad; positive tips the lip side down.
    pub fn source_tilt(&self) -> f64 {
        pitch(&self.source_pose().rotation)
    }

    /// Pose of a body (identity if the handle is stale, which cannot happen here).
    pub fn pose(&self, h: RigidBodyHandle) -> Pose {
        self.world
            .bodies
            .get(h)
            .map(|b| *b.position())
            .unwrap_or(Pose::IDENTITY)
    }

    /// Source cup pose.
    pub fn source_pose(&self) -> Pose {
        self.pose(self.source)
    }

    /// Receiver pose.
    pub fn receiver_pose(&self) -> Pose {
        self.pose(self.receiver)
    }

    /// Receiver rim centre, world.
    pub fn receiver_rim_center(&self) -> Vec3 {
        self.receiver_pose()
            .transform_point(Vec3::new(0.0, 0.0, self.geom.rcv_height as f32))
    }

    /// Source lip, world.
    pub fn lip(&self) -> Vec3 {
        self.source_pose().transform_point(self.geom.lip_local())
    }

    /// Whether a point (world) is inside a cup's inner volume (walls and bottom
    /// excluded), with `margin` above the rim.
    fn in_cup(pose: &Pose, half: f64, height: f64, wall: f64, p: Vec3, margin: f64) -> bool {
        let l = pose.inverse_transform_point(p);
        let inner = (half - wall) as f32;
        l.x.abs() <= inner
            && l.y.abs() <= inner
            && l.z >= (wall * 0.5) as f32
            && l.z <= (height + margin) as f32
    }

    /// Classifies particle `i`.
    pub fn place_of(&self, i: usize, src: &Pose, rcv: &Pose) -> Place {
        let Some(b) = self
            .particles
            .get(i)
            .and_then(|h| self.world.bodies.get(*h))
        else {
            return Place::Lost;
        };
        let p = b.translation();
        if !p.is_finite() || !b.is_enabled() {
            return Place::Lost;
        }
        let g = &self.geom;
        let r = self.radius;
        if Self::in_cup(src, g.src_half, g.src_height, g.wall, p, r) {
            return Place::Source;
        }
        if Self::in_cup(rcv, g.rcv_half, g.rcv_height, g.wall, p, r) {
            return Place::Receiver;
        }
        if (p.z as f64) < -0.5 * r {
            return Place::Lost;
        }
        let slow = (b.linvel().length() as f64) < 0.05;
        let on_table = (p.z as f64) < 1.5 * r;
        if slow || on_table {
            Place::Spilled
        } else {
            Place::Flight
        }
    }

    /// Counts particles by place.
    pub fn counts(&self) -> Counts {
        let (src, rcv) = (self.source_pose(), self.receiver_pose());
        let mut c = Counts::default();
        for i in 0..self.particles.len() {
            match self.place_of(i, &src, &rcv) {
                Place::Source => c.source += 1,
                Place::Receiver => c.receiver += 1,
                Place::Flight => c.flight += 1,
                Place::Spilled => c.spilled += 1,
                Place::Lost => c.lost += 1,
            }
        }
        c
    }

    /// [`Scene::counts`] plus the tunnelling check, for stage boundaries.
    pub fn boundary_counts(&self) -> Counts {
        let mut c = self.counts();
        c.in_walls = self.particles_in_walls();
        c
    }

    /// Number of sphere centres inside a wall, bottom or the table (tunnelled), with
    /// a tolerance of half a radius of penetration.
    pub fn particles_in_walls(&self) -> usize {
        let tol = 0.5 * self.radius as f32;
        let mut n = 0;
        for h in &self.particles {
            let Some(b) = self.world.bodies.get(*h) else {
                continue;
            };
            let p = b.translation();
            for ch in &self.solid_colliders {
                let Some(c) = self.world.colliders.get(*ch) else {
                    continue;
                };
                if c.shape().contains_point(c.position(), p) {
                    // Distance to the surface from inside.
                    let proj = c.shape().project_point(c.position(), p, false);
                    if (proj.point - p).length() > tol {
                        n += 1;
                        break;
                    }
                }
            }
        }
        n
    }

    /// Contact impulse magnitude (N·s) between gripper/source and the receiver in the
    /// last step.
    pub fn receiver_contact_impulse(&self) -> f64 {
        let mut sum = 0.0f64;
        for &rc in &self.receiver_colliders {
            for pair in self.world.narrow_phase.contact_pairs_with(rc) {
                let other = if pair.collider1 == rc {
                    pair.collider2
                } else {
                    pair.collider1
                };
                if self.source_colliders.contains(&other) || self.finger_colliders.contains(&other)
                {
                    sum += pair.total_impulse_magnitude() as f64;
                }
            }
        }
        sum
    }

    /// Particle positions (world, f32), for recording.
    pub fn particle_positions(&self) -> Vec<Vec3> {
        self.particles
            .iter()
            .map(|h| {
                self.world
                    .bodies
                    .get(*h)
                    .map(|b| b.translation())
                    .unwrap_or(Vec3::NAN)
            })
            .collect()
    }

    /// Finger poses (world).
    pub fn finger_world_poses(&self) -> [Pose; 2] {
        [self.pose(self.fingers[0]), self.pose(self.fingers[1])]
    }
}
