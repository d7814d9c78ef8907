//! The learning metrics of one run and their spread over seeds: the one definition that
//! runs.csv, summary.csv, the printed summary and the tests use.

use crate::results::{EpisodeRow, moving_average};

/// Episodes at the end of a run that the "last" metrics average over (fewer if the run
/// is shorter).
pub const LAST: usize = 20;
/// Window of the moving averages (settling episode, curves).
pub const WINDOW: usize = 5;
/// The moving average of |poured − target| must stay at or below this to count as settled.
pub const SETTLED_ERROR: f64 = 0.1;
/// An episode is clean when at most this fraction spilled.
pub const CLEAN_SPILL: f64 = 0.02;

/// What the metrics need of one episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outcome {
    /// Reward of the final state.
    pub episode_return: f64,
    /// Fraction of the material in the receiver.
    pub poured: f64,
    /// Fraction of the material spilled.
    pub spilled: f64,
    /// Target amount of the episode.
    pub target: f64,
}

impl Outcome {
    /// |poured − target|.
    pub fn target_error(&self) -> f64 {
        (self.poured - self.target).abs()
    }
}

impl From<&EpisodeRow> for Outcome {
    fn from(r: &EpisodeRow) -> Self {
        Self {
            episode_return: r.episode_return,
            poured: r.poured,
            spilled: r.spilled,
            target: r.target,
        }
    }
}

/// The metrics of one run (episodes in order, the first is episode 0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunMetrics {
    /// Episodes of the run.
    pub episodes: usize,
    /// min(LAST, episodes).
    pub last_n: usize,
    /// Mean |poured − target| over the last `last_n` episodes.
    pub last_error: f64,
    /// Mean spilled fraction over the last `last_n` episodes.
    pub last_spill: f64,
    /// Episodes among the last `last_n` with spilled ≤ CLEAN_SPILL.
    pub last_clean: usize,
    /// Mean return over the last `last_n` episodes.
    pub last_return: f64,
    /// Mean return over all episodes.
    pub mean_return: f64,
    /// First episode from which the WINDOW-episode trailing moving average of
    /// |poured − target| stays ≤ SETTLED_ERROR to the end; None if it never does.
    pub settled_at: Option<usize>,
    /// The held-out evaluation of the run's final models, when the run made one
    /// (`[run] evaluate`).
    pub heldout: Option<HeldOutMetrics>,
}

/// What the held-out evaluation of a run's final models measured (the last line of its
/// `heldout-summary.csv`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeldOutMetrics {
    /// Episodes the models had learned from.
    pub after_episodes: u64,
    /// Mean |poured − target| over the contexts.
    pub error: f64,
    /// Mean spilled fraction.
    pub spill: f64,
    /// Largest |poured − target|.
    pub max_error: f64,
    /// Contexts with |poured − target| above 0.15.
    pub above_015: f64,
}

impl HeldOutMetrics {
    /// Every line of `heldout-summary.csv` in `run_dir` (none when the run made no
    /// held-out evaluation; a malformed file is an error naming it).
    pub fn read_all(run_dir: &std::path::Path) -> anyhow::Result<Vec<Self>> {
        let path = run_dir.join(crate::heldout::HELDOUT_SUMMARY_CSV);
        if !path.is_file() {
            return Ok(Vec::new());
        }
        let t = super::table::CsvTable::read(&path)?;
        let [after, error, spill, max_error, above] = [
            "after_episodes",
            "mean_error",
            "mean_spill",
            "max_error",
            "above_015",
        ]
        .map(|c| t.numbers(c));
        let (after, error, spill, max_error, above) = (after?, error?, spill?, max_error?, above?);
        Ok((0..t.rows.len())
            .map(|i| Self {
                after_episodes: after[i] as u64,
                error: error[i],
                spill: spill[i],
                max_error: max_error[i],
                above_015: above[i],
            })
            .collect())
    }
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 { f64::NAN } else { sum / n as f64 }
}

/// The metrics of a run with these episodes (means of an empty run are NaN).
pub fn run_metrics(episodes: &[Outcome]) -> RunMetrics {
    run_metrics_last(episodes, LAST)
}

/// [`run_metrics`] with the "last" metrics over the last `last` episodes.
pub fn run_metrics_last(episodes: &[Outcome], last: usize) -> RunMetrics {
    let n = episodes.len();
    let last_n = last.min(n);
    let last = &episodes[n - last_n..];
    let errors: Vec<f64> = episodes.iter().map(Outcome::target_error).collect();
    let ma = moving_average(&errors, WINDOW);
    let settled_from = ma
        .iter()
        .rposition(|&e| e.is_nan() || e > SETTLED_ERROR)
        .map_or(0, |i| i + 1);
    RunMetrics {
        episodes: n,
        last_n,
        last_error: mean(last.iter().map(Outcome::target_error)),
        last_spill: mean(last.iter().map(|o| o.spilled)),
        last_clean: last.iter().filter(|o| o.spilled <= CLEAN_SPILL).count(),
        last_return: mean(last.iter().map(|o| o.episode_return)),
        mean_return: mean(episodes.iter().map(|o| o.episode_return)),
        settled_at: (settled_from < n).then_some(settled_from),
        heldout: None,
    }
}

/// A metric of a run as one number, with its names.
#[derive(Debug, Clone, Copy)]
pub struct Metric {
    /// Column name in runs.csv and summary.csv.
    pub key: &'static str,
    /// Row label of the printed summary.
    pub label: &'static str,
    /// The metric's value for a run.
    pub value: fn(&RunMetrics) -> f64,
}

impl Metric {
    const fn new(key: &'static str, label: &'static str, value: fn(&RunMetrics) -> f64) -> Self {
        Self { key, label, value }
    }
}

/// Every metric, in report order. `settled` counts a run that never settles as its
/// episode count.
pub const METRICS: [Metric; 10] = [
    Metric::new("last_error", "last-N mean |poured − target|", |m| {
        m.last_error
    }),
    Metric::new("last_spill", "last-N mean spilled fraction", |m| {
        m.last_spill
    }),
    Metric::new("last_clean", "last-N episodes with spill ≤ 2 %", |m| {
        m.last_clean as f64
    }),
    Metric::new("last_return", "last-N mean return", |m| m.last_return),
    Metric::new("mean_return", "all-episode mean return", |m| m.mean_return),
    Metric::new("settled", "settled from episode (5-ep MA ≤ 0.1)", |m| {
        m.settled_at.unwrap_or(m.episodes) as f64
    }),
    Metric::new("heldout_error", "held-out mean |poured − target|", |m| {
        m.heldout.map_or(f64::NAN, |h| h.error)
    }),
    Metric::new("heldout_spill", "held-out mean spilled fraction", |m| {
        m.heldout.map_or(f64::NAN, |h| h.spill)
    }),
    Metric::new("heldout_max", "held-out max |poured − target|", |m| {
        m.heldout.map_or(f64::NAN, |h| h.max_error)
    }),
    Metric::new("heldout_above", "held-out contexts above 0.15", |m| {
        m.heldout.map_or(f64::NAN, |h| h.above_015)
    }),
];

/// Mean, sample standard deviation (NaN below two values), minimum and maximum.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spread {
    /// Mean (NaN for no values).
    pub mean: f64,
    /// Sample standard deviation (n − 1 in the denominator; NaN below two values).
    pub sd: f64,
    /// Smallest value (NaN for no values).
    pub min: f64,
    /// Largest value (NaN for no values).
    pub max: f64,
}

impl Spread {
    /// The spread of `v` (NaN values take part as they are).
    pub fn of(v: &[f64]) -> Self {
        let m = mean(v.iter().copied());
        let sd = if v.len() < 2 {
            f64::NAN
        } else {
            (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
        };
        let (min, max) = if v.is_empty() {
            (f64::NAN, f64::NAN)
        } else {
            v.iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &x| {
                    (l.min(x), h.max(x))
                })
        };
        Self {
            mean: m,
            sd,
            min,
            max,
        }
    }
}

/// A config's metrics over its completed runs.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigSummary {
    /// Completed runs summarised.
    pub runs: usize,
    /// One per entry of [`METRICS`].
    pub spreads: Vec<Spread>,
    /// Runs that never settled (counted as their episode count in `settled`).
    pub never_settled: usize,
}

/// Summarises the metrics of a config's completed runs.
pub fn summarise(runs: &[RunMetrics]) -> ConfigSummary {
    ConfigSummary {
        runs: runs.len(),
        spreads: METRICS
            .iter()
            .map(|m| Spread::of(&runs.iter().map(m.value).collect::<Vec<_>>()))
            .collect(),
        never_settled: runs.iter().filter(|r| r.settled_at.is_none()).count(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(poured: f64, spilled: f64, ret: f64) -> Outcome {
        Outcome {
            episode_return: ret,
            poured,
            spilled,
            target: 0.5,
        }
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn a_long_run_averages_its_last_twenty_episodes() {
        // 10 bad episodes (error 0.4, spill 0.3, return -16) then 20 good ones
        // (error 0.02, spill 0.01, return -0.05).
        let mut v = vec![ep(0.1, 0.3, -16.0); 10];
        v.extend(vec![ep(0.52, 0.01, -0.05); 20]);
        let m = run_metrics(&v);
        assert_eq!((m.episodes, m.last_n), (30, 20));
        assert!(close(m.last_error, 0.02), "{m:?}");
        assert!(close(m.last_spill, 0.01));
        assert_eq!(m.last_clean, 20);
        assert!(close(m.last_return, -0.05));
        assert!(close(m.mean_return, (10.0 * -16.0 + 20.0 * -0.05) / 30.0));
        // The 5-episode average of the error: episodes 10..13 still average in a bad
        // episode ((0.4·k + 0.02·(5 − k))/5 > 0.1 for k ≥ 2 bad ones); at episode 13 one
        // bad episode is left: (0.4 + 4·0.02)/5 = 0.096 ≤ 0.1.
        assert_eq!(m.settled_at, Some(13));
    }

    #[test]
    fn a_run_that_never_settles_says_so_and_counts_as_its_length() {
        let v: Vec<Outcome> = (0..8)
            .map(|i| ep(if i % 2 == 0 { 0.5 } else { 0.0 }, 0.05, -1.0))
            .collect();
        let m = run_metrics(&v);
        // The last average holds two or three misses of 0.5: never ≤ 0.1.
        assert_eq!(m.settled_at, None);
        assert_eq!((METRICS[5].value)(&m), 8.0);
        assert_eq!(m.last_clean, 0);
    }

    #[test]
    fn a_late_relapse_resets_the_settling_episode() {
        let mut v = vec![ep(0.5, 0.0, 0.0); 9];
        v.push(ep(1.0, 0.0, -25.0)); // error 0.5 at episode 9: the average there is 0.1
        assert_eq!(run_metrics(&v).settled_at, Some(0));
        v.push(ep(0.45, 0.0, 0.0)); // (0.5 + 0.05)/5 = 0.11 > 0.1 at episode 10
        assert_eq!(run_metrics(&v).settled_at, None);
        v.extend(vec![ep(0.5, 0.0, 0.0); 4]); // episode 14 drops the bad one
        assert_eq!(run_metrics(&v).settled_at, Some(14));
    }

    #[test]
    fn a_short_run_uses_all_its_episodes_as_the_last_ones() {
        let v = [
            ep(0.5, 0.0, 0.0),
            ep(0.4, 0.03, -1.0),
            ep(0.45, 0.02, -0.25),
        ];
        let m = run_metrics(&v);
        assert_eq!((m.episodes, m.last_n), (3, 3));
        assert!(close(m.last_error, 0.05));
        assert!(close(m.last_spill, 0.05 / 3.0));
        assert_eq!(m.last_clean, 2, "spill exactly 0.02 is clean");
        assert!(close(m.last_return, m.mean_return));
        // Averages 0, 0.05, 0.05: settled from the start.
        assert_eq!(m.settled_at, Some(0));
        let empty = run_metrics(&[]);
        assert_eq!((empty.last_n, empty.settled_at), (0, None));
        assert!(empty.last_error.is_nan());
    }

    #[test]
    fn spread_over_seeds() {
        let s = Spread::of(&[1.0, 2.0, 6.0]);
        assert!(close(s.mean, 3.0));
        assert!(close(s.sd, 7.0f64.sqrt()), "sample sd: {s:?}");
        assert_eq!((s.min, s.max), (1.0, 6.0));
        assert!(Spread::of(&[4.0]).sd.is_nan());
        assert!(Spread::of(&[]).mean.is_nan());
    }

    #[test]
    fn summary_counts_never_as_the_episode_count() {
        let settled = run_metrics(&[ep(0.5, 0.0, 0.0); 6]);
        let never = run_metrics(&[ep(0.0, 0.5, -25.25); 6]);
        let s = summarise(&[settled, never]);
        assert_eq!((s.runs, s.never_settled), (2, 1));
        let i = METRICS
            .iter()
            .position(|m| m.key == "settled")
            .expect("settled");
        assert_eq!(
            (s.spreads[i].mean, s.spreads[i].min, s.spreads[i].max),
            (3.0, 0.0, 6.0)
        );
        let r = METRICS
            .iter()
            .position(|m| m.key == "last_return")
            .expect("return");
        assert!(close(s.spreads[r].mean, -25.25 / 2.0));
    }
}
