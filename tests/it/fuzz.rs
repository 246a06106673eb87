//! The short fuzz run of the test suite: 10,000 inputs per target (the long runs use
//! `examples/fuzz.rs`), seed 1, every input under a watchdog of 30 s of CPU time and 600 s of
//! wall time (generous: a loaded debug build, and only hangs should trip it). Failing inputs are saved under the cargo target's
//! tmp directory, `fuzz-crashes/<target>/`.

#[path = "../../fuzz/harness.rs"]
mod harness;
#[path = "../../fuzz/targets.rs"]
mod targets;

use std::path::PathBuf;
use std::time::Duration;

const INPUTS: u64 = 10_000;

fn fuzz_target(name: &str) {
    let target = targets::all()
        .into_iter()
        .find(|t| t.name == name)
        .unwrap_or_else(|| panic!("no target {name}"));
    let campaign = harness::Campaign {
        seed: 1,
        inputs: INPUTS,
        time_limit: Duration::from_secs(30),
        wall_limit: Duration::from_secs(600),
        crash_dir: PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("fuzz-crashes"),
        max_saved: 10,
    };
    // The unmutated seeds keep every invariant: a failure below is the mutation's.
    for (index, seed) in target.seeds.iter().enumerate() {
        harness::replay(&target, seed)
            .unwrap_or_else(|broken| panic!("{name}: seed {index} breaks an invariant: {broken}"));
    }
    let outcome = harness::fuzz(&target, &campaign);
    assert_eq!(outcome.target, name);
    assert_eq!(outcome.inputs, INPUTS);
    assert!(outcome.inputs_per_second() > 0.0, "{name}: no input ran");
    assert_eq!(
        outcome.failures(),
        0,
        "{name}: {} panics, {} broken invariants; inputs saved: {:?}",
        outcome.panics,
        outcome.broken_invariants,
        outcome.saved
    );
}

#[test]
fn the_log_reader_survives_mutated_logs() {
    fuzz_target("read_log");
}

#[test]
fn recover_survives_mutated_logs_and_keeps_its_promises() {
    fuzz_target("recover");
}

#[test]
fn the_config_loader_survives_mutated_config_files() {
    fuzz_target("config");
}

#[test]
fn set_overrides_survive_mutation() {
    fuzz_target("set");
}

/// The mutator is deterministic: the same seed gives the same inputs.
#[test]
fn the_same_seed_gives_the_same_inputs() {
    let seeds = vec![b"run.duration_s=2".to_vec(), b"arm.l1=0.25".to_vec()];
    let dictionary = vec![b"=".to_vec()];
    let run = |seed| {
        let mut mutator = harness::Mutator::new(seed, 64);
        let mut input = Vec::new();
        (0..100)
            .map(|_| {
                mutator.mutate(&seeds, &dictionary, &mut input);
                input.clone()
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(run(7), run(7));
    assert_ne!(run(7), run(8));
}
