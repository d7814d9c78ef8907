//! `tasklevel_planner::run` called in-process on a bus of its own: with no models it
//! answers every request with an exploratory plan in bounds, echoes the request's episode
//! and stage, and returns after the number of answers it was asked for.

use std::time::Duration;
use tasklevel_bus::{Bus, WaitMode};
use tasklevel_msgs::{FixedVec, Header, PLAN_RESP_EXPLORATORY, PlanRequest, StateVec};
use tasklevel_planner::config::PlannerConfig;
use tasklevel_task::{ActionBounds, SubProcess};

struct BusFiles(String);

impl Drop for BusFiles {
    fn drop(&mut self) {
        let _ = tasklevel_bus::remove_bus_files(&self.0);
    }
}

#[test]
fn run_answers_each_request_once_and_returns_after_max_requests() {
    let prefix = tasklevel_bus::unique_prefix("tlpn");
    let _cleanup = BusFiles(prefix.clone());
    let config = PlannerConfig {
        lock_step: false,
        ..PlannerConfig::default()
    };
    let planner_bus = Bus::open(&prefix, "planner").expect("planner joins the bus");
    let planner =
        std::thread::spawn(move || tasklevel_planner::run(config, &planner_bus, None, Some(3)));

    let bus = Bus::open(&prefix, "client").expect("client joins the bus");
    let mut client = bus.plan_client(4).expect("plan client");
    let bounds = ActionBounds::default();
    for episode in 0..3 {
        let req = PlanRequest {
            header: Header::new(4, episode, episode, 0, 0.0),
            state: StateVec::from_slice(&[0.25; 10]).unwrap_or_default(),
            num_stages: 4,
            reward_params: FixedVec::from_slice(&[0.5]).unwrap_or_default(),
            deadline_ms: 5000,
            seed: 100 + episode as u32,
            ..Default::default()
        };
        let resp = client
            .request(&bus, req, Duration::from_secs(30), WaitMode::Blocking)
            .expect("an answer");
        assert_eq!(
            (resp.header.episode, resp.header.stage),
            (episode, 0),
            "{resp:?}"
        );
        assert_ne!(resp.flags & PLAN_RESP_EXPLORATORY, 0, "{resp:?}");
        bounds
            .check(SubProcess::Grasp, resp.actions[0].as_slice())
            .expect("grasp in bounds");
        bounds
            .check(SubProcess::MoveToPour, resp.actions[1].as_slice())
            .expect("pouring point in bounds");
    }
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while !planner.is_finished() {
        assert!(
            std::time::Instant::now() < deadline,
            "run did not return after its 3 answers"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let result = planner.join().expect("planner thread");
    assert!(result.is_ok(), "run returns Ok after 3 answers: {result:?}");
}
