//! Baselines expressed with the same engine (each a configuration of the same pieces, not a fork):
//! - [`sample_planner`]: the planner alone (plain reverse diffusion, no potential);
//! - [`conditional`]: conditional generation (Cor. 1: JM2D with no k);
//! - [`mbd_given_x`]: model-based diffusion over k for a fixed plan (MBD);
//! - [`sequential`]: x ~ p_θ, then k | x by MBD (RAIL-style post-hoc);
//! - [`gibbs`]: alternate x | k (conditional generation) and k | x (MBD), whole runs at a time;
//! - [`gibbs_per_step`]: alternate x | k and k | x at every diffusion level (the released Donut code);
//! - [`projected`]: plain reverse diffusion with a projection after every step (Christopher et al.).

mod gibbs_step;
mod projection;

pub use gibbs_step::gibbs_per_step;
pub use projection::{Projection, projected};

use rayon::prelude::*;

use crate::backend::InProcessBackend;
use crate::chain::{ChainScratch, ChainSpec, CleanEstimator, denoise_rows, scale_noise};
use crate::denoiser::{Denoiser, NoPlanner};
use crate::error::{ConfigError, SampleError, check_finite};
use crate::potential::{FixedK, FixedX, Potential};
use crate::rng::{Lane, derive_seed, fill_normal, stream};
use crate::sampler::{Jm2dConfig, Jm2dSampler, Plan, PlanRequest, RepairKind};

/// Settings of plain reverse diffusion with the planner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlainSettings {
    pub steps: usize,
    pub eta: f64,
    pub clip: Option<f32>,
    /// Scale of the initial noise and of each step's noise ([`Jm2dConfig::noise_scale`]).
    pub noise_scale: f64,
}

impl From<&Jm2dConfig> for PlainSettings {
    fn from(c: &Jm2dConfig) -> Self {
        Self {
            steps: c.steps,
            eta: c.inner_eta,
            clip: c.clip_x,
            noise_scale: c.noise_scale,
        }
    }
}

pub(crate) fn plain_spec<D: Denoiser + ?Sized>(
    d: &D,
    s: PlainSettings,
) -> Result<ChainSpec, ConfigError> {
    Ok(ChainSpec {
        schedule: d.train_schedule().strided(s.steps)?,
        substeps: 1,
        estimator: CleanEstimator::FullChain,
        eta: s.eta,
        stride: 1,
        clip: s.clip,
        noise_scale: s.noise_scale,
    })
}

/// `particles` plans from the planner alone (B × x_dim), particle b from its own streams.
pub fn sample_planner<D: Denoiser + ?Sized>(
    denoiser: &D,
    settings: PlainSettings,
    seed: u64,
    particles: usize,
    cond: &[f32],
) -> Result<Vec<f32>, SampleError> {
    projected(
        denoiser,
        &projection::Identity,
        settings,
        seed,
        particles,
        cond,
    )
}

/// Conditional generation (Cor. 1): JM2D with a potential over x only.
pub fn conditional<D: Denoiser + ?Sized, P: Potential + ?Sized>(
    denoiser: &D,
    potential: &P,
    config: &Jm2dConfig,
    req: &PlanRequest,
) -> Result<Plan, SampleError> {
    if potential.k_dim() != 0 {
        return Err(ConfigError::Unsupported {
            field: "potential",
            reason: "conditional generation needs a potential with k of width 0".into(),
        }
        .into());
    }
    let backend = InProcessBackend::new(denoiser, potential, config.chain_block);
    Jm2dSampler::new(backend, without_k(config))?.sample(req)
}

/// `config` for a run with no model-based variable: one (empty) k candidate, nothing to refine.
pub(crate) fn without_k(config: &Jm2dConfig) -> Jm2dConfig {
    Jm2dConfig {
        n_k: 1,
        k_per_x: false,
        k_refine: None,
        clip_k_box: None,
        ..config.clone()
    }
}

/// Model-based diffusion over k for the fixed plan `x` (x_dim values): one k (k_dim values) and
/// its log-weight. Uses `config`'s I, N_K, k schedule and repair.
pub fn mbd_given_x<P: Potential + ?Sized>(
    potential: &P,
    x: &[f32],
    config: &Jm2dConfig,
    seed: u64,
) -> Result<(Vec<f32>, f64, RepairKind), SampleError> {
    if x.len() != potential.x_dim() {
        return Err(ConfigError::DimensionMismatch {
            field: "x",
            expected: potential.x_dim(),
            got: x.len(),
        }
        .into());
    }
    check_finite("x", x)?;
    let fixed = FixedX {
        inner: potential,
        x: x.to_vec(),
    };
    let none = NoPlanner::default();
    let backend = InProcessBackend::new(&none, &fixed, config.chain_block);
    let mut sampler = Jm2dSampler::new(
        backend,
        Jm2dConfig {
            n_chains: 1,
            // One (empty) plan candidate: own k candidates per plan candidate are the shared ones.
            k_per_x: false,
            ..config.clone()
        },
    )?;
    let plan = sampler.sample(&PlanRequest {
        seed,
        particles: 1,
        cond: vec![],
    })?;
    Ok((plan.k, plan.log_weight[0], plan.repair[0]))
}

/// Sequential (RAIL-style): x ~ p_θ for every particle, then k | x by MBD, per particle.
pub fn sequential<D: Denoiser + ?Sized, P: Potential + ?Sized>(
    denoiser: &D,
    potential: &P,
    config: &Jm2dConfig,
    req: &PlanRequest,
) -> Result<Plan, SampleError> {
    let x = sample_planner(denoiser, config.into(), req.seed, req.particles, &req.cond)?;
    k_given_x(potential, config, req, x, 0)
}

/// k | x for each row of `x` (B × x_dim) by MBD, as a [`Plan`].
fn k_given_x<P: Potential + ?Sized>(
    potential: &P,
    config: &Jm2dConfig,
    req: &PlanRequest,
    x: Vec<f32>,
    round: u64,
) -> Result<Plan, SampleError> {
    let (xd, kd) = (potential.x_dim(), potential.k_dim());
    let results: Vec<_> = (0..req.particles)
        .into_par_iter()
        .map(|b| {
            mbd_given_x(
                potential,
                &x[b * xd..(b + 1) * xd],
                config,
                derive_seed(req.seed, (round << 32) | b as u64),
            )
        })
        .collect::<Result<_, _>>()?;
    let mut k = Vec::with_capacity(req.particles * kd);
    let mut log_weight = Vec::with_capacity(req.particles);
    let mut repair = Vec::with_capacity(req.particles);
    for (kb, lw, r) in results {
        k.extend_from_slice(&kb);
        log_weight.push(lw);
        repair.push(r);
    }
    Ok(Plan {
        x_dim: xd,
        k_dim: kd,
        x,
        k,
        log_weight,
        repair,
        steps: vec![],
    })
}

/// Gibbs: start from [`sequential`], then `rounds` times x | k (conditional generation with k
/// fixed) followed by k | x (MBD), per particle.
pub fn gibbs<D: Denoiser + ?Sized, P: Potential + ?Sized>(
    denoiser: &D,
    potential: &P,
    config: &Jm2dConfig,
    req: &PlanRequest,
    rounds: usize,
) -> Result<Plan, SampleError> {
    let mut plan = sequential(denoiser, potential, config, req)?;
    let (xd, kd) = (potential.x_dim(), potential.k_dim());
    for round in 1..=rounds as u64 {
        let x: Vec<Vec<f32>> = (0..req.particles)
            .into_par_iter()
            .map(|b| {
                let fixed = FixedK {
                    inner: potential,
                    k: plan.k[b * kd..(b + 1) * kd].to_vec(),
                };
                let sub = PlanRequest {
                    seed: derive_seed(req.seed, (round << 40) | b as u64),
                    particles: 1,
                    cond: req.cond.clone(),
                };
                let backend = InProcessBackend::new(denoiser, &fixed, config.chain_block);
                // Sequentially inside the particle: the outer loop is already parallel.
                let p = Jm2dSampler::new(backend, without_k(config))?.sample(&sub)?;
                Ok::<_, SampleError>(p.x)
            })
            .collect::<Result<_, _>>()?;
        let x: Vec<f32> = x.concat();
        debug_assert_eq!(x.len(), req.particles * xd);
        plan = k_given_x(potential, config, req, x, round)?;
    }
    Ok(plan)
}

/// Shared by [`sample_planner`] and [`projected`]: plain reverse diffusion of `particles` rows.
pub(crate) fn reverse_particles<D: Denoiser + ?Sized>(
    denoiser: &D,
    spec: &ChainSpec,
    seed: u64,
    particles: usize,
    cond: &[f32],
    after_step: &(dyn Fn(usize, &mut [f32]) + Sync),
) -> Result<Vec<f32>, SampleError> {
    let xd = denoiser.x_dim();
    if cond.len() != denoiser.cond_dim() {
        return Err(ConfigError::DimensionMismatch {
            field: "cond",
            expected: denoiser.cond_dim(),
            got: cond.len(),
        }
        .into());
    }
    check_finite("cond", cond)?;
    let steps = spec.schedule.steps();
    let mut x = vec![0.0f32; particles * xd];
    if xd == 0 {
        return Ok(x);
    }
    x.par_chunks_mut(xd).enumerate().try_for_each_init(
        ChainScratch::default,
        |scratch, (b, row)| {
            let mut rngs = vec![stream(seed, steps + 1, b, Lane::Baseline(0))];
            fill_normal(&mut rngs[0], row);
            scale_noise(row, spec.noise_scale);
            denoise_rows(
                denoiser,
                spec,
                steps,
                0,
                1,
                row,
                cond,
                &mut rngs,
                scratch,
                &mut |level, xs| {
                    after_step(level, xs);
                    Ok(())
                },
            )
        },
    )?;
    Ok(x)
}
