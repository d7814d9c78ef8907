//! A run while its processes work: episode summaries in (to episodes.csv and the
//! progress bar), processes that exit or fail (restarted, bounded), the chaos schedule's
//! kills, and when the run is done.

use crate::chaos;
use crate::results::{CsvWriter, EpisodeRow, RowLayout};
use crate::supervise::{self, Exit, Supervisor};
use anyhow::{Result, bail};
use indicatif::ProgressBar;
use std::path::Path;
use std::time::{Duration, Instant};
use tasklevel_bus::{Bus, BusError};
use tasklevel_msgs::EpisodeSummary;

/// The episode summaries arriving on the bus, turned into rows of episodes.csv.
pub(super) struct Summaries<'a> {
    pub(super) sub: &'a mut tasklevel_bus::Subscriber<EpisodeSummary>,
    pub(super) layout: &'a RowLayout,
    pub(super) csv: &'a mut CsvWriter,
    pub(super) bar: &'a ProgressBar,
}

impl Summaries<'_> {
    /// Takes every summary waiting; a summary of an episode already in `rows` (sent
    /// again by a restarted source, or replayed by a restarted tunnel) is dropped.
    fn take(&mut self, rows: &mut Vec<EpisodeRow>, restarts: u32) -> Result<()> {
        while let Some(s) = self.sub.try_recv()? {
            let (source, episode) = (s.header.source, s.header.episode);
            if rows
                .iter()
                .any(|r| r.source == source && r.episode == episode)
            {
                tracing::debug!(
                    source = s.header.source,
                    episode = s.header.episode,
                    "a summary of an episode already in episodes.csv arrived again; dropped"
                );
                continue;
            }
            let mut row = EpisodeRow::from_summary(&s, self.layout);
            row.restarts = restarts;
            self.csv.append(&row)?;
            let kind = if row.exploratory != 0 {
                "explore"
            } else {
                "planned"
            };
            self.bar.set_message(format!(
                "last return {:.3} (poured {:.3}, spilled {:.3}, {kind})",
                row.episode_return, row.poured, row.spilled
            ));
            self.bar.inc(1);
            tracing::info!(
                source = row.source,
                episode = row.episode,
                ret = format!("{:.4}", row.episode_return),
                poured = format!("{:.3}", row.poured),
                spilled = format!("{:.3}", row.spilled),
                predicted = format!("{:.4}", row.predicted_return),
                kind,
                "episode"
            );
            rows.push(row);
        }
        Ok(())
    }
}

/// How long a (re)started process runs before the run may stop it (it must have set up
/// its SIGTERM handling, which comes with its bus node).
const SETTLE: Duration = Duration::from_secs(1);

/// Rows of episodes.csv from `source`.
fn rows_of(rows: &[EpisodeRow], source: u32) -> u64 {
    rows.iter().filter(|r| r.source == source).count() as u64
}

/// What a run watches with, fixed for the run.
pub(super) struct Watch<'a> {
    pub(super) bus: &'a Bus,
    pub(super) sup: &'a mut Supervisor,
    pub(super) summaries: Summaries<'a>,
    pub(super) bar: &'a ProgressBar,
    pub(super) run_dir: &'a Path,
    /// The episode sources (simulators or the bridge): their clean exits end the run.
    pub(super) sources: &'a [String],
    pub(super) episodes: u64,
    pub(super) max_restarts: u32,
}

/// What a run has seen so far.
#[derive(Default)]
pub(super) struct Seen {
    /// The rows written to episodes.csv, in episode order.
    pub(super) rows: Vec<EpisodeRow>,
    /// Stopped by SIGINT/SIGTERM.
    pub(super) interrupted: bool,
    /// The sources that exited cleanly.
    sources_done: std::collections::BTreeSet<String>,
    /// When the last of them did.
    source_done_at: Option<Instant>,
    all_in_at: Option<Instant>,
    /// Processes that died, with the time their restart is due.
    restarts_due: Vec<(Instant, String)>,
}

impl Watch<'_> {
    /// Watches until every summary is in and the source is done (or it is interrupted,
    /// or a process cannot go on), killing processes on `chaos`'s schedule.
    pub(super) fn run(
        &mut self,
        seen: &mut Seen,
        mut chaos: Option<&mut chaos::KillPlan>,
    ) -> Result<()> {
        loop {
            let wait = if chaos.is_some() || !seen.restarts_due.is_empty() {
                Duration::from_millis(10)
            } else {
                Duration::from_millis(200)
            };
            match self.bus.wait_any(&[self.summaries.sub.listener()], wait) {
                Ok(_) => self.summaries.sub.clear_events(),
                Err(BusError::Terminated) => {
                    seen.interrupted = true;
                    supervise::say(self.bar, "interrupted: stopping all processes");
                    return Ok(());
                }
                Err(e) => return Err(e.into()),
            }
            self.summaries
                .take(&mut seen.rows, self.sup.total_restarts())?;
            if seen.rows.len() as u64 >= self.episodes
                && self.none_restarting(seen)
                && self.all_in_and_done(seen)
            {
                return Ok(());
            }
            if let Some(plan) = chaos.as_deref_mut() {
                plan.kill_due(self.sup, seen.rows.len(), self.bar);
            }
            self.handle_exits(seen)?;
            self.start_due_restarts(seen)?;
            if let Some(t) = seen.source_done_at {
                // The source is done; give the last summaries a moment to arrive.
                if t.elapsed() > Duration::from_secs(5) {
                    bail!(
                        "{} finished but only {} of {} episode summaries arrived",
                        self.sources.join(", "),
                        seen.rows.len(),
                        self.episodes
                    );
                }
            }
        }
    }

    /// No process is due for a restart, and none was (re)started in the last
    /// [`SETTLE`]: a learner that died after acking the last transitions is restarted
    /// and can take SIGTERM (train what waits, checkpoint) before the run stops.
    fn none_restarting(&self, seen: &Seen) -> bool {
        seen.restarts_due.is_empty() && self.sup.youngest_age().is_none_or(|a| a >= SETTLE)
    }

    /// Every summary is in: true once the run can stop.
    fn all_in_and_done(&self, seen: &mut Seen) -> bool {
        // Every summary is in; the source exits once the learner has acked its
        // last transitions (stopping everyone now could lose them). A host of a
        // multi-host run without the source is done once the summaries are in: each was
        // sent only after the learner had acked that episode's transitions.
        if seen.source_done_at.is_some() || self.sources.is_empty() {
            return true;
        }
        let t = seen.all_in_at.get_or_insert_with(Instant::now);
        if t.elapsed() > Duration::from_secs(30) {
            let sources = self.sources.join(", ");
            tracing::warn!(%sources, "still running 30 s after the last episode; stopping it");
            return true;
        }
        false
    }

    /// The source's clean exit is noted; another clean exit ends the run with an error;
    /// a failed process is due for a restart (or, past `max_restarts`, ends the run).
    fn handle_exits(&mut self, seen: &mut Seen) -> Result<()> {
        let run_dir = self.run_dir;
        let max_restarts = self.max_restarts;
        for exit in self.sup.poll_exits()? {
            match exit {
                Exit::Clean(name) if self.sources.contains(&name) => {
                    seen.sources_done.insert(name);
                    if seen.sources_done.len() == self.sources.len() {
                        seen.source_done_at.get_or_insert_with(Instant::now);
                    }
                }
                Exit::Clean(name) => {
                    bail!(
                        "{name} exited before the run ended; see {}/logs/{name}.log",
                        run_dir.display()
                    )
                }
                Exit::Failed(name, why, lived) => {
                    if self.sup.restarts(&name) >= max_restarts {
                        bail!(
                            "{name} failed ({why}) and was restarted {max_restarts} times \
                             already; see {}/logs/{name}.log",
                            run_dir.display()
                        );
                    }
                    let delay = self.sup.restart_delay(&name, &why, lived);
                    supervise::say(
                        self.bar,
                        format!(
                            "{name} failed ({why}); restarting in {:.1} s",
                            delay.as_secs_f64()
                        ),
                    );
                    tracing::warn!(process = %name, %why, delay_s = delay.as_secs_f64(), "restarting");
                    seen.restarts_due.push((Instant::now() + delay, name));
                }
            }
        }
        Ok(())
    }

    /// Starts the processes whose restart is due.
    fn start_due_restarts(&mut self, seen: &mut Seen) -> Result<()> {
        let now = Instant::now();
        let (due, later): (Vec<_>, Vec<_>) =
            seen.restarts_due.drain(..).partition(|(t, _)| *t <= now);
        seen.restarts_due = later;
        for (_, name) in due {
            let extra: Vec<String> = if self.sources.contains(&name) {
                // Every summary the source sent before it died is in the subscriber's
                // queue: take them, so it restarts at the first episode not finished.
                self.summaries
                    .take(&mut seen.rows, self.sup.total_restarts())?;
                let done = rows_of(&seen.rows, crate::config::source_id(&name));
                vec!["--start-episode".into(), done.to_string()]
            } else {
                vec![]
            };
            let extra: Vec<&str> = extra.iter().map(String::as_str).collect();
            self.sup.start(&name, &extra)?;
        }
        Ok(())
    }
}
