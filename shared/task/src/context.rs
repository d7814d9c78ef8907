//! The episode's context: what the robot knows before it acts — the amount asked for,
//! the cups, the material and how much of it there is. It is drawn per episode (the
//! simulator's `[variation]`) or measured (a robot), sits in `x0` and is carried along
//! the chain to every model whose outcome depends on it.

use serde::{Deserialize, Serialize};

/// The context of one episode. Units: metres, fractions.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Context {
    /// Target amount a_trg, fraction of the material (the flow controller stops there).
    pub target: f64,
    /// Inner half-width of the receiver's square opening, m.
    pub receiver_mouth: f64,
    /// Height of the receiver's rim above the table, m.
    pub receiver_height: f64,
    /// Inner half-width of the (square) source cup, m.
    pub source_size: f64,
    /// Radius of the grains, m.
    pub grain_radius: f64,
    /// Friction coefficient of the grains.
    pub grain_friction: f64,
    /// Restitution of the grains.
    pub grain_restitution: f64,
    /// Fraction of the source cup's inner volume taken by the grains themselves (their
    /// solid volume, not the heap's).
    pub fill: f64,
}

impl Default for Context {
    /// The task without variation: target 0.5, a 9 cm opening 7 cm high, a 6 cm source
    /// cup, 250 grains of 4 mm, friction 0.3, restitution 0.1.
    fn default() -> Self {
        Self {
            target: crate::DEFAULT_TARGET,
            receiver_mouth: 0.045,
            receiver_height: 0.07,
            source_size: 0.030,
            grain_radius: 0.004,
            grain_friction: 0.3,
            grain_restitution: 0.1,
            fill: fill_fraction(250, 0.004, 0.030, SOURCE_INNER_HEIGHT),
        }
    }
}

/// Inner height of the source cup (bottom to rim), m: what [`fill_fraction`] divides by
/// for a cup of the default height.
pub const SOURCE_INNER_HEIGHT: f64 = 0.074;

/// The solid fraction of a square cup of inner half-width `half` and inner height
/// `height` filled with `grains` spheres of radius `radius`.
pub fn fill_fraction(grains: usize, radius: f64, half: f64, height: f64) -> f64 {
    let solid = grains as f64 * 4.0 / 3.0 * std::f64::consts::PI * radius.powi(3);
    solid / ((2.0 * half).powi(2) * height)
}

/// One value of the [`Context`], as a component of a stage state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ContextField {
    /// [`Context::target`].
    Target,
    /// [`Context::receiver_mouth`].
    ReceiverMouth,
    /// [`Context::receiver_height`].
    ReceiverHeight,
    /// [`Context::source_size`].
    SourceSize,
    /// [`Context::grain_radius`].
    GrainRadius,
    /// [`Context::grain_friction`].
    GrainFriction,
    /// [`Context::grain_restitution`].
    GrainRestitution,
    /// [`Context::fill`].
    Fill,
}

impl ContextField {
    /// Every field, in the order the states list them.
    pub const ALL: [ContextField; 8] = [
        ContextField::Target,
        ContextField::ReceiverMouth,
        ContextField::ReceiverHeight,
        ContextField::SourceSize,
        ContextField::GrainRadius,
        ContextField::GrainFriction,
        ContextField::GrainRestitution,
        ContextField::Fill,
    ];

    /// The field's name (in [`Context`], the robot protocol and feature names).
    pub fn name(self) -> &'static str {
        match self {
            ContextField::Target => "target",
            ContextField::ReceiverMouth => "receiver_mouth",
            ContextField::ReceiverHeight => "receiver_height",
            ContextField::SourceSize => "source_size",
            ContextField::GrainRadius => "grain_radius",
            ContextField::GrainFriction => "grain_friction",
            ContextField::GrainRestitution => "grain_restitution",
            ContextField::Fill => "fill",
        }
    }

    /// Its value in `c`.
    pub fn value(self, c: &Context) -> f64 {
        match self {
            ContextField::Target => c.target,
            ContextField::ReceiverMouth => c.receiver_mouth,
            ContextField::ReceiverHeight => c.receiver_height,
            ContextField::SourceSize => c.source_size,
            ContextField::GrainRadius => c.grain_radius,
            ContextField::GrainFriction => c.grain_friction,
            ContextField::GrainRestitution => c.grain_restitution,
            ContextField::Fill => c.fill,
        }
    }
}

impl Context {
    /// Every value, in [`ContextField::ALL`] order.
    pub fn values(&self) -> [f64; 8] {
        ContextField::ALL.map(|f| f.value(self))
    }

    /// Whether every value is finite.
    pub fn is_finite(&self) -> bool {
        self.values().iter().all(|v| v.is_finite())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_context_is_the_task_without_variation() {
        let c = Context::default();
        // 250 grains of 4 mm take a quarter of the 6 × 6 × 7.4 cm cup.
        assert!((c.fill - 0.2516).abs() < 1e-3, "{}", c.fill);
        assert_eq!(c.values()[0], 0.5);
        assert!(c.is_finite());
        let names: Vec<&str> = ContextField::ALL.iter().map(|f| f.name()).collect();
        let json = serde_json::to_value(c).unwrap_or_default();
        for n in names {
            assert!(json.get(n).is_some(), "{n} is not a field of Context");
        }
    }
}
