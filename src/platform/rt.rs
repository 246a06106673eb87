//! Clocks, sleeping and real-time process setup (Linux).
//!
//! Real-time safety: functions marked **RT-safe** do not allocate, lock, format or make any
//! syscall other than reading the clock or sleeping on it, so they may be called inside the
//! control loop. Everything else belongs to start-up or reporting.
//!
//! Why the setup looks the way it does (measured on the 2-vCPU project VM, see
//! `notes/timing.md`): pinning plus `SCHED_FIFO` cut the worst wake-up from ~7 ms to ~0.5–2 ms,
//! an absolute-deadline sleep keeps the period grid free of drift, and a short spin before the
//! deadline removes the ~30 µs idle-exit cost of the vCPU. Spinning a whole period under
//! `SCHED_FIFO` is never done here: the kernel's fair server steals ~50 ms/s from such a spinner.

use std::fmt;
use std::io;

use serde::{Deserialize, Serialize};

use crate::config::rt_settings::{LEAVE_CPU_DMA_LATENCY, RtSettings, RtSettingsError};

const NANOS_PER_SECOND: u64 = 1_000_000_000;

// ---------------------------------------------------------------------------------------------
// Clocks and sleeping
// ---------------------------------------------------------------------------------------------

/// `CLOCK_MONOTONIC` in nanoseconds. **RT-safe** (vDSO clock read, no syscall on x86_64/tsc).
///
/// rustix's raw-syscall backend calls the vDSO's `clock_gettime` as libc does; it looks the
/// vDSO up on its first call (one `prctl(PR_GET_AUXV)`), which [`apply_rt_settings`] makes
/// before any loop runs.
///
/// Every timestamp in anpid comes from this clock, so stamps taken in different processes on the
/// same machine are directly comparable.
#[inline]
pub fn now_ns() -> u64 {
    // CLOCK_MONOTONIC always exists on Linux: rustix's `ClockId` holds only clocks that cannot
    // fail.
    let now = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    // The monotonic clock counts from boot, so both fields are non-negative.
    (now.tv_sec as u64) * NANOS_PER_SECOND + now.tv_nsec as u64
}

/// Sleeps until `CLOCK_MONOTONIC` reaches `deadline_ns` (absolute, so the period grid never
/// drifts). Returns at once if the deadline has passed. **RT-safe**.
///
/// Never returns before the deadline: a signal interrupting the sleep just re-arms the same
/// absolute deadline.
pub fn sleep_until_ns(deadline_ns: u64) {
    // A loop running behind schedule must not enter the kernel for a deadline already past:
    // measured on the project VM, `clock_nanosleep` on a past deadline still cost ~25 µs per
    // call, which capped a paced 30 kHz loop at 26 kHz while it ran free at 119 kHz.
    if now_ns() >= deadline_ns {
        return;
    }
    let deadline = timespec_from_ns(deadline_ns);
    // `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, …)`, one syscall per wake-up.
    while let Err(rustix::io::Errno::INTR) =
        rustix::thread::clock_nanosleep_absolute(rustix::time::ClockId::Monotonic, &deadline)
    {}
}

/// Hybrid wait: sleeps (absolute) until `deadline_ns − spin_ns`, then spins on [`now_ns`] until
/// the deadline; `spin_ns = 0` is a pure sleep. Returns the wake time, always `>= deadline_ns`.
/// **RT-safe**.
///
/// The spin buys sub-µs wake-ups at the cost of burning `spin_ns` of CPU per period; keep it to
/// tens of µs (20–100 µs on the project VM).
pub fn wait_until_ns(deadline_ns: u64, spin_ns: u64) -> u64 {
    if spin_ns == 0 {
        sleep_until_ns(deadline_ns);
        return now_ns();
    }
    sleep_until_ns(deadline_ns.saturating_sub(spin_ns));
    loop {
        let now = now_ns();
        if now >= deadline_ns {
            return now;
        }
        std::hint::spin_loop();
    }
}

/// Nanoseconds as a rustix `Timespec` (an absolute deadline or a timeout).
pub fn timespec_from_ns(ns: u64) -> rustix::time::Timespec {
    rustix::time::Timespec {
        // u64 nanoseconds / 1e9 is below 2^35, which every i64 holds.
        tv_sec: (ns / NANOS_PER_SECOND) as i64,
        // Always < 1e9, which fits every c_long.
        tv_nsec: (ns % NANOS_PER_SECOND) as _,
    }
}

/// The CPU the calling thread is running on right now (`sched_getcpu`); always known on Linux.
pub fn current_cpu() -> Option<usize> {
    // getcpu cannot fail on Linux (rustix reads it through the vDSO where there is one).
    Some(rustix::thread::sched_getcpu())
}

/// The calling thread's scheduling policy, e.g. `"SCHED_FIFO:80"` or `"SCHED_OTHER"`.
pub fn current_sched() -> String {
    // libc: rustix has no sched_getscheduler nor sched_getparam.
    // SAFETY: pid 0 means the calling thread; the call only reads kernel state.
    let policy = unsafe { libc::sched_getscheduler(0) };
    if policy < 0 {
        return format!("unknown ({})", io::Error::last_os_error());
    }
    // SAFETY: an all-zero sched_param is a valid value of this plain C struct.
    let mut param: libc::sched_param = unsafe { std::mem::zeroed() };
    // SAFETY: `param` is a valid, writable sched_param; pid 0 means the calling thread.
    let priority = if unsafe { libc::sched_getparam(0, &mut param) } == 0 {
        param.sched_priority
    } else {
        0
    };
    // The reset-on-fork flag is reported OR-ed into the policy; it is not a policy of its own.
    match policy & !libc::SCHED_RESET_ON_FORK {
        libc::SCHED_FIFO => format!("SCHED_FIFO:{priority}"),
        libc::SCHED_RR => format!("SCHED_RR:{priority}"),
        libc::SCHED_OTHER => "SCHED_OTHER".to_owned(),
        libc::SCHED_BATCH => "SCHED_BATCH".to_owned(),
        libc::SCHED_IDLE => "SCHED_IDLE".to_owned(),
        libc::SCHED_DEADLINE => "SCHED_DEADLINE".to_owned(),
        other => format!("policy {other}"),
    }
}

// ---------------------------------------------------------------------------------------------
// Real-time settings
// ---------------------------------------------------------------------------------------------

/// One step of [`apply_rt_settings`], in the order they are applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RtStep {
    PinCpu,
    SchedFifo,
    Mlockall,
    PrefaultStack,
    PrefaultHeap,
    TimerSlack,
    CpuDmaLatency,
}

impl RtStep {
    pub fn name(self) -> &'static str {
        match self {
            RtStep::PinCpu => "pin_cpu",
            RtStep::SchedFifo => "sched_fifo",
            RtStep::Mlockall => "mlockall",
            RtStep::PrefaultStack => "prefault_stack",
            RtStep::PrefaultHeap => "prefault_heap",
            RtStep::TimerSlack => "timer_slack",
            RtStep::CpuDmaLatency => "cpu_dma_latency",
        }
    }
}

impl fmt::Display for RtStep {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// What became of one step.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RtStepResult {
    Applied,
    NotRequested,
    /// The step failed and the process carries on without it.
    Degraded {
        reason: String,
    },
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct RtStepOutcome {
    pub step: RtStep,
    /// The requested value in words, e.g. `"cpu 1"`, `"SCHED_FIFO:80"`, `"256 KiB"`.
    pub requested: String,
    pub result: RtStepResult,
}

/// What [`apply_rt_settings`] achieved; meant to be printed at start-up and stored with the run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct RtReport {
    /// The CPU the thread runs on after pinning; `None` when not pinned.
    pub cpu: Option<usize>,
    /// The scheduling policy after setup, as [`current_sched`] reports it.
    pub sched: String,
    /// Whether memory is locked.
    pub mlockall: bool,
    /// Every step, requested or not, in the order applied.
    pub steps: Vec<RtStepOutcome>,
}

impl RtReport {
    /// `(step, reason)` for every step that degraded.
    pub fn warnings(&self) -> impl Iterator<Item = (RtStep, &str)> {
        self.steps
            .iter()
            .filter_map(|outcome| match &outcome.result {
                RtStepResult::Degraded { reason } => Some((outcome.step, reason.as_str())),
                RtStepResult::Applied | RtStepResult::NotRequested => None,
            })
    }

    /// True when every requested step was applied.
    pub fn fully_applied(&self) -> bool {
        self.warnings().next().is_none()
    }
}

impl fmt::Display for RtReport {
    /// One line per step, prefixed `RT:`, so a start-up log shows every outcome.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for outcome in &self.steps {
            let result = match &outcome.result {
                RtStepResult::Applied => "applied".to_owned(),
                RtStepResult::NotRequested => "not requested".to_owned(),
                RtStepResult::Degraded { reason } => format!("DEGRADED: {reason}"),
            };
            writeln!(f, "RT: {} ({}): {result}", outcome.step, outcome.requested)?;
        }
        let cpu = self
            .cpu
            .map_or_else(|| "unpinned".to_owned(), |cpu| format!("cpu {cpu}"));
        write!(
            f,
            "RT: now {cpu}, {}, mlockall {}",
            self.sched, self.mlockall
        )
    }
}

/// Why [`apply_rt_settings`] refused to continue.
#[derive(Debug, thiserror::Error)]
pub enum RtSetupError {
    #[error("invalid RT settings: {0}")]
    InvalidSettings(#[from] RtSettingsError),
    /// A step failed while `require_rt` was set. Steps applied before it are not rolled back:
    /// the caller is expected to exit.
    #[error("RT step {step} failed and require_rt is set: {reason}")]
    StepFailed {
        step: RtStep,
        #[source]
        reason: StepFailure,
        /// The OS error number, when the failure came from a syscall.
        os_error: Option<i32>,
    },
}

/// Why one RT step failed (without `require_rt`, the text of a degraded step).
#[derive(Debug, thiserror::Error)]
pub enum StepFailure {
    /// Refused in our own words: a CPU outside the allowed set, a size that does not fit, an
    /// allocator that will not keep freed memory.
    #[error("{0}")]
    Refused(String),
    /// A system call (`call`, with its arguments) failed.
    #[error("{call}: {source}")]
    Os {
        call: String,
        #[source]
        source: io::Error,
    },
    /// The heap to prefault could not be reserved.
    #[error("cannot allocate {kib} KiB: {source}")]
    Allocation {
        kib: usize,
        #[source]
        source: std::collections::TryReserveError,
    },
}

impl StepFailure {
    fn plain(reason: String) -> Self {
        Self::Refused(reason)
    }

    fn from_os(call: &str, error: io::Error) -> Self {
        Self::Os {
            call: call.to_owned(),
            source: error,
        }
    }

    /// The OS error number, when the failure came from a syscall.
    fn os_error(&self) -> Option<i32> {
        match self {
            Self::Os { source, .. } => source.raw_os_error(),
            Self::Refused(_) | Self::Allocation { .. } => None,
        }
    }
}

enum Attempt {
    NotRequested,
    Applied,
    Failed(StepFailure),
}

impl From<Result<(), StepFailure>> for Attempt {
    fn from(result: Result<(), StepFailure>) -> Self {
        match result {
            Ok(()) => Attempt::Applied,
            Err(failure) => Attempt::Failed(failure),
        }
    }
}

/// Applies `settings` to the calling thread and process, in this order: CPU pinning,
/// `SCHED_FIFO`, `mlockall`, stack and heap prefault, timer slack, the `/dev/cpu_dma_latency`
/// hold (which lasts until the process exits). Not real-time: call it once at
/// start-up, before spawning threads (pinning and policy are inherited by threads spawned later)
/// and before allocating the big buffers (so `MCL_FUTURE` locks them as they are mapped).
///
/// A failing step is recorded as degraded in the report and the rest still run, unless
/// `settings.require_rt`, which turns the first failure into [`RtSetupError::StepFailed`]. The
/// library never prints; the caller shows the report (its `Display` gives one line per step).
pub fn apply_rt_settings(settings: &RtSettings) -> Result<RtReport, RtSetupError> {
    settings.validate()?;
    // The first clock read looks the vDSO up (see [`now_ns`]): here, not in the loop.
    now_ns();
    let mut steps = Vec::with_capacity(7);
    let mut conclude = |step: RtStep, requested: String, attempt: Attempt| {
        let result = match attempt {
            Attempt::NotRequested => RtStepResult::NotRequested,
            Attempt::Applied => RtStepResult::Applied,
            Attempt::Failed(failure) if settings.require_rt => {
                return Err(RtSetupError::StepFailed {
                    step,
                    os_error: failure.os_error(),
                    reason: failure,
                });
            }
            Attempt::Failed(failure) => RtStepResult::Degraded {
                reason: failure.to_string(),
            },
        };
        let applied = result == RtStepResult::Applied;
        steps.push(RtStepOutcome {
            step,
            requested,
            result,
        });
        Ok(applied)
    };

    let pinned = match settings.cpu {
        None => conclude(RtStep::PinCpu, "none".to_owned(), Attempt::NotRequested)?,
        Some(cpu) => conclude(RtStep::PinCpu, format!("cpu {cpu}"), pin_to_cpu(cpu).into())?,
    };

    match settings.fifo_priority {
        None => conclude(
            RtStep::SchedFifo,
            "SCHED_OTHER (unchanged)".to_owned(),
            Attempt::NotRequested,
        )?,
        Some(priority) => conclude(
            RtStep::SchedFifo,
            format!("SCHED_FIFO:{priority}"),
            set_fifo_priority(priority).into(),
        )?,
    };

    let memory_locked = if settings.mlockall {
        conclude(
            RtStep::Mlockall,
            "MCL_CURRENT|MCL_FUTURE".to_owned(),
            lock_all_memory().into(),
        )?
    } else {
        conclude(RtStep::Mlockall, "no".to_owned(), Attempt::NotRequested)?
    };

    let stack_kib = settings.prefault_stack_kib;
    let stack_attempt = if stack_kib == 0 {
        Attempt::NotRequested
    } else {
        prefault_stack(stack_kib).into()
    };
    conclude(
        RtStep::PrefaultStack,
        format!("{stack_kib} KiB"),
        stack_attempt,
    )?;

    let heap_kib = settings.prefault_heap_kib;
    let heap_attempt = if heap_kib == 0 {
        Attempt::NotRequested
    } else {
        prefault_heap(heap_kib).into()
    };
    conclude(
        RtStep::PrefaultHeap,
        format!("{heap_kib} KiB"),
        heap_attempt,
    )?;

    match settings.timer_slack_ns {
        None => conclude(
            RtStep::TimerSlack,
            "unchanged".to_owned(),
            Attempt::NotRequested,
        )?,
        Some(slack_ns) => conclude(
            RtStep::TimerSlack,
            format!("{slack_ns} ns"),
            set_timer_slack(slack_ns).into(),
        )?,
    };

    match settings.cpu_dma_latency_us {
        LEAVE_CPU_DMA_LATENCY => conclude(
            RtStep::CpuDmaLatency,
            "left alone".to_owned(),
            Attempt::NotRequested,
        )?,
        latency_us => conclude(
            RtStep::CpuDmaLatency,
            format!("{latency_us} us"),
            hold_cpu_dma_latency(latency_us).into(),
        )?,
    };

    Ok(RtReport {
        cpu: if pinned { current_cpu() } else { None },
        sched: current_sched(),
        mlockall: memory_locked,
        steps,
    })
}

fn pin_to_cpu(cpu: usize) -> Result<(), StepFailure> {
    // Only CPUs in our allowed set can be pinned to; checking first also keeps an absurd index
    // away from CPU_SET, which would index out of bounds.
    let allowed: Vec<usize> = core_affinity::get_core_ids()
        .ok_or_else(|| StepFailure::plain("cannot read the CPU affinity mask".to_owned()))?
        .into_iter()
        .map(|core| core.id)
        .collect();
    if !allowed.contains(&cpu) {
        return Err(StepFailure::plain(format!(
            "cpu {cpu} is not among the CPUs this process may use {allowed:?}"
        )));
    }
    if core_affinity::set_for_current(core_affinity::CoreId { id: cpu }) {
        Ok(())
    } else {
        // set_for_current returns right after the failed sched_setaffinity, so errno is its.
        Err(StepFailure::from_os(
            &format!("sched_setaffinity(cpu {cpu})"),
            io::Error::last_os_error(),
        ))
    }
}

fn set_fifo_priority(priority: i32) -> Result<(), StepFailure> {
    // libc: rustix has no sched_setscheduler.
    // SAFETY: an all-zero sched_param is a valid value of this plain C struct.
    let mut param: libc::sched_param = unsafe { std::mem::zeroed() };
    param.sched_priority = priority;
    // SAFETY: `param` is a valid sched_param; pid 0 means the calling thread on Linux.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 {
        Ok(())
    } else {
        Err(StepFailure::from_os(
            &format!("sched_setscheduler(SCHED_FIFO, {priority})"),
            io::Error::last_os_error(),
        ))
    }
}

fn lock_all_memory() -> Result<(), StepFailure> {
    use rustix::mm::MlockAllFlags;
    rustix::mm::mlockall(MlockAllFlags::CURRENT | MlockAllFlags::FUTURE)
        .map_err(|errno| StepFailure::from_os("mlockall(MCL_CURRENT|MCL_FUTURE)", errno.into()))
}

/// Bytes of stack left below the current frame of the calling thread, if the OS tells.
fn stack_headroom_bytes() -> Option<usize> {
    let here = std::hint::black_box(0u8);
    let here_address = std::ptr::addr_of!(here) as usize;
    // libc: rustix has no pthread calls (the stack bounds are glibc's, not the kernel's).
    // SAFETY: an all-zero pthread_attr_t is valid storage for pthread_getattr_np to fill.
    let mut attributes: libc::pthread_attr_t = unsafe { std::mem::zeroed() };
    // SAFETY: `attributes` is writable storage; pthread_self() is always a valid thread.
    if unsafe { libc::pthread_getattr_np(libc::pthread_self(), &mut attributes) } != 0 {
        return None;
    }
    let mut stack_low: *mut libc::c_void = std::ptr::null_mut();
    let mut stack_size: libc::size_t = 0;
    // SAFETY: `attributes` was initialised by pthread_getattr_np; both outputs are writable.
    let read = unsafe { libc::pthread_attr_getstack(&attributes, &mut stack_low, &mut stack_size) };
    // SAFETY: `attributes` was initialised by pthread_getattr_np and is destroyed exactly once.
    unsafe { libc::pthread_attr_destroy(&mut attributes) };
    if read != 0 {
        return None;
    }
    // The stack grows down from stack_low + stack_size towards stack_low.
    here_address.checked_sub(stack_low as usize)
}

/// Stack kept free beyond the prefault so touching it can never reach the guard page.
const STACK_SAFETY_MARGIN_BYTES: usize = 64 * 1024;
const STACK_PREFAULT_FRAME_BYTES: usize = 16 * 1024;

fn prefault_stack(kib: usize) -> Result<(), StepFailure> {
    let bytes = kib.saturating_mul(1024);
    if let Some(headroom) = stack_headroom_bytes()
        && bytes.saturating_add(STACK_SAFETY_MARGIN_BYTES) > headroom
    {
        return Err(StepFailure::plain(format!(
            "{kib} KiB exceeds the {} KiB of stack left to this thread (minus a {} KiB margin)",
            headroom / 1024,
            STACK_SAFETY_MARGIN_BYTES / 1024
        )));
    }
    touch_stack_frames(bytes.div_ceil(STACK_PREFAULT_FRAME_BYTES), page_size());
    Ok(())
}

/// Touches one page per `page_bytes` of a `STACK_PREFAULT_FRAME_BYTES` frame, then recurses.
/// Recursion (rather than one big array) sizes the touched stack at run time; using the buffer
/// after the recursive call keeps every frame alive so the compiler cannot fold them into one.
#[inline(never)]
fn touch_stack_frames(frames_left: usize, page_bytes: usize) {
    if frames_left == 0 {
        return;
    }
    let mut frame = [0u8; STACK_PREFAULT_FRAME_BYTES];
    let frame = std::hint::black_box(&mut frame);
    for offset in (0..STACK_PREFAULT_FRAME_BYTES).step_by(page_bytes) {
        // SAFETY: offset < frame length, so the pointer stays inside `frame`.
        unsafe { frame.as_mut_ptr().add(offset).write_volatile(1) };
    }
    touch_stack_frames(frames_left - 1, page_bytes);
    std::hint::black_box(&frame);
}

fn prefault_heap(kib: usize) -> Result<(), StepFailure> {
    let bytes = kib
        .checked_mul(1024)
        .ok_or_else(|| StepFailure::plain(format!("{kib} KiB overflows the address space")))?;
    keep_freed_heap_in_process()?;
    let mut buffer: Vec<u8> = Vec::new();
    buffer
        .try_reserve_exact(bytes)
        .map_err(|source| StepFailure::Allocation { kib, source })?;
    let start = buffer.as_mut_ptr();
    for offset in (0..bytes).step_by(page_size()) {
        // SAFETY: offset < capacity; writing (not reading) uninitialised capacity is allowed.
        unsafe { start.add(offset).write_volatile(1) };
    }
    std::hint::black_box(&buffer);
    // Freed here on purpose: the touched (and, with mlockall, locked) pages stay in the
    // allocator's arena for later allocations of the calling thread.
    Ok(())
}

/// Without these, glibc serves big allocations with fresh mmaps and returns freed memory to the
/// kernel, so a prefaulted heap would be gone again right after being freed.
#[cfg(target_env = "gnu")]
fn keep_freed_heap_in_process() -> Result<(), StepFailure> {
    // libc: mallopt tunes glibc's allocator, which no syscall (so no rustix call) reaches.
    // SAFETY: mallopt only adjusts allocator tunables; these are documented values.
    let trim_disabled = unsafe { libc::mallopt(libc::M_TRIM_THRESHOLD, -1) } == 1;
    // SAFETY: as above.
    let mmap_disabled = unsafe { libc::mallopt(libc::M_MMAP_MAX, 0) } == 1;
    if trim_disabled && mmap_disabled {
        Ok(())
    } else {
        Err(StepFailure::plain(
            "mallopt(M_TRIM_THRESHOLD/M_MMAP_MAX) refused; freed heap would return to the OS"
                .to_owned(),
        ))
    }
}

#[cfg(not(target_env = "gnu"))]
fn keep_freed_heap_in_process() -> Result<(), StepFailure> {
    Err(StepFailure::plain(
        "heap prefault needs glibc's mallopt to keep freed memory in the process".to_owned(),
    ))
}

fn page_size() -> usize {
    // From the auxiliary vector (AT_PAGESZ), as glibc's sysconf(_SC_PAGESIZE) has it.
    let reported = rustix::param::page_size();
    // 4 KiB is the smallest page on every Linux target, so touching that often is always enough.
    if reported > 0 { reported } else { 4096 }
}

fn set_timer_slack(slack_ns: u64) -> Result<(), StepFailure> {
    // The kernel takes an unsigned long, which is a usize on every Linux target.
    if usize::try_from(slack_ns).is_err() {
        return Err(StepFailure::plain(format!(
            "{slack_ns} ns does not fit in an unsigned long"
        )));
    }
    // prctl(PR_SET_TIMERSLACK, slack_ns); `None` (0) would restore the default slack.
    rustix::thread::set_current_timer_slack(std::num::NonZeroU64::new(slack_ns)).map_err(|errno| {
        StepFailure::from_os(
            &format!("prctl(PR_SET_TIMERSLACK, {slack_ns})"),
            errno.into(),
        )
    })
}

/// The PM QoS device: a request lives exactly as long as the file descriptor it was written to.
pub const CPU_DMA_LATENCY_DEVICE: &str = "/dev/cpu_dma_latency";

/// The open request of this process. A static rather than a field of [`RtReport`]: the request
/// must outlive every copy or partial move of a report, up to the process's exit, where the
/// kernel drops it with the descriptor.
static CPU_DMA_LATENCY_REQUEST: std::sync::Mutex<Option<std::fs::File>> =
    std::sync::Mutex::new(None);

/// Asks the kernel (PM QoS) to keep every CPU out of idle states whose exit latency exceeds
/// `latency_us`, until the process exits. A second call replaces the first request (the new
/// one is in place before the old descriptor closes). Measured on the project VM, holding 0 µs
/// halved the timer floor's p99 (notes/timing.md §9).
fn hold_cpu_dma_latency(latency_us: i32) -> Result<(), StepFailure> {
    use std::io::Write as _;
    let mut device = std::fs::OpenOptions::new()
        .write(true)
        .open(CPU_DMA_LATENCY_DEVICE)
        .map_err(|error| StepFailure::from_os(&format!("open {CPU_DMA_LATENCY_DEVICE}"), error))?;
    // The device takes a binary s32 in native byte order (an ASCII hex string works as well).
    device
        .write_all(&latency_us.to_ne_bytes())
        .map_err(|error| {
            StepFailure::from_os(
                &format!("write {latency_us} to {CPU_DMA_LATENCY_DEVICE}"),
                error,
            )
        })?;
    let mut request = CPU_DMA_LATENCY_REQUEST
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    *request = Some(device);
    Ok(())
}

/// The system-wide PM QoS target now in force, in µs (the smallest request of any process), as
/// `/dev/cpu_dma_latency` reports it; `None` when the device cannot be read.
pub fn cpu_dma_latency_in_force_us() -> Option<i32> {
    use std::io::Read as _;
    let mut bytes = [0u8; 4];
    std::fs::File::open(CPU_DMA_LATENCY_DEVICE)
        .and_then(|mut device| device.read_exact(&mut bytes))
        .ok()?;
    Some(i32::from_ne_bytes(bytes))
}

// ---------------------------------------------------------------------------------------------
// Machine information
// ---------------------------------------------------------------------------------------------

/// Clock ticks per second of the `/proc/stat` counters (`sysconf(_SC_CLK_TCK)`).
pub fn clock_ticks_per_second() -> u64 {
    // From the auxiliary vector (AT_CLKTCK), as glibc's sysconf(_SC_CLK_TCK) has it.
    let reported = rustix::param::clock_ticks_per_second();
    // USER_HZ is 100 on every Linux architecture that could run this.
    if reported > 0 { reported } else { 100 }
}

/// Steal ticks of all CPUs together since boot: time the hypervisor ran something else while
/// this VM wanted to run. `None` when `/proc/stat` is unreadable or has no steal column.
pub fn read_steal_ticks() -> Option<u64> {
    parse_steal_ticks(&std::fs::read_to_string("/proc/stat").ok()?)
}

/// The `steal` column (8th value) of the aggregate `cpu` line of `/proc/stat` text.
pub fn parse_steal_ticks(proc_stat: &str) -> Option<u64> {
    const STEAL_COLUMN: usize = 7;
    let aggregate = proc_stat
        .lines()
        .find_map(|line| line.strip_prefix("cpu "))?;
    aggregate.split_whitespace().nth(STEAL_COLUMN)?.parse().ok()
}

/// Where the kernel keeps its real-time throttle.
pub const SCHED_RT_RUNTIME_US: &str = "/proc/sys/kernel/sched_rt_runtime_us";
/// See [`SCHED_RT_RUNTIME_US`].
pub const SCHED_RT_PERIOD_US: &str = "/proc/sys/kernel/sched_rt_period_us";

/// The kernel's RT throttle (`sched_rt_runtime_us` of every `sched_rt_period_us`), `None` when
/// either file is unreadable.
pub fn read_rt_throttle() -> Option<crate::config::layout::RtThrottle> {
    let read = |path: &str| std::fs::read_to_string(path).ok();
    parse_rt_throttle(&read(SCHED_RT_RUNTIME_US)?, &read(SCHED_RT_PERIOD_US)?)
}

/// The throttle from the two files' text.
pub fn parse_rt_throttle(runtime: &str, period: &str) -> Option<crate::config::layout::RtThrottle> {
    Some(crate::config::layout::RtThrottle {
        runtime_us: runtime.trim().parse().ok()?,
        period_us: period.trim().parse().ok()?,
    })
}

/// Writes `sched_rt_runtime_us` (root only): `-1` lifts the throttle.
pub fn write_rt_runtime_us(runtime_us: i64) -> io::Result<()> {
    std::fs::write(SCHED_RT_RUNTIME_US, format!("{runtime_us}\n"))
}

/// The 1, 5 and 15 minute load averages from `/proc/loadavg`.
pub fn loadavg() -> Option<[f64; 3]> {
    parse_loadavg(&std::fs::read_to_string("/proc/loadavg").ok()?)
}

/// The first three fields of `/proc/loadavg` text.
pub fn parse_loadavg(text: &str) -> Option<[f64; 3]> {
    let mut fields = text.split_whitespace().map(str::parse::<f64>);
    Some([
        fields.next()?.ok()?,
        fields.next()?.ok()?,
        fields.next()?.ok()?,
    ])
}

/// Host noise during a measurement, to be reported beside every latency histogram.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MachineInfo {
    /// CPU time stolen by the hypervisor over the interval, summed over all CPUs, in ms; NaN
    /// (JSON `"NaN"`) when the kernel does not report steal.
    #[serde(with = "crate::model::lossless::f64")]
    pub steal_ms: f64,
    /// Load averages at the end of the interval; NaN when unavailable.
    #[serde(with = "crate::model::lossless::array")]
    pub loadavg: [f64; 3],
    /// Length of the measured interval in seconds.
    pub interval_s: f64,
}

/// Measures steal time between [`MachineSampler::start`] and [`MachineSampler::finish`].
#[derive(Debug, Clone, Copy)]
pub struct MachineSampler {
    steal_ticks_at_start: Option<u64>,
    started_ns: u64,
}

impl MachineSampler {
    pub fn start() -> Self {
        Self {
            steal_ticks_at_start: read_steal_ticks(),
            started_ns: now_ns(),
        }
    }

    pub fn finish(&self) -> MachineInfo {
        let steal_ms = match (self.steal_ticks_at_start, read_steal_ticks()) {
            (Some(start), Some(end)) => {
                end.saturating_sub(start) as f64 * 1000.0 / clock_ticks_per_second() as f64
            }
            _ => f64::NAN,
        };
        MachineInfo {
            steal_ms,
            loadavg: loadavg().unwrap_or([f64::NAN; 3]),
            interval_s: now_ns().saturating_sub(self.started_ns) as f64 / 1e9,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn now_ns_never_goes_backwards() {
        let mut previous = now_ns();
        assert!(previous > 0);
        for _ in 0..10_000 {
            let now = now_ns();
            assert!(now >= previous, "{now} < {previous}");
            previous = now;
        }
    }

    #[test]
    fn sleep_until_never_returns_before_the_deadline() {
        for offset_ns in [0, 50_000, 300_000] {
            let deadline = now_ns() + offset_ns;
            sleep_until_ns(deadline);
            assert!(now_ns() >= deadline);
        }
    }

    #[test]
    fn sleep_until_a_past_deadline_returns() {
        sleep_until_ns(0);
        sleep_until_ns(now_ns() - 1_000_000);
    }

    #[test]
    fn wait_until_never_returns_before_the_deadline() {
        for spin_ns in [0, 20_000, 100_000, 10_000_000] {
            let deadline = now_ns() + 300_000;
            let wake = wait_until_ns(deadline, spin_ns);
            assert!(
                wake >= deadline,
                "spin {spin_ns}: woke at {wake} < {deadline}"
            );
            assert!(now_ns() >= wake);
        }
    }

    #[test]
    fn wait_until_with_spin_longer_than_the_clock_does_not_underflow() {
        assert!(wait_until_ns(5, 1_000) >= 5);
    }

    fn non_default_settings() -> RtSettings {
        RtSettings {
            cpu: Some(1),
            fifo_priority: Some(80),
            mlockall: true,
            prefault_stack_kib: 512,
            prefault_heap_kib: 4096,
            timer_slack_ns: Some(1),
            cpu_dma_latency_us: 10,
            require_rt: true,
        }
    }

    #[test]
    fn settings_round_trip_through_toml() {
        let settings = non_default_settings();
        let text = toml::to_string(&settings).expect("settings serialize to TOML");
        let parsed: RtSettings = toml::from_str(&text).expect("own TOML parses");
        assert_eq!(parsed, settings);
        let defaults = RtSettings::default();
        let text = toml::to_string(&defaults).expect("defaults serialize to TOML");
        assert_eq!(toml::from_str::<RtSettings>(&text), Ok(defaults));
    }

    #[test]
    fn settings_round_trip_through_json() {
        let settings = non_default_settings();
        let text = serde_json::to_string(&settings).expect("settings serialize to JSON");
        let parsed: RtSettings = serde_json::from_str(&text).expect("own JSON parses");
        assert_eq!(parsed, settings);
    }

    #[test]
    fn omitted_settings_take_the_defaults() {
        let parsed: RtSettings = toml::from_str("fifo_priority = 80").expect("partial TOML");
        assert_eq!(
            parsed,
            RtSettings {
                fifo_priority: Some(80),
                ..RtSettings::default()
            }
        );
        assert_eq!(toml::from_str::<RtSettings>(""), Ok(RtSettings::default()));
    }

    #[test]
    fn unknown_settings_keys_are_rejected() {
        let toml_error = toml::from_str::<RtSettings>("fifo_prio = 80").expect_err("typo");
        assert!(toml_error.to_string().contains("fifo_prio"), "{toml_error}");
        let json_error =
            serde_json::from_str::<RtSettings>(r#"{"mlock": true}"#).expect_err("typo");
        assert!(json_error.to_string().contains("mlock"), "{json_error}");
    }

    #[test]
    fn validate_checks_priority_and_slack() {
        assert_eq!(RtSettings::default().validate(), Ok(()));
        assert_eq!(non_default_settings().validate(), Ok(()));
        for bad in [0, 100, -1] {
            let settings = RtSettings {
                fifo_priority: Some(bad),
                ..RtSettings::default()
            };
            assert_eq!(
                settings.validate(),
                Err(RtSettingsError::FifoPriorityOutOfRange(bad))
            );
        }
        let zero_slack = RtSettings {
            timer_slack_ns: Some(0),
            ..RtSettings::default()
        };
        assert_eq!(zero_slack.validate(), Err(RtSettingsError::ZeroTimerSlack));
    }

    #[test]
    fn apply_rejects_invalid_settings_before_touching_anything() {
        let settings = RtSettings {
            fifo_priority: Some(0),
            ..RtSettings::default()
        };
        assert!(matches!(
            apply_rt_settings(&settings),
            Err(RtSetupError::InvalidSettings(
                RtSettingsError::FifoPriorityOutOfRange(0)
            ))
        ));
    }

    #[test]
    fn defaults_apply_without_degrading() {
        let settings = RtSettings {
            cpu_dma_latency_us: LEAVE_CPU_DMA_LATENCY,
            ..RtSettings::default()
        };
        let report = apply_rt_settings(&settings).expect("defaults never fail");
        assert!(report.fully_applied(), "{report}");
        assert_eq!(report.steps.len(), 7);
        assert_eq!(report.steps[6].result, RtStepResult::NotRequested);
        assert_eq!(report.cpu, None);
        assert!(!report.mlockall);
        let stack = &report.steps[3];
        assert_eq!(stack.step, RtStep::PrefaultStack);
        assert_eq!(stack.result, RtStepResult::Applied);
    }

    #[test]
    fn impossible_cpu_degrades_without_require_rt() {
        let settings = RtSettings {
            cpu: Some(10_000),
            ..RtSettings::default()
        };
        let report = apply_rt_settings(&settings).expect("degrades, does not fail");
        assert_eq!(report.cpu, None);
        let warnings: Vec<_> = report.warnings().collect();
        assert_eq!(warnings.len(), 1, "{report}");
        assert_eq!(warnings[0].0, RtStep::PinCpu);
        assert!(warnings[0].1.contains("10000"), "{}", warnings[0].1);
        assert!(report.to_string().contains("DEGRADED"));
        let json = serde_json::to_value(&report).expect("report serializes");
        assert_eq!(json["steps"][0]["step"], "pin_cpu");
        assert!(json["steps"][0]["result"]["degraded"]["reason"].is_string());
    }

    #[test]
    fn impossible_cpu_is_an_error_with_require_rt() {
        let settings = RtSettings {
            cpu: Some(10_000),
            require_rt: true,
            ..RtSettings::default()
        };
        match apply_rt_settings(&settings) {
            Err(RtSetupError::StepFailed { step, reason, .. }) => {
                assert_eq!(step, RtStep::PinCpu);
                assert!(reason.to_string().contains("10000"), "{reason}");
            }
            other => panic!("expected StepFailed, got {other:?}"),
        }
    }

    #[test]
    fn oversized_stack_prefault_degrades_instead_of_overflowing() {
        let settings = RtSettings {
            prefault_stack_kib: 1 << 30,
            ..RtSettings::default()
        };
        let report = apply_rt_settings(&settings).expect("degrades");
        let warnings: Vec<_> = report.warnings().collect();
        assert_eq!(warnings.len(), 1, "{report}");
        assert_eq!(warnings[0].0, RtStep::PrefaultStack);
    }

    #[test]
    fn pinning_to_an_allowed_cpu_is_reported() {
        // A fresh thread, so the pinning does not leak into other tests.
        std::thread::spawn(|| {
            let allowed = core_affinity::get_core_ids().expect("affinity mask readable");
            let cpu = allowed.last().expect("at least one CPU").id;
            let settings = RtSettings {
                cpu: Some(cpu),
                prefault_stack_kib: 0,
                ..RtSettings::default()
            };
            let report = apply_rt_settings(&settings).expect("pinning to an allowed CPU");
            assert!(report.fully_applied(), "{report}");
            assert_eq!(report.cpu, Some(cpu));
            assert_eq!(current_cpu(), Some(cpu));
        })
        .join()
        .expect("pinning thread");
    }

    #[test]
    fn fifo_is_applied_or_degraded_and_the_report_agrees() {
        // A fresh thread: with privileges it becomes SCHED_FIFO:1, which must not leak.
        std::thread::spawn(|| {
            let settings = RtSettings {
                fifo_priority: Some(1),
                prefault_stack_kib: 0,
                ..RtSettings::default()
            };
            let report = apply_rt_settings(&settings).expect("degrades at worst");
            match &report.steps[1].result {
                RtStepResult::Applied => assert_eq!(report.sched, "SCHED_FIFO:1"),
                RtStepResult::Degraded { reason } => {
                    assert!(reason.contains("sched_setscheduler"), "{reason}");
                    assert_eq!(report.sched, "SCHED_OTHER");
                }
                RtStepResult::NotRequested => panic!("FIFO was requested"),
            }
            assert_eq!(current_sched(), report.sched);
        })
        .join()
        .expect("fifo thread");
    }

    #[test]
    fn timer_slack_is_applied() {
        std::thread::spawn(|| {
            let settings = RtSettings {
                timer_slack_ns: Some(1),
                prefault_stack_kib: 0,
                ..RtSettings::default()
            };
            let report = apply_rt_settings(&settings).expect("timer slack");
            assert_eq!(report.steps[5].result, RtStepResult::Applied, "{report}");
        })
        .join()
        .expect("slack thread");
    }

    #[test]
    fn negative_dma_latency_other_than_leave_is_rejected() {
        let settings = RtSettings {
            cpu_dma_latency_us: -2,
            ..RtSettings::default()
        };
        assert_eq!(
            settings.validate(),
            Err(RtSettingsError::NegativeCpuDmaLatency(-2))
        );
        let parsed: RtSettings = toml::from_str("").expect("empty TOML");
        assert_eq!(parsed.cpu_dma_latency_us, 0, "omitted means hold at 0 µs");
    }

    #[test]
    fn dma_latency_hold_is_applied_or_degraded_and_in_force_while_held() {
        let settings = RtSettings {
            prefault_stack_kib: 0,
            cpu_dma_latency_us: 0,
            ..RtSettings::default()
        };
        let report = apply_rt_settings(&settings).expect("degrades at worst");
        let outcome = &report.steps[6];
        assert_eq!(outcome.step, RtStep::CpuDmaLatency);
        assert_eq!(outcome.requested, "0 us");
        match &outcome.result {
            // The process holds the request: nothing can make the target larger than 0 now.
            RtStepResult::Applied => assert_eq!(cpu_dma_latency_in_force_us(), Some(0)),
            RtStepResult::Degraded { reason } => {
                assert!(reason.contains(CPU_DMA_LATENCY_DEVICE), "{reason}")
            }
            RtStepResult::NotRequested => panic!("the hold was requested"),
        }
    }

    const SAMPLE_PROC_STAT: &str = "\
cpu  10132153 290696 3084719 46828483 16683 0 25195 8512 0 0
cpu0 1393280 32966 572056 13343292 6130 0 17875 4000 0 0
cpu1 1335120 31209 519290 13398373 4327 0 2356 4512 0 0
intr 1462898 0 0 0
ctxt 115315
btime 1700000000
";

    #[test]
    fn steal_is_the_eighth_value_of_the_aggregate_cpu_line() {
        assert_eq!(parse_steal_ticks(SAMPLE_PROC_STAT), Some(8512));
    }

    #[test]
    fn steal_is_none_without_an_aggregate_line_or_column() {
        assert_eq!(parse_steal_ticks("cpu0 1 2 3 4 5 6 7 8 9 10\n"), None);
        assert_eq!(parse_steal_ticks("cpu  1 2 3 4 5 6 7\n"), None);
        assert_eq!(parse_steal_ticks(""), None);
    }

    #[test]
    fn rt_throttle_parses_the_two_files() {
        let throttle = parse_rt_throttle("950000\n", "1000000\n").expect("parses");
        assert_eq!(throttle.runtime_us, 950_000);
        assert_eq!(throttle.period_us, 1_000_000);
        assert_eq!(
            parse_rt_throttle("-1\n", "1000000").map(|t| t.gap_ns()),
            Some(None)
        );
        assert_eq!(parse_rt_throttle("x", "1000000"), None);
        assert_eq!(parse_rt_throttle("950000", ""), None);
    }

    #[test]
    fn loadavg_parses_the_three_averages() {
        assert_eq!(
            parse_loadavg("0.61 0.70 0.83 1/234 5678\n"),
            Some([0.61, 0.70, 0.83])
        );
        assert_eq!(parse_loadavg("0.61 0.70"), None);
        assert_eq!(parse_loadavg("a b c"), None);
    }

    #[test]
    fn machine_sampler_reports_a_non_negative_steal() {
        assert!(clock_ticks_per_second() > 0);
        let sampler = MachineSampler::start();
        let info = sampler.finish();
        assert!(info.interval_s >= 0.0);
        if read_steal_ticks().is_some() {
            assert!(info.steal_ms >= 0.0, "{info:?}");
        }
        if loadavg().is_some() {
            assert!(info.loadavg.iter().all(|value| *value >= 0.0), "{info:?}");
        }
    }
}
