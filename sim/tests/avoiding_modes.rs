//! `jm2d-sim avoiding modes` with the shipped Avoiding planner: the success, the modes seen and
//! which gap the successful rollouts took at each obstacle level.

mod common;

use common::sim_json;

#[test]
fn modes_report_the_gap_shares_of_every_level() {
    let dir = std::env::temp_dir().join(format!("jm2d-avoiding-modes-{}", std::process::id()));
    let out = sim_json(&[
        "avoiding",
        "modes",
        "--seeds",
        "1",
        "--episodes",
        "3",
        "--out-dir",
        dir.to_str().expect("utf-8 temp dir"),
        "--json",
    ]);
    let success = out["success"].as_f64().expect("success");
    let modes_seen = out["modes_seen"].as_u64().expect("modes_seen") as usize;
    let shares = out["gap_shares"].as_array().expect("gap_shares");
    assert_eq!(shares.len(), 3, "one row per obstacle level: {out}");
    for (level, (row, gaps)) in shares.iter().zip([2, 3, 4]).enumerate() {
        let row: Vec<f64> = row
            .as_array()
            .expect("a level's shares")
            .iter()
            .map(|v| v.as_f64().expect("a share"))
            .collect();
        assert_eq!(row.len(), gaps, "level {level}: {row:?}");
        let total: f64 = row.iter().sum();
        if success > 0.0 {
            assert!((total - 1.0).abs() < 1e-9, "level {level} sums to {total}");
            // Every gap some rollout took belongs to a seen mode.
            let taken = row.iter().filter(|v| **v > 0.0).count();
            assert!(
                taken >= 1 && taken <= modes_seen,
                "level {level}: {row:?}, {modes_seen} modes"
            );
        } else {
            assert_eq!(total, 0.0);
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_lag_conditioned_planner_trains_and_plans() {
    // A few steps only: the wiring (the lag as cond_dim 2 in training, computed from the
    // inpainted state when sampling, in process and in the service's worker), not the
    // planner's quality.
    let dir = std::env::temp_dir().join(format!("jm2d-avoiding-lag-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let model = dir.join("lag.safetensors");
    let model_s = model.to_str().expect("utf-8 temp dir");
    let trained = sim_json(&[
        "train",
        "avoiding",
        "--per-mode",
        "1",
        "--lag-cond",
        "--steps",
        "5",
        "--select-every",
        "0",
        "--model",
        model_s,
        "--json",
    ]);
    assert!(trained["bytes"].as_u64().expect("bytes") > 0, "{trained}");
    // One state's proposals (the start, under Both) of `method`, in process or as `extra` says.
    let plan = |method: &str, proposals: &str, extra: &[&str]| {
        let mut args = vec![
            "avoiding",
            "plan",
            "--model",
            model_s,
            "--scenarios",
            "both",
            "--methods",
            method,
            "--state",
            "0.525",
            "-0.28",
            "0.525",
            "-0.28",
            "--proposals",
            proposals,
            "--json",
        ];
        args.extend_from_slice(extra);
        sim_json(&args)["proposals"].clone()
    };
    assert_eq!(
        plan("planner", "2", &[])
            .as_array()
            .expect("proposals")
            .len(),
        2
    );
    // Through the service the denoiser worker computes the same lag condition: one JM2D plan
    // equals the in-process one.
    assert_eq!(
        plan("jm2d", "1", &[]),
        plan("jm2d", "1", &["--via-service"])
    );
    let _ = std::fs::remove_dir_all(&dir);
}
