//! `simulator sweep`: runs fixed actions over a grid of grasp heights × pouring points
//! and seeds, and reports what each does (poured, spilled, where the flow landed), as a
//! CSV of every episode and a table of means over seeds. Each seed draws its episode's
//! context (`[variation]`), so the seeds are also the contexts: the context table sets
//! the best grid action of each context against the one best fixed action for all.

use crate::SimConfig;
use crate::episode::{CollectSink, EpisodeSummary, FixedActions, StopReason, run_episode};
use anyhow::{Context as _, Result};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;
use tasklevel_task::{Context, Strategy};

/// One grid point of a sweep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepPoint {
    /// a0.
    pub grasp: f64,
    /// a1.x, m.
    pub pour_x: f64,
    /// a1.z, m.
    pub pour_z: f64,
    /// The flow-control strategy and its actions.
    pub flow: FlowAction,
    /// Episode seed.
    pub seed: u64,
}

/// A flow-control strategy with its actions: tipping (none) or shaking (amplitude m,
/// frequency Hz).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlowAction {
    /// The strategy.
    pub strategy: Strategy,
    /// Shaking's amplitude and frequency (unused when tipping).
    pub shake: [f64; 2],
}

impl FlowAction {
    /// Tipping.
    pub const TIP: FlowAction = FlowAction {
        strategy: Strategy::Tip,
        shake: [0.0, 0.0],
    };

    /// Every flow action of `strategies`: tipping once, shaking at every amplitude ×
    /// frequency.
    pub fn grid(strategies: &[Strategy], amplitudes: &[f64], frequencies: &[f64]) -> Vec<Self> {
        let mut v = Vec::new();
        for &strategy in strategies {
            match strategy {
                Strategy::Tip => v.push(Self::TIP),
                Strategy::Shake => {
                    for &a in amplitudes {
                        for &f in frequencies {
                            v.push(FlowAction {
                                strategy,
                                shake: [a, f],
                            });
                        }
                    }
                }
            }
        }
        v
    }

    fn label(&self) -> String {
        match self.strategy {
            Strategy::Tip => "tip".into(),
            Strategy::Shake => format!("shake {} m {} Hz", self.shake[0], self.shake[1]),
        }
    }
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
    /// The episode's context (its target among it).
    pub context: Context,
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
    /// Receiver centre (x, y) at the start, relative to the source start, m.
    pub receiver: [f64; 2],
    /// End reward.
    pub ret: f64,
}

impl SweepResult {
    /// |poured − target|.
    pub fn error(&self) -> f64 {
        (self.poured - self.context.target).abs()
    }

    fn from_summary(point: SweepPoint, s: &EpisodeSummary) -> Self {
        let x3 = &s.raw[3].flow;
        Self {
            point,
            poured: s.record.poured,
            spilled: s.record.spilled,
            context: s.raw[0].context,
            left_source: x3.left_source,
            flow_center: x3.center,
            flow_spread: x3.spread,
            collision: s.raw[2].collision,
            lip_deviation: s.lip_deviation,
            stop: s.stop_reason,
            conserved: s.record.particles_conserved,
            receiver: [s.raw[0].receiver_center[0], s.raw[0].receiver_center[1]],
            ret: s.record.ret,
        }
    }
}

/// Every combination of the given values, seeds innermost, flow actions outermost.
pub fn grid(
    flow: &[FlowAction],
    grasp: &[f64],
    pour_x: &[f64],
    pour_z: &[f64],
    seeds: &[u64],
) -> Vec<SweepPoint> {
    let mut v = Vec::new();
    for &flow in flow {
        for &pour_z in pour_z {
            for &grasp in grasp {
                for &pour_x in pour_x {
                    for &seed in seeds {
                        v.push(SweepPoint {
                            grasp,
                            pour_x,
                            pour_z,
                            flow,
                            seed,
                        });
                    }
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
        strategy: p.flow.strategy,
        shake: p.flow.shake,
    };
    let cfg = SimConfig {
        strategies: vec![p.flow.strategy],
        ..cfg.clone()
    };
    let s = run_episode(&cfg, p.seed, &mut source, &mut CollectSink::default())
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
        "strategy,shake_amplitude,shake_frequency,grasp,pour_x,pour_z,seed,receiver_x,receiver_y,target,receiver_mouth,\
         receiver_height,source_size,grain_radius,grain_friction,grain_restitution,fill,\
         poured,spilled,left_source,flow_cx,flow_cy,flow_spread,collision,lip_deviation,\
         stop,conserved,return\n",
    );
    for r in results {
        let p = r.point;
        let context: Vec<String> = r.context.values().iter().map(|v| format!("{v}")).collect();
        let _ = writeln!(
            out,
            "{},{},{},{},{},{},{},{:.4},{:.4},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:?},{},{:.4}",
            p.flow.strategy,
            p.flow.shake[0],
            p.flow.shake[1],
            p.grasp,
            p.pour_x,
            p.pour_z,
            p.seed,
            r.receiver[0],
            r.receiver[1],
            context.join(","),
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

/// Markdown tables (one per flow action and pour_z): rows a0, columns pour_x, cells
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
    let mut flows: Vec<FlowAction> = Vec::new();
    for r in results {
        if !flows.contains(&r.point.flow) {
            flows.push(r.point.flow);
        }
    }
    let mut out = String::new();
    for flow in &flows {
        for &z in &zs {
            let _ = writeln!(
                out,
                "{}, pour_z = {z} m: poured / spilled (flow centre x, m), mean over seeds\n",
                flow.label()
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
                                r.point.flow == *flow
                                    && r.point.pour_z == z
                                    && r.point.grasp == g
                                    && r.point.pour_x == x
                            })
                            .collect();
                        let n = sel.len().max(1) as f64;
                        let m = |f: &dyn Fn(&SweepResult) -> f64| {
                            sel.iter().map(|r| f(r)).sum::<f64>() / n
                        };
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
    }
    out
}

/// The action of a grid point (grasp, pour_x, pour_z, strategy, shake), bit-exact so it
/// can key a map.
type ActionKey = [u64; 6];

fn action_key(p: &SweepPoint) -> ActionKey {
    [
        p.grasp.to_bits(),
        p.pour_x.to_bits(),
        p.pour_z.to_bits(),
        p.flow.strategy as u64,
        p.flow.shake[0].to_bits(),
        p.flow.shake[1].to_bits(),
    ]
}

/// `results` grouped by `key`, each group in grid order.
fn group_by<K: Ord>(
    results: &[SweepResult],
    key: impl Fn(&SweepResult) -> K,
) -> BTreeMap<K, Vec<&SweepResult>> {
    let mut groups: BTreeMap<K, Vec<&SweepResult>> = BTreeMap::new();
    for r in results {
        groups.entry(key(r)).or_default().push(r);
    }
    groups
}

/// The table cells of a context's cups and material: mouth | height | source | grain
/// radius | friction | restitution | fill.
fn context_cells(c: &Context) -> String {
    format!(
        "{:.3} | {:.3} | {:.3} | {:.4} | {:.2} | {:.2} | {:.3}",
        c.receiver_mouth,
        c.receiver_height,
        c.source_size,
        c.grain_radius,
        c.grain_friction,
        c.grain_restitution,
        c.fill
    )
}

fn mean_return(v: &[&SweepResult]) -> f64 {
    v.iter().map(|r| r.ret).sum::<f64>() / v.len().max(1) as f64
}

/// Per seed (context): its best grid point (highest return), and the one grid action
/// whose mean return over all seeds is highest, with what it did in each context.
#[derive(Debug, Clone, PartialEq)]
pub struct ContextComparison {
    /// Per seed, in seed order: (the best point's result, the best fixed action's
    /// result in that context).
    pub rows: Vec<(SweepResult, SweepResult)>,
}

impl ContextComparison {
    /// The comparison of `results` (every seed must have every action of the grid).
    pub fn new(results: &[SweepResult]) -> Option<Self> {
        let by_action = group_by(results, |r| action_key(&r.point));
        let by_seed = group_by(results, |r| r.point.seed);
        let (fixed, _) = by_action
            .iter()
            .filter(|(_, v)| v.len() == by_seed.len())
            .max_by(|a, b| mean_return(a.1).total_cmp(&mean_return(b.1)))?;
        let rows = by_seed
            .values()
            .map(|v| {
                let best = v.iter().max_by(|a, b| a.ret.total_cmp(&b.ret))?;
                let at_fixed = v.iter().find(|r| action_key(&r.point) == *fixed)?;
                Some(((*best).clone(), (*at_fixed).clone()))
            })
            .collect::<Option<Vec<_>>>()?;
        Some(Self { rows })
    }

    /// Mean |poured − target| of the per-context best and of the best fixed action.
    pub fn mean_errors(&self) -> (f64, f64) {
        let n = self.rows.len().max(1) as f64;
        (
            self.rows.iter().map(|(b, _)| b.error()).sum::<f64>() / n,
            self.rows.iter().map(|(_, f)| f.error()).sum::<f64>() / n,
        )
    }

    /// A markdown table: per context its values, its best action and outcome, and the
    /// best fixed action's outcome there; then the means.
    pub fn to_table(&self) -> String {
        let mut out = String::new();
        let Some((_, f0)) = self.rows.first() else {
            return out;
        };
        let p = f0.point;
        let _ = writeln!(
            out,
            "Per context (seed): its best grid action (highest return) against the best fixed \
             action for all contexts (grasp {}, pour_x {}, pour_z {}, {})\n",
            p.grasp,
            p.pour_x,
            p.pour_z,
            p.flow.label()
        );
        let _ = writeln!(
            out,
            "| seed | target | rcv x | rcv y | mouth | height | source | grain r | friction | \
             restit. | fill | best a0, x, z, flow | best \\|p−t\\| | best spill | fixed \\|p−t\\| | \
             fixed spill |"
        );
        let _ = writeln!(out, "|{}", "---|".repeat(16));
        for (b, f) in &self.rows {
            let c = &b.context;
            let rcv = b.receiver;
            let _ = writeln!(
                out,
                "| {} | {:.3} | {:.3} | {:+.3} | {} | {}, {}, {}, {} | {:.3} | {:.3} | {:.3} | \
                 {:.3} |",
                b.point.seed,
                c.target,
                rcv[0],
                rcv[1],
                context_cells(c),
                b.point.grasp,
                b.point.pour_x,
                b.point.pour_z,
                b.point.flow.label(),
                b.error(),
                b.spilled,
                f.error(),
                f.spilled
            );
        }
        let (best, fixed) = self.mean_errors();
        let _ = writeln!(
            out,
            "\nmean |poured − target| over {} contexts: per-context best {best:.4}, best fixed \
             action {fixed:.4} ({:.1}×)",
            self.rows.len(),
            fixed / best.max(1e-12)
        );
        out
    }
}

/// Per seed (context): the best tipping pour and the best shaking pour of the grid (each
/// the highest return of its strategy), and which is better by more than a margin.
#[derive(Debug, Clone, PartialEq)]
pub struct StrategyComparison {
    /// Per seed, in seed order: (best tipping result, best shaking result).
    pub rows: Vec<(SweepResult, SweepResult)>,
}

impl StrategyComparison {
    /// The comparison of `results`; `None` unless every seed has both strategies.
    pub fn new(results: &[SweepResult]) -> Option<Self> {
        let by_seed = group_by(results, |r| r.point.seed);
        let best_of = |v: &[&SweepResult], s: Strategy| {
            v.iter()
                .filter(|r| r.point.flow.strategy == s)
                .max_by(|a, b| a.ret.total_cmp(&b.ret))
                .map(|r| (*r).clone())
        };
        let rows = by_seed
            .values()
            .map(|v| Some((best_of(v, Strategy::Tip)?, best_of(v, Strategy::Shake)?)))
            .collect::<Option<Vec<_>>>()?;
        (!rows.is_empty()).then_some(Self { rows })
    }

    /// How many contexts each strategy wins by more than `margin` in |poured − target|:
    /// (tipping, shaking).
    pub fn wins(&self, margin: f64) -> (usize, usize) {
        let tip = self
            .rows
            .iter()
            .filter(|(t, s)| s.error() - t.error() > margin)
            .count();
        let shake = self
            .rows
            .iter()
            .filter(|(t, s)| t.error() - s.error() > margin)
            .count();
        (tip, shake)
    }

    /// A markdown table: per context its values, the best pour of each strategy, and the
    /// winner by more than `margin` in |poured − target|; then the counts and means.
    pub fn to_table(&self, margin: f64) -> String {
        let mut out = String::new();
        let _ = writeln!(
            out,
            "Per context (seed): the best tipping and the best shaking pour of the grid \
             (highest return of each); winner by more than {margin} in |poured − target|\n"
        );
        let _ = writeln!(
            out,
            "| seed | target | mouth | height | source | grain r | friction | restit. | fill | \
             tip a0, x, z | tip \\|p−t\\| | tip spill | shake a0, x, z, A, f | shake \\|p−t\\| | \
             shake spill | winner |"
        );
        let _ = writeln!(out, "|{}", "---|".repeat(16));
        for (t, s) in &self.rows {
            let c = &t.context;
            let winner = if s.error() - t.error() > margin {
                "tip"
            } else if t.error() - s.error() > margin {
                "shake"
            } else {
                "—"
            };
            let _ = writeln!(
                out,
                "| {} | {:.3} | {} | {}, {}, {} | {:.3} | {:.3} | {}, {}, {}, {}, {} | {:.3} | \
                 {:.3} | {winner} |",
                t.point.seed,
                c.target,
                context_cells(c),
                t.point.grasp,
                t.point.pour_x,
                t.point.pour_z,
                t.error(),
                t.spilled,
                s.point.grasp,
                s.point.pour_x,
                s.point.pour_z,
                s.point.flow.shake[0],
                s.point.flow.shake[1],
                s.error(),
                s.spilled,
            );
        }
        let n = self.rows.len() as f64;
        let mean = |f: &dyn Fn(&(SweepResult, SweepResult)) -> f64| {
            self.rows.iter().map(f).sum::<f64>() / n
        };
        let (tip, shake) = self.wins(margin);
        let _ = writeln!(
            out,
            "\nover {} contexts: tipping wins {tip}, shaking wins {shake}; mean |poured − \
             target| best tipping {:.4}, best shaking {:.4}, better of the two {:.4}",
            self.rows.len(),
            mean(&|(t, _)| t.error()),
            mean(&|(_, s)| s.error()),
            mean(&|(t, s)| t.error().min(s.error())),
        );
        out
    }
}

/// Per strategy, the grid action with the highest mean return over the seeds (the reward
/// weighs the spill too), as (strategy, the action's results over the seeds), tipping
/// first.
pub fn best_mean_per_strategy(results: &[SweepResult]) -> Vec<(Strategy, Vec<&SweepResult>)> {
    Strategy::ALL
        .into_iter()
        .filter_map(|strategy| {
            let best = group_by(results, |r| action_key(&r.point))
                .into_values()
                .filter(|v| v[0].point.flow.strategy == strategy)
                .max_by(|a, b| mean_return(a).total_cmp(&mean_return(b)))?;
            Some((strategy, best))
        })
        .collect()
}

/// One line per strategy: its best action by mean return over the seeds, with its mean
/// |poured − target|, that error's spread over the seeds and the mean spill.
pub fn best_mean_lines(results: &[SweepResult]) -> String {
    let mut out = String::new();
    for (strategy, v) in best_mean_per_strategy(results) {
        let n = v.len().max(1) as f64;
        let err: Vec<f64> = v.iter().map(|r| r.error()).collect();
        let mean = err.iter().sum::<f64>() / n;
        let sd = (err.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / n).sqrt();
        let spill = v.iter().map(|r| r.spilled).sum::<f64>() / n;
        let p = v[0].point;
        let _ = writeln!(
            out,
            "best {strategy}: {} at a0 {}, x {}, z {}: mean |poured − target| {mean:.4} (sd \
             {sd:.4}) over {} seeds, spill {spill:.4}",
            p.flow.label(),
            p.grasp,
            p.pour_x,
            p.pour_z,
            v.len()
        );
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
                flow: FlowAction::TIP,
                seed,
            },
            poured,
            spilled: 0.1,
            context: Context::default(),
            left_source: 0.5,
            flow_center: [pour_x + 0.02, 0.0],
            flow_spread: 0.01,
            collision: 0.0,
            lip_deviation: 0.001,
            stop: StopReason::Target,
            conserved: true,
            receiver: [0.26, 0.0],
            ret: -100.0 * (poured - 0.5_f64).powi(2),
        }
    }

    #[test]
    fn the_context_table_sets_each_contexts_best_against_the_best_fixed_action() {
        // Two contexts (seeds), three actions: x = -0.02 is best on average, x = 0.04 is
        // the best of seed 4 only.
        let rs = [
            result(0.5, -0.02, 3, 0.5),
            result(0.5, -0.02, 4, 0.4),
            result(0.5, 0.04, 3, 0.1),
            result(0.5, 0.04, 4, 0.48),
            result(0.5, 0.0, 3, 0.3),
            result(0.5, 0.0, 4, 0.3),
        ];
        let c = ContextComparison::new(&rs).unwrap_or_else(|| panic!("a comparison"));
        assert_eq!(c.rows.len(), 2);
        assert_eq!(c.rows[0].0.point.pour_x, -0.02);
        assert_eq!(c.rows[1].0.point.pour_x, 0.04);
        assert!(c.rows.iter().all(|(_, f)| f.point.pour_x == -0.02));
        let (best, fixed) = c.mean_errors();
        assert!((best - 0.01).abs() < 1e-12 && (fixed - 0.05).abs() < 1e-12);
        let t = c.to_table();
        assert!(
            t.contains("per-context best 0.0100, best fixed action 0.0500 (5.0×)"),
            "{t}"
        );
        // A grid missing an action in one context has no fixed action for all.
        assert!(ContextComparison::new(&rs[..5]).is_some_and(|c| c.rows.len() == 2));
        assert!(ContextComparison::new(&[]).is_none());
    }

    #[test]
    fn the_grid_has_every_combination_with_seeds_innermost() {
        let g = grid(
            &[FlowAction::TIP],
            &[0.0, 1.0],
            &[-0.1, 0.1],
            &[0.08],
            &[3, 4],
        );
        assert_eq!(g.len(), 8);
        assert_eq!((g[0].seed, g[1].seed), (3, 4));
        assert_eq!((g[1].pour_x, g[2].pour_x), (-0.1, 0.1));
        assert_eq!(g[4].grasp, 1.0);
        let flows = FlowAction::grid(&[Strategy::Tip, Strategy::Shake], &[0.004, 0.008], &[3.0]);
        assert_eq!(
            flows.len(),
            3,
            "tipping once, shaking at every amplitude × frequency"
        );
        assert_eq!(flows[2].shake, [0.008, 3.0]);
        let g = grid(&flows, &[0.5], &[0.0], &[0.08], &[3, 4]);
        assert_eq!(g.len(), 6);
        assert_eq!(g[2].flow, flows[1]);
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
        assert!(
            to_csv(&rs)
                .lines()
                .nth(1)
                .is_some_and(|l| l.starts_with("tip,0,0,0.5,"))
        );
    }

    #[test]
    fn the_strategy_table_sets_each_contexts_best_tip_against_its_best_shake() {
        let shake = |mut r: SweepResult, a: f64| {
            r.point.flow = FlowAction {
                strategy: Strategy::Shake,
                shake: [a, 4.0],
            };
            r
        };
        // Seed 3: tipping 0.5 exact, shaking 0.4 best. Seed 4: tipping 0.3 best, shaking
        // 0.49 at 8 mm. Seed 5: both within the margin.
        let rs = [
            result(0.5, 0.0, 3, 0.5),
            shake(result(0.5, 0.0, 3, 0.4), 0.004),
            result(0.5, 0.0, 4, 0.3),
            result(0.5, 0.02, 4, 0.2),
            shake(result(0.5, 0.0, 4, 0.1), 0.004),
            shake(result(0.5, 0.0, 4, 0.49), 0.008),
            result(0.5, 0.0, 5, 0.5),
            shake(result(0.5, 0.0, 5, 0.49), 0.004),
        ];
        let c = StrategyComparison::new(&rs).unwrap_or_else(|| panic!("a comparison"));
        assert_eq!(c.rows.len(), 3);
        assert_eq!(c.rows[1].0.poured, 0.3);
        assert_eq!(c.rows[1].1.point.flow.shake[0], 0.008);
        assert_eq!(c.wins(0.02), (1, 1));
        let t = c.to_table(0.02);
        assert!(t.contains("tipping wins 1, shaking wins 1"), "{t}");
        assert!(t.contains("better of the two 0.0033"), "{t}");
        // Without shaking pours there is nothing to compare.
        assert!(StrategyComparison::new(&rs[..1]).is_none());
        // By the mean over seeds: tipping at x 0 (errors 0, 0.2, 0) beats x 0.02 (0.3);
        // shaking at 4 mm (0.1, 0.4, 0.01) loses to 8 mm (0.01).
        let best = best_mean_per_strategy(&rs);
        assert_eq!(best.len(), 2);
        assert_eq!((best[0].0, best[0].1.len()), (Strategy::Tip, 3));
        assert_eq!(best[0].1[0].point.pour_x, 0.0);
        assert_eq!(best[1].1[0].point.flow.shake[0], 0.008);
        let lines = best_mean_lines(&rs);
        assert!(lines.contains("mean |poured − target| 0.0667"), "{lines}");
    }
}
