//! A controller process the fault tests can SIGKILL mid-request: it connects to the service
//! named by its first argument, submits `requests` (second argument) plan orders of the heavy
//! test config with seeds from `seed` (third argument) on and `particles` particles (fourth
//! argument, default 4), prints `submitted` and then waits for the replies (or to be killed).
//! Exits by itself after 120 s so that a failed test leaks nothing. With a fifth argument
//! `strict` a failed wait is an error and it prints `done` once every plan arrived.
//!
//! `jm2d-test-client --spawn-service NAME SERVICE_BIN EVALUATOR_BIN` instead starts the service
//! `NAME` tied to this process (as `jm2d-sim --via-service` does), prints `ready` and waits to
//! be killed.
use std::io::Write;
use std::time::{Duration, Instant};

use anyhow::Context;
use jm2d_client::{Client, ServiceProcess};
use jm2d_tests::heavy_order;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("--spawn-service") {
        return spawn_service(&args[2..]);
    }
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
    // A fifth argument `strict`: every reply must arrive (else exit with the error), then
    // print `done`.
    let strict = args.get(5).map(String::as_str) == Some("strict");
    for t in tickets {
        let r = client.wait(t);
        if strict {
            r?;
        }
    }
    if strict {
        println!("done");
    }
    Ok(())
}

fn spawn_service(args: &[String]) -> anyhow::Result<()> {
    let [name, service, evaluator] = args else {
        anyhow::bail!("usage: jm2d-test-client --spawn-service NAME SERVICE_BIN EVALUATOR_BIN");
    };
    let cfg = jm2d_tests::test_config(name, evaluator, 1, 1);
    let _service = ServiceProcess::spawn_tied_to_parent(
        std::path::Path::new(service),
        &cfg,
        Duration::from_secs(60),
        &[("JM2D_LOG", "warn,iceoryx2_bb_loggers=error")],
    )?;
    println!("ready");
    std::io::stdout().flush()?;
    std::thread::sleep(Duration::from_secs(120));
    Ok(())
}
