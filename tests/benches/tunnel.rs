//! Plan round trip across hosts: a client on one bus, a `bus-probe` plan server on
//! another, a tunnel on each, Zenoh peers on loopback TCP (two "hosts" on one machine),
//! against the same round trip on one bus. Prints median, p90 and p99.
//!
//! Run: `cargo build --release --workspace --bins && cargo bench -p
//! tasklevel-system-tests --bench tunnel` (add `-- --quick` for fewer samples).

use anyhow::{Result, bail};
use std::path::Path;
use std::time::{Duration, Instant};
use tasklevel_bus::{Bus, WaitMode};
use tasklevel_msgs::{Header, PlanRequest, StateVec};
use tasklevel_system_tests::{Harness, Proc, bin_path};

const PROBE: &str = env!("CARGO_BIN_EXE_bus-probe");

fn quantiles(mut v: Vec<f64>) -> (f64, f64, f64) {
    v.sort_by(|a, b| a.total_cmp(b));
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.9), at(0.99))
}

fn plan_request() -> PlanRequest {
    PlanRequest {
        header: Header::new(0, 0, 0, 1, 0.0),
        state: StateVec::from_slice(&[0.1, 0.2, 0.3]).unwrap_or_default(),
        num_stages: 4,
        deadline_ms: 2000,
        ..Default::default()
    }
}

fn serve(h: &Harness, count: usize) -> Result<Proc> {
    let count = count.to_string();
    let mut p = h.spawn_path(
        Path::new(PROBE),
        "bus-probe",
        &["serve-plans", "--count", &count],
    )?;
    p.expect_line(Duration::from_secs(20), |l| l == "ready")?;
    Ok(p)
}

fn tunnel(h: &Harness, config: &str) -> Result<Proc> {
    let path = h.dir.join("tunnel.toml");
    std::fs::write(&path, config)?;
    // It logs to stderr only; the first round trip waits for the link to be up.
    h.spawn_path(
        &bin_path("tunnel")?,
        "tunnel",
        &["--config", &path.to_string_lossy()],
    )
}

/// `n` timed round trips after `warmup` (the first waits for the link to be up).
fn round_trips(bus: &Bus, n: usize, warmup: usize) -> Result<Vec<f64>> {
    let mut client = bus.plan_client(1)?;
    let start = Instant::now();
    while client
        .request(
            bus,
            plan_request(),
            Duration::from_secs(2),
            WaitMode::Blocking,
        )
        .is_err()
    {
        if start.elapsed() > Duration::from_secs(30) {
            bail!("no answer in 30 s");
        }
    }
    let mut samples = Vec::with_capacity(n);
    for i in 0..n + warmup {
        let t0 = Instant::now();
        client.request(
            bus,
            plan_request(),
            Duration::from_secs(2),
            WaitMode::Blocking,
        )?;
        if i >= warmup {
            samples.push(t0.elapsed().as_secs_f64() * 1e6);
        }
    }
    Ok(samples)
}

fn report(name: &str, samples: Vec<f64>) -> f64 {
    let n = samples.len();
    let (median, p90, p99) = quantiles(samples);
    println!("{name:<40} median {median:>9.1} µs   p90 {p90:>9.1}   p99 {p99:>9.1}   n={n}");
    median
}

fn main() -> Result<()> {
    let quick = std::env::args().any(|a| a == "--quick");
    let (n, warmup) = if quick { (300, 50) } else { (3000, 200) };
    println!(
        "tunnel benchmark: {} cores, plan request {} B, response {} B",
        std::thread::available_parallelism().map_or(0, |c| c.get()),
        std::mem::size_of::<PlanRequest>(),
        std::mem::size_of::<tasklevel_msgs::PlanResponse>()
    );
    // One bus: client and server on the same host.
    let same = Harness::new("tbsame", Duration::from_secs(600))?;
    let mut server = serve(&same, n + warmup + 100)?;
    let local = round_trips(&Bus::open(&same.prefix, "bench-client")?, n, warmup)?;
    server.kill()?;
    let local = report("plan round trip, one bus", local);

    // Two hosts: the client's bus, the server's bus, a tunnel each.
    let robot = Harness::new("tbrobot", Duration::from_secs(600))?;
    let trainer = Harness::new("tbtrainer", Duration::from_secs(600))?;
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let run = format!("bench{port}");
    let mut server = serve(&trainer, n + warmup + 100)?;
    let mut t_trainer = tunnel(
        &trainer,
        &format!("run = \"{run}\"\nexport = [\"plans\"]\nlisten = [\"tcp/127.0.0.1:{port}\"]\n"),
    )?;
    let mut t_robot = tunnel(
        &robot,
        &format!("run = \"{run}\"\nimport = [\"plans\"]\nconnect = [\"tcp/127.0.0.1:{port}\"]\n"),
    )?;
    let across = round_trips(&Bus::open(&robot.prefix, "bench-client")?, n, warmup)?;
    server.kill()?;
    let across = report("plan round trip, through two tunnels", across);
    println!(
        "{:<40} {:>9.1} ×",
        "tunnels / one bus (median)",
        across / local
    );
    for t in [&mut t_robot, &mut t_trainer] {
        t.terminate()?;
        t.wait_exit(Duration::from_secs(10))?;
    }
    Ok(())
}
