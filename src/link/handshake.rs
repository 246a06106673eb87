//! The first words between a workstation and a controller host, before any cycle (issue 21):
//! the same anpid version and contract layout on both ends, a host free to serve, and both
//! ends holding the same secret ([`super::auth`]). Every refusal is one sentence, and both
//! ends print it: the one that refuses sends it to the other.
//!
//! ```text
//!  workstation                                  controller host
//!   Offer { identity, run id, nonce_w } ──►     busy? another identity? → Refused
//!                                     ◄──      Challenge { identity, host, controller, nonce_h, proof_h }
//!   another identity? proof_h wrong? → Refused
//!   Proof { proof_w }                  ──►     proof_w wrong? → Refused, else serve the run
//! ```
//!
//! Pure: the two sides are state machines over these messages; the transport and the nonces'
//! source are the caller's.

use serde::{Deserialize, Serialize};

use super::auth::{Challenge as Exchange, LinkKey, Nonce, PROOF_BYTES, Role, Secret};

/// What must be equal on both ends: the program and the messages' layout.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Identity {
    /// anpid's version and build (e.g. `0.1.0 (16ccf4a)`).
    pub version: String,
    /// The contract's layout hash ([`crate::ipc::contract`]).
    pub layout_hash: u64,
}

/// Workstation → host: a run asks to be served.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Offer {
    pub identity: Identity,
    pub run_id: String,
    pub nonce: [u8; 32],
    /// The run's resolved configuration (TOML): the workstation decides the run.
    #[serde(default)]
    pub config_toml: String,
}

/// Workstation → host, after the challenge: its proof, or why it will not go on.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct WorkstationAnswer {
    pub run_id: String,
    pub outcome: ProofOrRefusal,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum ProofOrRefusal {
    Proof(Vec<u8>),
    Refused(Refused),
}

/// Host → workstation, last: the run is served, or why not.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum HostVerdict {
    Serving,
    Refused(Refused),
}

/// Host → workstation: the host's side of the proof, and what it will run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct HostChallenge {
    pub identity: Identity,
    /// The host's name (`uname -n`), for the log.
    pub host_name: String,
    /// The foreign controller it serves runs with (its `--controller-cmd`); None: a built-in.
    pub controller_cmd: Option<String>,
    /// The built-in controller it serves runs with (its `--controller KIND`); None: each
    /// run's own `run.controller`.
    #[serde(default)]
    pub controller_kind: Option<String>,
    pub nonce: [u8; 32],
    pub proof: Vec<u8>,
}

/// Either end → the other: why the run will not be served, in one sentence of the sender's.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Refused {
    pub refusal: Refusal,
}

/// The host's answer to an offer.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum HostAnswer {
    Challenge(HostChallenge),
    Refused(Refused),
}

/// Why a run is not served. The wording names both ends' values; `Display` is the sentence
/// both ends print.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, thiserror::Error)]
pub enum Refusal {
    #[error(
        "the controller host runs anpid {host} and the workstation anpid {workstation}: both ends must run the same version"
    )]
    VersionDiffers { workstation: String, host: String },
    #[error(
        "the controller host's message layout (hash {host:016x}) differs from the workstation's ({workstation:016x}): both ends must run the same contract"
    )]
    LayoutDiffers { workstation: u64, host: u64 },
    #[error(
        "the controller host and the workstation hold different secrets (--secret-file): no run is served without the same secret on both ends"
    )]
    SecretsDiffer,
    #[error(
        "the controller host is serving run {serving}: it serves one run at a time, try again when that run ends"
    )]
    Busy { serving: String },
}

fn compare(workstation: &Identity, host: &Identity) -> Result<(), Refusal> {
    if workstation.version != host.version {
        return Err(Refusal::VersionDiffers {
            workstation: workstation.version.clone(),
            host: host.version.clone(),
        });
    }
    if workstation.layout_hash != host.layout_hash {
        return Err(Refusal::LayoutDiffers {
            workstation: workstation.layout_hash,
            host: host.layout_hash,
        });
    }
    Ok(())
}

/// The workstation's end of one run's handshake.
#[derive(Debug)]
pub struct WorkstationSide<'a> {
    pub secret: &'a Secret,
    pub identity: Identity,
    pub run_id: String,
    pub nonce: Nonce,
}

impl WorkstationSide<'_> {
    pub fn offer(&self) -> Offer {
        Offer {
            identity: self.identity.clone(),
            run_id: self.run_id.clone(),
            nonce: self.nonce.0,
            config_toml: String::new(),
        }
    }

    /// The host's answer: the workstation's proof to send (the host proved it holds the
    /// secret), or why the run ends here — to print, and (unless the host refused) to send.
    pub fn on_answer(&self, answer: &HostAnswer) -> Result<[u8; PROOF_BYTES], Refusal> {
        let challenge = match answer {
            HostAnswer::Refused(refused) => return Err(refused.refusal.clone()),
            HostAnswer::Challenge(challenge) => challenge,
        };
        compare(&self.identity, &challenge.identity)?;
        let exchange = self.exchange(Nonce(challenge.nonce));
        exchange
            .verify(self.secret, Role::Host, &challenge.proof)
            .map_err(|_| Refusal::SecretsDiffer)?;
        Ok(exchange.proof(self.secret, Role::Workstation))
    }

    /// The run's key on the link, once the host answered with `host_nonce` and it serves.
    pub fn link_key(&self, host_nonce: Nonce) -> LinkKey {
        self.exchange(host_nonce).link_key(self.secret)
    }

    fn exchange(&self, host_nonce: Nonce) -> Exchange<'_> {
        Exchange {
            run_id: &self.run_id,
            workstation_nonce: self.nonce,
            host_nonce,
        }
    }
}

/// The controller host's end: it answers offers, one run at a time.
#[derive(Debug)]
pub struct HostSide<'a> {
    pub secret: &'a Secret,
    pub identity: Identity,
    pub host_name: String,
    pub controller_cmd: Option<String>,
    pub controller_kind: Option<String>,
}

impl HostSide<'_> {
    /// Answers `offer` with a challenge made of the fresh `nonce`, or refuses it. `serving`:
    /// the run being served, if one is.
    pub fn on_offer(&self, offer: &Offer, nonce: Nonce, serving: Option<&str>) -> HostAnswer {
        if let Some(serving) = serving {
            return refused(Refusal::Busy {
                serving: serving.to_owned(),
            });
        }
        if let Err(refusal) = compare(&offer.identity, &self.identity) {
            return refused(refusal);
        }
        let proof = exchange(offer, nonce)
            .proof(self.secret, Role::Host)
            .to_vec();
        HostAnswer::Challenge(HostChallenge {
            identity: self.identity.clone(),
            host_name: self.host_name.clone(),
            controller_cmd: self.controller_cmd.clone(),
            controller_kind: self.controller_kind.clone(),
            nonce: nonce.0,
            proof,
        })
    }

    /// The workstation's proof for `offer` answered with `nonce`: the run may be served, or
    /// why not (to print and to send).
    pub fn on_proof(&self, offer: &Offer, nonce: Nonce, proof: &[u8]) -> Result<(), Refusal> {
        exchange(offer, nonce)
            .verify(self.secret, Role::Workstation, proof)
            .map_err(|_| Refusal::SecretsDiffer)
    }

    /// The key of run `offer`, served after a challenge with `nonce`.
    pub fn link_key(&self, offer: &Offer, nonce: Nonce) -> LinkKey {
        exchange(offer, nonce).link_key(self.secret)
    }
}

/// What the host keeps between a run's offer and its proof: the last offer it challenged and
/// the nonce it answered with. A query can come twice (a duplicated datagram over UDP, or the
/// workstation asking again when a reply was lost); the same offer then gets the same
/// challenge, and the proof of the run being served gets its verdict again, so that a repeated
/// query never reads as a wrong secret or starts a second run.
#[derive(Debug, Default)]
pub struct HostHandshakes {
    pending: Option<(Offer, Nonce)>,
}

/// What the host does with a proof.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ProofOutcome {
    /// Serve this run, and answer [`HostVerdict::Serving`]; `host_nonce` is the challenge's,
    /// from which [`HostSide::link_key`] derives the run's key.
    Serve { offer: Offer, host_nonce: Nonce },
    /// Answer this verdict; with `announce`, the host also prints the refusal (a repeated
    /// query's refusal is not news).
    Answer {
        verdict: HostVerdict,
        announce: bool,
    },
}

impl HostHandshakes {
    /// The answer to `offer` (None: a repeat of the offer of the run being served, whose
    /// answer went already), with the nonce `fresh` draws for a new offer.
    pub fn offer<E>(
        &mut self,
        side: &HostSide<'_>,
        offer: Offer,
        fresh: impl FnOnce() -> Result<Nonce, E>,
        serving: Option<&str>,
    ) -> Result<Option<HostAnswer>, E> {
        let repeated = self
            .pending
            .as_ref()
            .filter(|(challenged, _)| {
                challenged.run_id == offer.run_id && challenged.nonce == offer.nonce
            })
            .map(|&(_, nonce)| nonce);
        if repeated.is_some() && serving == Some(offer.run_id.as_str()) {
            return Ok(None);
        }
        let nonce = match repeated {
            Some(nonce) => nonce,
            None => fresh()?,
        };
        let answer = side.on_offer(&offer, nonce, serving);
        if matches!(answer, HostAnswer::Challenge(_)) {
            self.pending = Some((offer, nonce));
        }
        Ok(Some(answer))
    }

    /// What to do with the workstation's `answer` to the last challenge (None: unreadable).
    pub fn proof(
        &mut self,
        side: &HostSide<'_>,
        answer: Option<WorkstationAnswer>,
        serving: Option<&str>,
    ) -> ProofOutcome {
        let refused = |refusal: Refusal, announce: bool| ProofOutcome::Answer {
            verdict: HostVerdict::Refused(Refused { refusal }),
            announce,
        };
        let (Some(answer), Some((offer, nonce))) = (answer, &self.pending) else {
            return refused(Refusal::SecretsDiffer, false);
        };
        if answer.run_id != offer.run_id {
            return refused(Refusal::SecretsDiffer, false);
        }
        let proven = |proof: &[u8]| side.on_proof(offer, *nonce, proof);
        if serving == Some(offer.run_id.as_str()) {
            // The proof of the run being served, again.
            return match &answer.outcome {
                ProofOrRefusal::Proof(proof) if proven(proof).is_ok() => ProofOutcome::Answer {
                    verdict: HostVerdict::Serving,
                    announce: false,
                },
                _ => refused(
                    Refusal::Busy {
                        serving: offer.run_id.clone(),
                    },
                    false,
                ),
            };
        }
        match &answer.outcome {
            ProofOrRefusal::Refused(why) => ProofOutcome::Answer {
                verdict: HostVerdict::Refused(why.clone()),
                announce: true,
            },
            ProofOrRefusal::Proof(proof) => match proven(proof) {
                Ok(()) => ProofOutcome::Serve {
                    offer: offer.clone(),
                    host_nonce: *nonce,
                },
                Err(refusal) => refused(refusal, true),
            },
        }
    }

    /// The run served has ended: its proof is spent, and shown again it starts nothing.
    pub fn run_ended(&mut self) {
        self.pending = None;
    }
}

fn exchange(offer: &Offer, host_nonce: Nonce) -> Exchange<'_> {
    Exchange {
        run_id: &offer.run_id,
        workstation_nonce: Nonce(offer.nonce),
        host_nonce,
    }
}

/// This build's identity: its version and git revision, and the layout hashes of the two
/// messages the controller reads and writes, combined.
pub fn own_identity() -> Identity {
    let hello = crate::ipc::contract::own_hello();
    Identity {
        version: format!(
            "{} ({})",
            env!("CARGO_PKG_VERSION"),
            env!("ANPID_GIT_REVISION")
        ),
        layout_hash: hello.state_hash ^ hello.command_hash.rotate_left(1),
    }
}

fn refused(refusal: Refusal) -> HostAnswer {
    HostAnswer::Refused(Refused { refusal })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn secret(text: &str) -> Secret {
        Secret::from_file_bytes(text.as_bytes().to_vec()).unwrap()
    }

    fn identity(version: &str, layout_hash: u64) -> Identity {
        Identity {
            version: version.into(),
            layout_hash,
        }
    }

    fn workstation<'a>(secret: &'a Secret, identity: Identity) -> WorkstationSide<'a> {
        WorkstationSide {
            secret,
            identity,
            run_id: "case2_circle-anpid-1-abc".into(),
            nonce: Nonce([7; 32]),
        }
    }

    fn host<'a>(secret: &'a Secret, identity: Identity) -> HostSide<'a> {
        HostSide {
            secret,
            identity,
            host_name: "target".into(),
            controller_cmd: None,
            controller_kind: None,
        }
    }

    const HOST_NONCE: Nonce = Nonce([9; 32]);

    /// The whole exchange; what each end concluded.
    fn handshake(
        ws: &WorkstationSide<'_>,
        host: &HostSide<'_>,
    ) -> (Result<(), Refusal>, Result<(), Refusal>) {
        let offer = ws.offer();
        // Through the wire format: what crosses is JSON.
        let offer: Offer = serde_json::from_str(&serde_json::to_string(&offer).unwrap()).unwrap();
        let answer = host.on_offer(&offer, HOST_NONCE, None);
        let answer: HostAnswer =
            serde_json::from_str(&serde_json::to_string(&answer).unwrap()).unwrap();
        let proof = match ws.on_answer(&answer) {
            Ok(proof) => proof,
            Err(refusal) => {
                // The host learns it from the workstation's Refused.
                return (Err(refusal.clone()), Err(refusal));
            }
        };
        let at_host = host.on_proof(&offer, HOST_NONCE, &proof);
        (Ok(()), at_host)
    }

    /// Nonces drawn in order 1, 2, 3…, so that a fresh draw shows.
    fn counting_nonces() -> impl FnMut() -> Result<Nonce, std::convert::Infallible> {
        let mut next = 0u8;
        move || {
            next += 1;
            Ok(Nonce([next; 32]))
        }
    }

    fn proof_for(ws: &WorkstationSide<'_>, answer: &HostAnswer) -> WorkstationAnswer {
        WorkstationAnswer {
            run_id: ws.run_id.clone(),
            outcome: ProofOrRefusal::Proof(ws.on_answer(answer).unwrap().to_vec()),
        }
    }

    #[test]
    fn a_repeated_offer_or_proof_is_answered_as_the_first_and_starts_nothing_more() {
        let s = secret("0123456789abcdef");
        let ws = workstation(&s, identity("0.1.0 (a)", 1));
        let host = host(&s, identity("0.1.0 (a)", 1));
        let mut handshakes = HostHandshakes::default();
        let mut nonces = counting_nonces();
        // The offer twice (a duplicated datagram, or asked again): one challenge.
        let first = handshakes
            .offer(&host, ws.offer(), &mut nonces, None)
            .unwrap();
        let again = handshakes
            .offer(&host, ws.offer(), &mut nonces, None)
            .unwrap();
        assert_eq!(first, again);
        let answer = first.unwrap();
        // The workstation answers the one it got first; the proof holds.
        let proof = proof_for(&ws, &answer);
        let served = handshakes.proof(&host, Some(proof.clone()), None);
        assert!(
            matches!(&served, ProofOutcome::Serve { offer, .. } if *offer == ws.offer()),
            "{served:?}"
        );
        // Now serving: the proof again gets Serving again and starts no second run; the offer
        // again gets no answer (its answer went already).
        let run = ws.run_id.as_str();
        assert_eq!(
            handshakes.proof(&host, Some(proof.clone()), Some(run)),
            ProofOutcome::Answer {
                verdict: HostVerdict::Serving,
                announce: false
            }
        );
        assert_eq!(
            handshakes.offer(&host, ws.offer(), &mut nonces, Some(run)),
            Ok(None)
        );
        // Another workstation meanwhile: busy.
        let other = WorkstationSide {
            run_id: "other-run".into(),
            nonce: Nonce([3; 32]),
            ..workstation(&s, identity("0.1.0 (a)", 1))
        };
        let busy = handshakes.offer(&host, other.offer(), &mut nonces, Some(run));
        assert!(
            matches!(
                busy,
                Ok(Some(HostAnswer::Refused(Refused {
                    refusal: Refusal::Busy { .. }
                })))
            ),
            "{busy:?}"
        );
        // Once the run has ended its proof is spent: shown again, it starts nothing.
        handshakes.run_ended();
        assert_eq!(
            handshakes.proof(&host, Some(proof), None),
            ProofOutcome::Answer {
                verdict: HostVerdict::Refused(Refused {
                    refusal: Refusal::SecretsDiffer
                }),
                announce: false
            }
        );
        // A new offer of the same run id with a new nonce is a new challenge.
        let fresh = WorkstationSide {
            nonce: Nonce([8; 32]),
            ..workstation(&s, identity("0.1.0 (a)", 1))
        };
        let answer = handshakes
            .offer(&host, fresh.offer(), &mut nonces, None)
            .unwrap()
            .unwrap();
        assert_ne!(Some(answer.clone()), again);
        let proof = proof_for(&fresh, &answer);
        let ProofOutcome::Serve { offer, host_nonce } = handshakes.proof(&host, Some(proof), None)
        else {
            panic!("the fresh offer's proof is served");
        };
        assert_eq!(offer, fresh.offer());
        // Both ends derive the same key from the exchange served, and not the first one's.
        let HostAnswer::Challenge(challenge) = &answer else {
            panic!("{answer:?}")
        };
        assert_eq!(host_nonce, Nonce(challenge.nonce));
        let (ours, theirs) = (
            fresh.link_key(host_nonce),
            host.link_key(&offer, host_nonce),
        );
        assert_eq!(ours.run_tag(), theirs.run_tag());
        assert!(theirs.opens(b"frame", &ours.seal(b"frame")));
        assert_ne!(ws.link_key(host_nonce).run_tag(), ours.run_tag());
    }

    #[test]
    fn a_wrong_proof_is_refused_and_announced() {
        let s = secret("0123456789abcdef");
        let wrong = secret("not the host's secret");
        let ws = workstation(&wrong, identity("0.1.0 (a)", 1));
        let host = host(&s, identity("0.1.0 (a)", 1));
        let mut handshakes = HostHandshakes::default();
        let answer = handshakes
            .offer(&host, ws.offer(), counting_nonces(), None)
            .unwrap()
            .unwrap();
        // The workstation cannot verify the host's proof with its secret: it refuses.
        assert_eq!(ws.on_answer(&answer), Err(Refusal::SecretsDiffer));
        // A forged proof is refused, and the host says so.
        let forged = WorkstationAnswer {
            run_id: ws.run_id.clone(),
            outcome: ProofOrRefusal::Proof(vec![0; PROOF_BYTES]),
        };
        assert_eq!(
            handshakes.proof(&host, Some(forged), None),
            ProofOutcome::Answer {
                verdict: HostVerdict::Refused(Refused {
                    refusal: Refusal::SecretsDiffer
                }),
                announce: true
            }
        );
    }

    #[test]
    fn the_same_version_layout_and_secret_are_served() {
        let s = secret("0123456789abcdef");
        let (ws, at_host) = handshake(
            &workstation(&s, identity("0.1.0 (a)", 1)),
            &host(&s, identity("0.1.0 (a)", 1)),
        );
        assert_eq!((ws, at_host), (Ok(()), Ok(())));
    }

    #[test]
    fn each_mismatch_is_one_sentence_on_both_ends() {
        let s = secret("0123456789abcdef");
        let other = secret("fedcba9876543210");
        for (ws, host, sentence) in [
            (
                workstation(&s, identity("0.1.0 (a)", 1)),
                host(&s, identity("0.1.0 (b)", 1)),
                "the controller host runs anpid 0.1.0 (b) and the workstation anpid 0.1.0 (a): \
                 both ends must run the same version",
            ),
            (
                workstation(&s, identity("0.1.0 (a)", 1)),
                host(&s, identity("0.1.0 (a)", 2)),
                "the controller host's message layout (hash 0000000000000002) differs from the \
                 workstation's (0000000000000001): both ends must run the same contract",
            ),
            (
                workstation(&s, identity("0.1.0 (a)", 1)),
                host(&other, identity("0.1.0 (a)", 1)),
                "the controller host and the workstation hold different secrets \
                 (--secret-file): no run is served without the same secret on both ends",
            ),
        ] {
            let (at_ws, at_host) = handshake(&ws, &host);
            assert_eq!(at_ws.unwrap_err().to_string(), sentence);
            assert_eq!(at_host.unwrap_err().to_string(), sentence);
        }
    }

    #[test]
    fn a_busy_host_refuses_a_second_run() {
        let s = secret("0123456789abcdef");
        let ws = workstation(&s, identity("0.1.0 (a)", 1));
        let answer =
            host(&s, identity("0.1.0 (a)", 1)).on_offer(&ws.offer(), HOST_NONCE, Some("run-1"));
        assert_eq!(
            ws.on_answer(&answer).unwrap_err().to_string(),
            "the controller host is serving run run-1: it serves one run at a time, try again \
             when that run ends"
        );
    }

    #[test]
    fn a_host_that_only_echoes_cannot_pass_for_one_that_holds_the_secret() {
        let s = secret("0123456789abcdef");
        let ws = workstation(&s, identity("0.1.0 (a)", 1));
        // A stray host answers with a proof it did not make: the workstation's own bytes.
        let forged = HostAnswer::Challenge(HostChallenge {
            identity: identity("0.1.0 (a)", 1),
            host_name: "stray".into(),
            controller_cmd: None,
            controller_kind: None,
            nonce: ws.nonce.0,
            proof: vec![0; PROOF_BYTES],
        });
        assert_eq!(ws.on_answer(&forged), Err(Refusal::SecretsDiffer));
        // And a workstation's proof replayed for a fresh nonce is refused by the host.
        let h = host(&s, identity("0.1.0 (a)", 1));
        let offer = ws.offer();
        let HostAnswer::Challenge(challenge) = h.on_offer(&offer, HOST_NONCE, None) else {
            panic!("refused");
        };
        let proof = ws.on_answer(&HostAnswer::Challenge(challenge)).unwrap();
        assert_eq!(h.on_proof(&offer, HOST_NONCE, &proof), Ok(()));
        assert_eq!(
            h.on_proof(&offer, Nonce([10; 32]), &proof),
            Err(Refusal::SecretsDiffer)
        );
    }
}
