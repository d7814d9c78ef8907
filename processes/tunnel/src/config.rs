//! The tunnel's configuration: which services cross, in which direction, and where the
//! Zenoh peers are.

use serde::{Deserialize, Serialize};
use tasklevel_msgs::MAX_STAGES;
use tasklevel_process::ProcessConfig;

/// A bus service the tunnel can carry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Service {
    /// The simulators' transitions (lossless; the learner acks them).
    Transitions,
    /// The learner's acks (latest value).
    Acks,
    /// The episode summaries (lossless, replayed to late joiners).
    Episodes,
    /// The learner's model updates, one service per stage (latest value).
    Models,
    /// Plan requests and responses. Exported: this host's planner answers the other
    /// hosts' requests; imported: this host's requests go to the planner of another.
    Plans,
}

impl Service {
    /// Every service, in a fixed order.
    pub const ALL: [Service; 5] = [
        Service::Transitions,
        Service::Acks,
        Service::Episodes,
        Service::Models,
        Service::Plans,
    ];

    /// The name in configs and key expressions.
    pub fn name(self) -> &'static str {
        match self {
            Service::Transitions => "transitions",
            Service::Acks => "acks",
            Service::Episodes => "episodes",
            Service::Models => "models",
            Service::Plans => "plans",
        }
    }
}

impl std::fmt::Display for Service {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// What `tunnel --config` reads.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TunnelConfig {
    /// Name of the run on Zenoh: every key expression is `tasklevel/<run>/<service>`, so
    /// the hosts of one run must agree on it, and two runs on one network must not.
    pub run: String,
    /// Services whose local publisher (or, for plans, server) this host has: they go
    /// from the local bus to Zenoh.
    pub export: Vec<Service>,
    /// Services this host's processes consume from another host: they come from Zenoh
    /// onto the local bus.
    pub import: Vec<Service>,
    /// Zenoh endpoints to listen on, e.g. `tcp/0.0.0.0:7447`.
    pub listen: Vec<String>,
    /// Zenoh endpoints of other hosts to connect to, e.g. `tcp/10.0.0.2:7447` (retried
    /// until they answer, and again after a link drops).
    pub connect: Vec<String>,
    /// Number of stages whose model services are carried (`models`).
    pub stages: usize,
}

impl Default for TunnelConfig {
    fn default() -> Self {
        Self {
            run: "default".into(),
            export: Vec::new(),
            import: Vec::new(),
            listen: Vec::new(),
            connect: Vec::new(),
            stages: 4,
        }
    }
}

/// The characters a run name may have (one chunk of a key expression, no wildcards).
pub fn check_run_name(run: &str) -> Result<(), String> {
    if run.is_empty() || run.len() > 64 {
        return Err(format!("run: {run:?} must have 1 to 64 characters"));
    }
    if !run
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
    {
        return Err(format!(
            "run: {run:?} may have only ASCII letters, digits, '_', '-' and '.'"
        ));
    }
    Ok(())
}

/// A Zenoh TCP endpoint, `tcp/<host>:<port>` (the only transport this build has).
pub fn check_endpoint(key: &str, endpoint: &str) -> Result<(), String> {
    let bad = |why: &str| Err(format!("{key}: {endpoint:?} {why}"));
    if endpoint.contains(|c: char| c.is_whitespace() || c == '"' || c == '\\') {
        return bad("has spaces, quotes or backslashes");
    }
    let Some(address) = endpoint.strip_prefix("tcp/") else {
        return bad("is not a TCP endpoint (tcp/<host>:<port>; this build has TCP only)");
    };
    let Some((host, port)) = address.rsplit_once(':') else {
        return bad("has no port (tcp/<host>:<port>)");
    };
    if host.is_empty() {
        return bad("has no host");
    }
    if port.parse::<u16>().is_err() {
        return bad("has no valid port (0 to 65535)");
    }
    Ok(())
}

impl ProcessConfig for TunnelConfig {
    type Invalid = String;

    fn validate(&self) -> Result<(), String> {
        check_run_name(&self.run)?;
        if self.export.is_empty() && self.import.is_empty() {
            return Err("export, import: nothing to carry (name at least one service)".into());
        }
        for s in Service::ALL {
            let exported = self.export.iter().filter(|&&e| e == s).count();
            let imported = self.import.iter().filter(|&&i| i == s).count();
            if exported > 1 || imported > 1 {
                return Err(format!("{s} is named twice"));
            }
            if exported + imported > 1 {
                return Err(format!(
                    "{s} is both exported and imported: a service has its publisher (or its \
                     server) on one host"
                ));
            }
        }
        for e in &self.listen {
            check_endpoint("listen", e)?;
        }
        for e in &self.connect {
            check_endpoint("connect", e)?;
        }
        if self.listen.is_empty() && self.connect.is_empty() {
            return Err(
                "listen, connect: both empty (multicast discovery is off: name an endpoint)".into(),
            );
        }
        if !(1..=MAX_STAGES).contains(&self.stages) {
            return Err(format!(
                "stages: {} is not within 1..={MAX_STAGES}",
                self.stages
            ));
        }
        Ok(())
    }
}

/// The key expression of `what` (a service name, `models/<n>`, `…/state`) in `run`.
pub fn key(run: &str, what: &str) -> String {
    format!("tasklevel/{run}/{what}")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(text: &str) -> Result<TunnelConfig, String> {
        TunnelConfig::parse(text, "tunnel.toml").map_err(|e| e.to_string())
    }

    #[test]
    fn a_config_parses_and_prints_back() {
        let c = config(
            "run = \"pour-1\"\nexport = [\"transitions\", \"episodes\"]\nimport = [\"acks\", \
             \"plans\"]\nlisten = [\"tcp/0.0.0.0:7447\"]\n",
        )
        .expect("valid");
        assert_eq!(c.export, [Service::Transitions, Service::Episodes]);
        assert_eq!(c.import, [Service::Acks, Service::Plans]);
        assert_eq!(
            TunnelConfig::parse(&c.to_toml(), "printed").expect("reads back"),
            c
        );
    }

    #[test]
    fn bad_configs_are_refused_by_key() {
        let base = "import = [\"acks\"]\nconnect = [\"tcp/127.0.0.1:7447\"]\n";
        assert!(config(base).is_ok());
        for (text, says) in [
            ("export = [\"acks\"]\n", "both exported and imported"),
            (
                "export = [\"transitions\", \"transitions\"]\n",
                "named twice",
            ),
            ("run = \"a/b\"\n", "run:"),
            ("run = \"\"\n", "run:"),
            ("stages = 0\n", "stages"),
            ("listen = [\"udp/0.0.0.0:7447\"]\n", "not a TCP endpoint"),
            ("listen = [\"tcp/0.0.0.0\"]\n", "no port"),
            ("listen = [\"tcp/:7447\"]\n", "no host"),
            ("listen = [\"tcp/h:99999\"]\n", "valid port"),
            ("export = [\"telemetry\"]\n", "unknown variant"),
            ("peers = []\n", "unknown field"),
        ] {
            let e = config(&format!("{base}{text}")).expect_err(text);
            assert!(e.contains(says), "{text}: {e}");
        }
        let e = config("import = [\"acks\"]\n").expect_err("nowhere to go");
        assert!(e.contains("both empty"), "{e}");
        let e = config("listen = [\"tcp/0.0.0.0:7447\"]\n").expect_err("nothing to carry");
        assert!(e.contains("nothing to carry"), "{e}");
    }
}
