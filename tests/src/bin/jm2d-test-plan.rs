//! The Rust client's plan for a request, printed bit for bit: what the Python package's tests
//! compare `jm2d.Client.plan` with. Reads one JSON order from stdin,
//! `{"service": NAME, "seed": S, "particles": B, "cond": [...], "k_dim": K,
//!   "context_hex": HEX, "config": {...} | null, "timeout_s": T}`,
//! asks service NAME through `jm2d_client::Client::plan`, and prints one JSON line with the plan's
//! arrays as raw bits (`x_bits`/`k_bits`: f32 bits, `log_weight_bits`: f64 bits) and its repair
//! kinds; a client error is printed as `{"error": MESSAGE}` (exit status 1).
use std::io::Read;
use std::time::{Duration, Instant};

use anyhow::Context;
use jm2d_client::{Client, PlanOrder};
use jm2d_shared::{Jm2dConfig, PlanRequest};
use serde::Deserialize;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Order {
    service: String,
    seed: u64,
    particles: usize,
    #[serde(default)]
    cond: Vec<f32>,
    k_dim: usize,
    context_hex: String,
    config: Option<Jm2dConfig>,
    timeout_s: f64,
}

fn unhex(s: &str) -> anyhow::Result<Vec<u8>> {
    let pairs = s.as_bytes().chunks_exact(2);
    anyhow::ensure!(pairs.remainder().is_empty(), "odd hex length");
    pairs
        .map(|p| {
            let digits = std::str::from_utf8(p).context("bad hex")?;
            u8::from_str_radix(digits, 16).context("bad hex")
        })
        .collect()
}

fn main() -> anyhow::Result<()> {
    let mut text = String::new();
    std::io::stdin().read_to_string(&mut text)?;
    let o: Order = serde_json::from_str(&text).context("order JSON")?;
    let mut order = PlanOrder::new(
        PlanRequest {
            seed: o.seed,
            particles: o.particles,
            cond: o.cond,
        },
        o.k_dim,
        unhex(&o.context_hex)?,
    );
    if let Some(c) = o.config {
        order = order.with_config(c);
    }
    let mut client = Client::connect(&o.service)?;
    let deadline = Instant::now() + Duration::from_secs_f64(o.timeout_s);
    match client.plan(order, deadline) {
        Ok(p) => {
            let out = serde_json::json!({
                "x_bits": p.x.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                "k_bits": p.k.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                "log_weight_bits": p.log_weight.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                "repair": p.repair.iter().map(|r| format!("{r:?}")).collect::<Vec<_>>(),
                "x_dim": p.x_dim,
                "k_dim": p.k_dim,
            });
            println!("{out}");
            Ok(())
        }
        Err(e) => {
            println!("{}", serde_json::json!({ "error": e.to_string() }));
            std::process::exit(1);
        }
    }
}
