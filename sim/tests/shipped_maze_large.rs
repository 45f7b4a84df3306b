//! The shipped large-maze planner (models/maze-large.safetensors): what it was trained on, and
//! that it still drives the point mass to the goal on the paper's protocol (DP alone, w = 0).
//! A broken condition path (e.g. its Fourier features not applied) fails this.

mod common;

use jm2d_network::PlannerNet;

const MODEL: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../models/maze-large.safetensors"
);

#[test]
fn the_shipped_large_maze_planner_is_the_position_encoded_unet() {
    let bytes = std::fs::read(MODEL).expect("models/maze-large.safetensors");
    let PlannerNet::Unet(u) = PlannerNet::from_bytes(&bytes).expect("load") else {
        panic!("the large-maze planner is not a U-Net")
    };
    let a = u.architecture();
    assert_eq!(a.down_dims, vec![16, 32, 48]);
    assert_eq!((a.horizon, a.transition_dim, a.cond_dim), (32, 2, 12));
    let f = a.cond_fourier.as_ref().expect("Fourier features");
    assert_eq!(f.columns, vec![0, 1, 4, 5, 8, 9]);
}

#[test]
fn the_shipped_large_maze_planner_reaches_the_goal_unfiltered() {
    let dir = std::env::temp_dir().join(format!("jm2d-shipped-large-{}", std::process::id()));
    let d = dir.display().to_string();
    let v = common::sim_json(&[
        "maze",
        "eval",
        "--maze",
        "large",
        "--methods",
        "dp",
        "--paddings",
        "0",
        "--episodes",
        "20",
        "--json",
        "--quiet",
        "--out-dir",
        &d,
    ]);
    assert_eq!(v["config"]["maze"], "large", "{v}");
    // The release's filter settings that go with this planner's layout.
    assert_eq!(v["config"]["backup_k_max"], 10.0, "{v}");
    assert_eq!(v["config"]["backup_robot_pad"], 0.025, "{v}");
    assert_eq!(v["config"]["backup_restart"], "random-feasible", "{v}");
    let row = &v["results"][0];
    let success = row["safe_success"].as_f64().expect("safe_success");
    // Measured 0.92 over env seeds 0…99 (0.90 over these 20); a planner that does not know the
    // maze gets 0.3–0.5 here.
    assert!(success >= 0.8, "DP alone safe success {success}: {row}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_backup_bound_beyond_what_the_plant_can_track_is_refused() {
    let e = common::sim_error(&[
        "maze",
        "eval",
        "--maze",
        "large",
        "--methods",
        "rail",
        "--paddings",
        "0",
        "--episodes",
        "1",
        "--backup-k-max",
        "30",
        "--quiet",
    ]);
    assert!(e.contains("k_max") && e.contains("30"), "{e}");
}

/// `maze plan`: the shipped planner's proposals from rest in the x = 1 corridor head up it towards a
/// goal two cells north, and the filtered method reports a backup and the filter's verdict.
#[test]
fn maze_plan_rolls_out_the_proposals_and_names_bad_input() {
    // From rest at (1, 3) towards (1, 5), with the method's own flags.
    let plan = |flags: &[&str]| {
        let head = [
            "maze", "plan", "--pos", "1", "3", "--goal", "1", "5", "--json",
        ];
        common::sim_json(&[head.as_slice(), flags].concat())
    };
    let dp = plan(&["--method", "dp", "--proposals", "4"]);
    let rows = dp["proposals"].as_array().expect("proposals");
    assert_eq!(rows.len(), 4, "{dp}");
    for r in rows {
        // 16 steps from rest move the point north, and DP alone is always executed.
        assert!(r["head_end"][1].as_f64().expect("y") > 3.1, "{r}");
        assert!(r["k"].is_null() && r["accepted"] == true, "{r}");
    }
    let jm2d = plan(&[
        "--padding",
        "0.1",
        "--n",
        "4",
        "--nk",
        "16",
        "--proposals",
        "2",
    ]);
    for r in jm2d["proposals"].as_array().expect("proposals") {
        assert!(r["k"].is_array(), "{r}");
        let verdict = r["head_safe"] == true && r["backup_safe"] == true;
        assert_eq!(r["accepted"] == true, verdict, "{r}");
    }
    let e = common::sim_error(&["maze", "plan", "--pos", "0", "0", "--goal", "1", "5"]);
    assert!(e.contains("--pos") && e.contains("walls"), "{e}");
}
