//! `jm2d-sim donut`: the paper's two toy experiments, with a table, JSON and a PNG per experiment.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use jm2d_shared::gmm::GmmDenoiser;
use jm2d_shared::{Denoiser, Jm2dConfig, NoiseSchedule};
use serde_json::json;

use jm2d_sim::donut::joint::{self, JointMethod};
use jm2d_sim::donut::pair::PairDenoiser;
use jm2d_sim::donut::scenario::DonutScenario;
use jm2d_sim::donut::{RING_RADIUS, constrained, constrained_prior};
use jm2d_sim::plot::{BLUE, GRAY, GREEN, Panel, RED, planar_panels};

/// Which planner the Donut experiments sample from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DonutModel {
    /// The exact ring-mixture denoiser (closed-form noisy score).
    Exact,
    /// The trained ε-network (`jm2d-sim train donut`; default file models/donut.safetensors).
    Net,
}

/// Options of the Donut experiments.
#[derive(Debug, Args)]
pub struct DonutArgs {
    /// Print one JSON object instead of the tables.
    #[arg(long)]
    json: bool,
    /// Planner: the exact mixture denoiser or the trained network.
    #[arg(long, value_enum, default_value_t = DonutModel::Exact)]
    model: DonutModel,
    /// Network model file for `--model net` (default: the shipped models/donut.safetensors).
    #[arg(long)]
    model_path: Option<PathBuf>,
    /// Scenario file (TOML) with the inference-time constraints; default: the shipped donut.toml.
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// Samples per method (the paper uses 64).
    #[arg(long, default_value_t = 64)]
    samples: usize,
    /// Seed of every random stream.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Outer diffusion steps I.
    #[arg(long, default_value_t = 25)]
    steps: usize,
    /// Clean plan candidates per particle and step, N.
    #[arg(long, default_value_t = 32)]
    n: usize,
    /// Model-based candidates per particle and step, N_K (joint experiment).
    #[arg(long, default_value_t = 32)]
    nk: usize,
    /// Gibbs rounds after the sequential initialisation.
    #[arg(long, default_value_t = 3)]
    gibbs_rounds: usize,
    /// Inner chain levels per outer level (1 = the paper; see `Jm2dConfig::inner_substeps`).
    #[arg(long, default_value_t = 1)]
    inner_substeps: usize,
    /// Training steps T of the planner's cosine schedule (the exact denoiser uses it too).
    #[arg(long, default_value_t = 100)]
    train_steps: usize,
    /// Run JM2D through the IPC service (started here with `jm2d-sim evaluator` workers) and check
    /// it against the in-process engine on the same seeds. Needs `--model exact` (the joint
    /// experiment's workers serve the exact 4-D product mixture).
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

pub fn run(args: DonutArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let scenario = match &args.scenario {
        Some(p) => DonutScenario::load(p)?,
        None => DonutScenario::default_scenario(),
    };
    let (ring, model_name): (Box<dyn Denoiser>, String) = match args.model {
        DonutModel::Exact => (
            Box::new(GmmDenoiser::new(
                constrained_prior(),
                NoiseSchedule::cosine(args.train_steps)?,
            )),
            "exact".into(),
        ),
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
            (Box::new(net), path.display().to_string())
        }
    };
    let ring: std::sync::Arc<dyn Denoiser> = ring.into();
    let config = Jm2dConfig {
        steps: args.steps,
        n_chains: args.n,
        n_k: args.nk,
        inner_substeps: args.inner_substeps,
        ..Jm2dConfig::default()
    };
    config.validate()?;
    std::fs::create_dir_all(&args.out_dir)
        .with_context(|| format!("creating {}", args.out_dir.display()))?;

    if args.via_service {
        return via_service(&args, &scenario, &config);
    }

    // (a) Joint sampling, Fig. 3.
    // Start and goal are independent ring draws, so the ring denoiser on both halves is exact.
    let joint_denoiser = PairDenoiser::new(ring.clone())?;
    let mut joint_results = serde_json::Map::new();
    let mut joint_panels = Vec::new();
    let mut joint_rows = Vec::new();
    for method in JointMethod::ALL {
        let m = joint::run(
            method,
            &joint_denoiser,
            &scenario.joint,
            &config,
            args.gibbs_rounds,
            args.samples,
            args.seed,
        )?;
        joint_rows.push((method.name(), m.compatible, m.compatible_unrepaired));
        joint_results.insert(
            method.name().into(),
            json!({"compatible": m.compatible, "compatible_unrepaired": m.compatible_unrepaired}),
        );
        joint_panels.push(joint_panel(method.name(), &m.plan, &scenario));
    }
    let joint_png = args.out_dir.join("joint.png");
    planar_panels(&joint_png, &joint_panels, -1.05, 1.05)?;

    // (b) Constrained generation, Fig. 9.
    let feasible = scenario.constrained.feasible.clone();
    let reference = constrained::reference_samples(&feasible, 1000, args.seed ^ 0xDF);
    let cfg_c = Jm2dConfig {
        n_k: 1,
        ..config.clone()
    };
    let jm2d = constrained::run_jm2d(
        &ring,
        &feasible,
        &reference,
        &cfg_c,
        args.samples,
        args.seed,
    )?;
    let proj = constrained::run_projection(
        &ring,
        &feasible,
        &reference,
        &cfg_c,
        args.samples,
        args.seed,
    )?;
    let background = constrained::run_planner(&ring, &cfg_c, 256, args.seed ^ 0xB6)?;
    let constrained_png = args.out_dir.join("constrained.png");
    planar_panels(
        &constrained_png,
        &[
            constrained_panel("JM2D", &jm2d.samples, &background, &feasible),
            constrained_panel("projection", &proj.samples, &background, &feasible),
        ],
        -1.05,
        1.05,
    )?;
    let wall = started.elapsed().as_secs_f64();

    let out = json!({
        "joint": joint_results,
        "constrained": {
            "jm2d": {"ca": jm2d.ca, "df": jm2d.df, "ood": jm2d.ood, "repaired": jm2d.repaired},
            "projection": {"ca": proj.ca, "df": proj.df, "ood": proj.ood},
        },
        "config": {"samples": args.samples, "seed": args.seed, "steps": args.steps, "n": args.n, "nk": args.nk,
                   "gibbs_rounds": args.gibbs_rounds, "inner_substeps": args.inner_substeps, "model": model_name, "threads": rayon::current_num_threads()},
        "figures": [joint_png.display().to_string(), constrained_png.display().to_string()],
        "wall_s": wall,
    });
    if args.json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!(
            "Donut, joint sampling (Fig. 3): share of mutually compatible samples out of {}",
            args.samples
        );
        println!("{:<12} {:>11} {:>13}", "method", "compatible", "w/o repair");
        for (name, c, u) in joint_rows {
            println!("{name:<12} {c:>11.3} {u:>13.3}");
        }
        println!();
        println!(
            "Donut, constrained generation (Fig. 9): {} samples",
            args.samples
        );
        println!("{:<12} {:>6} {:>8} {:>6}", "method", "CA", "DF", "OOD");
        println!(
            "{:<12} {:>6.3} {:>8.4} {:>6.3}",
            "jm2d", jm2d.ca, jm2d.df, jm2d.ood
        );
        println!(
            "{:<12} {:>6.3} {:>8.4} {:>6.3}",
            "projection", proj.ca, proj.df, proj.ood
        );
        println!(
            "\nfigures: {} {}\nwall time: {wall:.1} s",
            joint_png.display(),
            constrained_png.display()
        );
    }
    Ok(())
}

fn ring_outline() -> Vec<(f64, f64)> {
    (0..=96)
        .map(|i| {
            let t = 2.0 * std::f64::consts::PI * i as f64 / 96.0;
            (RING_RADIUS * t.cos(), RING_RADIUS * t.sin())
        })
        .collect()
}

fn joint_panel(name: &str, plan: &jm2d_shared::Plan, scenario: &DonutScenario) -> Panel {
    let mut p = Panel {
        title: format!("{name} (blue: compatible)"),
        ..Panel::default()
    };
    p.lines.push((ring_outline(), GRAY));
    for o in &scenario.joint.obstacles {
        p.discs.push(((o.center[0], o.center[1]), o.radius, RED));
    }
    for b in 0..plan.particles() {
        let x = plan.x_row(b);
        let k = plan.k_row(b);
        let c = if plan.feasible(b) { BLUE } else { RED };
        p.lines.push((
            vec![
                (x[0] as f64, x[1] as f64),
                (k[0] as f64, k[1] as f64),
                (x[2] as f64, x[3] as f64),
            ],
            c,
        ));
        p.points.push((x[0] as f64, x[1] as f64, c, 3));
        p.points.push((x[2] as f64, x[3] as f64, c, 3));
    }
    p
}

fn constrained_panel(
    name: &str,
    samples: &[[f64; 2]],
    background: &[[f64; 2]],
    feasible: &jm2d_sim::donut::geometry::BoxUnion,
) -> Panel {
    let mut p = Panel {
        title: format!("{name} (green: feasible)"),
        ..Panel::default()
    };
    p.points
        .extend(background.iter().map(|q| (q[0], q[1], GRAY, 2)));
    for b in &feasible.0 {
        p.rects
            .push(((b.lo[0], b.lo[1]), (b.hi[0], b.hi[1]), GREEN));
    }
    p.points.extend(samples.iter().map(|q| {
        (
            q[0],
            q[1],
            if feasible.contains(*q) { GREEN } else { RED },
            3,
        )
    }));
    p
}

/// JM2D on both experiments through the service, next to the in-process engine on the same seeds
/// and the same (exact mixture) planners.
fn via_service(
    args: &DonutArgs,
    scenario: &DonutScenario,
    config: &Jm2dConfig,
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
    let started = Instant::now();
    let mut out = serde_json::Map::new();
    let experiments = [
        (
            "joint",
            jm2d_sim::donut::joint_prior(),
            SimContext::DonutJoint(scenario.joint.clone()),
            config.clone(),
        ),
        (
            "constrained",
            constrained_prior(),
            SimContext::DonutConstrained(scenario.constrained.feasible.clone()),
            Jm2dConfig {
                n_k: 1,
                ..config.clone()
            },
        ),
    ];
    for (name, prior, context, cfg) in experiments {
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
            particles: args.samples,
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
    out.insert("config".into(), json!({"samples": args.samples, "seed": args.seed, "steps": args.steps, "n": args.n, "nk": args.nk, "denoisers": args.denoisers, "evaluators": args.evaluators}));
    if args.json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!("wall time: {wall:.1} s");
    }
    Ok(())
}
