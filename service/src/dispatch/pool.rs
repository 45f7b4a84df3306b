//! Worker slots: one child process, its job client port, its wake notifier and its state.

use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Instant;

use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::client::Client;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use jm2d_client::ipc::{EVENT_SHUTDOWN, ReplyHeader};
use jm2d_client::proto::WorkerStatus;
use tracing::{error, info};

/// A unit of work for one worker.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TaskKind {
    /// Ask a denoiser for its model's dimensions and schedule.
    Info,
    /// Chains `begin .. begin + count` of particle `b`.
    Chains {
        b: usize,
        begin: usize,
        count: usize,
    },
    /// The pairs of those chains' candidates with the particle's k̂0 candidates.
    Pairs {
        b: usize,
        begin: usize,
        count: usize,
    },
    /// An [`super::messages::EvalWork`] block.
    Eval,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Task {
    pub work: u64,
    pub kind: TaskKind,
    /// How many times a worker died while running this task.
    pub attempts: u32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SlotState {
    /// Spawned; waiting for its ready event.
    Starting {
        since: Instant,
    },
    Idle,
    Busy {
        since: Instant,
    },
    /// Not running (spawn failed); retried after a pause.
    Down {
        since: Instant,
    },
}

/// One worker of a pool. `H` is the job header type, `T` the reply element type.
pub struct Slot<H: std::fmt::Debug + ZeroCopySend, T: std::fmt::Debug + ZeroCopySend + 'static> {
    pub pool: &'static str,
    pub index: usize,
    pub event_id: usize,
    pub client: Client<ipc::Service, [u8], H, [T], ReplyHeader>,
    pub wake: Notifier<ipc::Service>,
    pub child: Option<Child>,
    pub state: SlotState,
    /// The job in flight: task, job id, and where its reply will arrive.
    pub job: Option<(Task, u64, Pending<H, T>)>,
    pub restarts: u64,
    pub jobs_done: u64,
}

impl<H: std::fmt::Debug + ZeroCopySend, T: std::fmt::Debug + ZeroCopySend + 'static> std::fmt::Debug
    for Slot<H, T>
{
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Slot")
            .field("pool", &self.pool)
            .field("index", &self.index)
            .field("state", &self.state)
            .finish()
    }
}

/// Where a job's reply arrives.
pub type Pending<H, T> = PendingResponse<ipc::Service, [u8], H, [T], ReplyHeader>;

/// What the supervisor appends to a worker's command line.
#[derive(Debug, Clone)]
pub struct SpawnSpec<'a> {
    pub command: &'a [String],
    pub exe: &'a Path,
    pub service_name: &'a str,
    pub max_request_bytes: usize,
}

impl<H: std::fmt::Debug + ZeroCopySend, T: std::fmt::Debug + ZeroCopySend + 'static> Slot<H, T> {
    /// Starts (or restarts) the worker process.
    pub fn spawn(&mut self, spec: &SpawnSpec<'_>) {
        let now = Instant::now();
        let resolve = |s: &String| s.replace("{exe}", &spec.exe.display().to_string());
        let Some(program) = spec.command.first().map(resolve) else {
            self.state = SlotState::Down { since: now };
            return;
        };
        let mut cmd = Command::new(&program);
        cmd.args(spec.command[1..].iter().map(resolve))
            .arg("--service-name")
            .arg(spec.service_name)
            .arg("--worker-index")
            .arg(self.index.to_string())
            .arg("--event-id")
            .arg(self.event_id.to_string())
            .arg("--max-request-bytes")
            .arg(spec.max_request_bytes.to_string())
            .stdin(Stdio::null())
            // Own process group: a Ctrl-C in the terminal reaches the sampler only, which then
            // stops its workers in order (no restart race, no orphaned shared memory).
            .process_group(0);
        match cmd.spawn() {
            Ok(child) => {
                info!(
                    pool = self.pool,
                    index = self.index,
                    pid = child.id(),
                    "worker started"
                );
                self.child = Some(child);
                self.state = SlotState::Starting { since: now };
            }
            Err(e) => {
                error!(pool = self.pool, index = self.index, %program, "cannot start worker: {e}");
                self.state = SlotState::Down { since: now };
            }
        }
    }

    /// Asks the worker to exit after its current job.
    pub fn request_exit(&self) {
        let _ = self
            .wake
            .notify_with_custom_event_id(EventId::new(EVENT_SHUTDOWN));
    }

    pub fn is_idle(&self) -> bool {
        self.state == SlotState::Idle && self.job.is_none()
    }

    pub fn status(&self) -> WorkerStatus {
        WorkerStatus {
            pool: self.pool.to_string(),
            index: self.index,
            pid: self.child.as_ref().map(|c| c.id()),
            state: match self.state {
                SlotState::Starting { .. } => "starting",
                SlotState::Idle => "idle",
                SlotState::Busy { .. } => "busy",
                SlotState::Down { .. } => "restarting",
            }
            .to_string(),
            restarts: self.restarts,
            jobs_done: self.jobs_done,
        }
    }
}
