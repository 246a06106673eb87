//! Every sample on the link carries its run's tag and a sequence number, so that what a
//! datagram network does to them — duplicate, reorder, lose, or deliver a restarted peer's
//! old traffic — is counted and never acted on twice (issue 21 §2). [`SequenceCheck`] decides
//! per sample; it keeps a window of the last [`WINDOW`] sequence numbers seen, so a sample that
//! overtook others is still taken once, and a copy of one seen is refused.
//!
//! Pure: no clock, no allocation.

/// How many sequence numbers below the newest the check remembers.
pub const WINDOW: u64 = 64;

/// What to do with a sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Admission {
    /// New and the newest so far; `skipped` sequence numbers between it and the one before
    /// have not (yet) come.
    Next { skipped: u64 },
    /// New, but older than the newest: it was overtaken on the way. Taken (the timing machine
    /// decides whether a late command still acts); counted.
    Overtaken,
    /// A sequence number already taken: refused.
    Duplicate,
    /// Older than the window: whether it was taken cannot be told, so it is refused.
    TooOld,
    /// Another run's tag (a restarted peer's, or a stray one's): refused.
    ForeignRun,
}

impl Admission {
    pub fn is_taken(self) -> bool {
        matches!(self, Self::Next { .. } | Self::Overtaken)
    }
}

/// The totals of a link direction, for the log and the report.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct SequenceCounts {
    pub taken: u64,
    pub overtaken: u64,
    pub duplicates: u64,
    pub too_old: u64,
    pub foreign: u64,
    /// Frames with this run's tag that are not its samples: their seal is not the run's key's
    /// (forged or altered on the way), or they are malformed.
    #[serde(default)]
    pub forged: u64,
    /// Sequence numbers never seen by the end (lost on the link, or still in flight).
    pub missing: u64,
}

/// The receiving end's check of one direction of one run.
#[derive(Debug, Clone)]
pub struct SequenceCheck {
    run_tag: u64,
    /// The newest sequence number taken, if any.
    newest: Option<u64>,
    /// Bit i: newest − i was taken (bit 0 is the newest itself).
    seen: u64,
    counts: SequenceCounts,
}

impl SequenceCheck {
    /// A check that takes only samples tagged `run_tag`, numbered from 0.
    pub fn new(run_tag: u64) -> Self {
        Self {
            run_tag,
            newest: None,
            seen: 0,
            counts: SequenceCounts::default(),
        }
    }

    /// Decides on sample `sequence` of run `run_tag`, and counts it.
    pub fn admit(&mut self, run_tag: u64, sequence: u64) -> Admission {
        let admission = self.decide(run_tag, sequence);
        let c = &mut self.counts;
        match admission {
            Admission::Next { skipped } => {
                c.taken += 1;
                c.missing += skipped;
            }
            Admission::Overtaken => {
                c.taken += 1;
                c.overtaken += 1;
                // It was counted missing when a newer one skipped over it.
                c.missing = c.missing.saturating_sub(1);
            }
            Admission::Duplicate => c.duplicates += 1,
            Admission::TooOld => c.too_old += 1,
            Admission::ForeignRun => c.foreign += 1,
        }
        admission
    }

    fn decide(&mut self, run_tag: u64, sequence: u64) -> Admission {
        if run_tag != self.run_tag {
            return Admission::ForeignRun;
        }
        let Some(newest) = self.newest else {
            self.newest = Some(sequence);
            self.seen = 1;
            return Admission::Next { skipped: sequence };
        };
        if sequence > newest {
            let ahead = sequence - newest;
            self.seen = if ahead >= 64 { 0 } else { self.seen << ahead } | 1;
            self.newest = Some(sequence);
            return Admission::Next { skipped: ahead - 1 };
        }
        let behind = newest - sequence;
        if behind >= WINDOW {
            return Admission::TooOld;
        }
        let bit = 1u64 << behind;
        if self.seen & bit != 0 {
            return Admission::Duplicate;
        }
        self.seen |= bit;
        Admission::Overtaken
    }

    /// Counts a frame that could not be decoded as one of this run's samples.
    pub fn refuse(&mut self, why: crate::link::frame::FrameError) {
        match why {
            crate::link::frame::FrameError::OtherRun { .. } => self.counts.foreign += 1,
            _ => self.counts.forged += 1,
        }
    }

    pub fn counts(&self) -> SequenceCounts {
        self.counts
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn in_order_samples_are_taken_and_gaps_counted_missing() {
        let mut check = SequenceCheck::new(7);
        assert_eq!(check.admit(7, 0), Admission::Next { skipped: 0 });
        assert_eq!(check.admit(7, 1), Admission::Next { skipped: 0 });
        assert_eq!(check.admit(7, 4), Admission::Next { skipped: 2 });
        let counts = check.counts();
        assert_eq!((counts.taken, counts.missing), (3, 2));
    }

    #[test]
    fn an_overtaken_sample_is_taken_once_and_its_copies_never() {
        let mut check = SequenceCheck::new(7);
        for sequence in [0, 1, 3] {
            assert!(check.admit(7, sequence).is_taken());
        }
        assert_eq!(check.admit(7, 2), Admission::Overtaken);
        assert_eq!(check.admit(7, 2), Admission::Duplicate);
        assert_eq!(check.admit(7, 3), Admission::Duplicate);
        assert_eq!(check.admit(7, 0), Admission::Duplicate);
        let counts = check.counts();
        assert_eq!(
            (
                counts.taken,
                counts.overtaken,
                counts.duplicates,
                counts.missing
            ),
            (4, 1, 3, 0)
        );
    }

    #[test]
    fn the_window_remembers_64_and_refuses_what_is_older() {
        let mut check = SequenceCheck::new(7);
        check.admit(7, 0);
        check.admit(7, 100);
        // 100 − 37 = 63: inside the window, never seen.
        assert_eq!(check.admit(7, 37), Admission::Overtaken);
        assert_eq!(check.admit(7, 36), Admission::TooOld);
        assert_eq!(check.admit(7, 0), Admission::TooOld);
        // A jump of more than the window forgets everything before it.
        assert_eq!(check.admit(7, 1_000), Admission::Next { skipped: 899 });
        assert_eq!(check.admit(7, 999), Admission::Overtaken);
    }

    #[test]
    fn another_runs_samples_are_refused_whatever_their_number() {
        let (ours, restarted) = (0x5eed_0001, 0x5eed_0002);
        let mut check = SequenceCheck::new(ours);
        assert!(check.admit(ours, 0).is_taken());
        assert_eq!(check.admit(restarted, 1), Admission::ForeignRun);
        assert_eq!(check.admit(restarted, 0), Admission::ForeignRun);
        assert_eq!(check.counts().foreign, 2);
        assert_eq!(check.admit(ours, 1), Admission::Next { skipped: 0 });
        // Frames that never decoded: another run's are foreign, the rest forged.
        check.refuse(crate::link::frame::FrameError::OtherRun { run_tag: restarted });
        check.refuse(crate::link::frame::FrameError::Forged);
        check.refuse(crate::link::frame::FrameError::Short { bytes: 3 });
        assert_eq!((check.counts().foreign, check.counts().forged), (3, 2));
    }

    #[test]
    fn every_sample_of_a_shuffled_duplicated_stream_is_taken_exactly_once() {
        use crate::model::noise::SplitMix64;
        // 10 000 samples, each sent once or twice, each delayed by up to 20 places.
        let mut rng = SplitMix64::new(42);
        let mut stream: Vec<(u64, u64)> = Vec::new();
        for sequence in 0..10_000u64 {
            let copies = 1 + rng.next_u64() % 2;
            for _ in 0..copies {
                stream.push((sequence * 10 + rng.next_u64() % 200, sequence));
            }
        }
        stream.sort();
        let mut check = SequenceCheck::new(1);
        let mut taken = vec![0u32; 10_000];
        for &(_, sequence) in &stream {
            if check.admit(1, sequence).is_taken() {
                taken[sequence as usize] += 1;
            }
        }
        assert!(taken.iter().all(|&t| t == 1));
        let counts = check.counts();
        assert_eq!(counts.taken, 10_000);
        assert_eq!(counts.duplicates, stream.len() as u64 - 10_000);
        assert_eq!(counts.missing, 0);
        assert!(counts.overtaken > 0);
    }
}
