//! `simulator sweep`: runs fixed actions over a grid of grasp heights × pouring points
//! and seeds, and reports what each does (poured, spilled, where the flow landed), as a
//! CSV of every episode and a table of means over seeds.

use crate::SimConfig;
use crate::episode::{CollectSink, EpisodeSummary, FixedActions, StopReason, run_episode};
use anyhow::{Context, Result};
use std::fmt::Write as _;
use std::path::Path;

/// One grid point of a sweep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepPoint {
    /// a0.
    pub grasp: f64,
    /// a1.x, m.
    pub pour_x: f64,
    /// a1.z, m.
    pub pour_z: f64,
    /// Episode seed.
    pub seed: u64,
}

/// What one episode of a sweep did.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepResult {
    /// The grid point.
    pub point: SweepPoint,
    /// Fraction in the receiver at the end.
    pub poured: f64,
    /// Fraction spilled at the end.
    pub spilled: f64,
    /// Fraction that left the source (`x3[0]`).
    pub left_source: f64,
    /// Flow centre relative to the receiver centre (`x3[1]`, `x3[2]`), m.
    pub flow_center: [f64; 2],
    /// Flow spread (`x3[3]`), m.
    pub flow_spread: f64,
    /// Collision magnitude of the move (contact time, from the raw observation), s.
    pub collision: f64,
    /// Largest distance of the lip from the pouring point while tipping, m.
    pub lip_deviation: f64,
    /// Why flow control stopped.
    pub stop: StopReason,
    /// Every sphere accounted for at every stage boundary (none lost or tunnelled).
    pub conserved: bool,
    /// End reward.
    pub ret: f64,
}

impl SweepResult {
    fn from_summary(point: SweepPoint, s: &EpisodeSummary) -> Self {
        let x3 = &s.raw[3].flow;
        Self {
            point,
            poured: s.record.poured,
            spilled: s.record.spilled,
            left_source: x3.left_source,
            flow_center: x3.center,
            flow_spread: x3.spread,
            collision: s.raw[2].collision,
            lip_deviation: s.lip_deviation,
            stop: s.stop_reason,
            conserved: s.record.particles_conserved,
            ret: s.record.ret,
        }
    }
}

/// Every combination of the given values, seeds innermost.
pub fn grid(grasp: &[f64], pour_x: &[f64], pour_z: &[f64], seeds: &[u64]) -> Vec<SweepPoint> {
    let mut v = Vec::new();
    for &pour_z in pour_z {
        for &grasp in grasp {
            for &pour_x in pour_x {
                for &seed in seeds {
                    v.push(SweepPoint {
                        grasp,
                        pour_x,
                        pour_z,
                        seed,
                    });
                }
            }
        }
    }
    v
}

/// Runs one grid point.
pub fn run_point(cfg: &SimConfig, p: SweepPoint) -> Result<SweepResult> {
    let mut source = FixedActions {
        grasp: p.grasp,
        pour: [p.pour_x, p.pour_z],
    };
    let s = run_episode(cfg, p.seed, &mut source, &mut CollectSink::default())
        .with_context(|| format!("sweep point {p:?}"))?;
    Ok(SweepResult::from_summary(p, &s))
}

/// Runs every point on `threads` threads (episodes are independent and deterministic,
/// so the results do not depend on the thread count); results in grid order.
pub fn run_sweep(
    cfg: &SimConfig,
    points: &[SweepPoint],
    threads: usize,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Vec<SweepResult>> {
    let next = std::sync::atomic::AtomicUsize::new(0);
    let done = std::sync::atomic::AtomicUsize::new(0);
    let mut slots: Vec<Option<Result<SweepResult>>> = (0..points.len()).map(|_| None).collect();
    let cells = std::sync::Mutex::new(&mut slots);
    std::thread::scope(|s| {
        for _ in 0..threads.max(1) {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(&p) = points.get(i) else { break };
                    let r = run_point(cfg, p);
                    if let Ok(mut c) = cells.lock() {
                        c[i] = Some(r);
                    }
                    progress(done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1);
                }
            });
        }
    });
    slots
        .into_iter()
        .map(|r| r.unwrap_or_else(|| Err(anyhow::anyhow!("a sweep worker died"))))
        .collect()
}

/// CSV of every episode.
pub fn to_csv(results: &[SweepResult]) -> String {
    let mut out = String::from(
        "grasp,pour_x,pour_z,seed,poured,spilled,left_source,flow_cx,flow_cy,flow_spread,\
         collision,lip_deviation,stop,conserved,return\n",
    );
    for r in results {
        let p = r.point;
        let _ = writeln!(
            out,
            "{},{},{},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:?},{},{:.4}",
            p.grasp,
            p.pour_x,
            p.pour_z,
            p.seed,
            r.poured,
            r.spilled,
            r.left_source,
            r.flow_center[0],
            r.flow_center[1],
            r.flow_spread,
            r.collision,
            r.lip_deviation,
            r.stop,
            u8::from(r.conserved),
            r.ret
        );
    }
    out
}

/// Markdown tables (one per pour_z): rows a0, columns pour_x, cells
/// "poured / spilled (flow centre x)" as means over the seeds.
pub fn to_tables(results: &[SweepResult]) -> String {
    let uniq = |f: &dyn Fn(&SweepPoint) -> f64| {
        let mut v: Vec<f64> = Vec::new();
        for r in results {
            let x = f(&r.point);
            if !v.contains(&x) {
                v.push(x);
            }
        }
        v
    };
    let (zs, gs, xs) = (uniq(&|p| p.pour_z), uniq(&|p| p.grasp), uniq(&|p| p.pour_x));
    let mut out = String::new();
    for &z in &zs {
        let _ = writeln!(
            out,
            "pour_z = {z} m: poured / spilled (flow centre x, m), mean over seeds\n"
        );
        let head: Vec<String> = xs.iter().map(|x| format!("{x:+.3}")).collect();
        let _ = writeln!(out, "| a0 \\ pour_x | {} |", head.join(" | "));
        let _ = writeln!(out, "|---|{}", "---|".repeat(xs.len()));
        for &g in &gs {
            let cells: Vec<String> = xs
                .iter()
                .map(|&x| {
                    let sel: Vec<&SweepResult> = results
                        .iter()
                        .filter(|r| {
                            r.point.pour_z == z && r.point.grasp == g && r.point.pour_x == x
                        })
                        .collect();
                    let n = sel.len().max(1) as f64;
                    let m =
                        |f: &dyn Fn(&SweepResult) -> f64| sel.iter().map(|r| f(r)).sum::<f64>() / n;
                    format!(
                        "{:.2} / {:.2} ({:+.3})",
                        m(&|r| r.poured),
                        m(&|r| r.spilled),
                        m(&|r| r.flow_center[0])
                    )
                })
                .collect();
            let _ = writeln!(out, "| {g} | {} |", cells.join(" | "));
        }
        out.push('\n');
    }
    out
}

/// Writes the CSV to `path`.
pub fn write_csv(path: &Path, results: &[SweepResult]) -> Result<()> {
    std::fs::write(path, to_csv(results)).with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(grasp: f64, pour_x: f64, seed: u64, poured: f64) -> SweepResult {
        SweepResult {
            point: SweepPoint {
                grasp,
                pour_x,
                pour_z: 0.08,
                seed,
            },
            poured,
            spilled: 0.1,
            left_source: 0.5,
            flow_center: [pour_x + 0.02, 0.0],
            flow_spread: 0.01,
            collision: 0.0,
            lip_deviation: 0.001,
            stop: StopReason::Target,
            conserved: true,
            ret: -1.0,
        }
    }

    #[test]
    fn the_grid_has_every_combination_with_seeds_innermost() {
        let g = grid(&[0.0, 1.0], &[-0.1, 0.1], &[0.08], &[3, 4]);
        assert_eq!(g.len(), 8);
        assert_eq!((g[0].seed, g[1].seed), (3, 4));
        assert_eq!((g[1].pour_x, g[2].pour_x), (-0.1, 0.1));
        assert_eq!(g[4].grasp, 1.0);
    }

    #[test]
    fn tables_average_over_seeds_and_the_csv_has_a_row_per_episode() {
        let rs = [
            result(0.5, -0.02, 3, 0.4),
            result(0.5, -0.02, 4, 0.6),
            result(0.5, 0.04, 3, 0.0),
        ];
        let t = to_tables(&rs);
        assert!(
            t.contains("| 0.5 | 0.50 / 0.10 (+0.000) | 0.00 / 0.10 (+0.060) |"),
            "{t}"
        );
        assert_eq!(to_csv(&rs).lines().count(), 4);
    }
}
