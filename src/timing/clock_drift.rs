//! Whether the controller host's clock stayed where the connect estimate put it, checked from
//! the run's own cycles: every cycle is an NTP-style exchange too.
//!
//! A networked run logs the host's stamps moved onto the plant's clock with the offset measured
//! at connect ([`super::clock_offset`]). Call `r` the residual: how much a moved stamp reads
//! more than the plant's clock did at the same instant (0 if the estimate were exact and the
//! clocks kept their rates). Causality bounds it in every cycle, whatever the delays:
//!
//! * the host received the state after the plant published it, so
//!   `r ≤ state_received − state_published` (the logged state transfer);
//! * the plant received the torque after the host published it, so
//!   `r ≥ torque_published − torque_received` (minus the logged torque transfer).
//!
//! Over a window of cycles (with the clocks' drift inside it neglected, as the connect exchanges
//! neglect it) `r` lies in the intersection: above the largest lower bound, below the smallest
//! upper one, the minimum-round-trip filter applied to the whole run. The first and the last
//! window bound the drift; a window that puts `r` beyond the connect estimate's ± U shows that
//! the one-way figures there are off by more than stated; a window whose bounds cross shows
//! stamps that no constant offset explains (a clock step, or drift within the window).
//!
//! Pure: bounds in, a summary out. Memory is fixed: two windows are open at a time (a late
//! torque's bound belongs to its own cycle's window, at most a few cycles back); a bound for an
//! older window is left out, which only widens that window's interval.

use serde::{Deserialize, Serialize};

/// The length of a window, on the plant's clock: long enough to hold a fast exchange even at
/// low rates (50 cycles at 200 Hz), short enough that a crystal's drift (tens of ppm) moves
/// the residual by a few µs within it.
pub const WINDOW_NS: u64 = 250_000_000;

/// What one window's cycles allow the residual to be, in ns (each `None` when no cycle of the
/// window had the stamps for that side).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ResidualWindow {
    /// Its place: it starts `index · window_ns` after the first cycle's state was published.
    pub index: u64,
    pub low_ns: Option<i64>,
    pub high_ns: Option<i64>,
}

impl ResidualWindow {
    fn new(index: u64) -> Self {
        Self {
            index,
            low_ns: None,
            high_ns: None,
        }
    }

    /// Both sides bounded.
    pub fn bounds(&self) -> Option<(i64, i64)> {
        Some((self.low_ns?, self.high_ns?))
    }

    /// No constant residual satisfies both bounds.
    pub fn contradictory(&self) -> bool {
        self.bounds().is_some_and(|(low, high)| low > high)
    }

    /// The residual certainly lies outside `± uncertainty_ns`: the estimate was off by more
    /// than it said. By how much at least, in ns.
    pub fn beyond(&self, uncertainty_ns: u64) -> Option<u64> {
        let u = i128::from(uncertainty_ns);
        let low = self.low_ns.map(i128::from).filter(|&low| low > u);
        let high = self.high_ns.map(i128::from).filter(|&high| high < -u);
        match (low, high) {
            (Some(low), _) => Some((low - u) as u64),
            (None, Some(high)) => Some((-high - u) as u64),
            (None, None) => None,
        }
    }
}

/// The run's clock check, from [`ResidualTrack::finish`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ClockCheck {
    pub window_ns: u64,
    /// The connect estimate's stated uncertainty, which every window is held against.
    pub uncertainty_ns: u64,
    /// Windows bounded on both sides.
    pub windows: u64,
    pub first: Option<ResidualWindow>,
    pub last: Option<ResidualWindow>,
    /// Windows that put the residual beyond ± `uncertainty_ns` (checked on either side alone).
    pub beyond: u64,
    pub first_beyond: Option<ResidualWindow>,
    /// The most any window shows the estimate off by beyond its uncertainty, in ns.
    pub worst_excess_ns: u64,
    pub contradictory: u64,
    pub first_contradictory: Option<ResidualWindow>,
}

impl ClockCheck {
    /// The drift between the first and the last window, in ppm (host − plant rate): the
    /// interval the two windows' bounds allow. None with fewer than two windows apart.
    pub fn drift_ppm(&self) -> Option<(f64, f64)> {
        let (first_low, first_high) = self.first?.bounds()?;
        let last = self.last?;
        let (last_low, last_high) = last.bounds()?;
        let apart = last
            .index
            .checked_sub(self.first?.index)
            .filter(|&n| n > 0)?;
        // In f64: a log's stamps are not trusted to keep the product within u64.
        let ns = apart as f64 * self.window_ns as f64;
        Some((
            (last_low as f64 - first_high as f64) / ns * 1e6,
            (last_high as f64 - first_low as f64) / ns * 1e6,
        ))
    }

    /// Every window agrees with the connect estimate and with a constant offset.
    pub fn agrees(&self) -> bool {
        self.beyond == 0 && self.contradictory == 0
    }
}

/// Collects the bounds of a run's cycles, in cycle order (see the module's documentation).
#[derive(Debug, Clone)]
pub struct ResidualTrack {
    window_ns: u64,
    uncertainty_ns: u64,
    origin_ns: Option<u64>,
    previous: Option<ResidualWindow>,
    current: Option<ResidualWindow>,
    check: ClockCheck,
}

impl ResidualTrack {
    pub fn new(window_ns: u64, uncertainty_ns: u64) -> Self {
        let window_ns = window_ns.max(1);
        Self {
            window_ns,
            uncertainty_ns,
            origin_ns: None,
            previous: None,
            current: None,
            check: ClockCheck {
                window_ns,
                uncertainty_ns,
                ..ClockCheck::default()
            },
        }
    }

    /// One cycle's stamps (0 = missing): the state's publish (plant) and receipt (host, moved),
    /// the torque's publish (host, moved) and receipt (plant).
    pub fn cycle(
        &mut self,
        state_published_ns: u64,
        state_received_ns: u64,
        torque_published_ns: u64,
        torque_received_ns: u64,
    ) {
        if let Some(high) = signed_difference(state_published_ns, state_received_ns) {
            self.bound(state_published_ns, None, Some(high));
        }
        self.torque(state_published_ns, torque_published_ns, torque_received_ns);
    }

    /// A torque that arrived after its cycle's record was written: its own cycle's state
    /// publish places it, its publish (host, moved) and receipt (plant) bound the residual from
    /// below.
    pub fn torque(
        &mut self,
        state_published_ns: u64,
        torque_published_ns: u64,
        torque_received_ns: u64,
    ) {
        if state_published_ns == 0 {
            return;
        }
        if let Some(transfer) = signed_difference(torque_published_ns, torque_received_ns) {
            self.bound(state_published_ns, Some(transfer.saturating_neg()), None);
        }
    }

    fn bound(&mut self, at_ns: u64, low: Option<i64>, high: Option<i64>) {
        let origin = *self.origin_ns.get_or_insert(at_ns);
        // A stamp before the first cycle's belongs to no window (a state published before
        // the first one logged): left out.
        let Some(since) = at_ns.checked_sub(origin) else {
            return;
        };
        let index = since / self.window_ns;
        let window = match (&mut self.current, &mut self.previous) {
            (Some(current), _) if current.index == index => current,
            (_, Some(previous)) if previous.index == index => previous,
            (Some(current), _) if current.index > index => return,
            _ => {
                if let Some(done) = self.previous.take() {
                    self.close(done);
                }
                self.previous = self.current.take();
                self.current.insert(ResidualWindow::new(index))
            }
        };
        if let Some(low) = low {
            window.low_ns = Some(window.low_ns.map_or(low, |old| old.max(low)));
        }
        if let Some(high) = high {
            window.high_ns = Some(window.high_ns.map_or(high, |old| old.min(high)));
        }
    }

    fn close(&mut self, window: ResidualWindow) {
        let check = &mut self.check;
        if let Some(excess) = window.beyond(self.uncertainty_ns) {
            check.beyond += 1;
            check.first_beyond.get_or_insert(window);
            check.worst_excess_ns = check.worst_excess_ns.max(excess);
        }
        if window.bounds().is_none() {
            return;
        }
        check.windows += 1;
        check.first.get_or_insert(window);
        check.last = Some(window);
        if window.contradictory() {
            check.contradictory += 1;
            check.first_contradictory.get_or_insert(window);
        }
    }

    pub fn finish(mut self) -> ClockCheck {
        for window in [self.previous.take(), self.current.take()]
            .into_iter()
            .flatten()
        {
            self.close(window);
        }
        self.check
    }
}

/// `later − earlier` as a signed value, None when either stamp is missing (0).
fn signed_difference(earlier_ns: u64, later_ns: u64) -> Option<i64> {
    if earlier_ns == 0 || later_ns == 0 {
        return None;
    }
    let difference = i128::from(later_ns) - i128::from(earlier_ns);
    Some(difference.clamp(i128::from(i64::MIN), i128::from(i64::MAX)) as i64)
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    /// A run of `cycles` at `period` over a link of `out`/`back` ns each way, to a host whose
    /// moved stamps read `residual(t)` more than the plant's clock at plant time t.
    fn run(
        cycles: u64,
        period: u64,
        out: u64,
        back: u64,
        residual: impl Fn(u64) -> i64,
    ) -> ResidualTrack {
        let mut track = ResidualTrack::new(WINDOW_NS, 100_000);
        let host = |t: u64| t.checked_add_signed(residual(t)).unwrap();
        for k in 0..cycles {
            let published = 1_000 * MS + k * period;
            let received = published + out;
            let answered = received + 20_000;
            track.cycle(published, host(received), host(answered), answered + back);
        }
        track
    }

    #[test]
    fn a_host_that_kept_the_connect_offset_agrees_and_bounds_the_drift_near_zero() {
        let check = run(3_000, MS, 150_000, 150_000, |_| 30_000).finish();
        assert_eq!(check.windows, 12);
        assert!(check.agrees(), "{check:?}");
        // The true residual lies in every window's interval: [−back, out] shifted by it.
        let first = check.first.unwrap();
        assert_eq!(first.bounds(), Some((30_000 - 150_000, 30_000 + 150_000)));
        let (low, high) = check.drift_ppm().unwrap();
        assert!(low <= 0.0 && 0.0 <= high, "{low} {high}");
    }

    #[test]
    fn a_drifting_host_clock_is_caught_beyond_the_uncertainty_and_its_drift_bounded() {
        // 200 ppm: 600 µs after 3 s, beyond the connect estimate's ± 100 µs, and 50 µs within
        // a window (less than its intervals' width: no contradiction).
        let ppm = 200.0;
        let drift = |t: u64| ((t - 1_000 * MS) as f64 * ppm / 1e6) as i64;
        let check = run(3_000, MS, 150_000, 150_000, drift).finish();
        assert!(!check.agrees());
        assert!(check.beyond >= 7, "{check:?}");
        assert!(check.worst_excess_ns > 300_000, "{check:?}");
        let (low, high) = check.drift_ppm().unwrap();
        assert!(low <= ppm && ppm <= high, "{low} {high}");
        assert!(high - low < 250.0, "{low} {high}");
        assert_eq!(check.contradictory, 0);
    }

    #[test]
    fn a_clock_step_inside_a_window_contradicts_and_late_torques_still_bound_from_below() {
        // The host's clock steps back by 1 ms inside the run's seventh window.
        let step = |t: u64| if t < 2_600 * MS { 0 } else { -(MS as i64) };
        let check = run(3_000, MS, 150_000, 150_000, step).finish();
        assert_eq!(check.contradictory, 1, "{check:?}");
        assert_eq!(check.first_contradictory.unwrap().index, 6);

        // Only late arrivals for the torques (their cycles' records hold none): the lower
        // bound comes from them, placed by their own cycle.
        let mut track = ResidualTrack::new(WINDOW_NS, 100_000);
        for k in 0..1_000 {
            let published = 1_000 * MS + k * MS;
            track.cycle(published, published + 150_000, 0, 0);
            track.torque(published, published + 170_000, published + 2_500_000);
        }
        let check = track.finish();
        assert_eq!(check.windows, 4);
        assert_eq!(
            check.first.unwrap().bounds(),
            Some((170_000 - 2_500_000, 150_000))
        );
    }

    #[test]
    fn absurd_stamps_of_a_damaged_log_neither_panic_nor_overflow() {
        let mut track = ResidualTrack::new(WINDOW_NS, u64::MAX);
        track.cycle(1, u64::MAX, u64::MAX, 1);
        track.cycle(u64::MAX, 1, 1, u64::MAX);
        track.torque(u64::MAX - 1, u64::MAX, 1);
        let check = track.finish();
        assert!(check.windows >= 1, "{check:?}");
        let (low, high) = check.drift_ppm().unwrap();
        assert!(low.is_finite() && high.is_finite());
        assert_eq!(ResidualTrack::new(0, 0).finish().windows, 0);
    }

    #[test]
    fn missing_stamps_and_bounds_for_closed_windows_are_left_out() {
        let mut track = ResidualTrack::new(WINDOW_NS, 100_000);
        track.cycle(0, 5, 5, 5);
        track.cycle(1_000 * MS, 0, 0, 1_000 * MS + 10);
        assert_eq!(track.clone().finish().windows, 0);
        track.cycle(
            1_000 * MS,
            1_000 * MS + 10,
            1_000 * MS + 20,
            1_000 * MS + 30,
        );
        // Two windows on, then a bound for the first: its window is closed, left out.
        track.cycle(
            1_800 * MS,
            1_800 * MS + 10,
            1_800 * MS + 20,
            1_800 * MS + 30,
        );
        track.cycle(
            2_100 * MS,
            2_100 * MS + 10,
            2_100 * MS + 20,
            2_100 * MS + 30,
        );
        track.torque(1_000 * MS, 1_000 * MS + 20, 1_000 * MS + 15);
        let check = track.finish();
        assert_eq!(check.windows, 3);
        assert_eq!(check.first.unwrap().bounds(), Some((-10, 10)));
        assert!(check.agrees());
    }
}
