//! The simulator process: a rapier3d pouring scene (ARCHITECTURE.md, “The pouring task”) run episode by episode
//! as the paper's state machine.
//!
//! - [`config`]: TOML + CLI configuration.
//! - [`scene`]: the physics scene and particle accounting.
//! - [`episode`]: the behaviour, [`ActionSource`] / [`TransitionSink`] and
//!   [`run_episode`].
//! - [`flow`]: what flow control watches (outflow, rim crossings, spill, forecast).
//! - [`variation`]: what changes from episode to episode and its per-episode draw.
//! - [`record`], [`render`]: per-frame recordings and PNG frames of them.
//!
//! Standalone mode (`simulator --standalone`) uses a built-in action source (random or
//! fixed actions); bus mode (the default, [`node`], [`run`]) plugs a bus client into the
//! same episode runner: plans from the planner, transitions to the learner.

#![warn(missing_docs)]

pub mod config;
pub mod episode;
pub mod flow;
pub mod node;
pub mod record;
pub mod render;
pub mod robot;
pub mod scene;
pub mod sweep;
pub mod variation;

pub use config::{ActionMode, SimConfig};
pub use episode::{
    ActionSource, BoxError, CollectSink, EpisodeIo, EpisodeOptions, EpisodeSummary, FixedActions,
    RandomActions, SimError, StopReason, Transition, TransitionSink, run_episode, run_episode_io,
    run_episode_with,
};
pub use node::run;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;
use tasklevel_process::ProcessConfig;
use tasklevel_task::{FeatureSet, PourFrame, Strategy};
use variation::Varied;

/// Command line of the `simulator` binary.
#[derive(Debug, Parser)]
#[command(
    name = "simulator",
    about = "rapier3d pouring simulator (tasklevel)",
    long_about = "rapier3d pouring simulator (tasklevel). Bus mode (the default) joins the bus \
                  named by TASKLEVEL_BUS_PREFIX; --standalone runs episodes with a built-in \
                  action source; --robot plays a robot for the hardware bridge. \
                  Exit status: 0 done, 1 runtime error, 2 bad usage or config.",
    mut_arg("config", |a| a.help("TOML config file (keys: see `simulator print-config`)")),
    mut_arg("run_dir", |a| a.help(
        "Bus mode: run directory of the run (given by the launcher): the plans answered are \
         journaled there, so a restarted simulator re-runs its episode with the same actions"
    )),
    mut_arg("quiet", |a| a.help(
        "Only warnings and errors; in standalone mode also nothing on stdout"
    ))
)]
pub struct Cli {
    /// Subcommand (default: run episodes).
    #[command(subcommand)]
    pub command: Option<Command>,
    /// Run options.
    #[command(flatten)]
    pub run: RunArgs,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Render frames of a recording to PNG (side and top views).
    Render(RenderArgs),
    /// Print the default configuration as TOML.
    PrintConfig,
    /// Run fixed actions over a grid of grasp heights × pouring points × seeds and
    /// print what each did (poured, spilled, flow centre).
    Sweep(Box<SweepArgs>),
}

/// Options of the sweep command.
#[derive(Debug, Args)]
pub struct SweepArgs {
    /// Grasp heights a0, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0,0.5,1")]
    pub grasp: Vec<f64>,
    /// Pouring point x values, m, comma-separated: relative to the receiver's rim centre,
    /// or to the source's start with `pour_frame = "table"`.
    #[arg(
        long,
        value_delimiter = ',',
        allow_hyphen_values = true,
        default_value = "-0.06,-0.04,-0.02,0,0.02,0.04"
    )]
    pub pour_x: Vec<f64>,
    /// Pouring point heights, m, comma-separated: above the receiver's rim, or above the
    /// table with `pour_frame = "table"`.
    #[arg(long, value_delimiter = ',', default_value = "0.08")]
    pub pour_z: Vec<f64>,
    /// Flow-control strategies, comma-separated: tip, shake. With both and --contexts,
    /// a table sets each context's best tipping pour against its best shaking pour.
    #[arg(long, value_delimiter = ',', default_value = "tip", value_parser = parse_strategy)]
    pub strategy: Vec<Strategy>,
    /// Shaking amplitudes along the cup's axis, m, comma-separated (with shake).
    #[arg(long, value_delimiter = ',', default_value = "0.006")]
    pub shake_amplitude: Vec<f64>,
    /// Shaking frequencies, Hz, comma-separated (with shake).
    #[arg(long, value_delimiter = ',', default_value = "5")]
    pub shake_frequency: Vec<f64>,
    /// Margin in |poured − target| by which a strategy must beat the other to win a
    /// context in the strategy table.
    #[arg(long, default_value_t = 0.02)]
    pub win_margin: f64,
    /// Episode seeds, comma-separated (each seed is also a context: it draws the
    /// episode's `[variation]`).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "3,4",
        conflicts_with = "contexts"
    )]
    pub seeds: Vec<u64>,
    /// Instead of --seeds: N contexts, the seeds S..S+N of --first-seed, and a table of
    /// each context's best grid action against the best fixed action for all.
    #[arg(long, value_name = "N")]
    pub contexts: Option<u64>,
    /// First seed of --contexts (the context `simulator --standalone --seed S+k
    /// --episodes 1` draws is context k).
    #[arg(
        long,
        value_name = "S",
        default_value_t = 1_000_000,
        requires = "contexts"
    )]
    pub first_seed: u64,
    /// Worker threads (episodes are independent; results do not depend on it).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Also write every episode as CSV to this file.
    #[arg(long)]
    pub csv: Option<PathBuf>,
    /// TOML config file (keys: see `simulator print-config`). Not
    /// [`CommonArgs`](tasklevel_process::CommonArgs): a sweep keeps no run directory and
    /// its results are its stdout, so `--run-dir` and `--quiet` would mean nothing here.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Number of spheres.
    #[arg(long)]
    pub particles: Option<usize>,
}

/// Options of the render command.
#[derive(Debug, Args)]
pub struct RenderArgs {
    /// Recording directory of one episode (contains scene.toml and frames.bin).
    #[arg(long)]
    pub record: PathBuf,
    /// Output directory for the PNGs.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of frames to render, spread over the pour.
    #[arg(long, default_value_t = 6)]
    pub frames: usize,
}

/// Options of a run (episodes).
#[derive(Debug, Args)]
pub struct RunArgs {
    /// `--config`, `--run-dir` (bus mode), `-q/--quiet`, `--log-level`.
    #[command(flatten)]
    pub common: tasklevel_process::CommonArgs,
    /// Standalone mode: built-in action source, no bus.
    #[arg(long)]
    pub standalone: bool,
    /// Print the configuration (defaults, then the --config file, then the flags) as
    /// TOML and exit. The `print-config` subcommand prints the defaults only.
    #[arg(long)]
    pub print_config: bool,
    /// Number of spheres.
    #[arg(long)]
    pub particles: Option<usize>,
    /// Sphere radius, m.
    #[arg(long)]
    pub radius: Option<f64>,
    /// Time step, s.
    #[arg(long)]
    pub dt: Option<f64>,
    /// rapier's `length_unit` (its tolerances scale with it): about the objects' size, m.
    #[arg(long)]
    pub length_unit: Option<f64>,
    /// Target amount a_trg, fraction of the material.
    #[arg(long)]
    pub target: Option<f64>,
    /// Receiver x range "lo,hi", m (sets `variation.receiver_x`).
    #[arg(long, value_parser = parse_range, allow_hyphen_values = true)]
    pub receiver_x: Option<[f64; 2]>,
    /// Receiver y range "lo,hi", m (sets `variation.receiver_y`).
    #[arg(long, value_parser = parse_range, allow_hyphen_values = true)]
    pub receiver_y: Option<[f64; 2]>,
    /// Frame of the pouring point: receiver or table.
    #[arg(long, value_parser = parse_pour_frame)]
    pub pour_frame: Option<PourFrame>,
    /// Flow control stops once this fraction of the material is spilled.
    #[arg(long)]
    pub spill_limit: Option<f64>,
    /// Flow control timeout, simulated s.
    #[arg(long)]
    pub timeout: Option<f64>,
    /// Run seed; episode k uses seed + k.
    #[arg(long)]
    pub seed: Option<u64>,
    /// State features: compact or redundant.
    #[arg(long)]
    pub feature_set: Option<FeatureSet>,
    /// Episodes to run (0 = forever).
    #[arg(long)]
    pub episodes: Option<u64>,
    /// Fixed actions "a0,x,z" instead of random ones (standalone).
    #[arg(long, value_parser = parse_actions)]
    pub actions: Option<[f64; 3]>,
    /// Record every episode into DIR/episode_NNNN/.
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Bus mode: first episode index (a restarted simulator continues the run).
    #[arg(long, default_value_t = 0)]
    pub start_episode: u64,
    /// Play a robot instead of joining the bus: connect to the hardware bridge at
    /// HOST:PORT and speak the robot side of its protocol (raw observations), with real
    /// physics. The bridge says which episode to start at.
    #[arg(long, value_name = "HOST:PORT", conflicts_with = "standalone")]
    pub robot: Option<String>,
    /// Bus mode: sender id in message headers.
    #[arg(long, default_value_t = 1)]
    pub source: u32,
    /// Bus mode: do not ask for lock-step plans (the planner uses what it has).
    #[arg(long)]
    pub free_running: bool,
    /// Bus mode: longest wait for a plan or for the learner, seconds.
    #[arg(long, default_value_t = 180.0)]
    pub plan_timeout: f64,
}

fn parse_floats<const N: usize>(s: &str) -> Result<[f64; N], String> {
    let v: Result<Vec<f64>, _> = s.split(',').map(|x| x.trim().parse::<f64>()).collect();
    let v = v.map_err(|e| format!("{s:?}: {e}"))?;
    v.try_into()
        .map_err(|v: Vec<f64>| format!("expected {N} comma-separated numbers, got {}", v.len()))
}

fn parse_range(s: &str) -> Result<[f64; 2], String> {
    parse_floats::<2>(s)
}

fn parse_actions(s: &str) -> Result<[f64; 3], String> {
    parse_floats::<3>(s)
}

fn parse_pour_frame(s: &str) -> Result<PourFrame, String> {
    match s {
        "receiver" => Ok(PourFrame::Receiver),
        "table" => Ok(PourFrame::Table),
        _ => Err(format!("{s:?} is neither \"receiver\" nor \"table\"")),
    }
}

impl RunArgs {
    /// The defaults, overridden by the `--config` file, overridden by the flags;
    /// validated.
    pub fn config(&self) -> anyhow::Result<SimConfig> {
        let c = tasklevel_process::config::load(
            self.common.config.as_deref(),
            |c: &mut SimConfig| self.apply_flags(c),
            SimConfig::validate,
        )?;
        Ok(c)
    }

    /// Sets the keys given as flags.
    fn apply_flags(&self, c: &mut SimConfig) {
        macro_rules! set {
            ($($f:ident => $k:ident),*) => {$(if let Some(v) = self.$f { c.$k = v; })*};
        }
        set!(particles => particles, dt => dt, length_unit => length_unit, target => target,
             spill_limit => spill_limit, timeout => flow_timeout, seed => seed,
             feature_set => feature_set, episodes => episodes, pour_frame => pour_frame);
        if let Some(r) = self.receiver_x {
            c.variation.receiver_x = Varied::Range(r);
        }
        if let Some(r) = self.receiver_y {
            c.variation.receiver_y = Varied::Range(r);
        }
        if let Some(r) = self.radius {
            c.radius = Some(r);
        }
        if let Some([g, x, z]) = self.actions {
            c.actions.mode = ActionMode::Fixed;
            c.actions.grasp = g;
            c.actions.pour_x = x;
            c.actions.pour_z = z;
        }
    }
}

/// Logs each transition at debug level.
#[derive(Debug, Default)]
pub struct LogSink;

impl TransitionSink for LogSink {
    fn transition(&mut self, t: &Transition) -> Result<(), BoxError> {
        tracing::debug!(episode = t.episode, stage = t.stage, x = ?t.x, a = ?t.a, y = ?t.y, "transition");
        Ok(())
    }
    fn episode_end(&mut self, _s: &EpisodeSummary) -> Result<(), BoxError> {
        Ok(())
    }
}

fn fmt_vec(v: &[f64]) -> String {
    let parts: Vec<String> = v.iter().map(|x| format!("{x:.4}")).collect();
    format!("[{}]", parts.join(", "))
}

/// Runs episodes in standalone mode with the built-in action source; prints each
/// stage state and the summary unless `quiet`.
pub fn run_standalone(
    cfg: &SimConfig,
    record: Option<&std::path::Path>,
    quiet: bool,
) -> anyhow::Result<Vec<EpisodeSummary>> {
    let mut source: Box<dyn ActionSource> = match cfg.actions.mode {
        ActionMode::Random => Box::new(RandomActions::with_strategies(
            cfg.seed,
            cfg.bounds.clone(),
            &cfg.strategies,
        )),
        ActionMode::Fixed => Box::new(FixedActions {
            grasp: cfg.actions.grasp,
            pour: [cfg.actions.pour_x, cfg.actions.pour_z],
            strategy: cfg.actions.strategy,
            shake: [cfg.actions.shake_amplitude, cfg.actions.shake_frequency],
        }),
    };
    let mut sink = LogSink;
    let mut out = Vec::new();
    let mut k = 0u64;
    while cfg.episodes == 0 || k < cfg.episodes {
        let dir = record.map(|d| d.join(format!("episode_{k:04}")));
        let opts = EpisodeOptions {
            index: k,
            record_dir: dir.as_deref(),
        };
        let s = run_episode_with(
            &cfg.for_episode(k),
            cfg.episode_seed(k),
            &opts,
            source.as_mut(),
            &mut sink,
        )
        .with_context(|| format!("episode {k}"))?;
        if !quiet {
            for (n, x) in s.states.iter().enumerate() {
                println!("episode {k} x{n} = {}", fmt_vec(x));
            }
            for (n, c) in s.counts.iter().enumerate() {
                println!(
                    "episode {k} counts{n}: source {} receiver {} flight {} spilled {} lost {}",
                    c.source, c.receiver, c.flight, c.spilled, c.lost
                );
            }
            for (n, a) in s.record.actions.iter().enumerate() {
                println!("episode {k} a{n} = {}", fmt_vec(a));
            }
        }
        log_episode(k, &s);
        if !quiet {
            println!(
                "episode {k} summary: return {:.4} poured {:.3} spilled {:.3} duration {:.2} s wall {:.2} s conserved {} stop {:?}",
                s.record.ret,
                s.record.poured,
                s.record.spilled,
                s.record.duration,
                s.record.wall_time,
                s.record.particles_conserved,
                s.stop_reason
            );
        }
        out.push(s);
        k += 1;
    }
    Ok(out)
}

fn run_sweep_command(a: &SweepArgs) -> anyhow::Result<()> {
    let cfg = tasklevel_process::config::load(
        a.config.as_deref(),
        |c: &mut SimConfig| {
            if let Some(n) = a.particles {
                c.particles = n;
            }
        },
        SimConfig::validate,
    )?;
    let seeds: Vec<u64> = match a.contexts {
        Some(n) => (a.first_seed..a.first_seed + n).collect(),
        None => a.seeds.clone(),
    };
    for (name, values, [lo, hi]) in [
        (
            "--shake-amplitude",
            &a.shake_amplitude,
            cfg.bounds.shake_amplitude,
        ),
        (
            "--shake-frequency",
            &a.shake_frequency,
            cfg.bounds.shake_frequency,
        ),
    ] {
        if let Some(v) = values.iter().find(|v| !(lo..=hi).contains(*v)) {
            anyhow::bail!("{name} {v} is outside the bounds [{lo}, {hi}]");
        }
    }
    let flows = sweep::FlowAction::grid(&a.strategy, &a.shake_amplitude, &a.shake_frequency);
    let points = sweep::grid(&flows, &a.grasp, &a.pour_x, &a.pour_z, &seeds);
    let bar = if std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        indicatif::ProgressBar::new(points.len() as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    let results = sweep::run_sweep(&cfg, &points, a.threads, &|done| {
        bar.set_position(done as u64)
    })?;
    bar.finish_and_clear();
    if let Some(path) = &a.csv {
        sweep::write_csv(path, &results)?;
    }
    if a.contexts.is_some() {
        match sweep::ContextComparison::new(&results) {
            Some(c) => print!("{}", c.to_table()),
            None => anyhow::bail!("the sweep has no result to compare contexts by"),
        }
        if let Some(c) = sweep::StrategyComparison::new(&results) {
            print!("\n{}", c.to_table(a.win_margin));
        }
    } else {
        print!("{}", sweep::to_tables(&results));
        if a.strategy.len() > 1 {
            print!("{}", sweep::best_mean_lines(&results));
        }
    }
    Ok(())
}

fn parse_strategy(s: &str) -> Result<Strategy, String> {
    Strategy::from_name(s).ok_or_else(|| format!("unknown strategy {s:?} (tip or shake)"))
}

/// The log line of a finished episode (standalone and bus mode alike).
pub(crate) fn log_episode(k: u64, s: &EpisodeSummary) {
    tracing::info!(
        episode = k,
        ret = format!("{:.4}", s.record.ret),
        poured = format!("{:.3}", s.record.poured),
        spilled = format!("{:.3}", s.record.spilled),
        duration = format!("{:.2}", s.record.duration),
        wall = format!("{:.2}", s.record.wall_time),
        physics = format!("{:.2}", s.physics_time),
        conserved = s.record.particles_conserved,
        stop = ?s.stop_reason,
        strategy = %s.strategy,
        "episode"
    );
}

/// What the `simulator` binary does with its command line: `--print-config`, a sweep,
/// standalone episodes, the robot stand-in, or [`run`] on the bus.
pub fn main(cli: Cli) -> anyhow::Result<()> {
    tasklevel_process::init_logging(&cli.run.common);
    if cli.run.print_config {
        print!("{}", cli.run.config()?.to_toml());
        return Ok(());
    }
    match cli.command {
        Some(Command::PrintConfig) => {
            print!("{}", SimConfig::default().to_toml());
            Ok(())
        }
        Some(Command::Sweep(a)) => run_sweep_command(&a),
        Some(Command::Render(a)) => {
            let files = render::render_recording(&a.record, &a.out, a.frames)?;
            for f in files {
                println!("{}", f.display());
            }
            Ok(())
        }
        None => {
            let cfg = cli.run.config()?;
            if cli.run.standalone {
                run_standalone(&cfg, cli.run.record.as_deref(), cli.run.common.quiet)?;
                return Ok(());
            }
            if cli.run.record.is_some() {
                return Err(tasklevel_process::usage_error(
                    "--record works in --standalone mode only",
                ));
            }
            if !(cli.run.plan_timeout.is_finite() && cli.run.plan_timeout > 0.0) {
                return Err(tasklevel_process::usage_error(
                    "--plan-timeout must be a positive number of seconds",
                ));
            }
            let opts = node::bus_options(
                &cfg,
                cli.run.source,
                !cli.run.free_running,
                std::time::Duration::from_secs_f64(cli.run.plan_timeout),
                cli.run.start_episode,
                cli.run.common.run_dir.as_deref(),
            );
            match &cli.run.robot {
                Some(addr) => robot::run_as_robot(&cfg, addr, opts.plan_timeout),
                None => {
                    let bus =
                        tasklevel_bus::Bus::from_env("simulator").context("joining the bus")?;
                    run(&cfg, bus, opts)
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn print_config_flag_applies_the_flags() -> anyhow::Result<()> {
        let cli = Cli::try_parse_from(["simulator", "--print-config", "--particles", "50"])?;
        assert!(cli.run.print_config && cli.command.is_none());
        let printed: SimConfig = toml::from_str(&cli.run.config()?.to_toml())?;
        assert_eq!(printed.particles, 50);
        let cli = Cli::try_parse_from(["simulator", "print-config"])?;
        assert!(!cli.run.print_config);
        assert!(matches!(cli.command, Some(Command::PrintConfig)));
        Ok(())
    }

    #[test]
    fn the_common_flags_keep_their_spelling_and_bad_input_exits_2() -> anyhow::Result<()> {
        let cli = Cli::try_parse_from([
            "simulator",
            "-q",
            "--run-dir",
            "r",
            "--config",
            "c.toml",
            "--log-level",
            "warn",
        ])?;
        assert!(cli.run.common.quiet);
        assert_eq!(cli.run.common.run_dir, Some(PathBuf::from("r")));
        assert_eq!(cli.run.common.config, Some(PathBuf::from("c.toml")));
        let e = cli.run.config().expect_err("c.toml does not exist");
        assert_eq!(
            tasklevel_process::error_exit_code(&e),
            tasklevel_process::EXIT_BAD_USAGE
        );
        // The sweep keeps its own --config.
        let cli = Cli::try_parse_from(["simulator", "sweep", "--config", "s.toml"])?;
        let Some(Command::Sweep(a)) = cli.command else {
            panic!("not a sweep");
        };
        assert_eq!(a.config, Some(PathBuf::from("s.toml")));
        let cli = Cli::try_parse_from(["simulator", "--particles", "0"])?;
        let e = cli.run.config().expect_err("0 particles");
        assert_eq!(
            tasklevel_process::error_exit_code(&e),
            tasklevel_process::EXIT_BAD_USAGE
        );
        let e = main(Cli::try_parse_from([
            "simulator",
            "--episodes",
            "1",
            "--record",
            "/nonexistent",
        ])?)
        .expect_err("--record without --standalone");
        assert_eq!(
            tasklevel_process::error_exit_code(&e),
            tasklevel_process::EXIT_BAD_USAGE
        );
        Ok(())
    }
}
