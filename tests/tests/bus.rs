//! Bus system tests: real separate processes (the `bus-probe` binary) on a per-test
//! prefix. The oracle is the sequence number: every transition arrives, in order, once.

use anyhow::Result;
use std::time::Duration;
use tasklevel_system_tests::{Harness, field_u64, fields};

const PROBE: &str = "bus-probe";

fn summary_of(p: &mut tasklevel_system_tests::Proc, timeout: Duration) -> Result<String> {
    Ok(p.expect_line(timeout, |l| l.starts_with("summary"))?.text)
}

#[test]
fn hundred_thousand_transitions_arrive_in_order_once() -> Result<()> {
    let h = Harness::new("bulk", Duration::from_secs(120))?;
    let mut rx = h.spawn(
        PROBE,
        &["receive", "--expect", "100000", "--timeout-s", "90"],
    )?;
    rx.expect_line(Duration::from_secs(20), |l| l == "ready")?;
    let mut tx = h.spawn(PROBE, &["send", "--count", "100000"])?;
    let rx_summary = summary_of(&mut rx, Duration::from_secs(100))?;
    let tx_summary = summary_of(&mut tx, Duration::from_secs(30))?;
    println!("{rx_summary}\n{tx_summary}");
    let f = fields(&rx_summary);
    assert_eq!(
        field_u64(&rx_summary, "delivered")?,
        100_000,
        "{rx_summary}"
    );
    assert_eq!(f["in_order"], "true", "{rx_summary}");
    assert_eq!(field_u64(&rx_summary, "first")?, 0, "{rx_summary}");
    assert_eq!(field_u64(&rx_summary, "last")?, 99_999, "{rx_summary}");
    assert_eq!(field_u64(&rx_summary, "gaps")?, 0, "{rx_summary}");
    assert_eq!(field_u64(&rx_summary, "corrupt")?, 0, "{rx_summary}");
    assert_eq!(field_u64(&rx_summary, "rejected")?, 0, "{rx_summary}");
    // No receiver restarted, so nothing should have been re-sent or duplicated.
    assert_eq!(field_u64(&rx_summary, "duplicates")?, 0, "{rx_summary}");
    assert_eq!(field_u64(&tx_summary, "unacked")?, 0, "{tx_summary}");
    Ok(())
}

#[test]
fn late_subscriber_gets_everything_sent_after_the_handshake() -> Result<()> {
    let h = Harness::new("late", Duration::from_secs(60))?;
    let mut tx = h.spawn(PROBE, &["send", "--count", "5000"])?;
    tx.expect_line(Duration::from_secs(20), |l| l == "waiting-for-receiver")?;
    // The publisher exists and waits; the subscriber comes later.
    std::thread::sleep(Duration::from_millis(300));
    let mut rx = h.spawn(PROBE, &["receive", "--expect", "5000", "--timeout-s", "40"])?;
    let handshake = tx.expect_line(Duration::from_secs(20), |l| l == "handshake-done")?;
    let ready = rx.expect_line(Duration::from_secs(20), |l| l == "ready")?;
    let rx_summary = summary_of(&mut rx, Duration::from_secs(45))?;
    assert!(
        handshake.at >= ready.at - Duration::from_millis(500),
        "the handshake completed before the subscriber existed"
    );
    assert_eq!(field_u64(&rx_summary, "delivered")?, 5000, "{rx_summary}");
    assert_eq!(field_u64(&rx_summary, "first")?, 0, "{rx_summary}");
    assert_eq!(fields(&rx_summary)["in_order"], "true", "{rx_summary}");
    summary_of(&mut tx, Duration::from_secs(20))?;
    Ok(())
}

#[test]
fn killed_publisher_is_reported_dead_and_a_restarted_one_resumes() -> Result<()> {
    let h = Harness::new("kill", Duration::from_secs(90))?;
    let total = 3000;
    let mut rx = h.spawn(
        PROBE,
        &[
            "receive",
            "--expect",
            &total.to_string(),
            "--timeout-s",
            "70",
            "--ack-every",
            "1",
        ],
    )?;
    rx.expect_line(Duration::from_secs(20), |l| l == "ready")?;
    let mut tx1 = h.spawn(
        PROBE,
        &[
            "send",
            "--count",
            &total.to_string(),
            "--interval-us",
            "2000",
        ],
    )?;
    tx1.expect_line(Duration::from_secs(20), |l| l == "sent seq=1000")?;
    let killed_at = tx1.kill()?;
    let died = rx.expect_line(Duration::from_secs(5), |l| {
        l.starts_with("peer-died") && l.contains("probe-sender")
    })?;
    let detection = died.at.saturating_duration_since(killed_at);
    println!("dead publisher reported after {detection:?}");
    assert!(detection <= Duration::from_secs(1), "took {detection:?}");

    let mut tx2 = h.spawn(
        PROBE,
        &["send", "--count", &total.to_string(), "--resume-ms", "3000"],
    )?;
    let resumed = tx2.expect_line(Duration::from_secs(20), |l| l.starts_with("resumed"))?;
    let next = field_u64(&resumed.text, "next_seq")?;
    assert!(
        next > 1000,
        "restarted sender did not resume from the ack: {}",
        resumed.text
    );
    let tx2_summary = summary_of(&mut tx2, Duration::from_secs(40))?;
    let rx_summary = summary_of(&mut rx, Duration::from_secs(40))?;
    assert_eq!(field_u64(&rx_summary, "delivered")?, total, "{rx_summary}");
    assert_eq!(field_u64(&rx_summary, "first")?, 0, "{rx_summary}");
    assert_eq!(field_u64(&rx_summary, "last")?, total - 1, "{rx_summary}");
    assert_eq!(fields(&rx_summary)["in_order"], "true", "{rx_summary}");
    assert_eq!(field_u64(&rx_summary, "gaps")?, 0, "{rx_summary}");
    assert_eq!(field_u64(&tx2_summary, "unacked")?, 0, "{tx2_summary}");
    Ok(())
}

#[test]
fn malformed_payloads_are_rejected_counted_and_the_receiver_goes_on() -> Result<()> {
    let h = Harness::new("malformed", Duration::from_secs(60))?;
    let mut rx = h.spawn(PROBE, &["receive", "--expect", "3", "--timeout-s", "30"])?;
    rx.expect_line(Duration::from_secs(20), |l| l == "ready")?;
    let mut bad = h.spawn(PROBE, &["send-malformed"])?;
    summary_of(&mut bad, Duration::from_secs(20))?;
    let rx_summary = summary_of(&mut rx, Duration::from_secs(30))?;
    assert_eq!(field_u64(&rx_summary, "rejected")?, 3, "{rx_summary}");
    assert_eq!(field_u64(&rx_summary, "delivered")?, 3, "{rx_summary}");
    assert_eq!(fields(&rx_summary)["in_order"], "true", "{rx_summary}");
    let why = rx.expect_line(Duration::from_secs(5), |l| l.starts_with("last-rejection"))?;
    assert!(
        why.text.contains("next_state"),
        "the rejection names the field: {}",
        why.text
    );
    // Still running and accepting after the bad ones: a normal sender gets through.
    assert_eq!(field_u64(&rx_summary, "last")?, 2, "{rx_summary}");
    Ok(())
}

/// Every file of `prefix` under `dir` (recursively), with its permission bits.
fn bus_files(dir: &std::path::Path, prefix: &str, out: &mut Vec<(std::path::PathBuf, u32)>) {
    use std::os::unix::fs::PermissionsExt;
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let Ok(md) = std::fs::symlink_metadata(e.path()) else {
            continue;
        };
        if md.is_dir() {
            bus_files(&e.path(), prefix, out);
        } else if e.file_name().to_string_lossy().starts_with(prefix) {
            out.push((e.path(), md.permissions().mode() & 0o777));
        }
    }
}

#[test]
fn bus_files_are_readable_by_their_user_only() -> Result<()> {
    let h = Harness::new("perm", Duration::from_secs(60))?;
    let mut rx = h.spawn(PROBE, &["receive", "--expect", "100", "--timeout-s", "40"])?;
    rx.expect_line(Duration::from_secs(20), |l| l == "ready")?;
    let mut tx = h.spawn(PROBE, &["send", "--count", "100"])?;
    tx.expect_line(Duration::from_secs(20), |l| l == "handshake-done")?;
    let mut files = Vec::new();
    for dir in ["/dev/shm", "/tmp/iceoryx2"] {
        bus_files(std::path::Path::new(dir), &h.prefix, &mut files);
    }
    assert!(
        files.len() >= 4,
        "expected the bus's shared memory, service and event files: {files:?}"
    );
    let open: Vec<_> = files.iter().filter(|(_, mode)| mode & 0o077 != 0).collect();
    assert!(open.is_empty(), "readable by others: {open:?}");
    summary_of(&mut rx, Duration::from_secs(45))?;
    summary_of(&mut tx, Duration::from_secs(20))?;
    Ok(())
}
