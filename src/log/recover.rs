//! [`recover`]: rebuilds a valid, indexed MCAP file from whatever a killed writer left behind.
//!
//! Every record before the first unreadable one is copied: schemas, channels, messages,
//! metadata and attachments. A writer killed mid-chunk leaves that chunk with a placeholder
//! header, so its messages (at most about one flush interval) are lost; the chunk CRCs are
//! checked before any message of a chunk is copied, so a corrupt chunk is dropped whole.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Write as _};
use std::path::{Path, PathBuf};

use mcap::records::{MessageHeader, Record};
use mcap::{Attachment, Compression, McapError, WriteOptions};

use super::scan::{self, FileShape, ScanError};

/// Why nothing could be recovered.
#[derive(Debug, thiserror::Error)]
pub enum RecoverError {
    #[error("cannot read {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path} is empty: nothing to recover")]
    Empty { path: PathBuf },
    #[error("{path} is not an MCAP file (no MCAP magic at its start)")]
    NotMcap { path: PathBuf },
    #[error("cannot create {path}: {source}")]
    Create {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot write {path}: {source}")]
    Write { path: PathBuf, source: McapError },
    #[error("cannot flush {path}: {source}")]
    Flush {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// What survived.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct RecoverReport {
    pub messages: u64,
    /// Messages per topic.
    pub messages_per_topic: BTreeMap<String, u64>,
    pub attachments: u64,
    pub metadata: u64,
    /// Why the scan stopped before the end of a complete file (None: nothing was lost).
    pub lost_tail: Option<String>,
}

/// Copies every readable record of `broken` into a new file `out`.
pub fn recover(broken: &Path, out: &Path) -> Result<RecoverReport, RecoverError> {
    let read_error = |source| RecoverError::Read {
        path: broken.to_owned(),
        source,
    };
    let mut file = File::open(broken).map_err(read_error)?;
    match scan::shape(&mut file).map_err(read_error)? {
        FileShape::Empty => {
            return Err(RecoverError::Empty {
                path: broken.to_owned(),
            });
        }
        FileShape::NotMcap => {
            return Err(RecoverError::NotMcap {
                path: broken.to_owned(),
            });
        }
        FileShape::Unfinished | FileShape::Complete => {}
    }
    let output = File::create(out).map_err(|source| RecoverError::Create {
        path: out.to_owned(),
        source,
    })?;
    let write_error = |source| RecoverError::Write {
        path: out.to_owned(),
        source,
    };
    let mut writer = WriteOptions::new()
        .compression(Some(Compression::Zstd))
        .compression_threads(0)
        .profile("anpid")
        .create(BufWriter::new(output))
        .map_err(write_error)?;

    let mut report = RecoverReport::default();
    let mut schema_ids: HashMap<u16, u16> = HashMap::new();
    let mut channel_ids: HashMap<u16, (u16, String)> = HashMap::new();
    // Past the data end, the summary section only repeats what was already copied.
    let mut in_summary = false;
    let outcome = scan::for_each_record(file, scan::options(true), |record| {
        match record {
            Record::DataEnd(_) => in_summary = true,
            _ if in_summary => {}
            Record::Schema { header, data } => {
                let id = writer.add_schema(&header.name, &header.encoding, &data)?;
                schema_ids.insert(header.id, id);
            }
            Record::Channel(channel) => {
                let schema_id = schema_ids.get(&channel.schema_id).copied().unwrap_or(0);
                let id = writer.add_channel(
                    schema_id,
                    &channel.topic,
                    &channel.message_encoding,
                    &channel.metadata,
                )?;
                channel_ids.insert(channel.id, (id, channel.topic));
            }
            Record::Message { header, data } => {
                // A message on an unknown channel cannot be re-indexed: skip it.
                if let Some((id, topic)) = channel_ids.get(&header.channel_id) {
                    writer.write_to_known_channel(
                        &MessageHeader {
                            channel_id: *id,
                            ..header
                        },
                        &data,
                    )?;
                    report.messages += 1;
                    *report.messages_per_topic.entry(topic.clone()).or_default() += 1;
                }
            }
            Record::Metadata(metadata) => {
                writer.write_metadata(&metadata)?;
                report.metadata += 1;
            }
            Record::Attachment { header, data, .. } => {
                writer.attach(&Attachment {
                    log_time: header.log_time,
                    create_time: header.create_time,
                    name: header.name,
                    media_type: header.media_type,
                    data: Cow::Borrowed(&data),
                })?;
                report.attachments += 1;
            }
            _ => {}
        }
        Ok::<(), McapError>(())
    });
    match outcome {
        Ok(()) => {}
        Err(ScanError::Visit(error)) => return Err(write_error(error)),
        Err(ScanError::Io(error)) => report.lost_tail = Some(format!("read error: {error}")),
        Err(ScanError::Mcap(error)) => report.lost_tail = Some(error.to_string()),
    }
    writer.finish().map_err(write_error)?;
    writer
        .into_inner()
        .flush()
        .map_err(|source| RecoverError::Flush {
            path: out.to_owned(),
            source,
        })?;
    Ok(report)
}
