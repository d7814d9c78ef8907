//! Multi-host runs: a launch file's `[hosts.<name>]` tables say which processes run on
//! which machine; each machine's launcher (`launcher FILE --host NAME`) starts its part
//! and a tunnel that carries the services its processes share with the other hosts.
//!
//! ```toml
//! [hosts.robot]                       # the simulator (or bridge) here
//! processes = ["simulator"]
//! listen = ["tcp/0.0.0.0:7447"]       # Zenoh endpoints of this host's tunnel
//! [hosts.trainer]
//! processes = ["learner", "planner"]
//! connect = ["tcp/robot.local:7447"]  # the other hosts' endpoints it dials
//! ```

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use tasklevel_tunnel::{Service, TunnelConfig};

/// One `[hosts.<name>]` table.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HostSettings {
    /// The processes of `[run] processes` this host runs (every one on exactly one host;
    /// `simulator` means every simulator of `[run] simulators`).
    pub processes: Vec<String>,
    /// Zenoh endpoints the host's tunnel listens on (`tcp/<address>:<port>`).
    pub listen: Vec<String>,
    /// Zenoh endpoints of other hosts its tunnel connects to.
    pub connect: Vec<String>,
}

fn is_source(kind: &str) -> bool {
    kind == "simulator" || kind == "bridge"
}

/// Checks the hosts against `processes` (the run's): at least two hosts, each process on
/// exactly one, each host with something to run and somewhere to reach the others.
pub fn validate(
    origin: &str,
    hosts: &BTreeMap<String, HostSettings>,
    processes: &[String],
) -> Result<()> {
    if hosts.is_empty() {
        return Ok(());
    }
    if hosts.len() < 2 {
        bail!("{origin}: [hosts] names one host; a one-host run needs no [hosts]");
    }
    let mut placed: BTreeMap<&str, &str> = BTreeMap::new();
    for (host, h) in hosts {
        if !crate::config::is_plain_name(host) {
            bail!("{origin}: [hosts.{host}]: a host name is letters, digits, '-', '_' or '.'");
        }
        if h.processes.is_empty() {
            bail!("{origin}: [hosts.{host}] processes is empty");
        }
        for p in &h.processes {
            if !processes.contains(p) {
                bail!(
                    "{origin}: [hosts.{host}] processes names {p:?}, which [run] processes \
                     does not start"
                );
            }
            if let Some(other) = placed.insert(p, host) {
                bail!("{origin}: {p:?} is on two hosts, {other} and {host}");
            }
        }
        for (key, endpoints) in [("listen", &h.listen), ("connect", &h.connect)] {
            for e in endpoints {
                tasklevel_tunnel::config::check_endpoint(key, e)
                    .map_err(|why| anyhow::anyhow!("{origin}: [hosts.{host}] {why}"))?;
            }
        }
        if h.listen.is_empty() && h.connect.is_empty() {
            bail!(
                "{origin}: [hosts.{host}] has neither listen nor connect: its tunnel could \
                 reach no other host"
            );
        }
    }
    if let Some(p) = processes.iter().find(|p| !placed.contains_key(p.as_str())) {
        bail!("{origin}: {p:?} of [run] processes is on no host of [hosts]");
    }
    Ok(())
}

/// The tunnel config of `host`: the services its processes share with the others, in
/// the direction their publishers (or servers) decide.
pub fn tunnel_config(
    hosts: &BTreeMap<String, HostSettings>,
    host: &str,
    run_key: &str,
    stages: usize,
) -> TunnelConfig {
    let kinds = |pick: &dyn Fn(&str) -> bool| -> BTreeSet<String> {
        hosts
            .iter()
            .filter(|(name, _)| pick(name))
            .flat_map(|(_, h)| h.processes.iter().cloned())
            .collect()
    };
    let local = kinds(&|name| name == host);
    let remote = kinds(&|name| name != host);
    let here = |k: &str| local.contains(k);
    let there = |k: &str| remote.contains(k);
    let source_here = local.iter().any(|k| is_source(k));
    let source_there = remote.iter().any(|k| is_source(k));
    let mut export = Vec::new();
    let mut import = Vec::new();
    let mut route = |service, out: bool, inward: bool| {
        if out {
            export.push(service);
        } else if inward {
            import.push(service);
        }
    };
    route(
        Service::Transitions,
        source_here && there("learner"),
        here("learner") && source_there,
    );
    route(
        Service::Acks,
        here("learner") && source_there,
        source_here && there("learner"),
    );
    // Every host without the episode source has a launcher that watches the summaries.
    route(Service::Episodes, source_here, source_there);
    route(
        Service::Models,
        here("learner") && there("planner"),
        here("planner") && there("learner"),
    );
    route(
        Service::Plans,
        here("planner") && source_there,
        source_here && there("planner"),
    );
    let h = &hosts[host];
    TunnelConfig {
        run: run_key.to_string(),
        export,
        import,
        listen: h.listen.clone(),
        connect: h.connect.clone(),
        stages,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn two_hosts() -> BTreeMap<String, HostSettings> {
        BTreeMap::from([
            (
                "robot".to_string(),
                HostSettings {
                    processes: vec!["simulator".into()],
                    listen: vec!["tcp/0.0.0.0:7447".into()],
                    connect: vec![],
                },
            ),
            (
                "trainer".to_string(),
                HostSettings {
                    processes: vec!["learner".into(), "planner".into()],
                    listen: vec![],
                    connect: vec!["tcp/127.0.0.1:7447".into()],
                },
            ),
        ])
    }

    #[test]
    fn each_host_exports_what_it_publishes_and_imports_what_it_consumes() {
        use Service::*;
        let hosts = two_hosts();
        let robot = tunnel_config(&hosts, "robot", "r", 4);
        assert_eq!(robot.export, [Transitions, Episodes]);
        assert_eq!(robot.import, [Acks, Plans]);
        assert_eq!(robot.listen, ["tcp/0.0.0.0:7447"]);
        let trainer = tunnel_config(&hosts, "trainer", "r", 4);
        assert_eq!(trainer.export, [Acks, Plans]);
        assert_eq!(trainer.import, [Transitions, Episodes]);
        // Learner and planner apart: the models cross too.
        let mut three = hosts.clone();
        three.get_mut("trainer").expect("host").processes = vec!["learner".into()];
        three.insert(
            "planning".into(),
            HostSettings {
                processes: vec!["planner".into()],
                listen: vec![],
                connect: vec!["tcp/127.0.0.1:7447".into()],
            },
        );
        let learner = tunnel_config(&three, "trainer", "r", 4);
        assert_eq!(
            (learner.export, learner.import),
            (vec![Acks, Models], vec![Transitions, Episodes])
        );
        let planner = tunnel_config(&three, "planning", "r", 4);
        assert_eq!(
            (planner.export, planner.import),
            (vec![Plans], vec![Episodes, Models])
        );
        for host in ["robot", "trainer", "planning"] {
            use tasklevel_process::ProcessConfig;
            tunnel_config(&three, host, "r", 4).validate().expect(host);
        }
    }

    #[test]
    fn hosts_must_place_every_process_once() {
        let processes: Vec<String> = ["learner", "planner", "simulator"].map(String::from).into();
        let hosts = two_hosts();
        validate("f", &hosts, &processes).expect("valid");
        let mut twice = hosts.clone();
        twice
            .get_mut("robot")
            .expect("host")
            .processes
            .push("learner".into());
        let e = validate("f", &twice, &processes)
            .expect_err("twice")
            .to_string();
        assert!(e.contains("on two hosts"), "{e}");
        let mut missing = hosts.clone();
        missing.get_mut("trainer").expect("host").processes = vec!["learner".into()];
        let e = validate("f", &missing, &processes)
            .expect_err("missing")
            .to_string();
        assert!(
            e.contains("\"planner\" of [run] processes is on no host"),
            "{e}"
        );
        let mut stranger = hosts.clone();
        stranger
            .get_mut("trainer")
            .expect("host")
            .processes
            .push("bridge".into());
        let e = validate("f", &stranger, &processes)
            .expect_err("not started")
            .to_string();
        assert!(e.contains("does not start"), "{e}");
        let mut mute = hosts.clone();
        mute.get_mut("trainer").expect("host").connect.clear();
        let e = validate("f", &mute, &processes)
            .expect_err("mute")
            .to_string();
        assert!(e.contains("neither listen nor connect"), "{e}");
        let mut bad = hosts.clone();
        bad.get_mut("trainer").expect("host").connect = vec!["udp/1.2.3.4:1".into()];
        let e = validate("f", &bad, &processes)
            .expect_err("udp")
            .to_string();
        assert!(e.contains("[hosts.trainer] connect"), "{e}");
        let one = BTreeMap::from([("robot".to_string(), hosts["robot"].clone())]);
        let e = validate("f", &one, &processes)
            .expect_err("one host")
            .to_string();
        assert!(e.contains("one host"), "{e}");
    }
}
