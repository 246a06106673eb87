//! The test support for the remote-controller tests (issue 21), checked on its own: two
//! network namespaces joined only through the userspace relay, which delays TCP without
//! reordering it and drops and duplicates UDP datagrams exactly as it counts. Real
//! namespaces, veth pairs and sockets; counts only, never a duration.

use crate::common::net::NamespacePair;
use crate::common::relay::{Impairment, Relay};

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::time::Duration;

const PORT: u16 = 7447;
const MESSAGES: u32 = 500;

fn namespaces() -> NamespacePair {
    NamespacePair::create().unwrap_or_else(|e| {
        panic!(
            "network namespaces are needed for the remote-controller tests (root, iproute2): {e}"
        )
    })
}

#[test]
fn tcp_through_the_relay_arrives_whole_and_in_order_and_is_the_only_path() {
    let pair = namespaces();
    let host: SocketAddr = (pair.host_ip(), PORT).into();
    let relay_addr: SocketAddr = (pair.relay_ip_for_workstation(), PORT).into();
    // An echo server in the host's namespace.
    let listener = NamespacePair::inside(&pair.host, move || TcpListener::bind(host).unwrap())
        .join()
        .unwrap();
    let echo = std::thread::spawn(move || {
        let (mut stream, _) = listener.accept().unwrap();
        let mut buffer = [0u8; 4096];
        loop {
            match stream.read(&mut buffer) {
                Ok(0) | Err(_) => return,
                Ok(n) => stream.write_all(&buffer[..n]).unwrap(),
            }
        }
    });
    let relay = Relay::tcp(
        relay_addr,
        host,
        Impairment::delay(Duration::from_millis(2), Duration::from_micros(500)),
    );
    let before = NamespacePair::received_packets(&pair.workstation_link);
    let (direct, echoed) = NamespacePair::inside(&pair.workstation, move || {
        // The host is out of reach but through the relay.
        let direct = TcpStream::connect_timeout(&host, Duration::from_secs(2)).map(|_| ());
        let mut stream = TcpStream::connect(relay_addr).unwrap();
        let mut sent = Vec::new();
        for i in 0..MESSAGES {
            let message = format!("message {i:06}\n");
            stream.write_all(message.as_bytes()).unwrap();
            sent.extend_from_slice(message.as_bytes());
        }
        let mut echoed = vec![0u8; sent.len()];
        stream.read_exact(&mut echoed).unwrap();
        (direct, echoed == sent)
    })
    .join()
    .unwrap();
    assert!(
        direct.is_err(),
        "the workstation reached the host without the relay"
    );
    assert!(echoed, "the echo differs from what was sent");
    // Both directions went through the relay, over the veth pair.
    let (forwarded, dropped, duplicated) = relay.to_target.get();
    assert!(forwarded > 0 && dropped == 0 && duplicated == 0);
    assert!(relay.to_client.get().0 > 0);
    assert!(NamespacePair::received_packets(&pair.workstation_link) > before);
    drop(relay);
    echo.join().unwrap();
}

#[test]
fn udp_through_the_relay_loses_and_duplicates_exactly_what_it_counts() {
    let pair = namespaces();
    let host: SocketAddr = (pair.host_ip(), PORT).into();
    let relay_addr: SocketAddr = (pair.relay_ip_for_workstation(), PORT).into();
    let receiver = NamespacePair::inside(&pair.host, move || UdpSocket::bind(host).unwrap())
        .join()
        .unwrap();
    receiver
        .set_read_timeout(Some(Duration::from_millis(500)))
        .unwrap();
    let relay = Relay::udp(
        relay_addr,
        host,
        Impairment {
            drop: 0.05,
            duplicate: 0.05,
            ..Impairment::delay(Duration::from_millis(2), Duration::from_micros(500))
        },
    );
    // Received as they come (a socket buffer left to fill would drop on its own), until the
    // line has been quiet for half a second.
    let receiving = std::thread::spawn(move || {
        let mut seen = vec![0u32; MESSAGES as usize];
        let mut buffer = [0u8; 16];
        while let Ok(n) = receiver.recv(&mut buffer) {
            assert_eq!(n, 4);
            seen[u32::from_le_bytes(buffer[..4].try_into().unwrap()) as usize] += 1;
        }
        seen
    });
    let workstation = pair.workstation_ip();
    NamespacePair::inside(&pair.workstation, move || {
        let socket = UdpSocket::bind((workstation, 0)).unwrap();
        for i in 0..MESSAGES {
            socket.send_to(&i.to_le_bytes(), relay_addr).unwrap();
            // Paced, so that no socket buffer on the way overflows: a loss must be the relay's.
            std::thread::sleep(Duration::from_micros(200));
        }
    })
    .join()
    .unwrap();
    let seen = receiving.join().unwrap();
    let (forwarded, dropped, duplicated) = relay.to_target.get();
    let lost = seen.iter().filter(|&&c| c == 0).count() as u64;
    let twice = seen.iter().filter(|&&c| c == 2).count() as u64;
    assert!(seen.iter().all(|&c| c <= 2), "{seen:?}");
    assert_eq!(
        seen.iter().map(|&c| u64::from(c)).sum::<u64>(),
        forwarded,
        "every datagram forwarded arrived"
    );
    // A dropped datagram is never duplicated: the drop is decided first.
    assert_eq!((lost, twice), (dropped, duplicated));
    assert_eq!(forwarded, u64::from(MESSAGES) - dropped + duplicated);
    assert!(
        dropped > 0 && duplicated > 0,
        "{dropped} dropped, {duplicated} duplicated"
    );
}
