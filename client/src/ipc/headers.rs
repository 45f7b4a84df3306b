//! Fixed-size message headers (iceoryx2 user headers: `#[repr(C)]`, no pointers).

use iceoryx2::prelude::*;
use jm2d_shared::chain::{ChainSpec, CleanEstimator};
use jm2d_shared::schedule::ScheduleKind;

/// Room for an error message in a reply header, in bytes (longer messages are cut at a char
/// boundary and end in "…").
pub const MSG_CAP: usize = 384;

/// What a denoiser job asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum JobKind {
    /// Run the chains of one [`jm2d_shared::ChainJob`].
    Chains = 0,
    /// Report the model's x_dim, cond_dim and training schedule in the reply header.
    Info = 1,
}

impl JobKind {
    /// The kind of a received header's `kind` field; `None` for an unknown code.
    pub fn decode(code: u32) -> Option<Self> {
        match code {
            0 => Some(Self::Chains),
            1 => Some(Self::Info),
            _ => None,
        }
    }
}

/// Wire code of a denoiser's training-schedule kind ([`ReplyHeader::schedule_kind`]); the β
/// range of [`ScheduleKind::LinearBeta`] travels in `beta_start` / `beta_end`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum ScheduleCode {
    Cosine = 0,
    LinearBeta = 1,
}

impl ScheduleCode {
    /// Writes `kind` into an info reply.
    pub fn encode(kind: ScheduleKind, r: &mut ReplyHeader) {
        match kind {
            ScheduleKind::Cosine => r.schedule_kind = Self::Cosine as u32,
            ScheduleKind::LinearBeta {
                beta_start,
                beta_end,
            } => {
                r.schedule_kind = Self::LinearBeta as u32;
                r.beta_start = beta_start;
                r.beta_end = beta_end;
            }
        }
    }

    /// The schedule kind of an info reply; an unknown code is an error naming the field.
    pub fn decode(r: &ReplyHeader) -> Result<ScheduleKind, String> {
        match r.schedule_kind {
            c if c == Self::Cosine as u32 => Ok(ScheduleKind::Cosine),
            c if c == Self::LinearBeta as u32 => Ok(ScheduleKind::LinearBeta {
                beta_start: r.beta_start,
                beta_end: r.beta_end,
            }),
            c => Err(format!(
                "reply header field `schedule_kind`: unknown code {c}"
            )),
        }
    }
}

/// Wire code of a [`CleanEstimator`] (`u` travels separately).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EstimatorCode;

impl EstimatorCode {
    pub fn encode(e: CleanEstimator) -> (u32, u64) {
        match e {
            CleanEstimator::FullChain => (0, 0),
            CleanEstimator::UStepTweedie { u } => (1, u as u64),
            CleanEstimator::Tweedie => (2, 0),
            CleanEstimator::Noisy => (3, 0),
        }
    }
    pub fn decode(code: u32, u: u64) -> Option<CleanEstimator> {
        Some(match code {
            0 => CleanEstimator::FullChain,
            1 => CleanEstimator::UStepTweedie { u: u as usize },
            2 => CleanEstimator::Tweedie,
            3 => CleanEstimator::Noisy,
            _ => return None,
        })
    }
}

/// Header of a denoiser job: rows `particle · n_chains + chain_begin ..` (`chain_count` of them)
/// of the step's B × N chain matrix, particle-major, so one job (one batched forward per level)
/// may span particles ([`jm2d_shared::ChainRows`]). The payload holds, at 8-byte aligned offsets
/// (see [`super::ChainLayout`]): `levels` ᾱ values (f64), `levels` training timesteps (u64), the
/// noisy rows x_i of the `x_rows` particles the rows touch (x_rows × x_dim f32) and the condition
/// (cond_dim f32).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct ChainJobHeader {
    pub job_id: u64,
    /// [`JobKind`] as u32.
    pub kind: u32,
    /// Estimator code (see [`EstimatorCode`]).
    pub estimator: u32,
    pub seed: u64,
    pub step: u64,
    pub particle: u64,
    pub chain_begin: u64,
    pub chain_count: u64,
    pub x_dim: u64,
    pub cond_dim: u64,
    /// Entries of the sampling schedule (I + 1, level 0 included).
    pub levels: u64,
    /// `u` of `UStepTweedie`.
    pub u: u64,
    pub stride: u64,
    /// Inner levels per outer level ([`ChainSpec::substeps`]).
    pub substeps: u64,
    pub eta: f64,
    /// Scale of each step's noise ([`ChainSpec::noise_scale`]; 1 = textbook).
    pub noise_scale: f64,
    /// 1 if `clip` applies.
    pub has_clip: u32,
    pub clip: f32,
    /// Chains per particle N.
    pub n_chains: u64,
    /// Particles the rows touch (rows of x_i in the payload).
    pub x_rows: u64,
}

impl ChainJobHeader {
    /// The spec's scalar fields (the schedule travels in the payload).
    pub fn set_spec(&mut self, spec: &ChainSpec) {
        let (code, u) = EstimatorCode::encode(spec.estimator);
        self.estimator = code;
        self.u = u;
        self.stride = spec.stride as u64;
        self.substeps = spec.substeps as u64;
        self.eta = spec.eta;
        self.noise_scale = spec.noise_scale;
        self.has_clip = spec.clip.is_some() as u32;
        self.clip = spec.clip.unwrap_or(0.0);
        self.levels = (spec.schedule.steps() + 1) as u64;
    }
}

/// Header of a potential-evaluator job. The payload holds the scenario context (`ctx_len` bytes),
/// then xs (nx × x_dim f32), then ks (nk × k_dim f32), each at an 8-byte aligned offset
/// (see [`super::PairLayout`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
pub struct PairJobHeader {
    pub job_id: u64,
    pub nx: u64,
    pub nk: u64,
    pub x_dim: u64,
    pub k_dim: u64,
    pub ctx_len: u64,
    /// FNV-1a hash of the context bytes: the evaluator's potential cache key.
    pub ctx_hash: u64,
}

/// Outcome of a job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum ReplyStatus {
    Ok = 0,
    /// The job's input was refused (bad context, dimension mismatch, size over a limit): the
    /// request is rejected with the message.
    Rejected = 1,
    /// The worker failed (denoiser or potential error, NaN): the request fails with the message.
    Failed = 2,
}

/// Header of every job reply. For [`JobKind::Info`] the model fields are filled in.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct ReplyHeader {
    pub job_id: u64,
    /// [`ReplyStatus`] as u32.
    pub status: u32,
    pub msg_len: u32,
    pub msg: [u8; MSG_CAP],
    pub x_dim: u64,
    pub cond_dim: u64,
    pub train_steps: u64,
    /// [`ScheduleCode`] as u32 (linear β: `beta_start`, `beta_end`).
    pub schedule_kind: u32,
    pub _pad: u32,
    pub beta_start: f64,
    pub beta_end: f64,
    /// Multiply-add FLOPs of one row's ε-prediction (0: unknown), so the dispatcher sizes its
    /// row blocks as in-process (`jm2d_shared::backend::min_split_rows`).
    pub flops_per_row: f64,
    /// The worker's wall time computing this job (ns): from the job's checks to its rows written.
    pub busy_ns: u64,
    /// Of it, the CPU time of the worker's thread (ns). Below `busy_ns` when the worker was
    /// descheduled mid-job, i.e. when other runnable threads shared its core.
    pub cpu_ns: u64,
}

impl Default for ReplyHeader {
    fn default() -> Self {
        Self {
            job_id: 0,
            status: ReplyStatus::Ok as u32,
            msg_len: 0,
            msg: [0; MSG_CAP],
            x_dim: 0,
            cond_dim: 0,
            train_steps: 0,
            schedule_kind: 0,
            _pad: 0,
            beta_start: 0.0,
            beta_end: 0.0,
            flops_per_row: 0.0,
            busy_ns: 0,
            cpu_ns: 0,
        }
    }
}

impl ReplyHeader {
    /// Marks the reply as failed with `msg` (cut to [`MSG_CAP`] bytes at a char boundary).
    pub fn set_error(&mut self, status: ReplyStatus, msg: &str) {
        self.status = status as u32;
        let mut end = msg.len().min(MSG_CAP);
        while !msg.is_char_boundary(end) {
            end -= 1;
        }
        self.msg[..end].copy_from_slice(&msg.as_bytes()[..end]);
        self.msg_len = end as u32;
    }

    pub fn status(&self) -> ReplyStatus {
        match self.status {
            0 => ReplyStatus::Ok,
            1 => ReplyStatus::Rejected,
            _ => ReplyStatus::Failed,
        }
    }

    pub fn message(&self) -> String {
        let n = (self.msg_len as usize).min(MSG_CAP);
        String::from_utf8_lossy(&self.msg[..n]).into_owned()
    }
}

/// Identity of one plan request, set by the client in the request's user header and echoed by
/// the service in the reply's. Why: iceoryx2 routes a reply by the client's connection slot and a
/// per-port request counter that starts again at 0, so a reply to a request of a client that died
/// can land in the pending request of a new client that took its slot. The client's node id is
/// unique system-wide and `seq` never repeats within a client, so a reply whose tag is not the
/// request's is recognised (and dropped) by the client.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, ZeroCopySend)]
#[repr(C)]
pub struct RequestTag {
    /// High and low 64 bits of the client's iceoryx2 node id.
    pub node_hi: u64,
    pub node_lo: u64,
    /// The client's request counter (its ticket number; starts at 1, never reused).
    pub seq: u64,
}

impl RequestTag {
    pub fn new(node_id: u128, seq: u64) -> Self {
        Self {
            node_hi: (node_id >> 64) as u64,
            node_lo: node_id as u64,
            seq,
        }
    }

    /// The client node id the tag names.
    pub fn node_id(&self) -> u128 {
        ((self.node_hi as u128) << 64) | self.node_lo as u128
    }
}

/// FNV-1a over `bytes` (the context cache key; equality is still checked byte for byte).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_message_is_cut_at_a_char_boundary() {
        let mut h = ReplyHeader::default();
        let long = "é".repeat(MSG_CAP);
        h.set_error(ReplyStatus::Rejected, &long);
        assert!(h.message().len() <= MSG_CAP);
        assert!(h.message().chars().all(|c| c == 'é'));
        assert_eq!(h.status(), ReplyStatus::Rejected);
    }

    #[test]
    fn estimator_codes_round_trip() {
        for e in [
            CleanEstimator::FullChain,
            CleanEstimator::UStepTweedie { u: 3 },
            CleanEstimator::Tweedie,
            CleanEstimator::Noisy,
        ] {
            let (c, u) = EstimatorCode::encode(e);
            assert_eq!(EstimatorCode::decode(c, u), Some(e));
        }
        assert_eq!(EstimatorCode::decode(9, 0), None);
    }

    #[test]
    fn schedule_and_job_kind_codes_round_trip_and_unknown_codes_are_refused() {
        for kind in [
            ScheduleKind::Cosine,
            ScheduleKind::LinearBeta {
                beta_start: 1e-4,
                beta_end: 0.02,
            },
        ] {
            let mut r = ReplyHeader::default();
            ScheduleCode::encode(kind, &mut r);
            assert_eq!(ScheduleCode::decode(&r), Ok(kind));
        }
        let r = ReplyHeader {
            schedule_kind: 7,
            ..ReplyHeader::default()
        };
        let e = ScheduleCode::decode(&r).expect_err("code 7");
        assert!(e.contains("`schedule_kind`"), "{e}");
        assert_eq!(JobKind::decode(1), Some(JobKind::Info));
        assert_eq!(JobKind::decode(2), None);
    }

    #[test]
    fn request_tags_keep_the_whole_node_id() {
        let id = (7u128 << 64) | 0xdead_beef;
        let t = RequestTag::new(id, 3);
        assert_eq!(t.node_id(), id);
        assert_ne!(t, RequestTag::new(id, 4));
        assert_ne!(t, RequestTag::new(id + 1, 3));
    }
}
