//! Worker slots: one child process, its job client port, its wake notifier and its state.

use std::io::{BufRead, BufReader};
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Child, ChildStderr, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::client::Client;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use jm2d_client::ipc::ShmService;
use jm2d_client::ipc::{EVENT_SHUTDOWN, ReplyHeader};
use jm2d_client::proto::WorkerStatus;
use tracing::{error, info, warn};

/// A unit of work for one worker.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TaskKind {
    /// Ask a denoiser for its model's dimensions and schedule.
    Info,
    /// Rows `first .. first + count` of the step's B × N chain matrix (they may span particles).
    Chains { first: usize, count: usize },
    /// The pairs of chains `begin .. begin + count` of particle `b` with its k̂0 candidates.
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
    /// Not running (it died, or the spawn failed); started again after its backoff.
    Down {
        since: Instant,
    },
    /// Gave up: it failed to start `max_start_failures` times in a row.
    Failed,
}

/// Pause before starting a worker again after `failed_starts` failed starts in a row: none
/// after a worker that was ready died (a crash mid-job is restarted at once), then 100 ms,
/// doubling up to 5 s, so a worker that can never start costs a few spawns, not ten a second.
pub fn start_backoff(failed_starts: u32) -> Duration {
    match failed_starts {
        0 => Duration::ZERO,
        n => Duration::from_millis(100u64 << (n - 1).min(6)).min(Duration::from_secs(5)),
    }
}

/// Longest stderr line kept for a failure message, in bytes.
const STDERR_LINE_CAP: usize = 300;

/// SIGKILLs the whole process group of worker `pid` (every worker leads its own group): a
/// worker that is a shell script, or that forked helpers, leaves no process behind. Called
/// before the worker is reaped (its group id cannot have been reused then) and after it died
/// (the group id stays reserved while any member lives; with none left this is a no-op).
pub fn kill_group(pid: u32) {
    let Ok(pgid) = libc::pid_t::try_from(pid) else {
        return;
    };
    // Never 0 or 1 (own group, every process): only a real worker's group.
    if pgid <= 1 {
        return;
    }
    // SAFETY: kill(2) has no memory-safety preconditions; a negative pid names a process group.
    let _ = unsafe { libc::kill(-pgid, libc::SIGKILL) };
}

/// Copies a worker's stderr to the service's stderr line by line and keeps the last non-empty
/// line (what a failure message quotes). The thread ends when every process of the worker's
/// group has closed the pipe.
fn forward_stderr(pool: &'static str, index: usize, err: ChildStderr, last: Arc<Mutex<String>>) {
    let spawned = std::thread::Builder::new()
        .name(format!("jm2d-{pool}-{index}-stderr"))
        .spawn(move || {
            for line in BufReader::new(err).lines() {
                let Ok(line) = line else { break };
                eprintln!("{line}");
                let t = line.trim();
                if t.is_empty() {
                    continue;
                }
                let mut end = t.len().min(STDERR_LINE_CAP);
                while !t.is_char_boundary(end) {
                    end -= 1;
                }
                if let Ok(mut l) = last.lock() {
                    l.clear();
                    l.push_str(&t[..end]);
                }
            }
        });
    if let Err(e) = spawned {
        warn!(pool, index, "cannot start the stderr thread: {e}");
    }
}

/// One worker of a pool. `H` is the job header type, `T` the reply element type.
pub struct Slot<H: std::fmt::Debug + ZeroCopySend, T: std::fmt::Debug + ZeroCopySend + 'static> {
    pub pool: &'static str,
    pub index: usize,
    pub event_id: usize,
    pub client: Client<ShmService, [u8], H, [T], ReplyHeader>,
    pub wake: Notifier<ShmService>,
    pub child: Option<Child>,
    pub state: SlotState,
    /// The job in flight: task, job id, and where its reply will arrive.
    pub job: Option<(Task, u64, Pending<H, T>)>,
    pub restarts: u64,
    pub jobs_done: u64,
    /// Starts in a row that did not reach ready (reset when the worker is ready).
    pub failed_starts: u32,
    /// The last non-empty line the worker wrote to stderr.
    pub last_stderr: Arc<Mutex<String>>,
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
pub type Pending<H, T> = PendingResponse<ShmService, [u8], H, [T], ReplyHeader>;

/// What the supervisor appends to a worker's command line.
#[derive(Debug, Clone)]
pub struct SpawnSpec<'a> {
    pub command: &'a [String],
    pub exe: &'a Path,
    pub service_name: &'a str,
    pub max_request_bytes: usize,
    pub poll_spin_us: u64,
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
        // Workers join the sampler's iceoryx2 domain (also when it came from `init_domain`).
        cmd.args(spec.command[1..].iter().map(resolve))
            .env(
                jm2d_client::ipc::domain::ROOT_ENV,
                &jm2d_client::ipc::domain().root,
            )
            .arg("--service-name")
            .arg(spec.service_name)
            .arg("--worker-index")
            .arg(self.index.to_string())
            .arg("--event-id")
            .arg(self.event_id.to_string())
            .arg("--max-request-bytes")
            .arg(spec.max_request_bytes.to_string())
            .arg("--poll-spin-us")
            .arg(spec.poll_spin_us.to_string())
            .stdin(Stdio::null())
            .stderr(Stdio::piped())
            // Own process group: a Ctrl-C in the terminal reaches the sampler only, which then
            // stops its workers in order (no restart race, no orphaned shared memory).
            .process_group(0);
        match cmd.spawn() {
            Ok(mut child) => {
                if let Some(err) = child.stderr.take() {
                    forward_stderr(self.pool, self.index, err, self.last_stderr.clone());
                }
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
                if let Ok(mut l) = self.last_stderr.lock() {
                    *l = format!("cannot start `{program}`: {e}");
                }
                self.failed_starts += 1;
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
                SlotState::Failed => "failed",
            }
            .to_string(),
            restarts: self.restarts,
            jobs_done: self.jobs_done,
        }
    }
}

/// A received reply of one of a pool's workers.
pub type Reply<T> = iceoryx2::response::Response<ShmService, [T], ReplyHeader>;

/// What the dispatcher decides for a queued task offered to an idle worker.
#[derive(Debug)]
pub enum Offer<P> {
    /// The job was written and its worker woken.
    Sent(P),
    /// Its work is gone (failed or finished): drop the task.
    Gone,
    /// Its work's deadline passed: drop the task and fail the work.
    Expired,
    /// The job could not be written: keep the task at the head of the queue.
    NotSent(super::send::SendError),
}

/// Where the supervisor finds what it appends to every worker's command line.
#[derive(Debug, Clone)]
pub struct SpawnEnv {
    pub exe: std::path::PathBuf,
    pub service_name: String,
    pub max_request_bytes: usize,
    pub poll_spin_us: u64,
}

/// A task whose worker died while running it.
#[derive(Debug, Clone, Copy)]
pub struct Orphan {
    pub task: Task,
    pub index: usize,
}

/// A pool of worker processes with their queue of tasks: the denoiser pool (`H` =
/// [`jm2d_client::ipc::ChainJobHeader`], replies of `f32` rows) and the evaluator pool (pair jobs,
/// replies of `f64` log-weights) are both one of these.
pub struct Pool<H: std::fmt::Debug + ZeroCopySend, T: std::fmt::Debug + ZeroCopySend + 'static> {
    pub name: &'static str,
    pub slots: Vec<Slot<H, T>>,
    pub queue: std::collections::VecDeque<Task>,
    /// Program and leading arguments of each worker.
    pub command: Vec<String>,
    /// Set when a worker failed to start too often: why the pool gave up (see
    /// [`Pool::give_up_on_failed_starts`]).
    pub failure: Option<String>,
}

impl<H: std::fmt::Debug + ZeroCopySend, T: std::fmt::Debug + ZeroCopySend + 'static> std::fmt::Debug
    for Pool<H, T>
{
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pool")
            .field("name", &self.name)
            .field("slots", &self.slots)
            .field("queued", &self.queue.len())
            .finish()
    }
}

impl<H: std::fmt::Debug + ZeroCopySend, T: std::fmt::Debug + ZeroCopySend + 'static> Pool<H, T> {
    pub fn new(name: &'static str, slots: Vec<Slot<H, T>>, command: Vec<String>) -> Self {
        Self {
            name,
            slots,
            queue: std::collections::VecDeque::new(),
            command,
            failure: None,
        }
    }

    /// Starts every worker.
    pub fn spawn_all(&mut self, env: &SpawnEnv) {
        let spec = SpawnSpec {
            command: &self.command,
            exe: &env.exe,
            service_name: &env.service_name,
            max_request_bytes: env.max_request_bytes,
            poll_spin_us: env.poll_spin_us,
        };
        for s in &mut self.slots {
            s.spawn(&spec);
        }
    }

    /// Starts again the workers that have been down for their backoff ([`start_backoff`]).
    pub fn respawn_down(&mut self, env: &SpawnEnv, now: Instant) {
        let spec = SpawnSpec {
            command: &self.command,
            exe: &env.exe,
            service_name: &env.service_name,
            max_request_bytes: env.max_request_bytes,
            poll_spin_us: env.poll_spin_us,
        };
        for s in &mut self.slots {
            if let SlotState::Down { since } = s.state
                && now - since >= start_backoff(s.failed_starts)
            {
                s.spawn(&spec);
            }
        }
    }

    /// A starting worker whose ready event is `id` becomes idle.
    pub fn mark_ready(&mut self, id: usize) {
        for s in &mut self.slots {
            if s.event_id == id && matches!(s.state, SlotState::Starting { .. }) {
                info!(pool = s.pool, index = s.index, "worker ready");
                s.state = SlotState::Idle;
                s.failed_starts = 0;
            }
        }
    }

    /// Records that slot `i` now runs `task` as job `job_id`.
    pub fn assign(
        &mut self,
        i: usize,
        task: Task,
        job_id: u64,
        pending: Pending<H, T>,
        now: Instant,
    ) {
        self.slots[i].job = Some((task, job_id, pending));
        self.slots[i].state = SlotState::Busy { since: now };
    }

    /// Offers queued tasks to idle workers, one task per idle worker. `offer` writes the job (or
    /// says why not); returns the works whose deadline passed while their tasks were queued.
    pub fn pump(
        &mut self,
        now: Instant,
        next_job: &mut u64,
        mut offer: impl FnMut(&Slot<H, T>, &Task, u64) -> Offer<Pending<H, T>>,
        expired: &mut Vec<u64>,
    ) {
        for i in 0..self.slots.len() {
            if !self.slots[i].is_idle() {
                continue;
            }
            while let Some(task) = self.queue.pop_front() {
                let job_id = *next_job;
                match offer(&self.slots[i], &task, job_id) {
                    Offer::Sent(p) => {
                        *next_job += 1;
                        self.assign(i, task, job_id, p, now);
                        break;
                    }
                    Offer::Gone => continue,
                    Offer::Expired => {
                        expired.push(task.work);
                        continue;
                    }
                    Offer::NotSent(e) => {
                        *next_job += 1;
                        warn!(pool = self.name, index = i, "cannot send a job: {e}");
                        self.queue.push_front(task);
                        break;
                    }
                }
            }
            if self.queue.is_empty() {
                break;
            }
        }
    }

    /// How many workers of this pool are running a job.
    pub fn jobs_out(&self) -> usize {
        self.slots.iter().filter(|s| s.job.is_some()).count()
    }

    /// Whether a job's reply is waiting (a cheap shared-memory check, for polling).
    pub fn has_reply(&self) -> bool {
        self.slots
            .iter()
            .any(|s| s.job.as_ref().is_some_and(|(_, _, p)| p.has_response()))
    }

    /// The next finished job from slot `*from` on: its slot becomes idle and `*from` moves past
    /// it. Stale replies (of an earlier job) are dropped here.
    pub fn collect(&mut self, from: &mut usize) -> Option<(usize, Task, Reply<T>)> {
        while *from < self.slots.len() {
            let i = *from;
            *from += 1;
            let got = match &self.slots[i].job {
                Some((_, _, p)) => p.receive(),
                None => continue,
            };
            let resp = match got {
                Ok(Some(r)) => r,
                Ok(None) => continue,
                Err(e) => {
                    warn!(pool = self.name, index = i, "receive: {e:?}");
                    continue;
                }
            };
            let Some((task, job_id, _pending)) = self.slots[i].job.take() else {
                continue;
            };
            self.slots[i].state = SlotState::Idle;
            self.slots[i].jobs_done += 1;
            let got_id = resp.user_header().job_id;
            if got_id != job_id {
                warn!(
                    pool = self.name,
                    index = i,
                    got = got_id,
                    expected = job_id,
                    "stale reply ignored"
                );
                continue;
            }
            return Some((i, task, resp));
        }
        None
    }

    /// Reaps dead workers (their tasks go to `orphans`) and kills hung or never-ready ones.
    /// Returns whether a worker died.
    pub fn supervise(
        &mut self,
        now: Instant,
        job_timeout: std::time::Duration,
        start_timeout: std::time::Duration,
        orphans: &mut Vec<Orphan>,
    ) -> bool {
        let mut any_dead = false;
        for s in &mut self.slots {
            let Some(c) = s.child.as_mut() else {
                continue;
            };
            match c.try_wait() {
                Ok(Some(status)) => {
                    warn!(pool = s.pool, index = s.index, %status, "worker died");
                    // What the worker started and left running dies with it.
                    kill_group(c.id());
                    if matches!(s.state, SlotState::Starting { .. }) {
                        s.failed_starts += 1;
                    }
                    s.child = None;
                    s.restarts += 1;
                    any_dead = true;
                    if let Some((task, _, _)) = s.job.take() {
                        orphans.push(Orphan {
                            task,
                            index: s.index,
                        });
                    }
                    // Restarted after its backoff: at once if it had been ready.
                    s.state = SlotState::Down { since: now };
                }
                Ok(None) => {
                    let hung =
                        matches!(s.state, SlotState::Busy { since } if now - since > job_timeout);
                    let stuck = matches!(s.state, SlotState::Starting { since } if now - since > start_timeout);
                    if hung || stuck {
                        warn!(
                            pool = s.pool,
                            index = s.index,
                            hung,
                            stuck,
                            "killing worker"
                        );
                        // The whole group: a shell's children too (not yet reaped: the
                        // group id is still the worker's).
                        kill_group(c.id());
                    }
                }
                Err(e) => warn!(pool = s.pool, index = s.index, "try_wait: {e}"),
            }
        }
        any_dead
    }

    /// Marks the pool failed when one of its workers failed to start `max` times in a row (all
    /// workers run the same command, so the next ones would fail the same way). Returns the
    /// failure message when the pool just failed.
    pub fn give_up_on_failed_starts(&mut self, max: u32) -> Option<String> {
        if self.failure.is_some() {
            return None;
        }
        let s = self.slots.iter().find(|s| s.failed_starts >= max)?;
        let line = s.last_stderr.lock().map(|l| l.clone()).unwrap_or_default();
        let line = if line.is_empty() {
            "(it wrote nothing to stderr)".to_string()
        } else {
            line
        };
        let why = format!(
            "{} worker {} failed to start {} times in a row (command: `{}`); its last stderr \
             line: {line}",
            self.name,
            s.index,
            s.failed_starts,
            self.command.join(" ")
        );
        error!(pool = self.name, "giving up: {why}");
        for s in &mut self.slots {
            if let Some(c) = s.child.take() {
                kill_group(c.id());
                let mut c = c;
                let _ = c.wait();
            }
            s.job = None;
            s.state = SlotState::Failed;
        }
        self.queue.clear();
        self.failure = Some(why.clone());
        Some(why)
    }

    /// Asks every worker to exit after its current job.
    pub fn request_exit(&self) {
        for s in &self.slots {
            s.request_exit();
        }
    }

    /// The worker processes, taken out of their slots (for the final wait).
    pub fn take_children(&mut self) -> impl Iterator<Item = Child> + '_ {
        self.slots.iter_mut().filter_map(|s| s.child.take())
    }

    pub fn status(&self) -> impl Iterator<Item = WorkerStatus> + '_ {
        self.slots.iter().map(|s| s.status())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn start_backoff_is_immediate_after_a_crash_then_doubles_to_a_cap() {
        assert_eq!(start_backoff(0), Duration::ZERO);
        assert_eq!(start_backoff(1), Duration::from_millis(100));
        assert_eq!(start_backoff(2), Duration::from_millis(200));
        assert_eq!(start_backoff(4), Duration::from_millis(800));
        assert_eq!(start_backoff(7), Duration::from_secs(5));
        assert_eq!(start_backoff(u32::MAX), Duration::from_secs(5));
    }

    #[test]
    fn kill_group_never_signals_the_own_or_every_group() {
        // pid 0 would be the caller's own group, 1 every process: both are refused (if not,
        // this test process would die here).
        kill_group(0);
        kill_group(1);
        kill_group(u32::MAX);
    }
}
