//! `anpid recover BROKEN OUT`: salvage a damaged or unfinished log, and say what was lost.

use std::path::PathBuf;
use std::process::ExitCode;

use std::io::ErrorKind;

use anpid::cli::{BadInput, check_distinct_files, check_input_file, check_output_file};
use anpid::tools::recover::{
    ByteRange, DataCrc, LossSource, RecoverError, RecoverReport, SummaryState, recover,
};

#[derive(Debug, clap::Args)]
pub struct RecoverArgs {
    /// The damaged or unfinished MCAP log (never written to).
    #[arg(value_name = "BROKEN")]
    pub broken: PathBuf,
    /// Where to write the recovered log; replaced only once it is complete.
    #[arg(value_name = "OUT")]
    pub out: PathBuf,
    /// Print the report as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Exit 0 when nothing was lost, 1 when anything was (or may have been), 2 on unusable input.
pub fn run(args: &RecoverArgs) -> anyhow::Result<ExitCode> {
    // Before any work, as every command checks its files: BROKEN readable, OUT not BROKEN by
    // any path, OUT creatable in a directory that exists.
    check_input_file(&args.broken, "log")?;
    check_distinct_files(
        &[("the input", Some(&args.broken))],
        &[("the output", Some(&args.out))],
    )?;
    check_output_file(&args.out, "the output")?;
    let report = recover(&args.broken, &args.out).map_err(|error| match error {
        // The temporary file's name (tempfile adds it to the error) is of no use to the user.
        RecoverError::CreateTemporary { dir, source } => {
            let sentence = format!(
                "the output {}: cannot create a file in {}: {}",
                args.out.display(),
                dir.display(),
                source.kind()
            );
            if matches!(
                source.kind(),
                ErrorKind::PermissionDenied
                    | ErrorKind::ReadOnlyFilesystem
                    | ErrorKind::NotFound
                    | ErrorKind::NotADirectory
            ) {
                anyhow::Error::new(BadInput(sentence))
            } else {
                anyhow::anyhow!(sentence)
            }
        }
        error if error.is_bad_input() => anyhow::Error::new(BadInput(error.to_string())),
        error => anyhow::Error::new(error),
    })?;
    if args.json {
        let mut object = serde_json::to_value(&report)?;
        object["output"] = serde_json::json!(args.out);
        object["complete"] = serde_json::json!(report.is_complete());
        object["messages"] = serde_json::json!(report.messages());
        object["lost_messages"] = serde_json::json!(report.lost_messages());
        object["skipped_bytes"] = serde_json::json!(report.skipped_bytes());
        println!("{}", serde_json::to_string_pretty(&object)?);
    } else {
        print_report(&report, args);
    }
    Ok(if report.is_complete() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

fn bytes(range: &ByteRange) -> String {
    format!(
        "bytes {}..{} ({} bytes)",
        range.start,
        range.end,
        range.len()
    )
}

fn plural(count: u64, one: &str, many: &str) -> String {
    format!("{count} {}", if count == 1 { one } else { many })
}

fn print_report(report: &RecoverReport, args: &RecoverArgs) {
    println!(
        "recovered {}, {} and {} into {}",
        plural(report.messages(), "message", "messages"),
        plural(report.metadata, "metadata record", "metadata records"),
        plural(report.attachments, "attachment", "attachments"),
        args.out.display()
    );
    for (topic, count) in &report.salvaged {
        println!("  {topic}: {count}");
    }
    println!(
        "kept {}, dropped {}",
        plural(report.chunks_kept, "chunk", "chunks"),
        report.dropped_chunks.len()
    );
    for chunk in &report.dropped_chunks {
        let indexed = match &chunk.indexed_messages {
            Some(topics) => format!(
                "its message index lists {}",
                plural(topics.values().sum(), "message", "messages")
            ),
            None => "no message index follows it".to_owned(),
        };
        println!(
            "  dropped chunk at {}: {}; {indexed}",
            bytes(&chunk.range),
            chunk.reason
        );
    }
    for skipped in &report.skipped {
        let section = if skipped.in_summary_section {
            " in the summary section"
        } else {
            ""
        };
        println!(
            "  skipped {}{section}: {}",
            bytes(&skipped.range),
            skipped.reason
        );
    }
    if let Some(found) = &report.damaged_magic {
        println!(
            "{} starts with {found}, not the MCAP magic: a damaged magic, read past",
            args.broken.display()
        );
    }
    if !report.finished && report.data_crc != DataCrc::Absent {
        println!(
            "{} has no valid footer, though its writer finished its data section (the data-end \
             record is there): its footer or the end of its summary section is damaged",
            args.broken.display()
        );
    } else if !report.finished {
        println!(
            "{} has no footer: its writer never finished (killed?)",
            args.broken.display()
        );
    }
    if let Some(tail) = &report.unfinished_tail {
        println!(
            "  its last {} form no complete record: {}",
            bytes(&tail.range),
            tail.reason
        );
    }
    match &report.summary {
        SummaryState::Intact | SummaryState::Absent => {}
        SummaryState::Damaged(reason) => {
            println!("the input's summary section is damaged ({reason}); the output's is rebuilt")
        }
    }
    let damage_found =
        !report.dropped_chunks.is_empty() || report.skipped.iter().any(|s| !s.in_summary_section);
    if report.data_crc == DataCrc::Mismatch && !damage_found {
        println!(
            "the data-section CRC does not match although every chunk is intact: a record \
             without a CRC of its own (header, metadata, message index) holds damaged bytes, \
             copied as found"
        );
    }
    let source = match report.loss_source {
        LossSource::Statistics => "counted by the input's summary statistics",
        LossSource::StatisticsRecord => "counted by the input's statistics record",
        LossSource::MessageIndexes => "counted by the dropped chunks' message indexes",
    };
    if !report.lost.is_empty() {
        let at_least = if report.loss_fully_counted {
            ""
        } else {
            "at least "
        };
        println!(
            "lost {at_least}{} ({source}):",
            plural(report.lost_messages(), "message", "messages")
        );
        for (topic, count) in &report.lost {
            println!("  {topic}: {count}");
        }
    }
    if !report.loss_fully_counted {
        let more = if report.lost.is_empty() {
            ""
        } else {
            " further"
        };
        let mut causes = Vec::new();
        if !report.finished {
            causes.push("the messages its writer had not yet closed into a chunk".to_owned());
        }
        let unindexed = report
            .dropped_chunks
            .iter()
            .filter(|c| c.indexed_messages.is_none())
            .count();
        if unindexed > 0 {
            causes.push(format!(
                "{unindexed} dropped chunk(s) without a message index"
            ));
        }
        let skipped = report
            .skipped
            .iter()
            .filter(|s| !s.in_summary_section)
            .count();
        if skipped > 0 {
            causes.push(format!("{skipped} skipped byte range(s)"));
        }
        println!(
            "an unknown number of{more} messages was lost, in {}: nothing records how many",
            causes.join(" and ")
        );
    }
    if report.undefined_channel_messages > 0 {
        println!(
            "{} on channels that no surviving record defines could not be copied",
            plural(report.undefined_channel_messages, "message", "messages")
        );
    }
    for (what, lost) in [
        ("metadata records", report.lost_metadata),
        ("attachments", report.lost_attachments),
    ] {
        if let Some(lost @ 1..) = lost {
            println!("lost {lost} {what} (counted by the input's summary statistics)");
        }
    }
    for note in &report.notes {
        println!("note: {note}");
    }
    if report.is_complete() {
        let how = match (report.loss_source, report.finished) {
            (LossSource::Statistics, _) => {
                "the input was finished, every chunk is intact and the counts match its summary \
                 statistics"
            }
            (LossSource::StatisticsRecord, _) => {
                "every chunk is intact, the data section's CRC verifies and the counts match the \
                 input's statistics record"
            }
            (LossSource::MessageIndexes, true) => "the input was finished, every chunk is intact",
            (LossSource::MessageIndexes, false) => {
                "every chunk is intact and the data section's CRC verifies"
            }
        };
        println!("nothing was lost: {how}");
    }
}
