//! The sane range of every numeric configuration key, written once: validation checks against
//! these entries, error messages print them, and [`markdown_table`] renders them for the README
//! (the shipped `config/*.toml` files quote them in their `# ranges:` comments, tested).
//!
//! The bounds are generous physical limits, not tuning advice: they exist so that no value can
//! hang a run, overflow a time computation, map absurd amounts of memory or turn the arithmetic
//! into infinities. Keys that hold a `*_ms`, `*_us` or `*_ns` duration are bounded far below
//! the point where their nanoseconds would overflow a `u64` deadline.

use super::{Invalid, InvalidReason};

/// The accepted values of one key.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Limits {
    /// A finite real in `[min, max]`, or `(min, max]` when `min_exclusive`.
    Real {
        min: f64,
        min_exclusive: bool,
        max: f64,
    },
    /// An integer in `[min, max]`.
    Integer { min: u64, max: u64 },
}

/// One row of the range table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeyRange {
    /// The dotted key; `<process>` stands for `plant`, `controller` and `logger`, `<point>` for
    /// every coordinate of a reference point.
    pub key: &'static str,
    pub limits: Limits,
    pub unit: &'static str,
    /// Why the bound is where it is (shown in the README table).
    pub note: &'static str,
}

impl KeyRange {
    const fn real(
        key: &'static str,
        min: f64,
        max: f64,
        unit: &'static str,
        note: &'static str,
    ) -> Self {
        Self {
            key,
            limits: Limits::Real {
                min,
                min_exclusive: false,
                max,
            },
            unit,
            note,
        }
    }

    const fn above(
        key: &'static str,
        min: f64,
        max: f64,
        unit: &'static str,
        note: &'static str,
    ) -> Self {
        Self {
            key,
            limits: Limits::Real {
                min,
                min_exclusive: true,
                max,
            },
            unit,
            note,
        }
    }

    const fn integer(
        key: &'static str,
        min: u64,
        max: u64,
        unit: &'static str,
        note: &'static str,
    ) -> Self {
        Self {
            key,
            limits: Limits::Integer { min, max },
            unit,
            note,
        }
    }

    /// The interval, e.g. `[1e-6, 1]` or `(0, 1]`.
    pub fn interval(&self) -> String {
        match self.limits {
            Limits::Real {
                min,
                min_exclusive,
                max,
            } => format!(
                "{}{}, {}]",
                if min_exclusive { '(' } else { '[' },
                number(min),
                number(max)
            ),
            Limits::Integer { min, max } => format!("[{min}, {max}]"),
        }
    }

    /// The interval with its unit, e.g. `[1e-6, 1] s`.
    pub fn describe(&self) -> String {
        if self.unit.is_empty() {
            self.interval()
        } else {
            format!("{} {}", self.interval(), self.unit)
        }
    }

    /// Whether `value` lies in the range (always false for a non-finite value).
    pub fn contains(&self, value: f64) -> bool {
        match self.limits {
            Limits::Real {
                min,
                min_exclusive,
                max,
            } => {
                value.is_finite()
                    && value <= max
                    && if min_exclusive {
                        value > min
                    } else {
                        value >= min
                    }
            }
            Limits::Integer { min, max } => {
                value.is_finite() && value >= min as f64 && value <= max as f64
            }
        }
    }

    /// Checks a real value of this key.
    pub fn check(&self, value: f64) -> Result<(), Invalid> {
        self.check_at(self.key, value)
    }

    /// Checks a real value of `key`, an instance of this row (`rt.plant.cpu`, `rbf.widths[2]`).
    pub fn check_at(&self, key: &str, value: f64) -> Result<(), Invalid> {
        if self.contains(value) {
            return Ok(());
        }
        let reason = if value.is_finite() {
            format!("must be in {} (got {})", self.describe(), number(value))
        } else {
            format!(
                "must be a finite number in {} (got {value})",
                self.describe()
            )
        };
        Err(Invalid {
            key: key.to_owned(),
            reason: InvalidReason::Rule(reason),
        })
    }

    /// Checks an integer value of this key.
    pub fn check_integer(&self, value: i128) -> Result<(), Invalid> {
        self.check_integer_at(self.key, value)
    }

    /// Checks an integer value of `key`, an instance of this row.
    pub fn check_integer_at(&self, key: &str, value: i128) -> Result<(), Invalid> {
        let inside = match self.limits {
            Limits::Integer { min, max } => (i128::from(min)..=i128::from(max)).contains(&value),
            Limits::Real { .. } => self.contains(value as f64),
        };
        if inside {
            Ok(())
        } else {
            Err(Invalid {
                key: key.to_owned(),
                reason: InvalidReason::Rule(format!(
                    "must be in {} (got {value})",
                    self.describe()
                )),
            })
        }
    }
}

/// A number as the table and the messages print it: `1e-6`, `0.5`, `1e6`.
pub fn number(value: f64) -> String {
    let magnitude = value.abs();
    if value != 0.0 && value.is_finite() && !(1e-3..1e5).contains(&magnitude) {
        format!("{value:e}")
    } else {
        format!("{value}")
    }
}

/// At most this many samples per run (`run.duration_s / run.ts_s`): 11.6 days at 1 kHz,
/// 5.6 h at 50 kHz, 17 min at 1 MHz. Nothing in a run grows with the sample count except the
/// log, which grows by about 0.3–0.5 KB per cycle.
pub const MAX_SAMPLES: f64 = 1e9;
/// At most this many RK4 steps per run (samples × `run.substeps`): the default 10 substeps for
/// the longest run.
pub const MAX_RK4_STEPS: f64 = 1e10;
/// The shared memory the state, command and cycle channels may map, estimated by
/// [`crate::wire::channels_shm_bytes`]. A fixed bound rather than a share of `/dev/shm`, so that
/// a configuration (and a logged one, replayed elsewhere) gets the same verdict on every
/// machine; a smaller `/dev/shm` (Docker's default is 64 MB) still fails at start-up, with
/// iceoryx2's error.
pub const LOGGER_SHM_LIMIT_BYTES: u64 = 1 << 30;
/// The deepest logger buffer whose channels fit [`LOGGER_SHM_LIMIT_BYTES`].
pub const MAX_LOGGER_BUFFER: u64 = max_logger_buffer();
/// The longest scenario name (it names the run directory).
pub const MAX_SCENARIO_CHARS: usize = 64;
/// The largest configuration read, from a file or a log's metadata.
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;
/// The longest excerpt of the input quoted in an error message, in characters.
pub const MAX_EXCERPT_CHARS: usize = 80;

const fn max_logger_buffer() -> u64 {
    // The estimate grows by the same amount per sample of depth: bisect for the last that fits.
    let (mut fits, mut too_deep) = (1u64, 1u64 << 40);
    while too_deep - fits > 1 {
        let middle = fits + (too_deep - fits) / 2;
        if crate::wire::channels_shm_bytes(middle as usize) <= LOGGER_SHM_LIMIT_BYTES {
            fits = middle;
        } else {
            too_deep = middle;
        }
    }
    fits
}

const DAY_MS: u64 = 86_400_000;
const HOUR_MS: u64 = 3_600_000;

pub const RUN_DURATION_S: KeyRange = KeyRange::above(
    "run.duration_s",
    0.0,
    1e6,
    "s",
    "11.6 days; with run.ts_s at most 1e9 samples",
);
pub const RUN_TS_S: KeyRange = KeyRange::real(
    "run.ts_s",
    1e-6,
    1.0,
    "s",
    "1 Hz to 1 MHz, the rates `anpid run --rate` accepts",
);
pub const RUN_SUBSTEPS: KeyRange = KeyRange::integer(
    "run.substeps",
    1,
    1000,
    "",
    "RK4 steps per sample; samples × substeps at most 1e10",
);
pub const ARM_L1: KeyRange = KeyRange::real("arm.l1", 1e-3, 10.0, "m", "link length");
pub const ARM_L2: KeyRange = KeyRange::real("arm.l2", 1e-3, 10.0, "m", "link length");
pub const ARM_M1: KeyRange = KeyRange::real("arm.m1", 1e-3, 1e4, "kg", "point mass");
pub const ARM_M2: KeyRange = KeyRange::real("arm.m2", 1e-3, 1e4, "kg", "point mass");
pub const ARM_A1: KeyRange = KeyRange::real("arm.a1", 0.0, 1e4, "N m s/rad", "viscous friction");
pub const ARM_A2: KeyRange = KeyRange::real("arm.a2", 0.0, 1e4, "N m s/rad", "viscous friction");
pub const ARM_G: KeyRange = KeyRange::real(
    "arm.g",
    0.0,
    100.0,
    "m/s²",
    "along −y; 0 = none (Jupiter: 24.8)",
);
pub const CONTROLLER_K1: KeyRange =
    KeyRange::real("controller.k1", 0.0, 1e4, "", "integral weight K1");
pub const CONTROLLER_K2: KeyRange =
    KeyRange::real("controller.k2", 0.0, 1e4, "", "proportional weight K2");
pub const CONTROLLER_ALPHA0: KeyRange = KeyRange::real(
    "controller.alpha0",
    0.0,
    1e4,
    "1/s",
    "forgetting rate of k0",
);
pub const CONTROLLER_BETA0: KeyRange =
    KeyRange::real("controller.beta0", 0.0, 1e6, "", "learning rate of k0");
pub const CONTROLLER_ALPHA_W: KeyRange = KeyRange::real(
    "controller.alpha_w",
    0.0,
    1e4,
    "1/s",
    "forgetting rate of the weights",
);
pub const CONTROLLER_BETA_W: KeyRange = KeyRange::real(
    "controller.beta_w",
    0.0,
    1e6,
    "",
    "learning rate of the weights",
);
pub const CONTROLLER_MBAR: KeyRange =
    KeyRange::above("controller.mbar", 0.0, 1e4, "kg", "M̄ = mbar · I");
pub const CONTROLLER_LAMBDA: KeyRange = KeyRange::real(
    "controller.lambda",
    0.0,
    10.0,
    "m",
    "Jacobian damping; 0 = plain inverse",
);
pub const RBF_CENTERS: KeyRange =
    KeyRange::real("rbf.centers", -1e3, 1e3, "rad, rad/s", "every centre");
pub const RBF_WIDTHS: KeyRange = KeyRange::real(
    "rbf.widths",
    1e-6,
    1e3,
    "rad, rad/s",
    "every width; a width of 0 divides by zero",
);
pub const MODEL_L1: KeyRange =
    KeyRange::real("model.l1", 1e-3, 10.0, "m", "ct's model: link length");
pub const MODEL_L2: KeyRange =
    KeyRange::real("model.l2", 1e-3, 10.0, "m", "ct's model: link length");
pub const MODEL_M1: KeyRange =
    KeyRange::real("model.m1", 1e-3, 1e4, "kg", "ct's model: point mass");
pub const MODEL_M2: KeyRange =
    KeyRange::real("model.m2", 1e-3, 1e4, "kg", "ct's model: point mass");
pub const MODEL_A1: KeyRange = KeyRange::real(
    "model.a1",
    0.0,
    1e4,
    "N m s/rad",
    "ct's model: viscous friction",
);
pub const MODEL_A2: KeyRange = KeyRange::real(
    "model.a2",
    0.0,
    1e4,
    "N m s/rad",
    "ct's model: viscous friction",
);
pub const MODEL_G: KeyRange = KeyRange::real("model.g", 0.0, 100.0, "m/s²", "ct's model: gravity");
pub const MODEL_MASS_SCALE: KeyRange = KeyRange::above(
    "model.mass_scale",
    0.0,
    100.0,
    "",
    "multiplies model.m1 and model.m2; 1 = as given",
);
pub const CT_KP: KeyRange = KeyRange::real("ct.kp", 0.0, 1e8, "1/s²", "ct's task-space stiffness");
pub const CT_KD: KeyRange = KeyRange::real("ct.kd", 0.0, 1e5, "1/s", "ct's task-space damping");
pub const ANPID_PLUS_K1: KeyRange =
    KeyRange::real("anpid_plus.k1", 0.0, 1e4, "", "integral weight K1");
pub const ANPID_PLUS_K2: KeyRange =
    KeyRange::real("anpid_plus.k2", 0.0, 1e4, "", "proportional weight K2");
pub const ANPID_PLUS_ALPHA0: KeyRange = KeyRange::real(
    "anpid_plus.alpha0",
    0.0,
    1e4,
    "1/s",
    "forgetting rate of k0",
);
pub const ANPID_PLUS_BETA0: KeyRange =
    KeyRange::real("anpid_plus.beta0", 0.0, 1e6, "", "learning rate of k0");
pub const ANPID_PLUS_ALPHA_W: KeyRange = KeyRange::real(
    "anpid_plus.alpha_w",
    0.0,
    1e4,
    "1/s",
    "forgetting rate of the weights",
);
pub const ANPID_PLUS_BETA_W: KeyRange = KeyRange::real(
    "anpid_plus.beta_w",
    0.0,
    1e6,
    "",
    "learning rate of the weights",
);
pub const ANPID_PLUS_MBAR: KeyRange =
    KeyRange::above("anpid_plus.mbar", 0.0, 1e4, "kg", "M̄ = mbar · I");
pub const ANPID_LINK_K1: KeyRange =
    KeyRange::real("anpid_link.k1", 0.0, 1e4, "", "integral weight K1");
pub const ANPID_LINK_K2: KeyRange =
    KeyRange::real("anpid_link.k2", 0.0, 1e4, "", "proportional weight K2");
pub const ANPID_LINK_ALPHA0: KeyRange = KeyRange::real(
    "anpid_link.alpha0",
    0.0,
    1e4,
    "1/s",
    "forgetting rate of k0",
);
pub const ANPID_LINK_BETA0: KeyRange =
    KeyRange::real("anpid_link.beta0", 0.0, 1e6, "", "learning rate of k0");
pub const ANPID_LINK_K0_MAX: KeyRange =
    KeyRange::real("anpid_link.k0_max", 0.0, 1e6, "", "upper bound of k0");
pub const ANPID_LINK_ALPHA_W: KeyRange = KeyRange::real(
    "anpid_link.alpha_w",
    0.0,
    1e4,
    "1/s",
    "forgetting rate of the weights",
);
pub const ANPID_LINK_BETA_W: KeyRange = KeyRange::real(
    "anpid_link.beta_w",
    0.0,
    1e6,
    "",
    "learning rate of the weights",
);
pub const ANPID_LINK_MBAR: KeyRange =
    KeyRange::above("anpid_link.mbar", 0.0, 1e4, "kg", "M̄ = mbar · I");
pub const ANPID_LINK_AGE_WEIGHT: KeyRange = KeyRange::real(
    "anpid_link.age_weight",
    0.0,
    10.0,
    "",
    "weight of the measured command age in the delay estimate; 0 = not used",
);
pub const ANPID_LINK_DELAY_S: KeyRange = KeyRange::real(
    "anpid_link.delay_s",
    0.0,
    1.0,
    "s",
    "fixed part of the delay estimate",
);
pub const ANPID_LINK_HORIZON_MAX_S: KeyRange = KeyRange::real(
    "anpid_link.horizon_max_s",
    0.0,
    1.0,
    "s",
    "the prediction horizon is the delay estimate clipped to this",
);
pub const ANPID_LINK_ACCEL_REF: KeyRange = KeyRange::real(
    "anpid_link.accel_ref",
    0.0,
    2.0,
    "",
    "weight of the reference's acceleration in the prediction",
);
pub const ANPID_LINK_ACCEL_MEAS: KeyRange = KeyRange::real(
    "anpid_link.accel_meas",
    0.0,
    2.0,
    "",
    "weight of the finite-difference acceleration in the prediction",
);
pub const ANPID_LINK_BACKOFF_S: KeyRange = KeyRange::real(
    "anpid_link.backoff_s",
    0.0,
    1.0,
    "s",
    "delay estimate beyond which K2, the rates and the k0 bound scale down",
);
pub const ANPID_LINK_BACKOFF_POWER: KeyRange = KeyRange::real(
    "anpid_link.backoff_power",
    0.0,
    10.0,
    "",
    "exponent of the back-off (backoff_s / delay)^power",
);
pub const ANPID_LINK_EQUALIZE_S: KeyRange = KeyRange::real(
    "anpid_link.equalize_s",
    0.0,
    0.06,
    "s",
    "total loop delay the torques are held back to; 0 = off",
);
pub const ANPID_LINK_NET_PREDICT: KeyRange = KeyRange::real(
    "anpid_link.net_predict",
    0.0,
    2.0,
    "",
    "weight of the horizon in the network's input; 0 = the measured joints",
);
pub const ANPID_LINK_BETA_FF: KeyRange = KeyRange::real(
    "anpid_link.beta_ff",
    0.0,
    1e6,
    "",
    "learning rate of the reference feedforward; 0 = off",
);
pub const NOISE_SIGMA: KeyRange = KeyRange::real(
    "noise.sigma",
    0.0,
    1e4,
    "N m",
    "torque noise per sample; 0 = none",
);
pub const NOISE_SEED: KeyRange = KeyRange::integer(
    "noise.seed",
    0,
    i64::MAX as u64,
    "",
    "any seed TOML can write (its integers are signed 64-bit)",
);
pub const REFERENCE_POINT: KeyRange = KeyRange::real(
    "reference.<point>",
    -20.0,
    20.0,
    "m",
    "every coordinate of center, from, via, to, lead_in, cycle; the path must also stay in \
     the workspace [abs(l2 − l1), l1 + l2]",
);
pub const REFERENCE_LEAD_IN: KeyRange = KeyRange::integer(
    "reference.lead_in",
    1,
    1000,
    "points",
    "multistep waypoints before the cycle",
);
pub const REFERENCE_CYCLE: KeyRange = KeyRange::integer(
    "reference.cycle",
    0,
    1000,
    "points",
    "multistep waypoints that repeat",
);
pub const REFERENCE_HOLD_S: KeyRange =
    KeyRange::real("reference.hold_s", 0.0, 1e6, "s", "multistep hold");
pub const REFERENCE_MOVE_S: KeyRange =
    KeyRange::real("reference.move_s", 1e-3, 1e6, "s", "multistep move");
pub const REFERENCE_RADIUS: KeyRange =
    KeyRange::above("reference.radius", 0.0, 20.0, "m", "circle");
pub const REFERENCE_FREQUENCY_HZ: KeyRange = KeyRange::real(
    "reference.frequency_hz",
    -1e3,
    1e3,
    "Hz",
    "circle; negative runs clockwise",
);
pub const REFERENCE_START_S: KeyRange = KeyRange::real(
    "reference.start_s",
    0.0,
    1e6,
    "s",
    "line and via_point: start of the move",
);
pub const REFERENCE_DURATION_S: KeyRange = KeyRange::real(
    "reference.duration_s",
    1e-3,
    1e6,
    "s",
    "line and via_point: length of the move",
);
pub const METRICS_WINDOW_START_S: KeyRange = KeyRange::real(
    "metrics.window_start_s",
    0.0,
    1e6,
    "s",
    "start of the metric window",
);
pub const METRICS_WINDOW_END_S: KeyRange = KeyRange::real(
    "metrics.window_end_s",
    0.0,
    1e6,
    "s",
    "end of the metric window, not before its start",
);
pub const LOOP_DEADLINE_FRACTION: KeyRange = KeyRange::above(
    "loop.deadline_fraction",
    0.0,
    1.0,
    "",
    "of Ts: torque_k is due within its period",
);
pub const LOOP_MAX_CONSECUTIVE_MISSES: KeyRange = KeyRange::integer(
    "loop.max_consecutive_misses",
    0,
    1_000_000_000,
    "",
    "0 = never declare the controller lost; or loop.controller_lost_after_ms",
);
pub const LOOP_CONTROLLER_LOST_AFTER_MS: KeyRange = KeyRange::real(
    "loop.controller_lost_after_ms",
    0.0,
    DAY_MS as f64,
    "ms",
    "0 = never; default 50 ms (a count of periods, rounded up)",
);
pub const LOOP_WATCHDOG_MS: KeyRange = KeyRange::integer(
    "loop.watchdog_ms",
    1,
    HOUR_MS,
    "ms",
    "one hour; and longer than Ts when paced",
);
pub const LOOP_SPIN_US: KeyRange = KeyRange::integer(
    "loop.spin_us",
    0,
    1_000_000,
    "µs",
    "and shorter than Ts when paced",
);
pub const LOOP_CONNECT_TIMEOUT_MS: KeyRange =
    KeyRange::integer("loop.connect_timeout_ms", 1, HOUR_MS, "ms", "one hour");
pub const LOOP_LOGGER_BUFFER: KeyRange = KeyRange::integer(
    "loop.logger_buffer",
    1,
    MAX_LOGGER_BUFFER,
    "samples",
    "the state, command, cycle and late channels map at most 1 GiB of shared memory (about \
     3.3 KB per sample of depth)",
);
pub const RT_CPU: KeyRange = KeyRange::integer(
    "rt.<process>.cpu",
    0,
    1023,
    "",
    "CPU_SETSIZE; whether the CPU exists is checked when applied",
);
pub const RT_FIFO_PRIORITY: KeyRange = KeyRange::integer(
    "rt.<process>.fifo_priority",
    1,
    99,
    "",
    "SCHED_FIFO priority; omit for SCHED_OTHER",
);
pub const RT_PREFAULT_STACK_KIB: KeyRange = KeyRange::integer(
    "rt.<process>.prefault_stack_kib",
    0,
    262_144,
    "KiB",
    "256 MiB; more than the thread's stack degrades",
);
pub const RT_PREFAULT_HEAP_KIB: KeyRange = KeyRange::integer(
    "rt.<process>.prefault_heap_kib",
    0,
    4_194_304,
    "KiB",
    "4 GiB, touched (and locked with mlockall) at start-up",
);
pub const RT_TIMER_SLACK_NS: KeyRange = KeyRange::integer(
    "rt.<process>.timer_slack_ns",
    1,
    1_000_000_000,
    "ns",
    "omit to keep the default (50 µs)",
);
pub const RT_CPU_DMA_LATENCY_US: KeyRange = KeyRange::integer(
    "rt.<process>.cpu_dma_latency_us",
    0,
    2_000_000_000,
    "µs",
    "PM QoS request held on /dev/cpu_dma_latency (0: the shallowest idle state); -1 leaves it \
     alone; the kernel's own limit is 2000 s",
);
pub const LOG_SCENE_RATE_HZ: KeyRange = KeyRange::above(
    "log.scene_rate_hz",
    0.0,
    1e3,
    "Hz",
    "arm drawing; a display shows at most ~60",
);
pub const LOG_LIVE_RATE_HZ: KeyRange = KeyRange::above(
    "log.live_rate_hz",
    0.0,
    1e3,
    "Hz",
    "live view; a display shows at most ~60",
);
pub const LOG_FLUSH_INTERVAL_MS: KeyRange =
    KeyRange::integer("log.flush_interval_ms", 1, DAY_MS, "ms", "one day");
pub const LOG_ZSTD_LEVEL: KeyRange =
    KeyRange::integer("log.zstd_level", 0, 19, "", "0 = the library default");
pub const LOG_SUMMARY_INTERVAL_S: KeyRange = KeyRange::real(
    "log.summary_interval_s",
    1e-3,
    3600.0,
    "s",
    "latency summary period",
);
pub const LOG_SNAPSHOT_INTERVAL_S: KeyRange = KeyRange::real(
    "log.snapshot_interval_s",
    1e-3,
    3600.0,
    "s",
    "controller snapshot period: where a sliced replay can start",
);

/// Every row, in the order of the configuration files.
pub const ALL: &[&KeyRange] = &[
    &RUN_DURATION_S,
    &RUN_TS_S,
    &RUN_SUBSTEPS,
    &ARM_L1,
    &ARM_L2,
    &ARM_M1,
    &ARM_M2,
    &ARM_A1,
    &ARM_A2,
    &ARM_G,
    &CONTROLLER_K1,
    &CONTROLLER_K2,
    &CONTROLLER_ALPHA0,
    &CONTROLLER_BETA0,
    &CONTROLLER_ALPHA_W,
    &CONTROLLER_BETA_W,
    &CONTROLLER_MBAR,
    &CONTROLLER_LAMBDA,
    &RBF_CENTERS,
    &RBF_WIDTHS,
    &MODEL_L1,
    &MODEL_L2,
    &MODEL_M1,
    &MODEL_M2,
    &MODEL_A1,
    &MODEL_A2,
    &MODEL_G,
    &MODEL_MASS_SCALE,
    &CT_KP,
    &CT_KD,
    &ANPID_PLUS_K1,
    &ANPID_PLUS_K2,
    &ANPID_PLUS_ALPHA0,
    &ANPID_PLUS_BETA0,
    &ANPID_PLUS_ALPHA_W,
    &ANPID_PLUS_BETA_W,
    &ANPID_PLUS_MBAR,
    &ANPID_LINK_K1,
    &ANPID_LINK_K2,
    &ANPID_LINK_ALPHA0,
    &ANPID_LINK_BETA0,
    &ANPID_LINK_K0_MAX,
    &ANPID_LINK_ALPHA_W,
    &ANPID_LINK_BETA_W,
    &ANPID_LINK_MBAR,
    &ANPID_LINK_AGE_WEIGHT,
    &ANPID_LINK_DELAY_S,
    &ANPID_LINK_HORIZON_MAX_S,
    &ANPID_LINK_ACCEL_REF,
    &ANPID_LINK_ACCEL_MEAS,
    &ANPID_LINK_BACKOFF_S,
    &ANPID_LINK_BACKOFF_POWER,
    &ANPID_LINK_EQUALIZE_S,
    &ANPID_LINK_NET_PREDICT,
    &ANPID_LINK_BETA_FF,
    &NOISE_SIGMA,
    &NOISE_SEED,
    &REFERENCE_POINT,
    &REFERENCE_LEAD_IN,
    &REFERENCE_CYCLE,
    &REFERENCE_HOLD_S,
    &REFERENCE_MOVE_S,
    &REFERENCE_RADIUS,
    &REFERENCE_FREQUENCY_HZ,
    &REFERENCE_START_S,
    &REFERENCE_DURATION_S,
    &METRICS_WINDOW_START_S,
    &METRICS_WINDOW_END_S,
    &LOOP_DEADLINE_FRACTION,
    &LOOP_MAX_CONSECUTIVE_MISSES,
    &LOOP_CONTROLLER_LOST_AFTER_MS,
    &LOOP_WATCHDOG_MS,
    &LOOP_SPIN_US,
    &LOOP_CONNECT_TIMEOUT_MS,
    &LOOP_LOGGER_BUFFER,
    &RT_CPU,
    &RT_FIFO_PRIORITY,
    &RT_PREFAULT_STACK_KIB,
    &RT_PREFAULT_HEAP_KIB,
    &RT_TIMER_SLACK_NS,
    &RT_CPU_DMA_LATENCY_US,
    &LOG_SCENE_RATE_HZ,
    &LOG_LIVE_RATE_HZ,
    &LOG_FLUSH_INTERVAL_MS,
    &LOG_ZSTD_LEVEL,
    &LOG_SUMMARY_INTERVAL_S,
    &LOG_SNAPSHOT_INTERVAL_S,
];

/// The rules that tie keys together or bound the input itself, as the README lists them.
pub fn cross_key_rules() -> Vec<(&'static str, String)> {
    vec![
        (
            "run.scenario",
            format!(
                "1–{MAX_SCENARIO_CHARS} letters, digits, `_` or `-` (it names the run directory)"
            ),
        ),
        (
            "run.duration_s / run.ts_s",
            format!("at most {} samples", number(MAX_SAMPLES)),
        ),
        (
            "samples × run.substeps",
            format!("at most {} RK4 steps", number(MAX_RK4_STEPS)),
        ),
        (
            "metrics.window_end_s",
            "not before metrics.window_start_s".into(),
        ),
        (
            "model.m1, model.m2",
            "times model.mass_scale also in the range of model.m1".into(),
        ),
        ("loop.spin_us", "shorter than Ts when loop.paced".into()),
        ("loop.watchdog_ms", "longer than Ts when loop.paced".into()),
        (
            "loop.logger_buffer",
            format!(
                "estimated shared memory of the four channels at most {} GiB",
                LOGGER_SHM_LIMIT_BYTES >> 30
            ),
        ),
        (
            "reference",
            "every key point and the sampled path inside the workspace [abs(l2 − l1), l1 + l2]"
                .into(),
        ),
        (
            "the configuration text",
            format!(
                "at most {} MiB of UTF-8 (a file or a log's metadata); errors quote at most \
                 {MAX_EXCERPT_CHARS} characters of it",
                MAX_CONFIG_BYTES >> 20
            ),
        ),
    ]
}

/// The range table as Markdown, for the README.
pub fn markdown_table() -> String {
    let mut out = String::from("| key | range | unit | note |\n|---|---|---|---|\n");
    for row in ALL {
        out.push_str(&format!(
            "| `{}` | {} | {} | {} |\n",
            row.key,
            row.interval(),
            row.unit,
            row.note
        ));
    }
    out.push_str("\n| rule | limit |\n|---|---|\n");
    for (what, limit) in cross_key_rules() {
        out.push_str(&format!("| {what} | {limit} |\n"));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{BUILTIN_FILES, Config, ConfigError};

    /// The row a leaf of the resolved TOML belongs to: `rt.plant.cpu` → `rt.<process>.cpu`,
    /// `reference.center` → `reference.<point>`.
    fn row_key(path: &str) -> String {
        let parts: Vec<&str> = path.split('.').collect();
        match parts.as_slice() {
            ["rt", _, field] => format!("rt.<process>.{field}"),
            ["reference", "center" | "from" | "via" | "to"] => "reference.<point>".into(),
            // anpid_plus has a network of its own, bounded as [rbf].
            ["anpid_plus" | "anpid_link", "rbf", field] => format!("rbf.{field}"),
            _ => path.to_owned(),
        }
    }

    fn numeric_leaves(prefix: &str, value: &toml::Value, out: &mut Vec<String>) {
        match value {
            toml::Value::Table(table) => {
                for (key, value) in table {
                    let path = if prefix.is_empty() {
                        key.clone()
                    } else {
                        format!("{prefix}.{key}")
                    };
                    numeric_leaves(&path, value, out);
                }
            }
            toml::Value::Array(items) => {
                let mut numeric = Vec::new();
                for item in items {
                    numeric_leaves(prefix, item, &mut numeric);
                }
                if !numeric.is_empty() {
                    out.push(prefix.to_owned());
                }
            }
            toml::Value::Integer(_) | toml::Value::Float(_) => out.push(prefix.to_owned()),
            _ => {}
        }
    }

    fn row(key: &str) -> Option<&'static KeyRange> {
        ALL.iter().copied().find(|row| row.key == key)
    }

    #[test]
    fn every_numeric_key_of_every_shipped_file_has_a_row_and_every_row_a_key() {
        let mut used = std::collections::BTreeSet::new();
        for (name, _) in BUILTIN_FILES {
            let config = Config::builtin(name).unwrap();
            let value: toml::Value = toml::from_str(&config.to_toml()).unwrap();
            let mut leaves = Vec::new();
            numeric_leaves("", &value, &mut leaves);
            for leaf in leaves {
                let key = row_key(&leaf);
                assert!(row(&key).is_some(), "{name}: `{leaf}` has no range row");
                used.insert(key);
            }
        }
        // The points of a multistep are checked one by one against the point row too.
        used.insert("reference.<point>".into());
        // The controller-lost limit is unset in every shipped file (its default applies).
        used.insert(LOOP_MAX_CONSECUTIVE_MISSES.key.into());
        used.insert(LOOP_CONTROLLER_LOST_AFTER_MS.key.into());
        for row in ALL {
            assert!(used.contains(row.key), "row {} matches no key", row.key);
        }
        let mut keys: Vec<_> = ALL.iter().map(|row| row.key).collect();
        keys.sort_unstable();
        keys.dedup();
        assert_eq!(keys.len(), ALL.len(), "a key has two rows");
    }

    /// A value just outside the row at each end that the key's type can hold, as TOML.
    fn outside_values(row: &KeyRange) -> Vec<String> {
        match row.limits {
            Limits::Real {
                min,
                min_exclusive,
                max,
            } => {
                let below = if min_exclusive {
                    min
                } else {
                    min - min.abs().max(1.0) * 1e-6
                };
                vec![
                    format!("{below:?}"),
                    format!("{:?}", max + max.abs().max(1.0) * 1e-6),
                    "nan".into(),
                    "-inf".into(),
                ]
            }
            Limits::Integer { min, max } => {
                let mut values = Vec::new();
                if min > 0 {
                    values.push((min - 1).to_string());
                }
                if max < u64::from(u32::MAX) {
                    values.push((max + 1).to_string());
                }
                values
            }
        }
    }

    /// The file to start from, the override of `row` set to `value`, and the key the error
    /// must name.
    fn assignment(row: &KeyRange, value: &str) -> (&'static str, String, String) {
        let good_row = "[-3.0, -2.0, -1.0, 0.0]";
        let points = |n: usize| vec!["[0.2, 0.1]"; n].join(", ");
        match row.key {
            "rbf.centers" => (
                "default",
                format!(
                    "rbf.centers=[{good_row}, [0.75, {value}, 2.25, 3.0], {good_row}, {good_row}]"
                ),
                "rbf.centers[1][1]".into(),
            ),
            "rbf.widths" => (
                "default",
                format!("rbf.widths=[1.0, 0.75, {value}, 6.0]"),
                "rbf.widths[2]".into(),
            ),
            "reference.<point>" => (
                "default",
                format!("reference.center=[0.3, {value}]"),
                "reference.center[1]".into(),
            ),
            "reference.lead_in" | "reference.cycle" => {
                let count: usize = value.parse().unwrap();
                (
                    "case1_multistep",
                    format!("{}=[{}]", row.key, points(count)),
                    row.key.into(),
                )
            }
            key if key.starts_with("reference.") && key.ends_with("_s") => {
                let file = if key.contains("hold") || key.contains("move") {
                    "case1_multistep"
                } else {
                    "case3_line"
                };
                (file, format!("{key}={value}"), key.into())
            }
            key if key.starts_with("rt.<process>.") => {
                let key = key.replace("<process>", "logger");
                ("default", format!("{key}={value}"), key)
            }
            key => ("default", format!("{key}={value}"), key.into()),
        }
    }

    #[test]
    fn every_bound_of_every_row_is_enforced_naming_the_key() {
        let mut checked = 0;
        for row in ALL {
            for value in outside_values(row) {
                let (file, set, key) = assignment(row, &value);
                let text = BUILTIN_FILES.iter().find(|(n, _)| *n == file).unwrap().1;
                match Config::from_text("t.toml", text, std::slice::from_ref(&set)) {
                    Err(ConfigError::Invalid {
                        key: named, reason, ..
                    }) => {
                        let reason = reason.to_string();
                        assert_eq!(named, key, "--set {set}: {reason}");
                        // RtSettings::validate words its own rules (priority, zero slack).
                        let own_words = std::ptr::eq(*row, &RT_FIFO_PRIORITY)
                            || (std::ptr::eq(*row, &RT_TIMER_SLACK_NS) && value == "0");
                        assert!(
                            own_words || reason.contains(&row.describe()),
                            "--set {set}: {reason}"
                        );
                    }
                    other => panic!("--set {set} was not rejected by its range: {other:?}"),
                }
                checked += 1;
            }
        }
        assert!(checked > 100, "{checked}");
    }

    #[test]
    fn values_at_the_bounds_are_accepted() {
        for set in [
            "run.ts_s=1e-6",
            "run.ts_s=1.0",
            "run.substeps=1000",
            "noise.sigma=1e4",
            "loop.max_consecutive_misses=0",
            "loop.watchdog_ms=3600000",
            "loop.deadline_fraction=1.0",
            "rt.plant.fifo_priority=99",
            "rt.plant.timer_slack_ns=1000000000",
            "rt.logger.cpu=1023",
            "log.zstd_level=19",
            "controller.lambda=0.0",
            "noise.seed=9223372036854775807",
        ] {
            Config::from_text("t.toml", BUILTIN_FILES[0].1, &[set.into()])
                .unwrap_or_else(|error| panic!("--set {set}: {error}"));
        }
        let deepest = format!("loop.logger_buffer={MAX_LOGGER_BUFFER}");
        Config::from_text("t.toml", BUILTIN_FILES[0].1, &[deepest]).unwrap();
    }

    #[test]
    fn intervals_print_their_bounds_and_units() {
        assert_eq!(RUN_TS_S.describe(), "[1e-6, 1] s");
        assert_eq!(RUN_DURATION_S.describe(), "(0, 1e6] s");
        assert_eq!(LOOP_DEADLINE_FRACTION.describe(), "(0, 1]");
        assert_eq!(RT_FIFO_PRIORITY.describe(), "[1, 99]");
        assert_eq!(number(0.5), "0.5");
        assert_eq!(number(-1e3), "-1000");
        assert_eq!(number(2.5e-7), "2.5e-7");
        assert!(!RUN_TS_S.contains(f64::NAN));
        assert!(RUN_TS_S.contains(1e-6) && !RUN_TS_S.contains(9.9e-7));
        assert!(!RUN_DURATION_S.contains(0.0) && RUN_DURATION_S.contains(1e6));
    }

    #[test]
    fn the_deepest_logger_buffer_is_the_last_within_the_shared_memory_limit() {
        use crate::wire::channels_shm_bytes;
        let deepest = MAX_LOGGER_BUFFER as usize;
        assert!(channels_shm_bytes(deepest) <= LOGGER_SHM_LIMIT_BYTES);
        assert!(channels_shm_bytes(deepest + 1) > LOGGER_SHM_LIMIT_BYTES);
        // The shipped depth maps tens of MB, not GB.
        let shipped = channels_shm_bytes(16_384);
        assert!((20 << 20..60 << 20).contains(&shipped), "{shipped}");
        assert_eq!(channels_shm_bytes(usize::MAX), u64::MAX);
    }

    #[test]
    fn the_markdown_table_lists_every_row_and_rule() {
        let table = markdown_table();
        for row in ALL {
            assert!(
                table.contains(&format!("| `{}` | {} |", row.key, row.interval())),
                "{}",
                row.key
            );
        }
        assert!(table.contains("1e9 samples"));
        assert!(table.contains("at most 1 GiB"));
    }

    /// Every shipped file quotes every row in its `# ranges:` comments as `leaf interval unit`.
    #[test]
    fn the_shipped_files_document_every_range() {
        for (name, text) in BUILTIN_FILES {
            for row in ALL {
                let leaf = row.key.rsplit('.').next().unwrap_or(row.key);
                let documented = format!("{leaf} {}", row.describe());
                assert!(
                    text.lines().any(|line| line
                        .split_once('#')
                        .is_some_and(|(_, comment)| comment.contains(&documented))),
                    "config/{name}.toml does not document `{documented}`"
                );
            }
        }
    }

    /// The README shows the table as the code defines it (regenerate with the ignored test
    /// below and paste it between the markers).
    #[test]
    fn the_readme_shows_the_range_table() {
        let readme = include_str!("../../README.md");
        let start = readme
            .find("<!-- ranges:begin -->\n")
            .expect("README has the ranges:begin marker")
            + "<!-- ranges:begin -->\n".len();
        let end = readme
            .find("<!-- ranges:end -->")
            .expect("README has the ranges:end marker");
        assert_eq!(
            &readme[start..end],
            markdown_table(),
            "README.md's range table is stale: `cargo test --lib config::ranges::tests::print \
             -- --ignored --nocapture` prints the current one"
        );
    }

    /// `cargo test --lib config::ranges::tests::print -- --ignored --nocapture` prints the
    /// README table.
    #[test]
    #[ignore]
    fn print_the_markdown_table() {
        print!("{}", markdown_table());
    }
}
