//! Bus benchmark between two real processes (this one and a `bus-probe` peer), all in
//! one run, printing medians:
//! - plan request → response round trip, blocking waits (WaitSet) on both sides;
//! - the same with busy polling on both sides;
//! - a 1 MiB model update from the publisher's write to the subscriber having read
//!   (and checksummed) every byte;
//! - the plan-sized round trip over a Unix socket, as the baseline.
//!
//! Run: `cargo bench -p tasklevel-system-tests --bench bus` (add `-- --quick` for fewer
//! samples).

use anyhow::{Context, Result, bail};
use std::io::{Read, Write};
use std::path::Path;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use tasklevel_bus::{Bus, WaitMode};
use tasklevel_msgs::{Ack, Header, MODEL_KIND_NN, ModelUpdate, PlanRequest, StateVec};
use tasklevel_system_tests::{Harness, Proc};

const PROBE: &str = env!("CARGO_BIN_EXE_bus-probe");

struct Stats {
    median_us: f64,
    p10_us: f64,
    p90_us: f64,
    n: usize,
}

fn stats(mut v: Vec<f64>) -> Stats {
    v.sort_by(|a, b| a.total_cmp(b));
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    Stats {
        median_us: at(0.5),
        p10_us: at(0.1),
        p90_us: at(0.9),
        n: v.len(),
    }
}

fn report(name: &str, s: &Stats, target: Option<f64>) {
    let verdict = match target {
        Some(t) if s.median_us <= t => format!("target ≤ {t} µs: met"),
        Some(t) => format!("target ≤ {t} µs: NOT met"),
        None => "baseline".to_string(),
    };
    println!(
        "{name:<44} median {:>9.1} µs   p10 {:>9.1}   p90 {:>9.1}   n={:<5} {verdict}",
        s.median_us, s.p10_us, s.p90_us, s.n
    );
}

fn spawn(h: &Harness, args: &[&str]) -> Result<Proc> {
    let mut p = h.spawn_path(Path::new(PROBE), "bus-probe", args)?;
    p.expect_line(Duration::from_secs(20), |l| l == "ready")?;
    Ok(p)
}

fn plan_request() -> PlanRequest {
    PlanRequest {
        header: Header::new(0, 0, 0, 1, 0.0),
        state: StateVec::from_slice(&[0.1, 0.2, 0.3]).unwrap_or_default(),
        num_stages: 4,
        deadline_ms: 1000,
        ..Default::default()
    }
}

fn plan_round_trips(h: &Harness, bus: &Bus, n: usize, mode: WaitMode) -> Result<Stats> {
    let warmup = 200;
    let busy = matches!(mode, WaitMode::BusyPoll);
    let count = (n + warmup).to_string();
    let mut args = vec!["serve-plans", "--count", count.as_str()];
    if busy {
        args.push("--busy");
    }
    let mut server = spawn(h, &args)?;
    let mut client = bus.plan_client(7)?;
    let mut samples = Vec::with_capacity(n);
    for i in 0..n + warmup {
        let t0 = Instant::now();
        let resp = client.request(bus, plan_request(), Duration::from_secs(2), mode)?;
        let dt = t0.elapsed();
        if resp.num_stages != 4 {
            bail!("wrong response {resp:?}");
        }
        if i >= warmup {
            samples.push(dt.as_secs_f64() * 1e6);
        }
    }
    server.wait_exit(Duration::from_secs(10))?;
    Ok(stats(samples))
}

fn now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

fn model_updates(h: &Harness, bus: &Bus, n: usize, bytes: usize) -> Result<(Stats, Stats)> {
    let service = "tasklevel/models/bench";
    let mut reader = spawn(
        h,
        &[
            "read-blobs",
            "--count",
            &n.to_string(),
            "--service",
            service,
        ],
    )?;
    let mut publisher = bus.blob_publisher(service, 3)?;
    let mut acks = bus.latest_subscriber::<Ack>(&format!("{service}/ack"))?;
    let payload: Vec<u8> = (0..bytes).map(|i| (i * 31 % 251) as u8).collect();
    let mut send_us = Vec::with_capacity(n);
    for i in 0..n {
        let header = ModelUpdate {
            header: Header::new(0, 0, 0, 0, now_s()),
            version: i as u64 + 1,
            kind: MODEL_KIND_NN,
            input_dim: 8,
            output_dim: 5,
            ..Default::default()
        };
        let t0 = Instant::now();
        publisher.send(header, &payload)?;
        send_us.push(t0.elapsed().as_secs_f64() * 1e6);
        // One update in flight at a time, like a learner publishing after each retrain.
        let mut acked = false;
        let until = Instant::now() + Duration::from_secs(5);
        while !acked && Instant::now() < until {
            if let Some(a) =
                acks.recv_timeout(bus, Duration::from_millis(200), WaitMode::Blocking)?
            {
                acked = a.header.seq == i as u64;
            }
            publisher.serve_joiners()?;
        }
        if !acked {
            bail!(
                "model update {i} not acknowledged; reader output:\n{}",
                reader.output()
            );
        }
    }
    reader.expect_line(Duration::from_secs(10), |l| l.starts_with("summary"))?;
    reader.wait_exit(Duration::from_secs(10))?;
    let latencies: Vec<f64> = reader
        .output()
        .lines()
        .filter_map(|l| l.split("latency_us=").nth(1))
        .filter_map(|v| v.trim().parse().ok())
        .collect();
    if latencies.len() != n {
        bail!("expected {n} latencies, got {}", latencies.len());
    }
    // The first updates grow the segment (power-of-two allocation); steady state after.
    Ok((
        stats(latencies[n / 10..].to_vec()),
        stats(send_us[n / 10..].to_vec()),
    ))
}

fn unix_round_trips(h: &Harness, n: usize, frame: usize) -> Result<Stats> {
    let warmup = 200;
    let path = h.dir.join("echo.sock");
    let path_s = path.to_string_lossy().to_string();
    let mut echo = spawn(
        h,
        &[
            "unix-echo",
            "--path",
            &path_s,
            "--frame",
            &frame.to_string(),
            "--count",
            &(n + warmup).to_string(),
        ],
    )?;
    let mut stream = std::os::unix::net::UnixStream::connect(&path).context("connect")?;
    let out = vec![7u8; frame];
    let mut back = vec![0u8; frame];
    let mut samples = Vec::with_capacity(n);
    for i in 0..n + warmup {
        let t0 = Instant::now();
        stream.write_all(&out)?;
        stream.read_exact(&mut back)?;
        if i >= warmup {
            samples.push(t0.elapsed().as_secs_f64() * 1e6);
        }
    }
    echo.wait_exit(Duration::from_secs(10))?;
    Ok(stats(samples))
}

fn main() -> Result<()> {
    let quick = std::env::args().any(|a| a == "--quick");
    let n = if quick { 500 } else { 5000 };
    let n_models = if quick { 50 } else { 300 };
    let h = Harness::new("bench", Duration::from_secs(600))?;
    let bus = Bus::open(&h.prefix, "bench-client")?;
    println!(
        "bus benchmark: {} cores, plan request {} B, response {} B",
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        std::mem::size_of::<PlanRequest>(),
        std::mem::size_of::<tasklevel_msgs::PlanResponse>()
    );
    let blocking = plan_round_trips(&h, &bus, n, WaitMode::Blocking)?;
    report(
        "plan round trip, blocking (WaitSet)",
        &blocking,
        Some(150.0),
    );
    let busy = plan_round_trips(&h, &bus, n, WaitMode::BusyPoll)?;
    report("plan round trip, busy polling", &busy, Some(5.0));
    let (model, send) = model_updates(&h, &bus, n_models, 1 << 20)?;
    report(
        "1 MiB model update, write → read + crc",
        &model,
        Some(500.0),
    );
    report("  of which publisher send call", &send, None);
    let unix = unix_round_trips(&h, n, std::mem::size_of::<PlanRequest>())?;
    report("plan-sized round trip, Unix socket", &unix, None);
    // The same run's baseline is the fair yardstick: on a shared VM every figure here
    // can move by 2-3x from one minute to the next.
    println!(
        "{:<44} median {:>9.2} ×    p90 {:>9.2} ×",
        "blocking round trip / Unix socket",
        blocking.median_us / unix.median_us,
        blocking.p90_us / unix.p90_us
    );
    Ok(())
}
