//! Box bounds of the planned actions and the frame the pouring point is given in.

use crate::chain::SubProcess;
use crate::error::TaskError;
use serde::{Deserialize, Serialize};

/// The frame of the pouring point `a1 = (x, z)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PourFrame {
    /// Relative to the receiver: x from the rim centre along the pouring direction
    /// (positive away from the source), z above the rim. The lip is put over the
    /// receiver whatever its position, so the receiver's position hardly matters.
    #[default]
    Receiver,
    /// The table frame: x from the source cup's start position along the pouring
    /// direction, z above the table; the lip's y follows the receiver's (the robot pours
    /// along x). Where the lip ends up relative to the receiver is the move model's to
    /// learn from the receiver's position in `x0`.
    Table,
}

impl PourFrame {
    /// Name as used in configs and the robot protocol.
    pub fn name(self) -> &'static str {
        match self {
            PourFrame::Receiver => "receiver",
            PourFrame::Table => "table",
        }
    }
}

/// Box bounds of the actions of all decision stages.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActionBounds {
    /// Grasp height ratio `a0` on the source cup (0 = lowest grasp, 1 = highest);
    /// default [0, 1].
    pub grasp: [f64; 2],
    /// Lip x, m, in the [`PourFrame`]: from the receiver centre (positive = away from
    /// the source) or from the source's start position; default [-0.15, 0.15] (the
    /// receiver frame's).
    pub pour_x: [f64; 2],
    /// Lip z, m, in the [`PourFrame`]: above the receiver rim or above the table;
    /// default [0.0, 0.16] (the receiver frame's).
    pub pour_z: [f64; 2],
    /// Shaking's amplitude along the cup's axis, m; default [0.002, 0.012].
    pub shake_amplitude: [f64; 2],
    /// Shaking's frequency, Hz; default [2, 8].
    pub shake_frequency: [f64; 2],
}

impl Default for ActionBounds {
    fn default() -> Self {
        Self {
            grasp: [0.0, 1.0],
            pour_x: [-0.15, 0.15],
            pour_z: [0.0, 0.16],
            shake_amplitude: [0.002, 0.012],
            shake_frequency: [2.0, 8.0],
        }
    }
}

impl ActionBounds {
    /// Checks that every pair is finite with lo < hi, the grasp range lies in [0, 1] and
    /// the shake's amplitude and frequency are positive.
    pub fn validate(&self) -> Result<(), TaskError> {
        for (name, [lo, hi]) in [
            ("grasp", self.grasp),
            ("pour_x", self.pour_x),
            ("pour_z", self.pour_z),
            ("shake_amplitude", self.shake_amplitude),
            ("shake_frequency", self.shake_frequency),
        ] {
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(TaskError::BadBounds {
                    name,
                    lo,
                    hi,
                    why: "must be finite with lo < hi",
                });
            }
        }
        if self.grasp[0] < 0.0 || self.grasp[1] > 1.0 {
            return Err(TaskError::BadBounds {
                name: "grasp",
                lo: self.grasp[0],
                hi: self.grasp[1],
                why: "must lie within [0, 1]",
            });
        }
        for (name, [lo, hi]) in [
            ("shake_amplitude", self.shake_amplitude),
            ("shake_frequency", self.shake_frequency),
        ] {
            if lo <= 0.0 {
                return Err(TaskError::BadBounds {
                    name,
                    lo,
                    hi,
                    why: "must be positive",
                });
            }
        }
        Ok(())
    }

    /// Lower and upper bound vectors of the action of `sub` (empty for no action).
    pub fn of(&self, sub: SubProcess) -> (Vec<f64>, Vec<f64>) {
        match sub {
            SubProcess::Grasp => (vec![self.grasp[0]], vec![self.grasp[1]]),
            SubProcess::MoveToPour => (
                vec![self.pour_x[0], self.pour_z[0]],
                vec![self.pour_x[1], self.pour_z[1]],
            ),
            SubProcess::Shake => (
                vec![self.shake_amplitude[0], self.shake_frequency[0]],
                vec![self.shake_amplitude[1], self.shake_frequency[1]],
            ),
            SubProcess::FlowControl | SubProcess::FlowToAmounts => (vec![], vec![]),
        }
    }

    /// Checks that `a` has the right length, is finite and lies in the bounds of `sub`.
    pub fn check(&self, sub: SubProcess, a: &[f64]) -> Result<(), TaskError> {
        let (lo, hi) = self.of(sub);
        if a.len() != lo.len() {
            return Err(TaskError::Dim {
                what: "action",
                expected: lo.len(),
                got: a.len(),
            });
        }
        for (i, ((&v, &l), &h)) in a.iter().zip(&lo).zip(&hi).enumerate() {
            if !v.is_finite() {
                return Err(TaskError::NonFinite("action"));
            }
            if v < l || v > h {
                return Err(TaskError::OutOfBounds {
                    stage: sub.index(),
                    index: i,
                    value: v,
                    lo: l,
                    hi: h,
                });
            }
        }
        Ok(())
    }

    /// Clamps `a` into the bounds of `sub` (non-finite values go to the box centre).
    pub fn clamp(&self, sub: SubProcess, a: &mut [f64]) {
        let (lo, hi) = self.of(sub);
        for ((v, &l), &h) in a.iter_mut().zip(&lo).zip(&hi) {
            *v = if v.is_finite() {
                v.clamp(l, h)
            } else {
                0.5 * (l + h)
            };
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn bounds_check_and_clamp() {
        let b = ActionBounds::default();
        assert_eq!(b.validate(), Ok(()));
        for bad in [
            ActionBounds {
                pour_x: [0.1, 0.1],
                ..ActionBounds::default()
            },
            ActionBounds {
                pour_z: [0.0, f64::INFINITY],
                ..ActionBounds::default()
            },
            ActionBounds {
                grasp: [-0.1, 1.0],
                ..ActionBounds::default()
            },
            ActionBounds {
                shake_amplitude: [0.0, 0.01],
                ..ActionBounds::default()
            },
            ActionBounds {
                shake_frequency: [5.0, 2.0],
                ..ActionBounds::default()
            },
        ] {
            assert!(
                matches!(bad.validate(), Err(TaskError::BadBounds { .. })),
                "{bad:?}"
            );
        }
        assert!(b.check(SubProcess::Grasp, &[0.5]).is_ok());
        assert!(b.check(SubProcess::Grasp, &[1.5]).is_err());
        assert!(b.check(SubProcess::MoveToPour, &[0.0]).is_err());
        assert!(b.check(SubProcess::FlowControl, &[]).is_ok());
        let mut a = [0.5, f64::NAN];
        b.clamp(SubProcess::MoveToPour, &mut a);
        assert_eq!(a, [0.15, 0.08]);
        let mut s = [1.0, f64::NAN];
        b.clamp(SubProcess::Shake, &mut s);
        assert_eq!(s, [0.012, 5.0]);
    }
}
