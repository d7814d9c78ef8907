//! The study's learning curves (`curves.png`, `curves.svg`): per config the mean over
//! seeds of each run's moving average, with the seeds' min–max as a band.

use super::metrics::{Outcome, WINDOW};
use crate::results::{Figure, moving_average, padded_range, save_png_and_svg};
use anyhow::Result;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;

/// One config's runs, each a list of episode outcomes.
#[derive(Debug, Clone)]
pub struct ConfigCurves<'a> {
    /// Config name (the legend label).
    pub config: &'a str,
    /// One list per completed run, in episode order.
    pub runs: Vec<Vec<Outcome>>,
}

/// One episode of a curve: the mean over runs and their range.
#[derive(Debug, Clone, Copy, PartialEq)]
struct BandPoint {
    mean: f64,
    min: f64,
    max: f64,
}

/// What a curve shows of an episode.
type Quantity = fn(&Outcome) -> f64;

/// A config's curve of one quantity, with its name.
type Band<'a> = (&'a str, Vec<BandPoint>);

/// Per episode: mean, min and max over runs of `f`'s moving average, up to the shortest run.
fn band(runs: &[Vec<Outcome>], f: Quantity) -> Vec<BandPoint> {
    let smoothed: Vec<Vec<f64>> = runs
        .iter()
        .map(|r| moving_average(&r.iter().map(f).collect::<Vec<_>>(), WINDOW))
        .collect();
    let len = smoothed.iter().map(Vec::len).min().unwrap_or(0);
    (0..len)
        .map(|e| {
            let at: Vec<f64> = smoothed.iter().map(|s| s[e]).collect();
            let mean = at.iter().sum::<f64>() / at.len() as f64;
            let (min, max) = at
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &x| {
                    (l.min(x), h.max(x))
                });
            BandPoint { mean, min, max }
        })
        .collect()
}

fn plot_err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("plot: {e}")
}

fn panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    title: &str,
    bands: &[Band],
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let last = bands.iter().map(|(_, b)| b.len()).max().unwrap_or(1).max(2) as i64 - 1;
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 18))
        .margin(8)
        .x_label_area_size(28)
        .y_label_area_size(60)
        // Integer coordinates: episode labels are whole numbers.
        .build_cartesian_2d(
            0i64..last,
            padded_range(
                bands
                    .iter()
                    .flat_map(|(_, b)| b.iter().flat_map(|p| [p.min, p.max])),
            ),
        )
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .x_desc("episode")
        .x_labels((last as usize + 1).min(13))
        .draw()
        .map_err(plot_err)?;
    for (i, (config, b)) in bands.iter().enumerate() {
        let colour = Palette99::pick(i);
        let upper = b.iter().enumerate().map(|(e, p)| (e as i64, p.max));
        let lower = b.iter().enumerate().rev().map(|(e, p)| (e as i64, p.min));
        chart
            .draw_series(std::iter::once(Polygon::new(
                upper.chain(lower).collect::<Vec<_>>(),
                colour.mix(0.18).filled(),
            )))
            .map_err(plot_err)?;
        let line = colour.stroke_width(2);
        chart
            .draw_series(LineSeries::new(
                b.iter().enumerate().map(|(e, p)| (e as i64, p.mean)),
                line,
            ))
            .map_err(plot_err)?
            .label(config.to_string())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], line));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(plot_err)?;
    Ok(())
}

fn draw<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, configs: &[ConfigCurves]) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(plot_err)?;
    let panels = root.split_evenly((3, 1));
    let quantities: [(&str, Quantity); 3] = [
        ("|poured − target|", Outcome::target_error),
        ("spilled fraction", |o| o.spilled),
        ("return", |o| o.episode_return),
    ];
    for (area, (name, f)) in panels.iter().zip(quantities) {
        let bands: Vec<Band> = configs
            .iter()
            .map(|c| (c.config, band(&c.runs, f)))
            .collect();
        let title =
            format!("{name}, {WINDOW}-episode moving average: mean over seeds, band min–max");
        panel(area, &title, &bands)?;
    }
    root.present().map_err(plot_err)?;
    Ok(())
}

struct Curves<'a>(&'a [ConfigCurves<'a>]);

impl Figure for Curves<'_> {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        draw(root, self.0)
    }
}

/// Writes `curves.png` and `curves.svg` into `dir`.
pub fn plot(dir: &Path, configs: &[ConfigCurves]) -> Result<()> {
    save_png_and_svg(dir, "curves", (1000, 1050), &Curves(configs))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_band_is_mean_min_and_max_of_the_moving_averages() {
        let o = |spilled| Outcome {
            episode_return: 0.0,
            poured: 0.5,
            spilled,
            target: 0.5,
        };
        let runs = vec![vec![o(0.0), o(0.2)], vec![o(0.4), o(0.4), o(1.0)]];
        let b = band(&runs, |o| o.spilled);
        assert_eq!(b.len(), 2, "up to the shortest run");
        assert_eq!(
            b[0],
            BandPoint {
                mean: 0.2,
                min: 0.0,
                max: 0.4
            }
        );
        // Moving averages at episode 1: 0.1 and 0.4.
        assert!((b[1].mean - 0.25).abs() < 1e-12 && b[1].min == 0.1 && b[1].max == 0.4);
    }
}
