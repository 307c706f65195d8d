//! Plain point lists for controllers that cannot speak CMML/1: one point per
//! line (`x y z`, `x,y,z` or `x;y;z`), lattice indices assigned from the
//! configured lattice and scan order; a grid ends after nu·nv points or an
//! idle gap. Without sequence numbers or acknowledgements a lost line cannot
//! be detected except by the count, so an early end is an incomplete grid.
//!
//! A line of three numbers one of which is not finite (`nan`, `inf`) is a
//! point that cannot be used: it takes its lattice node (which stays empty)
//! so the points after it stay on theirs, and is counted as rejected. Any
//! other line that is not a point takes no node. Coordinates are mm (the
//! lists declare no units).

use super::events::Event;
use super::stream::{self, LineHandler, Opener, Stream};
use crate::protocol::cmml::ScanOrder;
use crate::protocol::xyz_format::PointFormat;
pub use crate::protocol::xyz_format::XyzLine;
use crate::runtime::Shared;
use std::path::PathBuf;
use std::sync::mpsc::SyncSender;
use std::sync::Arc;
use std::time::{Duration, Instant};

pub(crate) struct XyzSource {
    /// The line format (`format`, `separator`, `decimal`, `scale`).
    pub format: PointFormat,
    pub(crate) skip_header: usize,
    pub nu: u32,
    pub nv: u32,
    pub order: ScanOrder,
    pub(crate) idle_gap: Duration,
    pub shared: Arc<Shared>,
    pub(crate) tx: SyncSender<Event>,
    /// Where the next grid id is kept across restarts.
    pub(crate) grid_counter: PathBuf,
}

/// Reads `x y z` with the given (or any common) separator.
pub(crate) fn parse_xyz_line(line: &str, sep: Option<char>) -> XyzLine {
    let format = PointFormat {
        separator: sep,
        ..PointFormat::default()
    };
    format.parse(line)
}

/// Parses `x y z` with the given (or any common) separator; `None` unless
/// it is a usable point.
pub fn parse_xyz(line: &str, sep: Option<char>) -> Option<[f64; 3]> {
    match parse_xyz_line(line, sep) {
        XyzLine::Point(p) => Some(p),
        _ => None,
    }
}

struct Grid {
    id: u32,
    next: usize,
    header_left: usize,
    last: Instant,
}

/// What the source keeps across port reopenings.
#[derive(Default)]
struct Lists {
    grid: Option<Grid>,
    token: u64,
    /// Bytes after the last end of line.
    pending: Vec<u8>,
}

impl XyzSource {
    /// The next grid id, kept on disk before it is used; `None` when the
    /// daemon stops while the counter cannot be written.
    fn next_grid_id(&self) -> Option<u32> {
        super::grid_counter::take_retrying(&self.grid_counter, &self.shared)
    }

    fn total(&self) -> usize {
        self.nu as usize * self.nv as usize
    }

    fn send(&self, ev: Event) {
        let _ = self.tx.send(ev);
    }

    /// Ends a grid, announcing every lattice node as sent.
    fn end_grid(&self, st: &mut Lists) {
        if let Some(g) = st.grid.take() {
            st.token += 1;
            self.send(Event::GridEnded {
                grid_id: g.id,
                n_points: Some(self.nu * self.nv),
                token: st.token,
            });
        }
    }

    /// Reads the link `opener` opens (a serial port or a TCP connection)
    /// until the daemon stops.
    pub fn run(self, mut opener: Opener) {
        let shared = self.shared.clone();
        let mut session = ListSession {
            source: &self,
            st: Lists::default(),
        };
        stream::run(&mut opener, &shared, &mut session);
    }

    /// One line: a controller header line, a point (usable or not) on the
    /// next node, or a rejected line.
    fn on_line(&self, text: &str, st: &mut Lists) {
        if text.is_empty() {
            return;
        }
        let Some(g) = self.grid(st) else {
            return;
        };
        g.last = Instant::now();
        if g.header_left > 0 {
            g.header_left -= 1;
            return;
        }
        let parsed = self.format.parse(text);
        if parsed == XyzLine::NotAPoint {
            self.send(Event::Rejected {
                reason: format!(
                    "not a point: {:?}",
                    text.chars().take(60).collect::<String>()
                ),
            });
            return;
        }
        let (i, j) = self.order.node(g.next, self.nv as usize);
        let (id, i, j) = (g.id, i as u32, j as u32);
        g.next += 1;
        let done = g.next == self.total();
        st.token += 1;
        let token = st.token;
        self.send(match parsed {
            XyzLine::Point(xyz) => Event::Point {
                grid_id: id,
                i,
                j,
                xyz,
                token,
            },
            _ => Event::PointRejected {
                grid_id: id,
                i,
                j,
                reason: format!(
                    "non-finite coordinate in {:?}",
                    text.chars().take(60).collect::<String>()
                ),
                token,
            },
        });
        if done {
            self.end_grid(st);
        }
    }

    /// The grid being filled, begun (announced) on its first line; `None`
    /// when the daemon stops before its id could be kept.
    fn grid<'a>(&self, st: &'a mut Lists) -> Option<&'a mut Grid> {
        if st.grid.is_none() {
            let id = self.next_grid_id()?;
            st.token += 1;
            self.send(Event::GridStarted {
                grid_id: id,
                nu: self.nu,
                nv: self.nv,
                part: crate::protocol::part::PartId::device(),
                token: st.token,
            });
            st.grid = Some(Grid {
                id,
                next: 0,
                header_left: self.skip_header,
                last: Instant::now(),
            });
        }
        st.grid.as_mut()
    }

    /// An idle gap ends the grid early: the full lattice is announced, so
    /// the missing points make it incomplete.
    fn check_idle(&self, st: &mut Lists) {
        let Some(g) = &st.grid else {
            return;
        };
        if g.last.elapsed() < self.idle_gap {
            return;
        }
        tracing::warn!(
            grid = g.id,
            points = g.next,
            of = self.total(),
            "idle gap: grid ended early"
        );
        self.end_grid(st);
    }
}

/// The source and what it keeps across reopenings, as the stream loop
/// drives them.
struct ListSession<'a> {
    source: &'a XyzSource,
    st: Lists,
}

impl LineHandler for ListSession<'_> {
    fn on_open(&mut self, _: &mut Stream) -> std::io::Result<()> {
        // A partial line from before the reopening is no point.
        self.st.pending.clear();
        Ok(())
    }

    fn on_bytes(&mut self, bytes: &[u8], _: &mut Stream) -> Result<(), String> {
        let st = &mut self.st;
        st.pending.extend_from_slice(bytes);
        while let Some(pos) = st.pending.iter().position(|&b| b == b'\n') {
            let line: Vec<u8> = st.pending.drain(..=pos).collect();
            let text = String::from_utf8_lossy(&line);
            self.source.on_line(text.trim(), st);
        }
        if st.pending.len() > 4096 {
            st.pending.clear();
            self.source.send(Event::Rejected {
                reason: "over-long line".into(),
            });
        }
        Ok(())
    }

    fn on_tick(&mut self, _: &mut Stream) -> Result<(), String> {
        self.source.check_idle(&mut self.st);
        Ok(())
    }

    fn grid_open(&self) -> bool {
        self.st.grid.is_some()
    }
}

#[cfg(test)]
mod tests {
    use super::{parse_xyz, parse_xyz_line, Lists, XyzLine, XyzSource};
    use crate::config::Config;
    use crate::protocol::cmml::ScanOrder;
    use crate::runtime::Shared;
    use crate::sources::Event;
    use std::sync::Arc;
    use std::time::Duration;

    #[test]
    fn no_grid_is_begun_under_an_id_the_counter_could_not_keep() {
        let dir =
            std::env::temp_dir().join(format!("freeformd-xyz-counter-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        // The counter's directory is a file: no write there can succeed.
        let blocked = dir.join("state");
        std::fs::write(&blocked, b"not a directory").unwrap();
        let counter = blocked.join("xyz-next-grid");
        let (tx, rx) = std::sync::mpsc::sync_channel(16);
        let src = XyzSource {
            format: Default::default(),
            skip_header: 0,
            nu: 2,
            nv: 2,
            order: ScanOrder::Raster,
            idle_gap: Duration::from_secs(60),
            shared: Arc::new(Shared::new(Config::default())),
            tx,
            grid_counter: counter.clone(),
        };
        let reader = std::thread::spawn(move || {
            let mut st = Lists::default();
            src.on_line("1 2 3", &mut st);
            src.on_line("1 2 4", &mut st);
        });
        std::thread::sleep(Duration::from_millis(500));
        assert!(
            rx.try_recv().is_err(),
            "a grid was begun under an id that was not kept"
        );
        std::fs::remove_file(&blocked).unwrap();
        std::fs::create_dir_all(&blocked).unwrap();
        let first = rx.recv_timeout(Duration::from_secs(20)).unwrap();
        assert!(
            matches!(first, Event::GridStarted { grid_id: 1, .. }),
            "{first:?}"
        );
        reader.join().unwrap();
        assert_eq!(std::fs::read_to_string(&counter).unwrap().trim(), "2");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn parses_common_point_list_forms() {
        assert_eq!(parse_xyz("1.5 -2 3e-3", None), Some([1.5, -2.0, 0.003]));
        assert_eq!(parse_xyz(" 1.5,\t-2 , 3 ", None), Some([1.5, -2.0, 3.0]));
        assert_eq!(parse_xyz("1;2;3", None), Some([1.0, 2.0, 3.0]));
        assert_eq!(parse_xyz("1|2|3", Some('|')), Some([1.0, 2.0, 3.0]));
        assert_eq!(parse_xyz("X Y Z", None), None);
        assert_eq!(parse_xyz("1 2", None), None);
        assert_eq!(parse_xyz("1 2 NaN", None), None);
        assert_eq!(parse_xyz("1 2 3 4", None), None);
        assert_eq!(
            parse_xyz_line("1 2 3", None),
            XyzLine::Point([1.0, 2.0, 3.0])
        );
        assert!(matches!(
            parse_xyz_line("1 2 NaN", None),
            XyzLine::NonFinite(p) if p[2].is_nan()
        ));
        assert!(matches!(
            parse_xyz_line("-inf,2,3", None),
            XyzLine::NonFinite([x, ..]) if x == f64::NEG_INFINITY
        ));
        assert_eq!(parse_xyz_line("probe retract", None), XyzLine::NotAPoint);
    }
}
