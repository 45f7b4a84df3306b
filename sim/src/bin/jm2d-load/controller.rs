//! One controller process: requests plans on a fixed schedule (open loop: the next request goes
//! out at its time whether or not earlier ones were answered), measures each latency from its
//! *scheduled* send time, and prints one JSON line per request on stdout for the parent.

use std::io::Write;
use std::time::{Duration, Instant};

use anyhow::Context;
use jm2d_client::{Client, ClientError, Ticket};
use jm2d_shared::Plan;
use serde::{Deserialize, Serialize};

use crate::Cli;
use crate::workload::Workload;

/// How a request ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Plan,
    /// The service answered that the deadline passed.
    Deadline,
    Rejected,
    Failed,
    ServiceGone,
    /// The request could not be sent.
    Submit,
    /// No reply `lost_after_ms` after the deadline.
    Lost,
    Other,
}

impl Outcome {
    fn of(e: &ClientError) -> Self {
        match e {
            ClientError::DeadlinePassed => Self::Deadline,
            ClientError::Rejected { .. } => Self::Rejected,
            ClientError::Failed { .. } => Self::Failed,
            ClientError::ServiceGone => Self::ServiceGone,
            _ => Self::Other,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Plan => "plan",
            Self::Deadline => "deadline",
            Self::Rejected => "rejected",
            Self::Failed => "failed",
            Self::ServiceGone => "service_gone",
            Self::Submit => "submit",
            Self::Lost => "lost",
            Self::Other => "other",
        }
    }
}

/// One request's record (a JSON line of the controller's stdout). The last line of a
/// controller has `k` = u64::MAX and carries its duplicate-reply count in `latency_us`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Line {
    pub k: usize,
    /// Scheduled send time, ms after the schedule's start.
    pub sched_ms: f64,
    /// Reply time − scheduled send time, µs (0 for a request that got no reply).
    pub latency_us: u64,
    pub outcome: Outcome,
    /// FNV-1a of the plan's wire encoding (bitwise comparison with the in-process re-plan).
    pub hash: Option<u64>,
    /// Responses beyond the first one (for the summary line only).
    #[serde(default)]
    pub duplicates: u64,
    /// Replies whose request tag was not the request's, dropped by the client (summary line).
    #[serde(default)]
    pub stray: u64,
    /// Unix time the request was actually submitted, ms (0: not submitted). The parent checks
    /// it against the shared schedule: a controller whose clock origin is off sends late.
    #[serde(default)]
    pub sent_unix_ms: u64,
}

/// The `Instant` of the schedule's origin, given as Unix ms: in the future for controllers
/// started before it, in the past for one restarted after a kill (whose resumed requests must
/// keep their places on the shared schedule, not start a schedule of their own now).
pub fn schedule_origin(start_unix_ms: u64, now_unix_ms: u64, now: Instant) -> Option<Instant> {
    if start_unix_ms >= now_unix_ms {
        now.checked_add(Duration::from_millis(start_unix_ms - now_unix_ms))
    } else {
        now.checked_sub(Duration::from_millis(now_unix_ms - start_unix_ms))
    }
}

/// The hash two plans share iff their wire encodings are identical.
pub fn plan_hash(plan: &Plan) -> anyhow::Result<u64> {
    Ok(jm2d_client::ipc::fnv1a(&jm2d_client::proto::encode(plan)?))
}

struct Out {
    k: usize,
    sched: Instant,
    ticket: Ticket,
    sent_unix_ms: u64,
}

pub fn run(
    cli: &Cli,
    workload: &Workload,
    name: &str,
    index: usize,
    start_unix_ms: u64,
    resume_at: usize,
) -> anyhow::Result<()> {
    let start = schedule_origin(start_unix_ms, crate::unix_ms_now(), Instant::now())
        .context("the schedule's start is not representable on this clock")?;
    let mut client = Client::connect(name)?;
    let period = Duration::from_secs_f64(1.0 / cli.rate_hz);
    // Controllers are phase-shifted over the period so the load is spread, not bursty.
    let phase = period.mul_f64(index as f64 / cli.controllers as f64);
    let total = (cli.rate_hz * cli.seconds).floor() as usize;
    let deadline = Duration::from_millis(cli.deadline_ms);
    let lost_after = deadline + Duration::from_millis(cli.lost_after_ms);
    // Orders are built ahead of time: encoding the maze context is not part of the latency.
    // A restarted controller (after a SIGKILL of the fault mode) resumes at request `resume_at`.
    let orders: Vec<_> = (resume_at.min(total)..total)
        .map(|k| workload.order(index, k))
        .collect::<anyhow::Result<_>>()?;
    let mut orders = orders.into_iter();
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    // One flushed line per record: a SIGKILLed controller loses no finished record.
    let mut emit = |l: &Line| -> anyhow::Result<()> {
        serde_json::to_writer(&mut out, l)?;
        out.write_all(b"\n")?;
        out.flush()?;
        Ok(())
    };
    let sched_of = |k: usize| start + phase + period.mul_f64(k as f64);
    let ms_of = |t: Instant| t.saturating_duration_since(start).as_secs_f64() * 1e3;
    let mut pending: Vec<Out> = Vec::new();
    let mut next = resume_at.min(total);
    let unix_of = |t: Instant| {
        let now = Instant::now();
        let now_ms = crate::unix_ms_now();
        if t >= now {
            now_ms + (t - now).as_millis() as u64
        } else {
            now_ms.saturating_sub((now - t).as_millis() as u64)
        }
    };
    loop {
        let now = Instant::now();
        if next < total && now >= sched_of(next) {
            let sched = sched_of(next);
            let Some(mut order) = orders.next() else {
                break;
            };
            order.deadline_unix_ms = Some(unix_of(sched + deadline));
            let sent_unix_ms = crate::unix_ms_now();
            match client.submit(order, None) {
                Ok(ticket) => pending.push(Out {
                    k: next,
                    sched,
                    ticket,
                    sent_unix_ms,
                }),
                Err(e) => {
                    tracing::warn!(controller = index, k = next, "submit failed: {e}");
                    emit(&Line {
                        k: next,
                        sched_ms: ms_of(sched),
                        latency_us: 0,
                        outcome: Outcome::Submit,
                        hash: None,
                        duplicates: 0,
                        stray: 0,
                        sent_unix_ms: 0,
                    })?;
                }
            }
            next += 1;
            continue;
        }
        let mut i = 0;
        while i < pending.len() {
            let p = &pending[i];
            let polled = client.poll(p.ticket);
            let at = Instant::now();
            let done = match polled {
                Ok(None) if at >= p.sched + lost_after => Some((Outcome::Lost, None)),
                Ok(None) => None,
                Ok(Some(plan)) => Some((Outcome::Plan, Some(plan_hash(&plan)?))),
                Err(e) => Some((Outcome::of(&e), None)),
            };
            match done {
                Some((outcome, hash)) => {
                    emit(&Line {
                        k: p.k,
                        sched_ms: ms_of(p.sched),
                        latency_us: if outcome == Outcome::Lost {
                            0
                        } else {
                            (at - p.sched).as_micros() as u64
                        },
                        outcome,
                        hash,
                        duplicates: 0,
                        stray: 0,
                        sent_unix_ms: p.sent_unix_ms,
                    })?;
                    pending.swap_remove(i);
                }
                None => i += 1,
            }
        }
        if next >= total && pending.is_empty() {
            break;
        }
        // Sleep until the next send time or an answered request, whichever is first.
        let until = if next < total {
            sched_of(next).saturating_duration_since(Instant::now())
        } else {
            Duration::from_millis(50)
        };
        if !until.is_zero() {
            client.wait_for_replies(until.min(Duration::from_millis(50)))?;
        }
    }
    emit(&Line {
        k: usize::MAX,
        sched_ms: 0.0,
        latency_us: 0,
        outcome: Outcome::Other,
        hash: None,
        duplicates: client.duplicate_replies(),
        stray: client.mismatched_replies(),
        sent_unix_ms: 0,
    })?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_restarted_controller_keeps_the_shared_schedule() {
        let now = Instant::now();
        // Started 1.5 s before the schedule: its origin is 1.5 s ahead.
        let ahead = schedule_origin(10_000, 8_500, now).expect("representable");
        assert_eq!(ahead - now, Duration::from_millis(1500));
        // Restarted 40 s into the schedule: the origin is 40 s ago, so request k is still due
        // at origin + k·period (a restart must not start a schedule of its own now).
        let ago = schedule_origin(10_000, 50_000, now).expect("the machine is up > 40 s");
        assert_eq!(now - ago, Duration::from_secs(40));
    }
}
