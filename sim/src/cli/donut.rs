//! `jm2d-sim donut`: the paper's two toy experiments as the released code runs them, with a table,
//! JSON and a PNG per experiment.
//!
//! Protocols (`--protocol`): `paper` is the released code's settings (I = 100; constrained N = 512,
//! 64 samples; joint 16 samples, JM2D N = N_K = 128 with its own k candidates per x candidate,
//! Gibbs N = 128, N_K = 16384 at every level, final k refinement 10 × 512). `default` is the same
//! experiment made cheaper for a 2-core machine: I = 25 outer levels (the nested chains still walk
//! the planner's full 100-level grid), constrained N = 128, and 64 joint samples for steadier
//! shares. Any count can be overridden by a flag.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use jm2d_shared::gmm::GmmDenoiser;
use jm2d_shared::sampler::KRefine;
use jm2d_shared::{Denoiser, Jm2dConfig, NoiseSchedule};
use serde_json::json;
use tracing::info;

use jm2d_sim::donut::constrained::{self, ConstrainedTask};
use jm2d_sim::donut::data::DonutData;
use jm2d_sim::donut::geometry::FeasibleSet;
use jm2d_sim::donut::joint::{self, JointMethod, JointSettings};
use jm2d_sim::donut::pair::PairDenoiser;
use jm2d_sim::donut::scenario::{
    self, CONSTRAINED_PATH, ConstrainedScenario, JOINT_PATH, JointScenario,
};
use jm2d_sim::plot::{BLUE, GRAY, GREEN, Panel, RED, planar_panels};

/// Which planner the Donut experiments sample from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DonutModel {
    /// The scenario data's exact (ring mixture) or near-exact (annulus) denoiser.
    Exact,
    /// The trained ε-network (`jm2d-sim train donut`; default file models/donut.safetensors,
    /// trained on the annulus of the shipped scenarios).
    Net,
}

/// Which settings to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Protocol {
    /// Sized for a 2-core machine (I = 25 outer levels with the nested chains on the planner's
    /// full grid, constrained N = 128, joint N = N_K = 128, Gibbs N_K = 16384, 64 samples each).
    Default,
    /// The released code's settings (I = 100, constrained N = 512 × 64 samples, joint 16 samples
    /// with N = N_K = 128, Gibbs N_K = 16384).
    Paper,
}

/// Which experiments to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Experiments {
    Both,
    Joint,
    Constrained,
}

/// Options of the Donut experiments.
#[derive(Debug, Args)]
pub struct DonutArgs {
    /// Print one JSON object instead of the tables.
    #[arg(long)]
    json: bool,
    /// Settings of both experiments; the flags below override single counts.
    #[arg(long, value_enum, default_value_t = Protocol::Default)]
    protocol: Protocol,
    /// Run only one of the experiments.
    #[arg(long, value_enum, default_value_t = Experiments::Both)]
    experiments: Experiments,
    /// Planner: the data's exact denoiser or the trained network.
    #[arg(long, value_enum, default_value_t = DonutModel::Exact)]
    model: DonutModel,
    /// Network model file for `--model net` (default: the shipped models/donut.safetensors).
    #[arg(long)]
    model_path: Option<PathBuf>,
    /// Constrained scenario file (TOML); default: the shipped sim/scenarios/donut/constrained.toml.
    #[arg(long)]
    constrained: Option<PathBuf>,
    /// Joint scenario file (TOML); default: the shipped sim/scenarios/donut/joint.toml.
    #[arg(long)]
    joint: Option<PathBuf>,
    /// Seed of every random stream.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Outer diffusion levels I (default 25; paper 100).
    #[arg(long)]
    steps: Option<usize>,
    /// Samples per method, both experiments (default 64 / 64; paper 64 constrained, 16 joint).
    #[arg(long)]
    samples: Option<usize>,
    /// Clean plan candidates per particle and step N, both experiments and Gibbs (default 128 /
    /// 128; paper 512 / 128).
    #[arg(long)]
    n: Option<usize>,
    /// Model-based candidates N_K of JM2D and of the sequential baseline's k | x (default and
    /// paper 128).
    #[arg(long)]
    nk: Option<usize>,
    /// N_K of Gibbs' k | x step (default and paper 16384).
    #[arg(long)]
    gibbs_nk: Option<usize>,
    /// Share JM2D's N_K model-based candidates among a particle's N plan candidates instead of
    /// drawing N_K for each (the released code draws them per plan candidate).
    #[arg(long)]
    shared_k: bool,
    /// Skip the final k refinement of the joint methods (the released code runs it).
    #[arg(long)]
    no_refine: bool,
    /// Inner chain levels per outer level (`Jm2dConfig::inner_substeps`). Default: T / I, so that
    /// the nested chains walk the planner's full T-level grid whatever I is (at I = T = 100, the
    /// paper protocol, that is 1: the chains walk the outer levels, as in Alg. 2).
    #[arg(long)]
    inner_substeps: Option<usize>,
    /// η of JM2D's outer update in x, both experiments (1 = DDPM, as the released code; 0 =
    /// deterministic DDIM).
    #[arg(long, default_value_t = 1.0)]
    eta: f64,
    /// Training steps T of the planner's cosine schedule (the exact denoisers use it too).
    #[arg(long, default_value_t = 100)]
    train_steps: usize,
    /// Run JM2D through the IPC service (started here with `jm2d-sim evaluator` workers) and check
    /// it against the in-process engine on the same seeds. Needs `--model exact`, ring-mixture
    /// scenarios (the service serves mixture model files, e.g. sim/scenarios/donut/ring_*.toml)
    /// and shares the k candidates (`--shared-k` is implied).
    #[arg(long)]
    via_service: bool,
    /// Denoiser workers of the service (`--via-service`).
    #[arg(long, default_value_t = 1)]
    denoisers: usize,
    /// Potential evaluators of the service (`--via-service`).
    #[arg(long, default_value_t = 1)]
    evaluators: usize,
    /// Directory for the PNG figures.
    #[arg(long, default_value = "out/donut")]
    out_dir: PathBuf,
}

/// Every count of one run, after the protocol and the overrides.
#[derive(Debug, Clone, serde::Serialize)]
struct Settings {
    steps: usize,
    constrained_samples: usize,
    constrained_n: usize,
    joint_samples: usize,
    joint_n: usize,
    joint_nk: usize,
    gibbs_nk: usize,
    k_per_x: bool,
    refine: Option<KRefine>,
    inner_substeps: usize,
}

impl Settings {
    fn of(a: &DonutArgs) -> Self {
        let p = match a.protocol {
            Protocol::Default => Settings {
                steps: 25,
                constrained_samples: 64,
                constrained_n: 128,
                joint_samples: 64,
                joint_n: 128,
                joint_nk: 128,
                gibbs_nk: 16384,
                k_per_x: true,
                refine: Some(KRefine::default()),
                inner_substeps: 0,
            },
            Protocol::Paper => Settings {
                steps: 100,
                constrained_samples: 64,
                constrained_n: 512,
                joint_samples: 16,
                joint_n: 128,
                joint_nk: 128,
                gibbs_nk: 16384,
                k_per_x: true,
                refine: Some(KRefine::default()),
                inner_substeps: 0,
            },
        };
        let steps = a.steps.unwrap_or(p.steps);
        Settings {
            steps,
            constrained_samples: a.samples.unwrap_or(p.constrained_samples),
            constrained_n: a.n.unwrap_or(p.constrained_n),
            joint_samples: a.samples.unwrap_or(p.joint_samples),
            joint_n: a.n.unwrap_or(p.joint_n),
            joint_nk: a.nk.unwrap_or(p.joint_nk),
            gibbs_nk: a.gibbs_nk.unwrap_or(p.gibbs_nk),
            k_per_x: p.k_per_x && !a.shared_k && !a.via_service,
            refine: if a.no_refine { None } else { p.refine },
            // Coarse chains under-disperse multi-modal posteriors (README, Donut finding): both
            // protocols walk the planner's full grid, T / I inner levels per outer level.
            inner_substeps: a
                .inner_substeps
                .unwrap_or((a.train_steps / steps.max(1)).max(1)),
        }
    }

    /// JM2D's joint sampler settings: the released code's fixed 100-level linear-β k schedule
    /// (β 1e-4 → 0.02, read at the planner's noise level), candidates clipped to p0's box [−1, 1]².
    fn joint_config(&self) -> Jm2dConfig {
        Jm2dConfig {
            steps: self.steps,
            n_chains: self.joint_n,
            n_k: self.joint_nk,
            inner_substeps: self.inner_substeps,
            k_levels: Some(100),
            k_beta_start: 1e-4,
            k_beta_end: 0.02,
            clip_k: Some(1.0),
            k_per_x: self.k_per_x,
            k_refine: self.refine,
            ..Jm2dConfig::default()
        }
    }

    fn constrained_config(&self) -> Jm2dConfig {
        Jm2dConfig {
            steps: self.steps,
            n_chains: self.constrained_n,
            n_k: 1,
            inner_substeps: self.inner_substeps,
            ..Jm2dConfig::default()
        }
    }
}

/// The planner for one scenario's data.
fn planner(
    args: &DonutArgs,
    data: &DonutData,
) -> anyhow::Result<(std::sync::Arc<dyn Denoiser>, String)> {
    match args.model {
        DonutModel::Exact => Ok((
            data.denoiser(NoiseSchedule::cosine(args.train_steps)?)
                .into(),
            "exact".into(),
        )),
        DonutModel::Net => {
            let path = match &args.model_path {
                Some(p) => p.clone(),
                None => jm2d_network::models::default_path("donut").with_context(|| {
                    format!(
                        "no shipped Donut model; looked in {:?} (train one: jm2d-sim train donut)",
                        jm2d_network::models::candidates("donut")
                    )
                })?,
            };
            let net = jm2d_network::MlpDenoiser::load(&path)
                .with_context(|| format!("loading {}", path.display()))?;
            anyhow::ensure!(
                net.x_dim() == 2 && net.cond_dim() == 0,
                "{}: the Donut needs an unconditional 2-D model, got x_dim {} cond_dim {}",
                path.display(),
                net.x_dim(),
                net.cond_dim()
            );
            Ok((std::sync::Arc::new(net), path.display().to_string()))
        }
    }
}

pub fn run(args: DonutArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let c_path = scenario_name(args.constrained.as_deref(), CONSTRAINED_PATH);
    let j_path = scenario_name(args.joint.as_deref(), JOINT_PATH);
    let c_scn: ConstrainedScenario = match &args.constrained {
        Some(p) => scenario::load(p)?,
        None => ConstrainedScenario::default_scenario(),
    };
    let j_scn: JointScenario = match &args.joint {
        Some(p) => scenario::load(p)?,
        None => JointScenario::default_scenario(),
    };
    let s = Settings::of(&args);
    let joint_cfg = Jm2dConfig {
        eta: args.eta,
        ..s.joint_config()
    };
    let c_cfg = Jm2dConfig {
        eta: args.eta,
        ..s.constrained_config()
    };
    joint_cfg.validate()?;
    c_cfg.validate()?;
    anyhow::ensure!(
        s.gibbs_nk >= 1,
        "--gibbs-nk must be at least 1, got {}",
        s.gibbs_nk
    );
    std::fs::create_dir_all(&args.out_dir)
        .with_context(|| format!("creating {}", args.out_dir.display()))?;
    if args.via_service {
        return via_service(&args, &c_scn, &j_scn, &joint_cfg, &c_cfg, &s);
    }
    let mut out = serde_json::Map::new();
    let mut figures = Vec::new();
    let mut model_name = String::new();

    if args.experiments != Experiments::Constrained {
        // (a) Joint sampling, Fig. 2/3. The two points are independent draws of the data, so the
        // 2-D denoiser on both halves is exact.
        let (ring, name) = planner(&args, &j_scn.data)?;
        model_name = name;
        let denoiser = PairDenoiser::new(ring)?;
        let settings = JointSettings {
            jm2d: joint_cfg.clone(),
            gibbs: Jm2dConfig {
                k_per_x: false,
                ..joint_cfg.clone()
            },
            gibbs_n_k: s.gibbs_nk,
        };
        let data = j_scn.data.clone();
        let is_ood = move |p: [f64; 2]| data.is_ood(p);
        let mut results = serde_json::Map::new();
        let mut panels = Vec::new();
        let mut rows = Vec::new();
        for method in JointMethod::ALL {
            let t0 = Instant::now();
            let m = joint::run(
                method,
                &denoiser,
                &j_scn.joint,
                &settings,
                s.joint_samples,
                args.seed,
                &is_ood,
            )?;
            let wall = t0.elapsed().as_secs_f64();
            info!(
                method = method.name(),
                compatible = m.compatible,
                wall_s = wall,
                "joint"
            );
            results.insert(
                method.name().into(),
                json!({"compatible": m.compatible, "repaired": m.repaired, "ood": m.ood, "admissible": m.admissible, "fallback": m.fallback,
                       "mean_objective": finite_or_null(m.mean_objective), "wall_s": wall}),
            );
            rows.push((
                method.name(),
                m.compatible,
                m.repaired,
                m.admissible,
                m.ood,
                wall,
            ));
            panels.push(joint_panel(method.name(), &m.plan, &j_scn));
        }
        let png = args.out_dir.join("joint.png");
        planar_panels(&png, &panels, -1.1, 1.1)?;
        figures.push(png.display().to_string());
        out.insert("joint".into(), results.into());
        if !args.json {
            println!(
                "Donut, joint sampling (Fig. 2/3): share of mutually compatible samples out of {} (no repair; repairs apart)",
                s.joint_samples
            );
            println!(
                "{:<12} {:>11} {:>9} {:>11} {:>6} {:>8}",
                "method", "compatible", "repaired", "admissible", "OOD", "wall s"
            );
            for (name, c, r, a, o, w) in rows {
                println!("{name:<12} {c:>11.3} {r:>9.3} {a:>11.3} {o:>6.3} {w:>8.1}");
            }
            println!();
        }
    }

    if args.experiments != Experiments::Joint {
        // (b) Constrained generation, Fig. 9.
        let (ring, name) = planner(&args, &c_scn.data)?;
        model_name = name;
        let reference =
            constrained::reference_samples(&c_scn.data, &c_scn.feasible, 1000, args.seed ^ 0xDF);
        if reference.len() < 1000 {
            tracing::warn!(
                found = reference.len(),
                "the feasible set has (almost) no mass on the data: {} of 1000 reference samples \
                 found in 1e8 draws, so DF is inf (or unreliable); move the feasible region onto \
                 the data",
                reference.len()
            );
        }
        let task = ConstrainedTask {
            data: &c_scn.data,
            feasible: &c_scn.feasible,
            reference: &reference,
        };
        let n = s.constrained_samples;
        let t0 = Instant::now();
        let jm2d = constrained::run_jm2d(&ring, task, &c_cfg, n, args.seed)?;
        let jm2d_s = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let proj = constrained::run_projection(&ring, task, &c_cfg, n, args.seed)?;
        let proj_s = t1.elapsed().as_secs_f64();
        let background = constrained::run_planner(&ring, &c_cfg, 256, args.seed ^ 0xB6)?;
        let png = args.out_dir.join("constrained.png");
        planar_panels(
            &png,
            &[
                constrained_panel("JM2D", &jm2d.samples, &background, &c_scn),
                constrained_panel("projection", &proj.samples, &background, &c_scn),
            ],
            -1.3,
            1.1,
        )?;
        figures.push(png.display().to_string());
        out.insert(
            "constrained".into(),
            json!({
                "jm2d": {"ca": jm2d.ca, "repaired": jm2d.repaired, "df": jm2d.df, "ood": jm2d.ood, "fallback": jm2d.fallback, "wall_s": jm2d_s},
                "projection": {"ca": proj.ca, "df": proj.df, "ood": proj.ood, "wall_s": proj_s},
            }),
        );
        if !args.json {
            println!(
                "Donut, constrained generation (Fig. 9): {n} samples (CA without repair; repairs apart)"
            );
            println!(
                "{:<12} {:>6} {:>9} {:>8} {:>6} {:>8}",
                "method", "CA", "repaired", "DF", "OOD", "wall s"
            );
            println!(
                "{:<12} {:>6.3} {:>9.3} {:>8.4} {:>6.3} {:>8.1}",
                "jm2d", jm2d.ca, jm2d.repaired, jm2d.df, jm2d.ood, jm2d_s
            );
            println!(
                "{:<12} {:>6.3} {:>9} {:>8.4} {:>6.3} {:>8.1}",
                "projection", proj.ca, "-", proj.df, proj.ood, proj_s
            );
            println!();
        }
    }
    let wall = started.elapsed().as_secs_f64();
    out.insert(
        "config".into(),
        json!({
            "scenario": {"constrained": c_path, "joint": j_path},
            "protocol": format!("{:?}", args.protocol).to_lowercase(),
            "seed": args.seed,
            "settings": s,
            "k_schedule": {"levels": joint_cfg.k_levels, "beta_start": joint_cfg.k_beta_start,
                           "beta_end": joint_cfg.k_beta_end, "clip_k": joint_cfg.clip_k},
            "train_steps": args.train_steps,
            "eta": args.eta,
            "model": model_name,
            "threads": rayon::current_num_threads(),
        }),
    );
    out.insert("figures".into(), json!(figures));
    out.insert("wall_s".into(), json!(wall));
    if args.json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!("figures: {}\nwall time: {wall:.1} s", figures.join(" "));
    }
    Ok(())
}

/// JSON has no NaN: a mean over no samples is null.
fn finite_or_null(v: f64) -> serde_json::Value {
    if v.is_finite() { json!(v) } else { json!(null) }
}

fn circle(r: f64, centre: (f64, f64)) -> Vec<(f64, f64)> {
    (0..=96)
        .map(|i| {
            let t = std::f64::consts::TAU * i as f64 / 96.0;
            (centre.0 + r * t.cos(), centre.1 + r * t.sin())
        })
        .collect()
}

fn joint_panel(name: &str, plan: &jm2d_shared::Plan, scn: &JointScenario) -> Panel {
    let mut p = Panel {
        title: format!("{name} (blue: compatible)"),
        ..Panel::default()
    };
    for r in scn.data.outline_radii() {
        p.lines.push((circle(r, (0.0, 0.0)), GRAY));
    }
    for o in &scn.joint.obstacles {
        p.discs.push(((o.center[0], o.center[1]), o.radius, RED));
    }
    for b in 0..plan.particles() {
        let x = plan.x_row(b);
        let k = plan.k_row(b);
        let q = scn.joint.k_map.point([k[0] as f64, k[1] as f64]);
        let c = if plan.feasible(b) { BLUE } else { RED };
        p.lines.push((
            vec![
                (x[0] as f64, x[1] as f64),
                (q[0], q[1]),
                (x[2] as f64, x[3] as f64),
            ],
            c,
        ));
        p.points.push((x[0] as f64, x[1] as f64, c, 3));
        p.points.push((x[2] as f64, x[3] as f64, c, 3));
        p.points.push((q[0], q[1], GREEN, 3));
    }
    p
}

fn constrained_panel(
    name: &str,
    samples: &[[f64; 2]],
    background: &[[f64; 2]],
    scn: &ConstrainedScenario,
) -> Panel {
    let mut p = Panel {
        title: format!("{name} (green: feasible)"),
        ..Panel::default()
    };
    p.points
        .extend(background.iter().map(|q| (q[0], q[1], GRAY, 2)));
    match &scn.feasible {
        FeasibleSet::Boxes(boxes) => {
            for b in boxes {
                p.rects
                    .push(((b.lo[0], b.lo[1]), (b.hi[0], b.hi[1]), GREEN));
            }
        }
        FeasibleSet::OutsideSuperellipse(obstacle) => {
            // The obstacle's outline (its |y| ≤ 1.1 part: the plot's window).
            let e = obstacle.exponent;
            let outline = (0..=400)
                .map(|i| {
                    let t = std::f64::consts::TAU * i as f64 / 400.0;
                    let (c, s) = (t.cos(), t.sin());
                    (
                        obstacle.center[0]
                            + obstacle.semi_axes[0] * c.signum() * c.abs().powf(2.0 / e),
                        obstacle.center[1]
                            + obstacle.semi_axes[1] * s.signum() * s.abs().powf(2.0 / e),
                    )
                })
                .filter(|q| q.1.abs() <= 1.1)
                .collect();
            p.lines.push((outline, RED));
        }
    }
    p.points.extend(samples.iter().map(|q| {
        (
            q[0],
            q[1],
            if scn.feasible.contains(*q) {
                GREEN
            } else {
                RED
            },
            3,
        )
    }));
    p
}

/// JM2D on both experiments through the service, next to the in-process engine on the same seeds
/// and the same (exact mixture) planners.
fn via_service(
    args: &DonutArgs,
    c_scn: &ConstrainedScenario,
    j_scn: &JointScenario,
    joint_cfg: &Jm2dConfig,
    c_cfg: &Jm2dConfig,
    s: &Settings,
) -> anyhow::Result<()> {
    use jm2d_client::PlanOrder;
    use jm2d_service::model::GmmModelFile;
    use jm2d_shared::schedule::ScheduleKind;
    use jm2d_shared::{InProcessBackend, Jm2dSampler, PlanRequest};
    use jm2d_sim::service_ctx::SimContext;
    use jm2d_sim::service_run::{SimService, unique_name};

    anyhow::ensure!(
        args.model == DonutModel::Exact,
        "--via-service needs --model exact (see --help)"
    );
    let ring = |data: &DonutData, which: &str| {
        data.as_gmm().with_context(|| {
            format!(
                "--via-service needs ring-mixture data in the {which} scenario (the service serves mixture model files), e.g. --{which} sim/scenarios/donut/ring_{which}.toml"
            )
        })
    };
    let j_ring = ring(&j_scn.data, "joint")?;
    let c_ring = ring(&c_scn.data, "constrained")?;
    let started = Instant::now();
    let mut out = serde_json::Map::new();
    let experiments = [
        (
            "joint",
            jm2d_sim::donut::joint_prior(&j_ring),
            SimContext::DonutJoint(j_scn.joint.clone()),
            joint_cfg.clone(),
            s.joint_samples,
        ),
        (
            "constrained",
            c_ring,
            SimContext::DonutConstrained(c_scn.feasible.clone()),
            c_cfg.clone(),
            s.constrained_samples,
        ),
    ];
    for (name, prior, context, cfg, samples) in experiments {
        let model = GmmModelFile {
            train_steps: args.train_steps,
            schedule: ScheduleKind::Cosine,
            components: prior.components().to_vec(),
        };
        let model_path = args.out_dir.join(format!("donut_{name}_model.toml"));
        std::fs::write(&model_path, model.to_toml().map_err(anyhow::Error::msg)?)?;
        let service = SimService {
            name: unique_name(&format!("donut-{name}")),
            model: model_path,
            denoiser_flags: vec![],
            denoisers: args.denoisers,
            evaluators: args.evaluators,
            sampler: cfg.clone(),
        }
        .start()?;
        let mut client = service.connect()?;
        let request = PlanRequest {
            seed: args.seed,
            particles: samples,
            cond: vec![],
        };
        let t0 = Instant::now();
        let order = PlanOrder {
            request: request.clone(),
            config: Some(cfg.clone()),
            k_dim: context.k_dim(),
            context: context.encode()?,
            deadline_unix_ms: None,
        };
        let remote = client.plan(order, Instant::now() + std::time::Duration::from_secs(600))?;
        let service_s = t0.elapsed().as_secs_f64();
        drop(client);
        drop(service);

        let t1 = Instant::now();
        let denoiser = GmmDenoiser::new(prior, NoiseSchedule::cosine(args.train_steps)?);
        let potential = context.potential()?;
        let local = Jm2dSampler::new(
            InProcessBackend::new(&denoiser, potential.as_ref(), cfg.chain_block),
            cfg,
        )?
        .sample(&request)?;
        let inproc_s = t1.elapsed().as_secs_f64();
        let max_abs_diff = remote
            .x
            .iter()
            .zip(&local.x)
            .chain(remote.k.iter().zip(&local.k))
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        let share = |p: &jm2d_shared::Plan| {
            (0..p.particles()).filter(|b| p.feasible(*b)).count() as f64
                / p.particles().max(1) as f64
        };
        let same_feasibility =
            (0..local.particles()).all(|b| local.feasible(b) == remote.feasible(b));
        out.insert(
            name.into(),
            json!({
                "jm2d_service": {"feasible": share(&remote), "wall_s": service_s},
                "jm2d_inproc": {"feasible": share(&local), "wall_s": inproc_s},
                "max_abs_diff": max_abs_diff,
                "same_feasibility": same_feasibility,
            }),
        );
        if !args.json {
            println!(
                "{name:<12} JM2D feasible share: service {:.3} ({service_s:.1} s), in-process {:.3} ({inproc_s:.1} s); max |Δ| = {max_abs_diff:.2e}, same feasibility: {same_feasibility}",
                share(&remote),
                share(&local)
            );
        }
        anyhow::ensure!(
            same_feasibility && max_abs_diff <= 1e-5,
            "{name}: the service's plan differs from the in-process plan (max |Δ| = {max_abs_diff:e})"
        );
    }
    let wall = started.elapsed().as_secs_f64();
    out.insert("wall_s".into(), json!(wall));
    out.insert(
        "config".into(),
        json!({"scenario": {"constrained": scenario_name(args.constrained.as_deref(), CONSTRAINED_PATH),
                            "joint": scenario_name(args.joint.as_deref(), JOINT_PATH)},
               "seed": args.seed, "settings": s, "denoisers": args.denoisers, "evaluators": args.evaluators}),
    );
    if args.json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!("wall time: {wall:.1} s");
    }
    Ok(())
}

fn scenario_name(p: Option<&Path>, default: &str) -> String {
    p.map_or(default.to_string(), |p| p.display().to_string())
}
