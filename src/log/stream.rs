//! [`LogStream`]: a log read chunk by chunk through its MCAP index, so that memory stays flat
//! however long the run: `replay`, `replay --resim` and `report` read through it, over the
//! whole log or over a slice of cycles (only the chunks that hold the slice are read).
//!
//! Every chunk is CRC-checked before its records are used. Records come out grouped by log
//! time (= by cycle: every per-cycle message is stamped t_k = k · period), in log-time order;
//! a group is handed out once no chunk still to be read can start before it (the chunk index
//! says where each chunk starts), so messages written a little out of order still meet.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use mcap::records::{ChunkIndex, Record};
use mcap::sans_io::summary_reader::{SummaryReadEvent, SummaryReader};

use super::proto::anpid as pb;
use super::reader::{Decoded, Decoders, Topic};
use super::scan::{self, MAX_UNCOMPRESSED_CHUNK_BYTES, RECORD_PREFIX_BYTES};
use super::{
    LogReadError, LoggedAttachment, LoggedCommand, LoggedSnapshot, LoggedState, LoggedTiming,
    metadata, topic,
};
use crate::config::Config;
use crate::timing::machine::LateTorque;

/// An inclusive range of cycles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CycleRange {
    pub first: u64,
    pub last: u64,
}

impl CycleRange {
    pub const ALL: Self = Self {
        first: 0,
        last: u64::MAX,
    };

    pub fn contains(&self, cycle: u64) -> bool {
        (self.first..=self.last).contains(&cycle)
    }

    pub fn is_all(&self) -> bool {
        *self == Self::ALL
    }
}

/// Everything logged at one log time: one cycle's records, the late torques the plant took in
/// it, and any latency summary or controller snapshot stamped there.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CycleRecords {
    /// The cycle of this log time (log time / period).
    pub cycle: u64,
    pub log_time_ns: u64,
    pub state: Option<LoggedState>,
    pub command: Option<LoggedCommand>,
    pub timing: Option<LoggedTiming>,
    /// `/cycle/late_torque` records taken during this cycle, with their running index.
    pub late_torques: Vec<(LateTorque, u64)>,
    pub latency_summaries: Vec<pb::LatencySummary>,
    pub snapshot: Option<LoggedSnapshot>,
    /// Further copies of a state, command or timing record of this cycle (kept: the first).
    pub duplicate_states: u64,
    pub duplicate_commands: u64,
    pub duplicate_timing: u64,
    pub scene_messages: u64,
    /// Messages in this group, on every channel.
    pub messages: u64,
}

impl CycleRecords {
    /// Whether the group holds a record of its own cycle (not only a summary or a late torque).
    pub fn has_cycle(&self) -> bool {
        self.state.is_some() || self.command.is_some() || self.timing.is_some()
    }
}

/// A finished log, opened through its summary section: metadata read, messages not yet.
pub struct LogStream {
    path: PathBuf,
    file: File,
    summary: mcap::Summary,
    topics: HashMap<u16, Topic>,
    pub config_toml: String,
    pub config: Config,
    /// Every metadata record by name.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    period_ns: u64,
    file_length: u64,
}

impl LogStream {
    /// Opens `path`: checks its shape, reads the summary section, the metadata records and the
    /// logged configuration. A file without a footer is [`LogReadError::Truncated`].
    pub fn open(path: &Path) -> Result<Self, LogReadError> {
        let io_error = |source| LogReadError::Io {
            path: path.to_owned(),
            source,
        };
        let corrupt = |detail: String| LogReadError::Corrupt {
            path: path.to_owned(),
            detail,
        };
        let mut file = super::open_input(path)?;
        super::reader::check_shape(path, &mut file)?;
        let file_length = file.seek(SeekFrom::End(0)).map_err(io_error)?;
        let mut reader = SummaryReader::new_with_options(
            mcap::sans_io::summary_reader::SummaryReaderOptions::default()
                .with_file_size(file_length)
                .with_record_length_limit(
                    usize::try_from(file_length.max(MAX_UNCOMPRESSED_CHUNK_BYTES))
                        .unwrap_or(usize::MAX),
                ),
        );
        while let Some(event) = reader.next_event() {
            match event.map_err(|e| corrupt(format!("its summary section: {e}")))? {
                SummaryReadEvent::ReadRequest(need) => {
                    let read = file.read(reader.insert(need)).map_err(io_error)?;
                    reader.notify_read(read);
                }
                SummaryReadEvent::SeekRequest(to) => {
                    // A damaged footer or summary may point anywhere: beyond the file, or past
                    // what a seek can reach (EINVAL).
                    if let SeekFrom::Start(offset) = to
                        && offset > file_length
                    {
                        return Err(corrupt(format!(
                            "its footer or summary points to byte {offset}, past the end of the \
                             {file_length}-byte file; `anpid recover` salvages the chunks"
                        )));
                    }
                    reader.notify_seeked(file.seek(to).map_err(io_error)?);
                }
            }
        }
        let summary = reader
            .finish()
            .filter(|summary| !summary.chunk_indexes.is_empty() || summary.stats.is_some())
            .ok_or_else(|| {
                corrupt(
                    "it has no summary section with a chunk index; `anpid recover` rebuilds one"
                        .to_owned(),
                )
            })?;
        let topics: HashMap<u16, Topic> = summary
            .channels
            .iter()
            .map(|(&id, channel)| (id, Topic::of(&channel.topic)))
            .collect();
        for (required, name) in [
            (Topic::PlantState, topic::PLANT_STATE),
            (Topic::ControllerCommand, topic::CONTROLLER_COMMAND),
            (Topic::CycleTiming, topic::CYCLE_TIMING),
        ] {
            if !topics.values().any(|&t| t == required) {
                return Err(LogReadError::MissingChannel {
                    path: path.to_owned(),
                    topic: name,
                });
            }
        }
        let mut stream = Self {
            path: path.to_owned(),
            file,
            summary,
            topics,
            config_toml: String::new(),
            config: Config::default(),
            metadata: BTreeMap::new(),
            period_ns: 1,
            file_length,
        };
        let indexes = stream.summary.metadata_indexes.clone();
        for index in &indexes {
            let bytes = stream.read_record(index.offset, index.length)?;
            match scan::parse_record(bytes[0], &bytes[RECORD_PREFIX_BYTES as usize..]) {
                Ok(Record::Metadata(record)) => {
                    stream.metadata.insert(record.name, record.metadata);
                }
                Ok(_) => {
                    return Err(corrupt(format!(
                        "metadata index {} points elsewhere",
                        index.name
                    )));
                }
                Err(e) => return Err(corrupt(format!("metadata record {}: {e}", index.name))),
            }
        }
        stream.config_toml = stream
            .metadata
            .get(metadata::CONFIG)
            .and_then(|record| record.get(metadata::CONFIG_TOML_KEY))
            .cloned()
            .ok_or_else(|| LogReadError::MissingMetadata {
                path: path.to_owned(),
                name: metadata::CONFIG,
            })?;
        let origin = format!("{} (config metadata)", path.display());
        stream.config = Config::from_text(&origin, &stream.config_toml, &[]).map_err(|source| {
            LogReadError::BadConfig {
                path: path.to_owned(),
                source,
            }
        })?;
        stream.period_ns = stream.config.period_ns().max(1);
        Ok(stream)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The `summary` metadata record, absent when the run did not finish normally.
    pub fn run_summary(&self) -> Option<&BTreeMap<String, String>> {
        self.metadata.get(metadata::SUMMARY)
    }

    /// Messages in the log, as its statistics record counts them.
    pub fn messages(&self) -> u64 {
        self.summary.stats.as_ref().map_or(0, |s| s.message_count)
    }

    /// The first and last cycle with any message, from the statistics record.
    pub fn cycle_span(&self) -> Option<CycleRange> {
        let stats = self.summary.stats.as_ref()?;
        (stats.message_count > 0).then(|| CycleRange {
            first: stats.message_start_time / self.period_ns,
            last: stats.message_end_time / self.period_ns,
        })
    }

    /// The last cycle with a state, command or timing record (reads the last chunks only).
    pub fn last_cycle(&mut self) -> Result<Option<u64>, LogReadError> {
        let mut starts: Vec<(u64, u64)> = self
            .summary
            .chunk_indexes
            .iter()
            .map(|c| (c.message_end_time, c.message_start_time))
            .collect();
        starts.sort_unstable_by(|a, b| b.cmp(a));
        // The last chunk may hold only a latency summary: widen until a cycle shows up.
        let mut earliest = u64::MAX;
        for (_, start) in starts {
            earliest = earliest.min(start);
            let mut last = None;
            for group in self.records(CycleRange {
                first: earliest / self.period_ns,
                last: u64::MAX,
            }) {
                let group = group?;
                if group.has_cycle() {
                    last = Some(group.cycle);
                }
            }
            if last.is_some() {
                return Ok(last);
            }
        }
        Ok(None)
    }

    /// Messages logged on `name`, from the statistics record.
    pub fn channel_messages(&self, name: &str) -> u64 {
        let Some(stats) = &self.summary.stats else {
            return 0;
        };
        self.summary
            .channels
            .iter()
            .filter(|(_, channel)| channel.topic == name)
            .filter_map(|(id, _)| stats.channel_message_counts.get(id))
            .sum()
    }

    /// The attachment called `name`, read through the attachment index.
    pub fn attachment(&mut self, name: &str) -> Result<Option<LoggedAttachment>, LogReadError> {
        let Some(index) = self
            .summary
            .attachment_indexes
            .iter()
            .find(|index| index.name == name)
            .cloned()
        else {
            return Ok(None);
        };
        let bytes = self.read_record(index.offset, index.length)?;
        match scan::parse_record(bytes[0], &bytes[RECORD_PREFIX_BYTES as usize..]) {
            Ok(Record::Attachment { header, data, .. }) => Ok(Some(LoggedAttachment {
                name: header.name,
                media_type: header.media_type,
                log_time: header.log_time,
                data: data.into_owned(),
            })),
            _ => Err(LogReadError::Corrupt {
                path: self.path.clone(),
                detail: format!("attachment {name} cannot be read where its index points"),
            }),
        }
    }

    fn read_record(&mut self, offset: u64, length: u64) -> Result<Vec<u8>, LogReadError> {
        let io_error = |source| LogReadError::Io {
            path: self.path.clone(),
            source,
        };
        if length < RECORD_PREFIX_BYTES || length > MAX_UNCOMPRESSED_CHUNK_BYTES.max(1 << 30) {
            return Err(LogReadError::Corrupt {
                path: self.path.clone(),
                detail: format!("a record index claims {length} bytes at offset {offset}"),
            });
        }
        if offset
            .checked_add(length)
            .is_none_or(|end| end > self.file_length)
        {
            return Err(LogReadError::Corrupt {
                path: self.path.clone(),
                detail: format!(
                    "a record index points to {length} bytes at offset {offset}, past the end \
                     of the {}-byte file",
                    self.file_length
                ),
            });
        }
        self.file.seek(SeekFrom::Start(offset)).map_err(io_error)?;
        let mut bytes = vec![0u8; length as usize];
        self.file.read_exact(&mut bytes).map_err(io_error)?;
        Ok(bytes)
    }

    /// The records of the cycles in `range`, in cycle order, reading only the chunks that
    /// hold them.
    pub fn records(&mut self, range: CycleRange) -> Records<'_> {
        let start_ns = range.first.saturating_mul(self.period_ns);
        let end_ns = range.last.saturating_mul(self.period_ns);
        let mut chunks: Vec<ChunkIndex> = self
            .summary
            .chunk_indexes
            .iter()
            .filter(|c| c.message_end_time >= start_ns && c.message_start_time <= end_ns)
            .cloned()
            .collect();
        chunks.sort_by_key(|c| (c.message_start_time, c.chunk_start_offset));
        // Suffix minima of the start times: no chunk from i on holds anything earlier.
        let mut earliest_from = vec![u64::MAX; chunks.len() + 1];
        for i in (0..chunks.len()).rev() {
            earliest_from[i] = earliest_from[i + 1].min(chunks[i].message_start_time);
        }
        Records {
            stream: self,
            range,
            start_ns,
            end_ns,
            chunks,
            earliest_from,
            next_chunk: 0,
            pending: BTreeMap::new(),
            decoders: Decoders::default(),
            compressed: Vec::new(),
            uncompressed: Vec::new(),
            decompressor: None,
            failed: false,
            messages: 0,
        }
    }
}

/// The iterator of [`LogStream::records`].
pub struct Records<'a> {
    stream: &'a mut LogStream,
    range: CycleRange,
    start_ns: u64,
    end_ns: u64,
    chunks: Vec<ChunkIndex>,
    earliest_from: Vec<u64>,
    next_chunk: usize,
    pending: BTreeMap<u64, CycleRecords>,
    decoders: Decoders,
    compressed: Vec<u8>,
    uncompressed: Vec<u8>,
    decompressor: Option<zstd::bulk::Decompressor<'static>>,
    failed: bool,
    /// Messages read so far.
    messages: u64,
}

impl Records<'_> {
    /// Messages handed out so far (inside the range), on every channel.
    pub fn messages(&self) -> u64 {
        self.messages
    }

    fn corrupt(&self, detail: String) -> LogReadError {
        LogReadError::Corrupt {
            path: self.stream.path.clone(),
            detail,
        }
    }

    /// Reads, checks and decodes the next chunk into `pending`.
    fn load_chunk(&mut self) -> Result<(), LogReadError> {
        let index = self.chunks[self.next_chunk].clone();
        self.next_chunk += 1;
        let path = self.stream.path.clone();
        let io_error = |source| LogReadError::Io {
            path: path.clone(),
            source,
        };
        if index.chunk_length > MAX_UNCOMPRESSED_CHUNK_BYTES
            || index.uncompressed_size > MAX_UNCOMPRESSED_CHUNK_BYTES
        {
            return Err(self.corrupt(format!(
                "the chunk at offset {} claims {} bytes",
                index.chunk_start_offset,
                index.chunk_length.max(index.uncompressed_size)
            )));
        }
        if index
            .chunk_start_offset
            .checked_add(index.chunk_length)
            .is_none_or(|end| end > self.stream.file_length)
        {
            return Err(self.corrupt(format!(
                "the chunk index points to {} bytes at offset {}, past the end of the file",
                index.chunk_length, index.chunk_start_offset
            )));
        }
        self.compressed.resize(index.chunk_length as usize, 0);
        self.stream
            .file
            .seek(SeekFrom::Start(index.chunk_start_offset))
            .map_err(io_error)?;
        self.stream
            .file
            .read_exact(&mut self.compressed)
            .map_err(io_error)?;
        let prefix = RECORD_PREFIX_BYTES as usize;
        let record = scan::parse_record(self.compressed[0], &self.compressed[prefix..])
            .map_err(|e| self.corrupt(format!("chunk at {}: {e}", index.chunk_start_offset)))?;
        let Record::Chunk { header, data } = record else {
            return Err(self.corrupt(format!(
                "the chunk index points at a record that is not a chunk (offset {})",
                index.chunk_start_offset
            )));
        };
        let size = header.uncompressed_size as usize;
        match header.compression.as_str() {
            "" => {
                self.uncompressed.clear();
                self.uncompressed.extend_from_slice(&data);
            }
            "zstd" => {
                if self.decompressor.is_none() {
                    self.decompressor = Some(
                        zstd::bulk::Decompressor::new()
                            .map_err(|e| self.corrupt(format!("zstd: {e}")))?,
                    );
                }
                self.uncompressed.clear();
                self.uncompressed.reserve(size);
                let decompressor = self.decompressor.as_mut().expect("created above");
                decompressor
                    .decompress_to_buffer(&data[..], &mut self.uncompressed)
                    .map_err(|e| LogReadError::Corrupt {
                        path: path.clone(),
                        detail: format!(
                            "the chunk at offset {} does not decompress: {e}",
                            index.chunk_start_offset
                        ),
                    })?;
            }
            other => {
                return Err(self.corrupt(format!("unsupported chunk compression `{other}`")));
            }
        }
        if self.uncompressed.len() != size {
            return Err(self.corrupt(format!(
                "the chunk at offset {} holds {} bytes, its header says {size}",
                index.chunk_start_offset,
                self.uncompressed.len()
            )));
        }
        if header.uncompressed_crc != 0
            && crc32fast::hash(&self.uncompressed) != header.uncompressed_crc
        {
            return Err(self.corrupt(format!(
                "the chunk at offset {} fails its CRC",
                index.chunk_start_offset
            )));
        }
        let uncompressed = std::mem::take(&mut self.uncompressed);
        let outcome = self.visit_chunk(&uncompressed);
        self.uncompressed = uncompressed;
        outcome
    }

    fn visit_chunk(&mut self, mut bytes: &[u8]) -> Result<(), LogReadError> {
        let prefix = RECORD_PREFIX_BYTES as usize;
        while !bytes.is_empty() {
            if bytes.len() < prefix {
                return Err(self.corrupt("a chunk ends inside a record header".to_owned()));
            }
            let opcode = bytes[0];
            let length = u64::from_le_bytes(bytes[1..prefix].try_into().expect("8 bytes"));
            let end = usize::try_from(length)
                .ok()
                .and_then(|length| prefix.checked_add(length))
                .filter(|&end| end <= bytes.len())
                .ok_or_else(|| {
                    self.corrupt("a record runs past the end of its chunk".to_owned())
                })?;
            if opcode == mcap::records::op::MESSAGE {
                let record = scan::parse_record(opcode, &bytes[prefix..end])
                    .map_err(|e| self.corrupt(format!("a message record: {e}")))?;
                if let Record::Message { header, data } = record {
                    self.visit_message(&header, &data)?;
                }
            }
            bytes = &bytes[end..];
        }
        Ok(())
    }

    fn visit_message(
        &mut self,
        header: &mcap::records::MessageHeader,
        data: &[u8],
    ) -> Result<(), LogReadError> {
        let log_time = header.log_time;
        if log_time < self.start_ns || log_time > self.end_ns {
            return Ok(());
        }
        let topic = self
            .stream
            .topics
            .get(&header.channel_id)
            .copied()
            .unwrap_or(Topic::Other);
        let index = self.messages;
        self.messages += 1;
        let decoded = self
            .decoders
            .decode(topic, header.publish_time, data)
            .map_err(|source| LogReadError::Decode {
                path: self.stream.path.clone(),
                topic: topic.name(),
                index,
                source,
            })?;
        let period = self.stream.period_ns;
        let group = self
            .pending
            .entry(log_time)
            .or_insert_with(|| CycleRecords {
                cycle: log_time / period,
                log_time_ns: log_time,
                ..CycleRecords::default()
            });
        group.messages += 1;
        match decoded {
            Decoded::State(state) => match group.state {
                None => group.state = Some(state),
                Some(_) => group.duplicate_states += 1,
            },
            Decoded::Command(command) => match group.command {
                None => group.command = Some(command),
                Some(_) => group.duplicate_commands += 1,
            },
            Decoded::Timing(timing) => match group.timing {
                None => group.timing = Some(timing),
                Some(_) => group.duplicate_timing += 1,
            },
            Decoded::Late(late) => group.late_torques.push(late),
            Decoded::Summary(summary) => group.latency_summaries.push(summary),
            Decoded::Snapshot(snapshot) => group.snapshot = Some(snapshot),
            Decoded::Scene => group.scene_messages += 1,
            Decoded::Other => {}
        }
        Ok(())
    }
}

impl Iterator for Records<'_> {
    type Item = Result<CycleRecords, LogReadError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        loop {
            let watermark = self.earliest_from[self.next_chunk];
            if let Some(entry) = self.pending.first_entry()
                && *entry.key() < watermark
            {
                let mut group = entry.remove();
                group.late_torques.sort_by_key(|(_, index)| *index);
                if !self.range.contains(group.cycle) {
                    continue;
                }
                return Some(Ok(group));
            }
            if self.next_chunk >= self.chunks.len() {
                self.failed = true;
                let claimed = self.stream.messages();
                if self.range.is_all()
                    && self.stream.summary.stats.is_some()
                    && claimed != self.messages
                {
                    return Some(Err(self.corrupt(format!(
                        "the statistics record counts {claimed} messages, the chunks hold {}",
                        self.messages
                    ))));
                }
                return None;
            }
            if let Err(error) = self.load_chunk() {
                self.failed = true;
                return Some(Err(error));
            }
        }
    }
}
