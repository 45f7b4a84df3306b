//! The JM2D joint reverse diffusion (paper Alg. 1 with Alg. 2 candidates; DESIGN §2).

mod config;
mod reduce;

pub use config::{Jm2dConfig, MAX_CANDIDATES, MAX_PARTICLES, MAX_STEPS};
pub use reduce::{Reduced, weighted_estimates};

use serde::{Deserialize, Serialize};
use tracing::{debug, info_span};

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

/// Per-step candidate buffers of one request.
#[derive(Debug)]
struct StepBuffers {
    /// Particles B the buffers are sized for.
    particles: usize,
    /// B × N × x_dim
    x_hat: Vec<f32>,
    /// B × N_K × k_dim
    k_hat: Vec<f32>,
    /// B × N × N_K
    log_w: Vec<f64>,
}

impl StepBuffers {
    fn new(c: &Jm2dConfig, bsz: usize, xd: usize, kd: usize) -> Self {
        Self {
            particles: bsz,
            x_hat: vec![0.0; bsz * c.n_chains * xd],
            k_hat: vec![0.0; bsz * c.n_k * kd],
            log_w: vec![0.0; bsz * c.n_chains * c.n_k],
        }
    }
}

/// The JM2D sampler over any [`StepBackend`] (in-process rayon, or the IPC service).
#[derive(Debug)]
pub struct Jm2dSampler<B> {
    backend: B,
    config: Jm2dConfig,
    x_schedule: SamplingSchedule,
    k_schedule: SamplingSchedule,
    inner_schedule: SamplingSchedule,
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
        let inner_levels = config.steps * config.inner_substeps;
        if inner_levels > backend.train_schedule().train_steps() {
            return Err(ConfigError::OutOfRange {
                field: "inner_substeps",
                value: config.inner_substeps as f64,
                min: 1.0,
                max: (backend.train_schedule().train_steps() / config.steps) as f64,
            });
        }
        let inner_schedule = backend.train_schedule().strided(inner_levels)?;
        let k_schedule =
            SamplingSchedule::mbd(config.steps, config.k_beta_start, config.k_beta_end)?;
        Ok(Self {
            backend,
            config,
            x_schedule,
            k_schedule,
            inner_schedule,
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
            schedule: self.inner_schedule.clone(),
            substeps: self.config.inner_substeps,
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

    /// Draws the N_K model-based candidates of every particle for level `i` (Alg. 2):
    /// k̂0 ~ N(k_i/√ᾱk_i, (1/ᾱk_i − 1) I), from stream (seed, i, b, KCandidates). k: B × k_dim,
    /// k_hat: B × N_K × k_dim.
    fn draw_k_candidates(&self, seed: u64, i: usize, k: &[f32], k_hat: &mut [f32]) {
        let (kd, nk) = (self.backend.k_dim(), self.config.n_k);
        if kd == 0 {
            return;
        }
        let ak = self.k_schedule.alpha(i);
        let (k_scale, k_std) = (1.0 / ak.sqrt(), (1.0 / ak - 1.0).max(0.0).sqrt());
        for (b, block) in k_hat.chunks_mut(nk * kd).enumerate() {
            let mut rng = stream(seed, i, b, Lane::KCandidates);
            fill_normal(&mut rng, block);
            let kb = &k[b * kd..(b + 1) * kd];
            for (c, v) in block.iter_mut().enumerate() {
                *v = (kb[c % kd] as f64 * k_scale + k_std * *v as f64) as f32;
            }
        }
    }

    /// Steps 1–3 of DESIGN §2 at level `i` for noisy state (x: B × x_dim, k: B × k_dim): draws the
    /// candidates, gets their log-weights from the backend and reduces them to the weighted clean
    /// estimates x̄0 (B × x_dim) and k̄0 (B × k_dim).
    #[allow(clippy::too_many_arguments)]
    fn estimate(
        &mut self,
        spec: &ChainSpec,
        bufs: &mut StepBuffers,
        seed: u64,
        i: usize,
        x: &[f32],
        k: &[f32],
        cond: &[f32],
        x_bar: &mut [f64],
        k_bar: &mut [f64],
    ) -> Result<Vec<Reduced>, SampleError> {
        let (xd, kd) = (self.backend.x_dim(), self.backend.k_dim());
        let (n, nk) = (self.config.n_chains, self.config.n_k);
        let bsz = bufs.particles;
        self.draw_k_candidates(seed, i, k, &mut bufs.k_hat);
        let input = StepInput {
            seed,
            step: i,
            particles: bsz,
            n_chains: n,
            n_k: nk,
            x_noisy: x,
            cond,
            k_hat: &bufs.k_hat,
        };
        self.backend
            .candidates(spec, &input, &mut bufs.x_hat, &mut bufs.log_w)?;
        Ok((0..bsz)
            .map(|b| {
                weighted_estimates(
                    &bufs.log_w[b * n * nk..(b + 1) * n * nk],
                    n,
                    nk,
                    &bufs.x_hat[b * n * xd..(b + 1) * n * xd],
                    xd,
                    &bufs.k_hat[b * nk * kd..(b + 1) * nk * kd],
                    kd,
                    &mut x_bar[b * xd..(b + 1) * xd],
                    &mut k_bar[b * kd..(b + 1) * kd],
                )
            })
            .collect())
    }

    /// The Monte-Carlo joint score estimate (Thm. 1) at level `i` for a given noisy state
    /// x (B × x_dim), k (B × k_dim): returns (s_x, s_k) with s = −(y − √ᾱ ȳ0)/(1 − ᾱ), shapes as the
    /// inputs. Uses exactly the code path of [`Self::sample`]; exposed for tests and diagnostics.
    pub fn score_estimate(
        &mut self,
        seed: u64,
        i: usize,
        x: &[f32],
        k: &[f32],
        cond: &[f32],
    ) -> Result<(Vec<f64>, Vec<f64>), SampleError> {
        let (xd, kd) = (self.backend.x_dim(), self.backend.k_dim());
        if i == 0 || i > self.config.steps {
            return Err(ConfigError::OutOfRange {
                field: "step",
                value: i as f64,
                min: 1.0,
                max: self.config.steps as f64,
            }
            .into());
        }
        let bsz = x.len().checked_div(xd).unwrap_or(k.len() / kd.max(1));
        if x.len() != bsz * xd || k.len() != bsz * kd {
            return Err(ConfigError::DimensionMismatch {
                field: "k",
                expected: bsz * kd,
                got: k.len(),
            }
            .into());
        }
        self.validate_request(&PlanRequest {
            seed,
            particles: bsz,
            cond: cond.to_vec(),
        })?;
        let spec = self.chain_spec();
        let mut bufs = StepBuffers::new(&self.config, bsz, xd, kd);
        let mut x_bar = vec![0.0; bsz * xd];
        let mut k_bar = vec![0.0; bsz * kd];
        self.estimate(
            &spec, &mut bufs, seed, i, x, k, cond, &mut x_bar, &mut k_bar,
        )?;
        let (ax, ak) = (self.x_schedule.alpha(i), self.k_schedule.alpha(i));
        let sx = x
            .iter()
            .zip(&x_bar)
            .map(|(v, m)| -(*v as f64 - ax.sqrt() * m) / (1.0 - ax))
            .collect();
        let sk = k
            .iter()
            .zip(&k_bar)
            .map(|(v, m)| -(*v as f64 - ak.sqrt() * m) / (1.0 - ak))
            .collect();
        Ok((sx, sk))
    }

    /// The planner's and the model-based sampling levels (ᾱx_i, ᾱk_i for i = 0..I).
    pub fn schedules(&self) -> (&SamplingSchedule, &SamplingSchedule) {
        (&self.x_schedule, &self.k_schedule)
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

        // y_I ~ N(0, I), each particle from its own Init / InitK streams.
        let mut x = vec![0.0f32; bsz * xd];
        let mut k = vec![0.0f32; bsz * kd];
        for b in 0..bsz {
            fill_normal(
                &mut stream(req.seed, steps + 1, b, Lane::Init),
                &mut x[b * xd..(b + 1) * xd],
            );
            fill_normal(
                &mut stream(req.seed, steps + 1, b, Lane::InitK),
                &mut k[b * kd..(b + 1) * kd],
            );
        }
        let mut bufs = StepBuffers::new(&self.config, bsz, xd, kd);
        let mut diagnostics = Vec::with_capacity(steps);
        let mut best_pairs = vec![None; bsz];
        let mut x_bar = vec![0.0f64; bsz * xd];
        let mut k_bar = vec![0.0f64; bsz * kd];
        let mut x_bar_f = vec![0.0f32; xd];
        let mut eps = vec![0.0f32; xd];
        let mut z = vec![0.0f32; xd];

        for i in (1..=steps).rev() {
            let _step = info_span!("outer_step", i).entered();
            let (ax, ax_prev) = (self.x_schedule.alpha(i), self.x_schedule.alpha(i - 1));
            let ak_prev = self.k_schedule.alpha(i - 1);
            let reduced = self.estimate(
                &spec, &mut bufs, req.seed, i, &x, &k, &req.cond, &mut x_bar, &mut k_bar,
            )?;

            let mut diag = StepDiagnostics {
                step: i,
                ess_mean: 0.0,
                ess_min: f64::INFINITY,
                feasible_share: 0.0,
                fallback_particles: 0,
            };
            let sigma = ddim_sigma(ax, ax_prev, self.config.eta);
            for (b, red) in reduced.iter().enumerate() {
                diag.ess_mean += red.ess / bsz as f64;
                diag.ess_min = diag.ess_min.min(red.ess);
                diag.feasible_share += red.feasible_share / bsz as f64;
                diag.fallback_particles += red.fell_back as usize;
                best_pairs[b] = red.best_pair;

                // Step 4, DDIM form of Eq. (2) in x: ε̂ = (x_i − √ᾱ x̄0)/√(1−ᾱ).
                let xb = &mut x[b * xd..(b + 1) * xd];
                let mb = &x_bar[b * xd..(b + 1) * xd];
                for ((e, xv), m) in eps.iter_mut().zip(xb.iter()).zip(mb) {
                    *e = ((*xv as f64 - ax.sqrt() * m) / (1.0 - ax).sqrt()) as f32;
                }
                for (o, m) in x_bar_f.iter_mut().zip(mb) {
                    *o = *m as f32;
                }
                if sigma > 0.0 {
                    fill_normal(&mut stream(req.seed, i, b, Lane::OuterNoise), &mut z);
                } else {
                    z.iter_mut().for_each(|v| *v = 0.0);
                }
                ddim_update(xb, &x_bar_f, &eps, ax_prev, sigma, &z);
                // MBD-style deterministic update in k.
                for (kv, m) in k[b * kd..(b + 1) * kd]
                    .iter_mut()
                    .zip(&k_bar[b * kd..(b + 1) * kd])
                {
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
        let (x_hat, k_hat, log_w) = (&bufs.x_hat, &bufs.k_hat, &bufs.log_w);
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
                // Best feasible k̂0 for the plan we have: one model-based step, x kept. With no
                // model-based variable this is the final check again, so it is skipped.
                let ks = &k_hat[b * nk * kd..(b + 1) * nk * kd];
                let mut best = None;
                if kd > 0 {
                    let mut row = vec![0.0f64; nk];
                    self.backend
                        .evaluate(&x[b * xd..(b + 1) * xd], 1, ks, nk, &mut row)?;
                    best = row
                        .iter()
                        .copied()
                        .enumerate()
                        .filter(|(_, v)| v.is_finite())
                        .max_by(|a, b| a.1.total_cmp(&b.1));
                }
                if let Some((l, v)) = best {
                    k[b * kd..(b + 1) * kd].copy_from_slice(&ks[l * kd..(l + 1) * kd]);
                    log_weight[b] = v;
                    repair[b] = RepairKind::BestK;
                } else if let Some((j, l)) = best_pairs[b] {
                    x[b * xd..(b + 1) * xd]
                        .copy_from_slice(&x_hat[(b * n + j) * xd..(b * n + j + 1) * xd]);
                    k[b * kd..(b + 1) * kd].copy_from_slice(&ks[l * kd..(l + 1) * kd]);
                    log_weight[b] = log_w[(b * n + j) * nk + l];
                    repair[b] = RepairKind::BestPair;
                } else {
                    // Reported in `Plan::repair`; at debug level because callers such as a safety
                    // filter expect it routinely (an intervention), and it would flood the logs.
                    repair[b] = RepairKind::Failed;
                    debug!(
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
