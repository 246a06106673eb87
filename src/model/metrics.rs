//! Tracking metrics (spec §7): per axis, the maximum absolute error (MA) and the RMS error over
//! a window of samples.

use serde::{Deserialize, Serialize};

/// MA and RMS of one axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AxisMetrics {
    #[serde(with = "crate::model::lossless::f64")]
    pub ma: f64,
    #[serde(with = "crate::model::lossless::f64")]
    pub rms: f64,
}

/// Metrics of both axes and the samples they cover.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackingMetrics {
    pub x: AxisMetrics,
    pub y: AxisMetrics,
    pub samples: u64,
    pub first_sample: u64,
    pub last_sample: u64,
}

/// Accumulates MA and RMS over the samples `first..=last`; other samples are ignored.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackingWindow {
    first: u64,
    last: u64,
    max_abs: [f64; 2],
    sum_sq: [f64; 2],
    count: u64,
}

impl TrackingWindow {
    pub fn new(first: u64, last: u64) -> Self {
        Self {
            first,
            last,
            max_abs: [0.0; 2],
            sum_sq: [0.0; 2],
            count: 0,
        }
    }

    /// The window of samples whose times `k·ts` lie in `[start_s, end_s]`.
    pub fn from_times(start_s: f64, end_s: f64, ts: f64) -> Self {
        Self::new((start_s / ts).round() as u64, (end_s / ts).round() as u64)
    }

    /// The first sample the metrics take.
    pub fn first_sample(&self) -> u64 {
        self.first
    }

    /// Whether sample `sample` is one the metrics take (the others need no error computed).
    pub fn contains(&self, sample: u64) -> bool {
        (self.first..=self.last).contains(&sample)
    }

    pub fn record(&mut self, sample: u64, error: [f64; 2]) {
        if !self.contains(sample) {
            return;
        }
        for ((max_abs, sum_sq), value) in self.max_abs.iter_mut().zip(&mut self.sum_sq).zip(error) {
            // NaN must win the maximum, so that a diverged run cannot look good.
            let magnitude = value.abs();
            if magnitude > *max_abs || magnitude.is_nan() {
                *max_abs = magnitude;
            }
            *sum_sq += value * value;
        }
        self.count += 1;
    }

    /// None until at least one sample of the window has been recorded.
    pub fn result(&self) -> Option<TrackingMetrics> {
        if self.count == 0 {
            return None;
        }
        let axis = |i: usize| AxisMetrics {
            ma: self.max_abs[i],
            rms: (self.sum_sq[i] / self.count as f64).sqrt(),
        };
        Some(TrackingMetrics {
            x: axis(0),
            y: axis(1),
            samples: self.count,
            first_sample: self.first,
            last_sample: self.first + self.count - 1,
        })
    }
}

impl std::fmt::Display for TrackingMetrics {
    /// Three lines: the window, then MA and RMS per axis.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "tracking over samples {}..={} ({} samples):",
            self.first_sample, self.last_sample, self.samples
        )?;
        writeln!(f, "  x: MA {:.6e} m  RMS {:.6e} m", self.x.ma, self.x.rms)?;
        write!(f, "  y: MA {:.6e} m  RMS {:.6e} m", self.y.ma, self.y.rms)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ma_and_rms_over_the_window_only() {
        let mut window = TrackingWindow::new(2, 3);
        window.record(0, [100.0, 100.0]);
        window.record(2, [3.0, -1.0]);
        window.record(3, [-4.0, 1.0]);
        window.record(4, [100.0, 100.0]);
        let metrics = window.result().unwrap();
        assert_eq!(metrics.x.ma, 4.0);
        assert_eq!(metrics.x.rms, (12.5f64).sqrt());
        assert_eq!(metrics.y.ma, 1.0);
        assert_eq!(metrics.y.rms, 1.0);
        assert_eq!(metrics.samples, 2);
    }

    #[test]
    fn the_spec_window_holds_5001_samples() {
        let mut window = TrackingWindow::from_times(20.0, 25.0, 1e-3);
        for k in 0..=25000 {
            window.record(k, [1.0, 1.0]);
        }
        assert_eq!(window.result().unwrap().samples, 5001);
    }

    #[test]
    fn an_empty_window_has_no_metrics() {
        assert!(TrackingWindow::new(10, 20).result().is_none());
    }
}
