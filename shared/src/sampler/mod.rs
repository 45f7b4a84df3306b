//! The JM2D joint reverse diffusion (paper Alg. 1 with Alg. 2 candidates; DESIGN §2).

mod config;
mod reduce;

pub use config::{Jm2dConfig, MAX_CANDIDATES, MAX_PARTICLES, MAX_STEPS};
pub use reduce::{Reduced, weighted_estimates};

use serde::{Deserialize, Serialize};
use tracing::{debug, info_span, warn};

use crate::backend::{StepBackend, StepInput};
use crate::chain::ChainSpec;
use crate::error::{ConfigError, SampleError, check_finite, check_range};
use crate::reverse::{ddim_sigma, ddim_update};
use crate::rng::{Lane, fill_normal, stream};
use crate::schedule::SamplingSchedule;

/// One plan request: B particles sampled jointly, all under the same condition.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanRequest {
    /// Seed of every random stream of the run.
    pub seed: u64,
    /// Number of joint samples B.
    pub particles: usize,
    /// Planner condition (cond_dim values: e.g. last two observations and the goal, normalised).
    pub cond: Vec<f32>,
}

/// How a final sample with V = 0 was handled (DESIGN §2 step 5): never hidden.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum RepairKind {
    /// The joint sample was feasible as it came out of the diffusion.
    None,
    /// x_0 kept; k replaced by the best feasible of the last step's k̂0 candidates for it.
    BestK,
    /// Replaced by the best feasible candidate pair (x̂0_j, k̂0_l) of the last step ("rejection").
    BestPair,
    /// Still infeasible: no feasible pair was found. The sample is returned as it is.
    Failed,
}

/// What one outer step's weights looked like, over the particles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepDiagnostics {
    /// Outer level i.
    pub step: usize,
    pub ess_mean: f64,
    pub ess_min: f64,
    /// Mean share of feasible pairs.
    pub feasible_share: f64,
    /// Particles whose pairs were all infeasible (uniform weights were used).
    pub fallback_particles: usize,
}

/// The result of a run: B joint samples with their final log-weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    pub x_dim: usize,
    pub k_dim: usize,
    /// Plans x_0, B × x_dim (in the planner's normalised units).
    pub x: Vec<f32>,
    /// Model-based variables k_0, B × k_dim.
    pub k: Vec<f32>,
    /// ℓ(x_0, k_0) = log V + log p0(k) of each returned sample (−∞: infeasible).
    pub log_weight: Vec<f64>,
    pub repair: Vec<RepairKind>,
    pub steps: Vec<StepDiagnostics>,
}

impl Plan {
    /// Whether sample b is feasible (V > 0).
    pub fn feasible(&self, b: usize) -> bool {
        self.log_weight[b].is_finite()
    }
    pub fn particles(&self) -> usize {
        self.log_weight.len()
    }
    pub fn x_row(&self, b: usize) -> &[f32] {
        &self.x[b * self.x_dim..(b + 1) * self.x_dim]
    }
    pub fn k_row(&self, b: usize) -> &[f32] {
        &self.k[b * self.k_dim..(b + 1) * self.k_dim]
    }
    /// Steps, over the run, in which some particle fell back to uniform weights.
    pub fn fallback_steps(&self) -> usize {
        self.steps
            .iter()
            .filter(|s| s.fallback_particles > 0)
            .count()
    }
}

/// The JM2D sampler over any [`StepBackend`] (in-process rayon, or the IPC service).
#[derive(Debug)]
pub struct Jm2dSampler<B> {
    backend: B,
    config: Jm2dConfig,
    x_schedule: SamplingSchedule,
    k_schedule: SamplingSchedule,
}

impl<B: StepBackend> Jm2dSampler<B> {
    /// Validates `config` against the backend's dimensions.
    pub fn new(backend: B, config: Jm2dConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        if backend.x_dim() == 0 && config.n_chains != 1 {
            return Err(ConfigError::Unsupported {
                field: "n_chains",
                reason: format!(
                    "must be 1 when there is no plan variable (x has width 0), got {}",
                    config.n_chains
                ),
            });
        }
        if backend.k_dim() == 0 && config.n_k != 1 {
            return Err(ConfigError::Unsupported {
                field: "n_k",
                reason: format!(
                    "must be 1 when there is no model-based variable (k has width 0), got {}",
                    config.n_k
                ),
            });
        }
        let x_schedule = backend.train_schedule().strided(config.steps)?;
        let k_schedule =
            SamplingSchedule::mbd(config.steps, config.k_beta_start, config.k_beta_end)?;
        Ok(Self {
            backend,
            config,
            x_schedule,
            k_schedule,
        })
    }

    pub fn config(&self) -> &Jm2dConfig {
        &self.config
    }

    pub fn backend_mut(&mut self) -> &mut B {
        &mut self.backend
    }

    /// The spec every chain job of this sampler carries.
    pub fn chain_spec(&self) -> ChainSpec {
        ChainSpec {
            schedule: self.x_schedule.clone(),
            estimator: self.config.estimator,
            eta: self.config.inner_eta,
            stride: self.config.inner_stride,
            clip: self.config.clip_x,
        }
    }

    /// Checks a request against the configuration and the backend; names the bad field.
    pub fn validate_request(&self, req: &PlanRequest) -> Result<(), ConfigError> {
        check_range("particles", req.particles as f64, 1.0, MAX_PARTICLES as f64)?;
        if req.cond.len() != self.backend.cond_dim() {
            return Err(ConfigError::DimensionMismatch {
                field: "cond",
                expected: self.backend.cond_dim(),
                got: req.cond.len(),
            });
        }
        check_finite("cond", &req.cond)?;
        let needed =
            self.config
                .buffer_bytes(req.particles, self.backend.x_dim(), self.backend.k_dim());
        if needed > self.config.max_buffer_bytes {
            return Err(ConfigError::MemoryLimit {
                needed,
                limit: self.config.max_buffer_bytes,
            });
        }
        Ok(())
    }

    /// Runs the joint reverse diffusion for `req`.
    pub fn sample(&mut self, req: &PlanRequest) -> Result<Plan, SampleError> {
        self.validate_request(req)?;
        let span = info_span!("plan", seed = req.seed, particles = req.particles);
        let _enter = span.enter();
        let (xd, kd) = (self.backend.x_dim(), self.backend.k_dim());
        let (bsz, n, nk) = (req.particles, self.config.n_chains, self.config.n_k);
        let steps = self.config.steps;
        let spec = self.chain_spec();

        // y_I ~ N(0, I), from each particle's Init stream: x first, then k.
        let mut x = vec![0.0f32; bsz * xd];
        let mut k = vec![0.0f32; bsz * kd];
        for b in 0..bsz {
            let mut rng = stream(req.seed, steps + 1, b, Lane::Init);
            fill_normal(&mut rng, &mut x[b * xd..(b + 1) * xd]);
            fill_normal(&mut rng, &mut k[b * kd..(b + 1) * kd]);
        }
        let mut x_hat = vec![0.0f32; bsz * n * xd];
        let mut k_hat = vec![0.0f32; bsz * nk * kd];
        let mut log_w = vec![0.0f64; bsz * n * nk];
        let mut diagnostics = Vec::with_capacity(steps);
        let mut best_pairs = vec![None; bsz];
        let mut x_bar = vec![0.0f64; xd];
        let mut k_bar = vec![0.0f64; kd];
        let mut x_bar_f = vec![0.0f32; xd];
        let mut eps = vec![0.0f32; xd];
        let mut z = vec![0.0f32; xd];

        for i in (1..=steps).rev() {
            let _step = info_span!("outer_step", i).entered();
            let (ax, ax_prev) = (self.x_schedule.alpha(i), self.x_schedule.alpha(i - 1));
            let (ak, ak_prev) = (self.k_schedule.alpha(i), self.k_schedule.alpha(i - 1));

            // Alg. 2, model-based half: k̂0 ~ N(k_i/√ᾱk_i, (1/ᾱk_i − 1) I).
            let (k_scale, k_std) = (1.0 / ak.sqrt(), (1.0 / ak - 1.0).max(0.0).sqrt());
            for b in 0..bsz {
                let mut rng = stream(req.seed, i, b, Lane::KCandidates);
                let block = &mut k_hat[b * nk * kd..(b + 1) * nk * kd];
                fill_normal(&mut rng, block);
                let kb = &k[b * kd..(b + 1) * kd];
                for (c, v) in block.iter_mut().enumerate() {
                    *v = (kb[c % kd.max(1)] as f64 * k_scale + k_std * *v as f64) as f32;
                }
            }

            let input = StepInput {
                seed: req.seed,
                step: i,
                particles: bsz,
                n_chains: n,
                n_k: nk,
                x_noisy: &x,
                cond: &req.cond,
                k_hat: &k_hat,
            };
            self.backend
                .candidates(&spec, &input, &mut x_hat, &mut log_w)?;

            let mut diag = StepDiagnostics {
                step: i,
                ess_mean: 0.0,
                ess_min: f64::INFINITY,
                feasible_share: 0.0,
                fallback_particles: 0,
            };
            let sigma = ddim_sigma(ax, ax_prev, self.config.eta);
            for b in 0..bsz {
                let red = weighted_estimates(
                    &log_w[b * n * nk..(b + 1) * n * nk],
                    n,
                    nk,
                    &x_hat[b * n * xd..(b + 1) * n * xd],
                    xd,
                    &k_hat[b * nk * kd..(b + 1) * nk * kd],
                    kd,
                    &mut x_bar,
                    &mut k_bar,
                );
                diag.ess_mean += red.ess / bsz as f64;
                diag.ess_min = diag.ess_min.min(red.ess);
                diag.feasible_share += red.feasible_share / bsz as f64;
                diag.fallback_particles += red.fell_back as usize;
                best_pairs[b] = red.best_pair;

                // DDIM form of Eq. (2) in x: ε̂ = (x_i − √ᾱ x̄0)/√(1−ᾱ).
                let xb = &mut x[b * xd..(b + 1) * xd];
                for ((e, xv), m) in eps.iter_mut().zip(xb.iter()).zip(&x_bar) {
                    *e = ((*xv as f64 - ax.sqrt() * m) / (1.0 - ax).sqrt()) as f32;
                }
                for (o, m) in x_bar_f.iter_mut().zip(&x_bar) {
                    *o = *m as f32;
                }
                if sigma > 0.0 {
                    fill_normal(&mut stream(req.seed, i, b, Lane::OuterNoise), &mut z);
                } else {
                    z.iter_mut().for_each(|v| *v = 0.0);
                }
                ddim_update(xb, &x_bar_f, &eps, ax_prev, sigma, &z);
                // MBD-style deterministic update in k.
                for (kv, m) in k[b * kd..(b + 1) * kd].iter_mut().zip(&k_bar) {
                    *kv = (ak_prev.sqrt() * m) as f32;
                }
            }
            if diag.fallback_particles > 0 {
                debug!(
                    step = i,
                    particles = diag.fallback_particles,
                    "all pairs infeasible: uniform weights"
                );
            }
            diagnostics.push(diag);
        }

        // Step 5: the final potential of each returned sample, and repair where it is 0.
        let mut log_weight = vec![0.0f64; bsz];
        let mut repair = vec![RepairKind::None; bsz];
        for b in 0..bsz {
            let mut one = [0.0f64];
            self.backend.evaluate(
                &x[b * xd..(b + 1) * xd],
                1,
                &k[b * kd..(b + 1) * kd],
                1,
                &mut one,
            )?;
            log_weight[b] = one[0];
        }
        if self.config.repair {
            for b in 0..bsz {
                if log_weight[b].is_finite() {
                    continue;
                }
                // Best feasible k̂0 for the plan we have: one model-based step, x kept.
                let ks = &k_hat[b * nk * kd..(b + 1) * nk * kd];
                let mut row = vec![0.0f64; nk];
                self.backend
                    .evaluate(&x[b * xd..(b + 1) * xd], 1, ks, nk, &mut row)?;
                let best = row
                    .iter()
                    .enumerate()
                    .filter(|(_, v)| v.is_finite())
                    .max_by(|a, b| a.1.total_cmp(b.1));
                if let Some((l, v)) = best {
                    k[b * kd..(b + 1) * kd].copy_from_slice(&ks[l * kd..(l + 1) * kd]);
                    log_weight[b] = *v;
                    repair[b] = RepairKind::BestK;
                } else if let Some((j, l)) = best_pairs[b] {
                    x[b * xd..(b + 1) * xd]
                        .copy_from_slice(&x_hat[(b * n + j) * xd..(b * n + j + 1) * xd]);
                    k[b * kd..(b + 1) * kd].copy_from_slice(&ks[l * kd..(l + 1) * kd]);
                    log_weight[b] = log_w[(b * n + j) * nk + l];
                    repair[b] = RepairKind::BestPair;
                } else {
                    repair[b] = RepairKind::Failed;
                    warn!(
                        particle = b,
                        "no feasible pair found: returning an infeasible sample"
                    );
                }
            }
        }
        Ok(Plan {
            x_dim: xd,
            k_dim: kd,
            x,
            k,
            log_weight,
            repair,
            steps: diagnostics,
        })
    }
}
