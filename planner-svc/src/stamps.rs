//! Which input stamps to believe. A sender's stamps are on its own clock (the vehicle's or the
//! simulator's), which the service cannot read, so the guard learns it: the offset from the service's
//! monotonic clock to the sender's, taken from the stamps as they arrive (the largest offset seen, the
//! least delayed message's). Against that estimate a stamp is
//! - in the future: further ahead than `future_tolerance` (refused, `future`);
//! - out of order: behind the last one taken, by at most `restart_gap` (refused, `out_of_order`);
//! - a jump: further back than `restart_gap`, or in the future. One such message is a stray (a replay, a
//!   wrong clock) and is refused (`future` or `clock_jump`); when [`CONFIRMATIONS`] in a row agree on a new
//!   clock (each later than the one before, none ahead of it by more than the tolerance), the sender
//!   restarted or its clock was reset: the guard takes the new clock (`peer_clock_reset`) and the message.
//!
//! So one stray stamp never locks a sender out, and a real restart costs [`CONFIRMATIONS`] - 1 messages.

/// Messages in a row on a new clock that make the guard take it.
pub const CONFIRMATIONS: u32 = 3;

/// What the guard says of a stamp.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Take the message.
    Take,
    /// Take the message: the sender's clock was reset (it restarted), and the guard follows it.
    Reset,
    /// Refuse the message, for this reason code.
    Refuse(&'static str),
}

/// A sender's clock as the guard knows it.
#[derive(Debug, Clone, Copy)]
struct Clock {
    /// Sender stamp less the service's clock, ns.
    offset: i128,
    /// The last stamp taken on this clock.
    last: u64,
    /// Messages that agreed on it (for a candidate clock).
    seen: u32,
}

impl Clock {
    fn new(stamp: u64, offset: i128) -> Self {
        Self { offset, last: stamp, seen: 1 }
    }

    /// Whether `stamp` (whose offset is `offset`) goes on from this clock: no earlier than its last stamp
    /// less `behind`, and not ahead of it by more than `ahead`.
    fn agrees(&self, stamp: u64, offset: i128, ahead: i128, behind: u64) -> bool {
        offset - self.offset <= ahead && stamp.saturating_add(behind) >= self.last
    }

    fn advance(&mut self, stamp: u64, offset: i128) {
        self.offset = self.offset.max(offset);
        self.last = self.last.max(stamp);
        self.seen += 1;
    }
}

/// The stamps of one input stream (one sender's ego states, say).
#[derive(Debug, Clone)]
pub struct StampGuard {
    future_tolerance_ns: i128,
    restart_gap_ns: u64,
    clock: Option<Clock>,
    candidate: Option<Clock>,
}

impl StampGuard {
    /// A guard with the tolerances the service's settings give, ns.
    pub fn new(future_tolerance_ns: u64, restart_gap_ns: u64) -> Self {
        Self { future_tolerance_ns: i128::from(future_tolerance_ns), restart_gap_ns, clock: None, candidate: None }
    }

    /// Judges `stamp`, arriving at `now_ns` on the service's monotonic clock.
    pub fn check(&mut self, stamp: u64, now_ns: u64) -> Verdict {
        let offset = i128::from(stamp) - i128::from(now_ns);
        let Some(clock) = &mut self.clock else {
            self.clock = Some(Clock::new(stamp, offset));
            return Verdict::Take;
        };
        if clock.agrees(stamp, offset, self.future_tolerance_ns, self.restart_gap_ns) {
            self.candidate = None;
            if stamp < clock.last {
                return Verdict::Refuse("out_of_order");
            }
            clock.advance(stamp, offset);
            return Verdict::Take;
        }
        let code = if offset - clock.offset > self.future_tolerance_ns { "future" } else { "clock_jump" };
        match &mut self.candidate {
            Some(candidate)
                if stamp > candidate.last && candidate.agrees(stamp, offset, self.future_tolerance_ns, 0) =>
            {
                candidate.advance(stamp, offset);
                if candidate.seen >= CONFIRMATIONS {
                    self.clock = self.candidate.take();
                    return Verdict::Reset;
                }
            }
            _ => self.candidate = Some(Clock::new(stamp, offset)),
        }
        Verdict::Refuse(code)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn guard() -> StampGuard {
        StampGuard::new(50 * MS, 1_000 * MS)
    }

    #[test]
    fn a_stream_in_order_is_taken_and_a_late_one_refused() {
        let mut g = guard();
        // The sender's clock starts anywhere: here 5 s ahead of ours.
        for k in 0..10 {
            assert_eq!(g.check(5_000 * MS + k * 10 * MS, k * 10 * MS), Verdict::Take);
        }
        assert_eq!(g.check(5_050 * MS, 100 * MS), Verdict::Refuse("out_of_order"));
        // A sender whose clock runs a little faster than ours is followed.
        assert_eq!(g.check(5_100 * MS + 40 * MS, 110 * MS), Verdict::Take);
        assert_eq!(g.check(5_100 * MS + 80 * MS, 120 * MS), Verdict::Take);
    }

    #[test]
    fn one_future_stamp_is_refused_and_the_next_real_one_taken() {
        let mut g = guard();
        assert_eq!(g.check(1_000 * MS, 0), Verdict::Take);
        assert_eq!(g.check(1_000 * MS + 3_600_000 * MS, 10 * MS), Verdict::Refuse("future"));
        assert_eq!(g.check(1_020 * MS, 20 * MS), Verdict::Take);
        // Strays in a row that do not agree among themselves, or repeat one stamp, never make a clock.
        for k in 0..10u64 {
            assert_eq!(g.check(1, (25 + k) * MS), Verdict::Refuse("clock_jump"));
        }
        for k in 0..10u64 {
            let stray = if k % 2 == 0 { u64::MAX / 2 } else { 10_000_000 * MS };
            assert_ne!(g.check(stray - k, (30 + k) * MS), Verdict::Reset);
        }
        assert_eq!(g.check(1_140 * MS, 140 * MS), Verdict::Take);
    }

    #[test]
    fn a_sender_that_restarts_with_its_clock_reset_is_followed() {
        let mut g = guard();
        for k in 0..5 {
            assert_eq!(g.check(90_000 * MS + k * 10 * MS, k * 10 * MS), Verdict::Take);
        }
        // Back to 0: refused while unconfirmed, then followed.
        assert_eq!(g.check(0, 60 * MS), Verdict::Refuse("clock_jump"));
        assert_eq!(g.check(10 * MS, 70 * MS), Verdict::Refuse("clock_jump"));
        assert_eq!(g.check(20 * MS, 80 * MS), Verdict::Reset);
        assert_eq!(g.check(30 * MS, 90 * MS), Verdict::Take);
        assert_eq!(g.check(90_050 * MS, 100 * MS), Verdict::Refuse("future"), "the old clock is gone");
        // A clock stepped forward (an NTP step) is followed the same way.
        for k in 0..CONFIRMATIONS as u64 - 1 {
            assert_eq!(g.check(7_200_000 * MS + k * 10 * MS, (110 + 10 * k) * MS), Verdict::Refuse("future"));
        }
        assert_eq!(g.check(7_200_000 * MS + 50 * MS, 140 * MS), Verdict::Reset);
    }
}
