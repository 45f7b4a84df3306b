//! Aggregating the controllers' records, and the fault mode's worker killer.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use jm2d_client::Client;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};

use crate::Cli;
use crate::controller::{Line, Outcome};

/// One SIGKILL of the fault mode.
#[derive(Debug, Clone)]
pub struct Kill {
    /// Seconds after the schedule's start.
    pub at_s: f64,
    pub pool: String,
    pub index: usize,
    pub pid: u32,
    /// Kill → the slot's new process reported idle (None: not seen before the load ended).
    pub restart_ms: Option<f64>,
}

/// One SIGKILL of a controller process (fault mode `--kill-client-every`).
#[derive(Debug, Clone)]
pub struct ClientKill {
    pub at_s: f64,
    pub controller: usize,
    pub pid: u32,
    /// The requests of the killed incarnation and of the restart gap (those without a record
    /// count as abandoned).
    pub requests: std::ops::Range<usize>,
}

/// What a run left behind after its service stopped.
#[derive(Debug, Clone, Default)]
pub struct Leaks {
    /// Processes of the run still alive: the service, its workers (by their command line).
    pub processes: Vec<String>,
    /// The run's objects in /dev/shm.
    pub shm_files: Vec<String>,
    /// Files under the run's IPC root (iceoryx2's persistent node counter excepted).
    pub root_files: Vec<String>,
}

fn alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| !s.contains(") Z ") && !s.contains(") X "))
        .unwrap_or(false)
}

fn walk(dir: &std::path::Path, out: &mut Vec<String>) {
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            let p = e.path();
            if e.file_type().map(|t| t.is_dir()).unwrap_or(false) {
                walk(&p, out);
            } else if !p.to_string_lossy().ends_with("global_mgmt") {
                out.push(p.display().to_string());
            }
        }
    }
}

/// Checks (for up to 5 s) that the service of the run, its workers and their shared memory are
/// gone; then removes the run's IPC root and whatever it found.
pub fn leak_check(
    root: &std::path::Path,
    name: &str,
    service_pid: Option<u32>,
    worker_pids: &[u32],
) -> Leaks {
    let marker = format!("--service-name\0{name}\0");
    let domain = jm2d_client::ipc::Domain::new(root);
    let t0 = Instant::now();
    loop {
        let mut l = Leaks::default();
        for pid in service_pid.iter().chain(worker_pids) {
            if alive(*pid) {
                l.processes.push(format!("pid {pid}"));
            }
        }
        if let Ok(rd) = std::fs::read_dir("/proc") {
            for e in rd.flatten() {
                let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
                    continue;
                };
                let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
                if String::from_utf8_lossy(&cmd).contains(&marker) && alive(pid) {
                    l.processes.push(format!(
                        "pid {pid}: {}",
                        String::from_utf8_lossy(&cmd).replace('\0', " ")
                    ));
                }
            }
        }
        l.shm_files = domain
            .shm_files()
            .iter()
            .map(|p| p.display().to_string())
            .collect();
        walk(root, &mut l.root_files);
        let clean = l.processes.is_empty() && l.shm_files.is_empty() && l.root_files.is_empty();
        if clean || t0.elapsed() > Duration::from_secs(5) {
            for f in &l.shm_files {
                let _ = std::fs::remove_file(f);
            }
            let _ = std::fs::remove_dir_all(root);
            return l;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// What the killer saw.
#[derive(Debug, Clone, Default)]
pub struct Kills {
    pub kills: Vec<Kill>,
    /// Jobs the service re-dispatched during the load.
    pub redispatched: u64,
}

/// SIGKILLs a random worker every `every` seconds from `start` until `until`, and times each
/// restart by polling the service's status.
pub fn kill_loop(
    name: &str,
    every: f64,
    start: Instant,
    until: Instant,
    seed: u64,
    stop: &AtomicBool,
) -> anyhow::Result<Kills> {
    // The service is up before the controllers start; connect after the start so that the
    // status requests do not race the controllers' connections.
    std::thread::sleep(start.saturating_duration_since(Instant::now()));
    let mut client = Client::connect(name)?;
    let timeout = Duration::from_secs(5);
    let before = client.status(timeout)?.jobs_redispatched;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6b69_6c6c);
    let mut kills = Vec::new();
    let mut next = start + Duration::from_secs_f64(every);
    while next < until && !stop.load(Ordering::Relaxed) {
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
        let status = client.status(timeout)?;
        let alive: Vec<_> = status
            .workers
            .iter()
            .filter(|w| w.pid.is_some() && w.state != "restarting")
            .collect();
        if alive.is_empty() {
            next += Duration::from_secs_f64(every);
            continue;
        }
        let victim = alive[rng.random_range(0..alive.len())];
        let Some(pid) = victim.pid else {
            continue;
        };
        let (pool, index) = (victim.pool.clone(), victim.index);
        let killed_at = Instant::now();
        let ok = std::process::Command::new("kill")
            .args(["-KILL", &pid.to_string()])
            .status()
            .map(|s| s.success())
            .unwrap_or(false);
        if !ok {
            tracing::warn!(pid, "kill failed");
            next += Duration::from_secs_f64(every);
            continue;
        }
        // Restart time: the slot runs a new process and is ready again.
        let mut restart_ms = None;
        let give_up = (killed_at + Duration::from_secs(10)).min(until + Duration::from_secs(5));
        while Instant::now() < give_up {
            std::thread::sleep(Duration::from_millis(10));
            let s = client.status(timeout)?;
            let back = s.workers.iter().any(|w| {
                w.pool == pool
                    && w.index == index
                    && w.pid.is_some_and(|p| p != pid)
                    && (w.state == "idle" || w.state == "busy")
            });
            if back {
                restart_ms = Some(killed_at.elapsed().as_secs_f64() * 1e3);
                break;
            }
        }
        kills.push(Kill {
            at_s: killed_at.saturating_duration_since(start).as_secs_f64(),
            pool,
            index,
            pid,
            restart_ms,
        });
        next += Duration::from_secs_f64(every);
    }
    let after = client.status(timeout)?.jobs_redispatched;
    Ok(Kills {
        kills,
        redispatched: after.saturating_sub(before),
    })
}

/// The aggregated result.
#[derive(Debug)]
pub struct Report {
    pub controllers: usize,
    pub rate_hz: f64,
    pub seconds: f64,
    pub deadline_ms: u64,
    /// Latency of every answered plan, µs, from its scheduled send time.
    pub histogram: Histogram<u64>,
    pub sent: u64,
    pub answered: u64,
    pub lost: u64,
    pub duplicated: u64,
    pub mismatched: u64,
    pub replanned: u64,
    pub deadline_misses: u64,
    pub errors: BTreeMap<String, u64>,
    pub throughput_hz: f64,
    pub kills: Option<Kills>,
    pub client_kills: Vec<ClientKill>,
    /// Requests of killed controllers without a record (in flight at the kill, or scheduled
    /// during the restart gap): abandoned, not lost.
    pub abandoned: u64,
    /// Replies dropped by a client because their tag was another request's.
    pub stray: u64,
    /// Largest (actual − scheduled) submit time over all requests, ms: how far behind the
    /// shared schedule a controller fell (start-up of a restarted one, a starved CPU).
    pub max_send_lag_ms: f64,
    pub leaks: Option<Leaks>,
    /// The service's own counts at the end: plans answered, requests cancelled, jobs
    /// re-dispatched.
    pub service_counts: Option<(u64, u64, u64)>,
    /// Controller processes that exited with an error (not killed by the fault mode).
    pub controller_failures: u64,
    /// Latency of the plans scheduled within 1 s after a kill, µs.
    pub after_kill: Option<Histogram<u64>>,
    pub plots: Vec<String>,
}

fn quantiles_ms(h: &Histogram<u64>) -> Value {
    let q = |q: f64| {
        if h.is_empty() {
            0.0
        } else {
            h.value_at_quantile(q) as f64 / 1e3
        }
    };
    json!({
        "p50": q(0.5), "p90": q(0.9), "p99": q(0.99), "p999": q(0.999),
        "max": if h.is_empty() { 0.0 } else { h.max() as f64 / 1e3 },
    })
}

pub fn aggregate(
    cli: &Cli,
    start_unix_ms: u64,
    lines: &[Vec<Line>],
    kills: Option<&Kills>,
    client_kills: &[ClientKill],
) -> anyhow::Result<Report> {
    let new_hist = || Histogram::<u64>::new_with_bounds(1, 3_600_000_000, 3);
    let mut histogram = new_hist()?;
    let mut after_kill = kills.map(|_| new_hist()).transpose()?;
    let (mut sent, mut answered, mut lost, mut duplicated, mut misses) = (0, 0, 0, 0, 0);
    let mut errors = BTreeMap::new();
    let mut last_ms = 0.0f64;
    let (mut abandoned, mut stray) = (0u64, 0u64);
    let mut max_send_lag_ms = 0.0f64;
    let expected = (cli.rate_hz * cli.seconds).floor() as usize;
    for (c, ls) in lines.iter().enumerate() {
        let mut seen = vec![0u32; expected];
        for l in ls {
            if l.k == usize::MAX {
                duplicated += l.duplicates;
                stray += l.stray;
                continue;
            }
            sent += 1;
            if l.sent_unix_ms > 0 {
                let lag = l.sent_unix_ms as f64 - (start_unix_ms as f64 + l.sched_ms);
                max_send_lag_ms = max_send_lag_ms.max(lag);
            }
            match seen.get_mut(l.k) {
                Some(s) => {
                    *s += 1;
                    if *s > 1 {
                        duplicated += 1;
                    }
                }
                None => anyhow::bail!("a controller reported request {} of {expected}", l.k),
            }
            match l.outcome {
                Outcome::Plan => {
                    answered += 1;
                    let us = l.latency_us.max(1);
                    histogram.record(us)?;
                    if us > cli.deadline_ms * 1000 {
                        misses += 1;
                    }
                    last_ms = last_ms.max(l.sched_ms + us as f64 / 1e3);
                    if let (Some(h), Some(k)) = (after_kill.as_mut(), kills) {
                        let t = l.sched_ms / 1e3;
                        if k.kills.iter().any(|x| t >= x.at_s && t < x.at_s + 1.0) {
                            h.record(us)?;
                        }
                    }
                }
                Outcome::Lost => lost += 1,
                other => {
                    if other == Outcome::Deadline {
                        misses += 1;
                    }
                    *errors.entry(other.name().to_string()).or_insert(0) += 1;
                }
            }
        }
        // Every scheduled request must have a record, except those a controller kill abandoned.
        for (k, s) in seen.iter().enumerate() {
            if *s > 0 {
                continue;
            }
            if client_kills
                .iter()
                .any(|x| x.controller == c && x.requests.contains(&k))
            {
                abandoned += 1;
            } else {
                lost += 1;
            }
        }
    }
    let span_s = (last_ms / 1e3).max(cli.seconds);
    Ok(Report {
        controllers: cli.controllers,
        rate_hz: cli.rate_hz,
        seconds: cli.seconds,
        deadline_ms: cli.deadline_ms,
        histogram,
        sent,
        answered,
        lost,
        duplicated,
        mismatched: 0,
        replanned: 0,
        deadline_misses: misses,
        errors,
        throughput_hz: answered as f64 / span_s,
        kills: kills.cloned(),
        client_kills: client_kills.to_vec(),
        abandoned,
        stray,
        max_send_lag_ms,
        leaks: None,
        service_counts: None,
        controller_failures: 0,
        after_kill,
        plots: Vec::new(),
    })
}

impl Report {
    pub fn json(&self) -> Value {
        let kills = match &self.kills {
            None => json!({"count": 0}),
            Some(k) => {
                let restarts: Vec<f64> = k.kills.iter().filter_map(|x| x.restart_ms).collect();
                json!({
                    "count": k.kills.len(),
                    "redispatched_jobs": k.redispatched,
                    "restart_ms": restarts,
                    "restart_ms_max": restarts.iter().copied().fold(0.0, f64::max),
                    "not_restarted": k.kills.len() - restarts.len(),
                    "latency_ms_within_1s_after_kill": self.after_kill.as_ref().map(quantiles_ms),
                    "killed": k.kills.iter().map(|x| json!({
                        "at_s": x.at_s, "pool": x.pool, "index": x.index, "pid": x.pid,
                        "restart_ms": x.restart_ms,
                    })).collect::<Vec<_>>(),
                })
            }
        };
        let client_kills = json!({
            "count": self.client_kills.len(),
            "abandoned_requests": self.abandoned,
            "killed": self.client_kills.iter().map(|x| json!({
                "at_s": x.at_s, "controller": x.controller, "pid": x.pid,
                "requests": [x.requests.start, x.requests.end],
            })).collect::<Vec<_>>(),
        });
        let leaks = self.leaks.as_ref().map(|l| {
            json!({
                "processes": l.processes, "shm_files": l.shm_files, "root_files": l.root_files,
            })
        });
        json!({
            "latency_ms": quantiles_ms(&self.histogram),
            "client_kills": client_kills,
            "stray_replies_dropped": self.stray,
            "max_send_lag_ms": self.max_send_lag_ms,
            "controller_failures": self.controller_failures,
            "leaks": leaks,
            "service": self.service_counts.map(|(a, c, r)| json!({
                "plans_answered": a, "requests_cancelled": c, "jobs_redispatched": r,
            })),
            "sent": self.sent,
            "answered": self.answered,
            "lost": self.lost,
            "duplicated": self.duplicated,
            "mismatched": self.mismatched,
            "deadline_misses": self.deadline_misses,
            "errors": self.errors,
            "kills": kills,
            "replanned": self.replanned,
            "throughput_hz": self.throughput_hz,
            "offered_hz": self.rate_hz * self.controllers as f64,
            "controllers": self.controllers,
            "rate_hz": self.rate_hz,
            "seconds": self.seconds,
            "deadline_ms": self.deadline_ms,
            "plots": self.plots,
        })
    }

    pub fn print_table(&self) {
        let j = self.json();
        let l = &j["latency_ms"];
        println!(
            "{} controllers × {} Hz for {} s (deadline {} ms): {} sent, {} answered, {:.2} plans/s (offered {:.2})",
            self.controllers,
            self.rate_hz,
            self.seconds,
            self.deadline_ms,
            self.sent,
            self.answered,
            self.throughput_hz,
            self.rate_hz * self.controllers as f64
        );
        println!(
            "latency from the scheduled send (ms): p50 {:.2}  p90 {:.2}  p99 {:.2}  p99.9 {:.2}  max {:.2}",
            l["p50"].as_f64().unwrap_or(0.0),
            l["p90"].as_f64().unwrap_or(0.0),
            l["p99"].as_f64().unwrap_or(0.0),
            l["p999"].as_f64().unwrap_or(0.0),
            l["max"].as_f64().unwrap_or(0.0)
        );
        println!(
            "lost {}  duplicated {}  mismatched {} (of {} re-planned in-process)  deadline misses {}",
            self.lost, self.duplicated, self.mismatched, self.replanned, self.deadline_misses
        );
        println!(
            "largest send lag behind the schedule: {:.1} ms",
            self.max_send_lag_ms
        );
        if self.errors.is_empty() {
            println!("errors: none");
        } else {
            let e: Vec<String> = self
                .errors
                .iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect();
            println!("errors: {}", e.join(", "));
        }
        if !self.client_kills.is_empty() {
            println!(
                "client kills: {} controllers SIGKILLed and restarted, {} requests abandoned, {} stray replies dropped",
                self.client_kills.len(),
                self.abandoned,
                self.stray
            );
        }
        if self.controller_failures > 0 {
            println!("controller processes failed: {}", self.controller_failures);
        }
        if let Some((a, c, r)) = self.service_counts {
            println!("service: {a} plans answered, {c} requests cancelled, {r} jobs re-dispatched");
        }
        if let Some(l) = &self.leaks {
            println!(
                "left behind: {} processes, {} shm objects, {} files under the IPC root",
                l.processes.len(),
                l.shm_files.len(),
                l.root_files.len()
            );
            for x in l.processes.iter().chain(&l.shm_files).chain(&l.root_files) {
                println!("  {x}");
            }
        }
        if let Some(k) = &self.kills {
            println!(
                "kills: {} workers SIGKILLed, {} jobs re-dispatched",
                k.kills.len(),
                k.redispatched
            );
            for x in &k.kills {
                println!(
                    "  t = {:.1} s: {} {} (pid {}) back after {}",
                    x.at_s,
                    x.pool,
                    x.index,
                    x.pid,
                    x.restart_ms
                        .map_or("(not seen)".into(), |m| format!("{m:.0} ms"))
                );
            }
            if let Some(h) = &self.after_kill {
                let q = quantiles_ms(h);
                println!(
                    "  plans scheduled within 1 s after a kill: {} (p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms)",
                    h.len(),
                    q["p50"].as_f64().unwrap_or(0.0),
                    q["p99"].as_f64().unwrap_or(0.0),
                    q["max"].as_f64().unwrap_or(0.0)
                );
            }
        }
        for p in &self.plots {
            println!("plot: {p}");
        }
    }
}
