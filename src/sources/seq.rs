//! What the SEQ of a CMML/1 frame means, as a pure state machine (no port,
//! no clock of its own): deliver, count a gap, reject, follow a new
//! numbering, or ask for a resend. The rules are those of
//! docs/protocol-serial.md, "Sequence numbers"; in short, with `e` the SEQ
//! expected next:
//!
//! - `e` itself is delivered.
//! - A step back of at most [`REPEAT_WINDOW`] (or, with acks, into what was
//!   asked for again) is a copy of something delivered: dropped.
//! - Anything else is a *jump*. A jump the host cannot act on is held until
//!   the next frame says what it was: if that frame continues the held one
//!   (a step forward of at most [`GAP_WINDOW`]) the stream goes on from it,
//!   as a counted gap when it was a plausible step forward, as a new
//!   numbering (token session) otherwise; if not, the held frame alone is
//!   rejected, counted and logged. One wild frame never moves `e`.
//! - With acks a step forward within [`GAP_WINDOW`] is go-back-N: `$NAK,e`
//!   and drop until the resend; after [`NAK_ATTEMPTS`] the device is taken
//!   not to have `e` and the stream goes on from the lowest SEQ it did
//!   send after it (a counted gap).
//!
//! A HELLO always starts a new session: a held forward step is then taken
//! as a gap, a held wild frame is rejected.

use std::time::{Duration, Instant};

/// A step back this small is a repeat of a frame already delivered.
pub(crate) const REPEAT_WINDOW: u64 = 16;
/// A step forward at most this large can be lost messages (a gap); a
/// larger one is a wild SEQ or a new numbering. Also the farthest back a
/// go-back-N resend is looked for.
pub(crate) const GAP_WINDOW: u64 = 65_536;
/// NAKs for one SEQ before it is given up as never sent.
pub(crate) const NAK_ATTEMPTS: u32 = 4;
/// A NAK for the same SEQ is not repeated sooner than this on new frames...
const NAK_QUIET: Duration = Duration::from_millis(200);
/// ...and is repeated after this when nothing answers it.
const NAK_REPEAT: Duration = Duration::from_millis(500);

/// One thing to do about a frame.
#[derive(Debug, PartialEq)]
pub enum Step<T> {
    /// Hand `item` on, with its token (`session << 32 | SEQ`).
    Deliver { item: T, token: u64 },
    /// `missing` sequence numbers before the next delivery never arrived.
    Gap { missing: u64 },
    /// A frame whose SEQ fits neither the stream before it nor the one
    /// after it: dropped, to be counted and logged.
    Reject { item: T, seq: u32, expected: u64 },
    /// The device numbers on from `to` without a HELLO (expected `from`):
    /// followed, under a new token session.
    Renumbered { from: u64, to: u32 },
    /// Send `$NAK,seq`.
    Nak(u32),
    /// The device does not resend `seq`: the gap that follows is accepted.
    GaveUp { seq: u32, resume_at: u32 },
}

/// A frame held until the next one says what its jump was.
#[derive(Debug)]
struct Held<T> {
    seq: u32,
    item: T,
    /// A plausible step forward (a gap) rather than a wild SEQ.
    forward: bool,
}

/// The SEQ bookkeeping of one serial source (across port reopenings and
/// device sessions).
#[derive(Debug)]
pub(crate) struct SeqTracker<T> {
    acks: bool,
    session: u64,
    /// Next SEQ expected (u64: after SEQ u32::MAX comes 2^32); `None` until
    /// the first frame of a fresh start.
    expected: Option<u64>,
    held: Option<Held<T>>,
    last_nak: Option<(u32, Instant)>,
    /// NAKs sent for the SEQ in `last_nak`.
    nak_attempts: u32,
    /// The lowest SEQ asked for again in this session: resends start there.
    nak_floor: Option<u64>,
    /// The lowest SEQ seen beyond `expected` while waiting for it.
    lowest_ahead: Option<u32>,
    last_ack: u64,
}

impl<T> SeqTracker<T> {
    /// A tracker resuming after `resume_token` (the highest token journaled
    /// for the open grid), or starting fresh.
    pub fn new(acks: bool, resume_token: Option<u64>) -> SeqTracker<T> {
        SeqTracker {
            acks,
            session: resume_token.map_or(1, |t| (t >> 32).max(1)),
            expected: resume_token.map(|t| (t & 0xFFFF_FFFF) + 1),
            held: None,
            last_nak: None,
            nak_attempts: 0,
            nak_floor: None,
            lowest_ahead: None,
            last_ack: resume_token.unwrap_or(0),
        }
    }

    /// With acks, asks again from after `t` rather than after the resume
    /// token: the journal lost records after `t` (damaged on disk, never
    /// acknowledged), and the device still holds what it was not told was
    /// stored. A `t` of another session, or without acks, changes nothing.
    pub fn resending_after(mut self, t: Option<u64>) -> SeqTracker<T> {
        let Some(t) = t.filter(|t| self.acks && t >> 32 == self.session) else {
            return self;
        };
        let e = (t & 0xFFFF_FFFF) + 1;
        if self.expected.is_some_and(|x| e < x) {
            self.expected = Some(e);
        }
        self
    }

    pub fn token(&self, seq: u32) -> u64 {
        (self.session << 32) | seq as u64
    }

    #[cfg(test)]
    pub(crate) fn expected(&self) -> Option<u64> {
        self.expected
    }

    /// With acks, the `$NAK` to send as soon as the port is open: ask for
    /// everything after what is journaled.
    pub(crate) fn on_open(&mut self, now: Instant) -> Option<u32> {
        let e = self.expected.filter(|_| self.acks)?;
        self.record_nak(e, now);
        Some(e as u32)
    }

    /// The `$ACK` due now that `durable` is on disk, if any.
    pub(crate) fn ack_due(&mut self, durable: u64) -> Option<u32> {
        // Never past what this run delivered: while a resend fills what
        // the journal lost, the durable token (the highest journaled) is
        // ahead of it, and acknowledging it would let the device drop the
        // very messages asked for.
        let delivered = self
            .expected
            .map_or(durable, |e| self.token(0) | e.saturating_sub(1));
        let durable = durable.min(delivered);
        if !self.acks || durable <= self.last_ack || durable >> 32 != self.session {
            return None;
        }
        self.last_ack = durable;
        Some(durable as u32)
    }

    /// A NAK that nothing answered (the resend itself was damaged) is
    /// repeated.
    pub fn poll(&mut self, now: Instant) -> Option<u32> {
        let (e, (n, at)) = (self.expected?, self.last_nak?);
        if e != n as u64 || now.duration_since(at) <= NAK_REPEAT {
            return None;
        }
        self.last_nak = Some((n, now));
        // A repeat is an attempt too: a device whose every resend starts
        // past `e` (it no longer holds `e`) is then given up, not asked
        // forever.
        self.nak_attempts += 1;
        Some(n)
    }

    /// A HELLO with `seq`: a new session. Returns the HELLO's token.
    pub fn hello(&mut self, seq: u32, out: &mut Vec<Step<T>>) -> u64 {
        self.settle_held(|h| h.forward, out);
        self.new_session(seq);
        self.token(seq)
    }

    /// Any other frame.
    pub fn frame(&mut self, seq: u32, item: T, now: Instant, out: &mut Vec<Step<T>>) {
        let s = seq as u64;
        self.settle_held(|h| s > h.seq as u64 && s - h.seq as u64 <= GAP_WINDOW, out);
        self.classify(seq, item, now, out);
    }

    fn new_session(&mut self, seq: u32) {
        self.session += 1;
        self.expected = Some(seq as u64 + 1);
        self.last_ack = self.token(0);
        self.reset_naks();
        self.nak_floor = None;
    }

    fn reset_naks(&mut self) {
        self.last_nak = None;
        self.nak_attempts = 0;
        self.lowest_ahead = None;
    }

    fn deliver(&mut self, seq: u32, item: T, out: &mut Vec<Step<T>>) {
        self.expected = Some(seq as u64 + 1);
        self.reset_naks();
        out.push(Step::Deliver {
            item,
            token: self.token(seq),
        });
    }

    /// The frame after a held one continued it: the stream goes on from it.
    /// Decides the held frame, if any: taken when `continues` says the
    /// stream carries on from it, otherwise rejected as one bad frame.
    fn settle_held(&mut self, continues: impl FnOnce(&Held<T>) -> bool, out: &mut Vec<Step<T>>) {
        let Some(h) = self.held.take() else {
            return;
        };
        if continues(&h) {
            self.take_held(h, out);
        } else {
            out.push(Step::Reject {
                item: h.item,
                seq: h.seq,
                expected: self.expected.unwrap_or(0),
            });
        }
    }

    fn take_held(&mut self, h: Held<T>, out: &mut Vec<Step<T>>) {
        let e = self.expected.unwrap_or(h.seq as u64);
        if h.forward {
            out.push(Step::Gap {
                missing: h.seq as u64 - e,
            });
        } else {
            out.push(Step::Renumbered { from: e, to: h.seq });
            self.new_session(h.seq.wrapping_sub(1));
        }
        self.deliver(h.seq, h.item, out);
    }

    fn hold(&mut self, seq: u32, item: T, forward: bool) {
        self.held = Some(Held { seq, item, forward });
    }

    fn classify(&mut self, seq: u32, item: T, now: Instant, out: &mut Vec<Step<T>>) {
        let Some(e) = self.expected else {
            // A fresh start takes the stream as it comes.
            return self.deliver(seq, item, out);
        };
        let s = seq as u64;
        if s == e {
            return self.deliver(seq, item, out);
        }
        if s < e {
            let back = e - s;
            let asked_again =
                self.acks && back <= GAP_WINDOW && self.nak_floor.is_some_and(|f| s >= f);
            if back > REPEAT_WINDOW && !asked_again {
                self.hold(seq, item, false);
            }
            // Otherwise a copy of something delivered.
            return;
        }
        let ahead = s - e;
        if ahead > GAP_WINDOW {
            return self.hold(seq, item, false);
        }
        if !self.acks {
            return self.hold(seq, item, true);
        }
        self.go_back_n(e, seq, item, now, out);
    }

    /// Acks on, `seq` ahead of `e`: ask for `e` again, or give it up.
    fn go_back_n(&mut self, e: u64, seq: u32, item: T, now: Instant, out: &mut Vec<Step<T>>) {
        self.lowest_ahead = Some(self.lowest_ahead.map_or(seq, |l| l.min(seq)));
        let asked = self.last_nak.is_some_and(|(n, _)| n as u64 == e);
        if asked && self.nak_attempts >= NAK_ATTEMPTS {
            // The device does not have `e`: resume at the lowest SEQ it did
            // send after it, and ask for that unless it is this frame.
            let resume = self.lowest_ahead.unwrap_or(seq);
            out.push(Step::GaveUp {
                seq: e as u32,
                resume_at: resume,
            });
            out.push(Step::Gap {
                missing: resume as u64 - e,
            });
            self.expected = Some(resume as u64);
            self.reset_naks();
            if resume == seq {
                return self.deliver(seq, item, out);
            }
            return self.nak(resume as u64, now, out);
        }
        self.nak(e, now, out);
    }

    /// `$NAK,e`, unless one was sent for `e` a moment ago.
    fn nak(&mut self, e: u64, now: Instant, out: &mut Vec<Step<T>>) {
        let recent = self
            .last_nak
            .is_some_and(|(n, at)| n as u64 == e && now.duration_since(at) < NAK_QUIET);
        if recent {
            return;
        }
        self.nak_attempts = if self.last_nak.is_some_and(|(n, _)| n as u64 == e) {
            self.nak_attempts + 1
        } else {
            1
        };
        self.record_nak(e, now);
        out.push(Step::Nak(e as u32));
    }

    fn record_nak(&mut self, e: u64, now: Instant) {
        self.last_nak = Some((e as u32, now));
        self.nak_floor = Some(self.nak_floor.map_or(e, |f| f.min(e)));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Feeds frames (SEQ, label) and returns what came out, in a readable
    /// form: `D<seq>` delivered, `G<n>` gap, `R<seq>` rejected, `N<seq>`
    /// NAK, `S<to>` new numbering, `U<seq>` given up.
    fn run(t: &mut SeqTracker<u32>, seqs: &[u32], now: Instant) -> Vec<String> {
        let mut out = Vec::new();
        for &s in seqs {
            t.frame(s, s, now, &mut out);
        }
        render(&out)
    }

    #[test]
    fn records_the_journal_lost_are_asked_again_and_not_acknowledged_before_they_come() {
        let now = Instant::now();
        let session = 1u64 << 32;
        // Journaled up to SEQ 40; the records after SEQ 20 were damaged.
        let mut t =
            SeqTracker::<u32>::new(true, Some(session | 40)).resending_after(Some(session | 20));
        assert_eq!(t.on_open(now), Some(21));
        // The durable token is the journal's highest: no ack beyond 20.
        assert_eq!(t.ack_due(session | 40), None);
        let seqs: Vec<u32> = (21..=45).collect();
        let got = run(&mut t, &seqs, now);
        let want: Vec<String> = seqs.iter().map(|s| format!("D{s}")).collect();
        assert_eq!(got, want);
        assert_eq!(t.ack_due(session | 45), Some(45));
        // Without acks nothing changes, nor for another session.
        let t =
            SeqTracker::<u32>::new(false, Some(session | 40)).resending_after(Some(session | 20));
        assert_eq!(t.expected(), Some(41));
        let t = SeqTracker::<u32>::new(true, Some(session | 40)).resending_after(Some(20));
        assert_eq!(t.expected(), Some(41));
    }

    fn render(out: &[Step<u32>]) -> Vec<String> {
        out.iter()
            .map(|s| match s {
                Step::Deliver { item, .. } => format!("D{item}"),
                Step::Gap { missing } => format!("G{missing}"),
                Step::Reject { seq, .. } => format!("R{seq}"),
                Step::Renumbered { to, .. } => format!("S{to}"),
                Step::Nak(s) => format!("N{s}"),
                Step::GaveUp { seq, .. } => format!("U{seq}"),
            })
            .collect()
    }

    fn fresh(acks: bool) -> (SeqTracker<u32>, Instant) {
        let mut t = SeqTracker::new(acks, None);
        let mut out = Vec::new();
        t.hello(1, &mut out);
        assert!(out.is_empty());
        (t, Instant::now())
    }

    #[test]
    fn in_order_frames_are_delivered_with_session_tokens() {
        let (mut t, now) = fresh(false);
        let mut out = Vec::new();
        t.frame(2, 2, now, &mut out);
        t.frame(3, 3, now, &mut out);
        assert_eq!(
            out,
            [
                Step::Deliver {
                    item: 2,
                    token: (2 << 32) | 2
                },
                Step::Deliver {
                    item: 3,
                    token: (2 << 32) | 3
                }
            ]
        );
    }

    #[test]
    fn without_acks_a_wild_frame_is_rejected_and_moves_nothing() {
        let (mut t, now) = fresh(false);
        let got = run(&mut t, &[2, 3, 4_000_000_000, 4, 5], now);
        assert_eq!(got, ["D2", "D3", "R4000000000", "D4", "D5"]);
        // A wild low one too.
        let got = run(&mut t, &[1_000_000, 6, 7], now);
        assert_eq!(got, ["R1000000", "D6", "D7"]);
        assert_eq!(t.expected(), Some(8));
    }

    #[test]
    fn without_acks_a_confirmed_jump_is_a_gap_or_a_new_numbering() {
        let (mut t, now) = fresh(false);
        // Lost 3 and 4: a gap of two, known when 6 follows 5.
        assert_eq!(run(&mut t, &[2, 5, 6], now), ["D2", "G2", "D5", "D6"]);
        // Two gaps in a row each confirm the one before.
        assert_eq!(
            run(&mut t, &[8, 10, 11], now),
            ["G1", "D8", "G1", "D10", "D11"]
        );
        assert_eq!(run(&mut t, &(12..40).collect::<Vec<_>>(), now).len(), 28);
        // Numbering restarted at 1 without HELLO: followed, new session.
        let tok = t.token(0);
        let mut out = Vec::new();
        t.frame(1, 1, now, &mut out);
        assert!(out.is_empty(), "held until the next frame");
        t.frame(2, 2, now, &mut out);
        assert_eq!(render(&out), ["S1", "D1", "D2"]);
        match &out[1] {
            Step::Deliver { token, .. } => assert!(*token > tok),
            s => panic!("{s:?}"),
        }
        // A wild forward SEQ followed by its successor: also a numbering.
        assert_eq!(
            run(&mut t, &[4_000_000_000, 4_000_000_001], now),
            ["S4000000000", "D4000000000", "D4000000001"]
        );
    }

    #[test]
    fn without_acks_repeats_are_dropped() {
        let (mut t, now) = fresh(false);
        assert_eq!(
            run(&mut t, &[2, 3, 3, 4, 2, 5], now),
            ["D2", "D3", "D4", "D5"]
        );
    }

    #[test]
    fn a_hello_takes_a_held_gap_and_rejects_a_held_wild_frame() {
        let (mut t, now) = fresh(false);
        let mut out = Vec::new();
        t.frame(2, 2, now, &mut out);
        t.frame(4, 4, now, &mut out);
        t.hello(1, &mut out);
        assert_eq!(render(&out), ["D2", "G1", "D4"]);
        let mut out = Vec::new();
        t.frame(2, 2, now, &mut out);
        t.frame(3_000_000_000, 0, now, &mut out);
        let tok = t.hello(1, &mut out);
        assert_eq!(render(&out), ["D2", "R3000000000"]);
        assert_eq!(tok, (4 << 32) | 1);
    }

    #[test]
    fn with_acks_a_gap_is_asked_for_again_and_filled() {
        let (mut t, now) = fresh(true);
        assert_eq!(run(&mut t, &[2, 4, 5], now), ["D2", "N3"]);
        // The resend: 3, 4, 5; copies of what we have are dropped.
        assert_eq!(
            run(&mut t, &[3, 4, 5, 3, 4, 6], now),
            ["D3", "D4", "D5", "D6"]
        );
        // Nothing answers: the NAK is repeated after a while, not at once.
        assert_eq!(run(&mut t, &[8], now), ["N7"]);
        assert_eq!(t.poll(now + Duration::from_millis(100)), None);
        assert_eq!(t.poll(now + Duration::from_millis(600)), Some(7));
    }

    #[test]
    fn with_acks_a_seq_the_device_never_had_is_given_up_at_its_next() {
        let (mut t, now) = fresh(true);
        let mut got = run(&mut t, &[2, 4], now);
        // Every resend starts at 4 (the device skipped 3).
        for k in 1..NAK_ATTEMPTS {
            let later = now + NAK_QUIET * (k + 1);
            let mut out = Vec::new();
            t.frame(4, 4, later, &mut out);
            t.frame(7, 7, later, &mut out);
            got.extend(render(&out));
        }
        assert_eq!(
            got,
            ["D2", "N3", "N3", "N3", "N3", "U3", "G1", "N4"],
            "after the last attempt, resume at the lowest SEQ seen after 3"
        );
        assert_eq!(t.expected(), Some(4));
        assert_eq!(run(&mut t, &[4, 5], now), ["D4", "D5"]);
    }

    #[test]
    fn with_acks_a_wild_frame_is_rejected_and_a_renumbering_followed() {
        let (mut t, now) = fresh(true);
        assert_eq!(
            run(&mut t, &[2, 4_000_000_000, 3], now),
            ["D2", "R4000000000", "D3"]
        );
        assert_eq!(
            run(&mut t, &[3_000_000_000, 3_000_000_001], now),
            ["S3000000000", "D3000000000", "D3000000001"]
        );
        // Acks follow the new session only.
        let old = (2u64 << 32) | 3;
        assert_eq!(t.ack_due(old), None);
        assert_eq!(t.ack_due(t.token(3_000_000_001)), Some(3_000_000_001));
        // Back to 1 without HELLO, nothing asked for again: a numbering.
        assert_eq!(run(&mut t, &[1, 2], now), ["S1", "D1", "D2"]);
    }

    #[test]
    fn with_acks_a_resend_from_before_the_last_progress_is_a_copy() {
        let (mut t, now) = fresh(true);
        // NAK 3 twice (the first resend was slow); both resends arrive.
        let mut got = run(&mut t, &[2, 5], now);
        assert_eq!(t.poll(now + Duration::from_secs(1)), Some(3));
        got.extend(run(&mut t, &(3..60).chain(3..60).collect::<Vec<_>>(), now));
        assert_eq!(got.len(), 2 + 57, "{got:?}");
        assert_eq!(t.expected(), Some(60));
    }

    #[test]
    fn a_resumed_tracker_asks_for_the_next_seq_on_open_and_acks_its_session() {
        let mut t: SeqTracker<u32> = SeqTracker::new(true, Some((3 << 32) | 41));
        let now = Instant::now();
        assert_eq!(t.on_open(now), Some(42));
        assert_eq!(t.ack_due((3 << 32) | 41), None, "already acknowledged");
        assert_eq!(run(&mut t, &[42], now), ["D42"]);
        assert_eq!(t.ack_due((3 << 32) | 42), Some(42));
        let mut off: SeqTracker<u32> = SeqTracker::new(false, Some((3 << 32) | 41));
        assert_eq!(off.on_open(now), None);
        assert_eq!(off.ack_due((3 << 32) | 42), None);
    }
}
