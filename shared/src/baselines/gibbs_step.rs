//! Gibbs sampling at every diffusion level, as the released Donut code runs its Gibbs baseline.
//!
//! At each level i, per particle: (1) x | k: N clean plan candidates from x_i weighted by ℓ(x̂0_j, k̄)
//! with the current clean k̄ = k_i/√ᾱk_i held fixed, and the same DDIM step of x as JM2D's; (2) k | x:
//! N_K model-based candidates around k̄ weighted by ℓ(x̄0, k̂_l) against the weighted clean plan
//! x̄0 of (1), and MBD's step of k. The two variables never see each other's candidates at once,
//! which is what JM2D's joint weights add. Ends like JM2D: optional k refinement, final check; no
//! repair (the released baseline has none), so `Plan::repair` is `None` for every sample.

use rayon::prelude::*;

use crate::backend::{InProcessBackend, StepBackend, StepInput};
use crate::denoiser::Denoiser;
use crate::error::{ConfigError, SampleError, check_nonzero, check_range};
use crate::potential::Potential;
use crate::rows::{rows, rows_mut};
use crate::sampler::{
    Jm2dConfig, Jm2dSampler, JointState, KClip, Levels, MAX_CANDIDATES, PairSet, Plan, PlanRequest,
    RepairKind, StepAt, StepDiagnostics, draw_k_candidates, refine_k, step_k, step_x,
    weighted_estimates,
};

/// Gibbs at every level with `config`'s I, N, η, clipping, k schedule and refinement, and `n_k_gibbs`
/// model-based candidates in the k | x step (the released code: N = 128, N_K = 16384).
pub fn gibbs_per_step<D: Denoiser + ?Sized, P: Potential + ?Sized>(
    denoiser: &D,
    potential: &P,
    config: &Jm2dConfig,
    req: &PlanRequest,
    n_k_gibbs: usize,
) -> Result<Plan, SampleError> {
    check_nonzero("n_k_gibbs", n_k_gibbs)?;
    check_range("n_k_gibbs", n_k_gibbs as f64, 1.0, MAX_CANDIDATES as f64)?;
    let (xd, kd) = (denoiser.x_dim(), potential.k_dim());
    if kd == 0 || xd == 0 || potential.x_dim() != xd {
        return Err(ConfigError::Unsupported {
            field: "potential",
            reason: format!(
                "Gibbs needs a model-based variable and a potential over the planner's x (x {} vs {}, k {kd})",
                potential.x_dim(),
                xd
            ),
        }
        .into());
    }
    // The x | k step is JM2D with one shared k candidate: the sampler supplies the schedules and
    // the chain spec, and its backend the plan candidates.
    let x_config = Jm2dConfig {
        n_k: 1,
        k_per_x: false,
        ..config.clone()
    };
    let mut sampler = Jm2dSampler::new(
        InProcessBackend::new(denoiser, potential, config.chain_block),
        x_config,
    )?;
    sampler.validate_request(req)?;
    let spec = sampler.chain_spec();
    let (x_schedule, k_schedule) = sampler.schedules();
    let (x_schedule, k_schedule) = (x_schedule.clone(), k_schedule.clone());
    let (bsz, n, steps) = (req.particles, config.n_chains, config.steps);
    let clip = KClip::of(config);

    let mut y = JointState::initialise(req.seed, steps, bsz, (xd, kd), config.noise_scale);
    let mut x_hat = vec![0.0f32; bsz * n * xd];
    let mut log_w = vec![0.0f64; bsz * n];
    let mut k_fixed = vec![0.0f32; bsz * kd];
    let mut x_bar = vec![0.0f64; bsz * xd];
    let mut x_bar_f = vec![0.0f32; bsz * xd];
    let mut k_hat = vec![0.0f32; bsz * n_k_gibbs * kd];
    let mut k_log_w = vec![0.0f64; bsz * n_k_gibbs];
    let mut k_bar = vec![0.0f64; bsz * kd];
    let mut diagnostics = Vec::with_capacity(steps);
    for i in (1..=steps).rev() {
        let at = StepAt {
            seed: req.seed,
            level: i,
        };
        let ak = k_schedule.alpha(i);
        // (1) x | k̄: the clean k of the MBD state, clipped like every model-based candidate.
        for (o, v) in k_fixed.iter_mut().zip(&y.k) {
            *o = (*v as f64 / ak.sqrt()) as f32;
        }
        for row in k_fixed.chunks_exact_mut(kd) {
            clip.apply(row);
        }
        let input = StepInput {
            seed: req.seed,
            step: i,
            particles: bsz,
            n_chains: n,
            n_k: 1,
            x_noisy: &y.x,
            cond: &req.cond,
            k_hat: &k_fixed,
            k_per_x: false,
        };
        sampler
            .backend_mut()
            .candidates(&spec, &input, &mut x_hat, &mut log_w)?;
        let mut reduced = Vec::with_capacity(bsz);
        let mut unused = [0.0f64; 0];
        for ((lw, xh), xb) in rows(&log_w, n, bsz)
            .zip(rows(&x_hat, n * xd, bsz))
            .zip(rows_mut(&mut x_bar, xd, bsz))
        {
            let pairs = PairSet {
                log_w: lw,
                n,
                nk: 1,
                x_hat: xh,
                x_dim: xd,
                k_hat: &[],
                k_dim: 0,
                k_per_x: false,
            };
            reduced.push(weighted_estimates(&pairs, xb, &mut unused));
        }
        for (o, v) in x_bar_f.iter_mut().zip(&x_bar) {
            *o = *v as f32;
        }
        let x_levels = Levels {
            alpha: x_schedule.alpha(i),
            alpha_prev: x_schedule.alpha(i - 1),
        };
        step_x(
            at,
            x_levels,
            (config.eta, config.noise_scale),
            xd,
            &mut y.x,
            &x_bar,
        );
        // (2) k | x̄0: candidates around k̄, weighted against the weighted clean plan.
        draw_k_candidates(at, ak, clip, &y.k, kd, &mut k_hat);
        k_log_w
            .par_chunks_mut(n_k_gibbs)
            .zip(k_hat.par_chunks(n_k_gibbs * kd))
            .zip(x_bar_f.par_chunks(xd))
            .try_for_each(|((out, ks), xb)| potential.log_weights(xb, 1, ks, n_k_gibbs, out))?;
        crate::backend::check_no_nan(&k_log_w, 0)?;
        for ((lw, ks), kb) in rows(&k_log_w, n_k_gibbs, bsz)
            .zip(rows(&k_hat, n_k_gibbs * kd, bsz))
            .zip(rows_mut(&mut k_bar, kd, bsz))
        {
            let pairs = PairSet {
                log_w: lw,
                n: 1,
                nk: n_k_gibbs,
                x_hat: &[],
                x_dim: 0,
                k_hat: ks,
                k_dim: kd,
                k_per_x: false,
            };
            let mut none = [0.0f64; 0];
            weighted_estimates(&pairs, &mut none, kb);
        }
        step_k(k_schedule.alpha(i - 1), &mut y.k, &k_bar);
        diagnostics.push(StepDiagnostics::of(i, &reduced));
    }
    let table = sampler.k_table().clone();
    let backend = sampler.backend_mut();
    if let Some(r) = config.k_refine {
        refine_k(backend, &r, &table, clip, req.seed, &y.x, &mut y.k)?;
    }
    let mut log_weight = vec![0.0f64; bsz];
    for ((xb, kb), o) in rows(&y.x, xd, bsz)
        .zip(rows(&y.k, kd, bsz))
        .zip(log_weight.chunks_exact_mut(1))
    {
        backend.evaluate(xb, 1, kb, 1, o)?;
    }
    Ok(Plan {
        x_dim: xd,
        k_dim: kd,
        x: y.x,
        k: y.k,
        log_weight,
        repair: vec![RepairKind::None; bsz],
        steps: diagnostics,
    })
}
