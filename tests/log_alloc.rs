//! `McapLogWriter::write_cycle` does not allocate per cycle once warmed up: its messages and
//! buffer are reused, and the MCAP library only grows its chunk and index buffers now and then.
//! Chunk closes (every `log.flush_interval_ms`) allocate inside the mcap crate (~60 times
//! each, measured), so this test flushes never and counts the per-message path alone.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

use anpid::config::Config;
use anpid::log::{LoggedCycle, McapLogWriter, RunMetadata, RunSummary};
use anpid::platform::latency::LatencyHistograms;

struct CountingAllocator;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

// SAFETY: forwards every call to the system allocator unchanged; only counts.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn write_cycle_allocates_far_less_than_once_per_cycle() {
    let dir = tempfile::tempdir().unwrap();
    let config = Config::load(
        None,
        &[
            "run.duration_s=4".to_owned(),
            "log.flush_interval_ms=1000000".to_owned(),
        ],
    )
    .unwrap();
    // Precompute the cycles so that the simulation's own work is not counted.
    let mut cycles = Vec::new();
    let outcome = anpid::sim::run_with(
        &config,
        &mut |record: &anpid::sim::CycleRecord<'_>| -> Result<(), anpid::sim::ObserverError> {
            cycles.push(LoggedCycle::in_process(record));
            Ok(())
        },
    )
    .unwrap();
    let mut writer =
        McapLogWriter::create(&dir.path().join("alloc.mcap"), &RunMetadata::new(&config)).unwrap();
    let (warm_up, measured) = cycles.split_at(1000);
    for cycle in warm_up {
        writer.write_cycle(cycle).unwrap();
    }
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    for cycle in measured {
        writer.write_cycle(cycle).unwrap();
    }
    let allocations = ALLOCATIONS.load(Ordering::Relaxed) - before;
    eprintln!("{allocations} allocations in {} cycles", measured.len());
    assert!(
        allocations * 20 < measured.len() as u64,
        "{allocations} allocations in {} cycles",
        measured.len()
    );
    let summary = RunSummary {
        cycles_logged: outcome.cycles,
        ..RunSummary::default()
    };
    writer.finish(&summary, &LatencyHistograms::new()).unwrap();
}
