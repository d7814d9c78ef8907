//! The real `learner` binary on a private bus: transitions in, acks and model updates
//! out, a duplicate ignored, a clean SIGTERM, a restart that reloads log and checkpoints
//! without retraining, and an offline replay of the run directory.

#![allow(clippy::unwrap_used)]

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};
use tasklevel_bus::{Bus, ReliableSender};
use tasklevel_learner::{synthetic, transitions_log};
use tasklevel_models::AnyModel;
use tasklevel_msgs::{ACKS, MODEL_KIND_NN, TRANSITIONS, Transition, model_service};
use tasklevel_task::{ActionBounds, FeatureSet, chain_spec};

const BIN: &str = env!("CARGO_BIN_EXE_learner");

/// A child killed on drop, its stderr going to a file.
struct Learner {
    child: Child,
    stderr: PathBuf,
}

impl Learner {
    fn start(prefix: &str, config: &Path, run_dir: &Path, tag: &str) -> Self {
        let stderr = run_dir.with_extension(format!("{tag}.stderr"));
        let child = Command::new(BIN)
            .arg("--config")
            .arg(config)
            .arg("--run-dir")
            .arg(run_dir)
            .env(tasklevel_bus::PREFIX_ENV, prefix)
            .env("RUST_LOG", "info")
            .env("NO_COLOR", "1")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(File::create(&stderr).unwrap())
            .spawn()
            .unwrap();
        Self { child, stderr }
    }

    fn log_text(&self) -> String {
        std::fs::read_to_string(&self.stderr).unwrap_or_default()
    }

    fn wait_for_log(&self, what: &str, timeout: Duration) -> String {
        let until = Instant::now() + timeout;
        loop {
            let text = self.log_text();
            if text.contains(what) {
                return text;
            }
            assert!(
                Instant::now() < until,
                "learner never logged {what:?}; its log:\n{text}"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn terminate(mut self, timeout: Duration) -> (ExitStatus, String) {
        let pid = self.child.id().to_string();
        let ok = Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success();
        assert!(ok, "kill -TERM {pid} failed");
        let until = Instant::now() + timeout;
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return (status, self.log_text());
            }
            assert!(
                Instant::now() < until,
                "learner did not exit after SIGTERM; log:\n{}",
                self.log_text()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Learner {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Removes the bus files of the test's prefix at the end, pass or fail.
struct BusFiles(String);

impl Drop for BusFiles {
    fn drop(&mut self) {
        let _ = tasklevel_bus::remove_bus_files(&self.0);
    }
}

/// A test's own bus prefix (its files removed at the end) and directory, with a learner
/// config of seed 5, compact features and the fast NN preset plus `extra` keys.
struct Scratch {
    prefix: String,
    _cleanup: BusFiles,
    tmp: PathBuf,
    config: PathBuf,
    run_dir: PathBuf,
}

impl Scratch {
    fn new(extra: &str) -> Self {
        let prefix = tasklevel_bus::unique_prefix("lt");
        let _cleanup = BusFiles(prefix.clone());
        let tmp = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(&prefix);
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).unwrap();
        let config = tmp.join("learner.toml");
        std::fs::write(
            &config,
            format!(
                "seed = 5\nfeature_set = \"compact\"\nmodel = \"nn\"\nnn_preset = \"fast\"\n{extra}"
            ),
        )
        .unwrap();
        let run_dir = tmp.join("run");
        Self {
            prefix,
            _cleanup,
            tmp,
            config,
            run_dir,
        }
    }
}

#[test]
fn stores_acks_publishes_restarts_without_retraining_and_replays() {
    let t0 = Instant::now();
    let Scratch {
        prefix,
        _cleanup,
        tmp,
        config,
        run_dir,
    } = Scratch::new("hidden = [8]\nmax_updates = 100\n");
    let spec = chain_spec(FeatureSet::Compact, &ActionBounds::default());

    let learner = Learner::start(&prefix, &config, &run_dir, "first");
    let bus = Bus::open(&prefix, "lt-sender").unwrap();
    let mut sender = ReliableSender::<Transition>::create(&bus, TRANSITIONS, ACKS, 1).unwrap();
    sender
        .wait_for_receiver(&bus, Duration::from_secs(20))
        .unwrap();
    let mut sent = Vec::new();
    for seq in 0..12 {
        let t = synthetic::transition(&spec, 1, seq);
        assert_eq!(sender.send(t).unwrap(), seq);
        sent.push(t);
    }
    // A duplicate of seq 0 from a second port of the same source.
    let raw = bus
        .lossless_publisher::<Transition>(TRANSITIONS, 1)
        .unwrap();
    raw.wait_for_subscribers(&bus, 1, Duration::from_secs(10))
        .unwrap();
    raw.send_raw(sent[0]).unwrap();
    // A transition of wrong dimensions (stage 1 takes two actions) from source 2: it
    // passes the contract checks but not the chain's. It is not stored, and the ack
    // answers it as rejected, so its reliable sender drops it instead of re-sending it.
    let mut bad = synthetic::transition(&spec, 2, 1);
    bad.action.len = 1;
    let mut bad_sender = ReliableSender::<Transition>::create(&bus, TRANSITIONS, ACKS, 2).unwrap();
    bad_sender
        .wait_for_receiver(&bus, Duration::from_secs(20))
        .unwrap();
    assert_eq!(bad_sender.send(bad).unwrap(), 0);
    bad_sender
        .wait_all_acked(&bus, Duration::from_secs(20))
        .unwrap();
    assert_eq!(
        (bad_sender.durable_seq(), bad_sender.rejected()),
        (Some(0), 1)
    );
    // Answered: nothing is left to re-send, and the every-second re-send of an unacked
    // message does not happen (a re-send when the receiver's join is noticed can).
    assert_eq!(bad_sender.unacked(), 0);
    let resent = bad_sender.resent();
    std::thread::sleep(Duration::from_millis(1300));
    bad_sender.poll().unwrap();
    assert_eq!(bad_sender.resent(), resent, "never re-sent once answered");
    drop(bad_sender);
    sender
        .wait_all_acked(&bus, Duration::from_secs(20))
        .unwrap();
    assert_eq!(sender.durable_seq(), Some(11));

    // The stage 0 model of version 3 (3 episodes) arrives and decodes.
    let mut models = bus.blob_subscriber(&model_service(0)).unwrap();
    let until = Instant::now() + Duration::from_secs(20);
    let model = loop {
        let got = models
            .recv_with_timeout(&bus, Duration::from_millis(200), |h, b| (*h, b.to_vec()))
            .unwrap();
        if let Some((h, bytes)) = got
            && h.version == 3
        {
            assert_eq!((h.header.stage, h.kind), (0, MODEL_KIND_NN));
            assert_eq!((h.input_dim, h.output_dim), (11, 1));
            break AnyModel::from_bytes(&bytes).unwrap();
        }
        assert!(Instant::now() < until, "no version-3 model of stage 0");
    };
    assert!(model.as_model().is_predictable());
    assert_eq!(model.as_model().input_dim(), 11);
    drop(models);
    // Stage 3 is trained last: once its version 3 is out, every model is current.
    let mut last = bus.blob_subscriber(&model_service(3)).unwrap();
    let until = Instant::now() + Duration::from_secs(20);
    while last
        .recv_with_timeout(&bus, Duration::from_millis(200), |h, _| h.version)
        .unwrap()
        != Some(3)
    {
        assert!(Instant::now() < until, "no version-3 model of stage 3");
    }
    drop(last);
    learner.wait_for_log("transition rejected", Duration::from_secs(10));

    let (status, text) = learner.terminate(Duration::from_secs(10));
    eprintln!("--- first learner ---\n{text}");
    assert!(status.success(), "exit {status:?}; log:\n{text}");
    assert!(text.contains("episode learned"), "{text}");
    assert!(text.contains("rejected=1"), "{text}");
    assert!(text.contains("duplicates="), "{text}");
    assert!(
        !text.contains("duplicates=0"),
        "the re-sent seq 0 was seen: {text}"
    );
    let stored = transitions_log::read(&run_dir.join(transitions_log::LOG_FILE)).unwrap();
    assert!(stored.tail.is_none());
    assert_eq!(stored.records.len(), 12, "exactly once each");
    for (r, t) in stored.records.iter().zip(&sent) {
        assert_eq!(r, &transitions_log::LogRecord::from_transition(t));
    }
    for n in 0..4 {
        assert!(run_dir.join(format!("models/stage-{n}.model")).is_file());
    }

    // Restart on the same directory: everything reloads, nothing is retrained, and a
    // resuming sender continues after seq 11.
    let learner = Learner::start(&prefix, &config, &run_dir, "second");
    let text = learner.wait_for_log("loaded 12 transitions", Duration::from_secs(20));
    assert!(text.contains("no retrain needed"), "{text}");
    let mut again = ReliableSender::<Transition>::create(&bus, TRANSITIONS, ACKS, 1).unwrap();
    assert_eq!(again.resume(&bus, Duration::from_secs(10)).unwrap(), 12);
    // The refusal is durable: source 2's seq 0 stays answered.
    let mut bad_again = ReliableSender::<Transition>::create(&bus, TRANSITIONS, ACKS, 2).unwrap();
    assert_eq!(bad_again.resume(&bus, Duration::from_secs(10)).unwrap(), 1);
    drop(bad_again);
    let journal = std::fs::read_to_string(run_dir.join("rejected.log")).unwrap();
    assert_eq!(journal.lines().count(), 1, "{journal}");
    assert!(journal.starts_with("2\t0\t"), "{journal}");
    let mut models = bus.blob_subscriber(&model_service(3)).unwrap();
    let v = models
        .recv_with_timeout(&bus, Duration::from_secs(10), |h, _| h.version)
        .unwrap();
    assert_eq!(v, Some(3), "the restarted learner republishes its models");
    drop(models);
    let (status, text) = learner.terminate(Duration::from_secs(10));
    eprintln!("--- restarted learner ---\n{text}");
    assert!(status.success(), "exit {status:?}; log:\n{text}");
    assert!(text.contains("retrains=0"), "{text}");
    assert_eq!(
        transitions_log::read(&run_dir.join(transitions_log::LOG_FILE))
            .unwrap()
            .records
            .len(),
        12
    );

    // A killed learner (no clean exit) is replaced by a new one that takes over its
    // ports, reloads, and goes on with episode 3 from a resuming sender.
    let mut killed = Learner::start(&prefix, &config, &run_dir, "killed");
    killed.wait_for_log("loaded 12 transitions", Duration::from_secs(20));
    // Kill it once its ports are up (a kill in the middle of creating a service is a
    // different case: see the issue note).
    killed.wait_for_log("serving", Duration::from_secs(20));
    killed.child.kill().unwrap();
    killed.child.wait().unwrap();
    drop(killed);
    let learner = Learner::start(&prefix, &config, &run_dir, "after-kill");
    let text = learner.wait_for_log("loaded 12 transitions", Duration::from_secs(20));
    assert!(text.contains("no retrain needed"), "{text}");
    drop((again, sender));
    let mut sender = ReliableSender::<Transition>::create(&bus, TRANSITIONS, ACKS, 1).unwrap();
    assert_eq!(sender.resume(&bus, Duration::from_secs(10)).unwrap(), 12);
    sender
        .wait_for_receiver(&bus, Duration::from_secs(20))
        .unwrap();
    for seq in 12..16 {
        let t = synthetic::transition(&spec, 1, seq);
        assert_eq!(sender.send(t).unwrap(), seq);
        sent.push(t);
    }
    sender
        .wait_all_acked(&bus, Duration::from_secs(20))
        .unwrap();
    let mut last = bus.blob_subscriber(&model_service(3)).unwrap();
    let until = Instant::now() + Duration::from_secs(20);
    while last
        .recv_with_timeout(&bus, Duration::from_millis(200), |h, _| h.version)
        .unwrap()
        != Some(4)
    {
        assert!(Instant::now() < until, "no version-4 model of stage 3");
    }
    drop(last);
    let (status, text) = learner.terminate(Duration::from_secs(10));
    eprintln!("--- learner after a kill ---\n{text}");
    assert!(status.success(), "exit {status:?}; log:\n{text}");
    let stored = transitions_log::read(&run_dir.join(transitions_log::LOG_FILE)).unwrap();
    assert_eq!(stored.records.len(), 16);
    for (r, t) in stored.records.iter().zip(&sent) {
        assert_eq!(r, &transitions_log::LogRecord::from_transition(t));
    }

    // Offline replay with the run's settings rebuilds identical models.
    let out = tmp.join("replay");
    let o = Command::new(BIN)
        .arg("--replay")
        .arg(&run_dir)
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(&out)
        .arg("--quiet")
        .output()
        .unwrap();
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{table}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    eprintln!("--- replay ---\n{table}");
    assert!(table.contains("preq_rmse"), "{table}");
    assert!(table.contains("16 transitions"), "{table}");
    assert_eq!(table.matches("identical").count(), 4, "{table}");
    assert!(out.join("replay.txt").is_file());
    assert!(out.join("models/stage-3.model").is_file());

    let _ = std::fs::remove_dir_all(&tmp);
    eprintln!("learner system test took {:?}", t0.elapsed());
}

#[test]
fn sigterm_trains_the_samples_still_waiting_before_it_checkpoints() {
    // Wide nets and many updates: each retrain takes long enough that samples wait.
    let Scratch {
        prefix,
        _cleanup,
        tmp,
        config,
        run_dir,
    } = Scratch::new("hidden = [96, 96]\nmax_updates = 1500\n");
    let spec = chain_spec(FeatureSet::Compact, &ActionBounds::default());
    let learner = Learner::start(&prefix, &config, &run_dir, "stop");
    let bus = Bus::open(&prefix, "lt-sender").unwrap();
    let mut sender = ReliableSender::<Transition>::create(&bus, TRANSITIONS, ACKS, 1).unwrap();
    sender
        .wait_for_receiver(&bus, Duration::from_secs(20))
        .unwrap();
    for seq in 0..12 {
        sender.send(synthetic::transition(&spec, 1, seq)).unwrap();
    }
    // Acked means stored, not trained: stop at once.
    sender
        .wait_all_acked(&bus, Duration::from_secs(20))
        .unwrap();
    let (status, text) = learner.terminate(Duration::from_secs(10));
    assert!(status.success(), "exit {status:?}; log:\n{text}");
    assert!(
        text.contains("trained the samples that waited"),
        "nothing waited at the stop (retrains too fast for this test?):\n{text}"
    );
    assert!(text.contains("untrained=0"), "{text}");
    // The checkpoints hold all three episodes: a restart has nothing to retrain.
    let again = Learner::start(&prefix, &config, &run_dir, "again");
    let text = again.wait_for_log("loaded 12 transitions", Duration::from_secs(20));
    assert!(text.contains("no retrain needed"), "{text}");
    // A clean stop once its ports are up: SIGTERM is handled from then on, and a
    // learner killed while it creates its services leaves files a cleanup would wait on.
    again.wait_for_log("serving", Duration::from_secs(20));
    let (status, text) = again.terminate(Duration::from_secs(10));
    assert!(status.success(), "exit {status:?}; log:\n{text}");
    let _ = std::fs::remove_dir_all(&tmp);
}
