//! The simulator playing a robot (`simulator --robot HOST:PORT`): a TCP client of the
//! hardware bridge that speaks the robot side of its protocol with raw observations and
//! real physics, so the bridge path runs end to end without hardware. Same episode seeds
//! as bus mode, so a run through the bridge matches a plain simulator run.

use crate::SimConfig;
use crate::episode::{BoxError, EpisodeIo, EpisodeSummary, Transition};
use crate::node::run_episodes;
use anyhow::{Context, Result, bail};
use std::io::{BufRead, BufReader, Write};
use std::net::TcpStream;
use std::time::Duration;
use tasklevel_episode::robot::{
    BridgeMessage, ObservationKind, PROTOCOL_VERSION, RawFields, RobotMessage, to_line,
};
use tasklevel_task::{RawObservation, Strategy, SubProcess};

/// A connection to the bridge, as an [`EpisodeIo`].
#[derive(Debug)]
pub struct RobotClient {
    reader: BufReader<TcpStream>,
    writer: TcpStream,
    /// The last raw observation and its time, sent with the next message.
    pending: Option<(RawObservation, f64)>,
    /// The `act` received for the stage that starts at the boundary just reported.
    act: Option<Vec<f64>>,
    /// The strategy of the episode's stage-2 `act` (tipping when the bridge sent none).
    strategy: Strategy,
}

impl RobotClient {
    /// Connects, says hello, and checks that the bridge's run matches this simulator's
    /// config; returns the client and the episode to start at.
    pub fn connect(addr: &str, cfg: &SimConfig, timeout: Duration) -> Result<(Self, u64)> {
        let stream = TcpStream::connect(addr)
            .with_context(|| format!("connecting to the bridge at {addr}"))?;
        stream.set_read_timeout(Some(timeout))?;
        stream.set_nodelay(true)?;
        let mut c = Self {
            reader: BufReader::new(stream.try_clone()?),
            writer: stream,
            pending: None,
            act: None,
            strategy: Strategy::Tip,
        };
        let welcome = c.exchange(&RobotMessage::Hello {
            protocol: PROTOCOL_VERSION,
            robot: "tasklevel simulator".into(),
            observations: ObservationKind::Raw,
            strategies: cfg.strategies.clone(),
        })?;
        let BridgeMessage::Welcome {
            episode,
            feature_set,
            target,
            bounds,
            strategies,
            ..
        } = welcome
        else {
            bail!("the bridge answered hello with {welcome:?}");
        };
        if strategies != cfg.strategies {
            bail!(
                "the bridge's run pours by {strategies:?}, this simulator by {:?}",
                cfg.strategies
            );
        }
        if feature_set != cfg.feature_set.name() || target != cfg.target || bounds != cfg.bounds {
            bail!(
                "the bridge's run (features {feature_set}, target {target}, bounds {bounds:?}) \
                 differs from this simulator's config (features {}, target {}, bounds {:?})",
                cfg.feature_set.name(),
                cfg.target,
                cfg.bounds
            );
        }
        tracing::info!(%addr, episode, "connected to the bridge");
        Ok((c, episode))
    }

    /// Sends one message and reads the reply; an `error` reply is an error.
    fn exchange(&mut self, m: &RobotMessage) -> Result<BridgeMessage> {
        let mut line = to_line(m);
        line.push('\n');
        self.writer.write_all(line.as_bytes())?;
        let mut reply = String::new();
        if self.reader.read_line(&mut reply)? == 0 {
            bail!("the bridge closed the connection");
        }
        let reply: BridgeMessage = serde_json::from_str(reply.trim_end())
            .with_context(|| format!("the bridge's reply {reply:?}"))?;
        if let BridgeMessage::Error {
            code,
            field,
            message,
        } = &reply
        {
            bail!("the bridge refused {m:?}: {code:?} {field:?}: {message}");
        }
        Ok(reply)
    }

    /// Reports boundary `stage` with the action the stage before it ran.
    fn observe(&mut self, episode: u64, stage: usize, executed: &[f64]) -> Result<BridgeMessage> {
        let (raw, time) = self
            .pending
            .take()
            .context("no observation recorded for this boundary")?;
        self.exchange(&RobotMessage::Observe {
            episode,
            stage,
            time: Some(time),
            executed: (!executed.is_empty()).then(|| executed.to_vec()),
            raw: Some(Box::new(RawFields::all(&raw))),
            features: None,
        })
    }

    fn take_act(&mut self, reply: BridgeMessage, stage: usize) -> Result<()> {
        match reply {
            BridgeMessage::Act {
                stage: s,
                action,
                strategy,
                ..
            } if s == stage => {
                if stage == SubProcess::FlowControl.position() {
                    self.strategy =
                        strategy.context("the bridge's act after the move names no strategy")?;
                }
                self.act = Some(action);
                Ok(())
            }
            BridgeMessage::Ack { stage: s, .. } if s == stage => Ok(()),
            other => bail!("unexpected reply at stage {stage}: {other:?}"),
        }
    }
}

impl EpisodeIo for RobotClient {
    fn observed(
        &mut self,
        _episode: u64,
        _stage: usize,
        raw: &RawObservation,
        time: f64,
    ) -> Result<(), BoxError> {
        self.pending = Some((*raw, time));
        Ok(())
    }

    fn actions(
        &mut self,
        episode: u64,
        stage: usize,
        _state: &[f64],
    ) -> Result<Vec<f64>, BoxError> {
        if stage == 0 {
            self.strategy = Strategy::Tip;
            let reply = self.observe(episode, 0, &[])?;
            self.take_act(reply, 0)?;
        }
        Ok(self
            .act
            .take()
            .ok_or_else(|| format!("the bridge sent no action for stage {stage}"))?)
    }

    fn strategy(&mut self, _episode: u64, _x2: &[f64]) -> Result<Strategy, BoxError> {
        Ok(self.strategy)
    }

    fn transition(&mut self, t: &Transition) -> Result<(), BoxError> {
        let sub = SubProcess::ALL
            .get(t.stage)
            .ok_or_else(|| format!("a transition of sub-process {}", t.stage))?;
        let boundary = sub.position() + 1;
        let reply = self.observe(t.episode, boundary, &t.a)?;
        self.take_act(reply, boundary)?;
        Ok(())
    }

    fn episode_end(&mut self, s: &EpisodeSummary) -> Result<(), BoxError> {
        let reply = self.exchange(&RobotMessage::EpisodeEnd {
            episode: s.record.episode,
            poured: s.record.poured,
            spilled: s.record.spilled,
            time: Some(s.record.duration),
        })?;
        match reply {
            BridgeMessage::EpisodeDone { episode, .. } if episode == s.record.episode => Ok(()),
            other => Err(format!("unexpected reply to episode_end: {other:?}").into()),
        }
    }
}

/// Runs the configured episodes as a robot of the bridge at `addr`, from the episode the
/// bridge asks for.
pub fn run_as_robot(cfg: &SimConfig, addr: &str, timeout: Duration) -> Result<()> {
    let (mut client, start) = RobotClient::connect(addr, cfg, timeout)?;
    run_episodes(cfg, start, &mut client)
}
