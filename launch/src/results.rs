//! What a run leaves behind: `episodes.csv` rows from episode summaries, the learning
//! curve (PNG + SVG) and the summary table.

use anyhow::{Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::io::Write;
use std::path::Path;
use tasklevel_msgs::EpisodeSummary;

/// One row of `episodes.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRow {
    /// The source that ran it (its simulator's source id; 1 with one simulator).
    pub source: u32,
    /// Episode index of that source.
    pub episode: u64,
    /// Reward of the final state (column `return`).
    pub episode_return: f64,
    /// Fraction of the material in the receiver at the end.
    pub poured: f64,
    /// Fraction of the material spilled.
    pub spilled: f64,
    /// Target amount of the episode (NaN when the summary carried none).
    pub target: f64,
    /// Executed actions, flattened over the stages that have one.
    pub actions: Vec<f64>,
    /// Bit n: stage n's action was exploratory.
    pub exploratory: u8,
    /// The first plan replayed a past episode's actions instead of the optimised plan.
    pub replayed: bool,
    /// The planner's predicted return at the first decision stage (of the actions run).
    pub predicted_return: f64,
    /// The optimised plan's own predicted return there (differs when `replayed`).
    pub planned_return: f64,
    /// The flow-control strategy that ran (`tip` or `shake`).
    pub strategy: tasklevel_task::Strategy,
    /// Per strategy, the first plan's predicted return on that strategy's branch (NaN
    /// when it was not planned: exploratory, replayed, or not in the task).
    pub branch_returns: [f64; tasklevel_msgs::NUM_STRATEGIES],
    /// Total planning time of the episode, ms.
    pub plan_time_ms: f64,
    /// Model versions (samples included; 0: no model) the first plan used, by
    /// sub-process id.
    pub model_versions: Vec<u64>,
    /// Particle accounting held at every stage boundary.
    pub particles_conserved: bool,
    /// Simulated duration of the episode, s.
    pub sim_time_s: f64,
    /// Wall time of the episode, s.
    pub wall_time_s: f64,
    /// The episode was broken off (e.g. the robot disconnected mid-episode).
    pub aborted: bool,
    /// Process restarts in the run before this row was written.
    pub restarts: u32,
    /// The episode's x0 (its context), as many values as the feature set's x0 has.
    pub initial_state: Vec<f64>,
}

/// What the rows of one run's episodes.csv hold: the decision stages with their action
/// dimensions, and the x0 dimension.
#[derive(Debug, Clone, PartialEq)]
pub struct RowLayout {
    /// (sub-process id, action dimension) of each sub-process with an action.
    pub decision: Vec<(usize, usize)>,
    /// Sub-processes of the task (4; 5 with shaking): the model versions listed.
    pub models: usize,
    /// Dimension of x0.
    pub x0_dim: usize,
}

impl EpisodeRow {
    /// The row of summary `s`; `decision_stages` lists (stage, action dimension). A stage
    /// an aborted episode never ran gets NaN actions, so every row has every column.
    pub fn from_summary(s: &EpisodeSummary, layout: &RowLayout) -> Self {
        let actions = layout
            .decision
            .iter()
            .flat_map(|&(n, dim)| {
                let a = s.actions.get(n).map(|a| a.as_slice()).unwrap_or_default();
                if a.len() == dim {
                    a.to_vec()
                } else {
                    vec![f64::NAN; dim]
                }
            })
            .collect();
        Self {
            source: s.header.source,
            episode: s.header.episode,
            episode_return: s.episode_return,
            poured: s.poured,
            spilled: s.spilled,
            target: s
                .reward_params
                .as_slice()
                .first()
                .copied()
                .unwrap_or(f64::NAN),
            actions,
            exploratory: s.exploratory_stages,
            replayed: s.replayed != 0,
            predicted_return: s.predicted_return,
            planned_return: s.planned_return,
            strategy: tasklevel_task::Strategy::from_index(s.strategy as usize).unwrap_or_default(),
            branch_returns: std::array::from_fn(|k| {
                if s.branches_planned & (1 << k) != 0 {
                    s.branch_returns[k]
                } else {
                    f64::NAN
                }
            }),
            plan_time_ms: s.plan_time_us as f64 / 1e3,
            model_versions: s.model_versions[..layout.models.min(s.model_versions.len())].to_vec(),
            particles_conserved: s.particles_conserved == 1,
            sim_time_s: s.duration,
            wall_time_s: s.wall_time,
            aborted: s.aborted != 0,
            restarts: 0,
            initial_state: {
                let x0 = s.initial_state.as_slice();
                (0..layout.x0_dim)
                    .map(|i| x0.get(i).copied().unwrap_or(f64::NAN))
                    .collect()
            },
        }
    }

    /// |poured − target|.
    pub fn target_error(&self) -> f64 {
        (self.poured - self.target).abs()
    }
}

/// Columns that depend on timing or on crashes, not on the seed (left out when comparing
/// runs).
pub const NOT_SEED_COLUMNS: [&str; 3] = ["plan_time_ms", "wall_time_s", "restarts"];

/// The CSV header for `action_names` and the names of x0's components (columns
/// `x0_<name>`).
pub fn csv_header(action_names: &[String], x0_names: &[String]) -> String {
    let mut cols = vec!["source", "episode", "return", "poured", "spilled", "target"]
        .into_iter()
        .map(String::from)
        .collect::<Vec<_>>();
    cols.extend(action_names.iter().cloned());
    cols.extend(
        [
            "exploratory",
            "replayed",
            "predicted_return",
            "planned_return",
            "strategy",
            "predicted_return_tip",
            "predicted_return_shake",
            "plan_time_ms",
            "model_versions",
            "particles_conserved",
            "sim_time_s",
            "wall_time_s",
            "aborted",
            "restarts",
        ]
        .map(String::from),
    );
    cols.extend(x0_names.iter().map(|n| format!("x0_{n}")));
    cols.join(",")
}

/// One CSV line (full precision, so runs can be compared exactly).
pub fn csv_line(r: &EpisodeRow) -> String {
    let mut f = vec![
        r.source.to_string(),
        r.episode.to_string(),
        format!("{:?}", r.episode_return),
        format!("{:?}", r.poured),
        format!("{:?}", r.spilled),
        format!("{:?}", r.target),
    ];
    f.extend(r.actions.iter().map(|a| format!("{a:?}")));
    f.push(r.exploratory.to_string());
    f.push(u8::from(r.replayed).to_string());
    f.push(format!("{:?}", r.predicted_return));
    f.push(format!("{:?}", r.planned_return));
    f.push(r.strategy.name().to_string());
    f.extend(r.branch_returns.iter().map(|v| format!("{v:?}")));
    f.push(format!("{:.3}", r.plan_time_ms));
    f.push(
        r.model_versions
            .iter()
            .map(|v| v.to_string())
            .collect::<Vec<_>>()
            .join(";"),
    );
    f.push(u8::from(r.particles_conserved).to_string());
    f.push(format!("{:?}", r.sim_time_s));
    f.push(format!("{:.3}", r.wall_time_s));
    f.push(u8::from(r.aborted).to_string());
    f.push(r.restarts.to_string());
    f.extend(r.initial_state.iter().map(|v| format!("{v:?}")));
    f.join(",")
}

/// Appends rows to `episodes.csv`, flushing each so a crash loses nothing written.
#[derive(Debug)]
pub struct CsvWriter {
    file: std::fs::File,
}

impl CsvWriter {
    /// Creates (truncates) `path` and writes the header for `action_names` and the
    /// components of x0.
    pub fn create(path: &Path, action_names: &[String], x0_names: &[String]) -> Result<Self> {
        let mut file =
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        writeln!(file, "{}", csv_header(action_names, x0_names))?;
        Ok(Self { file })
    }

    /// Appends `row` and flushes it.
    pub fn append(&mut self, row: &EpisodeRow) -> Result<()> {
        writeln!(self.file, "{}", csv_line(row))?;
        self.file.flush()?;
        Ok(())
    }
}

/// Trailing moving average over `window` values.
pub fn moving_average(v: &[f64], window: usize) -> Vec<f64> {
    let w = window.max(1);
    (0..v.len())
        .map(|i| {
            let lo = (i + 1).saturating_sub(w);
            let s = &v[lo..=i];
            s.iter().sum::<f64>() / s.len() as f64
        })
        .collect()
}

/// The y range of a panel: the span of the finite values padded by 5 % (0..1 if none).
pub(crate) fn padded_range(ys: impl IntoIterator<Item = f64>) -> std::ops::Range<f64> {
    let (mut lo, mut hi) = ys
        .into_iter()
        .filter(|y| y.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), y| {
            (l.min(y), h.max(y))
        });
    if !lo.is_finite() {
        (lo, hi) = (0.0, 1.0);
    }
    if hi - lo < 1e-9 {
        hi = lo + 1.0;
    }
    let pad = 0.05 * (hi - lo);
    (lo - pad)..(hi + pad)
}

/// A figure that can be drawn on any plotters backend.
pub(crate) trait Figure {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static;
}

/// Draws `figure` into `<dir>/<stem>.png` and `<dir>/<stem>.svg`.
pub(crate) fn save_png_and_svg(
    dir: &Path,
    stem: &str,
    size: (u32, u32),
    figure: &impl Figure,
) -> Result<()> {
    let png = dir.join(format!("{stem}.png"));
    figure
        .draw(BitMapBackend::new(&png, size).into_drawing_area())
        .with_context(|| format!("drawing {}", png.display()))?;
    let svg = dir.join(format!("{stem}.svg"));
    figure
        .draw(SVGBackend::new(&svg, size).into_drawing_area())
        .with_context(|| format!("drawing {}", svg.display()))?;
    Ok(())
}

fn panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    title: &str,
    xs: &[f64],
    ys: &[f64],
    window: usize,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let x_end = xs.last().copied().unwrap_or(1.0).max(1.0);
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 18))
        .margin(8)
        .x_label_area_size(28)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..x_end, padded_range(ys.iter().copied()))
        .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
    chart
        .configure_mesh()
        .x_desc("episode")
        .x_label_formatter(&|x| format!("{x:.0}"))
        .draw()
        .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
    chart
        .draw_series(
            xs.iter()
                .zip(ys)
                .map(|(&x, &y)| Circle::new((x, y), 3, BLUE.mix(0.6).filled())),
        )
        .map_err(|e| anyhow::anyhow!("plot: {e}"))?
        .label("per episode")
        .legend(|(x, y)| Circle::new((x, y), 3, BLUE.filled()));
    let avg = moving_average(ys, window);
    chart
        .draw_series(LineSeries::new(
            xs.iter().copied().zip(avg),
            RED.stroke_width(2),
        ))
        .map_err(|e| anyhow::anyhow!("plot: {e}"))?
        .label(format!("moving average ({window})"))
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], RED.stroke_width(2)));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
    Ok(())
}

fn draw_curve<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, rows: &[EpisodeRow]) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)
        .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
    let panels = root.split_evenly((3, 1));
    // Episodes in the order they finished (with several simulators, over all of them).
    let xs: Vec<f64> = (0..rows.len()).map(|i| i as f64).collect();
    let window = 5;
    panel(
        &panels[0],
        "return",
        &xs,
        &rows.iter().map(|r| r.episode_return).collect::<Vec<_>>(),
        window,
    )?;
    panel(
        &panels[1],
        "|poured − target|",
        &xs,
        &rows
            .iter()
            .map(EpisodeRow::target_error)
            .collect::<Vec<_>>(),
        window,
    )?;
    panel(
        &panels[2],
        "spilled (fraction)",
        &xs,
        &rows.iter().map(|r| r.spilled).collect::<Vec<_>>(),
        window,
    )?;
    root.present().map_err(|e| anyhow::anyhow!("plot: {e}"))?;
    Ok(())
}

struct LearningCurve<'a>(&'a [EpisodeRow]);

impl Figure for LearningCurve<'_> {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        draw_curve(root, self.0)
    }
}

/// Writes `learning_curve.png` and `learning_curve.svg` into `dir`.
pub fn plot_learning_curve(dir: &Path, rows: &[EpisodeRow]) -> Result<()> {
    save_png_and_svg(dir, "learning_curve", (900, 900), &LearningCurve(rows))
}

/// The summary table printed at the end of a run.
pub fn summary_table(rows: &[EpisodeRow]) -> String {
    let mut out = String::new();
    let n = rows.len();
    if n == 0 {
        return "no episode finished\n".into();
    }
    let block = |name: &str, sel: &[EpisodeRow]| {
        let m = |f: &dyn Fn(&EpisodeRow) -> f64| {
            sel.iter().map(f).sum::<f64>() / sel.len().max(1) as f64
        };
        format!(
            "{name:<22} {:>4} {:>10.4} {:>10.4} {:>10.4} {:>8.3}\n",
            sel.len(),
            m(&|r| r.episode_return),
            m(&|r| r.target_error()),
            m(&|r| r.spilled),
            sel.iter().filter(|r| r.spilled <= 0.02).count() as f64 / sel.len().max(1) as f64,
        )
    };
    out.push_str(&format!(
        "{:<22} {:>4} {:>10} {:>10} {:>10} {:>8}\n",
        "episodes", "n", "return", "|p−trg|", "spilled", "spill≤2%"
    ));
    out.push_str(&block("all", rows));
    let explore: Vec<_> = rows
        .iter()
        .filter(|r| r.exploratory != 0)
        .cloned()
        .collect();
    let planned: Vec<_> = rows
        .iter()
        .filter(|r| r.exploratory == 0)
        .cloned()
        .collect();
    if !explore.is_empty() {
        out.push_str(&block("exploratory", &explore));
    }
    if !planned.is_empty() {
        out.push_str(&block("planned", &planned));
    }
    let last = &rows[n.saturating_sub(20)..];
    out.push_str(&block(&format!("last {}", last.len()), last));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moving_average_is_trailing() {
        assert_eq!(
            moving_average(&[1.0, 3.0, 5.0, 7.0], 2),
            vec![1.0, 2.0, 4.0, 6.0]
        );
    }

    #[test]
    fn csv_line_matches_header_width() {
        let names = vec!["grasp_ratio".to_string(), "pour_x".into(), "pour_z".into()];
        let row = EpisodeRow {
            source: 2,
            episode: 3,
            episode_return: -1.5,
            poured: 0.4,
            spilled: 0.01,
            target: 0.5,
            actions: vec![0.5, 0.0, 0.1],
            exploratory: 3,
            replayed: false,
            predicted_return: -2.0,
            planned_return: -2.0,
            strategy: tasklevel_task::Strategy::Tip,
            branch_returns: [-2.0, f64::NAN],
            plan_time_ms: 12.0,
            model_versions: vec![3, 3, 3, 3],
            particles_conserved: true,
            sim_time_s: 4.0,
            wall_time_s: 0.5,
            aborted: false,
            restarts: 0,
            initial_state: vec![0.25, 0.01],
        };
        let header = csv_header(&names, &["rcv_x".into(), "rcv_y".into()]);
        assert_eq!(header.split(',').count(), csv_line(&row).split(',').count());
        assert!(header.contains("plan_time_ms"));
    }
}
