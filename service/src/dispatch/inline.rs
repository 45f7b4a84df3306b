//! One request at a time runs on the dispatcher thread itself.
//!
//! Why: a request on a sampler thread crosses two extra hand-offs per plan step (its work to the
//! dispatcher, the outcome back), each a channel message plus an event, and the sampler thread
//! is one more party polling on the cores while the workers compute. On the 2-core machines
//! this runs on, those hand-offs were ~0.2–0.4 ms of a ~12 ms PointMaze-setting plan. Run
//! inline, the sampler's works go straight into the dispatcher's queues and it waits for their
//! outcomes by turning its own event loop, so everything else (other requests, replies of other
//! works, supervision, cancellation) goes on as in the top-level loop. Further requests in
//! flight at the same time go to the sampler threads as before.

use std::sync::mpsc::{Receiver, TryRecvError};
use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use jm2d_client::ipc::{IpcError, ShmService};

use super::Dispatcher;
use super::messages::{StepOutcome, ToDispatcher};
use crate::backend::{BackendError, WorkLink};
use crate::sampler_thread::run_guarded;

/// The longest sleep on the sampler event while an inline work is out: it only paces
/// supervision (as the top-level loop's timeout does).
const MAX_SLEEP: Duration = Duration::from_millis(100);

/// The link of the request the dispatcher runs itself.
struct InlineLink<'a> {
    disp: &'a mut Dispatcher,
    listener: &'a Listener<ShmService>,
    ids: Vec<usize>,
    /// An event-loop failure met while waiting: the service stops after this request.
    error: Option<IpcError>,
}

impl std::fmt::Debug for InlineLink<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("InlineLink")
    }
}

impl InlineLink<'_> {
    /// Waits (polling for the spin window, then sleeping on the sampler event) until an event
    /// or a message is there, or `until` passes.
    fn await_event(&mut self, until: Option<Instant>) -> Result<(), IpcError> {
        let (disp, listener, ids) = (&mut *self.disp, self.listener, &mut self.ids);
        if disp.poll_window(listener, ids)? || disp.poll_for_reply() {
            return Ok(());
        }
        let sleep = until.map_or(MAX_SLEEP, |u| {
            u.saturating_duration_since(Instant::now()).min(MAX_SLEEP)
        });
        // A signal ends the sleep early (the top-level loop acts on it after this request).
        let _ = listener.timed_wait(
            |a| ids.push(a.id.as_value()),
            sleep.max(Duration::from_micros(1)),
        );
        Ok(())
    }
}

impl WorkLink for InlineLink<'_> {
    fn send(&mut self, msg: ToDispatcher) -> Result<(), BackendError> {
        // Handled by the next turn, before anything newer on the sampler threads' channel.
        self.disp.early.push_back(msg);
        Ok(())
    }

    fn wait(
        &mut self,
        rx: &Receiver<StepOutcome>,
        deadline: Option<Instant>,
    ) -> Result<StepOutcome, BackendError> {
        self.turn()?;
        loop {
            match rx.try_recv() {
                Ok(o) => return Ok(o),
                Err(TryRecvError::Disconnected) => return Err(BackendError::Disconnected),
                Err(TryRecvError::Empty) => {}
            }
            if self.disp.shutdown || self.disp.check_signal() {
                return Err(BackendError::Disconnected);
            }
            if deadline.is_some_and(|d| Instant::now() >= d) {
                return Err(BackendError::Deadline);
            }
            if let Err(e) = self.await_event(deadline) {
                return Err(self.fail(e));
            }
            self.turn()?;
        }
    }
}

impl InlineLink<'_> {
    /// One turn of the dispatcher's event loop with the events read since the last one.
    fn turn(&mut self) -> Result<(), BackendError> {
        let ids = std::mem::take(&mut self.ids);
        let turned = self.disp.turn(&ids);
        self.ids = ids;
        turned.map_err(|e| self.fail(e))
    }

    fn fail(&mut self, e: IpcError) -> BackendError {
        let m = format!("the dispatcher's event loop failed: {e}");
        self.error = Some(e);
        BackendError::Failed(m)
    }
}

impl Dispatcher {
    /// A request waiting for a sampler thread, if every thread is busy: an idle thread waits on
    /// the queue holding its lock (and takes the request itself), so a free lock means none is
    /// idle.
    fn take_queued(&self) -> Option<super::messages::PlanJob> {
        let rx = self.job_rx.try_lock().ok()?;
        rx.try_recv().ok()
    }

    /// Runs the requests queued for the dispatcher thread, one after the other, and answers
    /// them. An event-loop failure met meanwhile is returned after the request is answered.
    pub(super) fn run_inline(&mut self, listener: &Listener<ShmService>) -> Result<(), IpcError> {
        if self.inline_busy {
            return Ok(());
        }
        while let Some(job) = self.inline_queue.pop_front().or_else(|| self.take_queued()) {
            let request_id = job.request_id;
            let limits = self.cfg.limits.clone();
            self.inline_busy = true;
            let mut link = InlineLink {
                disp: self,
                listener,
                ids: Vec::new(),
                error: None,
            };
            let (reply, stages) = run_guarded(&mut link, job, &limits);
            let error = link.error.take();
            self.inline_busy = false;
            self.plan_done(request_id, &reply, &stages);
            if let Some(e) = error {
                return Err(e);
            }
            if self.shutdown || self.signalled {
                break;
            }
        }
        Ok(())
    }
}
