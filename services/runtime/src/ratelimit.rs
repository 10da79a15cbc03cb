//! Rate-limited logging: one line per reason per period, saying how many were held back.
//!
//! A warning that fires per frame or per sample (a refused state, a rejected command) would
//! write one line per event under a flood (megabytes a second). Each reason gets its own
//! [`RateLimit`]; the caller logs only when [`RateLimit::allow`] says so, and adds the count
//! of events held back since its last line. Time is injected, nothing allocates.
//!
//! ```
//! use gecko_runtime::ratelimit::RateLimit;
//! let mut refused = RateLimit::per_second();
//! assert_eq!(refused.allow(0), Some(0)); // the first event is logged
//! assert_eq!(refused.allow(1_000), None); // held back, counted
//! assert_eq!(refused.allow(2_000), None);
//! assert_eq!(refused.allow(1_000_000_000), Some(2)); // a second later: "2 more since"
//! ```

/// One second \[ns\]: the default period.
pub const SECOND_NS: u64 = 1_000_000_000;

/// Allows one event per period and counts the others.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RateLimit {
    period_ns: u64,
    /// When the next line may be written (`None`: no line yet).
    next_ns: Option<u64>,
    suppressed: u64,
}

impl RateLimit {
    /// One line per `period_ns`.
    pub const fn new(period_ns: u64) -> Self {
        RateLimit {
            period_ns,
            next_ns: None,
            suppressed: 0,
        }
    }

    /// One line per second.
    pub const fn per_second() -> Self {
        Self::new(SECOND_NS)
    }

    /// An event at `now_ns`: `Some(n)` if it may be logged, `n` being the events held back
    /// since the last line; `None` if it is held back (and counted for the next line).
    pub fn allow(&mut self, now_ns: u64) -> Option<u64> {
        match self.next_ns {
            Some(next) if now_ns < next => {
                self.suppressed = self.suppressed.saturating_add(1);
                None
            }
            _ => {
                self.next_ns = Some(now_ns.saturating_add(self.period_ns));
                Some(std::mem::take(&mut self.suppressed))
            }
        }
    }

    /// Events held back since the last line (for a final line at exit).
    pub fn suppressed(&self) -> u64 {
        self.suppressed
    }
}

impl Default for RateLimit {
    fn default() -> Self {
        Self::per_second()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flood_gives_one_line_per_second_with_the_count_held_back() {
        let mut r = RateLimit::per_second();
        let mut lines = Vec::new();
        // 10 kHz for 3.5 s.
        for i in 0..35_000u64 {
            if let Some(n) = r.allow(i * 100_000) {
                lines.push((i * 100_000, n));
            }
        }
        assert_eq!(
            lines,
            vec![
                (0, 0),
                (SECOND_NS, 9_999),
                (2 * SECOND_NS, 9_999),
                (3 * SECOND_NS, 9_999)
            ]
        );
        assert_eq!(r.suppressed(), 4_999);
    }

    #[test]
    fn rare_events_are_all_logged() {
        let mut r = RateLimit::new(10);
        for t in [0, 10, 25, 1_000] {
            assert_eq!(r.allow(t), Some(0), "at {t}");
        }
    }

    #[test]
    fn time_going_back_holds_lines_back_but_never_panics() {
        let mut r = RateLimit::per_second();
        assert_eq!(r.allow(u64::MAX - 1), Some(0));
        assert_eq!(r.allow(5), None);
        assert_eq!(r.allow(u64::MAX), Some(1));
    }
}
