//! The offset of another host's clock from the plant's, estimated NTP-style from timed
//! exchanges at connect, with the minimum-round-trip filter, and its uncertainty: what makes
//! stamps taken on a controller's host readable beside the plant's without ever mixing them
//! into a verdict (verdicts use the plant's clock alone).
//!
//! One exchange: the plant sends at `t0` (its clock), the other host receives at `t1` and
//! answers at `t2` (its clock), the plant receives at `t3`. Whatever the two one-way delays,
//! the offset θ (other − plant) lies in `[t2 − t3, t1 − t0]`, an interval as wide
//! as the exchange's round trip δ = (t3 − t0) − (t2 − t1); its middle is the classic estimate
//! ((t1 − t0) + (t2 − t3)) / 2, right within ±δ/2. The exchange with the smallest δ gives the
//! tightest bound (the clocks' drift over the few ms of the exchanges is neglected).
//!
//! Pure: stamps in, an estimate out.

/// One timed exchange (see the module's documentation); all in ns, each on its host's clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Exchange {
    /// The plant's clock, when it sent the request.
    pub sent_ns: u64,
    /// The other host's clock, when it received the request.
    pub remote_received_ns: u64,
    /// The other host's clock, when it sent the answer.
    pub remote_sent_ns: u64,
    /// The plant's clock, when it received the answer.
    pub received_ns: u64,
}

impl Exchange {
    /// The round trip on the link, without the other host's turnaround; None when the stamps
    /// contradict each other (an answer before its request, a turnaround longer than the
    /// whole exchange).
    pub fn round_trip_ns(&self) -> Option<u64> {
        let whole = self.received_ns.checked_sub(self.sent_ns)?;
        let turnaround = self.remote_sent_ns.checked_sub(self.remote_received_ns)?;
        whole.checked_sub(turnaround)
    }

    /// The middle of the interval the offset lies in: ((t1 − t0) + (t2 − t3)) / 2.
    pub fn offset_ns(&self) -> i64 {
        let t = |ns: u64| i128::from(ns);
        let twice = (t(self.remote_received_ns) - t(self.sent_ns))
            + (t(self.remote_sent_ns) - t(self.received_ns));
        // Two differences of u64 stamps, halved: within i64 for any two clocks less than
        // 292 years apart; beyond, clamped.
        (twice / 2).clamp(i128::from(i64::MIN), i128::from(i64::MAX)) as i64
    }
}

/// The estimate: the other host's clock reads `offset_ns` more than the plant's, within
/// ± `uncertainty_ns`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct OffsetEstimate {
    pub offset_ns: i64,
    /// Half the round trip of the exchange the estimate comes from.
    pub uncertainty_ns: u64,
    /// That exchange's round trip.
    pub round_trip_ns: u64,
    /// How many exchanges were consistent (the filter's choice was among them).
    pub exchanges: u32,
}

impl OffsetEstimate {
    /// A stamp of the other host's clock on the plant's: `stamp − offset` (saturating at the
    /// ends of u64), valid within ± [`Self::uncertainty_ns`].
    pub fn to_plant_ns(&self, remote_ns: u64) -> u64 {
        let plant = i128::from(remote_ns) - i128::from(self.offset_ns);
        plant.clamp(0, i128::from(u64::MAX)) as u64
    }
}

/// Why no estimate could be made.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum OffsetError {
    #[error("no clock exchange took place")]
    NoExchange,
    #[error(
        "none of the {count} clock exchanges is consistent (an answer stamped before its request, or a turnaround longer than the exchange)"
    )]
    Inconsistent { count: usize },
}

/// The minimum-round-trip estimate over `exchanges`; contradictory exchanges are left out.
pub fn estimate(exchanges: &[Exchange]) -> Result<OffsetEstimate, OffsetError> {
    if exchanges.is_empty() {
        return Err(OffsetError::NoExchange);
    }
    let consistent = || {
        exchanges
            .iter()
            .filter_map(|exchange| Some((exchange.round_trip_ns()?, exchange)))
    };
    let count = consistent().count();
    // The first of equal round trips: the earliest exchange, so the choice is reproducible.
    let (round_trip_ns, best) = consistent()
        .min_by_key(|(round_trip, _)| *round_trip)
        .ok_or(OffsetError::Inconsistent {
            count: exchanges.len(),
        })?;
    Ok(OffsetEstimate {
        offset_ns: best.offset_ns(),
        uncertainty_ns: round_trip_ns.div_ceil(2),
        round_trip_ns,
        exchanges: u32::try_from(count).unwrap_or(u32::MAX),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An exchange over a link with the given one-way delays to a host whose clock reads
    /// `offset` more, answering after `turnaround`.
    fn exchange(sent: u64, offset: i64, out: u64, turnaround: u64, back: u64) -> Exchange {
        let remote = |plant: u64| plant.checked_add_signed(offset).unwrap();
        let arrives = sent + out;
        let leaves = arrives + turnaround;
        Exchange {
            sent_ns: sent,
            remote_received_ns: remote(arrives),
            remote_sent_ns: remote(leaves),
            received_ns: leaves + back,
        }
    }

    #[test]
    fn a_symmetric_link_gives_the_offset_exactly() {
        for offset in [0, 5_000_000, -3_000_000_000] {
            let e = exchange(10_000_000_000, offset, 40_000, 7_000, 40_000);
            assert_eq!(e.round_trip_ns(), Some(80_000));
            assert_eq!(e.offset_ns(), offset);
        }
    }

    #[test]
    fn an_asymmetric_link_errs_by_half_the_asymmetry_within_the_stated_bound() {
        let offset = 2_500_000;
        let e = exchange(1_000_000_000, offset, 90_000, 1_000, 10_000);
        let estimate = estimate(&[e]).unwrap();
        assert_eq!(estimate.offset_ns, offset + (90_000 - 10_000) / 2);
        assert_eq!(estimate.uncertainty_ns, 50_000);
        assert!((estimate.offset_ns - offset).unsigned_abs() <= estimate.uncertainty_ns);
    }

    #[test]
    fn the_exchange_with_the_shortest_round_trip_decides() {
        let offset = -750_000;
        let exchanges = [
            exchange(1_000_000_000, offset, 900_000, 5_000, 100_000),
            exchange(1_010_000_000, offset, 30_000, 5_000, 20_000),
            exchange(1_020_000_000, offset, 400_000, 5_000, 400_000),
        ];
        let estimate = estimate(&exchanges).unwrap();
        assert_eq!(estimate.round_trip_ns, 50_000);
        assert_eq!(estimate.offset_ns, offset + 5_000);
        assert_eq!(estimate.exchanges, 3);
        // A remote stamp mapped onto the plant's clock, within the bound.
        let remote = exchanges[1].remote_received_ns;
        let true_plant = 1_010_000_000 + 30_000;
        assert!(estimate.to_plant_ns(remote).abs_diff(true_plant) <= estimate.uncertainty_ns);
    }

    #[test]
    fn contradictory_stamps_are_left_out_and_none_at_all_is_an_error() {
        let good = exchange(1_000_000_000, 0, 10_000, 1_000, 10_000);
        let answered_before_asked = Exchange {
            received_ns: good.sent_ns - 1,
            ..good
        };
        let turnaround_too_long = Exchange {
            remote_sent_ns: good.remote_received_ns + 1_000_000,
            ..good
        };
        let estimate = estimate(&[answered_before_asked, good, turnaround_too_long]).unwrap();
        assert_eq!((estimate.exchanges, estimate.round_trip_ns), (1, 20_000));
        assert_eq!(
            super::estimate(&[answered_before_asked]),
            Err(OffsetError::Inconsistent { count: 1 })
        );
        assert_eq!(super::estimate(&[]), Err(OffsetError::NoExchange));
    }
}
