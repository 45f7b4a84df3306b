//! The nested chains' first step evaluates one forward row per particle (all of a particle's
//! chains start from the same x_i) and gives bitwise the plan of one row per chain.

use jm2d_shared::chain::{ChainScratch, denoise_rows, run_chain_rows};
use jm2d_shared::denoiser::Metered;
use jm2d_shared::gmm::{Component, Gmm, GmmDenoiser};
use jm2d_shared::reverse::tweedie;
use jm2d_shared::rng::{Lane, stream};
use jm2d_shared::{ChainRows, ChainSpec, CleanEstimator, Denoiser, NoiseLevel, NoiseSchedule};

fn denoiser() -> GmmDenoiser {
    let gmm = Gmm::new(vec![
        Component {
            weight: 1.0,
            mean: vec![-0.5, 0.3],
            std: 0.15,
        },
        Component {
            weight: 2.0,
            mean: vec![0.6, -0.2],
            std: 0.1,
        },
    ])
    .expect("valid");
    GmmDenoiser::new(gmm, NoiseSchedule::cosine(100).expect("valid"))
}

fn spec(d: &GmmDenoiser, estimator: CleanEstimator) -> ChainSpec {
    ChainSpec {
        schedule: d.train_schedule().strided(10).expect("valid"),
        substeps: 1,
        estimator,
        eta: 1.0,
        stride: 1,
        clip: Some(1.0),
        noise_scale: 0.5,
    }
}

/// The chains the textbook way: one forward row per chain at every step, the first included.
fn reference(d: &GmmDenoiser, spec: &ChainSpec, rows: &ChainRows, x_starts: &[f32]) -> Vec<f32> {
    let (n, p0) = (rows.n_chains, rows.first_particle());
    let mut x: Vec<f32> = (rows.first..rows.first + rows.count)
        .flat_map(|r| x_starts[(r / n - p0) * 2..(r / n - p0 + 1) * 2].to_vec())
        .collect();
    let mut rngs: Vec<_> = (rows.first..rows.first + rows.count)
        .map(|r| stream(rows.seed, rows.step, r / n, Lane::Chain((r % n) as u32)))
        .collect();
    let (stop, at_end) = match spec.estimator {
        CleanEstimator::FullChain => (0, false),
        CleanEstimator::UStepTweedie { u } => (rows.step.saturating_sub(u), true),
        CleanEstimator::Tweedie => (rows.step, true),
        CleanEstimator::Noisy => return x,
    };
    let mut scratch = ChainScratch::default();
    denoise_rows(
        d,
        spec,
        rows.step,
        stop,
        1,
        &mut x,
        &[],
        &mut rngs,
        &mut scratch,
        &mut |_, _| Ok(()),
    )
    .expect("chains");
    if at_end && stop > 0 {
        let level = NoiseLevel {
            timestep: spec.schedule.timestep(stop),
            alpha_bar: spec.schedule.alpha(stop),
        };
        let mut eps = vec![0.0; x.len()];
        d.predict_eps(level, &x, &[], &mut eps).expect("eps");
        let mut x0 = vec![0.0; x.len()];
        tweedie(&x, &eps, level.alpha_bar, spec.clip, &mut x0);
        x = x0;
    }
    x
}

#[test]
fn the_first_step_runs_one_row_per_particle_and_changes_no_bit() {
    let d = denoiser();
    // Rows 3..12 of a 5-chain matrix touch particles 0 (2 rows), 1 (5) and 2 (2).
    let rows = ChainRows {
        seed: 7,
        step: 6,
        n_chains: 5,
        first: 3,
        count: 9,
    };
    let x_starts = [0.9f32, -0.8, -0.3, 0.4, 1.2, 0.1];
    for (estimator, shared_rows) in [
        // 3 particle rows, then 9 rows at each of the 5 later steps.
        (CleanEstimator::FullChain, 3 + 9 * 5),
        // 2 steps (the first shared), then the Tweedie estimate of 9 rows at level 4.
        (CleanEstimator::UStepTweedie { u: 2 }, 3 + 9 + 9),
        // No step: the Tweedie estimate at level 6, where the rows are the particles' x_6.
        (CleanEstimator::UStepTweedie { u: 0 }, 3),
        (CleanEstimator::Tweedie, 3),
    ] {
        let spec = spec(&d, estimator);
        let want = reference(&d, &spec, &rows, &x_starts);
        let metered = Metered::new(&d);
        let mut got = vec![0.0f32; rows.count * 2];
        run_chain_rows(
            &metered,
            &spec,
            &rows,
            &x_starts,
            &[],
            &mut got,
            &mut ChainScratch::default(),
        )
        .expect("chains");
        assert_eq!(got, want, "{estimator:?}: plans differ");
        assert_eq!(
            metered.reading().rows,
            shared_rows,
            "{estimator:?}: forward rows"
        );
        // The chains of one particle did draw different noise.
        if estimator.is_stochastic() {
            assert_ne!(got[4..6], got[6..8], "{estimator:?}");
        }
    }
}
