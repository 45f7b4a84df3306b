//! Projection after each denoising step (Christopher et al., "Constrained Synthesis with Projected
//! Diffusion Models"): the iterate is projected onto the constraint set after every reverse step,
//! so the final sample is feasible but may leave the data distribution.

use super::{PlainSettings, plain_spec, reverse_particles};
use crate::denoiser::Denoiser;
use crate::error::SampleError;

/// A caller-supplied projection of one plan row (x_dim values) onto the constraint set, in place.
pub trait Projection: Sync {
    /// `level` is the diffusion level the row is at after the step (0 = clean).
    fn project(&self, level: usize, x: &mut [f32]);
}

/// The identity projection (plain sampling).
#[derive(Debug, Clone, Copy)]
pub struct Identity;

impl Projection for Identity {
    fn project(&self, _: usize, _: &mut [f32]) {}
}

/// Plain reverse diffusion of `particles` rows with `projection` applied after every step.
pub fn projected<D: Denoiser + ?Sized, Q: Projection + ?Sized>(
    denoiser: &D,
    projection: &Q,
    settings: PlainSettings,
    seed: u64,
    particles: usize,
    cond: &[f32],
) -> Result<Vec<f32>, SampleError> {
    let spec = plain_spec(denoiser, settings)?;
    let xd = denoiser.x_dim();
    reverse_particles(
        denoiser,
        &spec,
        seed,
        particles,
        cond,
        &|level, xs: &mut [f32]| {
            for row in xs.chunks_mut(xd.max(1)) {
                projection.project(level, row);
            }
        },
    )
}
