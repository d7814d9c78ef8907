//! The bridge without a bus: a recording [`EpisodePeer`] stands in for planner and
//! learner. Sessions are checked line by line (every bad input of the protocol, a whole
//! episode, a disconnect) and the TCP server over loopback (a second robot, long lines,
//! a silent robot, a reconnect).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::server::serve;
use crate::session::{RunSettings, Session};
use anyhow::Result;
use serde_json::Value;
use std::io::{BufRead, BufReader, Write};
use std::net::{TcpListener, TcpStream};
use std::time::Duration;
use tasklevel_episode::robot::{RawFields, RobotMessage, to_line};
use tasklevel_episode::{EpisodePeer, EpisodeRecord, EpisodeTask, Plan, Transition};
use tasklevel_task::{ActionBounds, FeatureSet, FlowStats, RawObservation, Strategy, features};

/// The shake the recording peer plans: amplitude (m), frequency (Hz).
const SHAKE: [f64; 2] = [0.006, 5.0];

/// Records what the bridge sends; plans are fixed (a0 = 0.25, a1 = (−0.03, 0.08); after
/// the move shaking when the task allows it, amplitude 6 mm at 5 Hz).
#[derive(Debug, Default)]
pub(crate) struct RecordingPeer {
    pub transitions: Vec<Transition>,
    pub records: Vec<EpisodeRecord>,
    pub plans: Vec<(u64, usize, Vec<f64>)>,
    pub tasks: Vec<EpisodeTask>,
}

impl EpisodePeer for RecordingPeer {
    fn plan(
        &mut self,
        episode: u64,
        stage: usize,
        state: &[f64],
        task: &EpisodeTask,
    ) -> Result<Plan> {
        self.plans.push((episode, stage, state.to_vec()));
        self.tasks.push(task.clone());
        let shake = stage == 2 && task.strategies.contains(&Strategy::Shake);
        Ok(Plan {
            action: match stage {
                0 => vec![0.25],
                1 => vec![-0.03, 0.08],
                _ if shake => SHAKE.to_vec(),
                _ => Vec::new(),
            },
            strategy: if shake {
                Strategy::Shake
            } else {
                Strategy::Tip
            },
            predicted_return: -0.8,
            return_sd: 0.6,
            exploratory: false,
            replayed: false,
        })
    }

    fn transition(&mut self, t: &Transition) -> Result<()> {
        self.transitions.push(t.clone());
        Ok(())
    }

    fn episode_end(&mut self, r: &EpisodeRecord) -> Result<()> {
        self.records.push(r.clone());
        Ok(())
    }
}

pub(crate) fn settings(episodes: u64) -> RunSettings {
    RunSettings {
        feature_set: FeatureSet::Compact,
        bounds: ActionBounds::default(),
        reward: tasklevel_task::Reward::new(0.5),
        episodes,
        strategies: vec![Strategy::Tip],
    }
}

/// A plausible observation at boundary `stage` (everything measured so far).
fn raw_at(stage: usize) -> RawObservation {
    let mut o = RawObservation {
        receiver_center: [0.21, -0.02, 0.07],
        ..Default::default()
    };
    if stage >= 1 {
        o.grasp_height = 0.27;
    }
    if stage >= 2 {
        o.lip = [-0.031, 0.0, 0.079];
        o.collision = 0.0;
        o.receiver_displacement = [0.0005, 0.0];
    }
    if stage >= 3 {
        o.flow = FlowStats {
            left_source: 0.52,
            center: [-0.012, 0.001],
            spread: 0.006,
        };
    }
    if stage >= 4 {
        o.poured = 0.49;
        o.spilled = 0.004;
    }
    o
}

/// What a robot measures at boundary `stage` (earlier fields are not repeated).
fn measured_at(stage: usize) -> RawFields {
    let (all, o) = (RawFields::all(&raw_at(stage)), RawFields::default());
    match stage {
        0 => RawFields {
            receiver_center: all.receiver_center,
            receiver_corners: all.receiver_corners,
            context: all.context,
            ..o
        },
        1 => RawFields {
            grasp_height: all.grasp_height,
            ..o
        },
        2 => RawFields {
            lip: all.lip,
            collision: all.collision,
            receiver_displacement: all.receiver_displacement,
            ..o
        },
        3 => RawFields {
            flow: all.flow,
            ..o
        },
        _ => RawFields {
            poured: all.poured,
            spilled: all.spilled,
            ..o
        },
    }
}

fn observe_line(episode: u64, stage: usize, executed: Option<Vec<f64>>) -> String {
    to_line(&RobotMessage::Observe {
        episode,
        stage,
        time: Some(stage as f64),
        executed,
        raw: Some(Box::new(measured_at(stage))),
        features: None,
    })
}

const HELLO: &str = r#"{"type":"hello","protocol":3,"robot":"test arm","observations":"raw"}"#;

fn reply(s: &mut Session, peer: &mut RecordingPeer, line: &str) -> Value {
    let (m, _) = s.handle_line(line, peer).unwrap();
    serde_json::from_str(&to_line(&m)).unwrap()
}

/// Runs one whole episode through `s`, checking each reply's type.
fn whole_episode(s: &mut Session, peer: &mut RecordingPeer, episode: u64) {
    assert_eq!(
        reply(s, peer, &observe_line(episode, 0, None))["type"],
        "act"
    );
    assert_eq!(
        reply(s, peer, &observe_line(episode, 1, Some(vec![0.25])))["type"],
        "act"
    );
    for stage in 2..5 {
        let executed = (stage == 2).then(|| vec![-0.03, 0.08]);
        assert_eq!(
            reply(s, peer, &observe_line(episode, stage, executed))["type"],
            "ack"
        );
    }
    let end =
        format!(r#"{{"type":"episode_end","episode":{episode},"poured":0.49,"spilled":0.004}}"#);
    assert_eq!(reply(s, peer, &end)["type"], "episode_done");
}

#[test]
fn an_episode_sends_four_transitions_of_the_task_s_features_and_one_record() {
    let (mut s, mut peer) = (Session::new(settings(10), 3), RecordingPeer::default());
    let w = reply(&mut s, &mut peer, HELLO);
    assert_eq!(w["type"], "welcome");
    assert_eq!(w["episode"], 3, "a restarted run continues at its episode");
    assert_eq!(w["state_dims"], serde_json::json!([10, 11, 13, 7, 2]));
    assert_eq!(w["action_dims"], serde_json::json!([1, 2, 0, 0]));
    whole_episode(&mut s, &mut peer, 3);
    let x: Vec<Vec<f64>> = (0..5)
        .map(|n| features(FeatureSet::Compact, n, &raw_at(n)).unwrap())
        .collect();
    assert_eq!(peer.transitions.len(), 4);
    for (n, t) in peer.transitions.iter().enumerate() {
        assert_eq!((t.episode, t.stage), (3, n));
        assert_eq!((&t.x, &t.y), (&x[n], &x[n + 1]), "stage {n}");
    }
    assert_eq!(peer.transitions[0].a, vec![0.25]);
    assert_eq!(peer.transitions[1].a, vec![-0.03, 0.08]);
    assert!(peer.transitions[2].a.is_empty() && peer.transitions[3].a.is_empty());
    assert_eq!(peer.plans.len(), 2);
    assert_eq!(peer.plans[1].2, x[1], "the second plan starts from x1");
    let r = &peer.records[0];
    assert_eq!((r.episode, r.aborted), (3, false));
    let want = tasklevel_task::Reward::new(0.5)
        .of_amounts(0.49, 0.004)
        .unwrap();
    assert_eq!(r.ret, want);
    assert_eq!(s.next_episode(), 4);
}

#[test]
fn a_robot_that_shakes_is_told_the_strategy_after_the_move_and_its_shake_is_learned_as_such() {
    let run = RunSettings {
        strategies: vec![Strategy::Tip, Strategy::Shake],
        ..settings(10)
    };
    let both = HELLO.replace("}", r#","strategies":["tip","shake"]}"#);
    let (mut s, mut peer) = (Session::new(run.clone(), 0), RecordingPeer::default());
    let w = reply(&mut s, &mut peer, &both);
    assert_eq!(w["strategies"], serde_json::json!(["tip", "shake"]));
    assert_eq!(w["action_dims"], serde_json::json!([1, 2, 0, 0, 2]));
    reply(&mut s, &mut peer, &observe_line(0, 0, None));
    reply(&mut s, &mut peer, &observe_line(0, 1, Some(vec![0.25])));
    let act = reply(
        &mut s,
        &mut peer,
        &observe_line(0, 2, Some(vec![-0.03, 0.08])),
    );
    assert_eq!(
        (act["type"].as_str(), act["stage"].as_u64()),
        (Some("act"), Some(2))
    );
    assert_eq!(act["strategy"], "shake");
    assert_eq!(act["action"], serde_json::json!(SHAKE));
    assert_eq!(peer.tasks[2].strategies, [Strategy::Tip, Strategy::Shake]);
    // A shake outside its bounds is refused and changes nothing.
    let wild = reply(
        &mut s,
        &mut peer,
        &observe_line(0, 3, Some(vec![0.05, 5.0])),
    );
    assert_eq!(
        (wild["code"].as_str(), wild["field"].as_str()),
        (Some("out_of_bounds"), Some("executed"))
    );
    assert_eq!(peer.transitions.len(), 2);
    let ran = [0.0055, 5.0];
    assert_eq!(
        reply(&mut s, &mut peer, &observe_line(0, 3, Some(ran.to_vec())))["type"],
        "ack"
    );
    assert_eq!(
        reply(&mut s, &mut peer, &observe_line(0, 4, None))["type"],
        "ack"
    );
    let end = r#"{"type":"episode_end","episode":0,"poured":0.49,"spilled":0.004}"#;
    assert_eq!(reply(&mut s, &mut peer, end)["type"], "episode_done");
    let stages: Vec<usize> = peer.transitions.iter().map(|t| t.stage).collect();
    assert_eq!(
        stages,
        [0, 1, 4, 3],
        "shaking's transition is sub-process 4's"
    );
    assert_eq!(
        peer.transitions[2].a, ran,
        "what the robot ran, not what was sent"
    );
    let r = &peer.records[0];
    assert_eq!(r.strategy, Strategy::Shake);
    assert_eq!(r.actions.len(), 5);
    assert_eq!(r.actions[4], ran);
    assert!(r.actions[2].is_empty() && r.actions[3].is_empty());

    // A robot that only tips, on the same run: no choice after the move.
    let (mut s, mut peer) = (Session::new(run, 0), RecordingPeer::default());
    let w = reply(&mut s, &mut peer, HELLO);
    assert_eq!(w["strategies"], serde_json::json!(["tip"]));
    assert_eq!(w["action_dims"], serde_json::json!([1, 2, 0, 0]));
    whole_episode(&mut s, &mut peer, 0);
    assert_eq!(peer.plans.len(), 2);
    assert_eq!(peer.records[0].strategy, Strategy::Tip);
    assert!(peer.tasks.iter().all(|t| t.strategies == [Strategy::Tip]));

    // A robot that only shakes, on a run that only tips: nothing in common.
    let (mut s, mut peer) = (Session::new(settings(10), 0), RecordingPeer::default());
    let r = reply(
        &mut s,
        &mut peer,
        &HELLO.replace("}", r#","strategies":["shake"]}"#),
    );
    assert_eq!(
        (r["code"].as_str(), r["field"].as_str()),
        (Some("strategy"), Some("strategies"))
    );
    assert_eq!(
        reply(&mut s, &mut peer, HELLO)["type"],
        "welcome",
        "hello can be sent again"
    );
}

#[test]
fn every_bad_input_gets_its_error_changes_nothing_and_the_session_goes_on() {
    let long = format!(r#"{{"type":"hello","robot":"{}"}}"#, "x".repeat(20_000));
    // (what, line, code, field); each sent after x0 and x1 of episode 0 were accepted.
    let cases: Vec<(&str, String, &str, Option<&str>)> = vec![
        ("too long", long, "line_too_long", None),
        ("not JSON", "observe stage 2 please".into(), "not_json", None),
        ("unknown field", r#"{"type":"observe","episode":0,"stage":2,"colour":"red"}"#.into(), "bad_message", Some("colour")),
        ("second hello", HELLO.into(), "not_hello", None),
        ("wrong dims", observe_line(0, 2, Some(vec![-0.03, 0.08, 0.1])), "dims", Some("executed")),
        ("NaN", r#"{"type":"observe","episode":0,"stage":2,"time":NaN}"#.into(), "not_finite", Some("time")),
        ("stage out of order", observe_line(0, 3, None), "order", Some("stage")),
        ("wrong episode", observe_line(1, 2, Some(vec![-0.03, 0.08])), "order", Some("episode")),
        ("episode_end too early", r#"{"type":"episode_end","episode":0,"poured":0.5,"spilled":0.0}"#.into(), "order", Some("episode")),
        ("amount outside [0, 1]", r#"{"type":"observe","episode":0,"stage":2,"executed":[-0.03,0.08],"raw":{"poured":1.5}}"#.into(), "out_of_range", Some("raw.poured")),
        ("action outside the bounds", observe_line(0, 2, Some(vec![-0.03, 0.2])), "out_of_bounds", Some("executed")),
        ("features from a raw robot", r#"{"type":"observe","episode":0,"stage":2,"features":[0,0,0,0,0,0]}"#.into(), "dims", Some("raw")),
        ("a needed raw field never sent", r#"{"type":"observe","episode":0,"stage":2,"raw":{"poured":0.1}}"#.into(), "missing", Some("raw.receiver_displacement")),
    ];
    for (what, line, code, field) in cases {
        let (mut s, mut peer) = (Session::new(settings(10), 0), RecordingPeer::default());
        reply(&mut s, &mut peer, HELLO);
        reply(&mut s, &mut peer, &observe_line(0, 0, None));
        reply(&mut s, &mut peer, &observe_line(0, 1, Some(vec![0.25])));
        let before = (peer.transitions.len(), peer.plans.len());
        let r = reply(&mut s, &mut peer, &line);
        assert_eq!(r["type"], "error", "{what}: {r}");
        assert_eq!(r["code"], code, "{what}: {r}");
        assert_eq!(r["field"].as_str(), field, "{what}: {r}");
        assert!(
            r["message"].as_str().is_some_and(|m| !m.is_empty()),
            "{what}"
        );
        assert_eq!(
            (peer.transitions.len(), peer.plans.len()),
            before,
            "{what}: a refused line reached the bus"
        );
        // The session is where it was: the right line is accepted.
        let ok = reply(
            &mut s,
            &mut peer,
            &observe_line(0, 2, Some(vec![-0.03, 0.08])),
        );
        assert_eq!(ok["type"], "ack", "{what}: then {ok}");
        assert_eq!(peer.transitions.len(), 2, "{what}");
    }
    // Before hello: only hello, and only this protocol.
    let (mut s, mut peer) = (Session::new(settings(10), 0), RecordingPeer::default());
    let r = reply(&mut s, &mut peer, &observe_line(0, 0, None));
    assert_eq!(
        (r["code"].as_str(), r["type"].as_str()),
        (Some("not_hello"), Some("error"))
    );
    let r = reply(
        &mut s,
        &mut peer,
        &HELLO.replace("\"protocol\":3", "\"protocol\":2"),
    );
    assert_eq!(
        (r["code"].as_str(), r["field"].as_str()),
        (Some("version"), Some("protocol"))
    );
    assert_eq!(reply(&mut s, &mut peer, HELLO)["type"], "welcome");
    assert!(peer.plans.is_empty() && peer.transitions.is_empty());
}

#[test]
fn a_robot_gone_mid_episode_keeps_the_completed_stages_and_the_next_connection_starts_afresh() {
    let (mut s, mut peer) = (Session::new(settings(10), 0), RecordingPeer::default());
    reply(&mut s, &mut peer, HELLO);
    whole_episode(&mut s, &mut peer, 0);
    reply(&mut s, &mut peer, &observe_line(1, 0, None));
    reply(&mut s, &mut peer, &observe_line(1, 1, Some(vec![0.25])));
    s.disconnect(&mut peer).unwrap();
    // Episode 1: its first stage is real data; the move it was in produced nothing.
    let ep1: Vec<usize> = peer
        .transitions
        .iter()
        .filter(|t| t.episode == 1)
        .map(|t| t.stage)
        .collect();
    assert_eq!(ep1, vec![0]);
    let r = &peer.records[1];
    assert_eq!((r.episode, r.aborted, r.poured), (1, true, 0.0));
    // A new connection says hello again and runs episode 2.
    let w = reply(&mut s, &mut peer, HELLO);
    assert_eq!(w["episode"], 2);
    let stale = reply(
        &mut s,
        &mut peer,
        &observe_line(1, 2, Some(vec![-0.03, 0.08])),
    );
    assert_eq!(stale["code"], "order");
    whole_episode(&mut s, &mut peer, 2);
    assert_eq!(peer.transitions.len(), 9);
    assert_eq!(peer.records.len(), 3);
}

#[test]
fn a_features_robot_sends_vectors_of_the_run_s_dims() {
    let (mut s, mut peer) = (Session::new(settings(10), 0), RecordingPeer::default());
    let hello = HELLO.replace("\"raw\"", "\"features\"");
    reply(&mut s, &mut peer, &hello);
    let r = reply(
        &mut s,
        &mut peer,
        r#"{"type":"observe","episode":0,"stage":0,"features":[0.2]}"#,
    );
    assert_eq!(
        (r["code"].as_str(), r["field"].as_str()),
        (Some("dims"), Some("features"))
    );
    let x0 = [0.2, -0.01, 0.5, 0.045, 0.07, 0.03, 0.004, 0.3, 0.1, 0.25];
    let r = reply(
        &mut s,
        &mut peer,
        &format!(r#"{{"type":"observe","episode":0,"stage":0,"features":{x0:?}}}"#),
    );
    assert_eq!(r["type"], "act");
    assert_eq!(peer.plans[0].2, x0);
    assert_eq!(peer.tasks[0].initial_state, x0);
}

/// The exchange in README.md ("Running on a robot"), replayed line by line: the
/// document shows what the code answers.
#[test]
fn the_readme_s_example_exchange_is_what_the_bridge_answers() {
    let readme =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../README.md")).unwrap();
    let start = readme
        .find("<!-- robot-exchange -->")
        .expect("README marks its exchange");
    let block = &readme[start..];
    let block = &block[block.find("```").unwrap() + 3..];
    let block = &block[block.find('\n').unwrap() + 1..block.find("\n```").unwrap()];
    let (mut s, mut peer) = (Session::new(settings(60), 0), RecordingPeer::default());
    let mut expected: Option<Value> = None;
    let mut pairs = 0;
    for line in block.lines() {
        if let Some(robot) = line.strip_prefix("robot> ") {
            assert!(expected.is_none(), "two robot lines in a row: {robot}");
            let (m, _) = s.handle_line(robot, &mut peer).unwrap();
            expected = Some(serde_json::from_str(&to_line(&m)).unwrap());
        } else if let Some(bridge) = line.strip_prefix("bridge> ") {
            let got = expected.take().expect("a bridge line answers a robot line");
            let want: Value = serde_json::from_str(bridge).unwrap();
            assert!(
                same(&got, &want),
                "README says the bridge answers\n{bridge}\nit answers\n{got}"
            );
            pairs += 1;
        }
    }
    assert!(
        pairs >= 8,
        "the README shows a whole episode ({pairs} exchanges)"
    );
    assert_eq!(peer.records.len(), 1);
}

/// Equal JSON, numbers to 1e-9 (the README rounds what the bridge prints in full).
fn same(a: &Value, b: &Value) -> bool {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            (x - y).abs() <= 1e-9 * (1.0 + x.abs())
        }
        (Value::Array(x), Value::Array(y)) => {
            x.len() == y.len() && x.iter().zip(y).all(|(a, b)| same(a, b))
        }
        (Value::Object(x), Value::Object(y)) => {
            x.len() == y.len() && x.iter().all(|(k, v)| y.get(k).is_some_and(|w| same(v, w)))
        }
        _ => a == b,
    }
}

// --- the TCP server -------------------------------------------------------------

fn connect(addr: std::net::SocketAddr) -> (BufReader<TcpStream>, TcpStream) {
    let s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    (BufReader::new(s.try_clone().unwrap()), s)
}

fn ask(r: &mut BufReader<TcpStream>, w: &mut TcpStream, line: &str) -> Value {
    w.write_all(format!("{line}\n").as_bytes()).unwrap();
    let mut got = String::new();
    r.read_line(&mut got).unwrap();
    serde_json::from_str(&got).unwrap_or_else(|e| panic!("{got:?}: {e}"))
}

#[test]
fn the_server_takes_one_robot_at_a_time_survives_bad_lines_and_resumes_after_a_drop() {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let server = std::thread::spawn(move || {
        let mut s = Session::new(settings(2), 0);
        let mut peer = RecordingPeer::default();
        serve(&listener, &mut s, &mut peer, Duration::from_millis(1500)).unwrap();
        peer
    });
    let (mut r, mut w) = connect(addr);
    assert_eq!(ask(&mut r, &mut w, HELLO)["type"], "welcome");
    // A second robot is turned away; the first stays connected.
    let (mut r2, _w2) = connect(addr);
    let mut busy = String::new();
    r2.read_line(&mut busy).unwrap();
    assert!(busy.contains("\"busy\""), "{busy}");
    let long = "x".repeat(tasklevel_episode::robot::MAX_LINE_BYTES + 100);
    assert_eq!(ask(&mut r, &mut w, &long)["code"], "line_too_long");
    assert_eq!(ask(&mut r, &mut w, "{not json")["code"], "not_json");
    assert_eq!(
        ask(&mut r, &mut w, &observe_line(0, 0, None))["type"],
        "act"
    );
    // The robot drops the connection in the middle of episode 0.
    drop((r, w));
    std::thread::sleep(Duration::from_millis(200));
    // A silent robot is timed out.
    let (mut r3, mut w3) = connect(addr);
    assert_eq!(ask(&mut r3, &mut w3, HELLO)["episode"], 1);
    let mut timeout = String::new();
    r3.read_line(&mut timeout).unwrap();
    assert!(timeout.contains("\"timeout\""), "{timeout}");
    // The next one runs episode 1, the run's last, and the server ends.
    let (mut r4, mut w4) = connect(addr);
    assert_eq!(ask(&mut r4, &mut w4, HELLO)["episode"], 1);
    assert_eq!(
        ask(&mut r4, &mut w4, &observe_line(1, 0, None))["type"],
        "act"
    );
    assert_eq!(
        ask(&mut r4, &mut w4, &observe_line(1, 1, Some(vec![0.25])))["type"],
        "act"
    );
    for stage in 2..5 {
        let executed = (stage == 2).then(|| vec![-0.03, 0.08]);
        assert_eq!(
            ask(&mut r4, &mut w4, &observe_line(1, stage, executed))["type"],
            "ack"
        );
    }
    let end = r#"{"type":"episode_end","episode":1,"poured":0.49,"spilled":0.004}"#;
    assert_eq!(ask(&mut r4, &mut w4, end)["type"], "episode_done");
    let peer = server.join().unwrap();
    assert_eq!(peer.records.len(), 2);
    assert!(peer.records[0].aborted && !peer.records[1].aborted);
    let per_episode: Vec<u64> = peer.transitions.iter().map(|t| t.episode).collect();
    assert_eq!(
        per_episode,
        vec![1, 1, 1, 1],
        "episode 0 ended before its first stage did"
    );
}

#[test]
fn a_bad_config_exits_2_before_the_bus() {
    use clap::Parser;
    let cli = crate::Cli::try_parse_from(["bridge", "--listen", "robot-arm", "-q"]).expect("parse");
    assert!(cli.common.quiet);
    let e = crate::main(cli).expect_err("not an address");
    assert!(format!("{e:#}").contains("robot-arm"), "{e:#}");
    assert_eq!(
        tasklevel_process::error_exit_code(&e),
        tasklevel_process::EXIT_BAD_USAGE
    );
}
