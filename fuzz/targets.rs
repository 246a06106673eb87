//! The four fuzz targets of issue 8 and their real seeds: (a) the MCAP log reader, (b)
//! `recover`, (c) the config loader with the shipped config files, (d) `--set` overrides
//! with real override strings. Used through `#[path]` by `examples/fuzz.rs` and
//! `tests/fuzz.rs`.

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::Path;

use anpid::config::{BUILTIN_FILES, Config};
use anpid::log::{LoggedCycle, McapLogWriter, RunMetadata, RunSummary, read_log_bytes};
use anpid::platform::latency::LatencyHistograms;
use anpid::tools::recover::recover_bytes;

use super::harness::Target;

/// A real log: `anpid sim --mcap` with these overrides, written by the product's writer with a
/// fixed machine description and start time, so that the seeds depend only on the build.
pub fn sim_log(overrides: &[&str]) -> Vec<u8> {
    let overrides: Vec<String> = overrides.iter().map(|s| (*s).to_owned()).collect();
    let config = Config::load(None, &overrides).expect("the seed configuration is valid");
    let run = RunMetadata {
        config: config.clone(),
        machine: BTreeMap::from([("hostname".to_owned(), "fuzz-seed".to_owned())]),
        rt: BTreeMap::new(),
        load: BTreeMap::new(),
        start_unix_s: 0.0,
    };
    let dir = tempfile::tempdir().expect("a temporary directory");
    let path = dir.path().join("seed.mcap");
    let mut writer = McapLogWriter::create(&path, &run).expect("the seed log is created");
    let outcome = anpid::sim::run_with(
        &config,
        &mut |record: &anpid::sim::CycleRecord<'_>| -> Result<(), anpid::sim::ObserverError> {
            writer.write_cycle(&LoggedCycle::in_process(record))?;
            Ok(())
        },
    )
    .expect("the seed simulation runs");
    let summary = RunSummary {
        cycles_planned: outcome.cycles,
        cycles_completed: Some(outcome.cycles),
        cycles_logged: outcome.cycles,
        plant_end: Some(anpid::log::summaries::LoggedEnd::Completed),
        ..RunSummary::default()
    };
    writer
        .finish(&summary, &LatencyHistograms::new())
        .expect("the seed log is finished");
    std::fs::read(&path).expect("the seed log reads back")
}

/// Small real logs (fast to run, many chunks per byte): a finished one with 3 data chunks,
/// one with a single chunk, the first cut at 60 % like a killed writer's, and the first as
/// `recover` rewrites it.
pub fn mcap_seeds() -> Vec<Vec<u8>> {
    let small = sim_log(&["run.duration_s=0.03", "log.flush_interval_ms=10"]);
    let single = sim_log(&["run.duration_s=0.01"]);
    let cut = small[..small.len() * 6 / 10].to_vec();
    let (_, rewritten) =
        recover_bytes(&small, Cursor::new(Vec::new())).expect("the seed log recovers");
    vec![small, single, cut, rewritten.into_inner()]
}

fn mcap_dictionary() -> Vec<Vec<u8>> {
    let mut tokens: Vec<Vec<u8>> = vec![
        mcap::MAGIC.to_vec(),
        b"zstd".to_vec(),
        b"lz4".to_vec(),
        b"protobuf".to_vec(),
        b"config".to_vec(),
        b"toml".to_vec(),
        b"summary".to_vec(),
        b"/plant/state".to_vec(),
        b"/controller/command".to_vec(),
        b"/cycle/timing".to_vec(),
        // zstd frame magic.
        vec![0x28, 0xb5, 0x2f, 0xfd],
    ];
    // Record prefixes: every opcode with a small and a huge length.
    for opcode in 0x01..=0x0f_u8 {
        let mut small = vec![opcode];
        small.extend_from_slice(&4u64.to_le_bytes());
        tokens.push(small);
        let mut huge = vec![opcode];
        huge.extend_from_slice(&u64::MAX.to_le_bytes());
        tokens.push(huge);
    }
    tokens
}

/// (a) The log reader on any bytes: an error is fine, a panic or hang is not.
fn read_log_target(input: &[u8]) -> Result<(), String> {
    if let Ok(log) = read_log_bytes(Path::new("fuzz.mcap"), input) {
        let cycles = log.cycles();
        if cycles.len() != log.states.len() {
            return Err(format!(
                "{} cycles from {} plant states",
                cycles.len(),
                log.states.len()
            ));
        }
    }
    Ok(())
}

/// Messages per topic of a finished MCAP file, every CRC checked; Err on any error.
fn strict_count(bytes: &[u8]) -> Result<BTreeMap<String, u64>, String> {
    let mut topics = BTreeMap::new();
    let stream =
        mcap::MessageStream::new_with_options(bytes, mcap::read::Options::ValidateChunkCrcs.into())
            .map_err(|e| e.to_string())?;
    for message in stream {
        let message = message.map_err(|e| e.to_string())?;
        *topics.entry(message.channel.topic.clone()).or_default() += 1;
    }
    Ok(topics)
}

/// (b) `recover` on any bytes, with its promises checked: on an in-memory output only bad
/// input may fail; the output is a valid MCAP file holding exactly the messages the report
/// counts; and recovering the output again loses nothing and salvages the same.
fn recover_target(input: &[u8]) -> Result<(), String> {
    let (report, output) = match recover_bytes(input, Cursor::new(Vec::new())) {
        Ok(done) => done,
        Err(error) if error.is_bad_input() => return Ok(()),
        Err(error) => {
            return Err(format!(
                "recover failed with an in-memory output: {error:?}"
            ));
        }
    };
    let output = output.into_inner();
    let in_output = strict_count(&output).map_err(|e| format!("the output is not valid: {e}"))?;
    let in_output_total: u64 = in_output.values().sum();
    if in_output_total != report.messages() {
        return Err(format!(
            "the output holds {in_output_total} messages, the report says {}",
            report.messages()
        ));
    }
    let (again, _) = recover_bytes(&output, Cursor::new(Vec::new()))
        .map_err(|e| format!("the output does not recover: {e:?}"))?;
    if !again.is_complete() {
        return Err(format!("recovering the output is not complete: {again:?}"));
    }
    if (again.messages(), again.metadata, again.attachments)
        != (report.messages(), report.metadata, report.attachments)
    {
        return Err(format!(
            "recovering the output salvages {:?}, the first pass {:?}",
            (again.messages(), again.metadata, again.attachments),
            (report.messages(), report.metadata, report.attachments)
        ));
    }
    Ok(())
}

/// A configuration that loads must load again, unchanged, from its own resolved TOML (what
/// the log's `config` record holds and replay reads back).
fn check_round_trip(config: &Config) -> Result<(), String> {
    let resolved = config.to_toml();
    let again = Config::from_text("resolved", &resolved, &[])
        .map_err(|e| format!("a valid configuration's own TOML is rejected: {e}"))?;
    if again.to_toml() != resolved {
        return Err("the configuration changes through its own TOML".to_owned());
    }
    Ok(())
}

/// (c) The config loader on any text.
fn config_target(input: &[u8]) -> Result<(), String> {
    let text = String::from_utf8_lossy(input);
    match Config::from_text("fuzz.toml", &text, &[]) {
        Ok(config) => check_round_trip(&config),
        Err(_) => Ok(()),
    }
}

/// (d) `--set` overrides, one per line (at most 16), applied to the built-in default.
fn set_target(input: &[u8]) -> Result<(), String> {
    let text = String::from_utf8_lossy(input);
    let overrides: Vec<String> = text.lines().take(16).map(str::to_owned).collect();
    let (_, default) = BUILTIN_FILES[0];
    match Config::from_text("built-in default.toml", default, &overrides) {
        Ok(config) => check_round_trip(&config),
        Err(_) => Ok(()),
    }
}

/// Override strings as the tests, the README and the binaries use them.
const REAL_OVERRIDES: [&str; 24] = [
    "run.duration_s=2",
    "run.duration_s=0.5",
    "run.controller=cpid",
    "run.controller=apid",
    "run.ts_s=1e-4",
    "run.substeps=0",
    "arm.l1=0.25",
    "arm.l2=-0.3",
    "arm.m1=nan",
    "controller.lambda=0",
    "noise.sigma=inf",
    "rbf.widths=[1.0, 0.0, 6.0, 6.0]",
    "reference.center=[0.25, 0.0]",
    "reference.radius=0.3",
    "reference.to=[0.6, 0.1]",
    "metrics.window_start_s=0.5",
    "metrics.window_end_s=1.5",
    "loop.paced=false",
    "loop.deadline_fraction=1.5",
    "loop.watchdog_ms=300",
    "loop.max_consecutive_misses=1000000",
    "rt.plant.fifo_priority=120",
    "rt.controller.cpu=1",
    "log.flush_interval_ms=1000000",
];

fn set_seeds() -> Vec<Vec<u8>> {
    let mut seeds: Vec<Vec<u8>> = REAL_OVERRIDES
        .iter()
        .map(|s| s.as_bytes().to_vec())
        .collect();
    // A few multi-line ones: later overrides see the earlier ones.
    for group in REAL_OVERRIDES.chunks(3) {
        seeds.push(group.join("\n").into_bytes());
    }
    seeds
}

/// Every identifier in the texts, plus TOML syntax and edge values.
fn text_dictionary(texts: &[&str]) -> Vec<Vec<u8>> {
    let mut tokens: std::collections::BTreeSet<Vec<u8>> = [
        "[",
        "]",
        "[[",
        "]]",
        "=",
        "\"",
        "'",
        "\"\"\"",
        "\n",
        "#",
        ".",
        ",",
        "{",
        "}",
        "true",
        "false",
        "nan",
        "inf",
        "-inf",
        "+inf",
        "-nan",
        "0",
        "-0.0",
        "-1",
        "1e308",
        "1e309",
        "1e-320",
        "5e-324",
        "9223372036854775807",
        "9223372036854775808",
        "18446744073709551615",
        "-9223372036854775808",
        "1979-05-27T07:32:00Z",
        "0x7f",
        "\u{feff}",
        "\\u0000",
        "[]",
        "[[]]",
        "{}",
    ]
    .iter()
    .map(|t| t.as_bytes().to_vec())
    .collect();
    for text in texts {
        let mut word = String::new();
        for c in text.chars().chain(std::iter::once(' ')) {
            if c.is_ascii_alphanumeric() || c == '_' || c == '.' {
                word.push(c);
            } else if !word.is_empty() {
                tokens.insert(std::mem::take(&mut word).into_bytes());
            }
        }
    }
    tokens.into_iter().collect()
}

/// The four targets, seeds built.
pub fn all() -> Vec<Target> {
    let mcap_seeds = mcap_seeds();
    let config_texts: Vec<&str> = BUILTIN_FILES.iter().map(|(_, text)| *text).collect();
    vec![
        Target {
            name: "read_log",
            seeds: mcap_seeds.clone(),
            dictionary: mcap_dictionary(),
            run: read_log_target,
        },
        Target {
            name: "recover",
            seeds: mcap_seeds,
            dictionary: mcap_dictionary(),
            run: recover_target,
        },
        Target {
            name: "config",
            seeds: config_texts.iter().map(|t| t.as_bytes().to_vec()).collect(),
            dictionary: text_dictionary(&config_texts),
            run: config_target,
        },
        Target {
            name: "set",
            seeds: set_seeds(),
            dictionary: text_dictionary(&config_texts),
            run: set_target,
        },
    ]
}
