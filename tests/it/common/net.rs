//! Two network namespaces for the remote-controller tests (issue 21), joined only through the
//! test's own namespace, where a userspace [`super::relay`] stands in for the network:
//!
//! ```text
//!  workstation ns            test's ns (relay)            host ns
//!  10.201.S.2 ──veth── 10.201.S.1      10.202.S.1 ──veth── 10.202.S.2
//! ```
//!
//! Neither side has a route to the other's subnet and the test's namespace does not forward
//! (`net.ipv4.ip_forward` is left alone: forwarding is off by default), so the relay is the
//! only path. `S` is chosen per pair so that two test processes never collide; names carry
//! the process id. Needs root and `ip` (iproute2). Dropping the pair deletes both namespaces
//! and with them the veth pairs.

use std::net::Ipv4Addr;
use std::process::Command;
use std::sync::atomic::{AtomicU32, Ordering};

static PAIRS: AtomicU32 = AtomicU32::new(0);

pub struct NamespacePair {
    pub workstation: String,
    pub host: String,
    /// The veth ends in the test's namespace, towards the workstation and towards the host.
    pub workstation_link: String,
    pub host_link: String,
    pub subnet: u8,
}

fn ip(args: &[&str]) -> Result<(), String> {
    let output = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("`ip` (iproute2) cannot run: {e}"))?;
    if output.status.success() {
        Ok(())
    } else {
        Err(format!(
            "`ip {}`: {}",
            args.join(" "),
            String::from_utf8_lossy(&output.stderr).trim()
        ))
    }
}

impl NamespacePair {
    /// Creates the pair; a subnet already taken (another test's) is skipped.
    pub fn create() -> Result<Self, String> {
        let mut last_error = String::new();
        for _ in 0..8 {
            let n = PAIRS.fetch_add(1, Ordering::Relaxed);
            let id = format!("{}{n}", std::process::id() % 100_000);
            let subnet = ((std::process::id() % 50) * 5 + n % 5) as u8 + 1;
            let pair = Self {
                workstation: format!("anpid-ws-{id}"),
                host: format!("anpid-host-{id}"),
                workstation_link: format!("anw{id}"),
                host_link: format!("anh{id}"),
                subnet,
            };
            match pair.build() {
                Ok(()) => return Ok(pair),
                Err(error) => last_error = error,
            }
        }
        Err(last_error)
    }

    fn build(&self) -> Result<(), String> {
        let s = self.subnet;
        // Linux lets two interfaces hold the same address: look for another pair's first.
        let taken = Command::new("ip")
            .args([
                "-4",
                "-o",
                "addr",
                "show",
                "to",
                &format!("10.201.{s}.0/24"),
            ])
            .output()
            .map_err(|e| format!("`ip` (iproute2) cannot run: {e}"))?;
        if !taken.stdout.is_empty() {
            return Err(format!("subnet 10.201.{s}.0/24 is taken"));
        }
        for (ns, link, net) in [
            (&self.workstation, &self.workstation_link, 201),
            (&self.host, &self.host_link, 202),
        ] {
            let inner = format!("{link}i");
            ip(&["netns", "add", ns])?;
            ip(&["-n", ns, "link", "set", "lo", "up"])?;
            ip(&[
                "link", "add", link, "type", "veth", "peer", "name", &inner, "netns", ns,
            ])?;
            ip(&["addr", "add", &format!("10.{net}.{s}.1/24"), "dev", link])?;
            ip(&["link", "set", link, "up"])?;
            ip(&[
                "-n",
                ns,
                "addr",
                "add",
                &format!("10.{net}.{s}.2/24"),
                "dev",
                &inner,
            ])?;
            ip(&["-n", ns, "link", "set", &inner, "up"])?;
        }
        Ok(())
    }

    /// The workstation's address, and the relay's on its side.
    pub fn workstation_ip(&self) -> Ipv4Addr {
        Ipv4Addr::new(10, 201, self.subnet, 2)
    }
    pub fn relay_ip_for_workstation(&self) -> Ipv4Addr {
        Ipv4Addr::new(10, 201, self.subnet, 1)
    }
    /// The host's address.
    pub fn host_ip(&self) -> Ipv4Addr {
        Ipv4Addr::new(10, 202, self.subnet, 2)
    }

    /// Runs `f` on a thread inside namespace `ns`: sockets it creates stay in that namespace.
    pub fn inside<T: Send + 'static>(
        ns: &str,
        f: impl FnOnce() -> T + Send + 'static,
    ) -> std::thread::JoinHandle<T> {
        let path = format!("/run/netns/{ns}");
        std::thread::spawn(move || {
            let file = std::fs::File::open(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
            rustix::thread::move_into_link_name_space(
                std::os::fd::AsFd::as_fd(&file),
                Some(rustix::thread::LinkNameSpaceType::Network),
            )
            .unwrap_or_else(|e| panic!("setns {path}: {e}"));
            f()
        })
    }

    /// Packets the veth end `link` of the test's namespace has received.
    pub fn received_packets(link: &str) -> u64 {
        let path = format!("/sys/class/net/{link}/statistics/rx_packets");
        std::fs::read_to_string(&path)
            .unwrap_or_else(|e| panic!("{path}: {e}"))
            .trim()
            .parse()
            .unwrap()
    }
}

impl Drop for NamespacePair {
    fn drop(&mut self) {
        for ns in [&self.workstation, &self.host] {
            let _ = ip(&["netns", "del", ns]);
        }
    }
}
