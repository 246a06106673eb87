//! [`recover`]: rebuilds a valid, indexed MCAP file from a damaged or unfinished one, and says
//! exactly what it could not save.
//!
//! The input is walked record by record (opcode u8 + body length u64). A chunk is decompressed
//! and CRC-checked before any of its records is copied; a chunk that fails is dropped whole and
//! the walk goes on after it. Where a length field is garbage (past the end of the file, or
//! inconsistent with the record's own fields), the walk resynchronises on the next record that
//! proves itself: a chunk whose header fields exactly fill its length, an attachment whose CRC
//! verifies, or a metadata, message-index or data-end record whose fields exactly fill its
//! length. Schemas and channels lost with a chunk are taken from the input's summary section
//! when its CRC verifies (the writer repeats them there).
//!
//! Every loss figure is computed, never guessed: from the summary's statistics when the summary
//! survived, else from the message indexes that follow each dropped chunk; where neither says,
//! the report says the loss is not fully counted.

use std::borrow::Cow;
use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::fs::File;
use std::io::{self, BufWriter, Seek, Write};
use std::os::unix::fs::{FileExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};

use mcap::records::{self, MessageHeader, Record, op};
use mcap::{Attachment, Compression, McapError, WriteOptions};
use serde::Serialize;

use crate::log::scan::{self, MAX_UNCOMPRESSED_CHUNK_BYTES, RECORD_PREFIX_BYTES};

/// Why nothing was recovered. Nothing is ever written over the input, and OUT is only replaced
/// once the recovered log is complete.
#[derive(Debug, thiserror::Error)]
pub enum RecoverError {
    #[error("cannot read {path}")]
    Read {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error("{path} is empty: nothing to recover")]
    Empty { path: PathBuf },
    #[error("{path} is not an MCAP file (no MCAP magic at its start)")]
    NotMcap { path: PathBuf },
    #[error(transparent)]
    InputNotAFile(crate::config::input_file::InputFileError),
    /// The output exists and is not a regular file (renaming over it would replace it).
    #[error("{path} is not a regular file")]
    NotAFile { path: PathBuf },
    #[error(
        "the output {output} is the input {input} (the same file): recovering into it would \
         destroy it, so nothing was written; name another output file"
    )]
    SameFile { input: PathBuf, output: PathBuf },
    #[error("the output {path} is a directory: name the output file")]
    OutputIsDirectory { path: PathBuf },
    #[error("cannot create a temporary file in {dir}")]
    CreateTemporary {
        dir: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error("cannot write the recovered log {path}")]
    Write {
        path: PathBuf,
        #[source]
        source: McapError,
    },
    #[error("cannot flush the recovered log {path}")]
    Flush {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error("cannot move the recovered log into place as {path}")]
    Persist {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
}

impl RecoverError {
    /// Whether the command line named unusable files (exit code 2) rather than an I/O failure.
    pub fn is_bad_input(&self) -> bool {
        matches!(
            self,
            Self::Empty { .. }
                | Self::NotMcap { .. }
                | Self::NotAFile { .. }
                | Self::InputNotAFile(_)
                | Self::SameFile { .. }
                | Self::OutputIsDirectory { .. }
        )
    }
}

/// Bytes `start..end` of the input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct ByteRange {
    pub start: u64,
    pub end: u64,
}

impl ByteRange {
    pub fn len(&self) -> u64 {
        self.end - self.start
    }

    pub fn is_empty(&self) -> bool {
        self.start == self.end
    }
}

/// A chunk whose extent was sound but whose content was not: dropped whole.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct DroppedChunk {
    pub range: ByteRange,
    pub reason: String,
    /// Messages per topic by the message-index records that follow the chunk; None when no
    /// index record followed it (a chunk without messages has none either).
    pub indexed_messages: Option<BTreeMap<String, u64>>,
}

/// Bytes that form no readable record, skipped by resynchronising on the next one.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct SkippedRange {
    pub range: ByteRange,
    /// What was wrong at the start of the range.
    pub reason: String,
    /// Past the data-end record: only the input's summary (rebuilt anyway) was there.
    pub in_summary_section: bool,
}

/// The input's summary section (schemas, channels, statistics, indexes).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case", tag = "state", content = "reason")]
pub enum SummaryState {
    /// Its CRC verified and every record parsed: its statistics count the loss.
    Intact,
    Damaged(String),
    /// No footer, or a footer that points to no summary.
    Absent,
}

/// The data-end record's CRC of everything before it: covers the records that carry no CRC of
/// their own (header, metadata, message indexes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DataCrc {
    Verified,
    Mismatch,
    /// The data-end record holds 0: its writer computed none.
    NotRecorded,
    /// No data-end record survived.
    Absent,
}

/// Where the lost-message figures come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LossSource {
    /// The input's summary statistics minus what was salvaged: exact.
    Statistics,
    /// The statistics record of a summary section the footer does not vouch for (the footer is
    /// damaged or cut, or the summary's CRC fails), taken because its fields exactly fill its
    /// length, its channel counts add up to its total, and the data section's CRC verifies:
    /// exact as well.
    StatisticsRecord,
    /// The message indexes of the dropped chunks, plus messages on undefined channels.
    MessageIndexes,
}

/// What was salvaged and what was lost.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct RecoverReport {
    pub input_bytes: u64,
    /// Messages written to the output, per topic.
    pub salvaged: BTreeMap<String, u64>,
    pub metadata: u64,
    pub attachments: u64,
    pub chunks_kept: u64,
    pub dropped_chunks: Vec<DroppedChunk>,
    pub skipped: Vec<SkippedRange>,
    /// The input ends with a footer and the end magic: its writer finished.
    pub finished: bool,
    /// Bytes at the end of an unfinished input that form no complete record (a killed writer's
    /// open chunk).
    pub unfinished_tail: Option<SkippedRange>,
    pub summary: SummaryState,
    pub data_crc: DataCrc,
    /// Messages lost, per topic, as far as [`Self::loss_source`] counts them.
    pub lost: BTreeMap<String, u64>,
    pub loss_source: LossSource,
    /// Whether [`Self::lost`] is the whole loss; false when some damage holds an uncounted
    /// number of messages (a dropped chunk without index, skipped bytes, an unfinished tail).
    pub loss_fully_counted: bool,
    /// Metadata records and attachments lost, when the summary statistics say.
    pub lost_metadata: Option<u64>,
    pub lost_attachments: Option<u64>,
    /// Messages whose channel (or its schema) no surviving record defines: not copied, and
    /// counted in [`Self::lost`].
    pub undefined_channel_messages: u64,
    /// The input's first 8 bytes in hex, when they are not the MCAP magic (read past, as the
    /// magic it should be: the data CRC is checked with the right one).
    pub damaged_magic: Option<String>,
    /// Inconsistencies found on the way (conflicting definitions, counts above the statistics).
    pub notes: Vec<String>,
}

impl RecoverReport {
    /// Messages written to the output.
    pub fn messages(&self) -> u64 {
        self.salvaged.values().sum()
    }

    /// Messages known to be lost.
    pub fn lost_messages(&self) -> u64 {
        self.lost.values().sum()
    }

    /// Input bytes not copied: dropped chunks, skipped ranges and the unfinished tail.
    pub fn skipped_bytes(&self) -> u64 {
        let dropped: u64 = self.dropped_chunks.iter().map(|c| c.range.len()).sum();
        let skipped: u64 = self.skipped.iter().map(|s| s.range.len()).sum();
        dropped + skipped + self.unfinished_tail.as_ref().map_or(0, |t| t.range.len())
    }

    /// Nothing was lost: the input was finished (or its data section's CRC verifies: only its
    /// summary section or footer is damaged), every chunk intact, nothing skipped outside its
    /// summary section, and the counts agree with its statistics where it has them.
    pub fn is_complete(&self) -> bool {
        (self.finished || self.data_crc == DataCrc::Verified)
            && self.dropped_chunks.is_empty()
            && self.skipped.iter().all(|s| s.in_summary_section)
            && self.unfinished_tail.is_none()
            && self.lost.is_empty()
            && self.loss_fully_counted
            && self.undefined_channel_messages == 0
            && self.data_crc != DataCrc::Mismatch
            && self.lost_metadata.unwrap_or(0) == 0
            && self.lost_attachments.unwrap_or(0) == 0
    }
}

/// Recovers `broken` into `out`. Refuses (before writing anything) when `out` is `broken`
/// itself, by any path, or is not a regular file; writes a temporary file beside `out` (its
/// target, when `out` is a symlink) and renames it over `out` only once the recovered log is
/// complete. A recovery killed midway leaves that temporary file (`.OUT.*.recover-tmp`) and
/// `out` as it was.
pub fn recover(broken: &Path, out: &Path) -> Result<RecoverReport, RecoverError> {
    let read_error = |source| RecoverError::Read {
        path: broken.to_owned(),
        source,
    };
    // The one input check: a FIFO, a device or a /proc file is refused before it is read.
    let input = crate::config::input_file::open(broken).map_err(|error| match error {
        crate::config::input_file::InputFileError::Open { path, source } => {
            RecoverError::Read { path, source }
        }
        other => RecoverError::InputNotAFile(other),
    })?;
    let input_metadata = input.metadata().map_err(read_error)?;
    // An existing OUT is replaced where it really is: through a symlink, its target.
    let mut destination = out.to_owned();
    // Following symlinks: a symlink, a hard link or /proc/self/fd/N all share the inode.
    if let Ok(out_metadata) = std::fs::metadata(out) {
        if out_metadata.dev() == input_metadata.dev() && out_metadata.ino() == input_metadata.ino()
        {
            return Err(RecoverError::SameFile {
                input: broken.to_owned(),
                output: out.to_owned(),
            });
        }
        if out_metadata.is_dir() {
            return Err(RecoverError::OutputIsDirectory {
                path: out.to_owned(),
            });
        }
        // Renaming over a device or a FIFO (say /dev/null, as root) would replace it.
        if !out_metadata.is_file() {
            return Err(RecoverError::NotAFile {
                path: out.to_owned(),
            });
        }
        if let Ok(real) = std::fs::canonicalize(out) {
            destination = real;
        }
    }
    let mut source = FileSource::new(input, input_metadata.len());
    let damaged_magic = check_shape(&mut source, broken).map_err(read_error)??;

    let dir = match destination.parent() {
        Some(parent) if !parent.as_os_str().is_empty() => parent.to_owned(),
        _ => PathBuf::from("."),
    };
    let prefix = format!(
        ".{}.",
        destination
            .file_name()
            .map_or("recovered".into(), |n| n.to_string_lossy())
    );
    // Mode 0666 less the umask, as `File::create` would give OUT.
    let temporary = tempfile::Builder::new()
        .prefix(&prefix)
        .suffix(".recover-tmp")
        .permissions(std::fs::Permissions::from_mode(0o666))
        .tempfile_in(&dir)
        .map_err(|source| RecoverError::CreateTemporary { dir, source })?;
    let flush_error = |source| RecoverError::Flush {
        path: out.to_owned(),
        source,
    };
    let output = BufWriter::new(temporary.as_file().try_clone().map_err(flush_error)?);
    let (report, output) = salvage(&mut source, damaged_magic, broken, output, out)?;
    let file = output
        .into_inner()
        .map_err(|e| flush_error(e.into_error()))?;
    file.sync_all().map_err(flush_error)?;
    drop(file);
    temporary
        .persist(&destination)
        .map_err(|error| RecoverError::Persist {
            path: out.to_owned(),
            source: error.error,
        })?;
    Ok(report)
}

/// [`recover`] of an input already in memory into `output`; the errors name the input
/// `(memory)`.
pub fn recover_bytes<W: Write + Seek>(
    input: &[u8],
    output: W,
) -> Result<(RecoverReport, W), RecoverError> {
    let name = Path::new("(memory)");
    let mut source = SliceSource(input);
    let damaged_magic = check_shape(&mut source, name).map_err(|source| RecoverError::Read {
        path: name.to_owned(),
        source,
    })??;
    salvage(&mut source, damaged_magic, name, output, name)
}

/// Whether the input is MCAP at all: Ok(None) when it starts with the MCAP magic, Ok(Some(the
/// bytes found)) when its magic is damaged ([`scan::is_damaged_magic`]) but the rest is read
/// as MCAP, as garbage elsewhere is read past.
fn check_shape(
    source: &mut impl Source,
    path: &Path,
) -> io::Result<Result<Option<[u8; 8]>, RecoverError>> {
    let length = source.len();
    if length == 0 {
        return Ok(Err(RecoverError::Empty {
            path: path.to_owned(),
        }));
    }
    let magic = mcap::MAGIC.len();
    if length < magic as u64 {
        return Ok(Err(RecoverError::NotMcap {
            path: path.to_owned(),
        }));
    }
    let start: [u8; 8] = source.bytes(0, magic)?.try_into().unwrap_or_default();
    if start[..] == *mcap::MAGIC {
        return Ok(Ok(None));
    }
    let ends_with_magic =
        length >= 2 * magic as u64 && source.bytes(length - magic as u64, magic)? == mcap::MAGIC;
    if scan::is_damaged_magic(&start) || ends_with_magic {
        return Ok(Ok(Some(start)));
    }
    Ok(Err(RecoverError::NotMcap {
        path: path.to_owned(),
    }))
}

/// Random access to the input.
trait Source {
    fn len(&self) -> u64;
    /// `length` bytes at `offset`; the caller keeps `offset + length <= self.len()`.
    fn bytes(&mut self, offset: u64, length: usize) -> io::Result<&[u8]>;
}

struct SliceSource<'a>(&'a [u8]);

impl Source for SliceSource<'_> {
    fn len(&self) -> u64 {
        self.0.len() as u64
    }

    fn bytes(&mut self, offset: u64, length: usize) -> io::Result<&[u8]> {
        usize::try_from(offset)
            .ok()
            .and_then(|start| self.0.get(start..start.checked_add(length)?))
            .ok_or_else(|| io::Error::from(io::ErrorKind::UnexpectedEof))
    }
}

/// A file read through one window: records are small next to it, so most reads hit it.
struct FileSource {
    file: File,
    length: u64,
    window_start: u64,
    window: Vec<u8>,
}

const FILE_WINDOW_BYTES: usize = 1 << 20;

impl FileSource {
    fn new(file: File, length: u64) -> Self {
        Self {
            file,
            length,
            window_start: 0,
            window: Vec::new(),
        }
    }
}

impl Source for FileSource {
    fn len(&self) -> u64 {
        self.length
    }

    fn bytes(&mut self, offset: u64, length: usize) -> io::Result<&[u8]> {
        let end = offset
            .checked_add(length as u64)
            .filter(|&end| end <= self.length)
            .ok_or_else(|| io::Error::from(io::ErrorKind::UnexpectedEof))?;
        let window_end = self.window_start + self.window.len() as u64;
        if offset < self.window_start || end > window_end {
            let wanted = (self.length - offset).min(length.max(FILE_WINDOW_BYTES) as u64);
            self.window.resize(wanted as usize, 0);
            self.file.read_exact_at(&mut self.window, offset)?;
            self.window_start = offset;
        }
        let start = (offset - self.window_start) as usize;
        Ok(&self.window[start..start + length])
    }
}

fn u16_at(bytes: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([bytes[at], bytes[at + 1]])
}

fn u32_at(bytes: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(bytes[at..at + 4].try_into().unwrap_or_default())
}

fn u64_at(bytes: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap_or_default())
}

/// Chunk body up to the compression string: start time, end time, uncompressed size (u64
/// each), uncompressed CRC and compression-string length (u32 each).
const CHUNK_FIXED_HEADER_BYTES: u64 = 8 + 8 + 8 + 4 + 4;
/// The longest compression name the format registers ("zstd").
const MAX_COMPRESSION_NAME_BYTES: u64 = 4;
/// Records other than chunks and attachments (whose length fields are checked against their
/// headers before their body is read) are read whole only up to this length.
const MAX_PLAIN_RECORD_BYTES: u64 = MAX_UNCOMPRESSED_CHUNK_BYTES;
/// The footer's body: summary start, summary-offset start (u64 each), summary CRC (u32).
const FOOTER_BODY_BYTES: u64 = 20;
const SCAN_BLOCK_BYTES: u64 = 1 << 16;
/// The records a resynchronisation may land on: their fields check their own length.
const ANCHOR_OPCODES: [u8; 7] = [
    op::SCHEMA,
    op::CHANNEL,
    op::CHUNK,
    op::MESSAGE_INDEX,
    op::ATTACHMENT,
    op::METADATA,
    op::DATA_END,
];

/// A record the walk accepted, not yet applied.
enum Found {
    /// `damage` None: the chunk's records are in the chunk buffer, CRC-checked and parsed.
    Chunk {
        end: u64,
        damage: Option<ChunkDamage>,
    },
    MessageIndex {
        end: u64,
        channel_id: u16,
        entries: u64,
    },
    /// Any other record, parsed once already: applied by parsing it again.
    Other { end: u64, opcode: u8 },
}

/// Why the bytes at `at` are not a sound record: the walk skips from there to the next record
/// that proves itself (the report's [`SkippedRange::reason`]).
#[derive(Debug, thiserror::Error)]
enum Unsound {
    #[error("the data ends {available} bytes into a record header at byte {at}")]
    HeaderCut { at: u64, available: u64 },
    #[error("a chunk at byte {at} was never closed (its writer stopped inside it)")]
    OpenChunk { at: u64 },
    #[error(
        "a record (opcode {opcode:#04x}) at byte {at} claims {length} bytes, past the end of \
         the data"
    )]
    PastTheEnd { at: u64, opcode: u8, length: u64 },
    #[error("a message index at byte {at} is too short")]
    ShortMessageIndex { at: u64 },
    #[error("a message index at byte {at} does not fill its length")]
    MessageIndexLength { at: u64 },
    #[error("no record to resynchronise on at byte {at}")]
    NoAnchor { at: u64 },
    /// A schema or channel record that does not exactly fill its length (only looked for when
    /// resynchronising, where the reason is not kept).
    #[error("no definition record at byte {at}")]
    NoDefinition { at: u64 },
    #[error("a header record at byte {at}, after the start")]
    LateHeader { at: u64 },
    #[error("a footer record at byte {at}, before the end")]
    EarlyFooter { at: u64 },
    #[error(
        "a record (opcode {opcode:#04x}) at byte {at} claims {length} bytes, more than this \
         tool reads"
    )]
    TooLarge { at: u64, opcode: u8, length: u64 },
    #[error("a record (opcode {opcode:#04x}) at byte {at} does not parse: {source}")]
    Parse {
        at: u64,
        opcode: u8,
        #[source]
        source: McapError,
    },
    #[error("unknown record opcode {opcode:#04x} at byte {at}")]
    UnknownOpcode { at: u64, opcode: u8 },
    #[error("a metadata record at byte {at} claims {length} bytes, more than this tool reads")]
    MetadataTooLarge { at: u64, length: u64 },
    #[error("a metadata record at byte {at} does not fill its length")]
    MetadataLength { at: u64 },
    #[error("a metadata record at byte {at} does not parse: {source}")]
    MetadataParse {
        at: u64,
        #[source]
        source: McapError,
    },
    #[error("an attachment at byte {at} does not fill its length")]
    AttachmentLength { at: u64 },
    #[error("an attachment at byte {at} has no CRC to prove it")]
    AttachmentWithoutCrc { at: u64 },
    #[error("an attachment at byte {at} is damaged: {source}")]
    AttachmentDamaged {
        at: u64,
        #[source]
        source: McapError,
    },
    #[error("the chunk header at byte {at} is inconsistent")]
    ChunkHeader { at: u64 },
}

/// Why a chunk whose extent is sound is dropped whole (the report's [`DroppedChunk::reason`]).
#[derive(Debug, thiserror::Error)]
enum ChunkDamage {
    #[error(
        "it claims {uncompressed_size} bytes uncompressed, more than the \
         {MAX_UNCOMPRESSED_CHUNK_BYTES} this tool accepts"
    )]
    TooLarge { uncompressed_size: u64 },
    #[error("its zstd data does not decompress: {0}")]
    Zstd(#[source] io::Error),
    #[error("it is lz4-compressed: this build reads zstd and uncompressed chunks")]
    Lz4,
    #[error("it decompresses to {decompressed} bytes, its header says {uncompressed_size}")]
    Size {
        decompressed: usize,
        uncompressed_size: u64,
    },
    #[error("its CRC does not match (recorded {saved:08x}, computed {calculated:08x})")]
    Crc { saved: u32, calculated: u32 },
    #[error("its record {index} runs past its end")]
    RecordPastItsEnd { index: u64 },
    #[error("its record {index} (opcode {opcode:#04x}) does not parse: {source}")]
    RecordParse {
        index: u64,
        opcode: u8,
        #[source]
        source: McapError,
    },
}

impl Found {
    fn end(&self) -> u64 {
        match self {
            Self::Chunk { end, .. } | Self::MessageIndex { end, .. } | Self::Other { end, .. } => {
                *end
            }
        }
    }
}

/// Schemas and channels known from any source, what the output has registered, and the output.
struct Output<W: Write + Seek> {
    writer: mcap::Writer<W>,
    schemas: HashMap<u16, (String, String, Vec<u8>)>,
    channels: HashMap<u16, records::Channel>,
    registered_schemas: HashSet<u16>,
    registered_channels: HashSet<u16>,
    salvaged: BTreeMap<u16, u64>,
    undefined: BTreeMap<u16, u64>,
    metadata: u64,
    attachments: u64,
    notes: Vec<String>,
}

impl<W: Write + Seek> Output<W> {
    fn learn_schema(&mut self, id: u16, name: &str, encoding: &str, data: &[u8]) {
        if id == 0 {
            // Schema id 0 means "no schema": a record claiming it can never be referenced.
            return;
        }
        match self.schemas.get(&id) {
            None => {
                self.schemas
                    .insert(id, (name.to_owned(), encoding.to_owned(), data.to_vec()));
            }
            Some((known_name, known_encoding, known_data))
                if (
                    known_name.as_str(),
                    known_encoding.as_str(),
                    known_data.as_slice(),
                ) != (name, encoding, data) =>
            {
                self.notes.push(format!(
                    "schema {id} is defined twice with different content; the first definition \
                     was kept"
                ));
            }
            Some(_) => {}
        }
    }

    fn learn_channel(&mut self, channel: records::Channel) -> Result<(), McapError> {
        let id = channel.id;
        match self.channels.get(&id) {
            None => {
                self.channels.insert(id, channel);
            }
            Some(known) if *known != channel => {
                self.notes.push(format!(
                    "channel {id} is defined twice with different content; the first definition \
                     was kept"
                ));
            }
            Some(_) => {}
        }
        self.register_channel(id).map(|_| ())
    }

    /// Registers the channel (and its schema) in the output if both are known; false if not.
    fn register_channel(&mut self, id: u16) -> Result<bool, McapError> {
        if self.registered_channels.contains(&id) {
            return Ok(true);
        }
        let Some(channel) = self.channels.get(&id) else {
            return Ok(false);
        };
        let schema_id = channel.schema_id;
        if schema_id != 0 && !self.registered_schemas.contains(&schema_id) {
            let Some((name, encoding, data)) = self.schemas.get(&schema_id) else {
                return Ok(false);
            };
            self.writer
                .add_schema_with_id(schema_id, name, encoding, data)?;
            self.registered_schemas.insert(schema_id);
        }
        self.writer.add_channel_with_id(
            id,
            schema_id,
            &channel.topic,
            &channel.message_encoding,
            &channel.metadata,
        )?;
        self.registered_channels.insert(id);
        Ok(true)
    }

    fn copy_message(&mut self, header: &MessageHeader, data: &[u8]) -> Result<(), McapError> {
        if self.register_channel(header.channel_id)? {
            self.writer.write_to_known_channel(header, data)?;
            *self.salvaged.entry(header.channel_id).or_default() += 1;
        } else {
            *self.undefined.entry(header.channel_id).or_default() += 1;
        }
        Ok(())
    }

    /// Applies a parsed record: copies messages, metadata and attachments, learns definitions.
    fn apply(&mut self, record: Record<'_>) -> Result<(), McapError> {
        match record {
            Record::Schema { header, data } => {
                self.learn_schema(header.id, &header.name, &header.encoding, &data);
            }
            Record::Channel(channel) => self.learn_channel(channel)?,
            Record::Message { header, data } => self.copy_message(&header, &data)?,
            Record::Metadata(metadata) => {
                self.writer.write_metadata(&metadata)?;
                self.metadata += 1;
            }
            Record::Attachment { header, data, .. } => {
                self.writer.attach(&Attachment {
                    log_time: header.log_time,
                    create_time: header.create_time,
                    name: header.name,
                    media_type: header.media_type,
                    data: Cow::Borrowed(&data),
                })?;
                self.attachments += 1;
            }
            _ => {}
        }
        Ok(())
    }

    fn topic(&self, channel_id: u16) -> String {
        match self.channels.get(&channel_id) {
            Some(channel) if self.registered_channels.contains(&channel_id) => {
                channel.topic.clone()
            }
            Some(channel) => format!("{} (schema lost)", channel.topic),
            None => format!("(channel {channel_id}: definition lost)"),
        }
    }

    fn by_topic(&self, counts: &BTreeMap<u16, u64>) -> BTreeMap<String, u64> {
        let mut topics = BTreeMap::new();
        for (&channel_id, &count) in counts {
            *topics.entry(self.topic(channel_id)).or_default() += count;
        }
        topics
    }
}

/// What the footer and summary section provide.
struct Ending {
    /// Where the walk of the data section stops.
    walk_end: u64,
    finished: bool,
    summary: SummaryState,
    statistics: Option<records::Statistics>,
}

struct Salvage<'s, S: Source, W: Write + Seek> {
    source: &'s mut S,
    out: Output<W>,
    chunk_buffer: Vec<u8>,
    decompressor: Option<zstd::bulk::Decompressor<'static>>,
    dropped: Vec<DroppedChunk>,
    /// Per dropped chunk, its index records' entries per channel.
    dropped_indexes: Vec<BTreeMap<u16, u64>>,
    /// The dropped chunk that message-index records now describe.
    index_owner: Option<usize>,
    skipped: Vec<SkippedRange>,
    chunks_kept: u64,
    data_end_at: Option<u64>,
    /// Second pass: copy only the messages of these channels, defined too late in the file
    /// (a damaged summary section walked record by record) for the first pass.
    late_channels: Option<HashSet<u16>>,
    /// Channels that only a summary section failing its CRC defined.
    unverified_channels: BTreeSet<u16>,
    /// The input's first 8 bytes, when they are not the MCAP magic.
    damaged_magic: Option<[u8; 8]>,
    /// The first statistics record met walking a summary section that the footer did not
    /// vouch for (see [`statistics_fill_their_length`]).
    walked_statistics: Option<records::Statistics>,
}

fn salvage<S: Source, W: Write + Seek>(
    source: &mut S,
    damaged_magic: Option<[u8; 8]>,
    input_name: &Path,
    output: W,
    output_name: &Path,
) -> Result<(RecoverReport, W), RecoverError> {
    let read_error = |source| RecoverError::Read {
        path: input_name.to_owned(),
        source,
    };
    let write_error = |source| RecoverError::Write {
        path: output_name.to_owned(),
        source,
    };
    let writer = WriteOptions::new()
        .compression(Some(Compression::Zstd))
        .compression_threads(0)
        .profile("anpid")
        .create(output)
        .map_err(write_error)?;
    let mut salvage = Salvage {
        source,
        out: Output {
            writer,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            registered_schemas: HashSet::new(),
            registered_channels: HashSet::new(),
            salvaged: BTreeMap::new(),
            undefined: BTreeMap::new(),
            metadata: 0,
            attachments: 0,
            notes: Vec::new(),
        },
        chunk_buffer: Vec::new(),
        decompressor: None,
        dropped: Vec::new(),
        dropped_indexes: Vec::new(),
        index_owner: None,
        skipped: Vec::new(),
        chunks_kept: 0,
        data_end_at: None,
        late_channels: None,
        unverified_channels: BTreeSet::new(),
        damaged_magic,
        walked_statistics: None,
    };
    let ending = salvage.read_ending().map_err(|e| match e {
        Failure::Io(e) => read_error(e),
        Failure::Write(e) => write_error(e),
    })?;
    let tail = salvage
        .walk(mcap::MAGIC.len() as u64, ending.walk_end)
        .map_err(|e| match e {
            Failure::Io(e) => read_error(e),
            Failure::Write(e) => write_error(e),
        })?;
    let data_crc = salvage.check_data_crc().map_err(read_error)?;
    salvage
        .copy_late_messages(ending.walk_end)
        .map_err(|e| match e {
            Failure::Io(e) => read_error(e),
            Failure::Write(e) => write_error(e),
        })?;
    // Channels whose schema appeared after their messages, or that carried none.
    let pending: Vec<u16> = salvage.out.channels.keys().copied().collect();
    for id in pending {
        salvage.out.register_channel(id).map_err(write_error)?;
    }
    let mut report = salvage.report(ending, tail, data_crc);
    let mut out = salvage.out;
    out.writer.finish().map_err(write_error)?;
    let mut output = out.writer.into_inner();
    output.flush().map_err(|source| RecoverError::Flush {
        path: output_name.to_owned(),
        source,
    })?;
    report.notes.append(&mut out.notes);
    Ok((report, output))
}

enum Failure {
    Io(io::Error),
    Write(McapError),
}

impl From<io::Error> for Failure {
    fn from(error: io::Error) -> Self {
        Self::Io(error)
    }
}

impl From<McapError> for Failure {
    fn from(error: McapError) -> Self {
        Self::Write(error)
    }
}

impl<S: Source, W: Write + Seek> Salvage<'_, S, W> {
    /// Reads the footer and, when its CRC verifies, the summary section: its schemas and
    /// channels are learned (and registered) before the walk.
    fn read_ending(&mut self) -> Result<Ending, Failure> {
        let length = self.source.len();
        let magic = mcap::MAGIC.len() as u64;
        let ends_with_magic = length >= 2 * magic
            && self.source.bytes(length - magic, magic as usize)? == mcap::MAGIC;
        let footer_record = RECORD_PREFIX_BYTES + FOOTER_BODY_BYTES;
        let mut ending = Ending {
            walk_end: if ends_with_magic {
                length - magic
            } else {
                length
            },
            finished: false,
            summary: SummaryState::Absent,
            statistics: None,
        };
        if !ends_with_magic || length < 2 * magic + footer_record {
            return Ok(ending);
        }
        let footer_at = length - magic - footer_record;
        let footer = self.source.bytes(footer_at, footer_record as usize)?;
        if footer[0] != op::FOOTER || u64_at(footer, 1) != FOOTER_BODY_BYTES {
            return Ok(ending);
        }
        let summary_start = u64_at(footer, 9);
        let saved_crc = u32_at(footer, 25);
        ending.finished = true;
        ending.walk_end = footer_at;
        if summary_start == 0 {
            return Ok(ending);
        }
        if summary_start < magic || summary_start > footer_at {
            ending.summary = SummaryState::Damaged(format!(
                "the footer points to a summary at byte {summary_start}, outside the file"
            ));
            return Ok(ending);
        }
        let crc_end = footer_at + RECORD_PREFIX_BYTES + 16;
        if saved_crc != 0 {
            let calculated = self.crc(summary_start, crc_end)?;
            if calculated != saved_crc {
                ending.summary = SummaryState::Damaged(format!(
                    "its CRC does not match (recorded {saved_crc:08x}, computed {calculated:08x})"
                ));
                return Ok(ending);
            }
        }
        let summary_bytes = self
            .source
            .bytes(summary_start, (footer_at - summary_start) as usize)?
            .to_vec();
        let mut records = Vec::new();
        let mut at = 0usize;
        while at < summary_bytes.len() {
            let rest = &summary_bytes[at..];
            if rest.len() < RECORD_PREFIX_BYTES as usize {
                ending.summary =
                    SummaryState::Damaged("it ends in the middle of a record".to_owned());
                return Ok(ending);
            }
            let opcode = rest[0];
            let body_length = u64_at(rest, 1);
            let body = usize::try_from(body_length)
                .ok()
                .and_then(|n| rest.get(RECORD_PREFIX_BYTES as usize..)?.get(..n));
            let Some(body) = body else {
                ending.summary = SummaryState::Damaged("a record runs past its end".to_owned());
                return Ok(ending);
            };
            match scan::parse_record(opcode, body) {
                Ok(record) => records.push(record),
                Err(error) => {
                    ending.summary = SummaryState::Damaged(format!(
                        "a record (opcode {opcode:#04x}) does not parse: {error}"
                    ));
                    return Ok(ending);
                }
            }
            at += RECORD_PREFIX_BYTES as usize + body.len();
        }
        for record in records {
            match record {
                Record::Statistics(statistics) => ending.statistics = Some(statistics),
                Record::Schema { .. } | Record::Channel(_) => self.out.apply(record)?,
                _ => {}
            }
        }
        ending.summary = SummaryState::Intact;
        ending.walk_end = summary_start;
        Ok(ending)
    }

    fn crc(&mut self, start: u64, end: u64) -> io::Result<u32> {
        self.crc_continuing(crc32fast::Hasher::new(), start, end)
    }

    /// The CRC of what `hasher` has seen, then of bytes `start..end`.
    fn crc_continuing(
        &mut self,
        mut hasher: crc32fast::Hasher,
        start: u64,
        end: u64,
    ) -> io::Result<u32> {
        let mut at = start;
        while at < end {
            let block = (end - at).min(FILE_WINDOW_BYTES as u64);
            hasher.update(self.source.bytes(at, block as usize)?);
            at += block;
        }
        Ok(hasher.finalize())
    }

    fn check_data_crc(&mut self) -> io::Result<DataCrc> {
        let Some(data_end_at) = self.data_end_at else {
            return Ok(DataCrc::Absent);
        };
        let record = self
            .source
            .bytes(data_end_at, (RECORD_PREFIX_BYTES + 4) as usize)?;
        let saved = u32_at(record, RECORD_PREFIX_BYTES as usize);
        if saved == 0 {
            return Ok(DataCrc::NotRecorded);
        }
        // A damaged magic is counted as the magic it should be: the CRC then says whether
        // anything else before the data end is damaged.
        let magic = mcap::MAGIC.len() as u64;
        let calculated = match self.damaged_magic {
            None => self.crc(0, data_end_at)?,
            Some(_) => {
                let mut hasher = crc32fast::Hasher::new();
                hasher.update(mcap::MAGIC);
                self.crc_continuing(hasher, magic, data_end_at)?
            }
        };
        Ok(if calculated == saved {
            DataCrc::Verified
        } else {
            DataCrc::Mismatch
        })
    }

    /// Messages whose channel was defined only after them (by a damaged summary section
    /// walked record by record): a second walk copies them, out of file order.
    fn copy_late_messages(&mut self, walk_end: u64) -> Result<(), Failure> {
        let mut late = HashSet::new();
        let undefined: Vec<u16> = self.out.undefined.keys().copied().collect();
        for channel_id in undefined {
            if self.out.register_channel(channel_id)? {
                late.insert(channel_id);
            }
        }
        if late.is_empty() {
            return Ok(());
        }
        let first_pass = (
            std::mem::take(&mut self.skipped),
            std::mem::take(&mut self.dropped),
            std::mem::take(&mut self.dropped_indexes),
            self.chunks_kept,
            self.out.metadata,
            self.out.attachments,
        );
        self.late_channels = Some(late);
        self.data_end_at = None;
        self.walk(mcap::MAGIC.len() as u64, walk_end)?;
        self.late_channels = None;
        (
            self.skipped,
            self.dropped,
            self.dropped_indexes,
            self.chunks_kept,
            self.out.metadata,
            self.out.attachments,
        ) = first_pass;
        self.out.undefined.retain(|_, count| *count > 0);
        Ok(())
    }

    /// Applies a record in the second pass: only the late channels' messages.
    fn apply_late(&mut self, record: Record<'_>) -> Result<(), McapError> {
        let Record::Message { header, data } = record else {
            return Ok(());
        };
        let late = self
            .late_channels
            .as_ref()
            .is_some_and(|late| late.contains(&header.channel_id));
        // The first pass left a channel's messages undefined until its definition came, so
        // they are the first `undefined` of that channel in walk order, which this pass
        // repeats.
        if late
            && let Some(undefined) = self.out.undefined.get_mut(&header.channel_id)
            && *undefined > 0
        {
            *undefined -= 1;
            self.out.copy_message(&header, &data)?;
        }
        Ok(())
    }

    /// Walks `start..end`; returns the unreadable tail, if the walk found no record in it.
    fn walk(&mut self, start: u64, end: u64) -> Result<Option<SkippedRange>, Failure> {
        let mut at = start;
        while at < end {
            let found = match self.examine(at, end, false)? {
                Ok(found) => found,
                Err(problem) => match self.find_anchor(at + 1, end)? {
                    Some((anchor, found)) => {
                        self.skipped.push(SkippedRange {
                            range: ByteRange {
                                start: at,
                                end: anchor,
                            },
                            reason: problem.to_string(),
                            in_summary_section: self.data_end_at.is_some(),
                        });
                        self.index_owner = None;
                        at = anchor;
                        found
                    }
                    None => {
                        self.index_owner = None;
                        return Ok(Some(SkippedRange {
                            range: ByteRange { start: at, end },
                            reason: problem.to_string(),
                            in_summary_section: self.data_end_at.is_some(),
                        }));
                    }
                },
            };
            let record_end = found.end();
            self.apply(at, found)?;
            at = record_end;
        }
        Ok(None)
    }

    /// The first record in `from..end` that proves itself (see the module documentation).
    fn find_anchor(&mut self, from: u64, end: u64) -> Result<Option<(u64, Found)>, Failure> {
        let mut block_start = from;
        while block_start + RECORD_PREFIX_BYTES <= end {
            let block_length = (end - block_start).min(SCAN_BLOCK_BYTES);
            let candidates: Vec<u64> = self
                .source
                .bytes(block_start, block_length as usize)?
                .iter()
                .enumerate()
                .filter(|(_, byte)| ANCHOR_OPCODES.contains(byte))
                .map(|(offset, _)| block_start + offset as u64)
                .collect();
            for candidate in candidates {
                if let Ok(found) = self.examine(candidate, end, true)? {
                    return Ok(Some((candidate, found)));
                }
            }
            block_start += block_length;
        }
        Ok(None)
    }

    /// Checks the record at `at`: Ok(found) if it is sound, Err(why not). `strict`: only
    /// records that prove their own extent (resynchronisation).
    fn examine(&mut self, at: u64, end: u64, strict: bool) -> io::Result<Result<Found, Unsound>> {
        let available = end - at;
        if available < RECORD_PREFIX_BYTES {
            return Ok(Err(Unsound::HeaderCut { at, available }));
        }
        let prefix = self.source.bytes(at, RECORD_PREFIX_BYTES as usize)?;
        let opcode = prefix[0];
        let length = u64_at(prefix, 1);
        if length > available - RECORD_PREFIX_BYTES {
            return Ok(Err(if opcode == op::CHUNK && length == u64::MAX {
                Unsound::OpenChunk { at }
            } else {
                Unsound::PastTheEnd { at, opcode, length }
            }));
        }
        let body_at = at + RECORD_PREFIX_BYTES;
        let end = body_at + length;
        match opcode {
            op::CHUNK => self.examine_chunk(at, body_at, length),
            op::MESSAGE_INDEX => {
                if length < 6 {
                    return Ok(Err(Unsound::ShortMessageIndex { at }));
                }
                let head = self.source.bytes(body_at, 6)?;
                let channel_id = u16_at(head, 0);
                let entries_bytes = u64::from(u32_at(head, 2));
                if entries_bytes + 6 != length || entries_bytes % 16 != 0 {
                    return Ok(Err(Unsound::MessageIndexLength { at }));
                }
                Ok(Ok(Found::MessageIndex {
                    end,
                    channel_id,
                    entries: entries_bytes / 16,
                }))
            }
            op::ATTACHMENT => self.examine_attachment(at, body_at, length, strict),
            op::METADATA => self.examine_metadata(at, body_at, length),
            op::DATA_END if length == 4 || (!strict && length > 4) => {
                Ok(Ok(Found::Other { end, opcode }))
            }
            op::SCHEMA | op::CHANNEL if strict => self.examine_definition(at, opcode, length),
            _ if strict => Ok(Err(Unsound::NoAnchor { at })),
            op::HEADER if at != mcap::MAGIC.len() as u64 => Ok(Err(Unsound::LateHeader { at })),
            op::FOOTER => Ok(Err(Unsound::EarlyFooter { at })),
            op::HEADER
            | op::SCHEMA
            | op::CHANNEL
            | op::MESSAGE
            | op::CHUNK_INDEX
            | op::ATTACHMENT_INDEX
            | op::STATISTICS
            | op::METADATA_INDEX
            | op::SUMMARY_OFFSET => {
                if length > MAX_PLAIN_RECORD_BYTES {
                    return Ok(Err(Unsound::TooLarge { at, opcode, length }));
                }
                let body = self.source.bytes(body_at, length as usize)?;
                Ok(match scan::parse_record(opcode, body) {
                    Ok(_) => Ok(Found::Other { end, opcode }),
                    Err(source) => Err(Unsound::Parse { at, opcode, source }),
                })
            }
            _ => Ok(Err(Unsound::UnknownOpcode { at, opcode })),
        }
    }

    /// A schema or channel record as a resynchronisation point: it must parse and its fields
    /// must exactly fill its length.
    fn examine_definition(
        &mut self,
        at: u64,
        opcode: u8,
        length: u64,
    ) -> io::Result<Result<Found, Unsound>> {
        let body_at = at + RECORD_PREFIX_BYTES;
        if length > MAX_PLAIN_RECORD_BYTES {
            return Ok(Err(Unsound::NoDefinition { at }));
        }
        let body = self.source.bytes(body_at, length as usize)?;
        let exact = match scan::parse_record(opcode, body) {
            Ok(Record::Schema { header, data }) => {
                (2 + 4 + header.name.len() + 4 + header.encoding.len() + 4 + data.len()) as u64
                    == length
            }
            Ok(Record::Channel(channel)) => {
                (2 + 2 + 4 + channel.topic.len() + 4 + channel.message_encoding.len()) as u64
                    + string_map_length(&channel.metadata)
                    == length
            }
            _ => false,
        };
        Ok(if exact {
            Ok(Found::Other {
                end: body_at + length,
                opcode,
            })
        } else {
            Err(Unsound::NoDefinition { at })
        })
    }

    /// Metadata carries no CRC: it must parse and its fields must exactly fill its length.
    fn examine_metadata(
        &mut self,
        at: u64,
        body_at: u64,
        length: u64,
    ) -> io::Result<Result<Found, Unsound>> {
        if length > MAX_PLAIN_RECORD_BYTES {
            return Ok(Err(Unsound::MetadataTooLarge { at, length }));
        }
        let body = self.source.bytes(body_at, length as usize)?;
        Ok(match scan::parse_record(op::METADATA, body) {
            Ok(Record::Metadata(metadata)) if metadata_length(&metadata) == length => {
                Ok(Found::Other {
                    end: body_at + length,
                    opcode: op::METADATA,
                })
            }
            Ok(_) => Err(Unsound::MetadataLength { at }),
            Err(source) => Err(Unsound::MetadataParse { at, source }),
        })
    }

    fn examine_attachment(
        &mut self,
        at: u64,
        body_at: u64,
        length: u64,
        strict: bool,
    ) -> io::Result<Result<Found, Unsound>> {
        let bad = || Ok(Err(Unsound::AttachmentLength { at }));
        // log_time, create_time, name (u32 length + bytes), media type (u32 length + bytes),
        // data length u64, data, CRC u32: check the lengths before reading the data.
        let name_at = 16u64;
        if length < name_at + 4 {
            return bad();
        }
        let name_length = u64::from(u32_at(self.source.bytes(body_at + name_at, 4)?, 0));
        let media_at = name_at + 4 + name_length;
        if length < media_at + 4 {
            return bad();
        }
        let media_length = u64::from(u32_at(self.source.bytes(body_at + media_at, 4)?, 0));
        let data_length_at = media_at + 4 + media_length;
        if length < data_length_at + 8 {
            return bad();
        }
        let data_length = u64_at(self.source.bytes(body_at + data_length_at, 8)?, 0);
        if data_length_at
            .checked_add(8 + 4)
            .and_then(|n| n.checked_add(data_length))
            != Some(length)
        {
            return bad();
        }
        let body = self.source.bytes(body_at, length as usize)?;
        if strict && u32_at(body, body.len() - 4) == 0 {
            return Ok(Err(Unsound::AttachmentWithoutCrc { at }));
        }
        Ok(match scan::parse_record(op::ATTACHMENT, body) {
            Ok(_) => Ok(Found::Other {
                end: body_at + length,
                opcode: op::ATTACHMENT,
            }),
            Err(source) => Err(Unsound::AttachmentDamaged { at, source }),
        })
    }

    /// A chunk whose header fields exactly fill its length has a trusted extent: past that
    /// point any failure drops the chunk whole (Ok(Found::Chunk with damage)).
    fn examine_chunk(
        &mut self,
        at: u64,
        body_at: u64,
        length: u64,
    ) -> io::Result<Result<Found, Unsound>> {
        let inconsistent = || Ok(Err(Unsound::ChunkHeader { at }));
        if length < CHUNK_FIXED_HEADER_BYTES + 8 {
            return inconsistent();
        }
        let header_length = (CHUNK_FIXED_HEADER_BYTES + MAX_COMPRESSION_NAME_BYTES + 8).min(length);
        let header = self.source.bytes(body_at, header_length as usize)?;
        let uncompressed_size = u64_at(header, 16);
        let saved_crc = u32_at(header, 24);
        let name_length = u64::from(u32_at(header, 28));
        if name_length > MAX_COMPRESSION_NAME_BYTES
            || CHUNK_FIXED_HEADER_BYTES + name_length + 8 > header_length
        {
            return inconsistent();
        }
        let name_end = (CHUNK_FIXED_HEADER_BYTES + name_length) as usize;
        let compression = match &header[CHUNK_FIXED_HEADER_BYTES as usize..name_end] {
            b"" => "",
            b"zstd" => "zstd",
            b"lz4" => "lz4",
            _ => return inconsistent(),
        };
        let compressed_size = u64_at(header, name_end);
        if (name_end as u64 + 8).checked_add(compressed_size) != Some(length) {
            return inconsistent();
        }
        let end = body_at + length;
        let dropped = |reason: ChunkDamage| {
            Ok(Ok(Found::Chunk {
                end,
                damage: Some(reason),
            }))
        };
        if uncompressed_size > MAX_UNCOMPRESSED_CHUNK_BYTES {
            return dropped(ChunkDamage::TooLarge { uncompressed_size });
        }
        let data_at = body_at + name_end as u64 + 8;
        let data = self.source.bytes(data_at, compressed_size as usize)?;
        self.chunk_buffer.clear();
        match compression {
            "" => self.chunk_buffer.extend_from_slice(data),
            "zstd" => {
                self.chunk_buffer.reserve_exact(uncompressed_size as usize);
                let decompressor = match &mut self.decompressor {
                    Some(decompressor) => decompressor,
                    None => self.decompressor.insert(zstd::bulk::Decompressor::new()?),
                };
                if let Err(error) = decompressor.decompress_to_buffer(data, &mut self.chunk_buffer)
                {
                    return dropped(ChunkDamage::Zstd(error));
                }
            }
            _ => {
                return dropped(ChunkDamage::Lz4);
            }
        }
        if self.chunk_buffer.len() as u64 != uncompressed_size {
            return dropped(ChunkDamage::Size {
                decompressed: self.chunk_buffer.len(),
                uncompressed_size,
            });
        }
        if saved_crc != 0 {
            let calculated = crc32fast::hash(&self.chunk_buffer);
            if calculated != saved_crc {
                return dropped(ChunkDamage::Crc {
                    saved: saved_crc,
                    calculated,
                });
            }
        }
        if let Err(problem) = check_chunk_records(&self.chunk_buffer) {
            return dropped(problem);
        }
        Ok(Ok(Found::Chunk { end, damage: None }))
    }

    fn apply(&mut self, at: u64, found: Found) -> Result<(), Failure> {
        match found {
            Found::MessageIndex {
                channel_id,
                entries,
                ..
            } => {
                if let Some(owner) = self.index_owner {
                    *self.dropped_indexes[owner].entry(channel_id).or_default() += entries;
                }
                return Ok(());
            }
            Found::Chunk { damage: None, .. } => {
                let chunk = std::mem::take(&mut self.chunk_buffer);
                let mut records = &chunk[..];
                while let Some((opcode, body, rest)) = split_record(records) {
                    records = rest;
                    if let Ok(record) = scan::parse_record(opcode, body) {
                        if self.late_channels.is_some() {
                            self.apply_late(record)?;
                        } else {
                            self.out.apply(record)?;
                        }
                    }
                }
                self.chunk_buffer = chunk;
                self.chunks_kept += 1;
                self.index_owner = None;
            }
            Found::Chunk {
                end,
                damage: Some(reason),
            } => {
                self.dropped.push(DroppedChunk {
                    range: ByteRange { start: at, end },
                    reason: reason.to_string(),
                    indexed_messages: None,
                });
                self.dropped_indexes.push(BTreeMap::new());
                self.index_owner = Some(self.dropped.len() - 1);
            }
            Found::Other { end, opcode } => {
                self.index_owner = None;
                if opcode == op::DATA_END {
                    self.data_end_at = Some(at);
                    return Ok(());
                }
                let body_at = at + RECORD_PREFIX_BYTES;
                let body = self.source.bytes(body_at, (end - body_at) as usize)?;
                let in_summary = self.data_end_at.is_some();
                match scan::parse_record(opcode, body) {
                    Ok(record) if self.late_channels.is_some() => {
                        // The borrow of the source ends with the record's parse.
                        let record = record.into_owned();
                        self.apply_late(record)?;
                    }
                    // A summary section walked record by record failed its CRC: its repeated
                    // definitions only fill gaps, they never contradict the data section's.
                    Ok(Record::Schema { header, .. })
                        if in_summary && self.out.schemas.contains_key(&header.id) => {}
                    Ok(Record::Channel(channel))
                        if in_summary && self.out.channels.contains_key(&channel.id) => {}
                    Ok(Record::Statistics(statistics)) if in_summary => {
                        if self.walked_statistics.is_none()
                            && statistics_fill_their_length(&statistics, end - body_at)
                        {
                            self.walked_statistics = Some(statistics);
                        }
                    }
                    Ok(record) => {
                        if let (true, Record::Channel(channel)) = (in_summary, &record) {
                            self.unverified_channels.insert(channel.id);
                        }
                        self.out.apply(record)?;
                    }
                    Err(_) => {}
                }
            }
        }
        Ok(())
    }

    fn report(
        &mut self,
        ending: Ending,
        tail: Option<SkippedRange>,
        data_crc: DataCrc,
    ) -> RecoverReport {
        let walked_statistics = self.walked_statistics.take();
        let out = &self.out;
        // The summary's statistics when its CRC verified; else a statistics record found
        // walking it, when the data section's own CRC proves every record before it intact
        // and the record claims no fewer messages on a channel than were salvaged.
        let statistics = match (ending.statistics.clone(), walked_statistics) {
            (Some(statistics), _) => Some((statistics, LossSource::Statistics)),
            (None, Some(statistics))
                if data_crc == DataCrc::Verified
                    && statistics
                        .channel_message_counts
                        .iter()
                        .all(|(id, &count)| {
                            out.salvaged.get(id).copied().unwrap_or(0) <= count
                        }) =>
            {
                Some((statistics, LossSource::StatisticsRecord))
            }
            _ => None,
        };
        let mut dropped = std::mem::take(&mut self.dropped);
        for (chunk, index) in dropped.iter_mut().zip(&self.dropped_indexes) {
            if !index.is_empty() {
                chunk.indexed_messages = Some(out.by_topic(index));
            }
        }
        let skipped = std::mem::take(&mut self.skipped);
        let mut notes = Vec::new();
        let unverified: Vec<String> = self
            .unverified_channels
            .iter()
            .filter(|id| out.salvaged.contains_key(id))
            .map(|&id| out.topic(id))
            .collect();
        if !unverified.is_empty() {
            notes.push(format!(
                "only the input's damaged summary section (its CRC fails) defines {}: their \
                 messages were copied, but check their schemas",
                unverified.join(", ")
            ));
        }
        let (lost, loss_source, loss_fully_counted, lost_metadata, lost_attachments) =
            match &statistics {
                Some((statistics, source)) => {
                    let mut lost = BTreeMap::new();
                    for (&channel_id, &count) in &statistics.channel_message_counts {
                        let got = out.salvaged.get(&channel_id).copied().unwrap_or(0);
                        if count > got {
                            lost.insert(channel_id, count - got);
                        } else if got > count {
                            notes.push(format!(
                                "{} holds {got} messages, more than the {count} of the input's \
                                 statistics",
                                out.topic(channel_id)
                            ));
                        }
                    }
                    let salvaged_total: u64 = out.salvaged.values().sum();
                    let counted: u64 = statistics.channel_message_counts.values().sum();
                    // Statistics without per-channel counts still give the total.
                    let uncounted = statistics
                        .message_count
                        .saturating_sub(salvaged_total.max(counted));
                    let mut lost = out.by_topic(&lost);
                    if uncounted > 0 {
                        lost.insert("(channel not counted)".to_owned(), uncounted);
                    }
                    (
                        lost,
                        *source,
                        true,
                        Some(u64::from(statistics.metadata_count).saturating_sub(out.metadata)),
                        Some(
                            u64::from(statistics.attachment_count).saturating_sub(out.attachments),
                        ),
                    )
                }
                None => {
                    let mut lost = out.undefined.clone();
                    for index in &self.dropped_indexes {
                        for (&channel_id, &count) in index {
                            *lost.entry(channel_id).or_default() += count;
                        }
                    }
                    // A data section whose CRC verifies was read whole, footer or not.
                    let fully_counted = dropped.iter().all(|c| c.indexed_messages.is_some())
                        && skipped.iter().all(|s| s.in_summary_section)
                        && tail.as_ref().is_none_or(|tail| tail.in_summary_section)
                        && (ending.finished || data_crc == DataCrc::Verified);
                    (
                        out.by_topic(&lost),
                        LossSource::MessageIndexes,
                        fully_counted,
                        None,
                        None,
                    )
                }
            };
        let (tail, skipped) = match tail {
            // A finished file's damage, or damage past its data end, is not an unfinished tail.
            Some(tail) if ending.finished || tail.in_summary_section => {
                let mut skipped = skipped;
                skipped.push(tail);
                (None, skipped)
            }
            other => (other, skipped),
        };
        RecoverReport {
            input_bytes: self.source.len(),
            salvaged: out.by_topic(&out.salvaged),
            metadata: out.metadata,
            attachments: out.attachments,
            chunks_kept: self.chunks_kept,
            dropped_chunks: dropped,
            skipped,
            finished: ending.finished,
            unfinished_tail: tail,
            summary: ending.summary,
            data_crc,
            lost,
            loss_source,
            loss_fully_counted,
            lost_metadata,
            lost_attachments,
            undefined_channel_messages: out.undefined.values().sum(),
            damaged_magic: self.damaged_magic.map(|bytes| {
                bytes
                    .iter()
                    .map(|byte| format!("{byte:02x}"))
                    .collect::<Vec<_>>()
                    .join(" ")
            }),
            notes,
        }
    }
}

/// The body of a statistics record before its channel counts: message count u64, schema count
/// u16, channel, attachment, metadata and chunk counts u32, start and end time u64.
const STATISTICS_FIXED_BYTES: u64 = 8 + 2 + 4 * 4 + 8 + 8;

/// A statistics record found by walking carries no CRC: it counts only if its fields exactly
/// fill its `length`, its channel counts add up to its message count, and it counts no more
/// channels than it says there are.
fn statistics_fill_their_length(statistics: &records::Statistics, length: u64) -> bool {
    let entries = statistics.channel_message_counts.len() as u64;
    let total = statistics
        .channel_message_counts
        .values()
        .try_fold(0u64, |sum, &count| sum.checked_add(count));
    length == STATISTICS_FIXED_BYTES + 4 + 10 * entries
        && total == Some(statistics.message_count)
        && entries <= u64::from(statistics.channel_count)
}

/// The serialized length of a string map: its byte length (u32), then each key and value
/// (u32 length + bytes).
fn string_map_length(map: &BTreeMap<String, String>) -> u64 {
    let strings: usize = map
        .iter()
        .map(|(key, value)| 4 + key.len() + 4 + value.len())
        .sum();
    (4 + strings) as u64
}

/// The serialized length of a metadata record's body.
fn metadata_length(metadata: &records::Metadata) -> u64 {
    (4 + metadata.name.len()) as u64 + string_map_length(&metadata.metadata)
}

/// The first record of `records`, its body and the rest; None at the end or on a record that
/// does not fit.
fn split_record(records: &[u8]) -> Option<(u8, &[u8], &[u8])> {
    let prefix = RECORD_PREFIX_BYTES as usize;
    if records.len() < prefix {
        return None;
    }
    let length = usize::try_from(u64_at(records, 1)).ok()?;
    let end = prefix.checked_add(length)?;
    let body = records.get(prefix..end)?;
    Some((records[0], body, &records[end..]))
}

/// Every record of a chunk must fit and parse.
fn check_chunk_records(mut records: &[u8]) -> Result<(), ChunkDamage> {
    let mut index = 0u64;
    while !records.is_empty() {
        let Some((opcode, body, rest)) = split_record(records) else {
            return Err(ChunkDamage::RecordPastItsEnd { index });
        };
        if let Err(source) = scan::parse_record(opcode, body) {
            return Err(ChunkDamage::RecordParse {
                index,
                opcode,
                source,
            });
        }
        records = rest;
        index += 1;
    }
    Ok(())
}
