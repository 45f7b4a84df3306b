//! A model file written by `python/export_model.py` (NumPy + safetensors, the layout a PyTorch
//! `state_dict` export has) loads in Rust and reproduces the script's float64 reference outputs.
//!
//! Needs `python3` with `numpy` and `safetensors` (`pip install numpy safetensors`; set `PYTHON`
//! to pick another interpreter). Without them this test FAILS: it never skips silently.

use std::path::PathBuf;
use std::process::Command;

use jm2d_network::MlpDenoiser;
use jm2d_shared::{Denoiser, NoiseLevel};

fn rows(v: &serde_json::Value, key: &str) -> Vec<Vec<f64>> {
    v[key]
        .as_array()
        .unwrap_or_else(|| panic!("reference.json lacks `{key}`"))
        .iter()
        .map(|r| {
            r.as_array()
                .unwrap_or_else(|| panic!("`{key}` row is not an array"))
                .iter()
                .map(|x| x.as_f64().unwrap_or(f64::NAN))
                .collect()
        })
        .collect()
}

fn export(args: &[&str], tag: &str) -> (MlpDenoiser, serde_json::Value) {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("python/export_model.py");
    let dir = std::env::temp_dir().join(format!("jm2d-export-{}-{tag}", std::process::id()));
    let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".to_string());
    let out = Command::new(&python)
        .arg(&script)
        .arg("--out-dir")
        .arg(&dir)
        .args(args)
        .output()
        .unwrap_or_else(|e| {
            panic!("cannot run `{python}` ({e}): this test needs python3 with numpy and safetensors (pip install numpy safetensors)")
        });
    assert!(
        out.status.success(),
        "export_model.py failed (needs `pip install numpy safetensors`):\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let model = MlpDenoiser::load(&dir.join("model.safetensors"))
        .unwrap_or_else(|e| panic!("exported model does not load: {e}"));
    let text =
        std::fs::read_to_string(dir.join("reference.json")).unwrap_or_else(|e| panic!("{e}"));
    let reference = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{e}"));
    std::fs::remove_dir_all(&dir).ok();
    (model, reference)
}

fn check(args: &[&str], tag: &str) {
    let (m, r) = export(args, tag);
    let (xd, cd) = (m.x_dim(), m.cond_dim());
    let ts: Vec<usize> = r["timesteps"]
        .as_array()
        .unwrap_or_else(|| panic!("no timesteps"))
        .iter()
        .map(|t| t.as_u64().unwrap_or(u64::MAX) as usize)
        .collect();
    let (x_raw, c_raw) = (rows(&r, "x_raw"), rows(&r, "cond_raw"));
    let (x_n, c_n, eps_ref) = (
        rows(&r, "x_normalized"),
        rows(&r, "cond_normalized"),
        rows(&r, "eps"),
    );
    for (i, &t) in ts.iter().enumerate() {
        let mut x: Vec<f32> = x_raw[i].iter().map(|v| *v as f32).collect();
        let mut c: Vec<f32> = c_raw[i].iter().map(|v| *v as f32).collect();
        m.normalize_x(&mut x).unwrap_or_else(|e| panic!("{e}"));
        m.normalize_cond(&mut c).unwrap_or_else(|e| panic!("{e}"));
        for (a, b) in x.iter().zip(&x_n[i]).chain(c.iter().zip(&c_n[i])) {
            assert!(
                (*a as f64 - b).abs() < 1e-5,
                "row {i}: normalised {a} vs {b}"
            );
        }
        let mut eps = vec![0.0f32; xd];
        let level = NoiseLevel {
            timestep: t,
            alpha_bar: Denoiser::train_schedule(&m).alpha_bar(t),
        };
        m.predict_eps(level, &x, &c, &mut eps)
            .unwrap_or_else(|e| panic!("{e}"));
        for (d, (a, b)) in eps.iter().zip(&eps_ref[i]).enumerate() {
            assert!(
                (*a as f64 - b).abs() < 1e-4,
                "{tag} row {i} (t = {t}) dim {d}: rust {a} vs python {b}"
            );
        }
    }
    assert_eq!(cd, c_raw[0].len());
}

#[test]
fn python_export_matches_rust_forward() {
    check(&[], "default");
    check(
        &[
            "--x-dim",
            "64",
            "--cond-dim",
            "10",
            "--hidden",
            "256",
            "--blocks",
            "3",
            "--seed",
            "5",
            "--rows",
            "5",
        ],
        "maze-shape",
    );
    check(
        &["--cond-dim", "0", "--x-dim", "2", "--blocks", "0"],
        "unconditional",
    );
}

/// A ConditionalUnet1D state dict saved as `.npz` (what a PyTorch user exports; here taken from
/// a Rust model's file) goes through `python/export_unet.py` and loads back to the same network.
#[test]
fn unet_state_dict_exports_through_the_script() {
    use jm2d_network::unet::{Layout, UnetArchitecture, UnetDenoiser};
    use jm2d_network::{Normalization, PlannerNet};
    use rand::SeedableRng;

    let arch = UnetArchitecture {
        horizon: 8,
        transition_dim: 3,
        cond_dim: 2,
        down_dims: vec![8, 16],
        kernel_size: 3,
        n_groups: 4,
        time_embed_dim: 8,
        film_scale: true,
        cond_fourier: None,
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    let params = Layout::new(&arch).init(&mut rng);
    let m = UnetDenoiser::new(
        arch.clone(),
        params,
        Normalization::identity(arch.x_dim(), 2),
        jm2d_shared::NoiseSchedule::cosine(100).expect("T"),
    )
    .expect("model");
    let dir = std::env::temp_dir().join(format!("jm2d-export-unet-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let src = dir.join("rust.safetensors");
    m.save(&src, None).expect("save");
    std::fs::write(
        dir.join("arch.json"),
        serde_json::to_string(&arch).expect("json"),
    )
    .expect("write");
    let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".to_string());
    // The state dict as a PyTorch user would np.savez it.
    let to_npz = format!(
        "import numpy as np; from safetensors.numpy import load_file; np.savez('{}', **load_file('{}'))",
        dir.join("sd.npz").display(),
        src.display()
    );
    let run = |args: Vec<String>| {
        let out = Command::new(&python)
            .args(&args)
            .output()
            .unwrap_or_else(|e| {
                panic!("cannot run `{python}` ({e}): needs python3 with numpy and safetensors")
            });
        assert!(
            out.status.success(),
            "{args:?} failed:\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    run(vec!["-c".into(), to_npz]);
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("python/export_unet.py");
    let out = dir.join("exported.safetensors");
    run(vec![
        script.display().to_string(),
        "--state-dict".into(),
        dir.join("sd.npz").display().to_string(),
        "--arch".into(),
        dir.join("arch.json").display().to_string(),
        "--identity-norm".into(),
        "--out".into(),
        out.display().to_string(),
    ]);
    let back = jm2d_network::load_denoiser(&out).expect("exported file loads");
    let PlannerNet::Unet(u) = back else {
        panic!("exported file loaded as an MLP")
    };
    assert_eq!(u.params(), m.params());
    assert_eq!(u.architecture(), &arch);
    let _ = std::fs::remove_dir_all(&dir);
}
