//! Controller ↔ sampler messages (bincode, one message per plan: not the hot data path) and the
//! versioned scenario-context envelope that only evaluators decode.

use jm2d_shared::{Jm2dConfig, Plan, PlanRequest, PotentialError};
use serde::{Deserialize, Serialize, de::DeserializeOwned};
use thiserror::Error;

/// Version of [`ClientMessage`] / [`ServiceReply`]; a mismatch is a rejection, not a crash.
pub const PROTOCOL_VERSION: u32 = 2;

/// A plan order: the engine's request, the sampler settings, and the scenario context.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanOrder {
    pub request: PlanRequest,
    /// Sampler settings for this request; `None` uses the service's `[sampler]` defaults.
    #[serde(with = "json_inside")]
    pub config: Option<Jm2dConfig>,
    /// Width of the model-based variable k the scenario's potential works on.
    pub k_dim: usize,
    /// Opaque scenario context (see [`encode_context`]); only the evaluator decodes it.
    pub context: Vec<u8>,
    /// Unix time in ms after which the answer is of no use (checked before every outer step).
    pub deadline_unix_ms: Option<u64>,
}

impl PlanOrder {
    /// An order with the service's default sampler settings and no deadline.
    pub fn new(request: PlanRequest, k_dim: usize, context: Vec<u8>) -> Self {
        Self {
            request,
            config: None,
            k_dim,
            context,
            deadline_unix_ms: None,
        }
    }

    /// The same order with its own sampler settings.
    pub fn with_config(mut self, config: Jm2dConfig) -> Self {
        self.config = Some(config);
        self
    }
}

/// What a client sends.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ClientMessage {
    Plan(Box<PlanOrder>),
    Status,
    /// Ask the service to shut down cleanly (what [`crate::ServiceProcess`] does on drop).
    Shutdown,
}

/// The wire envelope: version first, so an old client gets a clear rejection.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Envelope<T> {
    pub version: u32,
    pub body: T,
}

/// State of one worker process, as `jm2d-service status` prints it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct WorkerStatus {
    /// "denoiser" or "evaluator".
    pub pool: String,
    pub index: usize,
    pub pid: Option<u32>,
    /// "starting", "idle", "busy", "restarting", "failed" (gave up: see
    /// [`StatusReport::failures`]).
    pub state: String,
    pub restarts: u64,
    pub jobs_done: u64,
}

/// A request the sampler is working on.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct InFlightStatus {
    pub request_id: u64,
    pub seed: u64,
    pub particles: usize,
    pub age_ms: u64,
}

/// Answer to [`ClientMessage::Status`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusReport {
    pub service_name: String,
    pub pid: u32,
    pub x_dim: usize,
    pub cond_dim: usize,
    pub workers: Vec<WorkerStatus>,
    pub in_flight: Vec<InFlightStatus>,
    pub queued_chain_jobs: usize,
    pub queued_pair_jobs: usize,
    pub plans_answered: u64,
    /// Jobs sent again because their worker died (or hung) while running them.
    pub jobs_redispatched: u64,
    /// Requests stopped unanswered because their client was gone: its process died, or it
    /// dropped the request (gave up or cancelled). A passed deadline is answered instead.
    pub requests_cancelled: u64,
    /// Pools that gave up on a worker that never started (command and last stderr line): while
    /// any is listed, every request fails at once with it.
    pub failures: Vec<String>,
    /// The `[sampler]` defaults a request with `config: None` runs with.
    #[serde(with = "json_inside")]
    pub default_config: Option<Jm2dConfig>,
    /// Where the answered plans' time went (summed since the service started).
    pub stages: StageTotals,
}

/// Where the answered plans' time went, summed over `plans` plans, in µs: divide by `plans` for
/// one plan's breakdown. The five stages add up to `total_us`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StageTotals {
    pub plans: u64,
    /// A step's (or check's) work reached the dispatcher → its first job was sent.
    pub queue_wait_us: u64,
    /// First chain job sent → the last chain block's x̂0 rows back.
    pub denoise_us: u64,
    /// Last x̂0 rows back (or, without chains, first pair job sent) → the last log-weights back.
    pub evaluate_us: u64,
    /// The sampler thread's own compute: weights, resampling, model-based candidates, outer steps.
    pub reduce_us: u64,
    /// The rest of the time the sampler thread waited on its works: channels, wake-ups, copies.
    pub ipc_wait_us: u64,
    /// Sampling time of the plans (from the sampler thread taking the request to its reply).
    pub total_us: u64,
    /// Not a stage: the denoiser workers' own wall time on the plans' chain jobs, summed over
    /// jobs (jobs on several workers at once can add up to more than `denoise_us`).
    #[serde(default)]
    pub denoise_busy_us: u64,
    /// Of `denoise_busy_us`, the CPU time of the workers' threads (less when a worker lost its
    /// core mid-job).
    #[serde(default)]
    pub denoise_cpu_us: u64,
    /// The evaluator workers' own wall time on the plans' pair jobs, summed over jobs.
    #[serde(default)]
    pub evaluate_busy_us: u64,
    /// Of `evaluate_busy_us`, the CPU time of the workers' threads.
    #[serde(default)]
    pub evaluate_cpu_us: u64,
}

/// What the service answers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ServiceReply {
    Plan(Box<Plan>),
    /// The request was refused; `reason` names the field and the limit.
    Rejected {
        reason: String,
    },
    /// The deadline passed before the plan was finished.
    DeadlinePassed,
    /// The service could not produce the plan (worker error, shutdown).
    Failed {
        reason: String,
    },
    Status(Box<StatusReport>),
    ShuttingDown,
}

/// Encoding or decoding of a wire message failed.
#[derive(Debug, Error)]
pub enum WireError {
    #[error("encode: {0}")]
    Encode(String),
    #[error("decode: {0}")]
    Decode(String),
    #[error("protocol version {got}, this side speaks {expected}")]
    Version { expected: u32, got: u32 },
}

/// `Jm2dConfig` holds internally tagged enums, which bincode (not self-describing) cannot
/// decode: such fields travel as JSON text inside the bincode message.
mod json_inside {
    use serde::{Deserialize, Deserializer, Serialize, Serializer, de::DeserializeOwned};

    pub fn serialize<T: Serialize, S: Serializer>(v: &Option<T>, s: S) -> Result<S::Ok, S::Error> {
        let text = match v {
            Some(v) => Some(serde_json::to_string(v).map_err(serde::ser::Error::custom)?),
            None => None,
        };
        text.serialize(s)
    }

    pub fn deserialize<'de, T: DeserializeOwned, D: Deserializer<'de>>(
        d: D,
    ) -> Result<Option<T>, D::Error> {
        let text: Option<String> = Option::deserialize(d)?;
        text.map(|t| serde_json::from_str(&t).map_err(serde::de::Error::custom))
            .transpose()
    }
}

/// The most bytes one decoded message or context may claim (64 MiB: a reply for 65 536 particles
/// of 64-D plans is 16 MiB). bincode checks every length prefix against it *before* allocating,
/// so a hostile or corrupted prefix is a decode error instead of a multi-exabyte allocation that
/// aborts the process (found by `client/tests/decoders_fuzz.rs`).
pub const MAX_DECODED_BYTES: usize = 64 << 20;

fn bincode_config() -> impl bincode::config::Config {
    bincode::config::standard().with_limit::<MAX_DECODED_BYTES>()
}

/// Encodes `body` in an [`Envelope`] of the current protocol version.
pub fn encode<T: Serialize>(body: &T) -> Result<Vec<u8>, WireError> {
    let env = Envelope {
        version: PROTOCOL_VERSION,
        body,
    };
    bincode::serde::encode_to_vec(&env, bincode_config())
        .map_err(|e| WireError::Encode(e.to_string()))
}

/// Decodes an [`Envelope`], refusing another protocol version.
pub fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, WireError> {
    // The version is the envelope's first field: read it alone first so that a newer body
    // layout is reported as a version mismatch rather than as garbage.
    let (version, _): (u32, usize) = bincode::serde::decode_from_slice(bytes, bincode_config())
        .map_err(|e| WireError::Decode(e.to_string()))?;
    if version != PROTOCOL_VERSION {
        return Err(WireError::Version {
            expected: PROTOCOL_VERSION,
            got: version,
        });
    }
    let (env, _): (Envelope<T>, usize) = bincode::serde::decode_from_slice(bytes, bincode_config())
        .map_err(|e| WireError::Decode(e.to_string()))?;
    Ok(env.body)
}

/// Magic of a scenario context: "JM2C".
const CONTEXT_MAGIC: [u8; 4] = *b"JM2C";

/// Encodes a scenario context as magic, `version` (the scenario's own schema version) and the
/// bincode body. The sampler never looks inside.
pub fn encode_context<T: Serialize>(version: u32, ctx: &T) -> Result<Vec<u8>, WireError> {
    let mut out = CONTEXT_MAGIC.to_vec();
    out.extend_from_slice(&version.to_le_bytes());
    let body = bincode::serde::encode_to_vec(ctx, bincode_config())
        .map_err(|e| WireError::Encode(e.to_string()))?;
    out.extend_from_slice(&body);
    Ok(out)
}

/// Decodes a context written by [`encode_context`], refusing another schema version; the error is
/// a [`PotentialError::Context`] so an evaluator can return it as is.
pub fn decode_context<T: DeserializeOwned>(
    expected_version: u32,
    bytes: &[u8],
) -> Result<T, PotentialError> {
    if bytes.len() < 8 || bytes[..4] != CONTEXT_MAGIC {
        return Err(PotentialError::Context(
            "not a JM2D scenario context (magic `JM2C` missing)".into(),
        ));
    }
    let mut v = [0u8; 4];
    v.copy_from_slice(&bytes[4..8]);
    let version = u32::from_le_bytes(v);
    if version != expected_version {
        return Err(PotentialError::Context(format!(
            "context schema version {version}, this evaluator reads version {expected_version}"
        )));
    }
    let (ctx, used): (T, usize) = bincode::serde::decode_from_slice(&bytes[8..], bincode_config())
        .map_err(|e| PotentialError::Context(e.to_string()))?;
    if used != bytes.len() - 8 {
        return Err(PotentialError::Context(format!(
            "{} trailing bytes after the context",
            bytes.len() - 8 - used
        )));
    }
    Ok(ctx)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_round_trip_and_versions_are_checked() {
        let msg = ClientMessage::Plan(Box::new(PlanOrder {
            request: PlanRequest {
                seed: 7,
                particles: 2,
                cond: vec![0.5, -1.0],
            },
            config: Some(Jm2dConfig::default()),
            k_dim: 2,
            context: vec![1, 2, 3],
            deadline_unix_ms: Some(5),
        }));
        let bytes = encode(&msg).unwrap();
        assert_eq!(decode::<ClientMessage>(&bytes).unwrap(), msg);
        let mut other = bytes.clone();
        other[0] = 9; // varint version 9
        assert!(matches!(
            decode::<ClientMessage>(&other),
            Err(WireError::Version { got: 9, .. })
        ));
    }

    #[test]
    fn context_envelope_checks_magic_version_and_trailing_bytes() {
        let bytes = encode_context(3, &(1.5f64, vec![2u32, 4])).unwrap();
        let back: (f64, Vec<u32>) = decode_context(3, &bytes).unwrap();
        assert_eq!(back, (1.5, vec![2, 4]));
        assert!(decode_context::<(f64, Vec<u32>)>(4, &bytes).is_err());
        assert!(decode_context::<(f64, Vec<u32>)>(3, &bytes[1..]).is_err());
        let mut long = bytes.clone();
        long.push(0);
        assert!(decode_context::<(f64, Vec<u32>)>(3, &long).is_err());
    }
}
