//! Measures `anpid::log::read_log` throughput: `cargo run --release --example read_log_speed -- LOG`.

use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let path = std::env::args_os()
        .nth(1)
        .ok_or_else(|| anyhow::anyhow!("usage: read_log_speed LOG.mcap"))?;
    let started = Instant::now();
    let log = anpid::log::read_log(std::path::Path::new(&path))?;
    let seconds = started.elapsed().as_secs_f64();
    println!(
        "{} messages in {:.3} s: {:.2} M msg/s",
        log.messages,
        seconds,
        log.messages as f64 / seconds / 1e6
    );
    Ok(())
}
