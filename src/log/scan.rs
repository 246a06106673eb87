//! Streaming record scan shared by the reader and `recover`: bounded memory, CRCs checked.

use std::fs::File;
use std::io::{BufReader, Read};

use mcap::McapError;
use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

/// Read buffer: large enough that a 1 MiB chunk takes few reads.
const READ_BUFFER_BYTES: usize = 1 << 20;

pub(super) enum ScanError<E> {
    Io(std::io::Error),
    Mcap(McapError),
    Visit(E),
}

/// Validates every CRC the format has; `tolerate_truncation` drops the end-magic requirement
/// (for recovery). A chunk is CRC-checked before any of its records is emitted.
pub(super) fn options(tolerate_truncation: bool) -> LinearReaderOptions {
    LinearReaderOptions::default()
        .with_skip_end_magic(tolerate_truncation)
        .with_validate_chunk_crcs(true)
        .with_prevalidate_chunk_crcs(true)
        .with_validate_data_section_crc(true)
        .with_validate_summary_section_crc(true)
}

/// Calls `visit` for every record of the file in file order, chunks opened.
pub(super) fn for_each_record<E>(
    file: File,
    options: LinearReaderOptions,
    mut visit: impl FnMut(Record<'_>) -> Result<(), E>,
) -> Result<(), ScanError<E>> {
    let mut input = BufReader::with_capacity(READ_BUFFER_BYTES, file);
    let mut reader = LinearReader::new_with_options(options);
    while let Some(event) = reader.next_event() {
        match event.map_err(ScanError::Mcap)? {
            LinearReadEvent::ReadRequest(wanted) => {
                let buffer = reader.insert(wanted.max(READ_BUFFER_BYTES / 16));
                let got = input.read(buffer).map_err(ScanError::Io)?;
                reader.notify_read(got);
            }
            LinearReadEvent::Record { data, opcode } => {
                let record = mcap::parse_record(opcode, data).map_err(ScanError::Mcap)?;
                visit(record).map_err(ScanError::Visit)?;
            }
        }
    }
    Ok(())
}

/// How the file starts and ends: used to name the problem before scanning.
pub(super) enum FileShape {
    Empty,
    NotMcap,
    /// Starts with the magic but does not end with it: the writer never finished.
    Unfinished,
    Complete,
}

pub(super) fn shape(file: &mut File) -> std::io::Result<FileShape> {
    use std::io::{Seek, SeekFrom};
    let length = file.metadata()?.len();
    if length == 0 {
        return Ok(FileShape::Empty);
    }
    let magic_length = mcap::MAGIC.len() as u64;
    let mut start = [0u8; 8];
    if length < magic_length {
        return Ok(FileShape::NotMcap);
    }
    file.seek(SeekFrom::Start(0))?;
    file.read_exact(&mut start)?;
    if start[..] != *mcap::MAGIC {
        return Ok(FileShape::NotMcap);
    }
    let mut end = [0u8; 8];
    let shape = if length >= 2 * magic_length {
        file.seek(SeekFrom::End(-(magic_length as i64)))?;
        file.read_exact(&mut end)?;
        if end[..] == *mcap::MAGIC {
            FileShape::Complete
        } else {
            FileShape::Unfinished
        }
    } else {
        FileShape::Unfinished
    };
    file.seek(SeekFrom::Start(0))?;
    Ok(shape)
}
