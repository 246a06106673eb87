//! A small mutation fuzzer on stable Rust: real seed inputs, mutated by a seeded RNG (bit
//! flips, byte sets, interesting integers and lengths, truncation, deletion, duplication,
//! splicing of two seeds, dictionary tokens), each input run under `catch_unwind` and a
//! watchdog thread. A panic or a broken invariant saves the input (and the panic's backtrace)
//! to the crash directory and counts as a failure; an input that runs over the time limit is
//! saved and the process aborts with a message naming it: a hang is a failure too.
//!
//! Shared by `examples/fuzz.rs` (the long runs) and `tests/fuzz.rs` (the short run in the test
//! suite) through `#[path]`, so that none of it ships in the library.
//!
//! Hand-written rather than `cargo fuzz`/libFuzzer (nightly, not installable here) or
//! `arbitrary` (which shapes typed values, while these targets take bytes and text).

use std::cell::{Cell, RefCell};
use std::panic::{self, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Once, RwLock};
use std::time::{Duration, Instant};

/// One thing to fuzz: its seeds, its tokens, and the function that runs one input.
pub struct Target {
    pub name: &'static str,
    pub seeds: Vec<Vec<u8>>,
    /// Tokens worth inserting (syntax, key names, magic numbers).
    pub dictionary: Vec<Vec<u8>>,
    /// Runs one input; Err names a broken invariant (a wrong result, not an error the product
    /// reported, which is fine).
    pub run: fn(&[u8]) -> Result<(), String>,
}

/// How long, how hard, where failures go.
#[derive(Debug, Clone)]
pub struct Campaign {
    pub seed: u64,
    pub inputs: u64,
    /// CPU time of the fuzzing thread one input may take: a spinning hang. CPU rather than
    /// wall time because this shared VM deschedules a process for seconds at a time (inputs
    /// of 10 ms CPU measured over 10 s of wall time).
    pub time_limit: Duration,
    /// Wall time one input may take: a blocked hang (waiting on something that never comes).
    pub wall_limit: Duration,
    pub crash_dir: PathBuf,
    /// At most this many failing inputs are saved per target (all are counted).
    pub max_saved: usize,
}

/// What a campaign found.
#[derive(Debug, Clone, Default)]
pub struct Outcome {
    pub target: &'static str,
    pub inputs: u64,
    pub panics: u64,
    pub broken_invariants: u64,
    pub saved: Vec<PathBuf>,
    pub wall: Duration,
    pub slowest: Duration,
    pub total_input_bytes: u64,
}

impl Outcome {
    pub fn failures(&self) -> u64 {
        self.panics + self.broken_invariants
    }

    pub fn inputs_per_second(&self) -> f64 {
        self.inputs as f64 / self.wall.as_secs_f64().max(1e-9)
    }
}

/// Integers that break length and count fields.
const INTERESTING: [u64; 20] = [
    0,
    1,
    2,
    4,
    8,
    16,
    0x7f,
    0x80,
    0xff,
    0x100,
    0x7fff,
    0xffff,
    0x1_0000,
    0x7fff_ffff,
    0x8000_0000,
    0xffff_ffff,
    0x1_0000_0000,
    i64::MAX as u64,
    1 << 63,
    u64::MAX,
];

/// The seeded mutator: the same seed gives the same inputs, in the same order.
pub struct Mutator {
    rng: fastrand::Rng,
    max_length: usize,
}

impl Mutator {
    pub fn new(seed: u64, max_length: usize) -> Self {
        Self {
            rng: fastrand::Rng::with_seed(seed),
            max_length,
        }
    }

    /// Writes a mutated copy of one seed into `out`.
    pub fn mutate(&mut self, seeds: &[Vec<u8>], dictionary: &[Vec<u8>], out: &mut Vec<u8>) {
        let rng = &mut self.rng;
        out.clear();
        out.extend_from_slice(&seeds[rng.usize(..seeds.len())]);
        // Mostly few mutations (the input stays close to a real one), sometimes many.
        let rounds = 1usize << rng.u32(0..5);
        for _ in 0..rng.usize(1..=rounds) {
            let length = out.len();
            match rng.u8(0..11) {
                0 if length > 0 => {
                    let at = rng.usize(..length);
                    out[at] ^= 1 << rng.u32(0..8);
                }
                1 if length > 0 => {
                    let at = rng.usize(..length);
                    out[at] = rng.u8(..);
                }
                2 if length > 0 => {
                    let at = rng.usize(..length);
                    out[at] = [0, 1, 0x7f, 0x80, 0xff][rng.usize(..5)];
                }
                3 => {
                    let value = match rng.u8(0..4) {
                        0 => INTERESTING[rng.usize(..INTERESTING.len())],
                        1 => (length as u64).wrapping_add(rng.u64(0..3)).wrapping_sub(1),
                        2 => rng.u64(0..64),
                        _ => rng.u64(..),
                    };
                    let width = [1, 2, 4, 8][rng.usize(..4)];
                    let (little, big) = (value.to_le_bytes(), value.to_be_bytes());
                    let bytes = if rng.bool() {
                        &little[..width]
                    } else {
                        &big[8 - width..]
                    };
                    let at = rng.usize(..=length);
                    let end = (at + width).min(length);
                    out.splice(at..end, bytes.iter().copied());
                }
                4 if length > 0 => out.truncate(rng.usize(..length)),
                5 if length > 0 => {
                    let at = rng.usize(..length);
                    let end = (at + 1 + rng.usize(..64.min(length - at))).min(length);
                    out.drain(at..end);
                }
                6 if length > 0 => {
                    let from = rng.usize(..length);
                    let end = (from + 1 + rng.usize(..256.min(length - from))).min(length);
                    let copy = out[from..end].to_vec();
                    let at = rng.usize(..=length);
                    out.splice(at..at, copy);
                }
                7 => {
                    // Splice: this input's head, another seed's tail.
                    let other = &seeds[rng.usize(..seeds.len())];
                    let cut = rng.usize(..=length);
                    let from = rng.usize(..=other.len());
                    out.truncate(cut);
                    out.extend_from_slice(&other[from..]);
                }
                8 if !dictionary.is_empty() => {
                    let token = &dictionary[rng.usize(..dictionary.len())];
                    let at = rng.usize(..=length);
                    if rng.bool() {
                        out.splice(at..at, token.iter().copied());
                    } else {
                        let end = (at + token.len()).min(length);
                        out.splice(at..end, token.iter().copied());
                    }
                }
                9 => {
                    let at = rng.usize(..=length);
                    let count = rng.usize(1..32);
                    let bytes: Vec<u8> = (0..count).map(|_| rng.u8(..)).collect();
                    out.splice(at..at, bytes);
                }
                _ if length > 1 => {
                    // Swap two bytes.
                    let (a, b) = (rng.usize(..length), rng.usize(..length));
                    out.swap(a, b);
                }
                _ => {}
            }
        }
        out.truncate(self.max_length);
    }
}

thread_local! {
    /// Whether this thread is running a fuzz input now.
    static IN_INPUT: Cell<bool> = const { Cell::new(false) };
    /// The last panic of an input on this thread: message, location and backtrace.
    static LAST_PANIC: RefCell<Option<String>> = const { RefCell::new(None) };
}

static QUIET_PANIC_HOOK: Once = Once::new();

/// Panics inside an input are kept (text and backtrace) for the crash file instead of being
/// printed; every other panic (a test's own assertion) goes to the previous hook.
fn install_panic_hook() {
    QUIET_PANIC_HOOK.call_once(|| {
        let previous = panic::take_hook();
        panic::set_hook(Box::new(move |info| {
            if IN_INPUT.with(Cell::get) {
                let text = format!(
                    "{info}\n\nbacktrace:\n{}",
                    std::backtrace::Backtrace::force_capture()
                );
                LAST_PANIC.with(|last| *last.borrow_mut() = Some(text));
            } else {
                previous(info);
            }
        }));
    });
}

/// The input in flight and when it started, for the watchdog.
struct InFlight {
    input: RwLock<Vec<u8>>,
    /// The fuzzing thread's CPU clock.
    cpu_clock: libc::clockid_t,
    /// Its CPU time when the input started, plus one; 0 when idle.
    started_cpu: AtomicU64,
    /// Wall nanoseconds since the campaign's start when the input started.
    started_wall: AtomicU64,
    index: AtomicU64,
    done: AtomicBool,
}

/// The CPU clock of the calling thread, readable from any thread of the process.
// libc: rustix has no pthread_getcpuclockid, and its clock_gettime takes only the clocks it
// names (its thread CPU clock is the caller's, not the fuzzing thread's).
fn this_thread_cpu_clock() -> libc::clockid_t {
    let mut clock: libc::clockid_t = 0;
    // SAFETY: pthread_self() names the calling thread, alive for the call; `clock` is a valid
    // place for the result.
    let status = unsafe { libc::pthread_getcpuclockid(libc::pthread_self(), &mut clock) };
    assert_eq!(status, 0, "pthread_getcpuclockid failed");
    clock
}

/// CPU time on `clock` in ns; 0 if it cannot be read.
fn cpu_time_ns(clock: libc::clockid_t) -> u64 {
    let mut now = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `now` is a valid timespec to write; a bad clock id is reported, not undefined.
    if unsafe { libc::clock_gettime(clock, &mut now) } != 0 {
        return 0;
    }
    now.tv_sec as u64 * 1_000_000_000 + now.tv_nsec as u64
}

fn save(dir: &Path, name: &str, input: &[u8], note: Option<&str>) -> std::io::Result<PathBuf> {
    std::fs::create_dir_all(dir)?;
    let path = dir.join(format!("{name}.bin"));
    std::fs::write(&path, input)?;
    if let Some(note) = note {
        std::fs::write(dir.join(format!("{name}.txt")), note)?;
    }
    Ok(path)
}

/// How often the watchdog looks: a twentieth of the limit, at most every 100 ms.
fn campaign_tick(limit_ns: u64) -> Duration {
    Duration::from_nanos(limit_ns / 20).min(Duration::from_millis(100))
}

fn target_seed(seed: u64, name: &str) -> u64 {
    // FNV-1a of the target's name, mixed with the campaign seed: each target has its own
    // stream, stable across runs and independent of which other targets run.
    let mut hash = 0xcbf2_9ce4_8422_2325u64 ^ seed;
    for byte in name.bytes() {
        hash = (hash ^ u64::from(byte)).wrapping_mul(0x100_0000_01b3);
    }
    hash
}

/// Runs `campaign.inputs` mutated inputs (the seeds themselves first) through the target.
pub fn fuzz(target: &Target, campaign: &Campaign) -> Outcome {
    install_panic_hook();
    let crash_dir = campaign.crash_dir.join(target.name);
    let started = Instant::now();
    let in_flight = Arc::new(InFlight {
        input: RwLock::new(Vec::new()),
        cpu_clock: this_thread_cpu_clock(),
        started_cpu: AtomicU64::new(0),
        started_wall: AtomicU64::new(0),
        index: AtomicU64::new(0),
        done: AtomicBool::new(false),
    });
    let watchdog = {
        let in_flight = Arc::clone(&in_flight);
        let crash_dir = crash_dir.clone();
        let cpu_limit = campaign.time_limit.as_nanos() as u64;
        let wall_limit = campaign.wall_limit.as_nanos() as u64;
        let name = target.name;
        let seed = campaign.seed;
        std::thread::spawn(move || {
            let tick = (campaign_tick(cpu_limit)).max(Duration::from_millis(5));
            while !in_flight.done.load(Ordering::Acquire) {
                std::thread::sleep(tick);
                let since_cpu = in_flight.started_cpu.load(Ordering::Acquire);
                if since_cpu == 0 {
                    continue;
                }
                let cpu = cpu_time_ns(in_flight.cpu_clock).saturating_sub(since_cpu - 1);
                let wall = (started.elapsed().as_nanos() as u64)
                    .saturating_sub(in_flight.started_wall.load(Ordering::Acquire));
                // Still the same input: it may have ended between the loads.
                if in_flight.started_cpu.load(Ordering::Acquire) != since_cpu {
                    continue;
                }
                let over = if cpu > cpu_limit {
                    Some(format!("used {} ms of CPU time", cpu / 1_000_000))
                } else if wall > wall_limit {
                    Some(format!("was blocked for {} ms", wall / 1_000_000))
                } else {
                    None
                };
                if let Some(over) = over {
                    let index = in_flight.index.load(Ordering::Acquire);
                    let input = in_flight
                        .input
                        .read()
                        .map(|i| i.clone())
                        .unwrap_or_default();
                    let saved = save(
                        &crash_dir,
                        &format!("hang-seed{seed}-input{index}"),
                        &input,
                        None,
                    );
                    eprintln!(
                        "fuzz {name}: input {index} (campaign seed {seed}) {over}, over its \
                         limit: a hang; saved to {}; aborting",
                        saved.map_or_else(
                            |e| format!("(not saved: {e})"),
                            |p| p.display().to_string()
                        )
                    );
                    std::process::abort();
                }
            }
        })
    };

    let max_length = target.seeds.iter().map(Vec::len).max().unwrap_or(0) * 2 + 64;
    let mut mutator = Mutator::new(target_seed(campaign.seed, target.name), max_length);
    let mut outcome = Outcome {
        target: target.name,
        ..Outcome::default()
    };
    for index in 0..campaign.inputs {
        {
            let mut input = in_flight.input.write().unwrap_or_else(|e| e.into_inner());
            match target.seeds.get(index as usize) {
                Some(seed) => {
                    input.clear();
                    input.extend_from_slice(seed);
                }
                None => mutator.mutate(&target.seeds, &target.dictionary, &mut input),
            }
        }
        let input = in_flight.input.read().unwrap_or_else(|e| e.into_inner());
        in_flight.index.store(index, Ordering::Release);
        let began = Instant::now();
        in_flight
            .started_wall
            .store(started.elapsed().as_nanos() as u64, Ordering::Release);
        in_flight
            .started_cpu
            .store(cpu_time_ns(in_flight.cpu_clock) + 1, Ordering::Release);
        IN_INPUT.with(|flag| flag.set(true));
        let result = panic::catch_unwind(AssertUnwindSafe(|| (target.run)(&input)));
        IN_INPUT.with(|flag| flag.set(false));
        in_flight.started_cpu.store(0, Ordering::Release);
        outcome.slowest = outcome.slowest.max(began.elapsed());
        outcome.inputs += 1;
        outcome.total_input_bytes += input.len() as u64;
        let failure = match result {
            Ok(Ok(())) => None,
            Ok(Err(invariant)) => {
                outcome.broken_invariants += 1;
                Some(("invariant", format!("broken invariant: {invariant}\n")))
            }
            Err(_) => {
                outcome.panics += 1;
                let text = LAST_PANIC
                    .with(|last| last.borrow_mut().take())
                    .unwrap_or_else(|| "panic (no message)".to_owned());
                Some(("panic", text))
            }
        };
        if let Some((kind, text)) = failure
            && outcome.saved.len() < campaign.max_saved
        {
            let name = format!("{kind}-seed{}-input{index}", campaign.seed);
            if let Ok(path) = save(&crash_dir, &name, &input, Some(&text)) {
                outcome.saved.push(path);
            }
        }
    }
    in_flight.done.store(true, Ordering::Release);
    let _ = watchdog.join();
    outcome.wall = started.elapsed();
    outcome
}

/// Runs one saved input through the target, panics included (to see the backtrace).
pub fn replay(target: &Target, input: &[u8]) -> Result<(), String> {
    (target.run)(input)
}
