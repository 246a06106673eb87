//! Termination signals (SIGINT, SIGTERM, SIGHUP) turned into a flag the loops poll, so that
//! every process finishes its cycle, its files and its report instead of dying mid-write; and
//! the exit code of a process a signal ended.

use std::sync::atomic::{AtomicI32, Ordering};

use rustix::process::Signal;

/// The first termination signal received (0: none).
static TERMINATION_SIGNAL: AtomicI32 = AtomicI32::new(0);

/// The signals that ask a process to finish: SIGINT (Ctrl-C), SIGTERM, SIGHUP (its terminal
/// closed).
pub const TERMINATION_SIGNALS: [i32; 3] = [
    Signal::INT.as_raw(),
    Signal::TERM.as_raw(),
    Signal::HUP.as_raw(),
];

/// Turns SIGINT, SIGTERM and SIGHUP into a flag that the loops poll, so that every process
/// finishes its cycle, its files and its report instead of dying mid-write.
pub fn install_termination_handler() {
    for signal in TERMINATION_SIGNALS {
        // Keep the first signal: it is the one that decides the exit code.
        let request = move || {
            let _ = TERMINATION_SIGNAL.compare_exchange(
                0,
                signal,
                Ordering::Relaxed,
                Ordering::Relaxed,
            );
        };
        // SAFETY: the action only does an atomic compare-exchange, which is async-signal-safe
        // (no allocation, no lock). Registering a termination signal cannot fail: they are
        // not among the signals signal-hook refuses (SIGKILL, SIGSTOP, SIGILL, SIGFPE, SIGSEGV).
        let _ = unsafe { signal_hook::low_level::register(signal, request) };
    }
    // The launcher starts its processes with these signals blocked
    // ([`block_termination_signals`]): one that came before the handler is delivered now.
    // Unblocking a valid set in the calling thread cannot fail.
    let _ = set_termination_signals_blocked(false);
}

/// Blocks [`TERMINATION_SIGNALS`] in the calling thread (and the threads it spawns afterwards,
/// which inherit the mask). Async-signal-safe and allocation-free (for a `pre_exec`).
pub fn block_termination_signals() -> std::io::Result<()> {
    set_termination_signals_blocked(true)
}

fn set_termination_signals_blocked(blocked: bool) -> std::io::Result<()> {
    // libc: rustix has sigprocmask only in its runtime module (for libc-like runtimes, with the
    // kernel's sigset rather than libc's), and signal-hook has no mask calls.
    // SAFETY: `set` is a local sigset_t that sigemptyset initialises before use; sigaddset and
    // sigprocmask only read and write it and the thread's mask, and are async-signal-safe.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        for signal in TERMINATION_SIGNALS {
            libc::sigaddset(&mut set, signal);
        }
        let how = if blocked {
            libc::SIG_BLOCK
        } else {
            libc::SIG_UNBLOCK
        };
        if libc::sigprocmask(how, &set, std::ptr::null_mut()) != 0 {
            return Err(std::io::Error::last_os_error());
        }
    }
    Ok(())
}

/// True once a termination signal arrived. Real-time safe (one atomic load).
pub fn termination_requested() -> bool {
    TERMINATION_SIGNAL.load(Ordering::Relaxed) != 0
}

/// The termination signal received, if any.
pub fn termination_signal() -> Option<i32> {
    match TERMINATION_SIGNAL.load(Ordering::Relaxed) {
        0 => None,
        signal => Some(signal),
    }
}

/// The exit code of a process ended by `signal`: 128 + the signal number (129 SIGHUP,
/// 130 SIGINT, 143 SIGTERM), the shell convention.
pub fn interrupted_exit_code(signal: i32) -> u8 {
    u8::try_from(128 + signal).unwrap_or(u8::MAX)
}

// SIGPIPE's disposition is set with libc: signal-hook registers handlers and has no call that
// sets a signal to its default or to ignored, and rustix has sigaction only in its runtime
// module (for libc-like runtimes).

/// Lets a closed output pipe (`anpid report LOG | head`) end the process quietly, as it does
/// for other command-line tools, instead of panicking inside `println!`.
pub fn default_sigpipe() {
    // SAFETY: resetting a signal disposition to its default has no preconditions.
    unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
}

/// Makes a write to a closed pipe fail with EPIPE instead of killing the process: for a
/// process that must finish its files and summary whoever stopped reading its output.
pub fn ignore_sigpipe() {
    // SAFETY: ignoring SIGPIPE has no preconditions; writes to a closed pipe then fail with
    // EPIPE, which the caller tolerates.
    unsafe { libc::signal(libc::SIGPIPE, libc::SIG_IGN) };
}
