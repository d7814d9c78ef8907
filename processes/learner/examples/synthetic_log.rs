//! Writes a run directory whose transitions.log holds EPISODES episodes of deterministic
//! synthetic transitions (compact features), for trying `learner --replay` without a
//! simulator: `cargo run --release --example synthetic_log -- DIR [EPISODES]`.

use anyhow::{Context, Result};
use tasklevel_learner::{Learner, LearnerConfig, synthetic};

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = std::path::PathBuf::from(args.next().context("usage: synthetic_log DIR [EPISODES]")?);
    let episodes: u64 = args
        .next()
        .map_or(Ok(60), |s| s.parse())
        .context("EPISODES")?;
    std::fs::create_dir_all(&dir)?;
    let (mut l, st) = Learner::open(&dir, LearnerConfig::default())?;
    let spec = l.spec().clone();
    let first = st.records as u64;
    for seq in first..episodes * spec.stages.len() as u64 {
        l.ingest(&synthetic::transition(&spec, 1, seq))?;
    }
    l.commit()?;
    println!("{}: {} transitions", dir.display(), l.logged());
    Ok(())
}
