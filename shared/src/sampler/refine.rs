//! Step 5 of the sampler: the final model-based refinement of k for the returned plans.
//!
//! The released code ends every joint method (JM2D, Gibbs, sequential) with it at t = 0: a few
//! rounds of MBD's weighted mean over k alone, from coarse to fine noise, keeping the best feasible
//! candidate seen. Here the incoming k competes too, so the refinement never lowers ℓ(x_0, k).

use crate::backend::StepBackend;
use crate::error::SampleError;
use crate::rng::{Lane, fill_normal, stream};
use crate::rows::{rows, rows_mut};
use crate::sampler::{KClip, KRefine};
use crate::schedule::NoiseSchedule;

/// Refines every particle's k (B × k_dim) for its plan x (B × x_dim) in place, with `cfg`'s
/// rounds: round m draws `samples` candidates k̂ = k + s_m z, s_m² = 1/ᾱ − 1 at training level
/// (iterations − 1 − m)·stride of `table`, clipped by `clip`, from stream
/// (seed, 0, b, KRefine(m)); k moves to the exp ℓ-weighted mean of the feasible ones (unchanged if
/// none is feasible). The result is the best feasible k seen (the incoming one included), or the
/// incoming k if none was feasible.
pub(crate) fn refine_k<B: StepBackend + ?Sized>(
    backend: &mut B,
    cfg: &KRefine,
    table: &NoiseSchedule,
    clip: KClip<'_>,
    seed: u64,
    x: &[f32],
    k: &mut [f32],
) -> Result<(), SampleError> {
    let (xd, kd) = (backend.x_dim(), backend.k_dim());
    if kd == 0 {
        return Ok(());
    }
    let bsz = k.len() / kd;
    let s = cfg.samples;
    let mut cands = vec![0.0f32; s * kd];
    let mut lw = vec![0.0f64; s];
    for (b, (xb, kb)) in rows(x, xd, bsz).zip(rows_mut(k, kd, bsz)).enumerate() {
        let mut incoming = [0.0f64];
        backend.evaluate(xb, 1, kb, 1, &mut incoming)?;
        let mut best: Option<(f64, Vec<f32>)> =
            incoming[0].is_finite().then(|| (incoming[0], kb.to_vec()));
        let mut centre: Vec<f64> = kb.iter().map(|v| *v as f64).collect();
        for m in 0..cfg.iterations {
            let level = (cfg.iterations - 1 - m) * cfg.level_stride;
            let alpha = table.alpha_bar(level);
            let std = (1.0 / alpha - 1.0).max(0.0).sqrt();
            fill_normal(&mut stream(seed, 0, b, Lane::KRefine(m as u32)), &mut cands);
            for cand in cands.chunks_exact_mut(kd) {
                for (v, c) in cand.iter_mut().zip(&centre) {
                    *v = (c + std * *v as f64) as f32;
                }
                clip.apply(cand);
            }
            backend.evaluate(xb, 1, &cands, s, &mut lw)?;
            let Some((top, l_top)) = lw
                .iter()
                .copied()
                .enumerate()
                .filter(|(_, v)| v.is_finite())
                .max_by(|p, q| p.1.total_cmp(&q.1))
                .map(|(l, v)| (v, l))
            else {
                continue;
            };
            let mut sum = 0.0;
            centre.iter_mut().for_each(|c| *c = 0.0);
            for (v, cand) in lw.iter().zip(cands.chunks_exact(kd)) {
                let w = (v - top).exp();
                if w == 0.0 {
                    continue;
                }
                sum += w;
                for (c, kv) in centre.iter_mut().zip(cand) {
                    *c += w * *kv as f64;
                }
            }
            centre.iter_mut().for_each(|c| *c /= sum);
            if best.as_ref().is_none_or(|(v, _)| top > *v) {
                best = Some((top, cands[l_top * kd..(l_top + 1) * kd].to_vec()));
            }
        }
        if let Some((_, kbest)) = best {
            kb.copy_from_slice(&kbest);
        }
    }
    Ok(())
}
