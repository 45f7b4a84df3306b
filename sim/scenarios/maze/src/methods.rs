//! The compared methods as in-process [`PlanSource`]s (paper Sec. 5.1):
//! - `dp`: the Diffusion Policy alone, no filter;
//! - `rail`: sequential — x ~ p_θ, then the backup k for it: by default the release's local
//!   trajectory optimisation from k = 0 ([`crate::trajopt`]), or k | x by model-based diffusion
//!   ([`RailBackup::Sampled`]);
//! - `gibbs`: alternate x | k (conditional generation) and k | x (MBD);
//! - `jm2d`: the joint sampler over (x, k) with the filter's potential.
//!
//! All sample one particle per plan in the planner's normalised units; the filter's potential
//! (bound to the current state) maps them to physical actions and backups.

use jm2d_shared::baselines::{self, PlainSettings};
use jm2d_shared::sampler::KRefine;
use jm2d_shared::{Denoiser, InProcessBackend, Jm2dConfig, Jm2dSampler, PlanRequest};
use serde::{Deserialize, Serialize};

use crate::controller::{PlanQuery, PlanSource, Proposal};
use crate::error::MazeError;
use crate::filter::{Affine, SafetyFilter, X_DIM};
use crate::plan_layout::PlanLayout;
use crate::trajopt::{RELEASED_TRAJOPT_ITERATIONS, RailBackup, local_backup};

/// A trained planner, its normalisation of conditions (plans use the filter's ActionScale) and
/// its row layout (which condition it reads).
#[derive(Clone, Copy)]
pub struct PlannerModel<'a> {
    pub denoiser: &'a dyn Denoiser,
    pub cond: &'a Affine,
    pub layout: PlanLayout,
}

impl std::fmt::Debug for PlannerModel<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PlannerModel")
            .field("x_dim", &self.denoiser.x_dim())
            .field("cond_dim", &self.denoiser.cond_dim())
            .field("layout", &self.layout)
            .finish()
    }
}

impl<'a> PlannerModel<'a> {
    pub fn new(
        denoiser: &'a dyn Denoiser,
        cond: &'a Affine,
        layout: PlanLayout,
    ) -> Result<Self, MazeError> {
        for (field, got, expected) in [
            ("planner x_dim", denoiser.x_dim(), X_DIM),
            ("planner cond_dim", denoiser.cond_dim(), layout.cond_dim()),
            ("condition normalisation", cond.dim(), layout.cond_dim()),
        ] {
            if got != expected {
                return Err(MazeError::Length {
                    field,
                    expected,
                    got,
                });
            }
        }
        Ok(Self {
            denoiser,
            cond,
            layout,
        })
    }
}

/// MPPI iterations of the release's final backup refinement.
pub const RELEASED_REFINE_ITERATIONS: usize = 3;
/// Samples per MPPI iteration of the release's final backup refinement.
pub const RELEASED_REFINE_SAMPLES: usize = 512;

/// The final k refinement of `iterations` MPPI iterations × `samples` samples, coarse to fine
/// over the `steps`-level k schedule and ending at level 0 (None for 0 iterations).
pub fn k_refine(steps: usize, iterations: usize, samples: usize) -> Option<KRefine> {
    (iterations > 0).then(|| KRefine {
        iterations,
        samples,
        level_stride: (steps.saturating_sub(1) / iterations.saturating_sub(1).max(1)).max(1),
    })
}

/// `config` with the release's JM2D backup settings on the large maze: N_K backup candidates
/// per plan candidate (`k_per_x`) and the final refinement of
/// [`RELEASED_REFINE_ITERATIONS`] × [`RELEASED_REFINE_SAMPLES`].
pub fn released_backup_settings(config: Jm2dConfig) -> Jm2dConfig {
    Jm2dConfig {
        k_per_x: true,
        k_refine: k_refine(
            config.steps,
            RELEASED_REFINE_ITERATIONS,
            RELEASED_REFINE_SAMPLES,
        ),
        ..config
    }
}

/// `config` with the model-based candidates clipped to `filter`'s backup box (the variant's
/// sub-box of the normalised k, [`crate::KBox::clip_box`]), as the release clips its parameter
/// samples to [k_lb, k_ub]: every candidate is an admissible backup.
pub fn with_backup_box(config: &Jm2dConfig, filter: &SafetyFilter) -> Jm2dConfig {
    Jm2dConfig {
        clip_k_box: Some(filter.config.k_box().clip_box()),
        ..config.clone()
    }
}

/// Which method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Hash, PartialOrd, Ord)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    Dp,
    Rail,
    Gibbs,
    Jm2d,
}

impl Method {
    pub const ALL: [Method; 4] = [Method::Dp, Method::Rail, Method::Gibbs, Method::Jm2d];
    pub fn name(self) -> &'static str {
        match self {
            Method::Dp => "dp",
            Method::Rail => "rail",
            Method::Gibbs => "gibbs",
            Method::Jm2d => "jm2d",
        }
    }
    pub fn parse(s: &str) -> Result<Self, MazeError> {
        Self::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                MazeError::Other(format!("unknown method {s:?} (dp, rail, gibbs, jm2d)"))
            })
    }
}

/// An in-process plan source for one method.
#[derive(Debug)]
pub struct InProcessSource<'a> {
    pub method: Method,
    pub model: PlannerModel<'a>,
    /// Sampler settings (I, N, N_K, …); DP uses I and the clipping only.
    pub config: Jm2dConfig,
    /// Gibbs rounds after the initial sequential sample.
    pub gibbs_rounds: usize,
    /// How RAIL finds its backup.
    pub rail_backup: RailBackup,
}

impl PlanSource for InProcessSource<'_> {
    fn name(&self) -> &str {
        self.method.name()
    }
    fn filtered(&self) -> bool {
        self.method != Method::Dp
    }
    fn propose(&mut self, q: &PlanQuery<'_>) -> Result<Proposal, MazeError> {
        let cond = self
            .model
            .cond
            .normalise(&self.model.layout.condition(&q.cond));
        let req = PlanRequest {
            seed: q.seed,
            particles: 1,
            cond,
        };
        let potential = q.filter.potential(q.state);
        let config = with_backup_box(&self.config, q.filter);
        let d = self.model.denoiser;
        let err =
            |e: jm2d_shared::SampleError| MazeError::Other(format!("{}: {e}", self.method.name()));
        // One plain reverse diffusion of the planner (DP alone, and RAIL's plan before its backup).
        let plain_plan = || {
            baselines::sample_planner(d, PlainSettings::from(&config), req.seed, 1, &req.cond)
                .map_err(err)
        };
        let (x, k) = match self.method {
            Method::Dp => (plain_plan()?, None),
            Method::Rail if self.rail_backup == RailBackup::Trajopt => {
                let x = plain_plan()?;
                let actions = q.filter.scale.actions(&x[..X_DIM]);
                let r = q.filter.rollout(&q.state, &actions);
                // The release optimises the backup only for a plan whose head is safe.
                let k = if r.prefix_safe {
                    local_backup(q.filter, &r, RELEASED_TRAJOPT_ITERATIONS)
                } else {
                    None
                };
                return Ok(Proposal { actions, k });
            }
            Method::Rail => {
                let p = baselines::sequential(d, &potential, &config, &req).map_err(err)?;
                (p.x, Some(p.k))
            }
            Method::Gibbs => {
                let p = baselines::gibbs(d, &potential, &config, &req, self.gibbs_rounds)
                    .map_err(err)?;
                (p.x, Some(p.k))
            }
            Method::Jm2d => {
                let backend = InProcessBackend::new(d, &potential, config.chain_block);
                let mut s = Jm2dSampler::new(backend, config).map_err(|e| err(e.into()))?;
                let p = s.sample(&req).map_err(err)?;
                (p.x, Some(p.k))
            }
        };
        let actions = q.filter.scale.actions(&x[..X_DIM]);
        let k = k.map(|k| {
            q.filter
                .config
                .k_box()
                .k_from_norm([k[0] as f64, k[1] as f64])
        });
        Ok(Proposal { actions, k })
    }
}
