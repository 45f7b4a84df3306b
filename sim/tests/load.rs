//! `jm2d-load` end to end: it starts its own service (the real sampler binary, `jm2d-service`
//! denoiser workers on the shipped maze planner, `jm2d-sim evaluator` workers), runs controller
//! processes open-loop, re-plans a sample in-process, and reports.

use std::process::Command;

fn load(args: &[&str], tag: &str) -> serde_json::Value {
    let dir = std::env::temp_dir().join(format!("jm2d-load-{tag}-{}", std::process::id()));
    let out = Command::new(env!("CARGO_BIN_EXE_jm2d-load"))
        .args(args)
        .args(["--json", "--out-dir"])
        .arg(&dir)
        .env("JM2D_LOG", "error")
        .env("JM2D_SERVICE_BIN", env!("CARGO_BIN_EXE_jm2d-sim-service"))
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
        .output()
        .expect("run jm2d-load");
    assert!(
        out.status.success(),
        "jm2d-load {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    for p in v["plots"].as_array().expect("plots") {
        let p = p.as_str().expect("plot path");
        assert!(std::fs::metadata(p).is_ok_and(|m| m.len() > 0), "{p}");
    }
    let _ = std::fs::remove_dir_all(dir);
    v
}

const SMALL: [&str; 10] = [
    "--steps",
    "3",
    "--n",
    "4",
    "--nk",
    "8",
    "--controllers",
    "2",
    "--rate-hz",
    "5",
];

#[test]
fn open_loop_controllers_get_every_reply_and_the_in_process_plans() {
    let v = load(
        &[&SMALL[..], &["--seconds", "2", "--replan-every", "2"]].concat(),
        "ok",
    );
    for key in [
        "latency_ms",
        "sent",
        "answered",
        "lost",
        "duplicated",
        "mismatched",
        "deadline_misses",
        "errors",
        "kills",
    ] {
        assert!(v.get(key).is_some(), "missing `{key}`: {v}");
    }
    for q in ["p50", "p90", "p99", "p999", "max"] {
        assert!(
            v["latency_ms"][q].as_f64().is_some_and(|x| x > 0.0),
            "{q}: {v}"
        );
    }
    assert_eq!(v["sent"], 20, "{v}");
    assert_eq!(v["answered"], 20, "{v}");
    assert_eq!(v["lost"], 0, "{v}");
    assert_eq!(v["duplicated"], 0, "{v}");
    assert_eq!(v["mismatched"], 0, "{v}");
    assert!(v["replanned"].as_u64().is_some_and(|n| n >= 4), "{v}");
    assert_eq!(v["kills"]["count"], 0, "{v}");
}

#[test]
fn killed_workers_cost_latency_but_no_reply_and_no_wrong_plan() {
    let v = load(
        &[
            &SMALL[..],
            &[
                "--seconds",
                "4",
                "--kill-worker-every",
                "1.5",
                "--deadline-ms",
                "20000",
            ],
        ]
        .concat(),
        "kill",
    );
    assert!(v["kills"]["count"].as_u64().is_some_and(|n| n >= 1), "{v}");
    assert_eq!(v["lost"], 0, "{v}");
    assert_eq!(v["duplicated"], 0, "{v}");
    assert_eq!(v["mismatched"], 0, "{v}");
    assert_eq!(v["answered"], v["sent"], "{v}");
    assert!(v["latency_ms"]["p999"].as_f64().is_some(), "{v}");
}

#[test]
fn killed_controllers_and_workers_lose_no_reply_and_leave_nothing_behind() {
    let v = load(
        &[
            &SMALL[..],
            &[
                "--seconds",
                "9",
                "--kill-client-every",
                "2.5",
                "--kill-worker-every",
                "3",
                "--deadline-ms",
                "20000",
                "--replan-every",
                "3",
            ],
        ]
        .concat(),
        "kill-clients",
    );
    assert!(
        v["client_kills"]["count"].as_u64().is_some_and(|n| n >= 2),
        "{v}"
    );
    assert_eq!(v["lost"], 0, "{v}");
    assert_eq!(v["duplicated"], 0, "{v}");
    assert_eq!(v["mismatched"], 0, "{v}");
    assert!(v["replanned"].as_u64().is_some_and(|n| n >= 3), "{v}");
    assert_eq!(v["controller_failures"], 0, "{v}");
    // Every request has a record or was abandoned by a controller kill.
    let (sent, abandoned) = (
        v["sent"].as_u64().unwrap_or(0),
        v["client_kills"]["abandoned_requests"]
            .as_u64()
            .unwrap_or(0),
    );
    assert_eq!(sent + abandoned, 2 * 5 * 9, "{v}");
    assert_eq!(v["answered"], v["sent"], "{v}");
    for what in ["processes", "shm_files", "root_files"] {
        assert_eq!(
            v["leaks"][what].as_array().map(Vec::len),
            Some(0),
            "left behind ({what}): {v}"
        );
    }
}
