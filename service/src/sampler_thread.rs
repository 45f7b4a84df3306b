//! Sampler threads: each runs one request at a time through `Jm2dSampler<ServiceBackend>`.

use std::sync::mpsc::{Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use iceoryx2::prelude::*;
use jm2d_client::Limits;
use jm2d_client::ipc::{ChainLayout, IpcError, Names, PairLayout, SpinPoll, event_open, ipc_err};
use jm2d_client::proto::ServiceReply;
use jm2d_shared::{Jm2dConfig, Jm2dSampler, SampleError};
use tracing::{info, info_span, warn};

use crate::backend::{BackendError, ServiceBackend, ThreadLink, WorkLink};
use crate::dispatch::messages::{PlanJob, PlanStages, ToDispatcher};

/// Checks a request against the service's limits (what every job message of it will be checked
/// against too); the reason names the field and the limit.
pub fn check_limits(cfg: &Jm2dConfig, job: &PlanJob, limits: &Limits) -> Result<(), String> {
    let o = &job.order;
    let over = |field: &str, v: usize, max: usize| {
        if v > max {
            Err(format!("`{field}` = {v} is over the service limit {max}"))
        } else {
            Ok(())
        }
    };
    over("particles", o.request.particles, limits.max_particles)?;
    over("n_chains", cfg.n_chains, limits.max_chains)?;
    over("chain_block", cfg.chain_block, limits.max_chains)?;
    over("n_k", cfg.n_k, limits.max_n_k)?;
    over("steps", cfg.steps, limits.max_steps)?;
    over("k_dim", o.k_dim, limits.max_dim)?;
    over("context", o.context.len(), limits.max_context_bytes)?;
    let (xd, cd, kd) = (job.info.x_dim, job.info.cond_dim, o.k_dim);
    // A chain job has at most `chain_block` rows of the B × N chain matrix (spanning at most
    // ⌈rows / N⌉ + 1 particles); a pair job has one particle's share of them.
    let particles = o.request.particles.max(1);
    let rows = cfg.chain_block.min(cfg.n_chains.saturating_mul(particles));
    let block = rows.min(cfg.n_chains);
    let x_rows = (rows.div_ceil(cfg.n_chains.max(1)) + 1).min(particles);
    let levels = cfg.steps * cfg.inner_substeps.max(1) + 1;
    let chain_req = ChainLayout::new(levels, x_rows * xd, cd).total;
    let pair_req = PairLayout::new(o.context.len(), block * xd, cfg.n_k * kd).total;
    let replies = [rows * xd * 4, block * cfg.n_k * 8];
    let biggest = chain_req.max(pair_req).max(replies[0]).max(replies[1]);
    over(
        "chain_block × (x_dim, n_k) job size in bytes (limits.max_request_bytes)",
        biggest,
        limits.max_request_bytes,
    )?;
    Ok(())
}

/// Runs one request; every outcome becomes a reply. `stages` gets where its time went.
pub fn run_plan<L: WorkLink>(
    link: &mut L,
    job: PlanJob,
    limits: &Limits,
    stages: &mut PlanStages,
) -> ServiceReply {
    let start = Instant::now();
    let span = info_span!(
        "request",
        id = job.request_id,
        seed = job.order.request.seed
    );
    let _e = span.enter();
    let cfg = job
        .order
        .config
        .clone()
        .unwrap_or_else(|| job.defaults.clone());
    if let Err(reason) = check_limits(&cfg, &job, limits) {
        return ServiceReply::Rejected { reason };
    }
    let backend = ServiceBackend::new(
        link,
        job.request_id,
        &job.info,
        job.order.k_dim,
        cfg.chain_block,
        job.order.context.clone(),
        job.deadline,
    );
    let mut sampler = match Jm2dSampler::new(backend, cfg) {
        Ok(s) => s,
        Err(e) => {
            return ServiceReply::Rejected {
                reason: e.to_string(),
            };
        }
    };
    let result = sampler.sample(&job.order.request);
    let (waited, works) = sampler.backend_mut().waited();
    *stages = PlanStages {
        total: start.elapsed(),
        waited,
        works,
    };
    match result {
        Ok(plan) => ServiceReply::Plan(Box::new(plan)),
        Err(SampleError::Config(e)) => ServiceReply::Rejected {
            reason: e.to_string(),
        },
        Err(SampleError::Backend(e)) => match e.downcast_ref::<BackendError>() {
            Some(BackendError::Deadline) => ServiceReply::DeadlinePassed,
            Some(BackendError::Rejected(m)) => ServiceReply::Rejected { reason: m.clone() },
            Some(BackendError::Disconnected) => ServiceReply::ShuttingDown,
            Some(other) => ServiceReply::Failed {
                reason: other.to_string(),
            },
            None => ServiceReply::Failed {
                reason: e.to_string(),
            },
        },
        Err(e) => ServiceReply::Failed {
            reason: e.to_string(),
        },
    }
}

/// [`run_plan`], with a panic in the engine costing one request (a failed reply), not its
/// thread; failures are logged here (a cancelled request by the dispatcher).
pub fn run_guarded<L: WorkLink>(
    link: &mut L,
    job: PlanJob,
    limits: &Limits,
) -> (ServiceReply, PlanStages) {
    let request_id = job.request_id;
    let mut stages = PlanStages::default();
    let reply = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        run_plan(link, job, limits, &mut stages)
    }))
    .unwrap_or_else(|p| ServiceReply::Failed {
        reason: format!(
            "the sampler panicked: {}",
            p.downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| p.downcast_ref::<&str>().copied())
                .unwrap_or("(no message)")
        ),
    });
    if let ServiceReply::Failed { reason } = &reply
        && *reason != BackendError::Cancelled.to_string()
    {
        warn!(request_id, %reason, "plan failed");
    }
    (reply, stages)
}

/// The body of a sampler thread: take requests until the dispatcher closes the queue.
pub fn sampler_thread(
    index: usize,
    names: Names,
    jobs: Arc<Mutex<Receiver<PlanJob>>>,
    tx: Sender<ToDispatcher>,
    limits: Limits,
    spin: SpinPoll,
) -> Result<(), IpcError> {
    // Own node and notifier: iceoryx2 `ipc` ports are bound to their thread.
    let node =
        jm2d_client::ipc::create_node("create sampler-thread node", SignalHandlingMode::Disabled)?;
    let wake = event_open(&node, &names.sampler_events()?)?
        .ok_or_else(|| IpcError::protocol("sampler thread", "sampler event service missing"))?
        .notifier_builder()
        .create()
        .map_err(ipc_err("create sampler-thread notifier"))?;
    let mut link = ThreadLink { tx, wake, spin };
    loop {
        let job = {
            let Ok(rx) = jobs.lock() else {
                break;
            };
            match rx.recv() {
                Ok(j) => j,
                Err(_) => break,
            }
        };
        let request_id = job.request_id;
        let (reply, stages) = run_guarded(&mut link, job, &limits);
        if link
            .send(ToDispatcher::PlanDone {
                request_id,
                reply: Box::new(reply),
                stages,
            })
            .is_err()
        {
            break;
        }
    }
    info!(index, "sampler thread exits");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dispatch::messages::ModelInfo;
    use jm2d_client::{PlanOrder, ServiceConfig};
    use jm2d_shared::{NoiseSchedule, PlanRequest};

    fn job(particles: usize, ctx: usize) -> PlanJob {
        PlanJob {
            request_id: 1,
            order: Box::new(PlanOrder {
                request: PlanRequest {
                    seed: 0,
                    particles,
                    cond: vec![],
                },
                config: None,
                k_dim: 2,
                context: vec![0; ctx],
                deadline_unix_ms: None,
            }),
            info: ModelInfo {
                x_dim: 64,
                cond_dim: 10,
                schedule: NoiseSchedule::cosine(100).unwrap(),
                min_split_rows: 32,
            },
            defaults: Jm2dConfig::default(),
            deadline: None,
        }
    }

    #[test]
    fn limits_name_the_field_and_the_limit() {
        let limits = Limits::default();
        let cfg = Jm2dConfig::default();
        assert!(check_limits(&cfg, &job(1, 10), &limits).is_ok());
        let e = check_limits(&cfg, &job(limits.max_particles + 1, 10), &limits).unwrap_err();
        assert!(e.contains("particles") && e.contains("256"), "{e}");
        let e = check_limits(&cfg, &job(1, limits.max_context_bytes + 1), &limits).unwrap_err();
        assert!(e.contains("context"), "{e}");
        let small = Limits {
            max_request_bytes: 1000,
            ..Limits::default()
        };
        let e = check_limits(&cfg, &job(1, 10), &small).unwrap_err();
        assert!(e.contains("max_request_bytes"), "{e}");
    }

    #[test]
    fn the_example_config_parses_and_validates() {
        let cfg: ServiceConfig = toml::from_str(include_str!("../service.example.toml")).unwrap();
        cfg.validate().unwrap();
        assert_eq!(cfg.sampler.steps, 25);
        assert_eq!(cfg.denoiser.command[1], "denoiser-worker");
    }
}
