//! What `anpid recover` prints: a [`RecoverReport`] as text, and as the JSON object with the
//! totals a reader wants beside the report's own fields.

use std::fmt::Write as _;
use std::path::Path;

use serde::Serialize;

use super::recover::{ByteRange, DataCrc, LossSource, RecoverReport, SummaryState};

/// A line into the report's text (writing into a `String` cannot fail).
macro_rules! outln {
    ($out:expr, $($arg:tt)*) => {{
        let _ = writeln!($out, $($arg)*);
    }};
}

/// `anpid recover --json`: the report and its totals.
#[derive(Debug, Serialize)]
pub struct RecoverJson<'a> {
    #[serde(flatten)]
    pub report: &'a RecoverReport,
    pub output: &'a Path,
    pub complete: bool,
    pub messages: u64,
    pub lost_messages: u64,
    pub skipped_bytes: u64,
}

impl RecoverReport {
    /// The report as `--json` prints it (through [`crate::analysis::json::to_sorted_json`]),
    /// `output` naming the recovered log.
    pub fn to_json<'a>(&'a self, output: &'a Path) -> RecoverJson<'a> {
        RecoverJson {
            report: self,
            output,
            complete: self.is_complete(),
            messages: self.messages(),
            lost_messages: self.lost_messages(),
            skipped_bytes: self.skipped_bytes(),
        }
    }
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

impl RecoverReport {
    /// The report as the lines `anpid recover BROKEN OUT` prints.
    pub fn text(&self, broken: &Path, output: &Path) -> String {
        let report = self;
        let mut out = String::new();
        outln!(
            out,
            "recovered {}, {} and {} into {}",
            plural(report.messages(), "message", "messages"),
            plural(report.metadata, "metadata record", "metadata records"),
            plural(report.attachments, "attachment", "attachments"),
            output.display()
        );
        for (topic, count) in &report.salvaged {
            outln!(out, "  {topic}: {count}");
        }
        outln!(
            out,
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
            outln!(
                out,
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
            outln!(
                out,
                "  skipped {}{section}: {}",
                bytes(&skipped.range),
                skipped.reason
            );
        }
        if let Some(found) = &report.damaged_magic {
            outln!(
                out,
                "{} starts with {found}, not the MCAP magic: a damaged magic, read past",
                broken.display()
            );
        }
        if !report.finished && report.data_crc != DataCrc::Absent {
            outln!(
                out,
                "{} has no valid footer, though its writer finished its data section (the data-end \
             record is there): its footer or the end of its summary section is damaged",
                broken.display()
            );
        } else if !report.finished {
            outln!(
                out,
                "{} has no footer: its writer never finished (killed?)",
                broken.display()
            );
        }
        if let Some(tail) = &report.unfinished_tail {
            outln!(
                out,
                "  its last {} form no complete record: {}",
                bytes(&tail.range),
                tail.reason
            );
        }
        match &report.summary {
            SummaryState::Intact | SummaryState::Absent => {}
            SummaryState::Damaged(reason) => {
                outln!(
                    out,
                    "the input's summary section is damaged ({reason}); the output's is rebuilt"
                )
            }
        }
        let damage_found = !report.dropped_chunks.is_empty()
            || report.skipped.iter().any(|s| !s.in_summary_section);
        if report.data_crc == DataCrc::Mismatch && !damage_found {
            outln!(
                out,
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
            outln!(
                out,
                "lost {at_least}{} ({source}):",
                plural(report.lost_messages(), "message", "messages")
            );
            for (topic, count) in &report.lost {
                outln!(out, "  {topic}: {count}");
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
            outln!(
                out,
                "an unknown number of{more} messages was lost, in {}: nothing records how many",
                causes.join(" and ")
            );
        }
        if report.undefined_channel_messages > 0 {
            outln!(
                out,
                "{} on channels that no surviving record defines could not be copied",
                plural(report.undefined_channel_messages, "message", "messages")
            );
        }
        for (what, lost) in [
            ("metadata records", report.lost_metadata),
            ("attachments", report.lost_attachments),
        ] {
            if let Some(lost @ 1..) = lost {
                outln!(
                    out,
                    "lost {lost} {what} (counted by the input's summary statistics)"
                );
            }
        }
        for note in &report.notes {
            outln!(out, "note: {note}");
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
                (LossSource::MessageIndexes, true) => {
                    "the input was finished, every chunk is intact"
                }
                (LossSource::MessageIndexes, false) => {
                    "every chunk is intact and the data section's CRC verifies"
                }
            };
            outln!(out, "nothing was lost: {how}");
        }
        out
    }
}
