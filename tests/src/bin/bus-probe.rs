//! A small process that exercises the bus for the system tests and the bus benchmark:
//! sends and receives transitions (with acks), injects malformed payloads, serves plan
//! requests, reads model blobs, and echoes over a Unix socket (the baseline).
//! Prints one line per event; the last line of a run is `summary key=value ...`.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use std::io::{Read, Write};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use tasklevel_bus::{
    AckTracker, Arrival, Bus, BusError, PeerEvent, PeerWatch, ReliableSender, WaitMode,
};
use tasklevel_msgs::{
    ACKS, Ack, ActionVec, Header, Message, PROTOCOL_VERSION, PlanResponse, StateVec, TRANSITIONS,
    Transition,
};

#[derive(Parser, Debug)]
#[command(about = "Bus probe for system tests and benchmarks")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Send transitions reliably (kept until acked).
    Send {
        /// Transitions to send (seq 0 .. count, or on from the receiver's ack).
        #[arg(long)]
        count: u64,
        /// Source id the transitions carry.
        #[arg(long, default_value_t = 1)]
        source: u32,
        /// Resume numbering from the receiver's ack, waiting this long for it (ms).
        #[arg(long)]
        resume_ms: Option<u64>,
        /// Pause between sends (µs).
        #[arg(long, default_value_t = 0)]
        interval_us: u64,
        /// How long to wait for the receiver before giving up (ms).
        #[arg(long, default_value_t = 20_000)]
        handshake_ms: u64,
    },
    /// Receive transitions, ack them, watch peers; exit after `expect` distinct ones.
    Receive {
        /// Distinct transitions to receive before printing the summary.
        #[arg(long)]
        expect: u64,
        /// Give up after this many seconds.
        #[arg(long, default_value_t = 60)]
        timeout_s: u64,
        /// Publish an ack after this many received transitions.
        #[arg(long, default_value_t = 64)]
        ack_every: u64,
        /// Keep acking for this long after the summary (so the sender sees the last ack).
        #[arg(long, default_value_t = 500)]
        linger_ms: u64,
    },
    /// Send a mix of valid and malformed transitions (raw, unvalidated).
    SendMalformed {
        /// Source id the transitions carry.
        #[arg(long, default_value_t = 1)]
        source: u32,
    },
    /// Answer plan requests at once (benchmark peer).
    ServePlans {
        /// Busy-poll for requests instead of blocking on the bus's wake-up.
        #[arg(long)]
        busy: bool,
        /// Requests to answer before exiting.
        #[arg(long)]
        count: u64,
        /// Answer with the centre of the pouring task's action bounds (a stub planner).
        #[arg(long)]
        fill_actions: bool,
    },
    /// Read model blobs and print the write→read latency of each.
    ReadBlobs {
        /// Blobs to read before exiting.
        #[arg(long)]
        count: u64,
        /// Blob service to subscribe to (its acks go to `<service>/ack`).
        #[arg(long, default_value = "tasklevel/models/bench")]
        service: String,
    },
    /// Echo fixed-size frames over a Unix socket (baseline).
    UnixEcho {
        /// Path of the Unix socket to listen on.
        #[arg(long)]
        path: String,
        /// Frame size in bytes.
        #[arg(long)]
        frame: usize,
        /// Frames to echo before exiting.
        #[arg(long)]
        count: u64,
    },
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Send {
            count,
            source,
            resume_ms,
            interval_us,
            handshake_ms,
        } => send(count, source, resume_ms, interval_us, handshake_ms),
        Cmd::Receive {
            expect,
            timeout_s,
            ack_every,
            linger_ms,
        } => receive(expect, timeout_s, ack_every, linger_ms),
        Cmd::SendMalformed { source } => send_malformed(source),
        Cmd::ServePlans {
            busy,
            count,
            fill_actions,
        } => serve_plans(busy, count, fill_actions),
        Cmd::ReadBlobs { count, service } => read_blobs(count, &service),
        Cmd::UnixEcho { path, frame, count } => unix_echo(&path, frame, count),
    }
}

/// A transition whose content is derived from its seq, so a receiver can check it.
fn transition_for(seq: u64) -> Transition {
    let x = seq as f64;
    Transition {
        header: Header::new(0, seq, seq / 4, (seq % 4) as u32, 0.25 * x),
        state: StateVec::from_slice(&[x, x + 0.5, -x]).unwrap_or_default(),
        action: ActionVec::from_slice(&[x * 1e-3]).unwrap_or_default(),
        next_state: StateVec::from_slice(&[x, 1.0, 2.0, 3.0, 4.0]).unwrap_or_default(),
    }
}

fn content_matches(t: &Transition) -> bool {
    let x = t.header.seq as f64;
    t.state.as_slice() == [x, x + 0.5, -x] && t.next_state.as_slice().first() == Some(&x)
}

fn println_flush(s: &str) {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{s}");
    let _ = out.flush();
}

fn send(
    count: u64,
    source: u32,
    resume_ms: Option<u64>,
    interval_us: u64,
    handshake_ms: u64,
) -> Result<()> {
    let bus = Bus::from_env("probe-sender")?;
    let mut sender = ReliableSender::<Transition>::create(&bus, TRANSITIONS, ACKS, source)?;
    if let Some(ms) = resume_ms {
        let next = sender.resume(&bus, Duration::from_millis(ms))?;
        println_flush(&format!("resumed next_seq={next}"));
    }
    println_flush("waiting-for-receiver");
    sender.wait_for_receiver(&bus, Duration::from_millis(handshake_ms))?;
    println_flush("handshake-done");
    let start = Instant::now();
    let first = sender.next_seq();
    for seq in first..count {
        let got = sender.send(transition_for(seq))?;
        if got != seq {
            bail!("sender stamped seq {got}, expected {seq}");
        }
        if seq % 1000 == 0 {
            println_flush(&format!("sent seq={seq}"));
        }
        if interval_us > 0 {
            std::thread::sleep(Duration::from_micros(interval_us));
        }
    }
    let send_time = start.elapsed();
    sender.wait_all_acked(&bus, Duration::from_secs(30))?;
    println_flush(&format!(
        "summary sent={} first={first} resent={} redelivered={} unacked={} send_ms={}",
        count.saturating_sub(first),
        sender.resent(),
        sender.redelivered(),
        sender.unacked(),
        send_time.as_millis()
    ));
    Ok(())
}

fn receive(expect: u64, timeout_s: u64, ack_every: u64, linger_ms: u64) -> Result<()> {
    let bus = Bus::from_env("probe-receiver")?;
    let mut sub = bus.lossless_subscriber::<Transition>(TRANSITIONS)?;
    let mut acks = bus.latest_publisher::<Ack>(ACKS, 0)?;
    let mut tracker = AckTracker::new();
    let mut watch = PeerWatch::new();
    watch.poll(&bus)?;
    println_flush("ready");
    let start = Instant::now();
    let deadline = start + Duration::from_secs(timeout_s);
    let (mut delivered, mut duplicates, mut gaps, mut corrupt) = (0u64, 0u64, 0u64, 0u64);
    let mut in_order = true;
    let mut last: Option<u64> = None;
    let mut first: Option<u64> = None;
    let mut since_ack = 0u64;
    let mut last_poll = Instant::now();
    let publish_ack =
        |acks: &mut tasklevel_bus::Publisher<Ack>, tracker: &AckTracker| -> Result<()> {
            acks.send(tracker.ack())?;
            Ok(())
        };
    while delivered < expect && Instant::now() < deadline {
        acks.serve_joiners()?;
        match sub.recv_timeout(&bus, Duration::from_millis(50), WaitMode::Blocking) {
            Ok(Some(t)) => {
                if !content_matches(&t) {
                    corrupt += 1;
                }
                match tracker.accept(&t.header) {
                    Arrival::Duplicate => duplicates += 1,
                    arrival => {
                        if let Arrival::Gap { .. } = arrival {
                            gaps += 1;
                        }
                        if last.is_some_and(|l| t.header.seq != l + 1) {
                            in_order = false;
                        }
                        first.get_or_insert(t.header.seq);
                        last = Some(t.header.seq);
                        tracker.mark_stored(&t.header);
                        delivered += 1;
                        since_ack += 1;
                        if since_ack >= ack_every {
                            publish_ack(&mut acks, &tracker)?;
                            since_ack = 0;
                        }
                    }
                }
            }
            Ok(None) => {
                if since_ack > 0 {
                    publish_ack(&mut acks, &tracker)?;
                    since_ack = 0;
                }
            }
            Err(BusError::Terminated) => break,
            Err(e) => return Err(e.into()),
        }
        if last_poll.elapsed() >= Duration::from_millis(100) {
            last_poll = Instant::now();
            for ev in watch.poll(&bus)? {
                match ev {
                    PeerEvent::Died(p) => {
                        println_flush(&format!("peer-died name={} pid={:?}", p.name, p.pid))
                    }
                    PeerEvent::Joined(p) => println_flush(&format!("peer-joined name={}", p.name)),
                    PeerEvent::Left(p) => println_flush(&format!("peer-left name={}", p.name)),
                }
            }
        }
    }
    publish_ack(&mut acks, &tracker)?;
    let stats = sub.stats().clone();
    println_flush(&format!(
        "summary delivered={delivered} accepted={} rejected={} duplicates={duplicates} gaps={gaps} corrupt={corrupt} in_order={in_order} first={} last={} ms={}",
        stats.accepted,
        stats.rejected,
        first.map_or(-1, |f| f as i64),
        last.map_or(-1, |l| l as i64),
        start.elapsed().as_millis()
    ));
    if let Some(why) = stats.last_rejection {
        println_flush(&format!("last-rejection {why}"));
    }
    // Keep answering with acks while the sender finishes.
    let linger_end = Instant::now() + Duration::from_millis(linger_ms);
    while Instant::now() < linger_end {
        acks.serve_joiners()?;
        match sub.recv_timeout(&bus, Duration::from_millis(20), WaitMode::Blocking) {
            Ok(_) => publish_ack(&mut acks, &tracker)?,
            Err(BusError::Terminated) => break,
            Err(e) => return Err(e.into()),
        }
    }
    Ok(())
}

fn send_malformed(source: u32) -> Result<()> {
    let bus = Bus::from_env("probe-malformed")?;
    let publisher = bus.lossless_publisher::<Transition>(TRANSITIONS, source)?;
    println_flush("waiting-for-receiver");
    publisher.wait_for_subscribers(&bus, 1, Duration::from_secs(20))?;
    let stamp = |mut t: Transition, seq: u64| {
        t.header.seq = seq;
        t.header.source = source;
        t
    };
    let mut wrong_version = stamp(transition_for(1), 1);
    wrong_version.header.protocol = PROTOCOL_VERSION + 41;
    let mut too_long = stamp(transition_for(2), 2);
    too_long.action.len = 99;
    let mut nan = stamp(transition_for(3), 3);
    nan.next_state.data[2] = f64::NAN;
    let sequence = [
        stamp(transition_for(0), 0),
        wrong_version,
        too_long,
        nan,
        stamp(transition_for(1), 1),
        stamp(transition_for(2), 2),
    ];
    for t in sequence {
        let verdict = t
            .validate()
            .map_or_else(|e| format!("bad ({e})"), |_| "good".into());
        publisher.send_raw(t)?;
        println_flush(&format!("sent seq={} {verdict}", t.header.seq));
    }
    println_flush("summary sent=6 malformed=3");
    // Stay until the receiver has read them (the publisher owns the samples).
    bus.sleep(Duration::from_millis(1500)).ok();
    Ok(())
}

fn serve_plans(busy: bool, count: u64, fill_actions: bool) -> Result<()> {
    let bus = Bus::from_env("probe-planner")?;
    let mut server = bus.plan_server()?;
    let mode = if busy {
        WaitMode::BusyPoll
    } else {
        WaitMode::Blocking
    };
    println_flush("ready");
    let mut served = 0;
    while served < count {
        match server.recv_timeout(&bus, Duration::from_secs(30), mode) {
            Ok(Some(pending)) => {
                let req = *pending.request();
                let mut resp = PlanResponse {
                    expected_return: req.state.as_slice().iter().sum(),
                    ..PlanResponse::answering(&req, req.num_stages)
                };
                if fill_actions {
                    let spec = tasklevel_task::chain_spec(
                        tasklevel_task::FeatureSet::Compact,
                        &tasklevel_task::ActionBounds::default(),
                    );
                    for (k, st) in spec
                        .stages
                        .iter()
                        .enumerate()
                        .skip(req.header.stage as usize)
                    {
                        let centre: Vec<f64> = st
                            .action_lower
                            .iter()
                            .zip(&st.action_upper)
                            .map(|(l, h)| 0.5 * (l + h))
                            .collect();
                        resp.actions[k] = ActionVec::from_slice(&centre).unwrap_or_default();
                    }
                    println_flush(&format!(
                        "request episode={} stage={} samples_sent={:?}",
                        req.header.episode,
                        req.header.stage,
                        &req.samples_sent[..4]
                    ));
                }
                pending.respond(&server, resp)?;
                served += 1;
            }
            Ok(None) => bail!("no request within 30 s"),
            Err(BusError::Terminated) => break,
            Err(e) => return Err(e.into()),
        }
    }
    println_flush(&format!(
        "summary served={served} rejected={}",
        server.rejected()
    ));
    Ok(())
}

/// Seconds since the epoch; the blob bench stamps the write time with it (same machine,
/// same clock).
fn now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

fn read_blobs(count: u64, service: &str) -> Result<()> {
    let bus = Bus::from_env("probe-model-reader")?;
    let mut sub = bus.blob_subscriber(service)?;
    let mut acks = bus.latest_publisher::<Ack>(&format!("{service}/ack"), 0)?;
    println_flush("ready");
    let mut got = 0;
    while got < count {
        let r = sub.recv_with_timeout(&bus, Duration::from_secs(30), |h, bytes| {
            // Validation already read every byte (crc); touch them once more like a decoder,
            // a word at a time (a byte-wise sum costs 170 µs per MiB, more than the bus).
            let words = bytes.chunks_exact(8);
            let tail: u64 = words.remainder().iter().map(|&b| u64::from(b)).sum();
            let sum = words
                .map(|w| w.try_into().map_or(0, u64::from_le_bytes))
                .fold(tail, u64::wrapping_add);
            let sum = std::hint::black_box(sum);
            (now_s() - h.header.sim_time, sum, h.header.seq)
        })?;
        let Some((latency, _sum, seq)) = r else {
            bail!("no blob within 30 s");
        };
        println_flush(&format!("blob seq={seq} latency_us={:.1}", latency * 1e6));
        let mut ack = Ack::default();
        ack.header.seq = seq;
        acks.send(ack)?;
        got += 1;
    }
    println_flush(&format!("summary read={got} rejected={}", sub.rejected()));
    Ok(())
}

fn unix_echo(path: &str, frame: usize, count: u64) -> Result<()> {
    let _ = std::fs::remove_file(path);
    let listener =
        std::os::unix::net::UnixListener::bind(path).with_context(|| format!("bind {path}"))?;
    println_flush("ready");
    let (mut stream, _) = listener.accept()?;
    let mut buf = vec![0u8; frame];
    for _ in 0..count {
        stream.read_exact(&mut buf)?;
        stream.write_all(&buf)?;
    }
    println_flush(&format!("summary echoed={count}"));
    let _ = std::fs::remove_file(path);
    Ok(())
}
