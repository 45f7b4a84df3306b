//! `jm2d-sim avoiding plan` with the shipped Avoiding planner: one row per proposal with the
//! planned positions and the violation JM2D's weights see, and clear errors for bad input.

mod common;

use common::{sim_error, sim_json};

#[test]
fn proposals_from_one_state_report_positions_heading_and_violation() {
    // From the start, under Both: the planner alone (cheap), 3 proposals.
    let out = sim_json(&[
        "avoiding",
        "plan",
        "--scenarios",
        "both",
        "--methods",
        "planner",
        "--state",
        "0.525",
        "-0.28",
        "0.525",
        "-0.28",
        "--proposals",
        "3",
        "--json",
    ]);
    assert_eq!(out["scenario"], "both");
    let rows = out["proposals"].as_array().expect("proposals");
    assert_eq!(rows.len(), 3);
    for r in rows {
        assert_eq!(r["method"], "planner");
        let (first, last) = (&r["first"], &r["last"]);
        let y = |p: &serde_json::Value| p[1].as_f64().expect("y");
        // Plans move forward (Δy ≥ 0 per step) from the start's height.
        assert!(y(first) >= -0.281 && y(last) >= y(first), "{r}");
        let heading = r["heading_x"].as_f64().expect("heading");
        let x_last = last[0].as_f64().expect("x");
        assert!((heading - (x_last - 0.525)).abs() < 1e-9, "{r}");
        // Both's disc is out of the plans' reach at the start: nothing is violated yet.
        assert_eq!(r["violation"].as_f64(), Some(0.0), "{r}");
    }
}

#[test]
fn bad_state_and_several_scenarios_are_refused() {
    let state = ["--state", "0.5", "0.1", "0.5", "0.1"];
    for (extra, state, expected) in [
        (&["--scenarios", "both"][..], &state[..4], "--state"),
        (
            &["--scenarios", "both", "cluttered"][..],
            &state[..],
            "one scenario",
        ),
        (
            &[
                "--planner",
                "kde",
                "--kde-delay-share",
                "1.5",
                "--scenarios",
                "both",
            ][..],
            &state[..],
            "--kde-delay-share",
        ),
        (
            &[
                "--planner",
                "kde",
                "--kde-late-levels",
                "4",
                "--scenarios",
                "both",
            ][..],
            &state[..],
            "--kde-late-levels",
        ),
        (
            &[
                "--planner",
                "kde",
                "--kde-late-levels",
                "2",
                "--kde-late-from",
                "3",
                "--scenarios",
                "both",
            ][..],
            &state[..],
            "--kde-late-from",
        ),
        (
            &["--planner", "kde", "--kde-std", "0", "--scenarios", "both"][..],
            &state[..],
            "--kde-std",
        ),
    ] {
        let args: Vec<&str> = ["avoiding", "plan"]
            .iter()
            .chain(extra)
            .chain(state)
            .copied()
            .collect();
        let e = sim_error(&args);
        assert!(e.contains(expected), "{args:?}: {e}");
    }
}
