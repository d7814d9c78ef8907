//! Task variations (`[variation]`): what changes from episode to episode, as a pouring
//! robot meets it in a day — the receiver's position, mouth and height, the source
//! cup's size, the target, the material and how much of it there is. Each value is one
//! number, a uniform range `[lo, hi]` or one of a set `{ set = [...] }`, drawn from the
//! episode's seed (so a run is reproducible and a replayed episode draws the same
//! context). A variation set to one value everywhere is the task without variation.

use crate::config::{InvalidConfig, SimConfig};
use crate::scene::Geometry;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::de::{self, Deserializer, MapAccess, SeqAccess, Visitor};
use serde::ser::{SerializeMap, Serializer};
use serde::{Deserialize, Serialize};
use std::fmt;
use tasklevel_task::{Context, fill_fraction};

/// A value drawn per episode.
#[derive(Debug, Clone, PartialEq)]
pub enum Varied {
    /// Always this value.
    Fixed(f64),
    /// Uniform in `[lo, hi]`.
    Range([f64; 2]),
    /// One of these, each as likely.
    Set(Vec<f64>),
}

impl Varied {
    /// A draw from `rng` (a fixed value draws nothing, so adding a fixed key changes no
    /// other draw).
    pub fn draw(&self, rng: &mut StdRng) -> f64 {
        match self {
            Varied::Fixed(v) => *v,
            Varied::Range([lo, hi]) if hi > lo => rng.random_range(*lo..*hi),
            Varied::Range([lo, _]) => *lo,
            Varied::Set(values) => values[rng.random_range(0..values.len())],
        }
    }

    /// The smallest and the largest value it can take.
    pub fn span(&self) -> (f64, f64) {
        match self {
            Varied::Fixed(v) => (*v, *v),
            Varied::Range([lo, hi]) => (*lo, *hi),
            Varied::Set(values) => values
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                    (a.min(v), b.max(v))
                }),
        }
    }

    /// Every value it can take lies in `[lo, hi]`, a range has lo ≤ hi, a set is not
    /// empty, all finite; the error names `key` and the limits.
    fn check(&self, key: &str, lo: f64, hi: f64, unit: &str) -> Result<(), InvalidConfig> {
        let bad = |why: String| Err(InvalidConfig(format!("variation.{key} = {self}: {why}")));
        match self {
            Varied::Range([a, b]) if a.is_nan() || b.is_nan() || a > b => {
                return bad("the range has lo > hi".into());
            }
            Varied::Set(v) if v.is_empty() => return bad("the set is empty".into()),
            _ => {}
        }
        let (a, b) = self.span();
        if !(a.is_finite() && b.is_finite() && a >= lo && b <= hi) {
            return bad(format!(
                "every value must lie in [{lo}, {hi}]{unit} (what the scene can build)"
            ));
        }
        Ok(())
    }
}

impl fmt::Display for Varied {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Varied::Fixed(v) => write!(f, "{v}"),
            Varied::Range([lo, hi]) => write!(f, "[{lo}, {hi}]"),
            Varied::Set(v) => write!(f, "{{ set = {v:?} }}"),
        }
    }
}

impl Serialize for Varied {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            Varied::Fixed(v) => s.serialize_f64(*v),
            Varied::Range(r) => r.serialize(s),
            Varied::Set(v) => {
                let mut m = s.serialize_map(Some(1))?;
                m.serialize_entry("set", v)?;
                m.end()
            }
        }
    }
}

impl<'de> Deserialize<'de> for Varied {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        const EXPECTED: &str = "a number, a range [lo, hi] or { set = [v1, v2, ...] }";
        impl<'de> Visitor<'de> for V {
            type Value = Varied;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(EXPECTED)
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<Varied, E> {
                Ok(Varied::Fixed(v))
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<Varied, E> {
                Ok(Varied::Fixed(v as f64))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<Varied, E> {
                Ok(Varied::Fixed(v as f64))
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Varied, A::Error> {
                let mut v: Vec<f64> = Vec::new();
                while let Some(x) = seq.next_element::<f64>()? {
                    v.push(x);
                }
                match v[..] {
                    [lo, hi] => Ok(Varied::Range([lo, hi])),
                    _ => Err(de::Error::invalid_length(
                        v.len(),
                        &"a range of two numbers [lo, hi] (a set is { set = [...] })",
                    )),
                }
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Varied, A::Error> {
                let mut set: Option<Vec<f64>> = None;
                while let Some(k) = map.next_key::<String>()? {
                    if k != "set" || set.is_some() {
                        return Err(de::Error::unknown_field(&k, &["set"]));
                    }
                    set = Some(map.next_value()?);
                }
                set.map(Varied::Set)
                    .ok_or_else(|| de::Error::missing_field("set"))
            }
        }
        d.deserialize_any(V)
    }
}

/// What varies from episode to episode (`[variation]`). A key left out is fixed at the
/// value named in its description.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Variation {
    /// Receiver centre x relative to the source start, m (default [0.22, 0.30]).
    pub receiver_x: Varied,
    /// Receiver centre y, m (default [-0.05, 0.05]).
    pub receiver_y: Varied,
    /// Inner half-width of the receiver's opening, m (default 0.045: a 9 cm mouth).
    pub receiver_mouth: Varied,
    /// Receiver rim height above the table, m (default 0.07).
    pub receiver_height: Varied,
    /// Inner half-width of the source cup, m (default 0.030: a 6 cm cup).
    pub source_size: Varied,
    /// Target amount, fraction of the material (default: the `target` key, with its
    /// `target_changes`; both cannot be set).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target: Option<Varied>,
    /// Grain radius, m (default: the `radius` key, or its automatic value).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grain_radius: Option<Varied>,
    /// Grain friction coefficient (default: `scene.particle_friction`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grain_friction: Option<Varied>,
    /// Grain restitution (default: `scene.particle_restitution`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grain_restitution: Option<Varied>,
    /// How many grains fill the source cup, a whole number (default: the `particles`
    /// key). With a fixed grain radius, more grains are more material.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fill: Option<Varied>,
}

impl Default for Variation {
    fn default() -> Self {
        let g = Geometry::default();
        Self {
            receiver_x: Varied::Range([0.22, 0.30]),
            receiver_y: Varied::Range([-0.05, 0.05]),
            receiver_mouth: Varied::Fixed(g.rcv_half - g.wall),
            receiver_height: Varied::Fixed(g.rcv_height),
            source_size: Varied::Fixed(g.src_half - g.wall),
            target: None,
            grain_radius: None,
            grain_friction: None,
            grain_restitution: None,
            fill: None,
        }
    }
}

/// Gap kept between the cups' outer walls at the start, m.
const CUP_GAP: f64 = 0.03;

/// What one episode was dealt: the receiver's position and the context, with the scene
/// quantities that follow from them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeSetup {
    /// Receiver centre (x, y) relative to the source start, m.
    pub receiver: [f64; 2],
    /// The context (what the robot knows before it acts).
    pub context: Context,
    /// Number of grains.
    pub particles: usize,
    /// The scene's geometry (cup sizes from the context).
    pub geometry: Geometry,
}

impl Variation {
    /// The setup of the episode with seed `seed` under `cfg` (the episode's config: its
    /// `target` already the one of the episode). Draws come in a fixed order, each
    /// varied key one draw, the receiver's position first as it always was.
    pub fn draw(&self, cfg: &SimConfig, seed: u64) -> EpisodeSetup {
        let mut rng = StdRng::seed_from_u64(seed);
        let receiver = [
            self.receiver_x.draw(&mut rng),
            self.receiver_y.draw(&mut rng),
        ];
        let or = |v: &Option<Varied>, base: f64, rng: &mut StdRng| {
            v.as_ref().map_or(base, |v| v.draw(rng))
        };
        let target = or(&self.target, cfg.target, &mut rng);
        let receiver_mouth = self.receiver_mouth.draw(&mut rng);
        let receiver_height = self.receiver_height.draw(&mut rng);
        let source_size = self.source_size.draw(&mut rng);
        let grain_radius = or(&self.grain_radius, cfg.particle_radius(), &mut rng);
        let grain_friction = or(&self.grain_friction, cfg.scene.particle_friction, &mut rng);
        let grain_restitution = or(
            &self.grain_restitution,
            cfg.scene.particle_restitution,
            &mut rng,
        );
        let particles = or(&self.fill, cfg.particles as f64, &mut rng).round() as usize;
        let base = Geometry {
            grasp_range: cfg.scene.grasp_range,
            ..Geometry::default()
        };
        let geometry = Geometry {
            rcv_half: receiver_mouth + base.wall,
            rcv_height: receiver_height,
            src_half: source_size + base.wall,
            ..base
        };
        EpisodeSetup {
            receiver,
            particles,
            geometry,
            context: Context {
                target,
                receiver_mouth,
                receiver_height,
                source_size,
                grain_radius,
                grain_friction,
                grain_restitution,
                fill: fill_fraction(
                    particles,
                    grain_radius,
                    source_size,
                    base.src_height - base.wall,
                ),
            },
        }
    }

    /// Checks every key against what the scene can build (each error names its key),
    /// and the combinations: the cups never overlap, and the most grains of the largest
    /// radius fit into the smallest source cup.
    pub fn validate(&self, cfg: &SimConfig) -> Result<(), InvalidConfig> {
        self.receiver_x.check("receiver_x", 0.0, 1.2, " m")?;
        self.receiver_y.check("receiver_y", -0.5, 0.5, " m")?;
        self.receiver_mouth
            .check("receiver_mouth", 0.02, 0.08, " m")?;
        self.receiver_height
            .check("receiver_height", 0.03, 0.12, " m")?;
        self.source_size.check("source_size", 0.02, 0.045, " m")?;
        let opt = |v: &Option<Varied>, key: &str, lo: f64, hi: f64, unit: &str| match v {
            Some(v) => v.check(key, lo, hi, unit),
            None => Ok(()),
        };
        opt(
            &self.target,
            "target",
            tasklevel_task::reward::MIN_TARGET,
            1.0,
            "",
        )?;
        opt(&self.grain_radius, "grain_radius", 0.0015, 0.008, " m")?;
        opt(&self.grain_friction, "grain_friction", 0.0, 2.0, "")?;
        opt(&self.grain_restitution, "grain_restitution", 0.0, 0.95, "")?;
        opt(&self.fill, "fill", 1.0, 20000.0, " grains")?;
        if let Some(fill) = &self.fill {
            let whole = match fill {
                Varied::Set(v) => v.iter().all(|x| x.fract() == 0.0),
                other => {
                    let (a, b) = other.span();
                    a.fract() == 0.0 && b.fract() == 0.0
                }
            };
            if !whole {
                return Err(InvalidConfig(format!(
                    "variation.fill = {fill}: a number of grains must be whole"
                )));
            }
        }
        if self.target.is_some() && !cfg.target_changes.is_empty() {
            return Err(InvalidConfig(
                "variation.target and target_changes are both set: the target is either \
                 drawn per episode or changed at given episodes"
                    .into(),
            ));
        }
        let g = Geometry::default();
        let (_, mouth_hi) = self.receiver_mouth.span();
        let (_, source_hi) = self.source_size.span();
        let (x_lo, _) = self.receiver_x.span();
        let need = (mouth_hi + g.wall) + (source_hi + g.wall) + CUP_GAP;
        if x_lo < need {
            return Err(InvalidConfig(format!(
                "variation.receiver_x = {}: at {x_lo} m the receiver (mouth up to {mouth_hi} m) \
                 would touch the source cup (up to {source_hi} m); receiver_x must stay >= \
                 {need:.3} m",
                self.receiver_x
            )));
        }
        let (_, radius_hi) = self
            .grain_radius
            .as_ref()
            .map_or((0.0, cfg.particle_radius()), Varied::span);
        let (_, grains_hi) = self
            .fill
            .as_ref()
            .map_or((0.0, cfg.particles as f64), Varied::span);
        let (source_lo, _) = self.source_size.span();
        let fit = crate::scene::lattice_capacity(radius_hi, source_lo, g.src_height - g.wall);
        if grains_hi as usize > fit {
            return Err(InvalidConfig(format!(
                "variation: {grains_hi} grains of radius {radius_hi} m do not fit into a source \
                 cup of inner half-width {source_lo} m (at most {fit}); lower fill or \
                 grain_radius, or raise source_size"
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use tasklevel_process::ProcessConfig;

    fn parse(toml: &str) -> Result<SimConfig, String> {
        SimConfig::parse(toml, "t").map_err(|e| format!("{e:#}"))
    }

    #[test]
    fn values_parse_as_a_number_a_range_or_a_set_and_print_back() {
        let c = parse(
            "[variation]\nreceiver_mouth = 0.04\nreceiver_x = [0.2, 0.3]\n\
             receiver_height = { set = [0.05, 0.07, 0.09] }\nfill = [150, 300]",
        )
        .unwrap();
        let v = &c.variation;
        assert_eq!(v.receiver_mouth, Varied::Fixed(0.04));
        assert_eq!(v.receiver_x, Varied::Range([0.2, 0.3]));
        assert_eq!(v.receiver_height, Varied::Set(vec![0.05, 0.07, 0.09]));
        assert_eq!(v.fill, Some(Varied::Range([150.0, 300.0])));
        assert_eq!(parse(&c.to_toml()).unwrap(), c);
        for (bad, says) in [
            ("receiver_mouth = [0.04]", "range of two numbers"),
            ("receiver_mouth = { sett = [0.04] }", "unknown field"),
            ("receiver_mouth = \"wide\"", "a number, a range"),
            ("colour = 3", "unknown field"),
        ] {
            let e = parse(&format!("[variation]\n{bad}")).unwrap_err();
            assert!(e.contains(says), "{bad}: {e}");
        }
    }

    #[test]
    fn out_of_range_variations_are_refused_by_name() {
        for (bad, key) in [
            ("receiver_mouth = [0.03, 0.2]", "variation.receiver_mouth"),
            (
                "receiver_height = { set = [] }",
                "variation.receiver_height",
            ),
            ("source_size = [0.04, 0.03]", "variation.source_size"),
            ("target = [0.2, 1.4]", "variation.target"),
            ("fill = [150.5, 300]", "variation.fill"),
            ("grain_restitution = 1.5", "variation.grain_restitution"),
            ("receiver_x = [0.05, 0.3]", "variation.receiver_x"),
            ("fill = 3000", "do not fit"),
        ] {
            let e = parse(&format!("[variation]\n{bad}")).unwrap_err();
            assert!(e.contains(key), "{bad}: {e}");
        }
        let e = parse("target_changes = [{ from_episode = 3, target = 0.3 }]\n[variation]\ntarget = [0.2, 0.8]")
            .unwrap_err();
        assert!(e.contains("target_changes"), "{e}");
    }

    #[test]
    fn a_draw_is_the_seeds_and_stays_in_its_ranges() {
        let c = parse(
            "[variation]\ntarget = [0.2, 0.8]\nreceiver_mouth = { set = [0.035, 0.055] }\n\
             grain_friction = [0.1, 0.6]\nfill = [150, 300]",
        )
        .unwrap();
        let mut mouths = std::collections::BTreeSet::new();
        for seed in 0..50 {
            let a = c.variation.draw(&c, seed);
            assert_eq!(a, c.variation.draw(&c, seed), "seed {seed}");
            let ctx = a.context;
            assert!((0.2..0.8).contains(&ctx.target));
            assert!((0.1..0.6).contains(&ctx.grain_friction));
            assert!((150..=300).contains(&a.particles));
            assert!((a.geometry.rcv_half - ctx.receiver_mouth - a.geometry.wall).abs() < 1e-12);
            mouths.insert((ctx.receiver_mouth * 1000.0).round() as i64);
        }
        assert_eq!(mouths.into_iter().collect::<Vec<_>>(), vec![35, 55]);
        assert_ne!(c.variation.draw(&c, 1), c.variation.draw(&c, 2));
    }

    #[test]
    fn without_variation_the_draw_is_the_task_as_it_was() {
        let c = SimConfig::default();
        let a = c.variation.draw(&c, 7);
        assert_eq!(a.context, Context::default());
        assert_eq!(a.geometry, Geometry::default());
        assert_eq!(a.particles, 250);
        // The receiver position is the first two draws of the seed's generator.
        let mut rng = StdRng::seed_from_u64(7);
        let x = rng.random_range(0.22..0.30);
        let y = rng.random_range(-0.05..0.05);
        assert_eq!(a.receiver, [x, y]);
    }
}
