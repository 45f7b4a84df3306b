//! The maze safety filter survives the trip through a service request: the evaluator's rebuilt
//! potential gives exactly the in-process log-weights.

use jm2d_maze::context::{MazeContext, layout_rows};
use jm2d_maze::filter::{K_DIM, X_DIM};
use jm2d_maze::{ActionScale, FilterConfig, Maze, SafetyFilter, State, Walls};
use jm2d_shared::Potential;
use jm2d_sim::service_ctx::{SimContext, build_potential};
use rand::{Rng, SeedableRng};

#[test]
fn rebuilt_maze_potential_matches_in_process() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/scenarios/maze/layouts/medium.toml"
    );
    let maze = Maze::from_file(std::path::Path::new(path)).expect("shipped layout");
    let filter = SafetyFilter::new(
        Walls::new(&maze, 0.2).expect("walls"),
        FilterConfig::default(),
        ActionScale::identity(),
    )
    .expect("filter");
    let state = State {
        pos: [1.5, 1.5],
        vel: [0.3, -0.2],
    };
    let ctx = SimContext::Maze(Box::new(MazeContext::new(&maze, &filter, state)));
    let remote = build_potential(&ctx.encode().expect("encode")).expect("decode");

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let (nx, nk) = (6, 9);
    let xs: Vec<f32> = (0..nx * X_DIM)
        .map(|_| rng.random_range(-0.3..0.3))
        .collect();
    let ks: Vec<f32> = (0..nk * K_DIM)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let (mut a, mut b) = (vec![0.0; nx * nk], vec![0.0; nx * nk]);
    filter
        .potential(state)
        .log_weights(&xs, nx, &ks, nk, &mut a)
        .expect("local");
    remote
        .log_weights(&xs, nx, &ks, nk, &mut b)
        .expect("remote");
    assert_eq!(a, b);
    assert!(
        a.iter().any(|v| v.is_finite()),
        "test is vacuous: no feasible pair"
    );
    // The layout survives the round trip.
    let rows = layout_rows(&maze);
    let rows: Vec<&str> = rows.iter().map(String::as_str).collect();
    let again = Maze::from_rows(&maze.name, maze.max_steps, &rows).expect("rows");
    assert_eq!(layout_rows(&again), layout_rows(&maze));
}

#[test]
fn malformed_maze_context_names_the_part() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/scenarios/maze/layouts/umaze.toml"
    );
    let maze = Maze::from_file(std::path::Path::new(path)).expect("shipped layout");
    let filter = SafetyFilter::new(
        Walls::new(&maze, 0.0).expect("walls"),
        FilterConfig::default(),
        ActionScale::identity(),
    )
    .expect("filter");
    let mut ctx = MazeContext::new(
        &maze,
        &filter,
        State {
            pos: [1.5, 1.5],
            vel: [0.0; 2],
        },
    );
    ctx.rows[1].push('X');
    let e = build_potential(&SimContext::Maze(Box::new(ctx)).encode().expect("encode"))
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(e.contains("maze layout"), "{e}");
}
