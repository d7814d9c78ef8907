//! Recording of per-frame body and particle positions.
//!
//! A recording directory holds `scene.toml` (geometry, radius, particle count, dt and
//! frame interval) and `frames.bin`: the magic `TLREC001`, then per frame, all
//! little-endian f32 except the stage byte:
//! `time, tilt, stage (u8) + 3 pad bytes, 5 body poses (source, receiver, wrist,
//! front finger, back finger) as tx ty tz qx qy qz qw, then n × (x, y, z)`.

use crate::config::SimConfig;
use crate::scene::{Geometry, Scene};
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::Path;

const MAGIC: &[u8; 8] = b"TLREC001";
/// Bodies per frame.
pub const NUM_BODIES: usize = 5;

/// Contents of `scene.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordMeta {
    /// Number of spheres.
    pub particles: usize,
    /// Sphere radius, m.
    pub radius: f64,
    /// Time step, s.
    pub dt: f64,
    /// Steps per frame.
    pub record_every: usize,
    /// Scene geometry.
    pub geometry: Geometry,
}

/// A pose as stored: translation and quaternion (x, y, z, w).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StoredPose {
    /// Translation.
    pub t: [f32; 3],
    /// Quaternion x, y, z, w.
    pub q: [f32; 4],
}

impl StoredPose {
    fn from_pose(p: &Pose) -> Self {
        let t = p.translation;
        let q = p.rotation;
        Self {
            t: [t.x, t.y, t.z],
            q: [q.x, q.y, q.z, q.w],
        }
    }
    /// As a rapier pose.
    pub fn pose(&self) -> Pose {
        Pose::from_parts(
            Vec3::from_array(self.t),
            Rotation::from_xyzw(self.q[0], self.q[1], self.q[2], self.q[3]).normalize(),
        )
    }
}

/// One recorded frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Simulated time, s.
    pub time: f32,
    /// Commanded tilt, rad.
    pub tilt: f32,
    /// Stage label index (see `episode::STAGE_LABELS`).
    pub stage: u8,
    /// Source, receiver, wrist, front finger, back finger.
    pub bodies: [StoredPose; NUM_BODIES],
    /// Particle positions.
    pub particles: Vec<[f32; 3]>,
}

/// Writes frames of one episode.
#[derive(Debug)]
pub struct Recorder {
    out: BufWriter<File>,
    buf: Vec<u8>,
}

impl Recorder {
    /// Creates `dir` with `scene.toml` and starts `frames.bin`.
    pub fn create(dir: &Path, scene: &Scene, cfg: &SimConfig) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let meta = RecordMeta {
            particles: scene.particles.len(),
            radius: scene.radius,
            dt: cfg.dt,
            record_every: cfg.record_every,
            geometry: scene.geom,
        };
        let text = toml::to_string(&meta).map_err(std::io::Error::other)?;
        std::fs::write(dir.join("scene.toml"), text)?;
        let mut out = BufWriter::new(File::create(dir.join("frames.bin"))?);
        out.write_all(MAGIC)?;
        Ok(Self {
            out,
            buf: Vec::new(),
        })
    }

    /// Appends the current state of `scene`.
    pub fn frame(&mut self, scene: &Scene, stage: u8, tilt: f32) -> std::io::Result<()> {
        let b = &mut self.buf;
        b.clear();
        b.extend((scene.time as f32).to_le_bytes());
        b.extend(tilt.to_le_bytes());
        b.extend([stage, 0, 0, 0]);
        let f = scene.finger_world_poses();
        for p in [
            scene.source_pose(),
            scene.receiver_pose(),
            scene.wrist_pose,
            f[0],
            f[1],
        ] {
            let s = StoredPose::from_pose(&p);
            for v in s.t.iter().chain(&s.q) {
                b.extend(v.to_le_bytes());
            }
        }
        for p in scene.particle_positions() {
            for v in [p.x, p.y, p.z] {
                b.extend(v.to_le_bytes());
            }
        }
        self.out.write_all(b)
    }

    /// Flushes the file.
    pub fn finish(mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}

/// Errors reading a recording.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// I/O.
    #[error("{path}: {source}")]
    Io {
        /// File.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
    /// Bad `scene.toml`.
    #[error("{path}: {source}")]
    Meta {
        /// File.
        path: String,
        /// Cause.
        source: Box<toml::de::Error>,
    },
    /// Bad `frames.bin`.
    #[error("frames.bin: {0}")]
    Format(String),
}

/// Reads a recording directory.
pub fn read_recording(dir: &Path) -> Result<(RecordMeta, Vec<Frame>), ReadError> {
    let mp = dir.join("scene.toml");
    let io = |p: &Path| {
        let path = p.display().to_string();
        move |source| ReadError::Io { path, source }
    };
    let text = std::fs::read_to_string(&mp).map_err(io(&mp))?;
    let meta: RecordMeta = toml::from_str(&text).map_err(|e| ReadError::Meta {
        path: mp.display().to_string(),
        source: Box::new(e),
    })?;
    let fp = dir.join("frames.bin");
    let mut bytes = Vec::new();
    BufReader::new(File::open(&fp).map_err(io(&fp))?)
        .read_to_end(&mut bytes)
        .map_err(io(&fp))?;
    if bytes.len() < 8 || &bytes[..8] != MAGIC {
        return Err(ReadError::Format("bad magic".into()));
    }
    let n = meta.particles;
    let frame_len = 12 + NUM_BODIES * 7 * 4 + n * 12;
    let body = &bytes[8..];
    if body.len() % frame_len != 0 {
        return Err(ReadError::Format(format!(
            "{} bytes is not a multiple of the frame size {frame_len}",
            body.len()
        )));
    }
    let f32_at = |c: &[u8], i: usize| -> f32 {
        let mut a = [0u8; 4];
        a.copy_from_slice(&c[i..i + 4]);
        f32::from_le_bytes(a)
    };
    let mut frames = Vec::with_capacity(body.len() / frame_len);
    for c in body.chunks_exact(frame_len) {
        let mut bodies = [StoredPose {
            t: [0.0; 3],
            q: [0.0, 0.0, 0.0, 1.0],
        }; NUM_BODIES];
        for (k, s) in bodies.iter_mut().enumerate() {
            let o = 12 + k * 28;
            s.t = [f32_at(c, o), f32_at(c, o + 4), f32_at(c, o + 8)];
            s.q = [
                f32_at(c, o + 12),
                f32_at(c, o + 16),
                f32_at(c, o + 20),
                f32_at(c, o + 24),
            ];
        }
        let po = 12 + NUM_BODIES * 28;
        let particles = (0..n)
            .map(|i| {
                let o = po + i * 12;
                [f32_at(c, o), f32_at(c, o + 4), f32_at(c, o + 8)]
            })
            .collect();
        frames.push(Frame {
            time: f32_at(c, 0),
            tilt: f32_at(c, 4),
            stage: c[8],
            bodies,
            particles,
        });
    }
    Ok((meta, frames))
}
