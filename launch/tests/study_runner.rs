//! The study runner with a stand-in launcher (a shell script): runs go K at a time, each
//! with its arguments and log, and a failed run is reported without stopping the rest.

use std::path::{Path, PathBuf};
use std::time::Duration;
use tasklevel_launch::study::runner::{RunSpec, RunStatus, run_all};

/// Arguments: LAUNCH_FILE --seed S --episodes N --run-dir DIR --quiet. Records start and
/// end in LAUNCH_FILE.events, writes one episode, and fails for seed 2.
const FAKE_LAUNCHER: &str = r#"#!/bin/sh
echo "start $3" >> "$1.events"
echo "fake launcher seed $3 episodes $5 quiet $8"
sleep 1
printf 'episode,return,poured,spilled,target\n0,-1.0,0.4,0.0,0.5\n' > "$7/episodes.csv"
echo "end $3" >> "$1.events"
[ "$3" != 2 ]
"#;

fn fake_launcher(dir: &Path) -> PathBuf {
    let path = dir.join("fake-launcher.sh");
    std::fs::write(&path, FAKE_LAUNCHER).expect("write script");
    let status = std::process::Command::new("chmod")
        .arg("+x")
        .arg(&path)
        .status()
        .expect("chmod");
    assert!(status.success());
    path
}

#[test]
fn runs_go_k_at_a_time_and_a_failed_run_does_not_stop_the_rest() {
    let dir = std::env::temp_dir().join(format!("study-runner-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let exe = fake_launcher(&dir);
    let launch_file = dir.join("c.toml");
    let specs: Vec<RunSpec> = (1..=4)
        .map(|seed| RunSpec {
            config: "c".into(),
            seed,
            launch_file: launch_file.clone(),
            run_dir: dir.join(format!("runs/c-seed{seed}")),
            episodes: 1,
            last: 1,
        })
        .collect();
    let (results, interrupted) = run_all(&specs, 2, &exe, false).expect("run_all");
    assert!(!interrupted);
    let statuses: Vec<&RunStatus> = results.iter().map(|r| &r.status).collect();
    assert_eq!(statuses.len(), 4);
    for (i, s) in statuses.iter().enumerate() {
        let seed = i + 1;
        match (seed, s) {
            (2, RunStatus::Failed(why)) => assert!(why.contains('1'), "{why}"),
            (2, other) => panic!("seed 2 should fail, got {other:?}"),
            (_, RunStatus::Completed) => {}
            (_, other) => panic!("seed {seed} should complete, got {other:?}"),
        }
        assert_eq!(results[i].spec, specs[i], "results in spec order");
        assert!(results[i].wall >= Duration::from_secs(1));
    }
    let log = std::fs::read_to_string(specs[1].log_path()).expect("log of seed 2");
    assert_eq!(log.trim(), "fake launcher seed 2 episodes 1 quiet --quiet");

    // At most two at a time, and two did run together.
    let events = std::fs::read_to_string(dir.join("c.toml.events")).expect("events");
    let (mut now, mut most) = (0i32, 0i32);
    for e in events.lines() {
        now += if e.starts_with("start") { 1 } else { -1 };
        most = most.max(now);
    }
    assert_eq!(events.lines().count(), 8, "{events}");
    assert_eq!(most, 2, "runs at once:\n{events}");
    let _ = std::fs::remove_dir_all(&dir);
}
