//! The closed loop with an expert plan source (the noise-free waypoint controller rolled out for
//! 32 steps) reaches the goal from every start at w = 0 without collisions: the harness, the
//! metrics and the dynamics agree with the demonstrations the planner is trained on.

use jm2d_maze::controller::{PlanQuery, PlanSource, Proposal, run_episode};
use jm2d_maze::demos::WaypointController;
use jm2d_maze::dynamics::step;
use jm2d_maze::experiment::{EpisodeRules, SeedMetrics, episode_starts};
use jm2d_maze::routes::near_shortest_routes;
use jm2d_maze::{ActionScale, FilterConfig, Maze, MazeError, SafetyFilter, Walls};

struct Expert {
    maze: Maze,
    filtered: bool,
}

impl PlanSource for Expert {
    fn name(&self) -> &str {
        "expert"
    }
    fn filtered(&self) -> bool {
        self.filtered
    }
    fn propose(&mut self, q: &PlanQuery<'_>) -> Result<Proposal, MazeError> {
        let here = Maze::cell_of(q.state.pos);
        let here = (here.0 as usize, here.1 as usize);
        let goal = [q.cond[8] as f64, q.cond[9] as f64];
        let route = near_shortest_routes(&self.maze, here, self.maze.goal_cell, 0)
            .into_iter()
            .next()
            .ok_or_else(|| MazeError::Other("no route".into()))?;
        let mut ctrl = WaypointController::new(&route, goal, 0.1);
        let mut s = q.state;
        let mut actions = Vec::new();
        for _ in 0..32 {
            let u = ctrl.action(&s);
            actions.push(u);
            s = step(&s, u);
        }
        // The stay-at-rest backup is a valid proposal only at rest; let the filter decide.
        Ok(Proposal {
            actions,
            k: Some([0.0, 0.0]),
        })
    }
}

#[test]
fn expert_reaches_the_goal_through_the_harness() {
    for name in ["umaze", "medium", "large"] {
        let maze = match Maze::builtin(name) {
            Some(Ok(m)) => m,
            other => panic!("{other:?}"),
        };
        let filter = SafetyFilter::new(
            Walls::new(&maze, 0.0).expect("walls"),
            FilterConfig::default(),
            ActionScale::identity(),
        )
        .expect("filter");
        let starts = episode_starts(&maze, 0, 20).expect("starts");
        let mut results = Vec::new();
        for (e, s) in starts.iter().enumerate() {
            let mut src = Expert {
                maze: maze.clone(),
                filtered: false,
            };
            results.push(
                run_episode(
                    &mut src,
                    &filter,
                    *s,
                    maze.goal(),
                    &EpisodeRules::legacy(&maze),
                    e as u64,
                )
                .expect("episode"),
            );
        }
        let m = SeedMetrics::of(&results, maze.max_steps);
        println!(
            "{name}: expert safe success {:.2}, horizon {:.0}, collisions {}",
            m.safe_success, m.horizon, m.collisions
        );
        assert_eq!(m.collisions, 0, "{name}");
        assert_eq!(m.safe_success, 1.0, "{name}");
    }
}
