//! How a process asks to be set up for real-time work ([`RtSettings`], the `rt.*` sections of
//! a configuration) and the checks that hold on every machine; [`crate::platform::rt`] applies
//! them.

use serde::{Deserialize, Serialize};

/// How a process prepares itself for real-time work. Read from the config file; every field may
/// be omitted.
///
/// The default asks for no pinning, `SCHED_OTHER`, no `mlockall`, timer slack untouched, a
/// 256 KiB stack prefault (cheap, and it covers the stack depth of the control loop so its first
/// cycles take no page faults) and a PM QoS hold of `/dev/cpu_dma_latency` at 0 µs, the one step
/// of the default that needs privileges (root, by the device's mode): without them it degrades
/// with a warning.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RtSettings {
    /// Pin the calling thread (and every thread it spawns afterwards) to this CPU.
    pub cpu: Option<usize>,
    /// `SCHED_FIFO` priority, 1..=99; `None` leaves the thread at `SCHED_OTHER`.
    pub fifo_priority: Option<i32>,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`, so no page of the process is ever paged out or
    /// faulted in lazily.
    pub mlockall: bool,
    /// Stack to touch once at start-up, in KiB (0 = none).
    pub prefault_stack_kib: usize,
    /// Heap to touch once and keep in the allocator, in KiB (0 = none).
    pub prefault_heap_kib: usize,
    /// Timer slack in ns (`PR_SET_TIMERSLACK`); `None` leaves the default (50 µs). The kernel
    /// ignores slack for `SCHED_FIFO` threads, so this matters for `SCHED_OTHER` runs.
    pub timer_slack_ns: Option<u64>,
    /// PM QoS request held for the process's lifetime: `/dev/cpu_dma_latency` is opened and this
    /// many µs written to it, which keeps the CPUs out of idle states slower to leave than
    /// that (`0`: the shallowest, as cyclictest does). [`LEAVE_CPU_DMA_LATENCY`] (`-1`) leaves
    /// the system setting alone. The request is system-wide, so one process per run is enough:
    /// the shipped configurations hold it in the plant and set `-1` for the others.
    pub cpu_dma_latency_us: i32,
    /// Turn every failed step into an error instead of a warning in the report.
    pub require_rt: bool,
}

/// [`RtSettings::cpu_dma_latency_us`] value that leaves `/dev/cpu_dma_latency` alone.
pub const LEAVE_CPU_DMA_LATENCY: i32 = -1;

impl Default for RtSettings {
    fn default() -> Self {
        Self {
            cpu: None,
            fifo_priority: None,
            mlockall: false,
            prefault_stack_kib: 256,
            prefault_heap_kib: 0,
            timer_slack_ns: None,
            cpu_dma_latency_us: 0,
            require_rt: false,
        }
    }
}

/// Lowest and highest `SCHED_FIFO` priority on Linux.
pub const FIFO_PRIORITY_RANGE: std::ops::RangeInclusive<i32> = 1..=99;

/// Why an [`RtSettings`] value is rejected before anything is applied.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RtSettingsError {
    #[error("fifo_priority {0} is outside 1..=99 (omit it to stay at SCHED_OTHER)")]
    FifoPriorityOutOfRange(i32),
    #[error(
        "timer_slack_ns = 0 would reset the slack to the thread default; omit it to leave the \
         slack unchanged, or use 1 for the smallest slack"
    )]
    ZeroTimerSlack,
    #[error("timer_slack_ns {0} does not fit in this platform's unsigned long")]
    TimerSlackTooLarge(u64),
    #[error(
        "cpu_dma_latency_us {0} is negative: use a latency in µs (0 = shallowest idle state) or \
         -1 to leave /dev/cpu_dma_latency alone"
    )]
    NegativeCpuDmaLatency(i32),
}

impl RtSettings {
    /// Checks the values that are wrong on every machine. Whether the CPU exists or the
    /// privileges suffice is only known when applying.
    pub fn validate(&self) -> Result<(), RtSettingsError> {
        if let Some(priority) = self.fifo_priority
            && !FIFO_PRIORITY_RANGE.contains(&priority)
        {
            return Err(RtSettingsError::FifoPriorityOutOfRange(priority));
        }
        if let Some(slack) = self.timer_slack_ns {
            if slack == 0 {
                return Err(RtSettingsError::ZeroTimerSlack);
            }
            // The kernel takes an unsigned long, which is a usize on every Linux target.
            if usize::try_from(slack).is_err() {
                return Err(RtSettingsError::TimerSlackTooLarge(slack));
            }
        }
        if self.cpu_dma_latency_us < LEAVE_CPU_DMA_LATENCY {
            return Err(RtSettingsError::NegativeCpuDmaLatency(
                self.cpu_dma_latency_us,
            ));
        }
        Ok(())
    }
}
