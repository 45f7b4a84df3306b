//! What sampler threads and the dispatcher thread say to each other (in-process channels; only
//! the dispatcher touches iceoryx2 worker ports, which are bound to their thread).

use std::sync::Arc;
use std::sync::mpsc::Sender;
use std::time::{Duration, Instant};

use jm2d_client::PlanOrder;
use jm2d_client::proto::ServiceReply;
use jm2d_shared::chain::ChainSpec;
use jm2d_shared::{Jm2dConfig, NoiseSchedule};

/// Why a step's jobs did not all succeed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum JobFailure {
    /// A worker refused the job's input (the request is rejected with this reason).
    Rejected(String),
    /// A worker failed, or a job's worker died `max_job_attempts` times.
    Failed(String),
    /// The request's deadline passed while its jobs were queued.
    Deadline,
    /// The request was cancelled (its client is gone or dropped it): its works are dropped.
    Cancelled,
}

impl JobFailure {
    /// The failure a worker's reply reports, if any (`who` names the worker in the message).
    pub fn from_reply(h: &jm2d_client::ipc::ReplyHeader, who: &dyn Fn() -> String) -> Option<Self> {
        match h.status() {
            jm2d_client::ipc::ReplyStatus::Ok => None,
            jm2d_client::ipc::ReplyStatus::Rejected => {
                Some(Self::Rejected(format!("{}: {}", who(), h.message())))
            }
            jm2d_client::ipc::ReplyStatus::Failed => {
                Some(Self::Failed(format!("{}: {}", who(), h.message())))
            }
        }
    }
}

/// One outer step of one request: all its chain blocks and pair blocks.
#[derive(Debug)]
pub struct StepWork {
    pub request_id: u64,
    pub spec: Arc<ChainSpec>,
    pub seed: u64,
    pub step: usize,
    pub particles: usize,
    pub n_chains: usize,
    pub n_k: usize,
    pub x_dim: usize,
    pub k_dim: usize,
    pub chain_block: usize,
    /// B × x_dim.
    pub x_noisy: Vec<f32>,
    /// cond_dim.
    pub cond: Arc<Vec<f32>>,
    /// B × N_K × k_dim.
    pub k_hat: Vec<f32>,
    pub context: Arc<Vec<u8>>,
    pub context_hash: u64,
    pub deadline: Option<Instant>,
    /// Output B × N × x_dim (filled by the dispatcher from the workers' replies).
    pub x_hat: Vec<f32>,
    /// Output B × N × N_K.
    pub log_w: Vec<f64>,
    pub reply: Sender<StepOutcome>,
}

/// A single block of pairs (final feasibility check, repair).
#[derive(Debug)]
pub struct EvalWork {
    pub request_id: u64,
    pub xs: Vec<f32>,
    pub nx: usize,
    pub ks: Vec<f32>,
    pub nk: usize,
    pub x_dim: usize,
    pub k_dim: usize,
    pub context: Arc<Vec<u8>>,
    pub context_hash: u64,
    pub deadline: Option<Instant>,
    /// Output nx × nk.
    pub out: Vec<f64>,
    pub reply: Sender<StepOutcome>,
}

/// Where a work's time went in the dispatcher: three consecutive stages of its life.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WorkStages {
    /// Received → first job sent.
    pub queue: Duration,
    /// First job sent → last chain block back (zero without chains).
    pub denoise: Duration,
    /// Then → last pair block back.
    pub evaluate: Duration,
    /// The workers' own time on the work's jobs (summed over jobs; not part of [`Self::sum`]).
    pub workers: WorkerTimes,
}

/// Worker-side time of jobs, summed from their reply headers (`busy_ns`, `cpu_ns`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WorkerTimes {
    pub denoise_busy: Duration,
    pub denoise_cpu: Duration,
    pub evaluate_busy: Duration,
    pub evaluate_cpu: Duration,
}

impl WorkerTimes {
    pub fn add(&mut self, o: &WorkerTimes) {
        self.denoise_busy += o.denoise_busy;
        self.denoise_cpu += o.denoise_cpu;
        self.evaluate_busy += o.evaluate_busy;
        self.evaluate_cpu += o.evaluate_cpu;
    }
}

impl WorkStages {
    pub fn add(&mut self, o: &WorkStages) {
        self.queue += o.queue;
        self.denoise += o.denoise;
        self.evaluate += o.evaluate;
        self.workers.add(&o.workers);
    }
    pub fn sum(&self) -> Duration {
        self.queue + self.denoise + self.evaluate
    }
}

/// The buffers of a finished work come back with its result.
#[derive(Debug)]
pub struct StepOutcome {
    pub result: Result<(), JobFailure>,
    pub x_hat: Vec<f32>,
    pub log_w: Vec<f64>,
    pub stages: WorkStages,
}

/// Where one plan's sampling time went (sampler thread's view plus its works' stages).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PlanStages {
    /// The request's sampling time in its sampler thread.
    pub total: Duration,
    /// Of it, waiting on works sent to the dispatcher.
    pub waited: Duration,
    /// The dispatcher's stages of those works.
    pub works: WorkStages,
}

/// The model the denoiser pool serves (reported by its workers).
#[derive(Debug, Clone, PartialEq)]
pub struct ModelInfo {
    pub x_dim: usize,
    pub cond_dim: usize,
    pub schedule: NoiseSchedule,
    /// The fewest rows a chain block keeps before a step is spread over another denoiser
    /// (`jm2d_shared::backend::min_split_rows` of the model's FLOPs per row).
    pub min_split_rows: usize,
}

impl ModelInfo {
    /// The model a denoiser worker describes in its [`jm2d_client::ipc::JobKind::Info`] reply;
    /// an unknown or invalid schedule is an error naming the field.
    pub fn from_reply(h: &jm2d_client::ipc::ReplyHeader) -> Result<Self, String> {
        let kind = jm2d_client::ipc::ScheduleCode::decode(h)?;
        let schedule =
            NoiseSchedule::new(kind, h.train_steps as usize).map_err(|e| e.to_string())?;
        let flops = (h.flops_per_row > 0.0).then_some(h.flops_per_row);
        Ok(Self {
            x_dim: h.x_dim as usize,
            cond_dim: h.cond_dim as usize,
            schedule,
            min_split_rows: jm2d_shared::backend::min_split_rows(flops),
        })
    }
}

/// A request handed to a sampler thread.
#[derive(Debug)]
pub struct PlanJob {
    pub request_id: u64,
    pub order: Box<PlanOrder>,
    pub info: ModelInfo,
    pub defaults: Jm2dConfig,
    pub deadline: Option<Instant>,
}

/// Sampler thread → dispatcher.
#[derive(Debug)]
pub enum ToDispatcher {
    Step(Box<StepWork>),
    Eval(Box<EvalWork>),
    PlanDone {
        request_id: u64,
        reply: Box<ServiceReply>,
        stages: PlanStages,
    },
}

#[cfg(test)]
mod tests {
    use jm2d_client::ipc::{ReplyHeader, ScheduleCode};
    use jm2d_shared::schedule::ScheduleKind;

    use super::ModelInfo;

    fn info_reply(flops_per_row: f64) -> ReplyHeader {
        let mut h = ReplyHeader {
            x_dim: 64,
            cond_dim: 12,
            train_steps: 100,
            flops_per_row,
            ..ReplyHeader::default()
        };
        ScheduleCode::encode(ScheduleKind::Cosine, &mut h);
        h
    }

    #[test]
    fn the_workers_flops_per_row_size_the_dispatchers_row_blocks() {
        // The large-maze U-Net (3.68 MFLOP a row) splits at 8 rows, the maze MLP at 32, and a
        // worker that does not know its cost keeps the row rule.
        let unet = ModelInfo::from_reply(&info_reply(3.68e6)).expect("info");
        assert_eq!(
            (unet.x_dim, unet.cond_dim, unet.min_split_rows),
            (64, 12, 8)
        );
        assert_eq!(unet.schedule.train_steps(), 100);
        let mlp = ModelInfo::from_reply(&info_reply(0.86e6)).expect("info");
        assert_eq!(mlp.min_split_rows, 32);
        let unknown = ModelInfo::from_reply(&info_reply(0.0)).expect("info");
        assert_eq!(unknown.min_split_rows, jm2d_shared::backend::MIN_SPLIT_ROWS);
        let bad = ReplyHeader {
            schedule_kind: 9,
            ..info_reply(1e6)
        };
        let e = ModelInfo::from_reply(&bad).expect_err("schedule 9");
        assert!(e.contains("schedule_kind"), "{e}");
    }
}
