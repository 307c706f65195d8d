//! The TCP link to the server: tags, the line splitter, the open
//! transactions (one pipelined), timeouts and the emergency-stop episode.

use super::{End, IppSource, Op};
use crate::protocol::ipp::{
    format_command, parse_response, ErrorReply, LineSplitter, Reply, Tag, Tags,
};
use crate::sources::events::Event;
use crate::util::episode::Episode;
use crate::util::text::escaped;
use std::collections::VecDeque;
use std::io::{Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

/// How a transaction ended.
pub(super) enum Outcome {
    Ok(Vec<String>),
    Err(ErrorReply),
}

/// A transaction the server has not completed.
pub(super) struct Open {
    pub(super) tag: Tag,
    pub(super) command: String,
    pub(super) op: Option<Op>,
    pub(super) acked: bool,
    pub(super) sent: Instant,
    pub(super) data: Vec<String>,
    pub(super) errors: Vec<ErrorReply>,
}

/// A completed transaction.
pub(super) struct Done {
    pub(super) op: Option<Op>,
    pub(super) data: Vec<String>,
    pub(super) errors: Vec<ErrorReply>,
}

/// The TCP link: tags, the line splitter and the open transactions.
pub(super) struct Link {
    pub(super) sock: TcpStream,
    pub(super) splitter: LineSplitter,
    pub(super) lines: VecDeque<String>,
    pub(super) tags: Tags,
    pub(super) last_tag: u32,
    pub(super) timeout: Duration,
    pub(super) open: VecDeque<Open>,
    /// An emergency stop was reported and not yet cleared.
    pub(super) estop: bool,
    /// The stop reports (unsolicited, or commands refused with 0500) of
    /// one emergency stop: logged once, counted, the count logged when
    /// the machine is released or the link ends.
    pub(super) stops: Episode,
}

impl Drop for Link {
    fn drop(&mut self) {
        if let Some(reports) = self.stops.end() {
            tracing::info!(reports, "emergency stop reports while the link was up");
        }
    }
}

impl Link {
    pub(super) fn connect(address: &str, timeout: Duration, last_tag: u32) -> Result<Link, End> {
        let address = if address.contains(':') {
            address.to_string()
        } else {
            format!("{address}:1294")
        };
        let addr = address
            .to_socket_addrs()
            .map_err(|e| End::Link(format!("cannot resolve {address}: {e}")))?
            .next()
            .ok_or_else(|| End::Link(format!("{address} resolves to no address")))?;
        let sock = TcpStream::connect_timeout(&addr, timeout)
            .map_err(|e| End::Link(format!("cannot connect to {address}: {e}")))?;
        sock.set_nodelay(true)?;
        sock.set_read_timeout(Some(Duration::from_millis(50)))?;
        Ok(Link {
            sock,
            splitter: LineSplitter::default(),
            lines: VecDeque::new(),
            tags: Tags::after(last_tag),
            last_tag,
            timeout,
            open: VecDeque::new(),
            estop: false,
            stops: Episode::new(Duration::from_secs(10)),
        })
    }

    pub(super) fn tags_used(&self) -> u32 {
        self.last_tag
    }

    pub(super) fn send(&mut self, method: &str, op: Option<Op>) -> Result<(), End> {
        let tag = self.tags.for_method(method);
        if let Tag::Command(n) = tag {
            self.last_tag = n;
        }
        tracing::debug!(%tag, method, "I++ send");
        self.sock
            .write_all(format_command(tag, method).as_bytes())?;
        self.open.push_back(Open {
            tag,
            command: method.to_string(),
            op,
            acked: false,
            sent: Instant::now(),
            data: Vec::new(),
            errors: Vec::new(),
        });
        Ok(())
    }

    /// One command on its own, to its `%`.
    pub(super) fn transact(&mut self, method: &str, src: &IppSource) -> Result<Outcome, End> {
        self.send(method, None)?;
        loop {
            if let Some(d) = self.next_completion(src)? {
                return Ok(match d.errors.into_iter().find(|e| e.severity >= 2) {
                    Some(e) => Outcome::Err(e),
                    None => Outcome::Ok(d.data),
                });
            }
        }
    }

    /// Reads lines until a transaction completes (`Some`) or a short wait
    /// passes (`None`); a command without `&` or `%` in time is an error.
    pub(super) fn next_completion(&mut self, src: &IppSource) -> Result<Option<Done>, End> {
        let Some(line) = self.next_line(src)? else {
            if let Some(o) = self.open.front() {
                if o.sent.elapsed() > self.timeout && !(self.estop && o.acked) {
                    let what = if o.acked { "%" } else { "&" };
                    return Err(End::Link(format!(
                        "no {what} for {} {} within {} ms",
                        o.tag,
                        o.command,
                        self.timeout.as_millis()
                    )));
                }
            }
            if src.stopping() && self.open.is_empty() {
                return Err(End::Shutdown);
            }
            return Ok(None);
        };
        let r = match parse_response(&line) {
            Ok(r) => r,
            Err(e) => {
                tracing::debug!(line = %escaped(&line), error = %escaped(&e), "I++ line refused");
                src.send(Event::Rejected {
                    reason: format!("I++ line: {e}"),
                });
                return Ok(None);
            }
        };
        if r.tag == Tag::Unsolicited {
            self.unsolicited(r.reply);
            return Ok(None);
        }
        let Some(pos) = self.open.iter().position(|o| o.tag == r.tag) else {
            tracing::warn!(line = %escaped(&line), "I++ reply for no open command: ignored");
            return Ok(None);
        };
        let o = &mut self.open[pos];
        match r.reply {
            Reply::Ack => {
                o.acked = true;
                o.sent = Instant::now();
            }
            Reply::Data(d) => o.data.push(d),
            Reply::Error(e) => {
                // An emergency stop refuses every command until released:
                // one line for the episode, not one per refusal.
                if e.code != 500 || self.stops.begins() {
                    log_error(&o.command, &e);
                }
                if e.code == 500 {
                    self.estop = true;
                }
                o.errors.push(e);
            }
            Reply::Done => {
                let Some(o) = self.open.remove(pos) else {
                    return Ok(None);
                };
                return Ok(Some(Done {
                    op: o.op,
                    data: o.data,
                    errors: o.errors,
                }));
            }
        }
        Ok(None)
    }

    pub(super) fn unsolicited(&mut self, reply: Reply) {
        match reply {
            Reply::Error(e) => {
                if e.severity >= 3 {
                    self.estop = true;
                    if self.stops.begins() {
                        tracing::error!(severity = e.severity, code = e.code, text = %escaped(&e.text), "I++ server: the machine stopped (unsolicited); further stop reports are counted until it is released");
                    }
                } else {
                    tracing::warn!(severity = e.severity, code = e.code, text = %escaped(&e.text), "I++ server event");
                }
            }
            Reply::Data(d) => {
                tracing::info!(data = %escaped(&d), "I++ server event (manual hit or key): ignored")
            }
            _ => {}
        }
    }

    pub(super) fn next_line(&mut self, src: &IppSource) -> Result<Option<String>, End> {
        if let Some(l) = self.lines.pop_front() {
            return Ok(Some(l));
        }
        let mut buf = [0u8; 16384];
        match self.sock.read(&mut buf) {
            Ok(0) => return Err(End::Link("the server closed the connection".into())),
            Ok(n) => {
                for l in self.splitter.push(&buf[..n]) {
                    match l {
                        Ok(l) => self.lines.push_back(l),
                        Err(e) => {
                            tracing::warn!(error = %escaped(&e), "I++ line refused");
                            src.send(Event::Rejected {
                                reason: format!("I++ line: {e}"),
                            });
                        }
                    }
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(e) => return Err(e.into()),
        }
        Ok(self.lines.pop_front())
    }
}

fn log_error(command: &str, e: &ErrorReply) {
    let cmd = command.split('(').next().unwrap_or(command);
    match e.severity {
        0 | 1 => {
            tracing::info!(command = %escaped(cmd), severity = e.severity, code = e.code, text = %escaped(&e.text), "I++ server note")
        }
        _ => {
            tracing::warn!(command = %escaped(cmd), severity = e.severity, code = e.code, text = %escaped(&e.text), "I++ server error")
        }
    }
}
