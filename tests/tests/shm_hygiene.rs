//! Shared-memory hygiene (issue 14, defect 3): every file a service and its nodes create is
//! owner-only, another Unix user can neither read, write, remove nor connect, and the service
//! keeps answering. The tests run the service in a private iceoryx2 domain (IPC root) of their
//! own, so that they can list exactly its files.

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use jm2d_client::ipc::{Domain, init_domain};
use jm2d_client::{Client, PlanOrder};
use jm2d_shared::{Jm2dConfig, PlanRequest};
use jm2d_tests::{start, test_config, test_context, unique_name};

const SERVICE: &str = env!("CARGO_BIN_EXE_jm2d-test-service");
const EVALUATOR: &str = env!("CARGO_BIN_EXE_jm2d-test-evaluator");
const PROBE: &str = env!("CARGO_BIN_EXE_jm2d-test-probe");
const PROBE_USER: &str = "jm2dprobe";

/// One private domain for this test process (both tests share it, one at a time).
fn domain() -> &'static Domain {
    let root = std::env::temp_dir().join(format!("jm2d-hygiene-{}", std::process::id()));
    init_domain(&root).expect("init the test domain")
}

static SERIAL: Mutex<()> = Mutex::new(());
static FINISHED: AtomicUsize = AtomicUsize::new(0);

/// After the last test of this file: remove the domain's root (iceoryx2's persistent node
/// counter is all that is left in it).
fn finish(d: &Domain) {
    if FINISHED.fetch_add(1, Ordering::SeqCst) + 1 == 2 {
        let _ = std::fs::remove_dir_all(&d.root);
    }
}

fn order(seed: u64) -> PlanOrder {
    PlanOrder::new(
        PlanRequest {
            seed,
            particles: 2,
            cond: vec![],
        },
        2,
        test_context().encode(),
    )
    .with_config(Jm2dConfig {
        steps: 6,
        n_chains: 8,
        n_k: 6,
        chain_block: 4,
        ..Jm2dConfig::default()
    })
}

fn deadline() -> Instant {
    Instant::now() + Duration::from_secs(60)
}

/// Every file and directory under `dir` (not following symlinks), `dir` excluded.
fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            let p = e.path();
            out.push(p.clone());
            if e.file_type().map(|t| t.is_dir()).unwrap_or(false) {
                walk(&p, out);
            }
        }
    }
}

fn mode(p: &Path) -> u32 {
    std::fs::symlink_metadata(p)
        .map(|m| m.mode() & 0o7777)
        .unwrap_or(0)
}

/// (path, mode) of every file of the domain: its /dev/shm objects and everything under its root.
fn listing(d: &Domain) -> (Vec<PathBuf>, Vec<PathBuf>) {
    let mut under_root = Vec::new();
    walk(&d.root, &mut under_root);
    (d.shm_files(), under_root)
}

fn show(paths: &[PathBuf]) -> String {
    paths
        .iter()
        .map(|p| format!("{:o} {}", mode(p), p.display()))
        .collect::<Vec<_>>()
        .join("\n")
}

/// The domain is clean again once its services stopped: no /dev/shm object and nothing under
/// the root but iceoryx2's persistent node counter.
fn assert_clean(d: &Domain) {
    let t0 = Instant::now();
    loop {
        let (shm, under_root) = listing(d);
        let left: Vec<_> = under_root
            .into_iter()
            .filter(|p| !p.is_dir() && !p.to_string_lossy().ends_with("global_mgmt"))
            .chain(shm)
            .collect();
        if left.is_empty() {
            return;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "left behind:\n{}",
            show(&left)
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn every_file_of_a_service_and_its_nodes_is_owner_only() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let d = domain();
    let name = unique_name("hyg-modes");
    let service = start(SERVICE, &test_config(&name, EVALUATOR, 1, 1));
    let mut client = Client::connect(&name).expect("connect");
    client.plan(order(1), deadline()).expect("a plan");
    client.status(Duration::from_secs(5)).expect("status");

    let (shm, under_root) = listing(d);
    println!(
        "/dev/shm:\n{}\nunder {}:\n{}",
        show(&shm),
        d.root.display(),
        show(&under_root)
    );
    // The service, its two workers and this client created data segments, connections, event
    // counters and dynamic configs in /dev/shm: each one owner-only.
    assert!(shm.len() >= 10, "too few shm objects:\n{}", show(&shm));
    let open: Vec<_> = shm
        .iter()
        .filter(|p| mode(p) & 0o077 != 0)
        .cloned()
        .collect();
    assert!(
        open.is_empty(),
        "shm objects accessible to group/others:\n{}",
        show(&open)
    );
    // iceoryx2's global management segment (mode 0666 by design, hard-coded) is not in /dev/shm
    // but under the private root ...
    assert!(
        !shm.iter()
            .any(|p| p.to_string_lossy().contains("global_mgmt")),
        "the global management segment is in /dev/shm:\n{}",
        show(&shm)
    );
    assert!(
        under_root
            .iter()
            .any(|p| p.to_string_lossy().ends_with("global_mgmt")),
        "no global management segment under the root:\n{}",
        show(&under_root)
    );
    // ... and the root is the user's own, 0700: nothing under it is reachable by anybody else.
    let m = std::fs::symlink_metadata(&d.root).expect("root metadata");
    assert!(m.is_dir());
    assert_eq!(m.mode() & 0o777, 0o700, "root mode");
    assert_eq!(m.uid(), jm2d_client::ipc::domain::euid());
    assert!(
        under_root
            .iter()
            .all(|p| std::fs::symlink_metadata(p).map(|m| m.uid()).ok() == Some(m.uid())),
        "files of another owner under the root:\n{}",
        show(&under_root)
    );

    drop(client);
    drop(service);
    assert_clean(d);
    finish(d);
}

/// Creates the probe user if needed; `None` (with the reason) when the test cannot.
fn probe_user() -> Result<(u32, u32), String> {
    if jm2d_client::ipc::domain::euid() != 0 {
        return Err("not running as root: cannot act as a second user".into());
    }
    let id = |flag: &str| -> Option<u32> {
        let out = Command::new("id").args([flag, PROBE_USER]).output().ok()?;
        if !out.status.success() {
            return None;
        }
        String::from_utf8_lossy(&out.stdout).trim().parse().ok()
    };
    if id("-u").is_none() {
        let made = Command::new("useradd")
            .args([
                "--system",
                "--no-create-home",
                "--shell",
                "/usr/sbin/nologin",
            ])
            .arg(PROBE_USER)
            .status();
        if !matches!(made, Ok(s) if s.success()) {
            return Err(format!("useradd {PROBE_USER} failed: {made:?}"));
        }
    }
    match (id("-u"), id("-g")) {
        (Some(u), Some(g)) if u != 0 => Ok((u, g)),
        other => Err(format!("no usable uid/gid for {PROBE_USER}: {other:?}")),
    }
}

#[test]
fn another_user_can_neither_touch_the_services_files_nor_connect() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (uid, gid) = match probe_user() {
        Ok(ids) => ids,
        Err(why) => {
            println!(
                "SKIPPED another_user_can_neither_touch_the_services_files_nor_connect: {why}"
            );
            finish(domain());
            return;
        }
    };
    let d = domain();
    let name = unique_name("hyg-user");
    let service = start(SERVICE, &test_config(&name, EVALUATOR, 1, 1));
    let mut client = Client::connect(&name).expect("connect");
    let before = client.plan(order(7), deadline()).expect("a plan");

    // The probe binary where the other user can execute it.
    let bin_dir = std::env::temp_dir().join(format!("jm2d-probe-bin-{}", std::process::id()));
    std::fs::create_dir_all(&bin_dir).expect("probe dir");
    std::fs::set_permissions(&bin_dir, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    let probe = bin_dir.join("jm2d-test-probe");
    std::fs::copy(PROBE, &probe).expect("copy the probe");
    std::fs::set_permissions(&probe, std::fs::Permissions::from_mode(0o755)).expect("chmod");

    let (shm, under_root) = listing(d);
    let files: Vec<PathBuf> = shm
        .iter()
        .chain(under_root.iter().filter(|p| !p.is_dir()))
        .cloned()
        .collect();
    assert!(files.len() >= 10, "too few files:\n{}", show(&files));
    let squat = PathBuf::from(format!("/dev/shm/{}squat-{}", d.prefix, std::process::id()));
    let out = Command::new("setpriv")
        .arg(format!("--reuid={uid}"))
        .arg(format!("--regid={gid}"))
        .arg("--clear-groups")
        .arg(&probe)
        .arg(&name)
        .arg(&squat)
        .args(&files)
        .env("JM2D_IPC_ROOT", &d.root)
        .env("JM2D_LOG", "off")
        .output()
        .expect("run the probe as the other user");
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    println!("probe as uid {uid} (exit {:?}):\n{text}", out.status.code());
    let _ = std::fs::remove_dir_all(&bin_dir);
    let squatted = std::fs::symlink_metadata(&squat).map(|m| m.uid()).ok();
    let _ = std::fs::remove_file(&squat);

    let allowed: Vec<&str> = text.lines().filter(|l| l.starts_with("ALLOWED")).collect();
    assert!(
        allowed.is_empty(),
        "the other user could:\n{}",
        allowed.join("\n")
    );
    assert_eq!(out.status.code(), Some(0), "probe failed:\n{text}");
    // Five attempts per file, the root listing and planting, then the connect.
    let denied = text.lines().filter(|l| l.starts_with("DENIED")).count();
    assert_eq!(denied, 5 * files.len() + 2, "{text}");
    let connect = text
        .lines()
        .find(|l| l.starts_with("CONNECT"))
        .unwrap_or_default();
    assert!(
        connect.contains("run as the service's user"),
        "the other user's connect error does not say what to do: {connect}"
    );
    assert_eq!(squatted, Some(uid), "the probe could not even squat a name");

    // The service was not disturbed: same plan for the same seed, status answers.
    let after = client
        .plan(order(7), deadline())
        .expect("a plan after the probe");
    assert_eq!((&before.x, &before.k), (&after.x, &after.k));
    let s = client
        .status(Duration::from_secs(5))
        .expect("status after the probe");
    assert_eq!(s.plans_answered, 2);

    drop(client);
    drop(service);
    assert_clean(d);
    finish(d);
}
