//! A controller process the fault tests can SIGKILL mid-request: it connects to the service
//! named by its first argument, submits `requests` (second argument) plan orders of the heavy
//! test config with seeds from `seed` (third argument) on and `particles` particles (fourth
//! argument, default 4), prints `submitted` and then waits for the replies (or to be killed). Exits by itself after 120 s so that a failed test leaks nothing.
use std::io::Write;
use std::time::{Duration, Instant};

use anyhow::Context;
use jm2d_client::Client;
use jm2d_tests::heavy_order;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let name = args
        .get(1)
        .context("usage: jm2d-test-client NAME REQUESTS SEED [PARTICLES]")?;
    let requests: u64 = args.get(2).context("REQUESTS missing")?.parse()?;
    let seed: u64 = args.get(3).context("SEED missing")?.parse()?;
    let particles: usize = match args.get(4) {
        Some(p) => p.parse()?,
        None => 4,
    };
    let mut client = Client::connect(name)?;
    let deadline = Instant::now() + Duration::from_secs(120);
    let tickets = (0..requests)
        .map(|i| client.submit(heavy_order(seed + i, particles), Some(deadline)))
        .collect::<Result<Vec<_>, _>>()?;
    println!("submitted");
    std::io::stdout().flush()?;
    for t in tickets {
        let _ = client.wait(t);
    }
    Ok(())
}
