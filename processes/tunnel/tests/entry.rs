//! The tunnel binary between a bus and a Zenoh peer of this test: what comes off the
//! wire is checked against the contract (bad payloads refused, never published), good
//! ones reach the bus with their sender's source and seq; what the bus publishes goes
//! out, and a late importer gets the latest value from the state query.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use tasklevel_bus::{Bus, WaitMode};
use tasklevel_msgs::wire::{from_bytes, to_bytes};
use tasklevel_msgs::{ACKS, Ack, Header, SourceAck, StateVec, TRANSITIONS, Transition};
use zenoh::Wait;

struct Tunnel {
    child: Child,
    lines: mpsc::Receiver<String>,
    prefix: String,
}

impl Drop for Tunnel {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = tasklevel_bus::remove_bus_files(&self.prefix);
    }
}

fn start_tunnel(config: &str, prefix: &str) -> Tunnel {
    let dir = std::env::temp_dir().join(format!("tasklevel-tunnel-test-{prefix}"));
    std::fs::create_dir_all(&dir).expect("scratch dir");
    let path = dir.join("tunnel.toml");
    std::fs::write(&path, config).expect("config");
    let mut child = Command::new(env!("CARGO_BIN_EXE_tunnel"))
        .arg("--config")
        .arg(&path)
        .env(tasklevel_bus::PREFIX_ENV, prefix)
        .env("NO_COLOR", "1")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("tunnel starts");
    let err = child.stderr.take().expect("stderr");
    let (tx, lines) = mpsc::channel();
    std::thread::spawn(move || {
        for l in BufReader::new(err).lines().map_while(Result::ok) {
            if tx.send(l).is_err() {
                break;
            }
        }
    });
    Tunnel {
        child,
        lines,
        prefix: prefix.to_string(),
    }
}

/// A TCP port of the loopback that was free a moment ago.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port()
}

/// This test's Zenoh peer, connected to the tunnel listening on `port`.
fn peer_of(port: u16) -> zenoh::Session {
    let mut z = zenoh::Config::default();
    z.insert_json5("scouting/multicast/enabled", "false")
        .expect("key");
    z.insert_json5("connect/endpoints", &format!("[\"tcp/127.0.0.1:{port}\"]"))
        .expect("key");
    zenoh::open(z).wait().expect("zenoh session")
}

fn transition(source: u32, seq: u64) -> Transition {
    Transition {
        header: Header::new(source, seq, 2, 1, 0.5),
        state: StateVec::from_slice(&[0.1, 0.2, seq as f64]).expect("fits"),
        action: tasklevel_msgs::ActionVec::from_slice(&[0.3, 0.4]).expect("fits"),
        next_state: StateVec::from_slice(&[1.0, 2.0]).expect("fits"),
    }
}

#[test]
fn bad_payloads_are_refused_and_good_ones_keep_their_source_and_seq() {
    let prefix = tasklevel_bus::unique_prefix("tunnel");
    let port = free_port();
    let run = format!("entry{port}");
    let mut tunnel = start_tunnel(
        &format!(
            "run = \"{run}\"\nimport = [\"transitions\"]\nexport = [\"acks\"]\n\
             listen = [\"tcp/127.0.0.1:{port}\"]\n"
        ),
        &prefix,
    );
    let bus = Bus::open(&prefix, "test").expect("bus");
    let mut arrived = bus
        .lossless_subscriber::<Transition>(TRANSITIONS)
        .expect("subscriber");
    let mut acks = bus.latest_publisher::<Ack>(ACKS, 9).expect("ack publisher");

    let session = peer_of(port);
    let key = format!("tasklevel/{run}/transitions");
    let publisher = session.declare_publisher(key).wait().expect("publisher");

    // Rounds of three bad payloads and a good one until a good one arrives: the link
    // keeps their order, so the bad ones of that round reached the tunnel first.
    let mut bad_nan = transition(3, 0);
    bad_nan.state.data[0] = f64::NAN;
    let mut bad_protocol = transition(3, 0);
    bad_protocol.header.protocol = 99;
    let mut got = Vec::new();
    let start = Instant::now();
    let mut seq = 100;
    while got.is_empty() {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "nothing arrived in 30 s"
        );
        for bytes in [vec![1u8, 2, 3], to_bytes(&bad_nan), to_bytes(&bad_protocol)] {
            publisher.put(bytes).wait().expect("put");
        }
        publisher
            .put(to_bytes(&transition(3, seq)))
            .wait()
            .expect("put");
        seq += 1;
        while let Some(t) = arrived
            .recv_timeout(&bus, Duration::from_millis(200), WaitMode::Blocking)
            .expect("receive")
        {
            got.push(t);
        }
    }
    for t in &got {
        let s = t.header.seq;
        assert!(
            (100..seq).contains(&s),
            "a transition that was not sent: {t:?}"
        );
        assert_eq!(
            *t,
            transition(3, s),
            "changed on the way (source, seq or content)"
        );
    }
    assert_eq!(arrived.stats().rejected, 0, "a bad payload reached the bus");

    // The other way: the bus's latest ack goes out, and a late importer's state query
    // gets it.
    let zacks = session
        .declare_subscriber(format!("tasklevel/{run}/acks"))
        .wait()
        .expect("subscriber");
    let mut ack = Ack::default();
    ack.sources[0] = SourceAck {
        source: 3,
        used: 1,
        durable_seq: 41,
        ..Default::default()
    };
    let start = Instant::now();
    let out = loop {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "no ack came out in 30 s"
        );
        acks.send(ack).expect("send ack");
        if let Ok(Some(sample)) = zacks.recv_timeout(Duration::from_millis(200)) {
            break from_bytes::<Ack>(&sample.payload().to_bytes()).expect("a valid ack");
        }
    };
    assert_eq!(out.sources[0], ack.sources[0]);
    assert_eq!(out.header.source, 9, "the publisher's source");
    let replies = session
        .get(format!("tasklevel/{run}/acks/state"))
        .timeout(Duration::from_secs(5))
        .wait()
        .expect("query");
    let reply = replies.recv().expect("a state reply");
    let sample = reply.result().expect("not an error");
    let state = from_bytes::<Ack>(&sample.payload().to_bytes()).expect("a valid ack");
    assert_eq!(state.sources[0].durable_seq, 41);

    // Stopped with SIGTERM, the tunnel says what it refused (three per round that arrived).
    let _ = Command::new("kill")
        .arg("-TERM")
        .arg(tunnel.child.id().to_string())
        .status();
    let status = tunnel.child.wait().expect("exit");
    assert!(status.success(), "tunnel exit {status}");
    let log: Vec<String> = tunnel.lines.try_iter().collect();
    let refused = log
        .iter()
        .filter(|l| l.contains("refused a payload"))
        .count();
    assert!(
        refused >= 3,
        "{refused} refusals logged:\n{}",
        log.join("\n")
    );
    assert!(
        log.iter().any(|l| l.contains("a Transition has")),
        "the wrong length is not named:\n{}",
        log.join("\n")
    );
}

/// The replies of one `<key>/state` query with `payload` (if any).
fn state_replies(session: &zenoh::Session, key: &str, payload: Option<Vec<u8>>) -> Vec<Vec<u8>> {
    let mut get = session.get(key.to_string()).timeout(Duration::from_secs(2));
    if let Some(p) = payload {
        get = get.payload(p);
    }
    let replies = get.wait().expect("query");
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result() {
            out.push(sample.payload().to_bytes().into_owned());
        }
    }
    out
}

#[test]
fn a_model_goes_out_and_its_state_query_answers_only_a_side_without_it() {
    use tasklevel_msgs::{MODEL_KIND_NN, ModelUpdate, model_service};
    use tasklevel_tunnel::link::{model_from_bytes, model_id};
    let prefix = tasklevel_bus::unique_prefix("tunnelm");
    let port = free_port();
    let run = format!("models{port}");
    let _tunnel = start_tunnel(
        &format!(
            "run = \"{run}\"\nexport = [\"models\"]\nstages = 2\n\
             listen = [\"tcp/127.0.0.1:{port}\"]\n"
        ),
        &prefix,
    );
    let bus = Bus::open(&prefix, "test").expect("bus");
    let mut models = bus.blob_publisher(&model_service(1), 4).expect("publisher");

    let session = peer_of(port);
    let state_key = format!("tasklevel/{run}/models/1/state");
    let model: Vec<u8> = (0..5000u32).map(|i| (i * 7 % 251) as u8).collect();
    let header = ModelUpdate {
        header: Header::new(0, 0, 0, 1, 0.0),
        version: 6,
        kind: MODEL_KIND_NN,
        input_dim: 5,
        output_dim: 4,
        ..Default::default()
    };
    // Until the tunnel has it (the subscriber connects as the tunnel starts).
    let start = Instant::now();
    let kept = loop {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "no model state in 30 s"
        );
        models.send(header, &model).expect("send");
        models.serve_joiners().expect("joiners");
        if let Some(bytes) = state_replies(&session, &state_key, None).pop() {
            break bytes;
        }
    };
    let (h, m) = model_from_bytes(&kept).expect("a valid model update");
    assert_eq!((h.version, h.header.stage, m), (6, 1, &model[..]));
    assert_eq!(h.header.source, 4, "the learner's source");
    // A side that has it gets nothing; one with another model gets it again.
    assert!(state_replies(&session, &state_key, Some(model_id(&h).to_vec())).is_empty());
    let mut older = h;
    older.version = 5;
    assert_eq!(
        state_replies(&session, &state_key, Some(model_id(&older).to_vec())),
        [kept]
    );
    // Stage 0 has no model yet: no reply.
    let stage0 = format!("tasklevel/{run}/models/0/state");
    assert!(state_replies(&session, &stage0, None).is_empty());
}
