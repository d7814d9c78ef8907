//! What flow control watches while the cup tips: which grains have left the source,
//! where the outflow crosses the receiver's rim plane, grains that cross it outside the
//! opening (spilled at once), the outflow rate, and a forecast of what will end up in
//! the receiver once the cup is rotated back.

use crate::scene::{Place, Scene};
use rapier3d::prelude::*;
use std::collections::VecDeque;

const GRAVITY: f64 = 9.81;

/// Per-grain flow bookkeeping, updated after every physics step of flow control.
#[derive(Debug, Clone)]
pub struct FlowMonitor {
    left: Vec<bool>,
    /// Where each grain first crossed the rim plane going down, relative to the rim
    /// centre (world x, y).
    crossing: Vec<Option<[f64; 2]>>,
    crossed_outside: Vec<bool>,
    left_count: usize,
    /// (time, grains that had left) over the last `window` seconds.
    history: VecDeque<(f64, usize)>,
    window: f64,
}

impl FlowMonitor {
    /// A monitor of `n` grains whose outflow rate is averaged over `window` seconds.
    pub fn new(n: usize, window: f64) -> Self {
        Self {
            left: vec![false; n],
            crossing: vec![None; n],
            crossed_outside: vec![false; n],
            left_count: 0,
            history: VecDeque::new(),
            window,
        }
    }

    /// Takes the state after a physics step.
    pub fn update(&mut self, scene: &Scene) {
        let src = scene.source_pose();
        let rcv = scene.receiver_pose();
        let rim = scene.receiver_rim_center();
        let g = &scene.geom;
        let r = scene.radius as f32;
        let src_inner = (g.src_half - g.wall) as f32;
        let rcv_inner = (g.rcv_half - g.wall) as f32;
        for (i, h) in scene.particles.iter().enumerate() {
            let Some(b) = scene.world.bodies.get(*h) else {
                continue;
            };
            let p = b.translation();
            if !self.left[i] {
                let l = src.inverse_transform_point(p);
                let inside = l.x.abs() <= src_inner
                    && l.y.abs() <= src_inner
                    && l.z <= g.src_height as f32 + r;
                if inside {
                    continue;
                }
                self.left[i] = true;
                self.left_count += 1;
            }
            if self.crossing[i].is_none() {
                let l = rcv.inverse_transform_point(p);
                if l.z <= g.rcv_height as f32 {
                    self.crossing[i] = Some([(p.x - rim.x) as f64, (p.y - rim.y) as f64]);
                    self.crossed_outside[i] = l.x.abs() > rcv_inner || l.y.abs() > rcv_inner;
                }
            }
        }
        self.history.push_back((scene.time, self.left_count));
        while self
            .history
            .front()
            .is_some_and(|&(t, _)| scene.time - t > self.window)
        {
            self.history.pop_front();
        }
    }

    /// Grains that have left the source.
    pub fn left_count(&self) -> usize {
        self.left_count
    }

    /// Outflow rate over the window, fraction of the material per second.
    pub fn rate(&self) -> f64 {
        let (Some(&(t0, n0)), Some(&(t1, n1))) = (self.history.front(), self.history.back()) else {
            return 0.0;
        };
        if t1 <= t0 {
            return 0.0;
        }
        (n1 - n0) as f64 / self.left.len().max(1) as f64 / (t1 - t0)
    }

    /// Whether the window is full (the rate means something).
    pub fn rate_known(&self, now: f64) -> bool {
        self.history
            .front()
            .is_some_and(|&(t0, _)| now - t0 >= 0.9 * self.window)
    }

    /// The rim-plane crossing points so far (relative to the rim centre).
    pub fn crossing_points(&self) -> Vec<[f64; 2]> {
        self.crossing.iter().flatten().copied().collect()
    }

    /// Fraction spilled as flow control sees it: grains that crossed the rim plane
    /// outside the opening, grains falling toward the outside of the opening
    /// (ballistic forecast), and grains at rest outside both cups.
    pub fn spilled_fraction(&self, scene: &Scene) -> f64 {
        let (src, rcv) = (scene.source_pose(), scene.receiver_pose());
        let rim_z = scene.receiver_rim_center().z as f64;
        let n = (0..scene.particles.len())
            .filter(|&i| {
                self.crossed_outside[i]
                    || match scene.place_of(i, &src, &rcv) {
                        Place::Spilled => true,
                        Place::Flight => self.left[i] && !self.lands_inside(scene, i, rim_z),
                        _ => false,
                    }
            })
            .count();
        n as f64 / scene.particles.len().max(1) as f64
    }

    /// Whether grain `i` (in flight, not yet below the rim plane) falls into the
    /// receiver's opening.
    fn lands_inside(&self, scene: &Scene, i: usize, rim_z: f64) -> bool {
        if self.crossing[i].is_some() {
            return !self.crossed_outside[i];
        }
        let Some(b) = scene
            .particles
            .get(i)
            .and_then(|h| scene.world.bodies.get(*h))
        else {
            return false;
        };
        let inner = (scene.geom.rcv_half - scene.geom.wall) as f32;
        landing_point(b.translation(), b.linvel(), rim_z).is_some_and(|land| {
            let l = scene.receiver_pose().inverse_transform_point(land);
            l.x.abs() <= inner && l.y.abs() <= inner
        })
    }

    /// Forecast of the fraction that will end up in the receiver if the cup starts
    /// rotating back now: what is in it, what is falling toward its opening (ballistic),
    /// and the outflow that continues for `lead` seconds while the cup rotates back.
    pub fn forecast_poured(&self, scene: &Scene, lead: f64) -> f64 {
        let (src, rcv) = (scene.source_pose(), scene.receiver_pose());
        let rim_z = scene.receiver_rim_center().z as f64;
        let n = (0..scene.particles.len())
            .filter(|&i| match scene.place_of(i, &src, &rcv) {
                Place::Receiver => true,
                Place::Flight => self.left[i] && self.lands_inside(scene, i, rim_z),
                _ => false,
            })
            .count();
        n as f64 / scene.particles.len().max(1) as f64 + self.rate() * lead
    }
}

/// Where a grain at `p` with velocity `v` crosses the plane `z = plane_z` falling
/// freely (no drag, no contacts); `None` when it is already below the plane.
pub fn landing_point(p: Vec3, v: Vec3, plane_z: f64) -> Option<Vec3> {
    let h = p.z as f64 - plane_z;
    if h < 0.0 {
        return None;
    }
    let vz = v.z as f64;
    let t = (vz + (vz * vz + 2.0 * GRAVITY * h).sqrt()) / GRAVITY;
    Some(Vec3::new(
        p.x + v.x * t as f32,
        p.y + v.y * t as f32,
        plane_z as f32,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dropped_grain_lands_below_its_start() {
        let l = landing_point(Vec3::new(0.1, 0.2, 0.5), Vec3::ZERO, 0.3).expect("above");
        assert!((l - Vec3::new(0.1, 0.2, 0.3)).length() < 1e-6);
        assert!(landing_point(Vec3::new(0.0, 0.0, 0.1), Vec3::ZERO, 0.3).is_none());
    }

    #[test]
    fn a_thrown_grain_lands_where_the_parabola_says() {
        // Thrown up at 1 m/s and sideways at 0.5 m/s from 0.2 m above the plane:
        // 0.2 + t − 4.905 t² = 0 → t = (1 + √(1 + 3.924)) / 9.81.
        let t = (1.0 + (1.0f64 + 4.0 * 4.905 * 0.2).sqrt()) / 9.81;
        let l =
            landing_point(Vec3::new(0.0, 0.0, 0.2), Vec3::new(0.5, 0.0, 1.0), 0.0).expect("above");
        assert!((l.x as f64 - 0.5 * t).abs() < 1e-6, "{l:?} vs {}", 0.5 * t);
    }
}
