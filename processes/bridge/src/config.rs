//! The bridge's configuration: a TOML file (`deny_unknown_fields`, every key with a
//! default). The launcher fills `seed`, `episodes`, `feature_set`, `target`, `reward`,
//! `bounds` and `strategies` from its `[run]` table; `bridge --print-config` shows every key.

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::net::SocketAddr;
use tasklevel_process::ProcessConfig;
use tasklevel_task::{ActionBounds, FeatureSet, RewardWeights, Strategy};

/// Every key of the bridge's config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BridgeConfig {
    /// Run seed (mixed into the plan requests' seeds, as the simulator does).
    pub seed: u64,
    /// Episodes to run; the bridge exits when they are done (0 = forever).
    pub episodes: u64,
    /// Feature set of the states: "compact", "compact_collision" or "redundant".
    pub feature_set: FeatureSet,
    /// Target poured fraction of the reward.
    pub target: f64,
    /// Weights of the reward (`[reward]`: `target_weight` 100, `spill_weight` 1).
    pub reward: RewardWeights,
    /// Action bounds the robot's executed actions are checked against.
    pub bounds: ActionBounds,
    /// The run's flow-control strategies ("tip", "shake"); a robot pours by those of
    /// them its `hello` lists. Default ["tip"].
    pub strategies: Vec<Strategy>,
    /// Address to listen on for the robot (default loopback only; any other address is
    /// reachable from the network, and the bridge warns).
    pub listen: String,
    /// Seconds a connected robot may stay silent before the bridge closes the
    /// connection (an episode in progress is marked aborted).
    pub robot_timeout_s: f64,
    /// Seconds to wait for one plan from the planner.
    pub plan_timeout_s: f64,
    /// Source id of the bridge's messages on the bus.
    pub source: u32,
}

impl Default for BridgeConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            episodes: 60,
            feature_set: FeatureSet::Compact,
            target: tasklevel_task::DEFAULT_TARGET,
            reward: RewardWeights::default(),
            bounds: ActionBounds::default(),
            strategies: vec![Strategy::Tip],
            listen: "127.0.0.1:7600".into(),
            robot_timeout_s: 300.0,
            plan_timeout_s: 180.0,
            source: 1,
        }
    }
}

impl ProcessConfig for BridgeConfig {
    type Invalid = anyhow::Error;

    /// Checks every value.
    fn validate(&self) -> Result<()> {
        if !(self.target.is_finite()
            && (tasklevel_task::reward::MIN_TARGET..=1.0).contains(&self.target))
        {
            bail!("target {} is not a fraction in [0.05, 1]", self.target);
        }
        self.reward.validate().map_err(anyhow::Error::msg)?;
        self.bounds.validate()?;
        if self.strategies.is_empty() {
            bail!("strategies = [] (at least one of \"tip\", \"shake\")");
        }
        self.listen_addr()?;
        for (name, v) in [
            ("robot_timeout_s", self.robot_timeout_s),
            ("plan_timeout_s", self.plan_timeout_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                bail!("{name} must be a positive number of seconds, got {v}");
            }
        }
        Ok(())
    }
}

impl BridgeConfig {
    /// `listen` as a socket address.
    pub fn listen_addr(&self) -> Result<SocketAddr> {
        self.listen.parse().with_context(|| {
            format!(
                "listen {:?} is not an address such as 127.0.0.1:7600",
                self.listen
            )
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_hardware_launch_file_s_bridge_table_is_valid() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../launch/hardware.toml");
        let file: toml::Table = toml::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        let bridge = file["bridge"].as_table().unwrap().to_string();
        let c = BridgeConfig::parse(&bridge, path).unwrap();
        assert!(c.listen_addr().unwrap().ip().is_loopback());
        let run = file["run"].as_table().unwrap();
        assert!(
            run["processes"]
                .as_array()
                .unwrap()
                .iter()
                .any(|p| p.as_str() == Some("bridge"))
        );
    }

    #[test]
    fn defaults_round_trip_and_bad_values_are_named() {
        let d = BridgeConfig::default();
        assert_eq!(
            BridgeConfig::parse(&d.to_toml(), "defaults").unwrap_or_default(),
            d
        );
        for (text, named) in [
            ("listn = \"x\"", "listn"),
            ("listen = \"robot\"", "listen"),
            ("target = 1.5", "target"),
            ("robot_timeout_s = 0.0", "robot_timeout_s"),
            ("feature_set = \"tiny\"", "tiny"),
        ] {
            let e = BridgeConfig::parse(text, "t").expect_err(text);
            assert!(format!("{e:#}").contains(named), "{text}: {e:#}");
        }
    }
}
