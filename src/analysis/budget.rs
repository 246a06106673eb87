//! The latency budget (`anpid budget`): how much arrival latency each controller tolerates
//! before its tracking degrades, and where it diverges.
//!
//! For every controller and every point of a sweep (a fixed latency in µs, or a scale of a
//! recorded run's trace) the scenario runs in simulated time through the timing machine
//! ([`crate::sim`], deadline mode, the controller-lost stop off). Per point: MA and RMS of the
//! tracking error per axis over the metric window, the deadline misses, the peak |τ| per joint
//! over the whole run, and whether the run **diverged**: the arm's state or a torque became
//! non-finite, or the tracking error's norm |e| exceeded [`divergence_bound_m`] (the arm's
//! reach l1 + l2: the tip farther from its reference than the arm is long) at any sample. A
//! diverged run stops there and has no metrics.
//!
//! * **Budget**: the largest L such that at every evaluated point ≤ L every tracking metric is
//!   within `(1 + tolerance)` × its value at zero latency.
//! * **Cliff**: the first diverged point.
//!
//! Between the last good swept point and the first bad one the budget is bisected down to the
//! resolution; the cliff likewise between the last point that did not diverge and the first
//! that did. With a trace the resolution applies to the scaled p99.9 offset: the scale is
//! bisected until `Δscale × p99.9 ≤ resolution`.
//!
//! Points run in parallel on `threads` threads; every point is a pure function of the
//! configuration and its latency, and the bisection's choices depend only on those results, so
//! the answer is the same for any number of threads.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use crate::analysis::table1::Contender;
use crate::config::{Config, LatePolicy};
use crate::model::metrics::TrackingMetrics;
use crate::sim::latency_model::{Latency, Trace, TraceNote, TracePercentiles};
use crate::sim::{self, CycleRecord, ObserverError, SimError, SimObserver, SimulatedTimeline};
use crate::timing::cycle::ControllerSide;

/// The default sweep (ms): 0, 0.5, 1, 2, 4, 8, 16, 32.
pub const DEFAULT_SWEEP_US: [f64; 8] =
    [0.0, 500.0, 1000.0, 2000.0, 4000.0, 8000.0, 16000.0, 32000.0];
/// The default trace scales.
pub const DEFAULT_SCALES: [f64; 9] = [0.0, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0];

/// The |e| (m) beyond which a run counts as diverged: the arm's reach.
pub fn divergence_bound_m(config: &Config) -> f64 {
    config.arm.l1 + config.arm.l2
}

/// What is swept.
#[derive(Debug, Clone)]
pub enum Sweep {
    /// Fixed latencies, µs.
    Fixed(Vec<f64>),
    /// Scales of a recorded trace.
    Trace { trace: Arc<Trace>, scales: Vec<f64> },
}

impl Sweep {
    fn values(&self) -> &[f64] {
        match self {
            Sweep::Fixed(v) => v,
            Sweep::Trace { scales, .. } => scales,
        }
    }

    fn model(&self, value: f64) -> Latency {
        match self {
            Sweep::Fixed(_) => Latency::fixed_us(value),
            Sweep::Trace { trace, .. } => Latency::trace(trace.clone(), value),
        }
    }
}

/// One budget question.
#[derive(Debug, Clone)]
pub struct BudgetRequest {
    /// The scenario; its `loop.late` is used as is.
    pub config: Config,
    /// Built-in controllers, or yours ([`Contender::custom`]).
    pub controllers: Vec<Contender>,
    pub sweep: Sweep,
    pub tolerance: f64,
    pub resolution_us: f64,
    pub threads: usize,
}

/// One evaluated point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    /// Latency (µs) or scale.
    pub value: f64,
    /// None when diverged (or the run ended before the metric window).
    pub tracking: Option<TrackingMetrics>,
    pub misses: u64,
    pub peak_tau: [f64; 2],
    pub diverged: bool,
    /// Cycles run (fewer than planned when diverged).
    pub cycles: u64,
    /// One of the requested points (false: found by bisection).
    pub swept: bool,
}

/// The answer for one controller.
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerBudget {
    pub contender: Contender,
    /// Every evaluated point, by value.
    pub points: Vec<Point>,
    /// The zero-latency point the tolerance refers to.
    pub reference: Point,
    /// None when even zero latency is out (it diverged).
    pub budget: Option<f64>,
    /// The budget is the last swept point: no point of the sweep left the tolerance.
    pub budget_open: bool,
    pub cliff: Option<f64>,
}

/// The whole answer.
#[derive(Debug, Clone, PartialEq)]
pub struct BudgetReport {
    pub late: LatePolicy,
    pub tolerance: f64,
    pub resolution_us: f64,
    /// The resolution in the swept unit (µs, or scale).
    pub resolution: f64,
    pub controllers: Vec<ControllerBudget>,
    pub trace: Option<TracePercentiles>,
    /// How the points use the trace when it was recorded at another rate, or is shorter.
    pub trace_notes: Vec<TraceNote>,
}

/// Why a budget could not be computed.
#[derive(Debug, thiserror::Error)]
pub enum BudgetError {
    #[error("{controller} at {value}: the simulation failed")]
    Sim {
        controller: String,
        value: f64,
        #[source]
        source: SimError,
    },
}

/// Watches a point's run: peak |τ| and the divergence bound.
struct Watch {
    bound: f64,
    peak_tau: [f64; 2],
    misses: u64,
}

#[derive(Debug, thiserror::Error)]
#[error("|e| beyond the divergence bound")]
struct BeyondBound;

impl SimObserver for Watch {
    fn cycle(&mut self, record: &CycleRecord<'_>) -> Result<(), ObserverError> {
        self.misses += u64::from(record.verdict.verdict.is_miss());
        let tau: [f64; 2] = record.output.tau.into();
        for (peak, t) in self.peak_tau.iter_mut().zip(tau) {
            *peak = peak.max(t.abs());
        }
        let error = record.output.e.norm();
        if error.is_nan() || error > self.bound {
            return Err(Box::new(BeyondBound));
        }
        Ok(())
    }
}

/// Runs one controller at one point.
pub fn evaluate(
    config: &Config,
    contender: &Contender,
    sweep: &Sweep,
    value: f64,
    swept: bool,
) -> Result<Point, BudgetError> {
    let mut watch = Watch {
        bound: divergence_bound_m(config),
        peak_tau: [0.0; 2],
        misses: 0,
    };
    let mut timeline = SimulatedTimeline::new(sweep.model(value));
    let side = match contender {
        Contender::Builtin(_) => ControllerSide::new(config),
        Contender::Custom { build, .. } => {
            ControllerSide::with_controller(build(config), config.reference.clone())
        }
    };
    let result = sim::run_controller(config, side, &mut timeline, &mut watch);
    let diverged_point = |cycles| Point {
        value,
        tracking: None,
        misses: watch.misses,
        peak_tau: watch.peak_tau,
        diverged: true,
        cycles,
        swept,
    };
    match result {
        Ok(outcome) => {
            let finite = outcome.tracking.is_some_and(|m| {
                [m.x.ma, m.x.rms, m.y.ma, m.y.rms]
                    .iter()
                    .all(|v| v.is_finite())
            });
            Ok(Point {
                value,
                tracking: outcome.tracking.filter(|_| finite),
                misses: outcome.timing.deadline_misses,
                peak_tau: watch.peak_tau,
                diverged: !finite && outcome.tracking.is_some(),
                cycles: outcome.cycles,
                swept,
            })
        }
        // The watch saw cycle `cycle` run (and diverge); a plant fault stops inside it.
        Err(SimError::Observer { cycle, .. }) => Ok(diverged_point(cycle + 1)),
        Err(SimError::Diverged(fault)) => Ok(diverged_point(fault.cycle())),
        Err(SimError::InvalidTorque { cycle }) => Ok(diverged_point(cycle)),
        Err(source) => Err(BudgetError::Sim {
            controller: contender.name().to_owned(),
            value,
            source,
        }),
    }
}

/// Evaluates every job on `threads` threads; results in job order.
fn evaluate_all(
    configs: &[Config],
    contenders: &[Contender],
    sweep: &Sweep,
    jobs: &[(usize, f64, bool)],
    threads: usize,
) -> Result<Vec<Point>, BudgetError> {
    let next = AtomicUsize::new(0);
    let threads = threads.clamp(1, jobs.len().max(1));
    let mut slots: Vec<Option<Result<Point, BudgetError>>> =
        (0..jobs.len()).map(|_| None).collect();
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|_| {
                scope.spawn(|| {
                    let mut done = Vec::new();
                    loop {
                        let index = next.fetch_add(1, Ordering::Relaxed);
                        let Some(&(controller, value, swept)) = jobs.get(index) else {
                            break;
                        };
                        done.push((
                            index,
                            evaluate(
                                &configs[controller],
                                &contenders[controller],
                                sweep,
                                value,
                                swept,
                            ),
                        ));
                    }
                    done
                })
            })
            .collect();
        for handle in handles {
            match handle.join() {
                Ok(done) => {
                    for (index, result) in done {
                        slots[index] = Some(result);
                    }
                }
                Err(panic) => std::panic::resume_unwind(panic),
            }
        }
    });
    slots
        .into_iter()
        .map(|slot| slot.unwrap_or_else(|| unreachable!("every job ran")))
        .collect()
}

/// Every tracking metric within (1 + tolerance) × the reference's.
fn within(point: &Point, reference: &Point, tolerance: f64) -> bool {
    match (point.tracking, reference.tracking) {
        (Some(m), Some(r)) if !point.diverged => [
            (m.x.ma, r.x.ma),
            (m.x.rms, r.x.rms),
            (m.y.ma, r.y.ma),
            (m.y.rms, r.y.rms),
        ]
        .iter()
        .all(|&(value, zero)| value <= (1.0 + tolerance) * zero),
        _ => false,
    }
}

/// An interval being bisected: `good` passes, `bad` fails.
#[derive(Debug, Clone, Copy)]
struct Bracket {
    good: f64,
    bad: f64,
}

/// Runs the sweep and the bisections.
pub fn run(request: &BudgetRequest) -> Result<BudgetReport, BudgetError> {
    let configs: Vec<Config> = request
        .controllers
        .iter()
        .map(|contender| {
            let mut config = request.config.clone();
            if let Contender::Builtin(kind) = contender {
                config.run.controller = *kind;
            }
            config.loop_.max_consecutive_misses = Some(0);
            config.loop_.controller_lost_after_ms = None;
            config
        })
        .collect();
    // -0 is 0: the points are keyed by their bits, and the reference is +0's.
    let mut values: Vec<f64> = request
        .sweep
        .values()
        .iter()
        .map(|&value| if value == 0.0 { 0.0 } else { value })
        .collect();
    values.sort_by(f64::total_cmp);
    values.dedup();
    let reference_missing = values.first().is_none_or(|&v| v != 0.0);
    let mut jobs = Vec::new();
    for controller in 0..configs.len() {
        if reference_missing {
            jobs.push((controller, 0.0, false));
        }
        for &value in &values {
            jobs.push((controller, value, true));
        }
    }
    let results = evaluate_all(
        &configs,
        &request.controllers,
        &request.sweep,
        &jobs,
        request.threads,
    )?;
    // Points per controller, keyed by the value's bits (values are ≥ 0, so bits order them).
    let mut points: Vec<BTreeMap<u64, Point>> = vec![BTreeMap::new(); configs.len()];
    for (&(controller, value, _), point) in jobs.iter().zip(results) {
        points[controller].insert(value.to_bits(), point);
    }

    let (trace, trace_notes) = match &request.sweep {
        Sweep::Trace { trace, .. } => (
            Some(trace.percentiles()),
            trace.notes(request.config.run.ts_s, request.config.cycles()),
        ),
        Sweep::Fixed(_) => (None, Vec::new()),
    };
    let resolution = match &trace {
        Some(p) if p.p999_us > 0.0 => request.resolution_us / p.p999_us,
        Some(_) => 0.01,
        None => request.resolution_us,
    };

    // The first brackets: [last good, first bad] for the budget and the cliff, along the
    // reference and then the swept values, so that a first swept point that already fails is
    // bracketed from the reference (0) rather than passed over.
    let ladder: Vec<f64> = std::iter::once(0.0)
        .chain(values.iter().copied().filter(|&value| value != 0.0))
        .collect();
    let reference = |c: usize, points: &[BTreeMap<u64, Point>]| points[c][&0f64.to_bits()];
    let mut budget_brackets: Vec<Option<Bracket>> = Vec::new();
    let mut cliff_brackets: Vec<Option<Bracket>> = Vec::new();
    let mut open = Vec::new();
    for c in 0..configs.len() {
        let zero = reference(c, &points);
        let swept: Vec<&Point> = ladder.iter().map(|v| &points[c][&v.to_bits()]).collect();
        let first_bad = swept
            .iter()
            .position(|p| !within(p, &zero, request.tolerance));
        budget_brackets.push(match first_bad {
            Some(i) if i > 0 => Some(Bracket {
                good: swept[i - 1].value,
                bad: swept[i].value,
            }),
            _ => None,
        });
        open.push(first_bad.is_none());
        let first_diverged = swept.iter().position(|p| p.diverged);
        cliff_brackets.push(match first_diverged {
            Some(i) if i > 0 => Some(Bracket {
                good: swept[i - 1].value,
                bad: swept[i].value,
            }),
            _ => None,
        });
    }

    loop {
        let mut wanted: Vec<(usize, f64)> = Vec::new();
        for c in 0..configs.len() {
            for bracket in [budget_brackets[c], cliff_brackets[c]]
                .into_iter()
                .flatten()
            {
                if bracket.bad - bracket.good > resolution {
                    let mid = 0.5 * (bracket.good + bracket.bad);
                    if !points[c].contains_key(&mid.to_bits()) && !wanted.contains(&(c, mid)) {
                        wanted.push((c, mid));
                    }
                }
            }
        }
        if wanted.is_empty() {
            break;
        }
        let jobs: Vec<(usize, f64, bool)> = wanted.iter().map(|&(c, v)| (c, v, false)).collect();
        let results = evaluate_all(
            &configs,
            &request.controllers,
            &request.sweep,
            &jobs,
            request.threads,
        )?;
        for (&(c, value, _), point) in jobs.iter().zip(results) {
            points[c].insert(value.to_bits(), point);
        }
        for c in 0..configs.len() {
            let zero = reference(c, &points);
            if let Some(b) = budget_brackets[c].as_mut() {
                let mid = 0.5 * (b.good + b.bad);
                if let Some(p) = points[c].get(&mid.to_bits()) {
                    if within(p, &zero, request.tolerance) {
                        b.good = mid;
                    } else {
                        b.bad = mid;
                    }
                }
            }
            if let Some(b) = cliff_brackets[c].as_mut() {
                let mid = 0.5 * (b.good + b.bad);
                if let Some(p) = points[c].get(&mid.to_bits()) {
                    if p.diverged {
                        b.bad = mid;
                    } else {
                        b.good = mid;
                    }
                }
            }
        }
    }

    let controllers = (0..configs.len())
        .map(|c| {
            let zero = reference(c, &points);
            let budget = if !within(&zero, &zero, request.tolerance) {
                None
            } else if let Some(b) = budget_brackets[c] {
                Some(b.good)
            } else {
                ladder.last().copied()
            };
            let cliff = match cliff_brackets[c] {
                Some(b) => Some(b.bad),
                None => zero.diverged.then_some(0.0),
            };
            ControllerBudget {
                contender: request.controllers[c].clone(),
                points: points[c].values().copied().collect(),
                reference: zero,
                budget,
                budget_open: open[c] && budget.is_some(),
                cliff,
            }
        })
        .collect();
    Ok(BudgetReport {
        late: request.config.loop_.late,
        tolerance: request.tolerance,
        resolution_us: request.resolution_us,
        resolution,
        controllers,
        trace,
        trace_notes,
    })
}
