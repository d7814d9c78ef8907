//! Bounded fuzzing of every reader of outside bytes: the transition log, model
//! checkpoints, every bus payload's validator and the robot protocol's line parser. Each
//! target takes valid inputs, damages them at random (bit flips, overwritten, inserted,
//! deleted and repeated bytes, truncation; for checkpoints also with the checksum made to
//! fit again, so the damage reaches the decoder) and checks that the reader answers with
//! a value or an error, never a panic, and that what it accepts is usable.
//!
//! `TASKLEVEL_FUZZ_ITERS` sets the inputs per target (default 20 000, under a second in
//! all); `TASKLEVEL_FUZZ_SEED` the seed (default 1). A longer run:
//! `TASKLEVEL_FUZZ_ITERS=1000000 cargo test --release -p tasklevel-system-tests --test fuzz -- --nocapture`.

// Reading random bytes as a payload struct (all plain integers and floats) needs a raw
// read; nothing else here is unsafe.
#![allow(unsafe_code)]

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use tasklevel_learner::{Learner, LearnerConfig, ModelChoice, synthetic, transitions_log};
use tasklevel_models::AnyModel;
use tasklevel_msgs as msgs;
use tasklevel_msgs::Message;
use tasklevel_task::{ActionBounds, FeatureSet, chain_spec};

fn iters() -> usize {
    std::env::var("TASKLEVEL_FUZZ_ITERS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20_000)
}

fn rng(target: u64) -> StdRng {
    let seed: u64 = std::env::var("TASKLEVEL_FUZZ_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1);
    StdRng::seed_from_u64(seed.wrapping_mul(1000).wrapping_add(target))
}

/// One to four random damages of `input`.
fn mutate(rng: &mut StdRng, input: &[u8]) -> Vec<u8> {
    let mut b = input.to_vec();
    for _ in 0..rng.random_range(1..=4) {
        let at = if b.is_empty() {
            0
        } else {
            rng.random_range(0..b.len())
        };
        match rng.random_range(0..6) {
            0 if !b.is_empty() => b[at] ^= 1 << rng.random_range(0..8),
            1 if !b.is_empty() => b[at] = rng.random(),
            2 => {
                let n = rng.random_range(1..=16);
                let junk: Vec<u8> = (0..n).map(|_| rng.random()).collect();
                b.splice(at..at, junk);
            }
            3 if !b.is_empty() => {
                let end = (at + rng.random_range(1..=32)).min(b.len());
                b.drain(at..end);
            }
            4 if !b.is_empty() => {
                let end = (at + rng.random_range(1..=32)).min(b.len());
                let chunk = b[at..end].to_vec();
                b.splice(at..at, chunk);
            }
            _ => b.truncate(at),
        }
    }
    b
}

/// Damage that keeps the length (for fixed-size payloads).
fn mutate_in_place(rng: &mut StdRng, b: &mut [u8]) {
    for _ in 0..rng.random_range(1..=6) {
        let at = rng.random_range(0..b.len());
        if rng.random_bool(0.5) {
            b[at] ^= 1 << rng.random_range(0..8);
        } else {
            b[at] = rng.random();
        }
    }
}

/// Runs `check` on `input`; a panic fails the test with the input that caused it.
fn no_panic(target: &str, i: usize, input: &[u8], check: impl FnOnce()) {
    if catch_unwind(AssertUnwindSafe(check)).is_err() {
        let show: Vec<String> = input.iter().take(256).map(|b| format!("{b:02x}")).collect();
        panic!(
            "{target}: input {i} ({} bytes) made the reader panic; first bytes: {}",
            input.len(),
            show.join("")
        );
    }
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tl-fuzz-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

fn config(model: ModelChoice) -> LearnerConfig {
    LearnerConfig {
        model,
        hidden: Some(vec![4]),
        max_updates: Some(20),
        ..LearnerConfig::default()
    }
}

/// A run directory with 5 episodes stored (and trained on, with `train`).
fn learner_with_data(dir: &Path, model: ModelChoice, train: bool) -> Learner {
    let (mut l, _) = Learner::open(dir, config(model)).expect("open");
    let spec = chain_spec(FeatureSet::Compact, &ActionBounds::default());
    for seq in 0..20 {
        l.ingest(&synthetic::transition(&spec, 1, seq))
            .expect("ingest");
    }
    l.commit().expect("commit");
    while train && l.train_next().expect("train").is_some() {}
    l
}

#[test]
fn the_transition_log_reader_survives_damaged_logs() {
    let dir = scratch("log");
    drop(learner_with_data(&dir, ModelChoice::Lwr, false));
    let path = dir.join(transitions_log::LOG_FILE);
    let valid = std::fs::read(&path).expect("log bytes");
    let mut rng = rng(1);
    let (mut ok, mut refused) = (0, 0);
    for i in 0..iters() {
        let bad = mutate(&mut rng, &valid);
        no_panic("transition log", i, &bad, || {
            match transitions_log::parse(&bad, &path) {
                Ok(p) => {
                    ok += 1;
                    assert!(p.good_len as usize <= bad.len());
                    assert!(p.records.len() <= 20 + 2, "records out of nothing");
                    for r in &p.records {
                        assert!(r.state.len() <= msgs::MAX_STATE_DIM);
                        assert!(r.action.len() <= msgs::MAX_ACTION_DIM);
                        assert!(r.next_state.len() <= msgs::MAX_STATE_DIM);
                    }
                    // The good prefix alone reads back as the same records, with no tail.
                    let again =
                        transitions_log::parse(&bad[..p.good_len as usize], &path).expect("prefix");
                    assert_eq!(again.records, p.records);
                    assert!(again.tail.is_none());
                }
                Err(e) => {
                    refused += 1;
                    assert!(!e.to_string().is_empty());
                }
            }
        });
    }
    println!(
        "transition log: {} inputs, {ok} read (a good prefix), {refused} refused",
        iters()
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Makes the model file's header fit its (damaged) payload again: payload length and
/// checksum (bytes 20..28 and 28..32 of the 32-byte header).
fn reseal(b: &mut [u8]) {
    const HEADER: usize = 32;
    if b.len() < HEADER {
        return;
    }
    let len = (b.len() - HEADER) as u64;
    b[20..28].copy_from_slice(&len.to_le_bytes());
    let mut h = crc32fast::Hasher::new();
    h.update(&b[..28]);
    h.update(&b[HEADER..]);
    let crc = h.finalize();
    b[28..32].copy_from_slice(&crc.to_le_bytes());
}

#[test]
fn the_checkpoint_reader_survives_damaged_models() {
    let mut rng = rng(2);
    for model in [ModelChoice::Nn, ModelChoice::Lwr] {
        let dir = scratch(&format!("ckpt-{model:?}"));
        let l = learner_with_data(&dir, model, true);
        let valid: Vec<Vec<u8>> = (0..4)
            .map(|n| l.model(n).expect("model").to_bytes().expect("bytes"))
            .collect();
        drop(l);
        let (mut ok, mut refused, mut decoded_ok) = (0, 0, 0);
        for i in 0..iters() {
            let source = &valid[i % valid.len()];
            let mut bad = mutate(&mut rng, source);
            let resealed = rng.random_bool(0.5);
            if resealed {
                reseal(&mut bad);
            }
            no_panic("checkpoint", i, &bad, || match AnyModel::from_bytes(&bad) {
                Ok(m) => {
                    ok += 1;
                    // What is accepted must be usable: a prediction is a value or an
                    // error, never a panic.
                    let m = m.as_model();
                    let x = vec![0.1; m.input_dim()];
                    if m.predict_one(&x, None).is_ok() {
                        decoded_ok += 1;
                    }
                }
                Err(e) => {
                    refused += 1;
                    assert!(!e.to_string().is_empty());
                }
            });
        }
        println!(
            "checkpoints ({model:?}): {} inputs, {ok} accepted ({decoded_ok} predicted), {refused} refused",
            iters()
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}

/// Reads a payload struct from raw bytes.
fn from_bytes<T: Copy>(b: &[u8]) -> T {
    assert_eq!(b.len(), std::mem::size_of::<T>());
    // SAFETY: the payloads are `repr(C)` structs of integers, floats and arrays of them,
    // for which every bit pattern is a valid value; the read is unaligned-safe.
    unsafe { std::ptr::read_unaligned(b.as_ptr().cast::<T>()) }
}

fn to_bytes<T: Copy>(v: &T) -> Vec<u8> {
    let mut b = vec![0u8; std::mem::size_of::<T>()];
    // SAFETY: as above; `b` has exactly the struct's size.
    unsafe { std::ptr::write_unaligned(b.as_mut_ptr().cast::<T>(), *v) };
    b
}

/// Fuzzes the validator of `T` from a valid message; `usable` must hold for whatever
/// the validator accepts.
fn fuzz_payload<T: Message + Copy>(
    rng: &mut StdRng,
    valid: T,
    usable: impl Fn(&T),
) -> (usize, usize) {
    valid.validate().expect("the seed message is valid");
    let base = to_bytes(&valid);
    let mut accepted = 0;
    for i in 0..iters() {
        let mut b = base.clone();
        if i % 10 == 0 {
            b.iter_mut().for_each(|x| *x = rng.random());
        } else {
            mutate_in_place(rng, &mut b);
        }
        let msg: T = from_bytes(&b);
        no_panic(T::NAME, i, &b, || {
            if msg.validate().is_ok() {
                accepted += 1;
                usable(&msg);
            }
        });
    }
    (accepted, iters())
}

fn finite(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

#[test]
fn every_payload_validator_survives_damaged_payloads() {
    let mut rng = rng(3);
    let spec = chain_spec(FeatureSet::Compact, &ActionBounds::default());
    let mut report = Vec::new();
    let t = synthetic::transition(&spec, 1, 5);
    report.push((
        "Transition",
        fuzz_payload(&mut rng, t, |m: &msgs::Transition| {
            assert!(finite(m.state.as_slice()) && finite(m.next_state.as_slice()));
            assert!(finite(m.action.as_slice()));
        }),
    ));
    let req = msgs::PlanRequest {
        header: msgs::Header::new(1, 3, 2, 0, 0.0),
        state: msgs::StateVec::from_slice(&[0.2, -0.1]).expect("state"),
        num_stages: 4,
        reward_params: msgs::FixedVec::from_slice(&[0.5]).expect("params"),
        deadline_ms: 1000,
        ..Default::default()
    };
    report.push((
        "PlanRequest",
        fuzz_payload(&mut rng, req, |m: &msgs::PlanRequest| {
            assert!(finite(m.state.as_slice()) && finite(m.reward_params.as_slice()));
        }),
    ));
    let resp = msgs::PlanResponse {
        header: msgs::Header::new(1, 3, 2, 0, 0.0),
        ..Default::default()
    };
    report.push((
        "PlanResponse",
        fuzz_payload(&mut rng, resp, |m: &msgs::PlanResponse| {
            for a in &m.actions {
                assert!(finite(a.as_slice()));
            }
        }),
    ));
    report.push((
        "EpisodeSummary",
        fuzz_payload(
            &mut rng,
            msgs::EpisodeSummary {
                header: msgs::Header::new(1, 0, 4, 0, 3.0),
                reward_params: msgs::FixedVec::from_slice(&[0.5]).expect("params"),
                ..Default::default()
            },
            |m: &msgs::EpisodeSummary| {
                for a in &m.actions {
                    assert!(finite(a.as_slice()));
                }
            },
        ),
    ));
    report.push((
        "Ack",
        fuzz_payload(&mut rng, msgs::Ack::default(), |m: &msgs::Ack| {
            let _ = m.for_source(1).map(|s| s.rejected_reason());
        }),
    ));
    report.push((
        "ModelUpdate",
        fuzz_payload(
            &mut rng,
            msgs::ModelUpdate {
                header: msgs::Header::new(1, 0, 0, 2, 0.0),
                kind: msgs::MODEL_KIND_NN,
                ..Default::default()
            },
            |_: &msgs::ModelUpdate| {},
        ),
    ));
    report.push((
        "StageState",
        fuzz_payload(
            &mut rng,
            msgs::StageState::default(),
            |m: &msgs::StageState| {
                let _ = m.state.as_slice();
            },
        ),
    ));
    for (name, (accepted, tried)) in report {
        println!("{name}: {tried} inputs, {accepted} accepted");
    }
}

#[test]
fn the_robot_line_parser_survives_damaged_lines() {
    let valid = [
        r#"{"type":"hello","protocol":3,"robot":"lab arm","observations":"raw","strategies":["tip","shake"]}"#,
        r#"{"type":"observe","episode":0,"stage":0,"time":0.0,"raw":{"receiver_center":[0.21,-0.02,0.07]}}"#,
        r#"{"type":"observe","episode":0,"stage":1,"time":2.1,"executed":[0.25],"raw":{"grasp_height":0.27}}"#,
        r#"{"type":"observe","episode":0,"stage":3,"time":7.5,"raw":{"flow":{"left_source":0.52,"center":[-0.012,0.001],"spread":0.006}}}"#,
    ];
    let mut rng = rng(4);
    let (mut ok, mut refused) = (0, 0);
    for i in 0..iters() {
        let bad = mutate(&mut rng, valid[i % valid.len()].as_bytes());
        let line = String::from_utf8_lossy(&bad).into_owned();
        no_panic(
            "robot line",
            i,
            &bad,
            || match tasklevel_episode::robot::parse_robot_line(&line) {
                Ok(_) => ok += 1,
                Err(_) => refused += 1,
            },
        );
    }
    println!(
        "robot lines: {} inputs, {ok} parsed, {refused} refused",
        iters()
    );
}
