//! The planner as a process: with no model yet it answers with an exploratory plan in
//! bounds; a request that does not fit the task is flagged, and the planner goes on.

use anyhow::Result;
use std::time::Duration;
use tasklevel_bus::{Bus, WaitMode};
use tasklevel_msgs::{
    FixedVec, Header, PLAN_RESP_EXPLORATORY, PLAN_RESP_INVALID_REQUEST, PlanRequest, StateVec,
};
use tasklevel_system_tests::Harness;

#[test]
fn planner_without_models_answers_with_an_exploratory_plan() -> Result<()> {
    let h = Harness::new("planner", Duration::from_secs(60))?;
    let config = h.dir.join("planner.toml");
    std::fs::write(&config, "lock_step = false\n")?;
    let mut planner = h.spawn("planner", &["--config", &config.to_string_lossy()])?;
    let bus = Bus::open(&h.prefix, "test-client")?;
    let mut client = bus.plan_client(9)?;
    let req = PlanRequest {
        header: Header::new(0, 0, 0, 0, 0.0),
        state: StateVec::from_slice(&[0.25; 10]).unwrap_or_default(),
        num_stages: 4,
        reward_params: FixedVec::from_slice(&[0.5]).unwrap_or_default(),
        deadline_ms: 5000,
        seed: 11,
        ..Default::default()
    };
    let resp = client.request(&bus, req, Duration::from_secs(20), WaitMode::Blocking)?;
    assert_ne!(resp.flags & PLAN_RESP_EXPLORATORY, 0, "{resp:?}");
    assert_eq!(resp.exploratory_stages, 0b11);
    assert_eq!(resp.model_versions[..4], [0, 0, 0, 0]);
    let bounds = tasklevel_task::ActionBounds::default();
    bounds.check(
        tasklevel_task::SubProcess::Grasp,
        resp.actions[0].as_slice(),
    )?;
    bounds.check(
        tasklevel_task::SubProcess::MoveToPour,
        resp.actions[1].as_slice(),
    )?;

    // A stage-1 request with a stage-0 sized state does not fit: flagged, no actions.
    let bad = PlanRequest {
        header: Header::new(0, 0, 0, 1, 0.0),
        ..req
    };
    let resp = client.request(&bus, bad, Duration::from_secs(20), WaitMode::Blocking)?;
    assert_ne!(resp.flags & PLAN_RESP_INVALID_REQUEST, 0, "{resp:?}");
    assert!(resp.actions[1].as_slice().is_empty());

    // And it still serves.
    let again = client.request(&bus, req, Duration::from_secs(20), WaitMode::Blocking)?;
    assert_ne!(again.flags & PLAN_RESP_EXPLORATORY, 0);
    planner.terminate()?;
    let status = planner.wait_exit(Duration::from_secs(10))?;
    assert!(
        status.success(),
        "planner did not stop cleanly on SIGTERM:\n{}",
        planner.output()
    );
    Ok(())
}
