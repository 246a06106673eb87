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
//! Once both have proved it, each derives the run's [`LinkKey`] from the secret and the same
//! exchange: the key names the run on the link ([`LinkKey::run_tag`], so a party without the
//! secret cannot even name the run's keys) and seals every sample ([`LinkKey::seal`]), so a
//! sample forged or altered on the way is refused and counted, with TLS or without.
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

impl Nonce {
    /// The nonce as 64 lower-case hex digits (as the run's record holds it).
    pub fn to_hex(&self) -> String {
        self.0.iter().map(|b| format!("{b:02x}")).collect()
    }

    /// The nonce of [`Self::to_hex`]'s text; None unless it is exactly that.
    pub fn from_hex(text: &str) -> Option<Self> {
        let bytes = text.as_bytes();
        // `from_str_radix` alone would take a sign too.
        if bytes.len() != 2 * NONCE_BYTES || !bytes.iter().all(u8::is_ascii_hexdigit) {
            return None;
        }
        let mut nonce = [0; NONCE_BYTES];
        for (byte, pair) in nonce.iter_mut().zip(bytes.chunks_exact(2)) {
            *byte = u8::from_str_radix(std::str::from_utf8(pair).ok()?, 16).ok()?;
        }
        Some(Self(nonce))
    }
}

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
    /// `purpose`: a role's tag, or the link key's (which no role's proof can equal).
    fn mac(&self, secret: &Secret, purpose: &[u8]) -> Hmac<Sha256> {
        // An HMAC takes a key of any length: `new_from_slice` cannot fail.
        let mut mac = <Hmac<Sha256> as Mac>::new_from_slice(&secret.0)
            .unwrap_or_else(|_| unreachable!("HMAC accepts keys of every length"));
        mac.update(DOMAIN);
        mac.update(purpose);
        // Length-prefixed: no two run ids give the same bytes with the nonces after them.
        mac.update(&(self.run_id.len() as u64).to_le_bytes());
        mac.update(self.run_id.as_bytes());
        mac.update(&self.workstation_nonce.0);
        mac.update(&self.host_nonce.0);
        mac
    }

    /// `role`'s proof that it holds `secret`.
    pub fn proof(&self, secret: &Secret, role: Role) -> [u8; PROOF_BYTES] {
        self.mac(secret, role.tag()).finalize().into_bytes().into()
    }

    /// Checks `proof` as `role`'s, in constant time.
    pub fn verify(&self, secret: &Secret, role: Role, proof: &[u8]) -> Result<(), WrongSecret> {
        self.mac(secret, role.tag())
            .verify_slice(proof)
            .map_err(|_| WrongSecret)
    }

    /// The run's key on the link, which both ends derive once the proofs are checked.
    pub fn link_key(&self, secret: &Secret) -> LinkKey {
        LinkKey::new(
            self.mac(secret, b"link key\0")
                .finalize()
                .into_bytes()
                .into(),
        )
    }
}

/// Bytes of a sample's seal (an HMAC-SHA256 tag truncated to 128 bits, as RFC 2104 allows).
pub const SEAL_BYTES: usize = 16;

/// The key of one run's samples on the link (or of one `baseline --zenoh` echo), derived from
/// the secret; its `Debug` never shows the key.
#[derive(Clone)]
pub struct LinkKey {
    run_tag: u64,
    /// HMAC keyed with the link key, the samples' purpose already fed: each seal clones it.
    samples: Hmac<Sha256>,
}

impl std::fmt::Debug for LinkKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "LinkKey(run tag {:016x})", self.run_tag)
    }
}

impl LinkKey {
    fn new(key: [u8; 32]) -> Self {
        let keyed = |purpose: &[u8]| {
            let mut mac = <Hmac<Sha256> as Mac>::new_from_slice(&key)
                .unwrap_or_else(|_| unreachable!("HMAC accepts keys of every length"));
            mac.update(purpose);
            mac
        };
        let tag: [u8; 32] = keyed(b"run tag\0").finalize().into_bytes().into();
        Self {
            run_tag: u64::from_le_bytes(tag[..8].try_into().unwrap_or([0; 8])),
            samples: keyed(b"sample\0"),
        }
    }

    /// The key of the echo `anpid baseline --zenoh` pings under `id`: the echo answers only
    /// pings sealed with the host's secret.
    pub fn for_pings(secret: &Secret, id: &str) -> Self {
        Challenge {
            run_id: id,
            workstation_nonce: Nonce([0; NONCE_BYTES]),
            host_nonce: Nonce([0; NONCE_BYTES]),
        }
        .link_key(secret)
    }

    /// The run's name on the link (its Zenoh keys and every sample's header): unguessable
    /// without the secret, and another run's samples carry another.
    pub fn run_tag(&self) -> u64 {
        self.run_tag
    }

    /// The seal of a sample's `bytes`.
    pub fn seal(&self, bytes: &[u8]) -> [u8; SEAL_BYTES] {
        let mut mac = self.samples.clone();
        mac.update(bytes);
        let tag: [u8; 32] = mac.finalize().into_bytes().into();
        tag[..SEAL_BYTES].try_into().unwrap_or([0; SEAL_BYTES])
    }

    /// Whether `seal` is the seal of `bytes`, in constant time.
    pub fn opens(&self, bytes: &[u8], seal: &[u8]) -> bool {
        let mut mac = self.samples.clone();
        mac.update(bytes);
        seal.len() == SEAL_BYTES && mac.verify_truncated_left(seal).is_ok()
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

    #[test]
    fn both_ends_derive_one_link_key_that_seals_only_its_own_bytes() {
        let s = secret("0123456789abcdef");
        let c = challenge("run-1");
        let (ours, again) = (c.link_key(&s), c.link_key(&s));
        assert_eq!(ours.run_tag(), again.run_tag());
        let seal = ours.seal(b"a state");
        assert!(again.opens(b"a state", &seal));
        assert!(!again.opens(b"a statf", &seal), "altered bytes");
        assert!(!again.opens(b"a state", &seal[..8]), "a short seal");
        // Another secret, another run or other nonces: another key and another name.
        let others = [
            c.link_key(&secret("0123456789abcdeF")),
            challenge("run-2").link_key(&s),
            Challenge {
                host_nonce: Nonce([3; NONCE_BYTES]),
                ..c
            }
            .link_key(&s),
            LinkKey::for_pings(&s, "run-1"),
        ];
        for other in &others {
            assert_ne!(other.run_tag(), ours.run_tag());
            assert!(!other.opens(b"a state", &seal));
        }
        // The key is no role's proof, and the tag shows nothing of the secret.
        assert_ne!(&c.proof(&s, Role::Host)[..8], &ours.run_tag().to_le_bytes());
        assert!(!format!("{ours:?}").contains("0123"));
    }

    #[test]
    fn a_nonce_crosses_as_hex_and_nothing_else_reads_as_one() {
        let nonce = Nonce(std::array::from_fn(|i| i as u8 * 7));
        assert_eq!(Nonce::from_hex(&nonce.to_hex()), Some(nonce));
        assert_eq!(Nonce::from_hex(&nonce.to_hex()[2..]), None);
        assert_eq!(Nonce::from_hex(&"zz".repeat(NONCE_BYTES)), None);
        assert_eq!(Nonce::from_hex(&"+f".repeat(NONCE_BYTES)), None);
    }
}
