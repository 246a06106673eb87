//! Record-level pieces shared by the reader and `recover`: a streaming scan with bounded
//! memory and every CRC checked, the file's shape, and the framing facts of MCAP records.

use std::io::{BufReader, Read, Seek, SeekFrom};

use mcap::McapError;
use mcap::records::{Record, op};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

/// Read buffer: large enough that a 1 MiB chunk takes few reads.
const READ_BUFFER_BYTES: usize = 1 << 20;

/// Every record starts with an opcode (u8) and the length of its body (u64).
pub(crate) const RECORD_PREFIX_BYTES: u64 = 9;

/// The largest uncompressed chunk either reader accepts. anpid's chunks hold about 1 MiB; a
/// length field beyond this is taken as damage rather than allocated (the mcap reader zeroes
/// the whole claimed size before it decompresses).
pub(crate) const MAX_UNCOMPRESSED_CHUNK_BYTES: u64 = 64 << 20;

pub(crate) enum ScanError<E> {
    Io(std::io::Error),
    Mcap(McapError),
    Visit(E),
}

/// Validates every CRC the format has; `tolerate_truncation` drops the end-magic requirement.
/// A chunk is CRC-checked before any of its records is emitted. No record or chunk may claim
/// more than the file's length or [`MAX_UNCOMPRESSED_CHUNK_BYTES`], whichever is larger: the
/// library allocates what a length field claims before it finds the field to be garbage.
pub(crate) fn options(tolerate_truncation: bool, file_length: u64) -> LinearReaderOptions {
    let limit = file_length.max(MAX_UNCOMPRESSED_CHUNK_BYTES);
    LinearReaderOptions::default()
        .with_skip_end_magic(tolerate_truncation)
        .with_validate_chunk_crcs(true)
        .with_prevalidate_chunk_crcs(true)
        .with_validate_data_section_crc(true)
        .with_validate_summary_section_crc(true)
        .with_record_length_limit(usize::try_from(limit).unwrap_or(usize::MAX))
}

/// [`mcap::parse_record`], except that an attachment too short for its CRC field is an error
/// rather than a panic (mcap 0.26 slices `body[header..len - 4]` without checking).
pub(crate) fn parse_record(opcode: u8, body: &[u8]) -> Result<Record<'_>, McapError> {
    if opcode == op::ATTACHMENT && !attachment_has_room_for_crc(body) {
        return Err(McapError::UnexpectedEof);
    }
    mcap::parse_record(opcode, body)
}

fn u32_at(bytes: &[u8], at: usize) -> Option<u32> {
    let field = bytes.get(at..at.checked_add(4)?)?;
    Some(u32::from_le_bytes(field.try_into().ok()?))
}

/// Whether an attachment body has its header, data length and CRC fields: log_time u64,
/// create_time u64, name (u32 length + bytes), media_type (u32 length + bytes), data length
/// u64, data, CRC u32.
fn attachment_has_room_for_crc(body: &[u8]) -> bool {
    let name_at = 16;
    let Some(name_length) = u32_at(body, name_at) else {
        return false;
    };
    let media_at = name_at + 4 + name_length as usize;
    let Some(media_length) = u32_at(body, media_at) else {
        return false;
    };
    let header_length = media_at + 4 + media_length as usize + 8;
    body.len() >= header_length + 4
}

/// Calls `visit` for every record of the input in file order, chunks opened.
pub(crate) fn for_each_record<E>(
    input: impl Read,
    options: LinearReaderOptions,
    mut visit: impl FnMut(Record<'_>) -> Result<(), E>,
) -> Result<(), ScanError<E>> {
    let mut input = BufReader::with_capacity(READ_BUFFER_BYTES, input);
    let mut reader = LinearReader::new_with_options(options);
    while let Some(event) = reader.next_event() {
        match event.map_err(ScanError::Mcap)? {
            LinearReadEvent::ReadRequest(wanted) => {
                // The request is what a length field claims: read it piecewise, so that a
                // garbage length costs memory only for the bytes the input really has.
                let buffer = reader.insert(wanted.clamp(READ_BUFFER_BYTES / 16, READ_BUFFER_BYTES));
                let got = input.read(buffer).map_err(ScanError::Io)?;
                reader.notify_read(got);
            }
            LinearReadEvent::Record { data, opcode } => {
                let record = parse_record(opcode, data).map_err(ScanError::Mcap)?;
                visit(record).map_err(ScanError::Visit)?;
            }
        }
    }
    Ok(())
}

/// Whether a file's first 8 bytes are the MCAP magic with one or two bytes changed: an MCAP
/// file whose magic is damaged (`recover` reads past it), not a file of another format.
pub(crate) fn is_damaged_magic(start: &[u8; 8]) -> bool {
    let differing = start
        .iter()
        .zip(mcap::MAGIC)
        .filter(|(found, expected)| found != expected)
        .count();
    (1..=2).contains(&differing)
}

/// How the file starts and ends: used to name the problem before scanning.
pub(crate) enum FileShape {
    Empty,
    NotMcap,
    /// Starts with the MCAP magic damaged ([`is_damaged_magic`]).
    DamagedMagic,
    /// Starts with the magic but does not end with it: the writer never finished.
    Unfinished,
    Complete,
}

/// The input's shape; leaves it positioned at its start.
pub(crate) fn shape(input: &mut (impl Read + Seek)) -> std::io::Result<FileShape> {
    let length = input.seek(SeekFrom::End(0))?;
    if length == 0 {
        return Ok(FileShape::Empty);
    }
    let magic_length = mcap::MAGIC.len() as u64;
    let mut start = [0u8; 8];
    if length < magic_length {
        input.seek(SeekFrom::Start(0))?;
        return Ok(FileShape::NotMcap);
    }
    input.seek(SeekFrom::Start(0))?;
    input.read_exact(&mut start)?;
    if start[..] != *mcap::MAGIC {
        input.seek(SeekFrom::Start(0))?;
        return Ok(if is_damaged_magic(&start) {
            FileShape::DamagedMagic
        } else {
            FileShape::NotMcap
        });
    }
    let mut end = [0u8; 8];
    let shape = if length >= 2 * magic_length {
        input.seek(SeekFrom::End(-(magic_length as i64)))?;
        input.read_exact(&mut end)?;
        if end[..] == *mcap::MAGIC {
            FileShape::Complete
        } else {
            FileShape::Unfinished
        }
    } else {
        FileShape::Unfinished
    };
    input.seek(SeekFrom::Start(0))?;
    Ok(shape)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An attachment body cut two bytes into its CRC field: name "a", media type "b", data
    /// length 0.
    fn attachment_without_room_for_crc() -> Vec<u8> {
        let mut body = Vec::new();
        body.extend_from_slice(&0u64.to_le_bytes());
        body.extend_from_slice(&0u64.to_le_bytes());
        body.extend_from_slice(&1u32.to_le_bytes());
        body.push(b'a');
        body.extend_from_slice(&1u32.to_le_bytes());
        body.push(b'b');
        body.extend_from_slice(&0u64.to_le_bytes());
        body.extend_from_slice(&[0, 0]);
        body
    }

    #[test]
    fn a_short_attachment_is_an_error_not_a_panic() {
        let body = attachment_without_room_for_crc();
        assert!(parse_record(op::ATTACHMENT, &body).is_err());
        // What the guard is for: the library itself panics on this body.
        let library = std::panic::catch_unwind(|| {
            let _ = mcap::parse_record(op::ATTACHMENT, &body);
        });
        assert!(library.is_err(), "mcap no longer panics: the guard may go");
    }

    #[test]
    fn a_whole_attachment_still_parses() {
        let mut body = attachment_without_room_for_crc();
        body.extend_from_slice(&[0, 0]);
        assert!(matches!(
            parse_record(op::ATTACHMENT, &body),
            Ok(Record::Attachment { .. })
        ));
    }
}
