//! The Zenoh session of each end, and the key expressions of a run. Transports: `tcp/`,
//! `quic/` (TLS 1.3, and mutual authentication from a `--zenoh-config` file) and `udp/`; not
//! Zenoh's `tls/` (see [`SessionError::UnsoundTls`]). Isolated by default:
//! multicast scouting and gossip off, one explicit endpoint (`--listen ADDR` on the controller
//! host, `--controller-at ADDR` on the workstation), peer mode. A `--zenoh-config` file (JSON5,
//! Zenoh's own format: TLS with mutual authentication lives there) is read first; the
//! endpoint and the isolation are set on top of it.
//!
//! The loop's samples go out at real-time priority, express (never batched) and blocking on
//! congestion (a torque is never dropped by the sender: the plant's deadline decides what is
//! late).

use std::path::Path;

use zenoh::Wait as _;

/// Which way an end reaches the other.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Endpoint {
    /// The controller host: where it waits for runs.
    Listen(String),
    /// The workstation: where the controller host is.
    Connect(String),
}

/// Why a session could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error(
        "the Zenoh endpoint `{0}` is not PROTOCOL/ADDRESS:PORT (e.g. tcp/10.0.0.2:7447 or quic/target:7447)"
    )]
    Endpoint(String),
    #[error(
        "the Zenoh endpoint `{endpoint}`: protocol `{protocol}` is not one of tcp, quic (TLS, and mutual TLS with --zenoh-config), udp"
    )]
    Protocol { endpoint: String, protocol: String },
    /// Zenoh 1.10's `tls/` link reads and writes one rustls connection from two tasks at once
    /// through an `UnsafeCell` (eclipse-zenoh/zenoh#2557, open): undefined behaviour, seen
    /// here as a lockstep run whose state never reached the host under load. `quic/` gives
    /// the same TLS 1.3 with the same certificates, each direction on its own stream.
    #[error(
        "the Zenoh endpoint `{0}`: the tls/ transport of Zenoh 1.10 is refused, it reads and writes one TLS connection from two threads at once (eclipse-zenoh/zenoh#2557) and lost samples under load; use quic/ with the same certificates"
    )]
    UnsoundTls(String),
    #[error(
        "the Zenoh endpoint `{0}` needs this host's TLS certificate: give --zenoh-config with transport.link.tls.listen_private_key and listen_certificate (docs/remote-controller.md, Mutual TLS)"
    )]
    QuicWithoutCertificate(String),
    #[error("--zenoh-config {path}: {reason}")]
    ConfigFile { path: String, reason: String },
    #[error("the Zenoh configuration refused `{key}`: {reason}")]
    ConfigKey { key: &'static str, reason: String },
    #[error("cannot open the Zenoh session on {endpoint}: {reason}")]
    Open { endpoint: String, reason: String },
}

/// The transports this build carries (Cargo.toml's zenoh features).
const PROTOCOLS: [&str; 3] = ["tcp", "quic", "udp"];

fn check_endpoint(endpoint: &str) -> Result<(), SessionError> {
    let Some((protocol, _)) = endpoint.split_once('/').filter(|(protocol, address)| {
        !protocol.is_empty()
            && address
                .rsplit_once(':')
                .is_some_and(|(host, port)| !host.is_empty() && port.parse::<u16>().is_ok())
    }) else {
        return Err(SessionError::Endpoint(endpoint.to_owned()));
    };
    if protocol == "tls" {
        return Err(SessionError::UnsoundTls(endpoint.to_owned()));
    }
    if !PROTOCOLS.contains(&protocol) {
        return Err(SessionError::Protocol {
            endpoint: endpoint.to_owned(),
            protocol: protocol.to_owned(),
        });
    }
    Ok(())
}

/// The session's configuration: the file's (if any), then isolation and the endpoint.
pub fn config(endpoint: &Endpoint, file: Option<&Path>) -> Result<zenoh::Config, SessionError> {
    let address = match endpoint {
        Endpoint::Listen(address) | Endpoint::Connect(address) => address,
    };
    check_endpoint(address)?;
    let mut config = match file {
        Some(path) => {
            // Missing, a directory, unreadable: said as for every input file, before Zenoh.
            crate::config::input_file::open(path).map_err(|e| SessionError::ConfigFile {
                path: path.display().to_string(),
                reason: crate::model::errors::error_chain_sentence(&e),
            })?;
            zenoh::Config::from_file(path).map_err(|e| SessionError::ConfigFile {
                path: path.display().to_string(),
                reason: zenoh_reason(&e),
            })?
        }
        None => zenoh::Config::default(),
    };
    let endpoints = serde_json::to_string(&[address]).unwrap_or_default();
    let mut set = |key: &'static str, value: &str| {
        config
            .insert_json5(key, value)
            .map_err(|e| SessionError::ConfigKey {
                key,
                reason: zenoh_reason(&e),
            })
    };
    set("mode", "\"peer\"")?;
    set("scouting/multicast/enabled", "false")?;
    set("scouting/gossip/enabled", "false")?;
    match endpoint {
        Endpoint::Listen(_) => {
            set("listen/endpoints", &endpoints)?;
            set("connect/endpoints", "[]")?;
        }
        Endpoint::Connect(_) => {
            set("connect/endpoints", &endpoints)?;
            set("listen/endpoints", "[]")?;
        }
    }
    // Zenoh would refuse a QUIC listener without its key at open, in a sentence of its
    // internals: say what is missing, before anything runs.
    let given = |key: &str| {
        [key.to_owned(), format!("{key}_base64")].iter().any(|key| {
            config
                .get_json(&format!("transport/link/tls/{key}"))
                .is_ok_and(|value| value != "null")
        })
    };
    if let Endpoint::Listen(address) = endpoint
        && address.starts_with("quic/")
        && !(given("listen_private_key") && given("listen_certificate"))
    {
        return Err(SessionError::QuicWithoutCertificate(address.clone()));
    }
    Ok(config)
}

/// A Zenoh error's text without the places in Zenoh's source it names
/// (" at /…/zenoh-config-1.10.2/src/lib.rs:1507."): the user's input is what is wrong.
fn zenoh_reason(error: &impl std::fmt::Display) -> String {
    let text = error.to_string();
    let mut reason = String::with_capacity(text.len());
    let mut rest = text.as_str();
    while let Some(at) = rest.find(" at ") {
        let after = &rest[at + 4..];
        let place = after
            .find(|c: char| c.is_whitespace() || c == ']')
            .unwrap_or(after.len());
        if after[..place].contains(".rs:") {
            reason.push_str(&rest[..at]);
        } else {
            reason.push_str(&rest[..at + 4 + place]);
        }
        rest = &after[place..];
    }
    reason.push_str(rest);
    reason
}

/// Opens the session of `endpoint`.
pub fn open(endpoint: &Endpoint, file: Option<&Path>) -> Result<zenoh::Session, SessionError> {
    let config = config(endpoint, file)?;
    zenoh::open(config).wait().map_err(|e| SessionError::Open {
        endpoint: match endpoint {
            Endpoint::Listen(a) | Endpoint::Connect(a) => a.clone(),
        },
        reason: zenoh_reason(&e),
    })
}

/// Key expressions.
pub mod keys {
    /// The controller host's offer queryable.
    pub const OFFER: &str = "anpid/host/offer";
    /// The controller host's proof queryable.
    pub const PROOF: &str = "anpid/host/proof";
    /// The controller host's clock: each query answered with its receive and answer stamps.
    pub const CLOCK: &str = "anpid/host/clock";

    /// The controller host's echo for `anpid baseline --zenoh`: pings under `PING/<id>`,
    /// each answered under `PONG/<id>`.
    pub const PING: &str = "anpid/host/ping";
    pub const PONG: &str = "anpid/host/pong";

    /// Samples of run `run_tag`: `state`, `command` or `hello`.
    pub fn data(run_tag: u64, what: &str) -> String {
        format!("anpid/run/{run_tag:016x}/{what}")
    }
}

/// A publisher for the loop's samples: real-time priority, never batched, blocking on
/// congestion.
pub fn loop_publisher(
    session: &zenoh::Session,
    key: String,
) -> zenoh::Result<zenoh::pubsub::Publisher<'static>> {
    session
        .declare_publisher(key)
        .priority(zenoh::qos::Priority::RealTime)
        .express(true)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
}

/// A publisher for the controller's snapshots (8 KiB, about once a second): reliable and
/// blocking like the loop's samples, but at data priority, behind them.
pub fn snapshot_publisher(
    session: &zenoh::Session,
    key: String,
) -> zenoh::Result<zenoh::pubsub::Publisher<'static>> {
    session
        .declare_publisher(key)
        .priority(zenoh::qos::Priority::Data)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_zenoh_reason_loses_zenoh_s_source_location_and_keeps_the_rest() {
        assert_eq!(
            zenoh_reason(&"No such file (os error 2) at /r/zenoh-config-1.10.2/src/lib.rs:1507."),
            "No such file (os error 2)"
        );
        assert_eq!(zenoh_reason(&"meet at noon"), "meet at noon");
        assert_eq!(
            zenoh_reason(&"bound to tcp/a:1: [a:1: refused (os error 99) at /r/src/tcp.rs:61.]"),
            "bound to tcp/a:1: [a:1: refused (os error 99)]"
        );
    }

    use super::*;

    #[test]
    fn an_endpoint_must_name_protocol_address_and_port() {
        for good in ["tcp/10.0.0.2:7447", "quic/target:7447", "tcp/[::1]:7447"] {
            assert!(check_endpoint(good).is_ok(), "{good}");
        }
        for bad in [
            "10.0.0.2:7447",
            "tcp/10.0.0.2",
            "tcp/:7447",
            "tcp/h:99999",
            "",
        ] {
            assert_eq!(
                check_endpoint(bad).unwrap_err().to_string(),
                format!(
                    "the Zenoh endpoint `{bad}` is not PROTOCOL/ADDRESS:PORT (e.g. tcp/10.0.0.2:7447 or quic/target:7447)"
                )
            );
        }
        assert_eq!(
            check_endpoint("ws/h:7447").unwrap_err().to_string(),
            "the Zenoh endpoint `ws/h:7447`: protocol `ws` is not one of tcp, quic (TLS, and mutual TLS with --zenoh-config), udp"
        );
    }

    #[test]
    fn zenohs_tls_transport_is_refused_for_quic() {
        let refusal = check_endpoint("tls/10.0.0.2:7447").unwrap_err();
        assert!(matches!(refusal, SessionError::UnsoundTls(_)));
        assert!(
            refusal
                .to_string()
                .contains("(eclipse-zenoh/zenoh#2557) and lost samples under load; use quic/"),
            "{refusal}"
        );
    }

    #[test]
    fn the_session_is_isolated_whatever_the_file_says() {
        let dir = std::env::temp_dir().join(format!("anpid-zenoh-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("z.json5");
        std::fs::write(
            &file,
            r#"{ scouting: { multicast: { enabled: true } }, connect: { endpoints: ["tcp/1.2.3.4:1"] } }"#,
        )
        .unwrap();
        let config = config(&Endpoint::Listen("tcp/127.0.0.1:7447".into()), Some(&file)).unwrap();
        let text = format!("{config}");
        assert!(text.contains("\"tcp/127.0.0.1:7447\""), "{text}");
        assert!(!text.contains("1.2.3.4"), "{text}");
        std::fs::write(&file, "{ not json5").unwrap();
        assert!(config_error(&file).starts_with(&format!("--zenoh-config {}: ", file.display())));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_quic_listener_needs_its_certificate() {
        let listen = Endpoint::Listen("quic/127.0.0.1:7447".into());
        assert_eq!(
            config(&listen, None).unwrap_err().to_string(),
            "the Zenoh endpoint `quic/127.0.0.1:7447` needs this host's TLS certificate: give --zenoh-config with transport.link.tls.listen_private_key and listen_certificate (docs/remote-controller.md, Mutual TLS)"
        );
        let dir = std::env::temp_dir().join(format!("anpid-quic-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("z.json5");
        std::fs::write(
            &file,
            r#"{ transport: { link: { tls: { listen_private_key: "/k.pem", listen_certificate: "/c.pem" } } } }"#,
        )
        .unwrap();
        assert!(config(&listen, Some(&file)).is_ok());
        // A client may verify the host against the system's roots: no file needed to dial.
        assert!(config(&Endpoint::Connect("quic/127.0.0.1:7447".into()), None).is_ok());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    fn config_error(file: &Path) -> String {
        config(&Endpoint::Connect("tcp/127.0.0.1:7447".into()), Some(file))
            .unwrap_err()
            .to_string()
    }
}
