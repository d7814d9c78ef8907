//! The TCP side: one robot connection at a time (a second is told `busy` and closed),
//! lines of at most [`MAX_LINE_BYTES`], a silent robot timed out, and the bus serviced
//! while the robot thinks. A dropped connection aborts the episode in progress; the next
//! connection starts at the next episode.

use crate::session::{Progress, Session};
use anyhow::{Context, Result};
use std::io::{ErrorKind, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::time::{Duration, Instant};
use tasklevel_episode::EpisodePeer;
use tasklevel_episode::robot::{BridgeMessage, ErrorCode, MAX_LINE_BYTES, Refusal, to_line};

/// How often the server looks at the listener, the robot and the bus.
const TICK: Duration = Duration::from_millis(20);

/// Reads newline-terminated lines from a non-blocking stream, refusing long ones.
#[derive(Debug, Default)]
struct LineBuffer {
    buf: Vec<u8>,
    /// Dropping the rest of a line that was too long.
    skipping: bool,
}

/// One thing read from the robot.
#[derive(Debug, PartialEq)]
enum Input {
    Line(String),
    /// A line longer than the limit (its bytes are dropped up to the next newline).
    TooLong,
    NotUtf8,
}

impl LineBuffer {
    /// Appends `bytes` and returns every complete input.
    fn push(&mut self, bytes: &[u8]) -> Vec<Input> {
        let mut out = Vec::new();
        for &b in bytes {
            if b == b'\n' {
                if self.skipping {
                    self.skipping = false;
                } else {
                    let raw = std::mem::take(&mut self.buf);
                    let raw = raw.strip_suffix(b"\r").unwrap_or(&raw).to_vec();
                    match String::from_utf8(raw) {
                        Ok(s) if s.trim().is_empty() => {}
                        Ok(s) => out.push(Input::Line(s)),
                        Err(_) => out.push(Input::NotUtf8),
                    }
                }
                self.buf.clear();
            } else if !self.skipping {
                self.buf.push(b);
                if self.buf.len() > MAX_LINE_BYTES {
                    self.buf.clear();
                    self.skipping = true;
                    out.push(Input::TooLong);
                }
            }
        }
        out
    }
}

fn send(stream: &mut TcpStream, m: &BridgeMessage) -> std::io::Result<()> {
    let mut line = to_line(m);
    line.push('\n');
    stream.write_all(line.as_bytes())?;
    stream.flush()
}

/// Tells a second robot that one is connected already, and closes its connection.
fn turn_away(mut stream: TcpStream, robot: &str) {
    let _ = stream.set_nonblocking(false);
    let _ = stream.set_write_timeout(Some(Duration::from_secs(1)));
    let r = Refusal::line(
        ErrorCode::Busy,
        format!("another robot ({robot}) is connected; one robot at a time"),
    );
    let _ = send(&mut stream, &r.reply());
    tracing::warn!(peer = ?stream.peer_addr().ok(), "refused a second robot connection");
}

/// Whether the robot has closed `stream` (nothing more to read, end of stream).
fn closed(stream: &TcpStream) -> bool {
    let mut b = [0u8; 1];
    if stream.set_nonblocking(true).is_err() {
        return false;
    }
    let gone = matches!(stream.peek(&mut b), Ok(0));
    let _ = stream.set_nonblocking(false);
    gone
}

/// Serves robots until the run's episodes are done.
pub fn serve(
    listener: &TcpListener,
    session: &mut Session,
    peer: &mut dyn EpisodePeer,
    robot_timeout: Duration,
) -> Result<()> {
    listener
        .set_nonblocking(true)
        .context("setting the listener non-blocking")?;
    let mut next: Option<TcpStream> = None;
    loop {
        let accepted = match next.take() {
            Some(s) => Ok(s),
            None => listener.accept().map(|(s, _)| s),
        };
        match accepted {
            Ok(stream) => {
                tracing::info!(peer = ?stream.peer_addr().ok(), "robot connection");
                match serve_connection(listener, stream, session, peer, robot_timeout)? {
                    Ended::Disconnected => {}
                    Ended::Replaced(s) => next = Some(s),
                    Ended::RunComplete | Ended::Stopped => return Ok(()),
                }
            }
            Err(e) if e.kind() == ErrorKind::WouldBlock => {
                if !peer.idle()? {
                    return Ok(());
                }
                std::thread::sleep(TICK);
            }
            Err(e) => return Err(e).context("accepting a robot connection"),
        }
    }
}

/// How a connection ended.
#[derive(Debug)]
enum Ended {
    /// The robot left, broke the connection or was timed out.
    Disconnected,
    /// The robot left and a new connection (this one) was already waiting.
    Replaced(TcpStream),
    /// The run's last episode ended.
    RunComplete,
    /// The process was asked to stop.
    Stopped,
}

/// Serves one connection.
fn serve_connection(
    listener: &TcpListener,
    mut stream: TcpStream,
    session: &mut Session,
    peer: &mut dyn EpisodePeer,
    robot_timeout: Duration,
) -> Result<Ended> {
    stream.set_nonblocking(false)?;
    stream.set_read_timeout(Some(TICK))?;
    stream.set_nodelay(true)?;
    let mut lines = LineBuffer::default();
    let mut last_heard = Instant::now();
    let mut chunk = [0u8; 4096];
    let outcome = loop {
        if let Ok((other, _)) = listener.accept() {
            // A robot that reconnects at once may be accepted before its old connection's
            // end is read: look before turning it away.
            if closed(&stream) {
                tracing::info!("robot reconnected");
                break Ended::Replaced(other);
            }
            turn_away(other, session.robot());
        }
        let n = match stream.read(&mut chunk) {
            Ok(0) => {
                tracing::info!("robot closed the connection");
                break Ended::Disconnected;
            }
            Ok(n) => n,
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                if last_heard.elapsed() > robot_timeout {
                    let r = Refusal::line(
                        ErrorCode::Timeout,
                        format!(
                            "nothing heard for {:.0} s; closing the connection",
                            robot_timeout.as_secs_f64()
                        ),
                    );
                    let _ = send(&mut stream, &r.reply());
                    tracing::warn!("robot silent too long: connection closed");
                    break Ended::Disconnected;
                }
                if !peer.idle()? {
                    break Ended::Stopped;
                }
                continue;
            }
            Err(e) => {
                tracing::warn!(error = %e, "robot connection broke");
                break Ended::Disconnected;
            }
        };
        last_heard = Instant::now();
        let mut complete = false;
        for input in lines.push(&chunk[..n]) {
            let (reply, progress) = match input {
                Input::Line(l) => session.handle_line(&l, peer)?,
                Input::TooLong => (
                    Refusal::line(
                        ErrorCode::LineTooLong,
                        format!("a line has at most {MAX_LINE_BYTES} bytes"),
                    )
                    .reply(),
                    Progress::None,
                ),
                Input::NotUtf8 => (
                    Refusal::line(ErrorCode::NotJson, "the line is not UTF-8").reply(),
                    Progress::None,
                ),
            };
            if let Err(e) = send(&mut stream, &reply) {
                tracing::warn!(error = %e, "could not answer the robot");
                break;
            }
            complete |= progress == Progress::RunComplete;
        }
        if complete {
            break Ended::RunComplete;
        }
    };
    session.disconnect(peer)?;
    Ok(outcome)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_are_split_and_long_ones_refused_once() {
        let mut b = LineBuffer::default();
        assert_eq!(
            b.push(b"{\"a\":1}\r\n{\"b\""),
            vec![Input::Line("{\"a\":1}".into())]
        );
        assert_eq!(b.push(b":2}\n\n"), vec![Input::Line("{\"b\":2}".into())]);
        let long = vec![b'x'; MAX_LINE_BYTES + 10];
        assert_eq!(b.push(&long), vec![Input::TooLong]);
        assert_eq!(b.push(b"yyy\nok\n"), vec![Input::Line("ok".into())]);
        assert_eq!(b.push(&[0xff, b'\n']), vec![Input::NotUtf8]);
    }
}
