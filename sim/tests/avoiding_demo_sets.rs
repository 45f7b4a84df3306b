//! `jm2d-sim avoiding demos --extra-demos`: a demonstration set file adds its demonstrations, and a
//! bad file is refused with an error naming the file and the field.

mod common;

use common::{sim_error, sim_json};

const SHIPPED_SET: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/scenarios/avoiding/demos/late-decisions.toml"
);

#[test]
fn a_demo_set_adds_its_demonstrations() {
    let out_dir = std::env::temp_dir().join(format!("jm2d-demo-sets-{}", std::process::id()));
    let out = out_dir.to_string_lossy().into_owned();
    let base = sim_json(&[
        "avoiding",
        "demos",
        "--per-mode",
        "1",
        "--json",
        "--out-dir",
        &out,
    ]);
    let mixed = sim_json(&[
        "avoiding",
        "demos",
        "--per-mode",
        "1",
        "--extra-demos",
        SHIPPED_SET,
        "--json",
        "--out-dir",
        &out,
    ]);
    assert_eq!(base["demos"], 24);
    // The shipped set: 20 per mode of the late-decision data (44 945 windows).
    assert_eq!(mixed["demos"], 24 + 480);
    let windows = |v: &serde_json::Value| v["windows"].as_u64().expect("windows");
    assert_eq!(windows(&mixed) - windows(&base), 44_945);
    assert_eq!(mixed["collision_free"], true);
    let _ = std::fs::remove_dir_all(&out_dir);
}

#[test]
fn a_bad_demo_set_names_the_file_and_the_field() {
    let dir = std::env::temp_dir().join(format!("jm2d-bad-demo-set-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let file = dir.join("bad.toml");
    std::fs::write(
        &file,
        "per_mode = 2\nseed = 0\n[style]\npasses = \"uniform\"\nlate_share = 0.5\nlate_levels = 5\n",
    )
    .expect("write");
    let path = file.to_string_lossy().into_owned();
    let err = sim_error(&["avoiding", "demos", "--extra-demos", &path]);
    assert!(err.contains("bad.toml"), "{err}");
    assert!(
        err.contains("`late_levels` must be in 1..=3, got 5"),
        "{err}"
    );
    let missing = dir.join("missing.toml").to_string_lossy().into_owned();
    let err = sim_error(&["avoiding", "demos", "--extra-demos", &missing]);
    assert!(err.contains("missing.toml"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
