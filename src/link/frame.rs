//! A sample on the link: a fixed header (the run's tag, the sample's sequence number, what it
//! carries) and the message's own bytes, in the very `#[repr(C)]` layout it has in shared
//! memory. Both ends run the same contract (the handshake checks the layout hash), so nothing
//! is re-encoded field by field: one definition of each message, here as on one machine.
//! The run's [`LinkKey`] seals each frame (its last [`SEAL_BYTES`]): a frame forged or altered
//! on the way is never decoded.

use crate::link::auth::{LinkKey, SEAL_BYTES};
use crate::wire::{CommandMsg, HelloMsg, SnapshotMsg, StateMsg};

/// What a frame carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Carried {
    State = 1,
    Command = 2,
    Hello = 3,
    Snapshot = 4,
}

impl Carried {
    fn from_code(code: u32) -> Option<Self> {
        [Self::State, Self::Command, Self::Hello, Self::Snapshot]
            .into_iter()
            .find(|carried| *carried as u32 == code)
    }
}

/// Bytes before the message: run tag, sequence number, [`Carried`] code, message length.
pub const HEADER_BYTES: usize = 24;

/// A message that crosses the link as its bytes.
///
/// # Safety
///
/// The type is `#[repr(C)]`, has no padding (every byte belongs to a field, so all its bytes
/// are initialized) and is valid for every bit pattern (integers, floats and arrays of them
/// only), so reading its bytes and building one from any bytes of its size are both sound.
pub unsafe trait Plain: Copy + 'static {
    const CARRIED: Carried;
}

// SAFETY: StateMsg is #[repr(C)] with u64, u32 and f64 fields only, laid out without padding
// (`tests::the_messages_have_no_padding` checks it against the contract's field list).
unsafe impl Plain for StateMsg {
    const CARRIED: Carried = Carried::State;
}
// SAFETY: as StateMsg: u64, u32 and f64 (arrays) fields only, no padding (checked below).
unsafe impl Plain for CommandMsg {
    const CARRIED: Carried = Carried::Command;
}
// SAFETY: as StateMsg: u64, u32 and u8-array fields only, no padding (checked below).
unsafe impl Plain for HelloMsg {
    const CARRIED: Carried = Carried::Hello;
}
// SAFETY: as StateMsg: u64, u32, u8-array and f64-array fields only, no padding (checked
// below).
unsafe impl Plain for SnapshotMsg {
    const CARRIED: Carried = Carried::Snapshot;
}

/// The header of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    pub run_tag: u64,
    pub sequence: u64,
    pub carried: Carried,
}

/// Why bytes from the link are not a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("a frame of {bytes} bytes, shorter than its {HEADER_BYTES}-byte header")]
    Short { bytes: usize },
    #[error("a frame carrying unknown kind {code}")]
    UnknownKind { code: u32 },
    #[error("a frame carrying {got:?} where {expected:?} was expected")]
    OtherKind { expected: Carried, got: Carried },
    #[error("a frame of {got} message bytes where the message has {expected}")]
    Length { expected: usize, got: usize },
    #[error("a frame of another run (tag {run_tag:016x})")]
    OtherRun { run_tag: u64 },
    #[error("a frame whose seal is not this run's key's (forged or altered on the way)")]
    Forged,
}

/// Bytes of a frame carrying a `T`.
pub const fn frame_bytes<T: Plain>() -> usize {
    HEADER_BYTES + size_of::<T>() + SEAL_BYTES
}

/// `message` as a frame of `key`'s run, numbered `sequence`, sealed, into `out` (cleared
/// first; no allocation once `out` has the room).
pub fn encode<T: Plain>(key: &LinkKey, sequence: u64, message: &T, out: &mut Vec<u8>) {
    let size = size_of::<T>();
    // SAFETY: `T: Plain`: every one of its `size` bytes is initialized (no padding), and the
    // slice borrows `message` for as long as it is read here.
    let bytes = unsafe { std::slice::from_raw_parts((message as *const T).cast::<u8>(), size) };
    out.clear();
    out.extend_from_slice(&key.run_tag().to_le_bytes());
    out.extend_from_slice(&sequence.to_le_bytes());
    out.extend_from_slice(&(T::CARRIED as u32).to_le_bytes());
    out.extend_from_slice(&(size as u32).to_le_bytes());
    out.extend_from_slice(bytes);
    let seal = key.seal(out);
    out.extend_from_slice(&seal);
}

/// The header of `bytes`, whatever it carries.
pub fn header(bytes: &[u8]) -> Result<Header, FrameError> {
    if bytes.len() < HEADER_BYTES {
        return Err(FrameError::Short { bytes: bytes.len() });
    }
    let word = |at: usize| u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap_or([0; 8]));
    let half = |at: usize| u32::from_le_bytes(bytes[at..at + 4].try_into().unwrap_or([0; 4]));
    let code = half(16);
    Ok(Header {
        run_tag: word(0),
        sequence: word(8),
        carried: Carried::from_code(code).ok_or(FrameError::UnknownKind { code })?,
    })
}

/// The frame in `bytes` as a `T`, with its header, if it is one of `key`'s run and its seal
/// is that key's.
pub fn decode<T: Plain>(key: &LinkKey, bytes: &[u8]) -> Result<(Header, T), FrameError> {
    let header = header(bytes)?;
    if header.run_tag != key.run_tag() {
        return Err(FrameError::OtherRun {
            run_tag: header.run_tag,
        });
    }
    if header.carried != T::CARRIED {
        return Err(FrameError::OtherKind {
            expected: T::CARRIED,
            got: header.carried,
        });
    }
    let (sealed, seal) = bytes.split_at(bytes.len().saturating_sub(SEAL_BYTES).max(HEADER_BYTES));
    let body = &sealed[HEADER_BYTES..];
    let length = u32::from_le_bytes(bytes[20..24].try_into().unwrap_or([0; 4])) as usize;
    if body.len() != size_of::<T>() || length != size_of::<T>() {
        return Err(FrameError::Length {
            expected: size_of::<T>(),
            got: body.len(),
        });
    }
    if !key.opens(sealed, seal) {
        return Err(FrameError::Forged);
    }
    // SAFETY: `body` holds exactly size_of::<T>() bytes, read unaligned, and `T: Plain` is
    // valid for every bit pattern.
    let message = unsafe { std::ptr::read_unaligned(body.as_ptr().cast::<T>()) };
    Ok((header, message))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ipc::contract::MessageLayout;

    /// Every byte of the message belongs to one of the contract's fields.
    fn no_padding(layout: &MessageLayout) {
        let mut covered = vec![false; layout.size];
        for field in &layout.fields {
            for byte in &mut covered[field.offset..field.offset + field.size] {
                *byte = true;
            }
        }
        assert!(
            covered.iter().all(|&c| c),
            "{} has padding: {covered:?}",
            layout.rust_name
        );
    }

    #[test]
    fn the_messages_have_no_padding() {
        use crate::ipc::contract;
        for layout in [
            contract::state(),
            contract::command(),
            contract::hello(),
            contract::snapshot(),
        ] {
            no_padding(&layout);
        }
    }

    fn key_of(run_id: &str) -> LinkKey {
        use crate::link::auth::{Challenge, Nonce, Secret};
        let secret = Secret::from_file_bytes(b"0123456789abcdef".to_vec()).unwrap();
        Challenge {
            run_id,
            workstation_nonce: Nonce([1; 32]),
            host_nonce: Nonce([2; 32]),
        }
        .link_key(&secret)
    }

    #[test]
    fn a_message_crosses_bit_for_bit_and_a_wrong_frame_is_named() {
        let mut state = StateMsg {
            cycle: 41,
            t: 0.041,
            q: [0.5, -f64::MIN_POSITIVE],
            ..StateMsg::default()
        };
        state.dq = [f64::NAN, 1e300];
        let key = key_of("run-1");
        let mut frame = Vec::new();
        encode(&key, 9, &state, &mut frame);
        assert_eq!(frame.len(), frame_bytes::<StateMsg>());
        let (head, back) = decode::<StateMsg>(&key, &frame).unwrap();
        assert_eq!((head.run_tag, head.sequence), (key.run_tag(), 9));
        assert_eq!(back.cycle, 41);
        assert_eq!(back.dq[0].to_bits(), state.dq[0].to_bits());
        assert_eq!(back.q, state.q);
        assert_eq!(
            decode::<CommandMsg>(&key, &frame).unwrap_err(),
            FrameError::OtherKind {
                expected: Carried::Command,
                got: Carried::State
            }
        );
        assert_eq!(
            decode::<StateMsg>(&key, &frame[..frame.len() - 1]).unwrap_err(),
            FrameError::Length {
                expected: size_of::<StateMsg>(),
                got: size_of::<StateMsg>() - 1
            }
        );
        assert_eq!(
            decode::<StateMsg>(&key, &frame[..10]).unwrap_err(),
            FrameError::Short { bytes: 10 }
        );
        // Another run's key: its frames are another run's, whatever they carry.
        let other = key_of("run-2");
        assert_eq!(
            decode::<StateMsg>(&other, &frame).unwrap_err(),
            FrameError::OtherRun {
                run_tag: key.run_tag()
            }
        );
        // One bit altered anywhere (the sequence number, the message, the seal): forged.
        for at in [8, HEADER_BYTES + 3, frame.len() - 1] {
            let mut altered = frame.clone();
            altered[at] ^= 1;
            assert_eq!(
                decode::<StateMsg>(&key, &altered).unwrap_err(),
                FrameError::Forged,
                "byte {at}"
            );
        }
        frame[16] = 99;
        assert_eq!(
            header(&frame).unwrap_err(),
            FrameError::UnknownKind { code: 99 }
        );
    }
}
