//! Simulator benchmark (a bench binary printing medians; `cargo bench -p
//! tasklevel-simulator`).
//!
//! - `pile N`: wall time per simulated second of N spheres resting in the source cup
//!   (240 Hz, serial).
//! - `pour N`: wall time per simulated second over a whole episode with a fixed good
//!   pour (a0 = 0.5, a1 = (0, 0.11)): the flow, contacts with both cups, settling.
//! - `episode`: wall time of one whole episode with the default settings (random
//!   actions), median over 5 seeds.
//!
//! `BENCH_QUICK=1` runs one repetition of each (for a smoke run); `BENCH_CONFIG=file`
//! starts from that TOML config instead of the defaults; `BENCH_ONLY=pile|pour|episode`
//! runs one part; `BENCH_SIZES=100,1000` chooses the sphere counts.

use std::time::Instant;
use tasklevel_process::ProcessConfig;
use tasklevel_simulator::scene::Scene;
use tasklevel_simulator::{CollectSink, FixedActions, RandomActions, SimConfig, run_episode};

/// CPU time of this thread, s (Linux `/proc`; NaN elsewhere): wall time on a shared
/// machine depends on the load, CPU time much less.
fn cpu_time() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/thread-self/stat") else {
        return f64::NAN;
    };
    // Fields after the command name in parentheses; utime and stime are 14 and 15.
    let Some(rest) = stat.rsplit_once(')').map(|(_, r)| r) else {
        return f64::NAN;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| {
        f.get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(f64::NAN)
    };
    // Field k (1-based) is at index k - 3 after the ')'. Clock ticks are 100 Hz on Linux.
    (ticks(11) + ticks(12)) / 100.0
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Prints `part N: wall, cpu per simulated s` for each sphere count, medians of `reps`
/// runs of `measure(config, rep) -> (wall, cpu)`; stops at the first failure.
fn per_size(
    part: &str,
    sizes: &[usize],
    reps: usize,
    measure: impl Fn(&SimConfig, usize) -> Result<(f64, f64), String>,
) {
    for &n in sizes {
        let cfg = SimConfig {
            particles: n,
            ..base()
        };
        let (mut t, mut c) = (Vec::new(), Vec::new());
        for rep in 0..reps {
            match measure(&cfg, rep) {
                Ok((wall, cpu)) => {
                    t.push(wall);
                    c.push(cpu);
                }
                Err(e) => {
                    eprintln!("{e}");
                    return;
                }
            }
        }
        println!(
            "{part} {n:5}: {:.3} s wall, {:.3} s cpu per simulated s",
            median(t),
            median(c)
        );
    }
}

fn base() -> SimConfig {
    match std::env::var("BENCH_CONFIG") {
        Ok(p) => match SimConfig::load(std::path::Path::new(&p)) {
            Ok(c) => c,
            Err(e) => {
                eprintln!("{e}");
                std::process::exit(2);
            }
        },
        Err(_) => SimConfig::default(),
    }
}

fn main() {
    let only = std::env::var("BENCH_ONLY").unwrap_or_default();
    let run = |part: &str| only.is_empty() || only == part;
    let sizes: Vec<usize> = std::env::var("BENCH_SIZES")
        .ok()
        .map(|v| v.split(',').filter_map(|x| x.trim().parse().ok()).collect())
        .unwrap_or_else(|| vec![100, 300, 1000]);
    // cargo bench passes `--bench`; ignore arguments.
    let quick = std::env::var("BENCH_QUICK").is_ok_and(|v| v == "1");
    let reps = if quick { 1 } else { 3 };
    println!("simulator benchmark: medians of {reps} runs");
    if run("pile") {
        per_size("pile", &sizes, reps, |cfg, rep| {
            let setup = tasklevel_simulator::variation::EpisodeSetup {
                receiver: [0.26, 0.0],
                ..cfg.setup(rep as u64)
            };
            let mut scene = Scene::new(cfg, &setup, rep as u64)
                .map_err(|e| format!("scene with {} spheres failed: {e}", cfg.particles))?;
            for _ in 0..48 {
                scene.step();
            }
            let steps = (1.0 / cfg.dt).round() as usize;
            let (start, c0) = (Instant::now(), cpu_time());
            for _ in 0..steps {
                scene.step();
            }
            Ok((start.elapsed().as_secs_f64(), cpu_time() - c0))
        });
    }
    if run("pour") {
        per_size("pour", &sizes, reps, |cfg, rep| {
            let c0 = cpu_time();
            let mut src = FixedActions {
                grasp: 0.5,
                pour: [0.0, 0.11],
                strategy: tasklevel_task::Strategy::Tip,
                shake: [0.006, 5.0],
            };
            let mut sink = CollectSink::default();
            let s = run_episode(cfg, 100 + rep as u64, &mut src, &mut sink)
                .map_err(|e| format!("episode failed: {e}"))?;
            Ok((
                s.record.wall_time / s.record.duration,
                (cpu_time() - c0) / s.record.duration,
            ))
        });
    }
    if !run("episode") {
        return;
    }
    let cfg = base();
    let (mut t, mut c, mut d) = (Vec::new(), Vec::new(), Vec::new());
    for rep in 0..if quick { 1 } else { 5 } {
        let mut src = RandomActions::new(rep, cfg.bounds.clone());
        let mut sink = CollectSink::default();
        let (start, c0) = (Instant::now(), cpu_time());
        match run_episode(&cfg, rep, &mut src, &mut sink) {
            Ok(s) => {
                t.push(start.elapsed().as_secs_f64());
                c.push(cpu_time() - c0);
                d.push(s.record.duration);
            }
            Err(e) => {
                eprintln!("episode failed: {e}");
                return;
            }
        }
    }
    println!(
        "episode (defaults: {} spheres, {:.2} simulated s): {:.3} s wall, {:.3} s cpu",
        cfg.particles,
        median(d),
        median(t),
        median(c)
    );
}
