//! Both ends of a remote run prove they hold the same secret (`--secret-file` on both sides)
//! before any cycle runs, without sending it: a challenge–response over HMAC-SHA256.
//!
//! ```text
//!  workstation                                   controller host
//!   nonce_w (fresh)   ── run id, nonce_w ──►      nonce_h (fresh)
//!                     ◄── nonce_h, proof_h ──     proof_h = HMAC(secret, host ‖ run ‖ nonce_w ‖ nonce_h)
//!   checks proof_h
//!   proof_w = HMAC(secret, workstation ‖ run ‖ nonce_w ‖ nonce_h) ── proof_w ──►  checks proof_w
//! ```
//!
//! Each proof binds both fresh nonces (an old exchange cannot be replayed), the run id (a proof
//! for one run does not open another) and the prover's role (the host's proof sent back is not
//! the workstation's). The workstation checks the host first, so a stray host that does not
//! hold the secret learns nothing it could use and never receives the run. Comparisons are in
//! constant time (`hmac`'s `verify_slice`).
//!
//! Pure: the nonces come in as arguments; [`fresh_nonce`] draws one from the OS.

use hmac::{Hmac, Mac};
use sha2::Sha256;

/// Bytes of a nonce.
pub const NONCE_BYTES: usize = 32;
/// Bytes of a proof (an HMAC-SHA256 tag).
pub const PROOF_BYTES: usize = 32;
/// The shortest secret accepted: 16 bytes (128 bits) of a random file, e.g.
/// `head -c 32 /dev/urandom | base64 > secret`.
pub const MIN_SECRET_BYTES: usize = 16;

/// The proofs' domain: another protocol's HMAC under the same secret never matches one of ours.
const DOMAIN: &[u8] = b"anpid remote controller v1\0";

/// A shared secret. Its `Debug` never shows the bytes.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(Vec<u8>);

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Secret({} bytes)", self.0.len())
    }
}

/// Why a secret's bytes were refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SecretError {
    #[error(
        "holds {bytes} bytes after its final line break, fewer than the {MIN_SECRET_BYTES} a secret needs (e.g. `head -c 32 /dev/urandom | base64 > FILE`)"
    )]
    TooShort { bytes: usize },
}

impl Secret {
    /// The secret in a file's bytes: all of them, less one final line break (`\n` or `\r\n`)
    /// so that an editor's newline does not make two hosts disagree.
    pub fn from_file_bytes(mut bytes: Vec<u8>) -> Result<Self, SecretError> {
        if bytes.ends_with(b"\n") {
            bytes.pop();
            if bytes.ends_with(b"\r") {
                bytes.pop();
            }
        }
        if bytes.len() < MIN_SECRET_BYTES {
            return Err(SecretError::TooShort { bytes: bytes.len() });
        }
        Ok(Self(bytes))
    }
}

/// Why `--secret-file` was refused; the messages start with the path.
#[derive(Debug, thiserror::Error)]
pub enum SecretFileError {
    #[error("the secret file {0}")]
    NotAFile(#[from] crate::config::input_file::InputFileError),
    #[error("cannot read the secret file {path}")]
    Read {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// Like ssh with a private key: a secret others can read is no secret.
    #[error(
        "the secret file {path} can be read or written by other users (mode {mode:03o}): `chmod 600 {path}`",
        path = path.display()
    )]
    OpenToOthers { path: std::path::PathBuf, mode: u32 },
    #[error("the secret file {path} {source}", path = path.display())]
    Content {
        path: std::path::PathBuf,
        #[source]
        source: SecretError,
    },
}

/// Larger than any secret: a file beyond it is the wrong file, not read whole.
const MAX_SECRET_FILE_BYTES: u64 = 64 * 1024;

/// Reads the secret of `path`: a regular file only its owner can read or write, of
/// [`MIN_SECRET_BYTES`] or more.
pub fn read_secret_file(path: &std::path::Path) -> Result<Secret, SecretFileError> {
    use std::io::Read as _;
    use std::os::unix::fs::PermissionsExt as _;
    let read_error = |source| SecretFileError::Read {
        path: path.to_owned(),
        source,
    };
    let file = crate::config::input_file::open(path)?;
    let mode = file.metadata().map_err(read_error)?.permissions().mode() & 0o777;
    if mode & 0o077 != 0 {
        return Err(SecretFileError::OpenToOthers {
            path: path.to_owned(),
            mode,
        });
    }
    let mut bytes = Vec::new();
    file.take(MAX_SECRET_FILE_BYTES)
        .read_to_end(&mut bytes)
        .map_err(read_error)?;
    Secret::from_file_bytes(bytes).map_err(|source| SecretFileError::Content {
        path: path.to_owned(),
        source,
    })
}

/// A fresh random value of one exchange.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Nonce(pub [u8; NONCE_BYTES]);

/// A nonce from the operating system's random source.
pub fn fresh_nonce() -> Result<Nonce, getrandom::Error> {
    let mut bytes = [0; NONCE_BYTES];
    getrandom::fill(&mut bytes)?;
    Ok(Nonce(bytes))
}

/// Which end a proof comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// The workstation that runs the plant and asks for a controller.
    Workstation,
    /// The controller host that serves it.
    Host,
}

impl Role {
    fn tag(self) -> &'static [u8] {
        match self {
            Self::Workstation => b"workstation\0",
            Self::Host => b"host\0",
        }
    }
}

/// One exchange's public inputs, as both ends see them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Challenge<'a> {
    pub run_id: &'a str,
    pub workstation_nonce: Nonce,
    pub host_nonce: Nonce,
}

/// The proof was not made with this secret (or for another run, nonce or role).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the other end does not hold this secret")]
pub struct WrongSecret;

impl Challenge<'_> {
    fn mac(&self, secret: &Secret, role: Role) -> Hmac<Sha256> {
        // An HMAC takes a key of any length: `new_from_slice` cannot fail.
        let mut mac = <Hmac<Sha256> as Mac>::new_from_slice(&secret.0)
            .unwrap_or_else(|_| unreachable!("HMAC accepts keys of every length"));
        mac.update(DOMAIN);
        mac.update(role.tag());
        // Length-prefixed: no two run ids give the same bytes with the nonces after them.
        mac.update(&(self.run_id.len() as u64).to_le_bytes());
        mac.update(self.run_id.as_bytes());
        mac.update(&self.workstation_nonce.0);
        mac.update(&self.host_nonce.0);
        mac
    }

    /// `role`'s proof that it holds `secret`.
    pub fn proof(&self, secret: &Secret, role: Role) -> [u8; PROOF_BYTES] {
        self.mac(secret, role).finalize().into_bytes().into()
    }

    /// Checks `proof` as `role`'s, in constant time.
    pub fn verify(&self, secret: &Secret, role: Role, proof: &[u8]) -> Result<(), WrongSecret> {
        self.mac(secret, role)
            .verify_slice(proof)
            .map_err(|_| WrongSecret)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn secret(text: &str) -> Secret {
        Secret::from_file_bytes(text.as_bytes().to_vec()).unwrap()
    }

    fn challenge(run_id: &str) -> Challenge<'_> {
        Challenge {
            run_id,
            workstation_nonce: Nonce([1; NONCE_BYTES]),
            host_nonce: Nonce([2; NONCE_BYTES]),
        }
    }

    #[test]
    fn the_same_secret_proves_both_ends_and_another_proves_neither() {
        let ours = secret("correct horse battery staple\n");
        let theirs = secret("correct horse battery stapler");
        let c = challenge("run-1");
        for role in [Role::Host, Role::Workstation] {
            assert_eq!(c.verify(&ours, role, &c.proof(&ours, role)), Ok(()));
            assert_eq!(
                c.verify(&ours, role, &c.proof(&theirs, role)),
                Err(WrongSecret)
            );
        }
    }

    #[test]
    fn a_proof_opens_only_its_own_run_nonces_and_role() {
        let s = secret("0123456789abcdef");
        let c = challenge("run-1");
        let host_proof = c.proof(&s, Role::Host);
        // Reflected: the host's proof sent back as the workstation's.
        assert_eq!(
            c.verify(&s, Role::Workstation, &host_proof),
            Err(WrongSecret)
        );
        // Replayed into another run, or with another nonce.
        assert_eq!(
            challenge("run-2").verify(&s, Role::Host, &host_proof),
            Err(WrongSecret)
        );
        let renewed = Challenge {
            host_nonce: Nonce([3; NONCE_BYTES]),
            ..c
        };
        assert_eq!(
            renewed.verify(&s, Role::Host, &host_proof),
            Err(WrongSecret)
        );
        // A run id cannot borrow bytes of the nonce after it.
        let shifted = Challenge {
            run_id: "run-1\u{1}",
            ..c
        };
        assert_ne!(shifted.proof(&s, Role::Host), host_proof);
        // Truncated or empty proofs fail.
        assert_eq!(
            c.verify(&s, Role::Host, &host_proof[..16]),
            Err(WrongSecret)
        );
        assert_eq!(c.verify(&s, Role::Host, &[]), Err(WrongSecret));
    }

    #[test]
    fn a_secret_file_loses_one_final_line_break_and_must_be_long_enough() {
        assert_eq!(secret("0123456789abcdef\r\n"), secret("0123456789abcdef"));
        assert_ne!(secret("0123456789abcdef\n\n"), secret("0123456789abcdef"));
        assert_eq!(
            Secret::from_file_bytes(b"short\n".to_vec()),
            Err(SecretError::TooShort { bytes: 5 })
        );
        assert_eq!(
            format!("{:?}", secret("0123456789abcdef")),
            "Secret(16 bytes)"
        );
    }

    #[test]
    fn a_secret_file_only_its_owner_can_read() {
        use std::os::unix::fs::PermissionsExt as _;
        let dir = std::env::temp_dir().join(format!("anpid-secret-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("secret");
        std::fs::write(&path, "0123456789abcdef0123\n").unwrap();
        let chmod = |mode| std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode));
        chmod(0o600).unwrap();
        assert_eq!(
            read_secret_file(&path).unwrap(),
            secret("0123456789abcdef0123")
        );
        chmod(0o644).unwrap();
        let refused = read_secret_file(&path).unwrap_err().to_string();
        assert_eq!(
            refused,
            format!(
                "the secret file {} can be read or written by other users (mode 644): `chmod 600 {}`",
                path.display(),
                path.display()
            )
        );
        chmod(0o600).unwrap();
        std::fs::write(&path, "short").unwrap();
        assert!(
            read_secret_file(&path)
                .unwrap_err()
                .to_string()
                .contains("holds 5 bytes after its final line break, fewer than the 16")
        );
        assert!(matches!(
            read_secret_file(&dir),
            Err(SecretFileError::NotAFile(_))
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn fresh_nonces_differ() {
        assert_ne!(fresh_nonce().unwrap(), fresh_nonce().unwrap());
    }
}
