//! The sim drives its scenarios through the real service binaries (sampler, `jm2d-service`
//! denoiser workers, `jm2d-sim evaluator` workers) and gets the in-process answers.

mod common;

use common::sim_json as sim;

#[test]
fn donut_through_the_service_is_bitwise_the_in_process_plan() {
    let dir = std::env::temp_dir().join(format!("jm2d-via-service-donut-{}", std::process::id()));
    let d = dir.display().to_string();
    let v = sim(&[
        "donut",
        "--via-service",
        "--constrained",
        "sim/scenarios/donut/ring_constrained.toml",
        "--joint",
        "sim/scenarios/donut/ring_joint.toml",
        "--json",
        "--samples",
        "8",
        "--n",
        "8",
        "--nk",
        "8",
        "--steps",
        "10",
        "--denoisers",
        "2",
        "--evaluators",
        "2",
        "--out-dir",
        &d,
    ]);
    for exp in ["joint", "constrained"] {
        assert_eq!(v[exp]["max_abs_diff"], 0.0, "{exp}: {v}");
        assert_eq!(v[exp]["same_feasibility"], true, "{exp}: {v}");
        assert_eq!(
            v[exp]["jm2d_service"]["feasible"],
            v[exp]["jm2d_inproc"]["feasible"]
        );
    }
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn maze_metrics_through_the_service_equal_in_process() {
    let dir = std::env::temp_dir().join(format!("jm2d-via-service-maze-{}", std::process::id()));
    let d = dir.display().to_string();
    let base = [
        "maze",
        "eval",
        "--methods",
        "jm2d",
        "--paddings",
        "0.2",
        "--seeds",
        "1",
        "--episodes",
        "2",
        "--json",
        "--quiet",
        "--out-dir",
        &d,
    ];
    let local = sim(&base);
    let mut remote_args = base.to_vec();
    remote_args.push("--via-service");
    let remote = sim(&remote_args);
    assert_eq!(remote["config"]["jm2d_via_service"], true);
    assert_eq!(local["results"], remote["results"]);
    let _ = std::fs::remove_dir_all(dir);
}
