//! [`open`]: the one check of a file named as an input (a log, a trace, a configuration, a
//! gate file) before anything reads it. Only a regular file is an input: a FIFO would block
//! the reader until something writes to it (forever, when nothing does), a character device
//! such as `/dev/zero` never ends, a directory holds no bytes, and a `/proc` or `/sys` file
//! claims a size (0, or a page) that is not what it holds, so a reader that seeks to its end
//! fails with "Invalid argument".

use std::fs::File;
use std::os::unix::fs::{FileTypeExt as _, OpenOptionsExt as _};
use std::path::{Path, PathBuf};

use rustix::fs::OFlags;

/// Why a file named as an input cannot be read as one. The messages start with the path, so
/// that a caller can put what the file is for in front ("log /tmp/x is a FIFO …").
#[derive(Debug, thiserror::Error)]
pub enum InputFileError {
    /// It could not be looked up or opened (missing, permission denied, …).
    #[error("cannot open {path}")]
    Open {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} is a directory, not a file")]
    Directory { path: PathBuf },
    #[error("{path} is {kind}, not a regular file")]
    NotRegular { path: PathBuf, kind: &'static str },
    #[error(
        "{path} is not a regular file on disk: it reports a size of 0 bytes yet holds data \
         (a /proc or /sys file?)"
    )]
    Pseudo { path: PathBuf },
}

impl InputFileError {
    pub fn path(&self) -> &Path {
        match self {
            Self::Open { path, .. }
            | Self::Directory { path }
            | Self::NotRegular { path, .. }
            | Self::Pseudo { path } => path,
        }
    }
}

/// What a file that is neither a regular file nor a directory is, in words.
fn kind(file_type: std::fs::FileType) -> &'static str {
    if file_type.is_fifo() {
        "a FIFO (named pipe)"
    } else if file_type.is_char_device() {
        "a character device"
    } else if file_type.is_block_device() {
        "a block device"
    } else if file_type.is_socket() {
        "a socket"
    } else {
        "not a file"
    }
}

/// Checks that `metadata` (of `path`) is a regular file.
fn check_type(path: &Path, metadata: &std::fs::Metadata) -> Result<(), InputFileError> {
    let file_type = metadata.file_type();
    if file_type.is_dir() {
        return Err(InputFileError::Directory {
            path: path.to_owned(),
        });
    }
    if !file_type.is_file() {
        return Err(InputFileError::NotRegular {
            path: path.to_owned(),
            kind: kind(file_type),
        });
    }
    Ok(())
}

/// Opens `path` (symlinks followed) for reading if it is a regular file whose size is what it
/// holds; else says what it is. The type is checked before the file is opened (opening a FIFO
/// blocks, opening a device may act on it), and again on the open file, which is opened
/// non-blocking, so that a file swapped for a FIFO in between cannot block either.
pub fn open(path: &Path) -> Result<File, InputFileError> {
    let open_error = |source| InputFileError::Open {
        path: path.to_owned(),
        source,
    };
    check_type(path, &std::fs::metadata(path).map_err(open_error)?)?;
    // O_NONBLOCK has no effect on a regular file; O_NOCTTY keeps a terminal swapped in from
    // becoming this process's controlling terminal.
    let file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags((OFlags::NONBLOCK | OFlags::NOCTTY).bits() as i32)
        .open(path)
        .map_err(open_error)?;
    let metadata = file.metadata().map_err(open_error)?;
    check_type(path, &metadata)?;
    if metadata.len() == 0 {
        // A file of /proc reports 0 bytes whatever it holds: an empty file reads nothing.
        use std::os::unix::fs::FileExt as _;
        let mut probe = [0u8; 1];
        if !matches!(file.read_at(&mut probe, 0), Ok(0)) {
            return Err(InputFileError::Pseudo {
                path: path.to_owned(),
            });
        }
    }
    Ok(file)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_regular_file_opens_and_the_rest_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("log.mcap");
        std::fs::write(&file, b"data").unwrap();
        assert!(open(&file).is_ok());
        let empty = dir.path().join("empty");
        std::fs::write(&empty, b"").unwrap();
        assert!(
            open(&empty).is_ok(),
            "an empty file is for its reader to name"
        );
        assert!(matches!(
            open(dir.path()),
            Err(InputFileError::Directory { .. })
        ));
        assert!(matches!(
            open(Path::new("/dev/zero")),
            Err(InputFileError::NotRegular {
                kind: "a character device",
                ..
            })
        ));
        assert!(matches!(
            open(Path::new("/proc/self/status")),
            Err(InputFileError::Pseudo { .. })
        ));
        let missing = dir.path().join("missing");
        match open(&missing) {
            Err(InputFileError::Open { source, .. }) => {
                assert_eq!(source.kind(), std::io::ErrorKind::NotFound)
            }
            other => panic!("{other:?}"),
        }
    }
}
