//! The flow-control strategies: tipping the cup, or holding it at a fixed tilt and
//! shaking it along its axis. Both produce the same flow state `x3`, so one
//! flow-to-amounts model serves both.

use serde::{Deserialize, Serialize};

/// How flow control gets the material out of the source cup.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Strategy {
    /// Tip about the lip until the flow starts, hold while it flows, tip further when it
    /// stops (no action: the schedule is the controller's).
    #[default]
    Tip,
    /// Tilt to a fixed angle and shake along the cup's axis; the actions are the
    /// shake's amplitude (m) and frequency (Hz).
    Shake,
}

impl Strategy {
    /// Both strategies, tipping first.
    pub const ALL: [Strategy; 2] = [Strategy::Tip, Strategy::Shake];

    /// Name as used in configs, CSV files and the robot protocol (`tip`, `shake`).
    pub fn name(self) -> &'static str {
        match self {
            Strategy::Tip => "tip",
            Strategy::Shake => "shake",
        }
    }

    /// The strategy of a name ([`Strategy::name`]).
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.name() == name)
    }

    /// The strategy's number: its place in [`Strategy::ALL`] (the bus messages' and
    /// bit sets' number of it).
    pub fn index(self) -> usize {
        self as usize
    }

    /// The strategy of a number ([`Strategy::index`]).
    pub fn from_index(index: usize) -> Option<Self> {
        Self::ALL.get(index).copied()
    }

    /// `strategies` as a bit set, bit [`Strategy::index`] per strategy (the bus's
    /// `PlanRequest::strategies`).
    pub fn mask(strategies: &[Strategy]) -> u8 {
        strategies.iter().fold(0, |m, s| m | 1 << s.index())
    }

    /// Names of the strategy's flow-control actions, in order.
    pub fn action_names(self) -> &'static [&'static str] {
        match self {
            Strategy::Tip => &[],
            Strategy::Shake => &["shake_amplitude", "shake_frequency"],
        }
    }
}

impl std::fmt::Display for Strategy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_match_serde() {
        for s in Strategy::ALL {
            assert_eq!(Strategy::from_name(s.name()), Some(s));
            assert_eq!(
                serde_json::to_value(s).ok(),
                Some(serde_json::Value::String(s.name().into()))
            );
        }
        assert_eq!(Strategy::from_name("pour"), None);
        for (i, s) in Strategy::ALL.into_iter().enumerate() {
            assert_eq!((s.index(), Strategy::from_index(i)), (i, Some(s)));
        }
        assert_eq!(Strategy::from_index(2), None);
        assert_eq!(Strategy::mask(&Strategy::ALL), 0b11);
        assert_eq!(Strategy::mask(&[Strategy::Shake]), 0b10);
        assert_eq!(Strategy::Tip.action_names().len(), 0);
        assert_eq!(Strategy::Shake.action_names().len(), 2);
    }
}
