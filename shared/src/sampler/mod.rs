//! The JM2D joint reverse diffusion: paper Alg. 1, with the clean candidates of Alg. 2.
//!
//! # Target and notation
//!
//! `alpha` (ᾱ) is always the *cumulative* schedule: p(x_i | x_0) = N(√ᾱ_i x_0, (1 − ᾱ_i) I), ᾱ_0 = 1.
//! ᾱx_i is the planner's training schedule on the I sampled levels; ᾱk_i is the model-based
//! schedule (MBD: linear β, ᾱ = cumprod(1 − β)). The sampler draws B joint samples y = [x; k] from
//!
//!   p(x, k) ∝ p_θ(x) · p0(k) · V(x, k),   ℓ(x, k) = log V(x, k) + log p0(k)  (−∞: infeasible),
//!
//! by one reverse diffusion over y whose score is estimated, never learned.
//!
//! # Why the score estimate is a weighted mean (Thm. 1)
//!
//! The noisy score is the posterior mean of the forward kernel's score,
//! ∇ log p_i(y_i) = E_{y_0 | y_i}[−(y_i − √ᾱ_i y_0)/(1 − ᾱ_i)] = −(y_i − √ᾱ_i E[y_0 | y_i])/(1 − ᾱ_i),
//! so it is enough to estimate ȳ0 = E[y_0 | y_i] under the *joint* posterior
//! p(y_0 | y_i) ∝ p_θ(x_0 | x_i) · N(k_i; √ᾱk_i k_0, (1 − ᾱk_i) I) · p0(k_0) · V(x_0, k_0).
//! Self-normalised importance sampling with the proposal q = p_θ(x_0 | x_i) × N(k_i/√ᾱk_i,
//! (1/ᾱk_i − 1) I) (the second factor is the Gaussian in k_0 of the forward kernel) leaves
//! exactly w ∝ V · p0 = exp ℓ: the planner's density never has to be evaluated, and V needs no
//! gradient. Clean plan candidates from p_θ(x_0 | x_i) are the N stochastic reverse chains of the
//! planner from x_i down to 0 (Alg. 2; [`crate::chain`] also has the cheaper estimators of Table 3).
//!
//! # One run, step by step (the functions of [`Jm2dSampler::sample`])
//!
//! 1. **initialise**: y_I ~ N(0, I), each particle from its own `Init` / `InitK` streams.
//! 2. **estimate** (levels i = I … 1): N clean plan candidates x̂0_j per particle and N_K
//!    model-based candidates k̂0 ~ N(k_i/√ᾱk_i, (1/ᾱk_i − 1) I) (optionally clipped to p0's box, and
//!    optionally N_K of them for *each* x̂0_j); the backend returns ℓ of every pair; w = softmax(ℓ)
//!    over all pairs in log space; x̄0 = Σ_j (Σ_l w_jl) x̂0_j, k̄0 = Σ_jl w_jl k̂0_(jl). If every pair is
//!    infeasible the weights fall back to uniform (the planner's own estimate), and the step's
//!    diagnostics count it.
//! 3. **step x** by the DDIM form of Eq. (2) with the estimated score s = −(x_i − √ᾱ_i x̄0)/(1 − ᾱ_i):
//!    with ε̂ = −√(1 − ᾱ_i) s = (x_i − √ᾱ_i x̄0)/√(1 − ᾱ_i),
//!    x_{i−1} = √ᾱ_{i−1} x̄0 + √(1 − ᾱ_{i−1} − σ_i²) ε̂ + σ_i z,
//!    since Eq. (2)'s mean √ᾱ_{i−1}(x_i + (1 − ᾱ_i) s)/√ᾱ_i − √(1 − ᾱ_{i−1} − σ_i²) √(1 − ᾱ_i) s is
//!    exactly that. Alg. 1 as printed *adds* √(1 − ᾱ_{i−1} − σ_i²) √(1 − ᾱ_i) ∇ log p, i.e. subtracts
//!    the ε̂ term: a sign slip. With it, even V ≡ 1 would not reproduce the planner's own DDIM
//!    sampler (Song et al. 2021, Eq. 12), which Eq. (2) does and the Cor. 1 tests check.
//! 4. **step k** by MBD's update (Pan et al. 2024, Eq. 6): k_{i−1} = √ᾱk_{i−1} k̄0. It is
//!    deterministic because the noise is in the candidates; the next level's candidates are centred
//!    at k_{i−1}/√ᾱk_{i−1} = k̄0.
//! 5. **refine k** (optional, [`KRefine`]): a few rounds of the same weighted mean over k alone for
//!    the returned x_0, from coarse to fine noise, keeping the best feasible k seen.
//! 6. **final check and repair**: ℓ(x_0, k_0) of every returned sample. If V = 0 and `repair` is
//!    on, one model-based step: the best feasible k̂0 of the last step for x_0 ([`RepairKind::BestK`]),
//!    else the best feasible candidate pair ([`RepairKind::BestPair`], rejection sampling). The
//!    plan says which samples were repaired; an infeasible result is never hidden.
//!
//! # The k schedule and I
//!
//! With `k_levels = None` the model-based β run over the I outer levels, so ᾱk_I falls as I grows
//! (β up to 0.2 over 100 levels leaves ᾱk_I ≈ e^−10: candidates of std ≈ 150 around k_I/√ᾱk_I),
//! and a setting tuned at I = 25 fails at I = 100. With `k_levels = Some(L)` the schedule is a fixed
//! L-level table read at the planner's noise level ([`SamplingSchedule::by_noise_level`]), as MBD
//! and the released code do: the same noise in x always meets the same noise in k.
//!
//! # Cost
//!
//! Per particle Σ_i i = I(I+1)/2 planner rows per chain (N chains), and I·N·N_K potential pairs: at
//! I = 25, N = N_K = 128 that is 41,600 planner rows and 409,600 pairs, the same order, which is why
//! the service gives both their own worker processes.

mod config;
mod reduce;
mod refine;

pub use config::{Jm2dConfig, KRefine, MAX_CANDIDATES, MAX_PARTICLES, MAX_STEPS};
pub use reduce::{PairSet, Reduced, weighted_estimates};
pub(crate) use refine::refine_k;

use serde::{Deserialize, Serialize};
use tracing::{debug, info_span};

use crate::backend::{StepBackend, StepInput};
use crate::chain::{ChainSpec, scale_noise};
use crate::error::{ConfigError, SampleError, check_finite, check_range};
use crate::reverse::{ddim_sigma, ddim_update};
use crate::rng::{Lane, fill_normal, stream};
use crate::rows::{row, row_mut, rows, rows_mut};
use crate::schedule::{NoiseSchedule, SamplingSchedule};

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

/// How a final sample with V = 0 was handled (step 6 of the module docs): never hidden.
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

impl StepDiagnostics {
    /// The summary of level `step` from each particle's reduction.
    pub fn of(step: usize, reduced: &[Reduced]) -> Self {
        let b = reduced.len().max(1) as f64;
        let d = Self {
            step,
            ess_mean: reduced.iter().map(|r| r.ess / b).sum(),
            ess_min: reduced.iter().map(|r| r.ess).fold(f64::INFINITY, f64::min),
            feasible_share: reduced.iter().map(|r| r.feasible_share / b).sum(),
            fallback_particles: reduced.iter().filter(|r| r.fell_back).count(),
        };
        if d.fallback_particles > 0 {
            debug!(
                step,
                particles = d.fallback_particles,
                "all pairs infeasible: uniform weights"
            );
        }
        d
    }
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
        row(&self.x, self.x_dim, b)
    }
    pub fn k_row(&self, b: usize) -> &[f32] {
        row(&self.k, self.k_dim, b)
    }
    /// Share of samples feasible as the diffusion returned them (no repair step).
    pub fn feasible_unrepaired_share(&self) -> f64 {
        let ok = (0..self.particles())
            .filter(|b| self.feasible(*b) && self.repair[*b] == RepairKind::None)
            .count();
        ok as f64 / self.particles().max(1) as f64
    }
    /// Share of samples a repair step made feasible.
    pub fn repaired_share(&self) -> f64 {
        let fixed = self
            .repair
            .iter()
            .filter(|r| matches!(r, RepairKind::BestK | RepairKind::BestPair))
            .count();
        fixed as f64 / self.particles().max(1) as f64
    }
    /// Steps, over the run, in which some particle fell back to uniform weights.
    pub fn fallback_steps(&self) -> usize {
        self.steps
            .iter()
            .filter(|s| s.fallback_particles > 0)
            .count()
    }
}

/// The joint state y_i = [x_i; k_i] of B particles: x B × x_dim, k B × k_dim.
#[derive(Debug, Clone)]
pub(crate) struct JointState {
    pub x: Vec<f32>,
    pub k: Vec<f32>,
}

impl JointState {
    /// Step 1: x_I ~ N(0, s² I) (s = `noise_scale`), k_I ~ N(0, I), particle b from streams
    /// (seed, I + 1, b, Init / InitK).
    pub fn initialise(
        seed: u64,
        steps: usize,
        bsz: usize,
        (xd, kd): (usize, usize),
        noise_scale: f64,
    ) -> Self {
        let mut x = vec![0.0f32; bsz * xd];
        let mut k = vec![0.0f32; bsz * kd];
        for (b, (xb, kb)) in rows_mut(&mut x, xd, bsz)
            .zip(rows_mut(&mut k, kd, bsz))
            .enumerate()
        {
            fill_normal(&mut stream(seed, steps + 1, b, Lane::Init), xb);
            scale_noise(xb, noise_scale);
            fill_normal(&mut stream(seed, steps + 1, b, Lane::InitK), kb);
        }
        Self { x, k }
    }
}

/// Where a step is: the request's seed and the outer level i.
#[derive(Debug, Clone, Copy)]
pub(crate) struct StepAt {
    pub seed: u64,
    pub level: usize,
}

/// The cumulative ᾱ a reverse step moves between: level i (`alpha`) to i − 1 (`alpha_prev`).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Levels {
    pub alpha: f64,
    pub alpha_prev: f64,
}

/// Per-step candidate buffers of one request.
#[derive(Debug)]
struct StepBuffers {
    /// Particles B the buffers are sized for.
    particles: usize,
    /// B × N × x_dim
    x_hat: Vec<f32>,
    /// B × N_K × k_dim, or B × N × N_K × k_dim with `k_per_x`.
    k_hat: Vec<f32>,
    /// B × N × N_K
    log_w: Vec<f64>,
}

impl StepBuffers {
    fn new(c: &Jm2dConfig, bsz: usize, xd: usize, kd: usize) -> Self {
        Self {
            particles: bsz,
            x_hat: vec![0.0; bsz * c.n_chains * xd],
            k_hat: vec![0.0; bsz * k_rows_per_particle(c) * kd],
            log_w: vec![0.0; bsz * c.n_chains * c.n_k],
        }
    }
}

/// Model-based candidate rows one particle holds per step.
fn k_rows_per_particle(c: &Jm2dConfig) -> usize {
    if c.k_per_x { c.n_chains * c.n_k } else { c.n_k }
}

/// The weighted clean estimates of one step: x̄0 (B × x_dim), k̄0 (B × k_dim) and what each
/// particle's weights looked like.
#[derive(Debug)]
struct Estimates {
    x_bar: Vec<f64>,
    k_bar: Vec<f64>,
    reduced: Vec<Reduced>,
}

impl Estimates {
    fn new(bsz: usize, xd: usize, kd: usize) -> Self {
        Self {
            x_bar: vec![0.0; bsz * xd],
            k_bar: vec![0.0; bsz * kd],
            reduced: Vec::with_capacity(bsz),
        }
    }
}

/// How model-based candidates are clipped: to [−clip_k, clip_k], then to the per-dimension box
/// ([`Jm2dConfig::clip_k`], [`Jm2dConfig::clip_k_box`]).
#[derive(Debug, Clone, Copy)]
pub(crate) struct KClip<'a> {
    symmetric: Option<f32>,
    per_dim: Option<&'a [[f32; 2]]>,
}

impl<'a> KClip<'a> {
    pub(crate) fn of(config: &'a Jm2dConfig) -> Self {
        Self {
            symmetric: config.clip_k,
            per_dim: config.clip_k_box.as_deref(),
        }
    }

    /// Clips one k row (k_dim values) in place.
    pub(crate) fn apply(&self, row: &mut [f32]) {
        for (d, v) in row.iter_mut().enumerate() {
            if let Some(lim) = self.symmetric {
                *v = v.clamp(-lim, lim);
            }
            if let Some([lo, hi]) = self.per_dim.and_then(|b| b.get(d)) {
                *v = v.clamp(*lo, *hi);
            }
        }
    }
}

/// Draws the model-based candidates of step 2 around each particle's k_i (Alg. 2): particle b's
/// block of `k_hat` (B blocks of rows × k_dim) gets rows N(k_b/√ᾱ, (1/ᾱ − 1) I), with ᾱ = `alpha`,
/// clipped by `clip`, from stream (seed, level, b, KCandidates). k: B × k_dim.
pub(crate) fn draw_k_candidates(
    at: StepAt,
    alpha: f64,
    clip: KClip<'_>,
    k: &[f32],
    kd: usize,
    k_hat: &mut [f32],
) {
    if kd == 0 || k.is_empty() {
        return;
    }
    let (scale, std) = (1.0 / alpha.sqrt(), (1.0 / alpha - 1.0).max(0.0).sqrt());
    let per_particle = k_hat.len() / (k.len() / kd);
    for (b, (centre, block)) in k
        .chunks_exact(kd)
        .zip(k_hat.chunks_exact_mut(per_particle))
        .enumerate()
    {
        fill_normal(&mut stream(at.seed, at.level, b, Lane::KCandidates), block);
        for cand in block.chunks_exact_mut(kd) {
            for (v, c) in cand.iter_mut().zip(centre) {
                *v = (*c as f64 * scale + std * *v as f64) as f32;
            }
            clip.apply(cand);
        }
    }
}

/// Step 3: x_i → x_{i−1} for every particle by the DDIM form of Eq. (2) (module docs), from the
/// weighted clean estimates x̄0; x: B × x_dim, x_bar: B × x_dim; the noise σ_i z of particle b comes
/// from stream (seed, level, b, OuterNoise).
/// `noise = (η, s)`: the step's σ is DDIM's σ(η) and its noise s σ z ([`Jm2dConfig::noise_scale`]).
pub(crate) fn step_x(
    at: StepAt,
    lv: Levels,
    noise: (f64, f64),
    xd: usize,
    x: &mut [f32],
    x_bar: &[f64],
) {
    let (eta, noise_scale) = noise;
    if xd == 0 {
        return;
    }
    let sigma = ddim_sigma(lv.alpha, lv.alpha_prev, eta);
    let (sa, sb) = (lv.alpha.sqrt(), (1.0 - lv.alpha).sqrt());
    let mut eps = vec![0.0f32; xd];
    let mut mean = vec![0.0f32; xd];
    let mut z = vec![0.0f32; xd];
    for (b, (xb, mb)) in x
        .chunks_exact_mut(xd)
        .zip(x_bar.chunks_exact(xd))
        .enumerate()
    {
        for ((e, xv), m) in eps.iter_mut().zip(xb.iter()).zip(mb) {
            *e = ((*xv as f64 - sa * m) / sb) as f32;
        }
        for (o, m) in mean.iter_mut().zip(mb) {
            *o = *m as f32;
        }
        if sigma > 0.0 {
            fill_normal(&mut stream(at.seed, at.level, b, Lane::OuterNoise), &mut z);
            scale_noise(&mut z, noise_scale);
        } else {
            z.iter_mut().for_each(|v| *v = 0.0);
        }
        ddim_update(xb, &mean, &eps, lv.alpha_prev, sigma, &z);
    }
}

/// Step 4: k_{i−1} = √ᾱk_{i−1} k̄0 (MBD's update; k, k_bar: B × k_dim).
pub(crate) fn step_k(alpha_prev: f64, k: &mut [f32], k_bar: &[f64]) {
    for (v, m) in k.iter_mut().zip(k_bar) {
        *v = (alpha_prev.sqrt() * m) as f32;
    }
}

/// The JM2D sampler over any [`StepBackend`] (in-process rayon, or the IPC service).
#[derive(Debug)]
pub struct Jm2dSampler<B> {
    backend: B,
    config: Jm2dConfig,
    x_schedule: SamplingSchedule,
    /// ᾱk on the I outer levels (read off `k_table` by noise level, or spread over I).
    k_schedule: SamplingSchedule,
    /// The model-based training table the refinement reads its noise from.
    k_table: NoiseSchedule,
    inner_schedule: SamplingSchedule,
}

impl<B: StepBackend> Jm2dSampler<B> {
    /// Validates `config` against the backend's dimensions.
    pub fn new(backend: B, config: Jm2dConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        let unsupported = |field, reason: String| Err(ConfigError::Unsupported { field, reason });
        let (xd, kd) = (backend.x_dim(), backend.k_dim());
        if xd == 0 && config.n_chains != 1 {
            return unsupported(
                "n_chains",
                format!(
                    "must be 1 when there is no plan variable (x has width 0), got {}",
                    config.n_chains
                ),
            );
        }
        if kd == 0 && config.n_k != 1 {
            return unsupported(
                "n_k",
                format!(
                    "must be 1 when there is no model-based variable (k has width 0), got {}",
                    config.n_k
                ),
            );
        }
        if kd == 0 && (config.k_per_x || config.k_refine.is_some()) {
            return unsupported(
                if config.k_per_x {
                    "k_per_x"
                } else {
                    "k_refine"
                },
                "needs a model-based variable (k has width 0)".into(),
            );
        }
        if let Some(b) = &config.clip_k_box
            && b.len() != kd
        {
            return Err(ConfigError::DimensionMismatch {
                field: "clip_k_box",
                expected: kd,
                got: b.len(),
            });
        }
        if config.k_per_x && !backend.supports_k_per_x() {
            return unsupported(
                "k_per_x",
                "this backend pairs every plan candidate with the same k candidates".into(),
            );
        }
        let train = backend.train_schedule();
        let x_schedule = train.strided(config.steps)?;
        let inner_levels = config.steps * config.inner_substeps;
        if inner_levels > train.train_steps() {
            return Err(ConfigError::OutOfRange {
                field: "inner_substeps",
                value: config.inner_substeps as f64,
                min: 1.0,
                max: (train.train_steps() / config.steps) as f64,
            });
        }
        let inner_schedule = train.strided(inner_levels)?;
        let (k_table, k_schedule) = match config.k_levels {
            Some(l) => {
                let table = NoiseSchedule::linear_beta(l, config.k_beta_start, config.k_beta_end)?;
                let s = SamplingSchedule::by_noise_level(&table, &x_schedule, train.train_steps())?;
                (table, s)
            }
            None => {
                let table = NoiseSchedule::linear_beta(
                    config.steps,
                    config.k_beta_start,
                    config.k_beta_end,
                )?;
                let s = table.strided(config.steps)?;
                (table, s)
            }
        };
        if let Some(r) = &config.k_refine {
            let deepest = (r.iterations - 1) * r.level_stride;
            if deepest >= k_table.train_steps() {
                return Err(ConfigError::OutOfRange {
                    field: "k_refine.level_stride",
                    value: r.level_stride as f64,
                    min: 1.0,
                    max: ((k_table.train_steps() - 1) / (r.iterations - 1).max(1)) as f64,
                });
            }
        }
        Ok(Self {
            backend,
            config,
            x_schedule,
            k_schedule,
            k_table,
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
            noise_scale: self.config.noise_scale,
        }
    }

    /// The planner's and the model-based sampling levels (ᾱx_i, ᾱk_i for i = 0..I).
    pub fn schedules(&self) -> (&SamplingSchedule, &SamplingSchedule) {
        (&self.x_schedule, &self.k_schedule)
    }

    /// The model-based training table (L levels, or I with `k_levels` absent).
    pub(crate) fn k_table(&self) -> &NoiseSchedule {
        &self.k_table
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

    /// Runs the joint reverse diffusion for `req`: Alg. 1, steps 1–6 of the module docs.
    pub fn sample(&mut self, req: &PlanRequest) -> Result<Plan, SampleError> {
        self.validate_request(req)?;
        let span = info_span!("plan", seed = req.seed, particles = req.particles);
        let _enter = span.enter();
        let (xd, kd, bsz) = (self.backend.x_dim(), self.backend.k_dim(), req.particles);
        let spec = self.chain_spec();

        // 1. y_I ~ N(0, I).
        let mut y = JointState::initialise(
            req.seed,
            self.config.steps,
            bsz,
            (xd, kd),
            self.config.noise_scale,
        );
        let mut bufs = StepBuffers::new(&self.config, bsz, xd, kd);
        let mut est = Estimates::new(bsz, xd, kd);
        let mut diagnostics = Vec::with_capacity(self.config.steps);
        for i in (1..=self.config.steps).rev() {
            let _step = info_span!("outer_step", i).entered();
            let at = StepAt {
                seed: req.seed,
                level: i,
            };
            // 2. x̄0, k̄0 from the weighted candidate pairs; 3. and 4. one reverse step of each.
            self.estimate(&spec, at, &y, &req.cond, &mut bufs, &mut est)?;
            let x_levels = Levels {
                alpha: self.x_schedule.alpha(i),
                alpha_prev: self.x_schedule.alpha(i - 1),
            };
            let noise = (self.config.eta, self.config.noise_scale);
            step_x(at, x_levels, noise, xd, &mut y.x, &est.x_bar);
            step_k(self.k_schedule.alpha(i - 1), &mut y.k, &est.k_bar);
            diagnostics.push(StepDiagnostics::of(i, &est.reduced));
        }
        // 5. k for the returned plans.
        if let Some(r) = self.config.k_refine {
            refine_k(
                &mut self.backend,
                &r,
                &self.k_table,
                KClip::of(&self.config),
                req.seed,
                &y.x,
                &mut y.k,
            )?;
        }
        // 6. The final check, and a reported repair where V = 0.
        let mut log_weight = self.final_log_weights(&y)?;
        let mut repair = vec![RepairKind::None; bsz];
        if self.config.repair {
            for b in 0..bsz {
                if !log_weight[b].is_finite() {
                    let best_pair = est.reduced.get(b).and_then(|r| r.best_pair);
                    (log_weight[b], repair[b]) = self.repair(b, best_pair, &bufs, &mut y)?;
                }
            }
        }
        Ok(Plan {
            x_dim: xd,
            k_dim: kd,
            x: y.x,
            k: y.k,
            log_weight,
            repair,
            steps: diagnostics,
        })
    }

    /// Step 2 at level `at.level` for the state `y`: draws the model-based candidates, gets the plan
    /// candidates and the pair log-weights from the backend and reduces every particle's pairs to
    /// x̄0 and k̄0 (into `est`).
    fn estimate(
        &mut self,
        spec: &ChainSpec,
        at: StepAt,
        y: &JointState,
        cond: &[f32],
        bufs: &mut StepBuffers,
        est: &mut Estimates,
    ) -> Result<(), SampleError> {
        let (xd, kd) = (self.backend.x_dim(), self.backend.k_dim());
        let (n, nk, bsz) = (self.config.n_chains, self.config.n_k, bufs.particles);
        let k_alpha = self.k_schedule.alpha(at.level);
        draw_k_candidates(
            at,
            k_alpha,
            KClip::of(&self.config),
            &y.k,
            kd,
            &mut bufs.k_hat,
        );
        let input = StepInput {
            seed: at.seed,
            step: at.level,
            particles: bsz,
            n_chains: n,
            n_k: nk,
            x_noisy: &y.x,
            cond,
            k_hat: &bufs.k_hat,
            k_per_x: self.config.k_per_x,
        };
        self.backend
            .candidates(spec, &input, &mut bufs.x_hat, &mut bufs.log_w)?;
        let k_rows = k_rows_per_particle(&self.config);
        est.reduced.clear();
        for (((log_w, x_hat), k_hat), (x_bar, k_bar)) in rows(&bufs.log_w, n * nk, bsz)
            .zip(rows(&bufs.x_hat, n * xd, bsz))
            .zip(rows(&bufs.k_hat, k_rows * kd, bsz))
            .zip(rows_mut(&mut est.x_bar, xd, bsz).zip(rows_mut(&mut est.k_bar, kd, bsz)))
        {
            let pairs = PairSet {
                log_w,
                n,
                nk,
                x_hat,
                x_dim: xd,
                k_hat,
                k_dim: kd,
                k_per_x: self.config.k_per_x,
            };
            est.reduced.push(weighted_estimates(&pairs, x_bar, k_bar));
        }
        Ok(())
    }

    /// Step 6, check: ℓ(x_0, k_0) of every returned sample.
    fn final_log_weights(&mut self, y: &JointState) -> Result<Vec<f64>, SampleError> {
        let (xd, kd) = (self.backend.x_dim(), self.backend.k_dim());
        let bsz = y.x.len().checked_div(xd).unwrap_or(y.k.len() / kd.max(1));
        let mut out = vec![0.0f64; bsz];
        for ((x, k), o) in rows(&y.x, xd, bsz)
            .zip(rows(&y.k, kd, bsz))
            .zip(out.chunks_exact_mut(1))
        {
            self.backend.evaluate(x, 1, k, 1, o)?;
        }
        Ok(out)
    }

    /// Step 6, repair of infeasible particle `b` by one model-based step: the best feasible k̂0 of
    /// the last step for the plan we have (x kept), else the best candidate pair of the last step.
    /// With no model-based variable the first option is the final check again, so it is skipped.
    fn repair(
        &mut self,
        b: usize,
        best_pair: Option<(usize, usize)>,
        bufs: &StepBuffers,
        y: &mut JointState,
    ) -> Result<(f64, RepairKind), SampleError> {
        let (xd, kd) = (self.backend.x_dim(), self.backend.k_dim());
        let (n, nk) = (self.config.n_chains, self.config.n_k);
        let k_rows = k_rows_per_particle(&self.config);
        let ks = row(&bufs.k_hat, k_rows * kd, b);
        if kd > 0 {
            let mut lw = vec![0.0f64; k_rows];
            self.backend
                .evaluate(row(&y.x, xd, b), 1, ks, k_rows, &mut lw)?;
            let best = lw
                .iter()
                .copied()
                .enumerate()
                .filter(|(_, v)| v.is_finite())
                .max_by(|p, q| p.1.total_cmp(&q.1));
            if let Some((r, v)) = best {
                row_mut(&mut y.k, kd, b).copy_from_slice(row(ks, kd, r));
                return Ok((v, RepairKind::BestK));
            }
        }
        if let Some((j, l)) = best_pair {
            let pairs = PairSet {
                log_w: row(&bufs.log_w, n * nk, b),
                n,
                nk,
                x_hat: row(&bufs.x_hat, n * xd, b),
                x_dim: xd,
                k_hat: ks,
                k_dim: kd,
                k_per_x: self.config.k_per_x,
            };
            row_mut(&mut y.x, xd, b).copy_from_slice(row(pairs.x_hat, xd, j));
            row_mut(&mut y.k, kd, b).copy_from_slice(pairs.k_row(j, l));
            return Ok((pairs.log_w[j * nk + l], RepairKind::BestPair));
        }
        // Reported in `Plan::repair`; at debug level because callers such as a safety filter
        // expect it routinely (an intervention), and it would flood the logs.
        debug!(
            particle = b,
            "no feasible pair found: returning an infeasible sample"
        );
        Ok((f64::NEG_INFINITY, RepairKind::Failed))
    }

    /// The Monte-Carlo joint score estimate (Thm. 1) at level `i` for a given noisy state
    /// x (B × x_dim), k (B × k_dim): returns (s_x, s_k) with s = −(y − √ᾱ ȳ0)/(1 − ᾱ), shapes as the
    /// inputs. Uses exactly the estimate of [`Self::sample`]; exposed for tests and diagnostics.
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
        let mut est = Estimates::new(bsz, xd, kd);
        let y = JointState {
            x: x.to_vec(),
            k: k.to_vec(),
        };
        self.estimate(
            &spec,
            StepAt { seed, level: i },
            &y,
            cond,
            &mut bufs,
            &mut est,
        )?;
        let score = |v: &[f32], mean: &[f64], alpha: f64| -> Vec<f64> {
            v.iter()
                .zip(mean)
                .map(|(v, m)| -(*v as f64 - alpha.sqrt() * m) / (1.0 - alpha))
                .collect()
        };
        Ok((
            score(x, &est.x_bar, self.x_schedule.alpha(i)),
            score(k, &est.k_bar, self.k_schedule.alpha(i)),
        ))
    }
}
