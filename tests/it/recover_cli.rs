//! `anpid recover` through the real binary on real logs from `anpid sim --mcap`: it never
//! writes over its input, drops a corrupt chunk and goes on, salvages a killed writer's
//! complete chunks, and reports what was lost with the right exit code. Expected counts come
//! from the original files' own indexes, read with the mcap crate.

use crate::common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use common::{ANPID, anpid, text};

fn path_str(path: &Path) -> &str {
    path.to_str().expect("temporary paths are UTF-8")
}

fn sim_log(path: &Path, overrides: &[&str]) {
    let mut args = vec!["sim", "--set", "run.duration_s=2"];
    for set in overrides {
        args.extend(["--set", set]);
    }
    args.extend(["--mcap", path_str(path)]);
    let out = anpid(&args);
    assert!(out.status.success(), "sim failed: {}", text(&out.stderr));
}

/// `anpid recover IN OUT --json`: exit code and the report.
fn recover_json(input: &Path, output: &Path) -> (Option<i32>, serde_json::Value) {
    let out = anpid(&["recover", path_str(input), path_str(output), "--json"]);
    let report = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "no JSON report ({e}): {}{}",
            text(&out.stdout),
            text(&out.stderr)
        )
    });
    (out.status.code(), report)
}

fn counts(report: &serde_json::Value, field: &str) -> BTreeMap<String, u64> {
    report[field]
        .as_object()
        .unwrap_or_else(|| panic!("no {field} in {report}"))
        .iter()
        .map(|(topic, n)| (topic.clone(), n.as_u64().unwrap()))
        .collect()
}

/// Messages per topic of one chunk of a complete file.
fn chunk_messages(
    bytes: &[u8],
    summary: &mcap::Summary,
    index: &mcap::records::ChunkIndex,
) -> BTreeMap<String, u64> {
    let mut topics = BTreeMap::new();
    for message in summary.stream_chunk(bytes, index).unwrap() {
        *topics
            .entry(message.unwrap().channel.topic.clone())
            .or_default() += 1;
    }
    topics
}

fn subtract(total: &BTreeMap<String, u64>, part: &BTreeMap<String, u64>) -> BTreeMap<String, u64> {
    total
        .iter()
        .map(|(topic, n)| (topic.clone(), n - part.get(topic).copied().unwrap_or(0)))
        .collect()
}

fn add(into: &mut BTreeMap<String, u64>, part: &BTreeMap<String, u64>) {
    for (topic, n) in part {
        *into.entry(topic.clone()).or_default() += n;
    }
}

/// Messages per topic of a whole complete file, by its chunks.
fn all_messages(bytes: &[u8], summary: &mcap::Summary) -> BTreeMap<String, u64> {
    let mut topics = BTreeMap::new();
    for index in &summary.chunk_indexes {
        add(&mut topics, &chunk_messages(bytes, summary, index));
    }
    topics
}

fn summary_of(bytes: &[u8]) -> mcap::Summary {
    mcap::Summary::read(bytes)
        .expect("the summary reads")
        .expect("a finished log has a summary")
}

/// A 2 s `anpid sim` log in a fresh directory, with what its own indexes say it holds.
struct Original {
    dir: tempfile::TempDir,
    bytes: Vec<u8>,
    summary: mcap::Summary,
    everything: BTreeMap<String, u64>,
}

fn original() -> Original {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("sim.mcap");
    sim_log(&input, &[]);
    let bytes = std::fs::read(&input).unwrap();
    let summary = summary_of(&bytes);
    let everything = all_messages(&bytes, &summary);
    Original {
        dir,
        bytes,
        summary,
        everything,
    }
}

#[test]
fn a_clean_log_recovers_whole_with_exit_0() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("sim.mcap");
    sim_log(&input, &[]);
    let bytes = std::fs::read(&input).unwrap();
    let summary = summary_of(&bytes);
    let output = dir.path().join("out.mcap");
    let (code, report) = recover_json(&input, &output);
    assert_eq!(code, Some(0), "{report}");
    assert_eq!(report["complete"], true);
    assert_eq!(counts(&report, "salvaged"), all_messages(&bytes, &summary));
    assert_eq!(report["lost_messages"], 0);
    assert_eq!(report["skipped_bytes"], 0);

    let out = anpid(&["recover", path_str(&input), path_str(&output)]);
    assert_eq!(out.status.code(), Some(0));
    assert!(
        text(&out.stdout).contains("nothing was lost"),
        "{}",
        text(&out.stdout)
    );
    let replay = anpid(&["replay", path_str(&output)]);
    assert_eq!(replay.status.code(), Some(0), "{}", text(&replay.stderr));
}

#[test]
fn recovering_over_the_input_is_refused_by_any_path() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("sim.mcap");
    sim_log(&input, &[]);
    let original = std::fs::read(&input).unwrap();
    let hard_link = dir.path().join("hard.mcap");
    std::fs::hard_link(&input, &hard_link).unwrap();
    let symlink = dir.path().join("sym.mcap");
    std::os::unix::fs::symlink(&input, &symlink).unwrap();
    let dotted = dir.path().join(".").join("sim.mcap");

    for (from, to) in [
        (&input, &input),
        (&input, &hard_link),
        (&input, &symlink),
        (&symlink, &input),
        (&input, &dotted),
    ] {
        let out = anpid(&["recover", path_str(from), path_str(to)]);
        let stderr = text(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{from:?} -> {to:?}: {stderr}");
        assert!(stderr.contains("the same file"), "{stderr}");
        assert!(stderr.contains("nothing was written"), "{stderr}");
        assert_eq!(stderr.lines().count(), 1, "{stderr}");
        assert!(out.stdout.is_empty());
        assert_eq!(
            std::fs::read(&input).unwrap(),
            original,
            "{from:?} -> {to:?}"
        );
    }
    // Nothing else appeared beside the input (no temporary file).
    let mut names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|entry| entry.unwrap().file_name())
        .collect();
    names.sort();
    assert_eq!(names, ["hard.mcap", "sim.mcap", "sym.mcap"]);
}

#[test]
fn unusable_input_exits_2_and_leaves_an_existing_output_untouched() {
    let dir = tempfile::tempdir().unwrap();
    let garbage = dir.path().join("notes.txt");
    std::fs::write(&garbage, b"not an MCAP file, just some text\n".repeat(40)).unwrap();
    let empty = dir.path().join("empty.mcap");
    std::fs::write(&empty, b"").unwrap();
    let output = dir.path().join("out.mcap");
    let previous = b"an earlier recovery".to_vec();
    std::fs::write(&output, &previous).unwrap();

    for (input, expected) in [(&garbage, "is not an MCAP file"), (&empty, "is empty")] {
        let out = anpid(&["recover", path_str(input), path_str(&output)]);
        let stderr = text(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{stderr}");
        assert!(stderr.contains(expected), "{stderr}");
        assert!(stderr.contains(path_str(input)), "{stderr}");
        assert_eq!(stderr.lines().count(), 1, "{stderr}");
        assert!(!stderr.contains("panicked"), "{stderr}");
        assert_eq!(std::fs::read(&output).unwrap(), previous);
    }
    let into_directory = anpid(&["recover", path_str(&garbage), path_str(dir.path())]);
    assert_eq!(into_directory.status.code(), Some(2));
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 3);
}

#[test]
fn a_corrupt_chunk_in_the_middle_is_dropped_and_everything_else_salvaged() {
    let Original {
        dir,
        mut bytes,
        summary,
        everything,
        ..
    } = original();
    let middle = &summary.chunk_indexes[summary.chunk_indexes.len() / 2];
    let in_middle_chunk = chunk_messages(&bytes, &summary, middle);
    assert!(!in_middle_chunk.is_empty());

    // Four bytes of the compressed data, a quarter and a half into it.
    let data_start = middle.compressed_data_offset().unwrap() as usize;
    let data_length = middle.compressed_size as usize;
    for k in 0..4 {
        bytes[data_start + data_length / 4 + k * data_length / 8] ^= 0x5a;
    }
    let damaged = dir.path().join("damaged.mcap");
    std::fs::write(&damaged, &bytes).unwrap();

    let output = dir.path().join("out.mcap");
    let (code, report) = recover_json(&damaged, &output);
    assert_eq!(code, Some(1), "{report}");
    assert_eq!(report["complete"], false);
    assert_eq!(
        counts(&report, "salvaged"),
        subtract(&everything, &in_middle_chunk)
    );
    assert_eq!(counts(&report, "lost"), in_middle_chunk);
    assert_eq!(report["loss_source"], "statistics");
    assert_eq!(report["loss_fully_counted"], true);
    let dropped = report["dropped_chunks"].as_array().unwrap();
    assert_eq!(dropped.len(), 1, "{report}");
    assert_eq!(dropped[0]["range"]["start"], middle.chunk_start_offset);
    assert_eq!(
        dropped[0]["range"]["end"],
        middle.chunk_start_offset + middle.chunk_length
    );
    assert_eq!(counts(&dropped[0], "indexed_messages"), in_middle_chunk);
    assert_eq!(report["chunks_kept"], summary.chunk_indexes.len() - 1);
    assert_eq!(report["skipped"].as_array().unwrap().len(), 0);

    // The output is a valid log with what was salvaged, and its summary says so.
    let recovered = std::fs::read(&output).unwrap();
    let recovered_summary = summary_of(&recovered);
    assert_eq!(
        all_messages(&recovered, &recovered_summary),
        subtract(&everything, &in_middle_chunk)
    );
    let again = dir.path().join("again.mcap");
    let (code, report) = recover_json(&output, &again);
    assert_eq!(code, Some(0), "the recovered log is clean: {report}");

    let text_out = anpid(&["recover", path_str(&damaged), path_str(&again)]);
    let stdout = text(&text_out.stdout);
    assert_eq!(text_out.status.code(), Some(1));
    assert!(stdout.contains("dropped chunk at bytes"), "{stdout}");
    assert!(stdout.contains("its CRC does not match"), "{stdout}");
    assert!(!stdout.contains("nothing was lost"), "{stdout}");
}

#[test]
fn a_garbage_chunk_length_resynchronises_on_the_next_record() {
    let Original {
        dir,
        mut bytes,
        summary,
        everything,
        ..
    } = original();
    let middle = &summary.chunk_indexes[summary.chunk_indexes.len() / 2];
    let in_middle_chunk = chunk_messages(&bytes, &summary, middle);
    // The record length's sixth byte: the length now points far past the end of the file.
    bytes[middle.chunk_start_offset as usize + 1 + 5] ^= 0x10;
    let damaged = dir.path().join("damaged.mcap");
    std::fs::write(&damaged, &bytes).unwrap();

    let (code, report) = recover_json(&damaged, &dir.path().join("out.mcap"));
    assert_eq!(code, Some(1), "{report}");
    assert_eq!(
        counts(&report, "salvaged"),
        subtract(&everything, &in_middle_chunk)
    );
    assert_eq!(counts(&report, "lost"), in_middle_chunk);
    let skipped = report["skipped"].as_array().unwrap();
    assert_eq!(skipped.len(), 1, "{report}");
    assert_eq!(skipped[0]["range"]["start"], middle.chunk_start_offset);
    assert_eq!(
        skipped[0]["range"]["end"],
        middle.chunk_start_offset + middle.chunk_length,
        "resynchronised on the message index right after the chunk"
    );
}

#[test]
fn forty_random_flips_salvage_at_least_every_intact_chunk() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("sim.mcap");
    // Flushing every 20 ms of log time: about 100 chunks.
    sim_log(&input, &["log.flush_interval_ms=20"]);
    let mut bytes = std::fs::read(&input).unwrap();
    let summary = summary_of(&bytes);
    assert!(summary.chunk_indexes.len() > 80);

    let mut rng = fastrand::Rng::with_seed(40);
    let flips: Vec<usize> = (0..40)
        .map(|_| rng.usize(mcap::MAGIC.len()..bytes.len()))
        .collect();
    let mut intact = BTreeMap::new();
    let mut intact_chunks = 0;
    for index in &summary.chunk_indexes {
        let range = index.chunk_start_offset as usize
            ..(index.chunk_start_offset + index.chunk_length) as usize;
        if !flips.iter().any(|at| range.contains(at)) {
            add(&mut intact, &chunk_messages(&bytes, &summary, index));
            intact_chunks += 1;
        }
    }
    for &at in &flips {
        bytes[at] ^= 1 << rng.u32(0..8);
    }
    let damaged = dir.path().join("damaged.mcap");
    std::fs::write(&damaged, &bytes).unwrap();

    let (code, report) = recover_json(&damaged, &dir.path().join("out.mcap"));
    assert_eq!(code, Some(1), "{report}");
    assert!(report["chunks_kept"].as_u64().unwrap() >= intact_chunks);
    let salvaged = counts(&report, "salvaged");
    // Messages of an intact chunk are copied when their channel is defined by a surviving
    // record (the first chunk or the summary), else counted as on an undefined channel.
    let undefined = report["undefined_channel_messages"].as_u64().unwrap();
    let salvaged_total: u64 = salvaged.values().sum();
    let intact_total: u64 = intact.values().sum();
    assert!(salvaged_total + undefined >= intact_total, "{report}");
    if undefined == 0 {
        for (topic, n) in &intact {
            assert!(
                salvaged.get(topic).copied().unwrap_or(0) >= *n,
                "{topic}: {report}"
            );
        }
    }
}

#[test]
fn a_killed_writer_s_complete_chunks_are_salvaged() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("killed.mcap");
    let mut writer = Command::new(ANPID)
        .args(["sim", "--set", "run.duration_s=100000", "--mcap"])
        .arg(&input)
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let started = Instant::now();
    while std::fs::metadata(&input).map_or(0, |m| m.len()) < 3 << 20 {
        assert!(
            started.elapsed() < Duration::from_secs(120),
            "the writer never wrote 3 MiB"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    writer.kill().unwrap();
    writer.wait().unwrap();
    let bytes = std::fs::read(&input).unwrap();

    // The stock reader's messages up to the first unreadable record are the complete chunks'.
    let mut expected = BTreeMap::new();
    let options = mcap::read::Options::IgnoreEndMagic | mcap::read::Options::ValidateChunkCrcs;
    let mut ends_inside_a_record = false;
    for message in mcap::MessageStream::new_with_options(&bytes, options).unwrap() {
        match message {
            Ok(message) => *expected.entry(message.channel.topic.clone()).or_default() += 1,
            Err(_) => {
                ends_inside_a_record = true;
                break;
            }
        }
    }
    assert!(!expected.is_empty());

    let output = dir.path().join("out.mcap");
    let (code, report) = recover_json(&input, &output);
    assert_eq!(code, Some(1), "{report}");
    assert_eq!(counts(&report, "salvaged"), expected);
    assert_eq!(report["finished"], false);
    assert_eq!(report["loss_fully_counted"], false);
    assert_eq!(report["dropped_chunks"].as_array().unwrap().len(), 0);
    assert_eq!(report["skipped"].as_array().unwrap().len(), 0);
    // The kill usually lands inside a record, which is then the unfinished tail, up to the end
    // of the file; now and then it lands on a record boundary, and there is no tail.
    if ends_inside_a_record {
        assert_eq!(report["unfinished_tail"]["range"]["end"], bytes.len());
    } else {
        assert!(report["unfinished_tail"].is_null(), "{report}");
    }

    let out = anpid(&["recover", path_str(&input), path_str(&output)]);
    let stdout = text(&out.stdout);
    assert_eq!(out.status.code(), Some(1));
    assert!(stdout.contains("has no footer"), "{stdout}");
    assert!(stdout.contains("an unknown number of"), "{stdout}");
    // What was salvaged has no summary and lacks the rest of the plan: replay compares what it
    // holds, calls the log incomplete and exits 1.
    let replay = anpid(&["replay", path_str(&output)]);
    assert_eq!(replay.status.code(), Some(1), "{}", text(&replay.stderr));
    let replayed = text(&replay.stdout);
    assert!(
        replayed.contains("has no summary") && replayed.contains("INCOMPLETE"),
        "{replayed}"
    );
}

/// A writer killed just after a whole chunk reached the file: no unfinished tail, and the
/// stock reader ends cleanly where the salvaged part ends.
#[test]
fn a_log_cut_on_a_chunk_boundary_has_no_unfinished_tail() {
    let original = original();
    let chunk = &original.summary.chunk_indexes[original.summary.chunk_indexes.len() / 2];
    let cut = (chunk.chunk_start_offset + chunk.chunk_length) as usize;
    let input = original.dir.path().join("cut.mcap");
    std::fs::write(&input, &original.bytes[..cut]).unwrap();

    let options = mcap::read::Options::IgnoreEndMagic | mcap::read::Options::ValidateChunkCrcs;
    let mut expected: BTreeMap<String, u64> = BTreeMap::new();
    for message in mcap::MessageStream::new_with_options(&original.bytes[..cut], options).unwrap() {
        let message = message.expect("a file cut on a record boundary reads to its end");
        *expected.entry(message.channel.topic.clone()).or_default() += 1;
    }
    let output = original.dir.path().join("out.mcap");
    let (code, report) = recover_json(&input, &output);
    assert_eq!(code, Some(1), "{report}");
    assert_eq!(counts(&report, "salvaged"), expected);
    assert_eq!(report["finished"], false);
    assert_eq!(report["loss_fully_counted"], false);
    assert!(report["unfinished_tail"].is_null(), "{report}");
}

#[test]
fn a_failed_recovery_leaves_no_half_written_output() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("sim.mcap");
    sim_log(&input, &[]);
    // The output's directory does not exist: bad input, refused before any work, nothing is
    // left behind.
    let output: PathBuf = dir.path().join("missing").join("out.mcap");
    let out = anpid(&["recover", path_str(&input), path_str(&output)]);
    assert_eq!(out.status.code(), Some(2), "{}", text(&out.stderr));
    assert!(text(&out.stderr).contains("missing does not exist"));
    assert!(!output.exists());
}

/// Flips a byte in the compressed data of the file's first chunk (the schemas and channels).
fn damage_first_chunk(bytes: &mut [u8], summary: &mcap::Summary) {
    let first = &summary.chunk_indexes[0];
    assert_eq!(
        chunk_messages(bytes, summary, first).len(),
        0,
        "holds no messages"
    );
    let at = first.compressed_data_offset().unwrap() + first.compressed_size / 2;
    bytes[at as usize] ^= 0x21;
}

#[test]
fn channels_lost_with_the_first_chunk_come_from_the_summary() {
    let Original {
        dir,
        mut bytes,
        summary,
        everything,
        ..
    } = original();
    damage_first_chunk(&mut bytes, &summary);
    let damaged = dir.path().join("damaged.mcap");
    std::fs::write(&damaged, &bytes).unwrap();

    let output = dir.path().join("out.mcap");
    let (code, report) = recover_json(&damaged, &output);
    // A chunk was dropped (exit 1), but every message was salvaged, and the statistics say so.
    assert_eq!(code, Some(1), "{report}");
    assert_eq!(counts(&report, "salvaged"), everything);
    assert_eq!(report["lost_messages"], 0);
    assert_eq!(report["loss_fully_counted"], true);
    assert_eq!(report["dropped_chunks"].as_array().unwrap().len(), 1);
    let replay = anpid(&["replay", path_str(&output)]);
    assert_eq!(replay.status.code(), Some(0), "{}", text(&replay.stderr));
}

#[test]
fn without_the_first_chunk_and_the_summary_messages_are_counted_lost() {
    let Original {
        dir,
        bytes: full,
        summary,
        everything,
        ..
    } = original();
    let total: u64 = everything.values().sum();
    let mut bytes = full.clone();
    damage_first_chunk(&mut bytes, &summary);
    // Cut the file right after the last chunk's message indexes: no summary, no footer.
    let data_end = full.len() - mcap::MAGIC.len();
    let last = summary.chunk_indexes.last().unwrap();
    let cut = (last.chunk_start_offset + last.chunk_length + last.message_index_length) as usize;
    assert!(cut < data_end);
    bytes.truncate(cut);
    let damaged = dir.path().join("damaged.mcap");
    std::fs::write(&damaged, &bytes).unwrap();

    let (code, report) = recover_json(&damaged, &dir.path().join("out.mcap"));
    assert_eq!(code, Some(1), "{report}");
    assert_eq!(report["messages"], 0);
    assert_eq!(report["undefined_channel_messages"], total);
    assert_eq!(report["lost_messages"], total);
    assert_eq!(report["loss_source"], "message_indexes");
    // The unfinished file may have lost more than it shows.
    assert_eq!(report["loss_fully_counted"], false);
}

#[test]
fn a_damaged_summary_still_defines_the_channels_lost_with_the_first_chunk() {
    let Original {
        dir,
        mut bytes,
        summary,
        everything,
        ..
    } = original();
    damage_first_chunk(&mut bytes, &summary);
    // The summary's CRC now fails: a byte of the last chunk index's start time, which
    // no definition depends on. Chunk indexes follow the schemas and channels.
    let footer_at = bytes.len() - mcap::MAGIC.len() - 29;
    let summary_start =
        u64::from_le_bytes(bytes[footer_at + 9..footer_at + 17].try_into().unwrap()) as usize;
    let mut at = summary_start;
    let mut last_chunk_index = None;
    while at < footer_at {
        let length = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        if bytes[at] == 0x08 {
            last_chunk_index = Some(at);
        }
        at += 9 + length;
    }
    bytes[last_chunk_index.expect("the summary has chunk indexes") + 9] ^= 0x01;
    let damaged = dir.path().join("damaged.mcap");
    std::fs::write(&damaged, &bytes).unwrap();

    let (code, report) = recover_json(&damaged, &dir.path().join("out.mcap"));
    assert_eq!(code, Some(1), "{report}");
    assert_eq!(report["summary"]["state"], "damaged");
    assert_eq!(counts(&report, "salvaged"), everything);
    assert_eq!(report["undefined_channel_messages"], 0);
    let notes = report["notes"].to_string();
    assert!(notes.contains("damaged summary section"), "{notes}");
}

fn make_fifo(path: &Path) {
    rustix::fs::mkfifoat(
        rustix::fs::CWD,
        path,
        rustix::fs::Mode::from_raw_mode(0o600),
    )
    .expect("mkfifo");
}

#[test]
fn fifos_are_refused_and_a_symlinked_output_is_replaced_at_its_target() {
    use std::os::unix::fs::FileTypeExt;
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("sim.mcap");
    sim_log(&input, &[]);
    let fifo = dir.path().join("fifo");
    make_fifo(&fifo);

    // As input: refused without opening it (opening would wait for a writer).
    let mut child = Command::new(ANPID)
        .args([
            "recover",
            path_str(&fifo),
            path_str(&dir.path().join("o.mcap")),
        ])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let started = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if started.elapsed() > Duration::from_secs(60) {
            child.kill().unwrap();
            panic!("recover blocked on a FIFO input");
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    assert_eq!(status.code(), Some(2));
    // As output: refused, and the FIFO is still there.
    let out = anpid(&["recover", path_str(&input), path_str(&fifo)]);
    assert_eq!(out.status.code(), Some(2), "{}", text(&out.stderr));
    assert!(text(&out.stderr).contains("not a regular file"));
    assert!(
        std::fs::symlink_metadata(&fifo)
            .unwrap()
            .file_type()
            .is_fifo()
    );

    let target = dir.path().join("target.mcap");
    std::fs::write(&target, b"old").unwrap();
    let link = dir.path().join("link.mcap");
    std::os::unix::fs::symlink(&target, &link).unwrap();
    let out = anpid(&["recover", path_str(&input), path_str(&link)]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    assert!(
        std::fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink()
    );
    assert_eq!(
        std::fs::read(&target).unwrap()[..mcap::MAGIC.len()],
        *mcap::MAGIC
    );
}

/// The names of the entries of `dir`, sorted.
fn entries(dir: &Path) -> Vec<String> {
    let mut names: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|entry| entry.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

#[test]
fn a_missing_input_or_an_output_in_a_missing_directory_exits_2_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("sim.mcap");
    sim_log(&input, &[]);
    let original = std::fs::read(&input).unwrap();
    let missing = dir.path().join("missing.mcap");
    let output = dir.path().join("out.mcap");
    let previous = b"an earlier recovery".to_vec();
    std::fs::write(&output, &previous).unwrap();
    let no_dir = dir.path().join("no-such-dir");
    let in_no_dir = no_dir.join("x.mcap");

    for (from, to, expected) in [
        (
            &missing,
            &output,
            format!("log {} does not exist", missing.display()),
        ),
        (
            &input,
            &in_no_dir,
            format!(
                "the output {}: {} does not exist",
                in_no_dir.display(),
                no_dir.display()
            ),
        ),
    ] {
        let out = anpid(&["recover", path_str(from), path_str(to)]);
        let stderr = text(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{stderr}");
        assert_eq!(stderr.trim_end(), format!("anpid: error: {expected}"));
        assert!(!stderr.contains("recover-tmp"), "{stderr}");
        assert!(out.stdout.is_empty());
        assert_eq!(std::fs::read(&input).unwrap(), original);
        assert_eq!(std::fs::read(&output).unwrap(), previous);
        assert!(!no_dir.exists());
        assert_eq!(entries(dir.path()), ["out.mcap", "sim.mcap"]);
    }

    // A directory this process may not write into. Root may write anywhere a mode allows, so
    // as root it is sysfs's top directory, where nobody may create a file.
    let root = rustix::process::geteuid().is_root();
    let locked = if root {
        std::path::PathBuf::from("/sys")
    } else {
        use std::os::unix::fs::PermissionsExt;
        let locked = dir.path().join("locked");
        std::fs::create_dir(&locked).unwrap();
        std::fs::set_permissions(&locked, std::fs::Permissions::from_mode(0o500)).unwrap();
        locked
    };
    let before = entries(&locked);
    let out = anpid(&[
        "recover",
        path_str(&input),
        path_str(&locked.join("x.mcap")),
    ]);
    let stderr = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("cannot create a file in"), "{stderr}");
    assert!(!stderr.contains("recover-tmp"), "{stderr}");
    assert_eq!(stderr.lines().count(), 1, "{stderr}");
    assert_eq!(entries(&locked), before);
    if !root {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&locked, std::fs::Permissions::from_mode(0o700)).unwrap();
    }
}

#[test]
fn a_footer_pointing_past_the_file_is_named_corrupt_with_exit_2() {
    let dir = common::out_dir("footer-past-the-end");
    let good = dir.join("good.mcap");
    sim_log(&good, &["run.duration_s=0.5"]);
    let mut bytes = std::fs::read(&good).unwrap();
    // The footer's summary offset: 8 magic, 4 CRC, 8 summary-offset start, then it.
    let at = bytes.len() - 28;
    bytes[at..at + 8].copy_from_slice(&u64::MAX.to_le_bytes());
    let broken = dir.join("broken.mcap");
    std::fs::write(&broken, &bytes).unwrap();
    let latency = format!("trace:{}", broken.display());
    for args in [
        vec!["report", path_str(&broken)],
        vec!["replay", path_str(&broken)],
        vec!["sim", "--latency", &latency],
    ] {
        let output = anpid(&args);
        let stderr = text(&output.stderr);
        assert_eq!(output.status.code(), Some(2), "{args:?}: {stderr}");
        assert_eq!(stderr.lines().count(), 1, "{stderr}");
        assert!(
            stderr.contains("is corrupt") && stderr.contains("past the end of the"),
            "{args:?}: {stderr}"
        );
    }
}

/// The footer and the end magic: a footer record (9 + 20 bytes), then 8 bytes of magic.
const FOOTER_AND_MAGIC: usize = 9 + 20 + 8;

/// A log whose only damage is at its very end (the footer cut, zeroed or pushed back by
/// inserted bytes) still holds its data-end record, whose CRC proves the data section whole,
/// and its statistics record: every message is recovered, the loss is counted from those
/// statistics (none), and recover exits 0 instead of "an unknown number of messages was lost".
#[test]
fn a_log_damaged_only_in_its_footer_recovers_whole_with_exit_0() {
    let original = original();
    let bytes = &original.bytes;
    let length = bytes.len();
    let mut zeroed = bytes.clone();
    zeroed[length - FOOTER_AND_MAGIC..].fill(0);
    let mut inserted = bytes[..length - FOOTER_AND_MAGIC].to_vec();
    inserted.extend(std::iter::repeat_n(0u8, 5000));
    inserted.extend(&bytes[length - FOOTER_AND_MAGIC..]);
    for (name, damaged) in [
        ("cut-37", bytes[..length - FOOTER_AND_MAGIC].to_vec()),
        ("cut-100", bytes[..length - 100].to_vec()),
        ("zeroed", zeroed),
        ("inserted", inserted),
    ] {
        let input = original.dir.path().join(format!("{name}.mcap"));
        std::fs::write(&input, &damaged).unwrap();
        let output = original.dir.path().join(format!("{name}-out.mcap"));
        let (code, report) = recover_json(&input, &output);
        assert_eq!(code, Some(0), "{name}: {report}");
        assert_eq!(report["complete"], true, "{name}: {report}");
        assert_eq!(
            counts(&report, "salvaged"),
            original.everything,
            "{name}: {report}"
        );
        assert_eq!(report["lost_messages"], 0, "{name}");
        assert_eq!(report["loss_fully_counted"], true, "{name}");
        assert_eq!(
            report["loss_source"], "statistics_record",
            "{name}: {report}"
        );
        assert_eq!(report["data_crc"], "verified", "{name}");
        assert!(report["unfinished_tail"].is_null(), "{name}: {report}");

        let out = anpid(&["recover", path_str(&input), path_str(&output)]);
        let stdout = text(&out.stdout);
        assert_eq!(out.status.code(), Some(0), "{name}: {stdout}");
        assert!(!stdout.contains("unknown number"), "{name}: {stdout}");
        assert!(!stdout.contains("killed"), "{name}: {stdout}");
        assert!(
            stdout.contains("nothing was lost") && stdout.contains("statistics record"),
            "{name}: {stdout}"
        );
        let replay = anpid(&["replay", path_str(&output)]);
        assert_eq!(
            replay.status.code(),
            Some(0),
            "{name}: {}",
            text(&replay.stderr)
        );
    }
}

/// Footer damage does not hide other damage: with a chunk corrupted as well, the data
/// section's CRC fails, the unchecked statistics are not taken, and the loss is reported
/// (exit 1); and a log cut inside its data section is still an unfinished one.
#[test]
fn a_cut_footer_does_not_hide_a_corrupt_chunk_or_a_cut_data_section() {
    let original = original();
    let bytes = &original.bytes;
    let length = bytes.len();
    let middle = &original.summary.chunk_indexes[original.summary.chunk_indexes.len() / 2];
    let lost = chunk_messages(bytes, &original.summary, middle);
    let mut corrupt = bytes[..length - FOOTER_AND_MAGIC].to_vec();
    let at = (middle.chunk_start_offset + middle.chunk_length / 2) as usize;
    corrupt[at] ^= 0x10;
    let input = original.dir.path().join("corrupt.mcap");
    std::fs::write(&input, &corrupt).unwrap();
    let (code, report) = recover_json(&input, &original.dir.path().join("out.mcap"));
    assert_eq!(code, Some(1), "{report}");
    assert_eq!(report["complete"], false);
    assert_eq!(report["data_crc"], "mismatch", "{report}");
    assert_ne!(report["loss_source"], "statistics_record", "{report}");
    assert_eq!(report["dropped_chunks"].as_array().unwrap().len(), 1);
    assert!(
        report["lost_messages"].as_u64().unwrap() >= lost.values().sum::<u64>(),
        "{report}"
    );
    assert_eq!(
        counts(&report, "salvaged"),
        subtract(&original.everything, &lost)
    );

    // The statistics record altered (its total no longer the sum of its channel counts): not
    // taken, though the data section's CRC still proves every message there.
    // The summary section, record by record from where the footer says it starts.
    let u64_at = |at: usize| u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap());
    let mut found = u64_at(length - FOOTER_AND_MAGIC + 9) as usize;
    while bytes[found] != 0x0b {
        found += 9 + u64_at(found + 1) as usize;
        assert!(found < length - FOOTER_AND_MAGIC, "no statistics record");
    }
    let mut altered = bytes[..length - FOOTER_AND_MAGIC].to_vec();
    altered[found + 9] ^= 0x01;
    let input = original.dir.path().join("altered.mcap");
    std::fs::write(&input, &altered).unwrap();
    let (_, report) = recover_json(&input, &original.dir.path().join("out2.mcap"));
    assert_ne!(report["loss_source"], "statistics_record", "{report}");
    assert_eq!(counts(&report, "salvaged"), original.everything);
}

/// One flipped byte in the leading MCAP magic: recover reads past it, as it reads past other
/// garbage, salvages every message (the data CRC checked with the right magic) and says so;
/// the readers name the damage and point at recover.
#[test]
fn a_flipped_byte_in_the_leading_magic_is_read_past() {
    let original = original();
    for position in [0, 1, 7] {
        let mut damaged = original.bytes.clone();
        damaged[position] ^= 0x04;
        let input = original.dir.path().join(format!("magic-{position}.mcap"));
        std::fs::write(&input, &damaged).unwrap();
        let output = original
            .dir
            .path()
            .join(format!("magic-{position}-out.mcap"));
        let (code, report) = recover_json(&input, &output);
        assert_eq!(code, Some(0), "byte {position}: {report}");
        assert_eq!(counts(&report, "salvaged"), original.everything);
        assert_eq!(report["data_crc"], "verified", "{report}");
        assert!(report["damaged_magic"].is_string(), "{report}");
        let out = anpid(&["recover", path_str(&input), path_str(&output)]);
        let stdout = text(&out.stdout);
        assert_eq!(out.status.code(), Some(0), "{stdout}");
        assert!(stdout.contains("not the MCAP magic"), "{stdout}");
        let replay = anpid(&["replay", path_str(&output)]);
        assert_eq!(replay.status.code(), Some(0), "{}", text(&replay.stderr));

        let report = anpid(&["report", path_str(&input)]);
        let stderr = text(&report.stderr);
        assert_eq!(report.status.code(), Some(2), "{stderr}");
        assert!(
            stderr.contains("damaged MCAP magic") && stderr.contains("anpid recover"),
            "{stderr}"
        );
    }
    // The magic damaged and a chunk too: read past the one, the other's loss reported.
    let mut both = original.bytes.clone();
    both[3] ^= 0x01;
    let middle = &original.summary.chunk_indexes[original.summary.chunk_indexes.len() / 2];
    both[(middle.chunk_start_offset + middle.chunk_length / 2) as usize] ^= 0x10;
    let input = original.dir.path().join("both.mcap");
    std::fs::write(&input, &both).unwrap();
    let (code, report) = recover_json(&input, &original.dir.path().join("both-out.mcap"));
    assert_eq!(code, Some(1), "{report}");
    assert_eq!(report["dropped_chunks"].as_array().unwrap().len(), 1);
    let lost = chunk_messages(&original.bytes, &original.summary, middle);
    assert_eq!(counts(&report, "lost"), lost, "{report}");
}
