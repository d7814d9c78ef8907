//! What the learned chain of a run predicts over the pouring point: loads the stage
//! checkpoints of a run directory and prints, for one context x0 and grasp
//! a0, the planner's objective J and the predicted poured amount (mean ± sd) over a
//! grid of pour_x × pour_z. For looking at why a plan went where it went.
//!
//! `cargo run --release -p tasklevel-planner --example landscape -- RUN_DIR X0 [A0] [TARGET]`
//! (X0: every component of x0, comma-separated, as episodes.csv's `x0_*` columns give it)
//! (`LANDSCAPE_UNCERTAINTY=mean_only|own_error` evaluates as the planner key `uncertainty`;
//! `LANDSCAPE_ZS=0.05,0.08` sets the pour_z columns). The feature set is the run's
//! (`RUN_DIR/planner.toml`).

use anyhow::{Context, Result, bail};
use nalgebra::DMatrix;
use tasklevel_ddp::{CovPropagation, EvalConfig, Evaluator};
use tasklevel_planner::config::PlannerConfig;
use tasklevel_planner::planning::PlannerCore;
use tasklevel_process::ProcessConfig;
use tasklevel_task::Reward;

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [run_dir, x0, rest @ ..] = args.as_slice() else {
        bail!("usage: landscape RUN_DIR X0 [A0] [TARGET] (X0: the comma-separated x0)");
    };
    let x0: Vec<f64> = x0
        .split(',')
        .map(|v| v.parse::<f64>())
        .collect::<Result<_, _>>()
        .context("X0")?;
    let a0: f64 = rest.first().map_or(Ok(0.3), |v| v.parse())?;
    let target: f64 = rest.get(1).map_or(Ok(0.5), |v| v.parse())?;
    let run_dir = std::path::Path::new(run_dir);
    let config = PlannerConfig::load(&run_dir.join("planner.toml"))?;
    let set = config.feature_set;
    let bounds = config.bounds.clone();
    let mut core = PlannerCore::new(config)?;
    for n in 0..tasklevel_task::NUM_SUBPROCESSES {
        let path = run_dir.join(format!("models/stage-{n}.model"));
        let bytes = std::fs::read(&path).with_context(|| format!("{}", path.display()))?;
        core.accept_checkpoint(n, &bytes)
            .with_context(|| format!("{} (feature set {set})", path.display()))?;
    }
    if x0.len() != set.dims()[0] {
        bail!(
            "X0 has {} values, x0 of the {set} set {:?}",
            x0.len(),
            set.feature_names(0)?
        );
    }
    let names = set.feature_names(2)?;
    let lip_x = names.iter().position(|f| f == "lip_x").context("lip_x")?;
    let collision = names.iter().position(|f| f == "collision");
    let chain = core.chain(&Reward::new(target))?;
    // LANDSCAPE_UNCERTAINTY: "propagated" (default), "mean_only" or "own_error".
    let covariance = match std::env::var("LANDSCAPE_UNCERTAINTY").as_deref() {
        Ok("mean_only") => CovPropagation::MeanOnly,
        Ok("own_error") => CovPropagation::OwnError,
        Ok("propagated") | Err(_) => CovPropagation::Diagonal,
        Ok(other) => bail!("LANDSCAPE_UNCERTAINTY {other:?}: propagated, mean_only or own_error"),
    };
    let config = EvalConfig {
        covariance,
        ..EvalConfig::default()
    };
    let eval = Evaluator::new(&chain, 0, &x0, config)?;
    let [x_lo, x_hi] = bounds.pour_x;
    let xs: Vec<f64> = (0..=30)
        .map(|i| x_lo + (x_hi - x_lo) * i as f64 / 30.0)
        .collect();
    let [z_lo, z_hi] = bounds.pour_z;
    let zs: Vec<f64> = match std::env::var("LANDSCAPE_ZS") {
        Ok(list) => list
            .split(',')
            .map(|v| v.parse::<f64>())
            .collect::<Result<_, _>>()
            .context("LANDSCAPE_ZS")?,
        Err(_) => (0..4)
            .map(|i| z_lo + (z_hi - z_lo) * (i as f64 + 0.5) / 4.0)
            .collect(),
    };
    println!("J (predicted poured mean±sd) at a0 = {a0}, x0 = {x0:?}, target {target}");
    print!("{:>7}", "pour_x");
    for &z in &zs {
        print!(" | {:>22}", format!("z = {z}"));
    }
    println!();
    for &x in &xs {
        let mut p = DMatrix::zeros(3, zs.len());
        for (j, &z) in zs.iter().enumerate() {
            p[(0, j)] = a0;
            p[(1, j)] = x;
            p[(2, j)] = z;
        }
        let e = eval.evaluate(&p)?;
        let x4 = e.states.last().context("no final state")?;
        print!("{x:>7.3}");
        for j in 0..zs.len() {
            let sd = x4.cov[j][(0, 0)].max(0.0).sqrt();
            print!(
                " | {:>8.2} ({:>5.2}±{:>4.2})",
                e.value[j],
                x4.mean[(0, j)],
                sd
            );
        }
        println!();
    }
    println!(
        "\nper stage at z = {}: predicted lip_x (x2), flow centre x (x3), poured (x4)",
        zs[1]
    );
    for &x in &xs {
        let mut p = DMatrix::zeros(3, 1);
        p[(0, 0)] = a0;
        p[(1, 0)] = x;
        p[(2, 0)] = zs[1];
        let e = eval.evaluate(&p)?;
        let m = |k: usize, i: usize| e.states[k].mean[(i, 0)];
        let sd = |k: usize, i: usize| e.states[k].cov[0][(i, i)].max(0.0).sqrt();
        println!(
            "{x:>7.3}: lip_x {:>6.3}±{:.3}  flow_cx {:>6.3}±{:.3}  left {:>5.2}  poured {:>5.2}±{:.2}",
            m(2, lip_x),
            sd(2, lip_x),
            m(3, 1),
            sd(3, 1),
            m(3, 0),
            m(4, 0),
            sd(4, 0)
        );
        if std::env::var_os("LANDSCAPE_X2").is_some() {
            // The flow model alone at the predicted x2 mean (no input uncertainty), and
            // with the collision (where the feature set has one) set to 0.
            let mut x2: Vec<f64> = (0..e.states[2].mean.nrows()).map(|i| m(2, i)).collect();
            let flow = chain.model(2).context("stage 2 model")?;
            let (y, c) = flow.predict_one(&x2, None)?;
            print!(
                "         flow model at the x2 mean: cx {:.3}±{:.3}",
                y[1],
                c[(1, 1)].sqrt()
            );
            if let Some(k) = collision {
                x2[k] = 0.0;
                let (y0, c0) = flow.predict_one(&x2, None)?;
                print!(
                    "; with collision 0: cx {:.3}±{:.3}",
                    y0[1],
                    c0[(1, 1)].sqrt()
                );
            }
            println!();
            let x2: Vec<String> = (0..e.states[2].mean.nrows())
                .map(|i| format!("{:.4}±{:.4}", m(2, i), sd(2, i)))
                .collect();
            println!("         x2 = {}", x2.join(" "));
        }
    }
    Ok(())
}
