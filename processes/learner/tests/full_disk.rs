//! A disk that fills up while the learner appends: the append is an error naming the
//! file, nothing that is not stored is acknowledged, nothing stored is lost, and with
//! room again the same learner directory takes the rest. The file size limit
//! (`RLIMIT_FSIZE`, SIGXFSZ ignored) makes a write fail with EFBIG exactly as a full disk
//! fails it with ENOSPC; it is set for this test binary only (its own process).

#![allow(clippy::unwrap_used)]
// Two libc calls set the file size limit; nothing else here is unsafe.
#![allow(unsafe_code)]

use std::path::PathBuf;
use tasklevel_learner::{Learner, LearnerConfig, ModelChoice, synthetic, transitions_log};
use tasklevel_task::{ActionBounds, FeatureSet, chain_spec};

fn limit_file_size(bytes: u64) {
    let lim = libc::rlimit {
        rlim_cur: bytes as libc::rlim_t,
        rlim_max: libc::RLIM_INFINITY,
    };
    // SAFETY: plain syscalls with valid arguments; the disposition change and the limit
    // concern only this test process.
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
        assert_eq!(libc::setrlimit(libc::RLIMIT_FSIZE, &lim), 0);
    }
}

#[test]
fn a_full_disk_is_an_error_and_nothing_unstored_is_acked() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("learner-full-disk-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let config = || LearnerConfig {
        model: ModelChoice::Lwr,
        ..LearnerConfig::default()
    };
    let spec = chain_spec(FeatureSet::Compact, &ActionBounds::default());
    let sent: Vec<_> = (0..40)
        .map(|seq| synthetic::transition(&spec, 1, seq))
        .collect();

    let (mut learner, _) = Learner::open(&dir, config()).unwrap();
    let log_len = |d: &PathBuf| {
        std::fs::metadata(d.join(transitions_log::LOG_FILE))
            .unwrap()
            .len()
    };
    limit_file_size(log_len(&dir) + 2048);
    let mut stored = 0;
    let err = loop {
        assert!(stored < sent.len(), "2 KiB took every transition");
        match learner.ingest(&sent[stored]).and_then(|_| learner.commit()) {
            Ok(()) => stored += 1,
            Err(e) => break e.to_string(),
        }
        let ack = learner.ack();
        let durable = ack.for_source(1).map(|a| a.durable_seq);
        assert_eq!(
            durable,
            Some(stored as u64 - 1),
            "the ack covers what is stored"
        );
    };
    assert!(
        err.contains("transitions.log") && err.contains("File too large"),
        "the error names the file and the cause: {err}"
    );
    assert!(stored > 0, "not even one record fitted: {err}");
    // The failed transition is not acknowledged, and a retry fails the same way.
    let ack = learner.ack();
    assert_eq!(
        ack.for_source(1).map(|a| a.durable_seq),
        Some(stored as u64 - 1)
    );
    assert!(learner.ingest(&sent[stored]).is_err());
    assert_eq!(
        learner.ack().for_source(1).map(|a| a.durable_seq),
        ack.for_source(1).map(|a| a.durable_seq)
    );
    drop(learner);
    limit_file_size(u64::MAX);

    // The log holds exactly what was acknowledged (the failed write was cut back).
    let parsed = transitions_log::read(&dir.join(transitions_log::LOG_FILE)).unwrap();
    assert!(parsed.tail.is_none(), "a torn record was left behind");
    assert_eq!(parsed.records.len(), stored);
    for (r, t) in parsed.records.iter().zip(&sent) {
        assert_eq!(r, &transitions_log::LogRecord::from_transition(t));
    }
    // With room again the rest goes in, each once.
    let (mut learner, startup) = Learner::open(&dir, config()).unwrap();
    assert_eq!(startup.records, stored);
    for t in &sent[stored..] {
        learner.ingest(t).unwrap();
    }
    learner.commit().unwrap();
    assert_eq!(
        learner.ack().for_source(1).map(|a| a.durable_seq),
        Some(sent.len() as u64 - 1)
    );
    assert_eq!(
        transitions_log::read(&dir.join(transitions_log::LOG_FILE))
            .unwrap()
            .records
            .len(),
        sent.len()
    );
    let _ = std::fs::remove_dir_all(&dir);
}
