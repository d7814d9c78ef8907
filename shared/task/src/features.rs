//! Stage states as feature vectors: the feature sets, the one layout table per stage
//! state, the raw observation a simulator or robot fills, and which components a
//! sub-process carries through unchanged.

use crate::chain::SubProcess;
use crate::context::{Context, ContextField};
use crate::error::TaskError;
use crate::{NUM_STATES, SPILL_SCALE};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Which state features describe the stage states.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FeatureSet {
    /// The paper's states with the episode's context: x0 receiver position and context
    /// (10), x1 and grasp height (11), x2 receiver displacement, lip (x, z), grasp
    /// height and context (13), x3 where the flow crossed the rim plane (centre x, y and
    /// spread) with the target, the receiver's mouth and height and the grains'
    /// restitution (7), x4 amounts (2; see the crate docs for their scale). x2 has the
    /// grasp height where the paper had a collision magnitude, x3 no amount that left
    /// the source (see the crate docs).
    #[default]
    Compact,
    /// The compact states with the collision magnitude in x2, as the paper has it:
    /// (10, 11, 14, 7, 2).
    CompactCollision,
    /// Receiver as four rim corners: (20, 21, 24, 7, 2).
    Redundant,
}

impl FeatureSet {
    /// Every feature set.
    pub const ALL: [FeatureSet; 3] = [
        FeatureSet::Compact,
        FeatureSet::CompactCollision,
        FeatureSet::Redundant,
    ];

    /// Dimension of each stage state `x0..x4`.
    pub fn dims(self) -> [usize; NUM_STATES] {
        let mut d = [0; NUM_STATES];
        for (n, slot) in d.iter_mut().enumerate() {
            *slot = self.layout(n).map_or(0, |l| l.len());
        }
        d
    }

    /// Name as used in configs.
    pub fn name(self) -> &'static str {
        match self {
            FeatureSet::Compact => "compact",
            FeatureSet::CompactCollision => "compact_collision",
            FeatureSet::Redundant => "redundant",
        }
    }

    /// Names of the components of stage state `stage`.
    pub fn feature_names(self, stage: usize) -> Result<Vec<String>, TaskError> {
        Ok(self.layout(stage)?.into_iter().map(Feature::name).collect())
    }

    /// The raw observation fields (as [`RawObservation`] and the robot protocol name
    /// them) that the features of stage `stage` read, in the order they first appear.
    pub fn raw_fields(self, stage: usize) -> Result<Vec<&'static str>, TaskError> {
        let mut v: Vec<&'static str> = Vec::new();
        for f in self.layout(stage)? {
            for r in f.raw_fields() {
                if !v.contains(r) {
                    v.push(r);
                }
            }
        }
        Ok(v)
    }

    /// For the sub-process from state `stage` to `stage + 1`: the components of
    /// `x_{stage+1}` that are copies of components of `x_stage` (as (output index, input
    /// index) pairs), because the sub-process cannot change them — the context always,
    /// the receiver's position while grasping, the grasp height while moving. A model
    /// of the sub-process learns only the other components ([`learned`](Self::learned)).
    pub fn carried(self, stage: usize) -> Result<Vec<(usize, usize)>, TaskError> {
        // Both flow-control strategies carry the same components: either branch will do.
        let sub = *crate::Strategy::Tip
            .chain()
            .get(stage)
            .ok_or(TaskError::StageOutOfRange(stage))?;
        let input = self.layout(stage)?;
        Ok(self
            .layout(stage + 1)?
            .into_iter()
            .enumerate()
            .filter(|(_, f)| f.unchanged_by(sub))
            .filter_map(|(j, f)| input.iter().position(|g| *g == f).map(|i| (j, i)))
            .collect())
    }

    /// The components of `x_{stage+1}` a model of the sub-process from `stage` predicts:
    /// all but the [`carried`](Self::carried) ones, in order.
    pub fn learned(self, stage: usize) -> Result<Vec<usize>, TaskError> {
        let carried = self.carried(stage)?;
        let out = self.layout(stage + 1)?.len();
        Ok((0..out)
            .filter(|j| !carried.iter().any(|(c, _)| c == j))
            .collect())
    }

    /// The components of stage state `stage`, in order: the one table that
    /// [`features`], [`feature_names`](Self::feature_names),
    /// [`raw_fields`](Self::raw_fields) and [`carried`](Self::carried) read.
    fn layout(self, stage: usize) -> Result<Vec<Feature>, TaskError> {
        use Feature::*;
        let corners = (0..4).flat_map(|i| (0..3).map(move |c| Corner(i, c)));
        let context = ContextField::ALL.map(Context);
        // What decides what of a stream landing there stays in the receiver, and the
        // target the amounts are fractions of.
        let receiving = [
            Context(ContextField::Target),
            Context(ContextField::ReceiverMouth),
            Context(ContextField::ReceiverHeight),
            Context(ContextField::GrainRestitution),
        ];
        let receiver: Vec<Feature> = match self {
            FeatureSet::Compact | FeatureSet::CompactCollision => {
                vec![ReceiverCenter(0), ReceiverCenter(1)]
            }
            FeatureSet::Redundant => corners.clone().collect(),
        };
        let at_pour: Vec<Feature> = match self {
            FeatureSet::Compact => vec![
                Displacement(0),
                Displacement(1),
                Lip(0),
                Lip(2),
                GraspHeight,
            ],
            FeatureSet::CompactCollision => vec![
                Displacement(0),
                Displacement(1),
                Collision,
                Lip(0),
                Lip(2),
                GraspHeight,
            ],
            FeatureSet::Redundant => corners
                .chain([GraspHeight, Lip(0), Lip(1), Lip(2)])
                .collect(),
        };
        Ok(match stage {
            0 => [receiver, context.to_vec()].concat(),
            1 => [receiver, context.to_vec(), vec![GraspHeight]].concat(),
            2 => [at_pour, context.to_vec()].concat(),
            3 => [
                vec![FlowCenter(0), FlowCenter(1), FlowSpread],
                receiving.to_vec(),
            ]
            .concat(),
            4 => vec![Poured, Spill],
            n => return Err(TaskError::StageOutOfRange(n)),
        })
    }
}

/// One component of a stage state: the raw observation value it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Feature {
    /// Receiver rim centre, x (0) or y (1).
    ReceiverCenter(usize),
    /// Rim corner `i`, coordinate `c` (x, y, z).
    Corner(usize, usize),
    GraspHeight,
    /// Receiver displacement, x (0) or y (1).
    Displacement(usize),
    Collision,
    /// Lip coordinate (x, y, z).
    Lip(usize),
    /// Flow centre, x (0) or y (1).
    FlowCenter(usize),
    FlowSpread,
    /// What is in the receiver as a fraction of the target.
    Poured,
    /// The spilled fraction times [`SPILL_SCALE`].
    Spill,
    /// A value of the episode's context.
    Context(ContextField),
}

impl Feature {
    const AXES: [&'static str; 3] = ["x", "y", "z"];

    fn name(self) -> String {
        match self {
            Feature::ReceiverCenter(c) => format!("rcv_{}", Self::AXES[c]),
            Feature::Corner(i, c) => format!("corner{i}_{}", Self::AXES[c]),
            Feature::GraspHeight => "grasp_h".into(),
            Feature::Displacement(c) => format!("rcv_d{}", Self::AXES[c]),
            Feature::Collision => "collision".into(),
            Feature::Lip(c) => format!("lip_{}", Self::AXES[c]),
            Feature::FlowCenter(c) => format!("flow_c{}", Self::AXES[c]),
            Feature::FlowSpread => "flow_spread".into(),
            Feature::Poured => "poured_per_target".into(),
            Feature::Spill => "spill".into(),
            Feature::Context(f) => f.name().into(),
        }
    }

    fn raw_fields(self) -> &'static [&'static str] {
        match self {
            Feature::ReceiverCenter(_) => &["receiver_center"],
            Feature::Corner(..) => &["receiver_corners"],
            Feature::GraspHeight => &["grasp_height"],
            Feature::Displacement(_) => &["receiver_displacement"],
            Feature::Collision => &["collision"],
            Feature::Lip(_) => &["lip"],
            Feature::FlowCenter(_) | Feature::FlowSpread => &["flow"],
            Feature::Poured => &["poured", "context"],
            Feature::Spill => &["spilled"],
            Feature::Context(_) => &["context"],
        }
    }

    fn value(self, o: &RawObservation) -> f64 {
        match self {
            Feature::ReceiverCenter(c) => o.receiver_center[c],
            Feature::Corner(i, c) => o.receiver_corners[i][c],
            Feature::GraspHeight => o.grasp_height,
            Feature::Displacement(c) => o.receiver_displacement[c],
            Feature::Collision => o.collision,
            Feature::Lip(c) => o.lip[c],
            Feature::FlowCenter(c) => o.flow.center[c],
            Feature::FlowSpread => o.flow.spread,
            Feature::Poured => o.poured / o.context.target,
            Feature::Spill => SPILL_SCALE * o.spilled,
            Feature::Context(f) => f.value(&o.context),
        }
    }

    /// Whether `sub` leaves this value as it was: the context never changes within an
    /// episode, nothing touches the receiver while the source is grasped, and the grip
    /// holds the cup where it was grasped.
    fn unchanged_by(self, sub: SubProcess) -> bool {
        match self {
            Feature::Context(_) => true,
            Feature::ReceiverCenter(_) | Feature::Corner(..) => sub == SubProcess::Grasp,
            Feature::GraspHeight => sub == SubProcess::MoveToPour,
            _ => false,
        }
    }
}

impl fmt::Display for FeatureSet {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for FeatureSet {
    type Err = TaskError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "compact" => Ok(FeatureSet::Compact),
            "compact_collision" => Ok(FeatureSet::CompactCollision),
            "redundant" => Ok(FeatureSet::Redundant),
            _ => Err(TaskError::UnknownFeatureSet(s.to_string())),
        }
    }
}

/// Statistics of the flow out of the source.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct FlowStats {
    /// Fraction of the material that left the source.
    pub left_source: f64,
    /// Mean (x, y) where the outflow crossed the rim plane, relative to the receiver centre.
    pub center: [f64; 2],
    /// RMS distance of those crossing points from their mean, m.
    pub spread: f64,
}

impl FlowStats {
    /// Flow statistics from crossing points (relative to the receiver centre).
    /// With no points, the centre is `fallback` (e.g. the lip) and the spread 0.
    pub fn from_points(left_source: f64, points: &[[f64; 2]], fallback: [f64; 2]) -> Self {
        if points.is_empty() {
            return Self {
                left_source,
                center: fallback,
                spread: 0.0,
            };
        }
        let n = points.len() as f64;
        let cx = points.iter().map(|p| p[0]).sum::<f64>() / n;
        let cy = points.iter().map(|p| p[1]).sum::<f64>() / n;
        let var = points
            .iter()
            .map(|p| (p[0] - cx).powi(2) + (p[1] - cy).powi(2))
            .sum::<f64>()
            / n;
        Self {
            left_source,
            center: [cx, cy],
            spread: var.sqrt(),
        }
    }
}

/// Everything observed at a stage boundary, in raw units. Fields not yet meaningful at
/// a boundary (e.g. the lip before the move) are simply not used for that stage.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RawObservation {
    /// Receiver rim centre (x, y, z) relative to the source cup's start position (on the
    /// table, below its centre).
    pub receiver_center: [f64; 3],
    /// The receiver's four rim corners (x, y, z), same frame.
    pub receiver_corners: [[f64; 3]; 4],
    /// Achieved grasp height as a ratio of the source cup height.
    pub grasp_height: f64,
    /// Receiver displacement (x, y) since the start of the episode, m.
    pub receiver_displacement: [f64; 2],
    /// Collision magnitude: how long the source cup or the fingers touched the receiver
    /// during the move, s.
    pub collision: f64,
    /// Source lip (x, y, z) relative to the receiver rim centre.
    pub lip: [f64; 3],
    /// Flow statistics.
    pub flow: FlowStats,
    /// Fraction of the material in the receiver.
    pub poured: f64,
    /// Fraction of the material spilled (neither in source, receiver nor flight).
    pub spilled: f64,
    /// The episode's context (known before the first action, the same at every boundary).
    pub context: Context,
}

impl RawObservation {
    fn check_finite(&self) -> Result<(), TaskError> {
        let mut all = vec![
            self.grasp_height,
            self.collision,
            self.flow.left_source,
            self.flow.spread,
            self.poured,
            self.spilled,
        ];
        all.extend(self.receiver_center);
        all.extend(self.receiver_corners.iter().flatten());
        all.extend(self.receiver_displacement);
        all.extend(self.lip);
        all.extend(self.flow.center);
        all.extend(self.context.values());
        if all.iter().all(|v| v.is_finite()) {
            Ok(())
        } else {
            Err(TaskError::NonFinite("raw observation"))
        }
    }
}

/// The feature vector of stage state `stage` (0..=4) from a raw observation.
pub fn features(set: FeatureSet, stage: usize, o: &RawObservation) -> Result<Vec<f64>, TaskError> {
    if stage >= NUM_STATES {
        return Err(TaskError::StageOutOfRange(stage));
    }
    o.check_finite()?;
    if o.context.target.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
        return Err(TaskError::NonFinite("amounts per target (the target is 0)"));
    }
    Ok(set.layout(stage)?.into_iter().map(|f| f.value(o)).collect())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// The layout table against the dims, the names and the raw observation's own
    /// field names (the robot protocol's keys).
    #[test]
    fn every_feature_set_layout_matches_its_dims_names_and_raw_fields() {
        let keys: Vec<String> = match serde_json::to_value(RawObservation::default()) {
            Ok(serde_json::Value::Object(m)) => m.keys().cloned().collect(),
            other => panic!("raw observation as JSON: {other:?}"),
        };
        for set in FeatureSet::ALL {
            for stage in 0..NUM_STATES {
                let names = set.feature_names(stage).unwrap();
                assert_eq!(names.len(), set.dims()[stage], "{set} x{stage}");
                let mut unique = names.clone();
                unique.sort();
                unique.dedup();
                assert_eq!(unique.len(), names.len(), "{set} x{stage}: {names:?}");
                let raw = set.raw_fields(stage).unwrap();
                assert!(!raw.is_empty());
                for f in &raw {
                    assert!(
                        keys.iter().any(|k| k == f),
                        "{set} x{stage}: {f} not a raw field"
                    );
                }
                // The features change with a raw field exactly when it is named.
                let base = sample_obs();
                let x = features(set, stage, &base).unwrap();
                for k in &keys {
                    let mut v = serde_json::to_value(base).unwrap();
                    bump(&mut v[k.as_str()]);
                    let o: RawObservation = serde_json::from_value(v).unwrap();
                    let changed = features(set, stage, &o).unwrap() != x;
                    assert_eq!(changed, raw.contains(&k.as_str()), "{set} x{stage}: {k}");
                }
            }
            assert!(set.raw_fields(NUM_STATES).is_err());
        }
    }

    /// Adds 0.25 to every number in `v`.
    fn bump(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Number(n) => {
                *v = serde_json::json!(n.as_f64().unwrap_or(0.0) + 0.25);
            }
            serde_json::Value::Array(a) => a.iter_mut().for_each(bump),
            serde_json::Value::Object(m) => m.values_mut().for_each(bump),
            _ => {}
        }
    }

    pub(crate) fn sample_obs() -> RawObservation {
        RawObservation {
            receiver_center: [0.3, 0.02, 0.07],
            receiver_corners: [
                [0.25, -0.03, 0.07],
                [0.35, -0.03, 0.07],
                [0.35, 0.07, 0.07],
                [0.25, 0.07, 0.07],
            ],
            grasp_height: 0.4,
            receiver_displacement: [0.001, 0.0],
            collision: 0.2,
            lip: [-0.02, 0.0, 0.08],
            flow: FlowStats {
                left_source: 0.5,
                center: [0.01, 0.0],
                spread: 0.01,
            },
            poured: 0.45,
            spilled: 0.05,
            context: Context {
                target: 0.4,
                ..Context::default()
            },
        }
    }

    #[test]
    fn dims_of_every_set() {
        for set in FeatureSet::ALL {
            let o = sample_obs();
            for n in 0..NUM_STATES {
                let x = features(set, n, &o).unwrap();
                assert_eq!(x.len(), set.dims()[n], "{set} stage {n}");
                assert!(x.iter().all(|v| v.is_finite()));
                assert_eq!(set.feature_names(n).unwrap().len(), x.len());
            }
        }
        assert_eq!(FeatureSet::Compact.dims(), [10, 11, 13, 7, 2]);
        assert_eq!(FeatureSet::CompactCollision.dims(), [10, 11, 14, 7, 2]);
        assert_eq!(FeatureSet::Redundant.dims(), [20, 21, 24, 7, 2]);
        assert!(features(FeatureSet::Compact, 5, &sample_obs()).is_err());
    }

    /// Carried components are exact copies in every set: the same feature name on both
    /// sides, and (for every observation) the same value.
    #[test]
    fn carried_components_are_the_same_values_on_both_sides() {
        let o = sample_obs();
        for set in FeatureSet::ALL {
            for n in 0..NUM_STATES - 1 {
                let (x, y) = (
                    features(set, n, &o).unwrap(),
                    features(set, n + 1, &o).unwrap(),
                );
                let (xn, yn) = (
                    set.feature_names(n).unwrap(),
                    set.feature_names(n + 1).unwrap(),
                );
                let carried = set.carried(n).unwrap();
                let learned = set.learned(n).unwrap();
                assert_eq!(carried.len() + learned.len(), y.len(), "{set} stage {n}");
                for &(j, i) in &carried {
                    assert_eq!(yn[j], xn[i], "{set} stage {n}");
                    assert_eq!(y[j], x[i], "{set} stage {n}");
                }
            }
        }
        // Compact: the grasp model learns the grasp height only, the move model the
        // displacement and the lip, flow control the flow, flow to amounts everything.
        let names = |n: usize| -> Vec<String> {
            let all = FeatureSet::Compact.feature_names(n + 1).unwrap();
            let learned = FeatureSet::Compact.learned(n).unwrap();
            learned.into_iter().map(|j| all[j].clone()).collect()
        };
        assert_eq!(names(0), ["grasp_h"]);
        assert_eq!(names(1), ["rcv_dx", "rcv_dy", "lip_x", "lip_z"]);
        assert_eq!(names(2), ["flow_cx", "flow_cy", "flow_spread"]);
        assert_eq!(names(3), ["poured_per_target", "spill"]);
        // The redundant set moves the corners through the grasp only.
        assert_eq!(FeatureSet::Redundant.learned(0).unwrap(), vec![20]);
        assert_eq!(FeatureSet::Redundant.learned(1).unwrap().len(), 15);
        assert!(FeatureSet::Compact.carried(4).is_err());
    }

    #[test]
    fn non_finite_rejected() {
        let mut o = sample_obs();
        o.lip[1] = f64::NAN;
        assert_eq!(
            features(FeatureSet::Compact, 0, &o),
            Err(TaskError::NonFinite("raw observation"))
        );
        let mut o = sample_obs();
        o.context.fill = f64::INFINITY;
        assert!(features(FeatureSet::Compact, 4, &o).is_err());
    }

    #[test]
    fn flow_stats_and_names() {
        let f = FlowStats::from_points(0.2, &[[0.0, 0.0], [0.02, 0.0]], [9.0, 9.0]);
        assert!((f.center[0] - 0.01).abs() < 1e-12);
        assert!((f.spread - 0.01).abs() < 1e-12);
        let e = FlowStats::from_points(0.0, &[], [0.1, 0.2]);
        assert_eq!(e.center, [0.1, 0.2]);
        assert_eq!(e.spread, 0.0);
        assert_eq!(
            "Redundant".parse::<FeatureSet>().unwrap(),
            FeatureSet::Redundant
        );
        assert!("x".parse::<FeatureSet>().is_err());
    }
}
