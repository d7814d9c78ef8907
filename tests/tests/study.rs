//! End-to-end: `launcher study` runs the smoke study (launch/studies/smoke.toml) through
//! the real binaries and writes a report whose tables agree with each run's own
//! episodes.csv; SIGTERM stops a study and every process it started.

use anyhow::{Context, Result, bail, ensure};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tasklevel_launch::study::metrics::{self, METRICS, RunMetrics};
use tasklevel_launch::study::runner::run_name;
use tasklevel_launch::study::spec::{SettingsOverride, Study};
use tasklevel_launch::study::table::CsvTable;
use tasklevel_system_tests::{Harness, Proc, bin_path};

fn smoke_file() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../launch/studies/smoke.toml")
}

fn start_study(h: &Harness, out: &Path, extra: &[&str]) -> Result<Proc> {
    let study = smoke_file();
    let mut args = vec![
        "study",
        study.to_str().context("path")?,
        "--out",
        out.to_str().context("path")?,
    ];
    args.extend(extra);
    h.spawn_path(&bin_path("launcher")?, "launcher study", &args)
}

/// Waits for the study to end; on a timeout asks it to stop (so it stops its runs)
/// before failing.
fn wait_study(h: &Harness, p: &mut Proc) -> Result<std::process::ExitStatus> {
    match p.wait_exit(h.left().saturating_sub(Duration::from_secs(30))) {
        Ok(s) => Ok(s),
        Err(e) => {
            let _ = p.terminate();
            let _ = p.wait_exit(Duration::from_secs(25));
            Err(e)
        }
    }
}

/// A report cell as a number: empty means undefined (NaN).
fn cell(t: &CsvTable, row: &[String], column: &str) -> Result<f64> {
    let v = &row[t.column(column)?];
    if v.is_empty() {
        return Ok(f64::NAN);
    }
    v.parse()
        .with_context(|| format!("{}: {column} = {v:?}", t.origin))
}

fn same(a: f64, b: f64) -> bool {
    a == b || (a.is_nan() && b.is_nan())
}

#[test]
fn the_smoke_study_reports_what_its_runs_recorded() -> Result<()> {
    let h = Harness::new("study", Duration::from_secs(300))?;
    let study = Study::load(&smoke_file(), &SettingsOverride::default())?;
    let (seeds, episodes) = (&study.settings.seeds, study.episodes() as usize);
    let configs: Vec<&str> = study.configs.iter().map(|c| c.spec.name.as_str()).collect();
    ensure!(
        configs.len() >= 2 && seeds.len() >= 2,
        "smoke study too small to compare"
    );

    let out = h.dir.join("report");
    let started = Instant::now();
    let mut p = start_study(&h, &out, &[])?;
    let status = wait_study(&h, &mut p)?;
    println!("smoke study took {:.1} s", started.elapsed().as_secs_f64());
    if !status.success() {
        bail!("study failed ({status}):\n{}", p.output());
    }
    let stdout = p.output();
    ensure!(
        stdout.contains("report directory:"),
        "no report line:\n{stdout}"
    );

    for f in [
        "study.toml",
        "episodes.csv",
        "runs.csv",
        "summary.csv",
        "summary.txt",
        "curves.png",
        "curves.svg",
    ] {
        ensure!(out.join(f).is_file(), "{f} missing in the report");
    }
    let summary_txt = std::fs::read_to_string(out.join("summary.txt"))?;
    ensure!(
        stdout.contains(summary_txt.lines().next().unwrap_or("?")),
        "the printed table is not summary.txt"
    );

    // episodes.csv: every run's rows, in order, under its config and seed.
    let all = CsvTable::read(&out.join("episodes.csv"))?;
    ensure!(
        all.header[..2] == ["config", "seed"],
        "header {:?}",
        all.header
    );
    assert_eq!(all.rows.len(), configs.len() * seeds.len() * episodes);
    let mut expected: Vec<(String, Vec<RunMetrics>)> = Vec::new();
    for c in &configs {
        let mut per_seed = Vec::new();
        for s in seeds {
            let own = CsvTable::read(&out.join("runs").join(run_name(c, *s)).join("episodes.csv"))?;
            assert_eq!(own.rows.len(), episodes, "{c} seed {s}");
            ensure!(
                all.header[2..] == own.header[..],
                "columns differ for {c} seed {s}"
            );
            let mine: Vec<&Vec<String>> = all
                .rows
                .iter()
                .filter(|r| r[0] == *c && r[1] == s.to_string())
                .collect();
            assert_eq!(mine.len(), episodes, "{c} seed {s} in episodes.csv");
            for (a, b) in mine.iter().zip(&own.rows) {
                assert_eq!(
                    &a[2..],
                    &b[..],
                    "{c} seed {s}: a row differs from the run's own"
                );
            }
            per_seed.push(metrics::run_metrics(&own.outcomes()?));
        }
        expected.push((c.to_string(), per_seed));
    }

    // runs.csv: one completed row per run with that run's metrics.
    let runs = CsvTable::read(&out.join("runs.csv"))?;
    assert_eq!(runs.rows.len(), configs.len() * seeds.len());
    for row in &runs.rows {
        let (c, s) = (&row[runs.column("config")?], &row[runs.column("seed")?]);
        assert_eq!(row[runs.column("status")?], "completed", "{c} seed {s}");
        let (_, per_seed) = expected.iter().find(|(n, _)| n == c).context("config")?;
        let i = seeds
            .iter()
            .position(|x| x.to_string() == *s)
            .context("seed")?;
        for m in METRICS {
            let got = &row[runs.column(m.key)?];
            if m.key == "settled" && per_seed[i].settled_at.is_none() {
                assert_eq!(got, "never", "{c} seed {s}");
            } else {
                assert!(
                    same(cell(&runs, row, m.key)?, (m.value)(&per_seed[i])),
                    "{c} seed {s} {}",
                    m.key
                );
            }
        }
    }

    // summary.csv: per config, the spread over seeds of the recomputed metrics.
    let summary = CsvTable::read(&out.join("summary.csv"))?;
    assert_eq!(summary.rows.len(), configs.len());
    for row in &summary.rows {
        let c = &row[summary.column("config")?];
        let (_, per_seed) = expected.iter().find(|(n, _)| n == c).context("config")?;
        let want = metrics::summarise(per_seed);
        assert_eq!(cell(&summary, row, "runs")?, seeds.len() as f64);
        assert_eq!(cell(&summary, row, "not_completed")?, 0.0);
        assert_eq!(
            cell(&summary, row, "settled_never")?,
            want.never_settled as f64
        );
        for (m, s) in METRICS.iter().zip(&want.spreads) {
            for (stat, v) in [
                ("mean", s.mean),
                ("sd", s.sd),
                ("min", s.min),
                ("max", s.max),
            ] {
                let col = format!("{}_{stat}", m.key);
                let got = cell(&summary, row, &col)?;
                assert!(same(got, v), "{c} {col}: summary.csv {got}, recomputed {v}");
            }
        }
    }
    Ok(())
}

/// Processes whose command line mentions `needle`.
fn processes_mentioning(needle: &str) -> Vec<String> {
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    dir.flatten()
        .filter_map(|e| std::fs::read(e.path().join("cmdline")).ok())
        .map(|c| String::from_utf8_lossy(&c).replace('\0', " "))
        .filter(|c| c.contains(needle))
        .collect()
}

#[test]
fn sigterm_stops_the_study_and_every_run() -> Result<()> {
    let h = Harness::new("studyterm", Duration::from_secs(180))?;
    let out = h.dir.join("report");
    let mut p = start_study(
        &h,
        &out,
        &["--episodes", "40", "--seeds", "1,2", "--parallel", "2"],
    )?;
    // Wait until both first runs have finished an episode.
    let first = ["nn-seed1", "nn-seed2"].map(|r| out.join("runs").join(r).join("episodes.csv"));
    let until = Instant::now() + Duration::from_secs(90);
    while !first
        .iter()
        .all(|f| std::fs::read_to_string(f).is_ok_and(|t| t.lines().count() >= 2))
    {
        if Instant::now() > until {
            let _ = p.terminate();
            bail!("no episode within 90 s:\n{}", p.output());
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    let needle = out.to_string_lossy().into_owned();
    ensure!(
        processes_mentioning(&needle).len() >= 4,
        "the runs' processes are not running: {:?}",
        processes_mentioning(&needle)
    );
    p.terminate()?;
    let status = p.wait_exit(Duration::from_secs(40))?;
    ensure!(!status.success(), "an interrupted study exited 0");
    let output = p.output();
    ensure!(output.contains("study interrupted"), "{output}");
    let left = processes_mentioning(&needle);
    ensure!(left.is_empty(), "processes left running: {left:?}");
    let runs = CsvTable::read(&out.join("runs.csv"))?;
    let status_of = |name: &str| -> Result<String> {
        let row = runs
            .rows
            .iter()
            .find(|r| run_name(&r[0], r[1].parse().unwrap_or(0)) == name)
            .with_context(|| format!("no row for {name}"))?;
        Ok(row[runs.column("status")?].clone())
    };
    assert_eq!(status_of("nn-seed1")?, "interrupted");
    assert_eq!(status_of("lwr-seed2")?, "not-started");
    Ok(())
}
