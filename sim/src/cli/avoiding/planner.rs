//! The planner every method shares: the trained network (optionally behind the service) or the
//! exact KDE denoiser of the demonstrations.

use anyhow::{Context, bail};
use jm2d_avoiding::kde::{demo_windows, kde_denoiser};
use jm2d_avoiding::plan::{COND_COORDS, Inpainting, LagCond, PlanCodec, X_DIM};
use jm2d_network::PlannerNet;
use jm2d_shared::{Denoiser, Jm2dConfig, NoiseSchedule};

use super::demos::{DemoArgs, check_style, make_demos};
use super::setup::{EvalArgs, PlannerKind};

/// The shared planner: the inpainting-wrapped denoiser and its codec.
pub(super) struct LoadedPlanner {
    pub(super) den: Box<dyn Denoiser>,
    pub(super) codec: PlanCodec,
    pub(super) label: String,
    /// The plan normalisation's raw limits (trained model only).
    pub(super) norm: Option<(Vec<f32>, Vec<f32>)>,
    /// `--via-service`: the service JM2D plans come from (kept alive here; dropping it stops it).
    pub(super) service: Option<jm2d_client::ServiceProcess>,
}

/// The denoiser a trained Avoiding planner samples through and its plan codec: s_0 inpainted,
/// and for a network trained with `--lag-cond` (cond_dim 2) s_0's lag as its condition.
pub(crate) fn planner_denoiser(
    model: PlannerNet,
) -> anyhow::Result<(Inpainting<PlannerNet>, PlanCodec)> {
    if model.x_dim() != X_DIM {
        bail!(
            "the planner has x_dim {}, the Avoiding plan needs {X_DIM}",
            model.x_dim()
        );
    }
    let norm = model.normalization().clone();
    let codec = PlanCodec::from_min_max(&norm.x.min, &norm.x.max);
    let den = match model.cond_dim() {
        0 => Inpainting::new(model, COND_COORDS.to_vec())?,
        2 => Inpainting::with_lag(
            model,
            LagCond::new(codec.clone(), &norm.cond.min, &norm.cond.max)?,
        )?,
        d => bail!(
            "the planner has cond_dim {d}; an Avoiding planner takes 0 (s_0 inpainted) or 2 (s_0's lag, `train avoiding --lag-cond`)"
        ),
    };
    Ok((den, codec))
}

pub(super) fn load_planner(a: &EvalArgs) -> anyhow::Result<LoadedPlanner> {
    match a.planner {
        PlannerKind::Model => {
            let model = jm2d_network::load_denoiser(&a.model)
                .with_context(|| format!("loading the planner {}", a.model.display()))?;
            let norm = model.normalization().x.clone();
            let (den, codec) = planner_denoiser(model)
                .with_context(|| format!("the planner {}", a.model.display()))?;
            let service = if a.via_service {
                Some(
                    jm2d_sim::service_run::SimService {
                        name: jm2d_sim::service_run::unique_name("avoiding"),
                        model: a.model.clone(),
                        denoiser_flags: vec!["--inpaint-avoiding".into()],
                        denoisers: a.denoisers,
                        evaluators: a.evaluators,
                        sampler: Jm2dConfig::default(),
                    }
                    .start()?,
                )
            } else {
                None
            };
            Ok(LoadedPlanner {
                den: Box::new(den),
                codec,
                label: a.model.display().to_string(),
                norm: Some((norm.min, norm.max)),
                service,
            })
        }
        PlannerKind::Kde => {
            let demo_args = DemoArgs {
                per_mode: a.kde_per_mode,
                seed: 0,
                passes: a.kde_passes,
                late_share: a.kde_late_share,
                late_levels: a.kde_late_levels,
                late_from: a.kde_late_from,
                delay_share: a.kde_delay_share,
                late_gaps: a.kde_late_gaps,
                extra_demos: Vec::new(),
                json: false,
                out_dir: a.out_dir.clone(),
            };
            // Checked here first so that an error names the `--kde-` flag the user typed.
            check_style(&demo_args.style(), "--kde-")?;
            anyhow::ensure!(
                a.kde_std.is_finite() && a.kde_std > 0.0,
                "--kde-std must be a positive number (normalised plan units), got {}",
                a.kde_std
            );
            let demos = make_demos(&demo_args)?;
            let rows = demo_windows(&demos, 2);
            let (den, codec) =
                kde_denoiser(&rows, a.kde_std, &COND_COORDS, NoiseSchedule::cosine(100)?)?;
            anyhow::ensure!(!a.via_service, "--via-service needs --planner model");
            Ok(LoadedPlanner {
                den: Box::new(Inpainting::new(den, COND_COORDS.to_vec())?),
                codec,
                label: format!(
                    "kde({} windows, std {}, passes {:?}, delay share {}, late share {} at levels {}..={}, late gaps {:?})",
                    rows.len() / X_DIM,
                    a.kde_std,
                    a.kde_passes,
                    a.kde_delay_share,
                    a.kde_late_share,
                    a.kde_late_from,
                    a.kde_late_levels,
                    a.kde_late_gaps
                ),
                norm: None,
                service: None,
            })
        }
    }
}
