//! Safety invariant: filtered control (rail, gibbs, jm2d) never collides, over thousands of env
//! steps across paddings and backup variants, with planners that push into the walls. DP alone
//! with the same planner does collide (so the check can fail).

use jm2d_maze::controller::run_episode;
use jm2d_maze::dynamics::State;
use jm2d_maze::experiment::EpisodeRules;
use jm2d_maze::methods::{InProcessSource, Method, PlannerModel};
use jm2d_maze::trajopt::RailBackup;
use jm2d_maze::{
    ActionScale, Affine, BackupVariant, FilterConfig, Maze, PlanLayout, SafetyFilter, Walls,
};
use jm2d_shared::denoiser::check_shapes;
use jm2d_shared::error::DenoiseError;
use jm2d_shared::{Denoiser, Jm2dConfig, NoiseLevel, NoiseSchedule};

/// Exact denoiser of plans x ~ N(μ(cond), s² I): μ = `gain` × the unit direction from the
/// current position (cond[4..6]) to the goal (cond[8..10]) for every action: a planner that
/// heads straight at the goal, through walls.
struct StraightAtGoal {
    schedule: NoiseSchedule,
    gain: f32,
    std: f32,
}

impl Denoiser for StraightAtGoal {
    fn x_dim(&self) -> usize {
        64
    }
    fn cond_dim(&self) -> usize {
        10
    }
    fn train_schedule(&self) -> &NoiseSchedule {
        &self.schedule
    }
    fn predict_eps(
        &self,
        level: NoiseLevel,
        x: &[f32],
        cond: &[f32],
        eps: &mut [f32],
    ) -> Result<(), DenoiseError> {
        let rows = check_shapes(self, x, cond, eps)?;
        let a = level.alpha_bar as f32;
        let var = a * self.std * self.std + 1.0 - a;
        for r in 0..rows {
            let c = &cond[r * 10..(r + 1) * 10];
            let (dx, dy) = (c[8] - c[4], c[9] - c[5]);
            let n = dx.hypot(dy).max(1e-6);
            let mu = [self.gain * dx / n, self.gain * dy / n];
            for i in 0..64 {
                let v = x[r * 64 + i] - a.sqrt() * mu[i % 2];
                eps[r * 64 + i] = (1.0 - a).sqrt() * v / var;
            }
        }
        Ok(())
    }
}

#[test]
fn filtered_methods_never_collide() {
    let maze = match Maze::builtin("medium") {
        Some(Ok(m)) => m,
        other => panic!("{other:?}"),
    };
    let planners = [(0.8, 0.4), (0.0, 1.0)].map(|(gain, std)| StraightAtGoal {
        schedule: NoiseSchedule::cosine(100).expect("schedule"),
        gain,
        std,
    });
    let cond_scale = Affine::identity(10);
    let config = Jm2dConfig {
        steps: 5,
        n_chains: 4,
        n_k: 8,
        ..Jm2dConfig::default()
    };
    let starts = [[1.0, 1.0], [6.0, 1.0], [1.0, 4.0], [4.0, 3.0]];
    let (mut steps, mut interventions, mut collisions, mut episodes) = (0, 0, 0, 0);
    for planner in &planners {
        let model = PlannerModel::new(planner, &cond_scale, PlanLayout::Legacy).expect("model");
        for (pi, &pad) in [0.0, 0.1, 0.2, 0.3].iter().enumerate() {
            let walls = Walls::new(&maze, pad).expect("walls");
            for (vi, variant) in BackupVariant::ALL.into_iter().enumerate() {
                let filter = SafetyFilter::new(
                    walls.clone(),
                    FilterConfig {
                        variant,
                        ..FilterConfig::default()
                    },
                    ActionScale::identity(),
                )
                .expect("filter");
                // RAIL with both backup searches, Gibbs and JM2D.
                for (mi, (method, rail_backup)) in [
                    (Method::Rail, RailBackup::Trajopt),
                    (Method::Rail, RailBackup::Sampled),
                    (Method::Gibbs, RailBackup::default()),
                    (Method::Jm2d, RailBackup::default()),
                ]
                .into_iter()
                .enumerate()
                {
                    let mut src = InProcessSource {
                        method,
                        model,
                        config: config.clone(),
                        gibbs_rounds: 1,
                        rail_backup,
                    };
                    let start = State::at_rest(starts[(pi + vi + mi) % starts.len()]);
                    let r = run_episode(
                        &mut src,
                        &filter,
                        start,
                        maze.goal(),
                        &EpisodeRules {
                            max_steps: 120,
                            ..EpisodeRules::legacy(&maze)
                        },
                        (pi * 10 + vi) as u64,
                    )
                    .expect("episode");
                    episodes += 1;
                    steps += r.steps;
                    interventions += r.intervention_steps;
                    collisions += r.collided as usize;
                    assert!(
                        !r.collided,
                        "{} ({rail_backup:?}) collided at padding {pad} ({variant:?})",
                        method.name()
                    );
                }
            }
        }
    }
    println!(
        "{episodes} filtered episodes, {steps} env steps, {interventions} intervention steps, {collisions} collisions"
    );
    assert!(steps >= 3000, "only {steps} steps");
    assert!(
        interventions > steps / 20,
        "the filter was hardly exercised: {interventions}"
    );

    // DP alone with the wall-seeking planner runs into walls.
    let model = PlannerModel::new(&planners[0], &cond_scale, PlanLayout::Legacy).expect("model");
    let walls = Walls::new(&maze, 0.2).expect("walls");
    let filter =
        SafetyFilter::new(walls, FilterConfig::default(), ActionScale::identity()).expect("filter");
    let mut dp = InProcessSource {
        method: Method::Dp,
        model,
        config,
        gibbs_rounds: 0,
        rail_backup: RailBackup::default(),
    };
    let hits = starts
        .iter()
        .filter(|s| {
            run_episode(
                &mut dp,
                &filter,
                State::at_rest(**s),
                maze.goal(),
                &EpisodeRules {
                    max_steps: 300,
                    ..EpisodeRules::legacy(&maze)
                },
                1,
            )
            .expect("episode")
            .collided
        })
        .count();
    assert!(
        hits > 0,
        "DP alone never collided: the check would not detect anything"
    );
}
