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
    // A restarted controller keeps its place on the shared schedule: it sends its resumed
    // requests at their scheduled times (before the fix it restarted the schedule at its own
    // start, sending seconds late; a 600 s soak then idled its restarted controllers).
    let lag = v["max_send_lag_ms"].as_f64().expect("max_send_lag_ms");
    assert!(lag < 1500.0, "send lag {lag} ms: {v}");
    for what in ["processes", "shm_files", "root_files"] {
        assert_eq!(
            v["leaks"][what].as_array().map(Vec::len),
            Some(0),
            "left behind ({what}): {v}"
        );
    }
}

/// The live (non-zombie) descendants of `root`: its controllers, the service and its workers.
fn descendants(root: u32) -> Vec<u32> {
    let mut parent_of = Vec::new();
    for e in std::fs::read_dir("/proc").expect("/proc").flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
        // Fields after the command's closing parenthesis: state, ppid, …
        let mut rest = stat.rsplit(')').next().unwrap_or("").split_whitespace();
        let (state, ppid) = (rest.next(), rest.next().and_then(|p| p.parse::<u32>().ok()));
        if let (Some(state), Some(ppid)) = (state, ppid)
            && state != "Z"
        {
            parent_of.push((pid, ppid));
        }
    }
    let mut out = vec![root];
    let mut i = 0;
    while i < out.len() {
        let p = out[i];
        out.extend(parent_of.iter().filter(|(_, pp)| *pp == p).map(|(c, _)| *c));
        i += 1;
    }
    out.remove(0);
    out
}

fn alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| {
        !s.rsplit(')')
            .next()
            .unwrap_or("")
            .trim_start()
            .starts_with('Z')
    })
}

#[test]
fn a_terminated_load_run_stops_its_service_and_controllers() {
    // SIGTERM mid-run: before the fix the service (not tied to the harness) and its workers
    // kept running, and so did the controllers.
    let dir = std::env::temp_dir().join(format!("jm2d-load-term-{}", std::process::id()));
    let mut child = Command::new(env!("CARGO_BIN_EXE_jm2d-load"))
        .args(SMALL)
        .args(["--seconds", "60", "--json", "--out-dir"])
        .arg(&dir)
        .env("JM2D_LOG", "error")
        .env("JM2D_SERVICE_BIN", env!("CARGO_BIN_EXE_jm2d-sim-service"))
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("run jm2d-load");
    let pid = child.id();
    let up = std::time::Instant::now();
    // Wait until the service, its workers (≥ 2) and both controllers run.
    let family = loop {
        let d = descendants(pid);
        if d.len() >= 5 {
            break d;
        }
        assert!(
            up.elapsed() < std::time::Duration::from_secs(60),
            "the run never came up: {d:?}"
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    };
    std::thread::sleep(std::time::Duration::from_secs(2));
    let family: Vec<u32> = family.into_iter().chain(descendants(pid)).collect();
    // SAFETY: kill(2) on our own child's pid.
    assert_eq!(unsafe { libc::kill(pid as i32, libc::SIGTERM) }, 0);
    let status = child.wait().expect("wait");
    assert!(!status.success(), "an interrupted run is not a success");
    let t0 = std::time::Instant::now();
    loop {
        let left: Vec<u32> = family.iter().copied().filter(|p| alive(*p)).collect();
        if left.is_empty() {
            break;
        }
        assert!(
            t0.elapsed() < std::time::Duration::from_secs(10),
            "left running after SIGTERM: {left:?}"
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    let root = std::env::temp_dir().join(format!("jm2d-load-{pid}"));
    assert!(!root.exists(), "IPC root {} left behind", root.display());
    let _ = std::fs::remove_dir_all(dir);
}
