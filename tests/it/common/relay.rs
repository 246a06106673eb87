//! A userspace relay that impairs a link, for the remote-controller tests (issue 21): this
//! kernel has no `tc netem`, so delay, jitter, loss and duplication are injected here. It
//! forwards TCP connections or UDP datagrams from `listen` to `target` and back, holding each
//! chunk or datagram `delay ± jitter` in each direction.
//!
//! - TCP is a stream: chunks keep their order (a chunk is never released before the one read
//!   before it), and nothing is dropped or duplicated (TCP itself would repair it).
//! - UDP: each datagram has its own hold, so datagrams may overtake each other; a datagram is
//!   dropped with probability `drop` and sent twice with probability `duplicate`.
//!
//! The draws are a pure function of (seed, direction, index), so a run's impairments can be
//! reproduced. Every forwarded, dropped and duplicated unit is counted per direction.

use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anpid::model::noise::SplitMix64;

#[derive(Debug, Clone, Copy)]
pub struct Impairment {
    pub delay: Duration,
    pub jitter: Duration,
    /// UDP only: probability that a datagram is not forwarded.
    pub drop: f64,
    /// UDP only: probability that a datagram is forwarded twice.
    pub duplicate: f64,
    /// UDP only: datagrams of each direction left alone before drops and duplicates begin
    /// (Zenoh 1.10's UDP session does not open through duplicated handshake datagrams).
    pub spare_first: u64,
    pub seed: u64,
}

impl Impairment {
    pub fn delay(delay: Duration, jitter: Duration) -> Self {
        Self {
            delay,
            jitter,
            drop: 0.0,
            duplicate: 0.0,
            spare_first: 0,
            seed: 1,
        }
    }

    /// A uniform draw in [0, 1) for unit `index` of stream `stream`.
    fn uniform(&self, stream: u64, index: u64) -> f64 {
        (SplitMix64::draw_at(self.seed ^ stream, index) >> 11) as f64 / (1u64 << 53) as f64
    }

    /// The hold of unit `index` in direction `direction`: delay + jitter · (2u − 1).
    fn hold(&self, direction: u64, index: u64) -> Duration {
        let u = self.uniform(direction * 4, index);
        let offset = self.jitter.as_secs_f64() * (2.0 * u - 1.0);
        Duration::from_secs_f64((self.delay.as_secs_f64() + offset).max(0.0))
    }
}

/// What one direction did.
#[derive(Debug, Default)]
pub struct Counters {
    /// Units sent on (a duplicate counts twice).
    pub forwarded: AtomicU64,
    pub dropped: AtomicU64,
    pub duplicated: AtomicU64,
}

impl Counters {
    pub fn get(&self) -> (u64, u64, u64) {
        (
            self.forwarded.load(Ordering::SeqCst),
            self.dropped.load(Ordering::SeqCst),
            self.duplicated.load(Ordering::SeqCst),
        )
    }
}

pub struct Relay {
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
    /// Client → target, and target → client.
    pub to_target: Arc<Counters>,
    pub to_client: Arc<Counters>,
}

const POLL: Duration = Duration::from_millis(5);

/// A delay line: units go in with their release instant and come out at it, in release
/// order (ties in arrival order).
fn delay_line(
    stop: Arc<AtomicBool>,
    units: mpsc::Receiver<(Instant, Vec<u8>)>,
    mut send: impl FnMut(&[u8]) -> bool + Send + 'static,
    counters: Arc<Counters>,
) -> JoinHandle<()> {
    std::thread::spawn(move || {
        let mut held: BinaryHeap<Reverse<(Instant, u64, Vec<u8>)>> = BinaryHeap::new();
        let mut sequence = 0u64;
        loop {
            let wait = held.peek().map_or(POLL, |Reverse((due, _, _))| {
                due.saturating_duration_since(Instant::now()).min(POLL)
            });
            match units.recv_timeout(wait) {
                Ok((due, bytes)) => {
                    held.push(Reverse((due, sequence, bytes)));
                    sequence += 1;
                }
                Err(mpsc::RecvTimeoutError::Timeout) => {}
                Err(mpsc::RecvTimeoutError::Disconnected) if held.is_empty() => return,
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    std::thread::sleep(wait);
                }
            }
            while held
                .peek()
                .is_some_and(|Reverse((due, _, _))| *due <= Instant::now())
            {
                let Reverse((_, _, bytes)) = held.pop().unwrap();
                if !send(&bytes) {
                    return;
                }
                counters.forwarded.fetch_add(1, Ordering::SeqCst);
            }
            if stop.load(Ordering::SeqCst) {
                return;
            }
        }
    })
}

impl Relay {
    /// Relays every TCP connection made to `listen` to a connection of its own to `target`.
    pub fn tcp(listen: SocketAddr, target: SocketAddr, impairment: Impairment) -> Self {
        let listener = TcpListener::bind(listen).unwrap_or_else(|e| panic!("relay {listen}: {e}"));
        listener.set_nonblocking(true).unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let to_target = Arc::new(Counters::default());
        let to_client = Arc::new(Counters::default());
        let workers = Arc::new(Mutex::new(Vec::new()));
        let accept = {
            let (stop, to_target, to_client, workers) = (
                stop.clone(),
                to_target.clone(),
                to_client.clone(),
                workers.clone(),
            );
            std::thread::spawn(move || {
                while !stop.load(Ordering::SeqCst) {
                    let client = match listener.accept() {
                        Ok((client, _)) => client,
                        Err(_) => {
                            std::thread::sleep(POLL);
                            continue;
                        }
                    };
                    let Ok(upstream) = TcpStream::connect(target) else {
                        continue;
                    };
                    let mut threads = workers.lock().unwrap();
                    for (direction, from, to, counters) in [
                        (0, &client, &upstream, &to_target),
                        (1, &upstream, &client, &to_client),
                    ] {
                        threads.extend(pump_stream(
                            stop.clone(),
                            direction,
                            from.try_clone().unwrap(),
                            to.try_clone().unwrap(),
                            impairment,
                            counters.clone(),
                        ));
                    }
                }
                for thread in workers.lock().unwrap().drain(..) {
                    let _ = thread.join();
                }
            })
        };
        Self {
            stop,
            threads: vec![accept],
            to_target,
            to_client,
        }
    }

    /// Relays UDP datagrams sent to `listen` to `target`, and the target's answers back, as a
    /// NAT does: each client address gets a socket of its own towards the target, so that two
    /// sessions of one workstation (or a session opened again) are two peers to the target, as
    /// on a real network.
    pub fn udp(listen: SocketAddr, target: SocketAddr, impairment: Impairment) -> Self {
        let near = UdpSocket::bind(listen).unwrap_or_else(|e| panic!("relay {listen}: {e}"));
        near.set_read_timeout(Some(POLL)).unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let to_target = Arc::new(Counters::default());
        let to_client = Arc::new(Counters::default());
        // Client i: its address, and its own socket towards the target. A unit on a delay line
        // is the client's index (4 bytes, little-endian) and then the datagram.
        let clients: Arc<Mutex<Vec<(SocketAddr, UdpSocket)>>> = Arc::new(Mutex::new(Vec::new()));
        let split = |unit: &[u8]| -> (usize, Vec<u8>) {
            let index = u32::from_le_bytes(unit[..4].try_into().unwrap()) as usize;
            (index, unit[4..].to_vec())
        };
        let workers: Arc<Mutex<Vec<JoinHandle<()>>>> = Arc::new(Mutex::new(Vec::new()));
        let mut threads = Vec::new();
        // Client → target.
        let (units, line) = mpsc::channel();
        let outgoing = clients.clone();
        threads.push(delay_line(
            stop.clone(),
            line,
            // A datagram the target's socket refuses (nobody listening yet) is lost, like on
            // a network; the line goes on.
            move |unit| {
                let (index, bytes) = split(unit);
                if let Some((_, socket)) = outgoing.lock().unwrap().get(index) {
                    let _ = socket.send(&bytes);
                }
                true
            },
            to_target.clone(),
        ));
        // Target → client.
        let (back_units, back_line) = mpsc::channel::<(Instant, Vec<u8>)>();
        let (back_near, incoming) = (near.try_clone().unwrap(), clients.clone());
        threads.push(delay_line(
            stop.clone(),
            back_line,
            move |unit| {
                let (index, bytes) = split(unit);
                if let Some((to, _)) = incoming.lock().unwrap().get(index) {
                    let _ = back_near.send_to(&bytes, to);
                }
                true
            },
            to_client.clone(),
        ));
        let back_index = Arc::new(AtomicU64::new(0));
        {
            let (stop, counters, back_counters) =
                (stop.clone(), to_target.clone(), to_client.clone());
            let workers = workers.clone();
            threads.push(std::thread::spawn(move || {
                let mut buffer = vec![0u8; 65536];
                let mut index = 0;
                while !stop.load(Ordering::SeqCst) {
                    let Ok((n, from)) = near.recv_from(&mut buffer) else {
                        continue;
                    };
                    let client = {
                        let mut clients = clients.lock().unwrap();
                        match clients.iter().position(|(address, _)| *address == from) {
                            Some(client) => client,
                            None => {
                                let far =
                                    UdpSocket::bind((std::net::Ipv4Addr::UNSPECIFIED, 0)).unwrap();
                                far.connect(target).unwrap();
                                far.set_read_timeout(Some(POLL)).unwrap();
                                let client = clients.len();
                                let reader = far.try_clone().unwrap();
                                clients.push((from, far));
                                let (stop, units, counters, back_index) = (
                                    stop.clone(),
                                    back_units.clone(),
                                    back_counters.clone(),
                                    back_index.clone(),
                                );
                                workers.lock().unwrap().push(std::thread::spawn(move || {
                                    let mut buffer = vec![0u8; 65536];
                                    let tag = (client as u32).to_le_bytes();
                                    while !stop.load(Ordering::SeqCst) {
                                        let Ok(n) = reader.recv(&mut buffer[4..]) else {
                                            continue;
                                        };
                                        buffer[..4].copy_from_slice(&tag);
                                        let index = back_index.fetch_add(1, Ordering::SeqCst);
                                        datagram(
                                            &impairment,
                                            1,
                                            index,
                                            &buffer[..4 + n],
                                            &units,
                                            &counters,
                                        );
                                    }
                                }));
                                client
                            }
                        }
                    };
                    let mut unit = (client as u32).to_le_bytes().to_vec();
                    unit.extend_from_slice(&buffer[..n]);
                    datagram(&impairment, 0, index, &unit, &units, &counters);
                    index += 1;
                }
                for worker in workers.lock().unwrap().drain(..) {
                    let _ = worker.join();
                }
            }));
        }
        Self {
            stop,
            threads,
            to_target,
            to_client,
        }
    }
}

/// Schedules UDP datagram `index` of `direction`: dropped, once, or twice.
fn datagram(
    impairment: &Impairment,
    direction: u64,
    index: u64,
    bytes: &[u8],
    units: &mpsc::Sender<(Instant, Vec<u8>)>,
    counters: &Counters,
) {
    if index >= impairment.spare_first
        && impairment.uniform(direction * 4 + 1, index) < impairment.drop
    {
        counters.dropped.fetch_add(1, Ordering::SeqCst);
        return;
    }
    let now = Instant::now();
    let _ = units.send((now + impairment.hold(direction, index), bytes.to_vec()));
    if index >= impairment.spare_first
        && impairment.uniform(direction * 4 + 2, index) < impairment.duplicate
    {
        counters.duplicated.fetch_add(1, Ordering::SeqCst);
        let again = now + impairment.hold(direction, index + (1 << 40));
        let _ = units.send((again, bytes.to_vec()));
    }
}

/// One direction of a TCP connection: read chunks, hold each (never released before the one
/// read before it), write them on.
fn pump_stream(
    stop: Arc<AtomicBool>,
    direction: u64,
    mut from: TcpStream,
    mut to: TcpStream,
    impairment: Impairment,
    counters: Arc<Counters>,
) -> [JoinHandle<()>; 2] {
    from.set_read_timeout(Some(POLL)).unwrap();
    let (units, line) = mpsc::channel::<(Instant, Vec<u8>)>();
    let writer = delay_line(
        stop.clone(),
        line,
        move |bytes| to.write_all(bytes).is_ok(),
        counters,
    );
    let reader = std::thread::spawn(move || {
        let mut buffer = vec![0u8; 65536];
        let mut index = 0;
        let mut last_release = Instant::now();
        while !stop.load(Ordering::SeqCst) {
            match from.read(&mut buffer) {
                Ok(0) => return,
                Ok(n) => {
                    let release =
                        (Instant::now() + impairment.hold(direction, index)).max(last_release);
                    last_release = release;
                    index += 1;
                    if units.send((release, buffer[..n].to_vec())).is_err() {
                        return;
                    }
                }
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) => {}
                Err(_) => return,
            }
        }
    });
    [reader, writer]
}

impl Drop for Relay {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        for thread in self.threads.drain(..) {
            let _ = thread.join();
        }
    }
}
