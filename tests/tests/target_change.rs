//! A run that changes its target: `[run] target_changes` reaches the simulator, each
//! episode is rewarded (and recorded) under its own target, and the models are not
//! reset (the learner's log holds every episode's transitions in one run).

use anyhow::Result;
use std::time::Duration;
use tasklevel_learner::transitions_log;
use tasklevel_system_tests::{Harness, num, read_csv, run_launcher};

#[test]
fn a_target_change_rewards_each_episode_under_its_own_target() -> Result<()> {
    let h = Harness::new("target", Duration::from_secs(300))?;
    let file = h.dir.join("target.toml");
    std::fs::write(
        &file,
        format!(
            "[run]\nname = \"target\"\nruns_dir = \"{}\"\nseed = 4\nepisodes = 6\nmodel = \"lwr\"\n\
             target = 0.5\ntarget_changes = [{{ from_episode = 3, target = 0.3 }}, \
             {{ from_episode = 5, target = 0.7 }}]\n\n\
             [simulator]\nparticles = 100\n\n\
             [planner]\nrandom_starts = 4\nscreening = 64\nrefine_levels = 0\nmax_iterations = 20\n",
            h.dir.join("runs").display()
        ),
    )?;
    let run_dir = h.dir.join("run");
    run_launcher(&h, &file, &run_dir)?;
    let csv = read_csv(&run_dir.join("episodes.csv"))?;
    let want = [0.5, 0.5, 0.5, 0.3, 0.3, 0.7];
    assert_eq!(csv.rows.len(), want.len());
    for (e, (row, target)) in csv.rows.iter().zip(want).enumerate() {
        assert_eq!(num(row, "target")?, target, "episode {e}");
        let reward = tasklevel_task::Reward::new(target)
            .of_amounts(num(row, "poured")?, num(row, "spilled")?)?;
        assert!(
            (num(row, "return")? - reward).abs() < 1e-9,
            "episode {e}: the return is not the reward under its target"
        );
    }
    let records = transitions_log::read(&run_dir.join(transitions_log::LOG_FILE))?.records;
    assert_eq!(records.len(), 4 * want.len(), "one learner, every episode");
    Ok(())
}
