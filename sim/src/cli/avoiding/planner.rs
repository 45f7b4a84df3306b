//! The planner every method shares: the trained network (optionally behind the service) or the
//! exact KDE denoiser of the demonstrations.

use anyhow::{Context, bail};
use jm2d_avoiding::kde::{demo_windows, kde_denoiser};
use jm2d_avoiding::plan::{COND_COORDS, Inpainting, PlanCodec, X_DIM};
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

pub(super) fn load_planner(a: &EvalArgs) -> anyhow::Result<LoadedPlanner> {
    match a.planner {
        PlannerKind::Model => {
            let model = jm2d_network::load_denoiser(&a.model)
                .with_context(|| format!("loading the planner {}", a.model.display()))?;
            if model.x_dim() != X_DIM {
                bail!(
                    "model {} has x_dim {}, the Avoiding plan needs {X_DIM}",
                    a.model.display(),
                    model.x_dim()
                );
            }
            let norm = model.normalization().x.clone();
            let codec = PlanCodec::from_min_max(&norm.min, &norm.max);
            let den = Inpainting::new(model, COND_COORDS.to_vec())?;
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
            let demos = make_demos(&demo_args)?;
            anyhow::ensure!(
                a.kde_std.is_finite() && a.kde_std > 0.0,
                "--kde-std must be a positive number (normalised plan units), got {}",
                a.kde_std
            );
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
