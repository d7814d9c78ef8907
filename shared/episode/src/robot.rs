//! The robot side of the hardware bridge: newline-delimited JSON over TCP, one object per
//! line, each with a `"type"`. The robot sends `hello`, then per episode one `observe` at
//! every stage boundary x0..x4 and an `episode_end`; the bridge answers every line with
//! exactly one line: `welcome`, `act` (at decision stages), `ack`, `episode_done` or a typed
//! `error` that names the field and changes nothing. README.md, "Running on a robot",
//! shows a whole exchange.

use serde::{Deserialize, Serialize};
use tasklevel_task::{ActionBounds, Context, FlowStats, RawObservation, Strategy};

/// Version of the robot protocol (the `protocol` field of `hello` and `welcome`).
pub const PROTOCOL_VERSION: u32 = 3;

/// Longest line accepted from a robot, bytes (newline excluded).
pub const MAX_LINE_BYTES: usize = 16 * 1024;

/// What a robot sends at each stage boundary.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObservationKind {
    /// Raw measurements (the fields of [`RawFields`]); the bridge computes the features.
    Raw,
    /// Ready-made feature vectors of the run's feature set.
    Features,
}

/// A message from the robot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum RobotMessage {
    /// First message of a connection.
    Hello {
        /// Must be [`PROTOCOL_VERSION`].
        protocol: u32,
        /// Free text naming the robot, for the logs.
        robot: String,
        /// What the `observe` messages carry.
        observations: ObservationKind,
        /// The flow-control strategies the robot can carry out (default: tipping only).
        #[serde(default = "tipping_only")]
        strategies: Vec<Strategy>,
    },
    /// The state at boundary `stage` (x_stage) of `episode`.
    Observe {
        /// The episode under way (or the next one, at stage 0).
        episode: u64,
        /// The boundary reached, 0..=4; boundaries come in order.
        stage: usize,
        /// Time since the episode started, s (default: the bridge's clock).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        time: Option<f64>,
        /// The action the robot ran in the stage that ended here, when that stage has
        /// one (default: the one the bridge sent).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        executed: Option<Vec<f64>>,
        /// Raw measurements (robots that said `"observations": "raw"`); fields measured
        /// at an earlier boundary of the episode may be left out.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        raw: Option<Box<RawFields>>,
        /// The feature vector x_stage (robots that said `"observations": "features"`).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        features: Option<Vec<f64>>,
    },
    /// The episode is over: the measured amounts (fractions of the material).
    EpisodeEnd {
        /// The episode that ended, after its observe at the last boundary.
        episode: u64,
        /// Fraction of the material in the receiver, in [0, 1].
        poured: f64,
        /// Fraction of the material spilled, in [0, 1].
        spilled: f64,
        /// Duration of the episode, s (default: the bridge's clock).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        time: Option<f64>,
    },
}

fn tipping_only() -> Vec<Strategy> {
    vec![Strategy::Tip]
}

/// Calls macro `$m` with the field names of [`RawFields`] (one list for every per-field
/// operation).
macro_rules! raw_fields {
    ($m:ident) => {
        $m!(
            receiver_center,
            receiver_corners,
            grasp_height,
            receiver_displacement,
            collision,
            lip,
            flow,
            poured,
            spilled,
            context
        )
    };
}

/// Raw measurements at a stage boundary, every field optional (the fields of
/// [`RawObservation`]; frames and units as documented there).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawFields {
    /// Receiver rim centre (x, y, z), m, relative to the source cup's start position.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub receiver_center: Option<[f64; 3]>,
    /// The receiver's four rim corners (x, y, z), m, same frame as `receiver_center`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub receiver_corners: Option<[[f64; 3]; 4]>,
    /// Achieved grasp height as a ratio of the source cup height.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grasp_height: Option<f64>,
    /// Receiver displacement (x, y) since the start of the episode, m.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub receiver_displacement: Option<[f64; 2]>,
    /// How long the source cup or the fingers touched the receiver during the move, s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub collision: Option<f64>,
    /// Source lip (x, y, z), m, relative to the receiver rim centre.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lip: Option<[f64; 3]>,
    /// Statistics of the flow out of the source.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flow: Option<FlowStats>,
    /// Fraction of the material in the receiver, in [0, 1].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub poured: Option<f64>,
    /// Fraction of the material spilled, in [0, 1].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub spilled: Option<f64>,
    /// What the robot knows of the episode before it acts: its cups and material (the
    /// target is the run's; the bridge tells it in every `act` and `ack`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub context: Option<MeasuredContext>,
}

/// The part of an episode's [`Context`] a robot measures: cups, material, fill (SI
/// units, as [`Context`] documents them).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MeasuredContext {
    /// Inner half-width of the receiver's opening, m.
    pub receiver_mouth: f64,
    /// Receiver rim height above the table, m.
    pub receiver_height: f64,
    /// Inner half-width of the source cup, m.
    pub source_size: f64,
    /// Grain radius, m.
    pub grain_radius: f64,
    /// Grain friction coefficient.
    pub grain_friction: f64,
    /// Grain restitution.
    pub grain_restitution: f64,
    /// Fraction of the source cup's inner volume the grains take.
    pub fill: f64,
}

impl MeasuredContext {
    /// The measured part of `c`.
    pub fn of(c: &Context) -> Self {
        Self {
            receiver_mouth: c.receiver_mouth,
            receiver_height: c.receiver_height,
            source_size: c.source_size,
            grain_radius: c.grain_radius,
            grain_friction: c.grain_friction,
            grain_restitution: c.grain_restitution,
            fill: c.fill,
        }
    }

    /// The whole context, with the run's `target`.
    pub fn with_target(&self, target: f64) -> Context {
        Context {
            target,
            receiver_mouth: self.receiver_mouth,
            receiver_height: self.receiver_height,
            source_size: self.source_size,
            grain_radius: self.grain_radius,
            grain_friction: self.grain_friction,
            grain_restitution: self.grain_restitution,
            fill: self.fill,
        }
    }

    fn numbers(&self) -> [(&'static str, f64); 7] {
        [
            ("context.receiver_mouth", self.receiver_mouth),
            ("context.receiver_height", self.receiver_height),
            ("context.source_size", self.source_size),
            ("context.grain_radius", self.grain_radius),
            ("context.grain_friction", self.grain_friction),
            ("context.grain_restitution", self.grain_restitution),
            ("context.fill", self.fill),
        ]
    }
}

impl RawFields {
    /// Every field of `o` (what a simulator playing a robot sends).
    pub fn all(o: &RawObservation) -> Self {
        Self {
            receiver_center: Some(o.receiver_center),
            receiver_corners: Some(o.receiver_corners),
            grasp_height: Some(o.grasp_height),
            receiver_displacement: Some(o.receiver_displacement),
            collision: Some(o.collision),
            lip: Some(o.lip),
            flow: Some(o.flow),
            poured: Some(o.poured),
            spilled: Some(o.spilled),
            context: Some(MeasuredContext::of(&o.context)),
        }
    }

    /// The names of the fields present, in declaration order.
    pub fn present(&self) -> Vec<&'static str> {
        let mut v = Vec::new();
        macro_rules! each {
            ($($f:ident),*) => {$(if self.$f.is_some() { v.push(stringify!($f)); })*};
        }
        raw_fields!(each);
        v
    }

    /// Every number with the name of its field (`flow.center` for the flow's centre).
    pub fn numbers(&self) -> Vec<(&'static str, f64)> {
        let mut v: Vec<(&'static str, f64)> = Vec::new();
        let mut put = |name: &'static str, xs: &[f64]| v.extend(xs.iter().map(|&x| (name, x)));
        if let Some(c) = &self.receiver_center {
            put("receiver_center", c);
        }
        if let Some(c) = &self.receiver_corners {
            put("receiver_corners", c.as_flattened());
        }
        if let Some(g) = self.grasp_height {
            put("grasp_height", &[g]);
        }
        if let Some(d) = &self.receiver_displacement {
            put("receiver_displacement", d);
        }
        if let Some(c) = self.collision {
            put("collision", &[c]);
        }
        if let Some(l) = &self.lip {
            put("lip", l);
        }
        if let Some(f) = &self.flow {
            put("flow.left_source", &[f.left_source]);
            put("flow.center", &f.center);
            put("flow.spread", &[f.spread]);
        }
        if let Some(p) = self.poured {
            put("poured", &[p]);
        }
        if let Some(s) = self.spilled {
            put("spilled", &[s]);
        }
        if let Some(c) = &self.context {
            v.extend(c.numbers());
        }
        v
    }

    /// Writes the fields present into `o`; the context gets the run's `target`.
    pub fn merge_into(&self, o: &mut RawObservation, target: f64) {
        macro_rules! each {
            ($($f:ident),*) => {$(if let Some(v) = self.$f { o.$f = Merge::merged(v, target); })*};
        }
        raw_fields!(each);
    }
}

/// A raw field's value as [`RawObservation`] holds it.
trait Merge<T> {
    fn merged(self, target: f64) -> T;
}

impl<T> Merge<T> for T {
    fn merged(self, _target: f64) -> T {
        self
    }
}

impl Merge<Context> for MeasuredContext {
    fn merged(self, target: f64) -> Context {
        self.with_target(target)
    }
}

/// A message from the bridge.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum BridgeMessage {
    /// Answer to `hello`: what the run expects.
    Welcome {
        /// The bridge's [`PROTOCOL_VERSION`].
        protocol: u32,
        /// The next episode to run (a restarted bridge continues the run).
        episode: u64,
        /// Episodes the run has in all.
        episodes: u64,
        /// `"compact"` or `"redundant"`.
        feature_set: String,
        /// Dimensions of x0..x4.
        state_dims: Vec<usize>,
        /// Action dimension of each sub-process by id (0: none): the tipping line's
        /// four, and shaking's (id 4) when the run has it.
        action_dims: Vec<usize>,
        /// The action bounds.
        bounds: ActionBounds,
        /// Target poured fraction of the reward.
        target: f64,
        /// The flow-control strategies of this connection: those of the run that the
        /// robot's `hello` listed. With anything but tipping alone, the observation of
        /// x2 is answered by an `act` naming the strategy to run.
        strategies: Vec<Strategy>,
    },
    /// The action to run in stage `stage` (a decision stage), from the state just observed.
    Act {
        /// The episode of the observation answered.
        episode: u64,
        /// The stage whose action this is (the boundary just observed).
        stage: usize,
        /// The action, within the bounds of [`BridgeMessage::Welcome`].
        action: Vec<f64>,
        /// The planner's expected return (0 when exploratory).
        predicted_return: f64,
        /// The planner's predicted spread of the return (0 when exploratory).
        return_sd: f64,
        /// A random action in the bounds (the planner is still exploring).
        exploratory: bool,
        /// The episode's target poured fraction: where the robot's flow controller stops.
        target: f64,
        /// At stage 2 (x2 observed, the connection has more than tipping): the
        /// flow-control strategy to run, `action` being its actions (none for tipping).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        strategy: Option<Strategy>,
    },
    /// The observation is stored; stage `stage` has no action.
    Ack {
        /// The episode of the observation answered.
        episode: u64,
        /// The boundary observed.
        stage: usize,
        /// The episode's target poured fraction.
        target: f64,
    },
    /// The episode is stored, with its return.
    EpisodeDone {
        /// The episode stored.
        episode: u64,
        /// Its return: the reward of the measured amounts (JSON field `return`).
        #[serde(rename = "return")]
        ret: f64,
    },
    /// The last line was refused; nothing was changed.
    Error {
        /// Machine-readable kind, one of [`ErrorCode`].
        code: ErrorCode,
        /// The offending field (`raw.poured`, `executed`, …), when one is to blame.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        field: Option<String>,
        /// What was wrong, for people.
        message: String,
    },
}

/// Kinds of `error` replies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// The line is longer than [`MAX_LINE_BYTES`].
    LineTooLong,
    /// The line is not JSON (or not UTF-8).
    NotJson,
    /// JSON, but not a message of this protocol (unknown type, missing or unknown field,
    /// wrong type of a field).
    BadMessage,
    /// `hello` with another protocol version.
    Version,
    /// Another message before `hello`, or a second `hello`.
    NotHello,
    /// A number that is not finite.
    NotFinite,
    /// A vector of the wrong length, or an observation of the other kind than declared.
    Dims,
    /// Episode or stage not the one expected next.
    Order,
    /// An amount (poured, spilled, flow.left_source) outside [0, 1].
    OutOfRange,
    /// The executed action lies outside the action bounds.
    OutOfBounds,
    /// A raw field the features of this stage need was never sent in this episode.
    Missing,
    /// Another robot is connected.
    Busy,
    /// The robot was silent for longer than the bridge waits.
    Timeout,
    /// `hello` lists no flow-control strategy of the run.
    Strategy,
}

/// A refused line: the `error` reply to send.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{code:?}{}: {message}", field.as_ref().map(|f| format!(" ({f})")).unwrap_or_default())]
pub struct Refusal {
    /// Machine-readable kind.
    pub code: ErrorCode,
    /// The offending field, when one is to blame (`None`: the whole line).
    pub field: Option<String>,
    /// What was wrong, for people.
    pub message: String,
}

impl Refusal {
    /// A refusal naming `field`.
    pub fn field(code: ErrorCode, field: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            code,
            field: Some(field.into()),
            message: message.into(),
        }
    }

    /// A refusal of the whole line.
    pub fn line(code: ErrorCode, message: impl Into<String>) -> Self {
        Self {
            code,
            field: None,
            message: message.into(),
        }
    }

    /// The `error` message.
    pub fn reply(&self) -> BridgeMessage {
        BridgeMessage::Error {
            code: self.code,
            field: self.field.clone(),
            message: self.message.clone(),
        }
    }
}

/// Parses one line from a robot (without its newline).
pub fn parse_robot_line(line: &str) -> Result<RobotMessage, Refusal> {
    if line.len() > MAX_LINE_BYTES {
        return Err(Refusal::line(
            ErrorCode::LineTooLong,
            format!("{} bytes, at most {MAX_LINE_BYTES}", line.len()),
        ));
    }
    match serde_json::from_str::<RobotMessage>(line) {
        Ok(m) => Ok(m),
        Err(e) => Err(refusal_of(line, &e)),
    }
}

/// Classifies a serde_json error: JSON's NaN/Infinity tokens name their field.
fn refusal_of(line: &str, e: &serde_json::Error) -> Refusal {
    use serde_json::error::Category;
    match e.classify() {
        Category::Syntax | Category::Eof | Category::Io => {
            if let Some(field) = non_finite_token_field(line, e.column()) {
                return Refusal::field(
                    ErrorCode::NotFinite,
                    field,
                    "NaN and infinities are not numbers here",
                );
            }
            Refusal::line(ErrorCode::NotJson, e.to_string())
        }
        Category::Data => {
            let msg = e.to_string();
            // serde names the field in backticks: "unknown field `x`", "missing field `y`".
            let field = msg
                .split('`')
                .nth(1)
                .filter(|_| msg.contains("field"))
                .map(str::to_string);
            Refusal {
                code: ErrorCode::BadMessage,
                field,
                message: msg,
            }
        }
    }
}

/// The key before a NaN / Infinity token where the parse broke (1-based `column`), if
/// such a token is what broke it.
fn non_finite_token_field(line: &str, column: usize) -> Option<String> {
    // serde_json reports the column of the token's first character.
    let at = column.checked_sub(1)?;
    let rest = line.get(at..)?;
    if !["NaN", "Infinity"].iter().any(|t| rest.starts_with(t)) {
        return None;
    }
    let before = line[..at].trim_end().trim_end_matches('-').trim_end();
    let key = before.strip_suffix(':')?.trim_end().strip_suffix('"')?;
    let start = key.rfind('"')?;
    Some(key[start + 1..].to_string())
}

/// One message as a line (no newline).
pub fn to_line<T: Serialize>(m: &T) -> String {
    serde_json::to_string(m).unwrap_or_else(|e| {
        format!(r#"{{"type":"error","code":"bad_message","message":"cannot encode: {e}"}}"#)
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn messages_round_trip_and_unknown_fields_are_named() {
        let m = RobotMessage::Observe {
            episode: 3,
            stage: 1,
            time: Some(1.5),
            executed: Some(vec![0.4]),
            raw: Some(Box::new(RawFields {
                grasp_height: Some(0.41),
                ..Default::default()
            })),
            features: None,
        };
        let line = to_line(&m);
        assert_eq!(parse_robot_line(&line).unwrap(), m);
        let e =
            parse_robot_line(r#"{"type":"observe","episode":0,"stage":0,"colour":1}"#).unwrap_err();
        assert_eq!(
            (e.code, e.field.as_deref()),
            (ErrorCode::BadMessage, Some("colour"))
        );
        let e = parse_robot_line(r#"{"type":"episode_end","episode":0,"poured":0.5}"#).unwrap_err();
        assert_eq!(
            (e.code, e.field.as_deref()),
            (ErrorCode::BadMessage, Some("spilled"))
        );
        let e = parse_robot_line(r#"{"type":"dance"}"#).unwrap_err();
        assert_eq!(e.code, ErrorCode::BadMessage);
    }

    #[test]
    fn nan_and_garbage_are_told_apart() {
        let e = parse_robot_line(r#"{"type":"episode_end","episode":0,"poured":NaN,"spilled":0}"#)
            .unwrap_err();
        assert_eq!(
            (e.code, e.field.as_deref()),
            (ErrorCode::NotFinite, Some("poured"))
        );
        let e = parse_robot_line(
            r#"{"type":"observe","episode":0,"stage":0,"raw":{"receiver_center":[0, -Infinity, 0]}}"#,
        )
        .unwrap_err();
        assert_eq!(e.code, ErrorCode::NotJson, "{e}");
        let e = parse_robot_line("hello robot").unwrap_err();
        assert_eq!(e.code, ErrorCode::NotJson);
        let long = format!(
            r#"{{"type":"hello","robot":"{}"}}"#,
            "x".repeat(MAX_LINE_BYTES)
        );
        assert_eq!(
            parse_robot_line(&long).unwrap_err().code,
            ErrorCode::LineTooLong
        );
    }
}
