//! The temporal U-Net: against an independent f64 reference written from PyTorch's module
//! semantics ([C, T] layout, PyTorch weight layouts), finite-difference gradients of every
//! tensor, serving ≡ training forward, and the model file.
// The reference is written index by index, as the PyTorch definitions read.
#![allow(clippy::needless_range_loop, clippy::too_many_arguments)]

use jm2d_network::embed::sinusoidal;
use jm2d_network::unet::layout::{Layout, TensorKind};
use jm2d_network::unet::net::{self, Tape, Timesteps};
use jm2d_network::{LoadError, MinMax, Normalization, PlannerNet, UnetArchitecture, UnetDenoiser};
use jm2d_shared::{Denoiser, NoiseLevel, NoiseSchedule};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;

fn small_arch(cond_dim: usize, film_scale: bool, levels: usize) -> UnetArchitecture {
    UnetArchitecture {
        horizon: 8,
        transition_dim: 3,
        cond_dim,
        down_dims: [4, 8, 8, 8][..levels].to_vec(),
        kernel_size: 3,
        n_groups: 2,
        time_embed_dim: 8,
        film_scale,
        cond_fourier: None,
    }
}

/// The architectures the reference and gradient tests cover: 1 level with every convolution
/// 1×1 (the no-im2col path); 4 levels with kernel 5, so the deepest level runs at horizon 1
/// (one live tap of five: the pointwise path of a wide kernel) and the one above at 2 (three
/// live taps: a trimmed im2col).
fn test_arch(cond_dim: usize, film_scale: bool, levels: usize) -> UnetArchitecture {
    let mut arch = small_arch(cond_dim, film_scale, levels);
    match levels {
        1 => arch.kernel_size = 1,
        4 => arch.kernel_size = 5,
        _ => {}
    }
    arch
}

/// Random parameters, with GroupNorm γ, β perturbed away from 1, 0 so their gradients matter.
fn random_params(lay: &Layout, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut p = lay.init(&mut rng);
    for s in &lay.tensors {
        if matches!(
            s.kind,
            TensorKind::NormWeight { .. } | TensorKind::NormBias { .. }
        ) {
            for v in &mut p[s.range()] {
                *v += rng.random_range(-0.3..0.3);
            }
        }
    }
    p
}

fn model(arch: &UnetArchitecture, seed: u64) -> UnetDenoiser {
    let lay = Layout::new(arch);
    let norm = Normalization::identity(arch.x_dim(), arch.cond_dim);
    UnetDenoiser::new(
        arch.clone(),
        random_params(&lay, seed),
        norm,
        NoiseSchedule::cosine(100).expect("T = 100"),
    )
    .expect("valid model")
}

// ---------------------------------------------------------------------------------------------
// Independent reference: f64, [C][T] per sample, weights read in PyTorch layout by name.

type Chw = Vec<Vec<f64>>; // [channel][step]

struct Ref<'a> {
    t: &'a HashMap<String, Vec<f64>>,
    arch: &'a UnetArchitecture,
}

fn mish(v: f64) -> f64 {
    v * (v.exp().ln_1p()).tanh()
}

impl Ref<'_> {
    fn w(&self, name: &str) -> &[f64] {
        &self.t[name]
    }

    fn linear(&self, prefix: &str, x: &[f64], out: usize) -> Vec<f64> {
        let (w, b) = (
            self.w(&format!("{prefix}.weight")),
            self.w(&format!("{prefix}.bias")),
        );
        (0..out)
            .map(|o| b[o] + (0..x.len()).map(|i| w[o * x.len() + i] * x[i]).sum::<f64>())
            .collect()
    }

    /// nn.Conv1d(cin, cout, k, stride, padding).
    fn conv(&self, prefix: &str, x: &Chw, cout: usize, k: usize, stride: usize, pad: usize) -> Chw {
        let (w, b) = (
            self.w(&format!("{prefix}.weight")),
            self.w(&format!("{prefix}.bias")),
        );
        let (cin, tin) = (x.len(), x[0].len());
        let tout = (tin + 2 * pad - k) / stride + 1;
        (0..cout)
            .map(|o| {
                (0..tout)
                    .map(|t| {
                        let mut s = b[o];
                        for c in 0..cin {
                            for q in 0..k {
                                let i = (t * stride + q) as i64 - pad as i64;
                                if i >= 0 && (i as usize) < tin {
                                    s += w[(o * cin + c) * k + q] * x[c][i as usize];
                                }
                            }
                        }
                        s
                    })
                    .collect()
            })
            .collect()
    }

    /// nn.ConvTranspose1d(c, c, 4, 2, 1): y[o][i·2 − 1 + q] += W[c][o][q]·x[c][i].
    fn conv_transpose(&self, prefix: &str, x: &Chw) -> Chw {
        let (w, b) = (
            self.w(&format!("{prefix}.weight")),
            self.w(&format!("{prefix}.bias")),
        );
        let (cin, tin) = (x.len(), x[0].len());
        let cout = cin;
        let tout = 2 * tin;
        let mut y: Chw = (0..cout).map(|o| vec![b[o]; tout]).collect();
        for c in 0..cin {
            for i in 0..tin {
                for q in 0..4 {
                    let j = (2 * i + q) as i64 - 1;
                    if j >= 0 && (j as usize) < tout {
                        for (o, yo) in y.iter_mut().enumerate() {
                            yo[j as usize] += w[(c * cout + o) * 4 + q] * x[c][i];
                        }
                    }
                }
            }
        }
        y
    }

    fn group_norm_mish(&self, prefix: &str, x: &Chw) -> Chw {
        let (g, b) = (
            self.w(&format!("{prefix}.weight")),
            self.w(&format!("{prefix}.bias")),
        );
        let (c, t) = (x.len(), x[0].len());
        let groups = self.arch.n_groups;
        let cg = c / groups;
        let mut y = x.clone();
        for gi in 0..groups {
            let vals: Vec<f64> = (gi * cg..(gi + 1) * cg)
                .flat_map(|ch| x[ch].clone())
                .collect();
            let mu = vals.iter().sum::<f64>() / vals.len() as f64;
            let var = vals.iter().map(|v| (v - mu).powi(2)).sum::<f64>() / vals.len() as f64;
            for ch in gi * cg..(gi + 1) * cg {
                for s in 0..t {
                    y[ch][s] = mish(g[ch] * (x[ch][s] - mu) / (var + 1e-5).sqrt() + b[ch]);
                }
            }
        }
        y
    }

    fn conv_block(&self, prefix: &str, x: &Chw, cout: usize) -> Chw {
        let k = self.arch.kernel_size;
        let c = self.conv(&format!("{prefix}.block.0"), x, cout, k, 1, k / 2);
        self.group_norm_mish(&format!("{prefix}.block.1"), &c)
    }

    fn crb(&self, prefix: &str, x: &Chw, cout: usize, gfeat: &[f64]) -> Chw {
        let mut h = self.conv_block(&format!("{prefix}.blocks.0"), x, cout);
        let gm: Vec<f64> = gfeat.iter().map(|v| mish(*v)).collect();
        let width = if self.arch.film_scale { 2 * cout } else { cout };
        let emb = self.linear(&format!("{prefix}.cond_encoder.1"), &gm, width);
        for (ch, row) in h.iter_mut().enumerate() {
            for v in row.iter_mut() {
                *v = if self.arch.film_scale {
                    emb[ch] * *v + emb[cout + ch]
                } else {
                    *v + emb[ch]
                };
            }
        }
        let mut out = self.conv_block(&format!("{prefix}.blocks.1"), &h, cout);
        let res = if x.len() != cout {
            self.conv(&format!("{prefix}.residual_conv"), x, cout, 1, 1, 0)
        } else {
            x.clone()
        };
        for (o, r) in out.iter_mut().zip(&res) {
            for (a, b) in o.iter_mut().zip(r) {
                *a += *b;
            }
        }
        out
    }

    /// ConditionalUnet1D.forward for one sample (x: horizon × transition_dim, time-major).
    fn forward(&self, x: &[f64], tau: usize, cond: &[f64]) -> Vec<f64> {
        let a = self.arch;
        let (t0, td) = (a.horizon, a.transition_dim);
        let mut temb = vec![0.0f32; a.time_embed_dim];
        sinusoidal(tau, &mut temb);
        let temb: Vec<f64> = temb.iter().map(|v| *v as f64).collect();
        let s1: Vec<f64> = self
            .linear("diffusion_step_encoder.1", &temb, 4 * a.time_embed_dim)
            .into_iter()
            .map(mish)
            .collect();
        let mut g = self.linear("diffusion_step_encoder.3", &s1, a.time_embed_dim);
        g.extend_from_slice(cond);
        let mut h: Chw = (0..td)
            .map(|c| (0..t0).map(|t| x[t * td + c]).collect())
            .collect();
        let in_out = a.in_out();
        let mut skips = Vec::new();
        for (i, &(_, out)) in in_out.iter().enumerate() {
            h = self.crb(&format!("down_modules.{i}.0"), &h, out, &g);
            h = self.crb(&format!("down_modules.{i}.1"), &h, out, &g);
            skips.push(h.clone());
            if i + 1 < in_out.len() {
                h = self.conv(&format!("down_modules.{i}.2.conv"), &h, out, 3, 2, 1);
            }
        }
        let last = *a.down_dims.last().expect("levels ≥ 1");
        h = self.crb("mid_modules.0", &h, last, &g);
        h = self.crb("mid_modules.1", &h, last, &g);
        for (j, &(dim_in, _)) in in_out[1..].iter().rev().enumerate() {
            let skip = skips.pop().expect("a skip per level");
            h.extend(skip);
            h = self.crb(&format!("up_modules.{j}.0"), &h, dim_in, &g);
            h = self.crb(&format!("up_modules.{j}.1"), &h, dim_in, &g);
            h = self.conv_transpose(&format!("up_modules.{j}.2.conv"), &h);
        }
        h = self.conv_block("final_conv.0", &h, a.down_dims[0]);
        h = self.conv("final_conv.1", &h, td, 1, 1, 0);
        (0..t0 * td).map(|i| h[i % td][i / td]).collect()
    }
}

fn torch_tensors(m: &UnetDenoiser) -> HashMap<String, Vec<f64>> {
    m.layout()
        .tensors
        .iter()
        .map(|s| {
            let v = Layout::to_torch(s, m.params());
            (s.name.clone(), v.into_iter().map(|x| x as f64).collect())
        })
        .collect()
}

fn random_rows(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.5..1.5)).collect()
}

#[test]
fn forward_matches_pytorch_semantics_reference() {
    for (cond_dim, film_scale, levels) in [(2, true, 3), (0, false, 2), (0, true, 1), (1, true, 4)]
    {
        let arch = test_arch(cond_dim, film_scale, levels);
        let m = model(&arch, 7);
        let t = torch_tensors(&m);
        let reference = Ref { t: &t, arch: &arch };
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let rows = 5;
        let x = random_rows(&mut rng, rows * arch.x_dim());
        let cond = random_rows(&mut rng, rows * cond_dim);
        let mut eps = vec![0.0f32; x.len()];
        let level = NoiseLevel {
            timestep: 37,
            alpha_bar: 0.5,
        };
        m.predict_eps(level, &x, &cond, &mut eps).expect("forward");
        let xd = arch.x_dim();
        let mut worst = 0.0f64;
        for r in 0..rows {
            let xr: Vec<f64> = x[r * xd..(r + 1) * xd].iter().map(|v| *v as f64).collect();
            let cr: Vec<f64> = cond[r * cond_dim..(r + 1) * cond_dim]
                .iter()
                .map(|v| *v as f64)
                .collect();
            let want = reference.forward(&xr, 37, &cr);
            for (g, w) in eps[r * xd..(r + 1) * xd].iter().zip(&want) {
                worst = worst.max((*g as f64 - w).abs() / (1.0 + w.abs()));
            }
        }
        assert!(worst < 2e-4, "{arch:?}: worst relative error {worst}");
    }
}

/// Loss Σ wᵢ·ε̂ᵢ of a training-style forward (per-sample timesteps).
fn weighted_loss(
    arch: &UnetArchitecture,
    lay: &Layout,
    p: &[f32],
    tape: &mut Tape,
    x: &[f32],
    cond: &[f32],
    taus: &[usize],
    w: &[f32],
) -> f64 {
    net::forward(
        arch,
        lay,
        p,
        tape,
        taus.len(),
        x,
        cond,
        Timesteps::PerSample(taus),
    );
    tape.output()[..w.len()]
        .iter()
        .zip(w)
        .map(|(a, b)| *a as f64 * *b as f64)
        .sum()
}

#[test]
fn gradients_of_every_tensor_match_finite_differences() {
    for (cond_dim, film_scale, levels) in [(2, true, 3), (0, false, 2), (1, true, 1), (0, true, 4)]
    {
        let arch = test_arch(cond_dim, film_scale, levels);
        let lay = Layout::new(&arch);
        let p = random_params(&lay, 3);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let samples = 3;
        let x = random_rows(&mut rng, samples * arch.x_dim());
        let cond = random_rows(&mut rng, samples * cond_dim);
        let taus = [3usize, 50, 99];
        let w = random_rows(&mut rng, samples * arch.x_dim());
        let mut tape = Tape::new(&arch, &lay, samples);
        weighted_loss(&arch, &lay, &p, &mut tape, &x, &cond, &taus, &w);
        let mut grads = vec![f32::NAN; lay.total];
        net::backward(&arch, &lay, &p, &mut tape, &w, &mut grads);
        assert!(
            grads.iter().all(|g| g.is_finite()),
            "every gradient entry is written"
        );
        let mut checked = 0;
        for slot in &lay.tensors {
            let range = slot.range();
            // Up to 4 entries per tensor, spread over it.
            let picks: Vec<usize> = (0..4.min(range.len()))
                .map(|i| range.start + i * range.len() / 4.min(range.len()))
                .collect();
            for i in picks {
                let mut central = |h: f32| {
                    let mut q = p.clone();
                    q[i] = p[i] + h;
                    let up = weighted_loss(&arch, &lay, &q, &mut tape, &x, &cond, &taus, &w);
                    q[i] = p[i] - h;
                    let dn = weighted_loss(&arch, &lay, &q, &mut tape, &x, &cond, &taus, &w);
                    (up - dn) / (2.0 * h as f64)
                };
                // Richardson extrapolation: O(h⁴) truncation error, so the tolerance can be
                // tight while the f32 rounding noise of each loss stays below it.
                let fd = (4.0 * central(5e-3) - central(1e-2)) / 3.0;
                let g = grads[i] as f64;
                assert!(
                    (g - fd).abs() <= 5e-3 * fd.abs().max(g.abs()) + 1e-3,
                    "{} [{}]: backprop {g} vs finite difference {fd} ({arch:?})",
                    slot.name,
                    i - range.start
                );
                checked += 1;
            }
        }
        assert!(checked > 4 * 20, "checked {checked} entries");
    }
}

#[test]
fn serving_forward_equals_training_forward_in_any_block_split() {
    let arch = small_arch(2, true, 3);
    let m = model(&arch, 11);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let rows = 2 * m.block_samples() + 3;
    let x = random_rows(&mut rng, rows * arch.x_dim());
    let cond = random_rows(&mut rng, rows * 2);
    let mut served = vec![0.0f32; x.len()];
    let level = NoiseLevel {
        timestep: 12,
        alpha_bar: 0.9,
    };
    m.predict_eps(level, &x, &cond, &mut served)
        .expect("forward");
    // The trainer's path: per-sample timesteps (all 12), one sample at a time.
    let lay = m.layout();
    let mut tape = Tape::new(&arch, lay, 1);
    let xd = arch.x_dim();
    for r in [0, 1, m.block_samples(), rows - 1] {
        net::forward(
            &arch,
            lay,
            m.params(),
            &mut tape,
            1,
            &x[r * xd..(r + 1) * xd],
            &cond[r * 2..(r + 1) * 2],
            Timesteps::PerSample(&[12]),
        );
        for (a, b) in tape.output()[..xd]
            .iter()
            .zip(&served[r * xd..(r + 1) * xd])
        {
            assert!(
                (a - b).abs() <= 1e-5 * (1.0 + b.abs()),
                "row {r}: {a} vs {b}"
            );
        }
    }
}

#[test]
fn model_file_round_trips_and_loads_through_load_denoiser() {
    let arch = small_arch(2, true, 3);
    let mut m = model(&arch, 5);
    let norm = Normalization {
        x: MinMax {
            min: vec![-2.0; arch.x_dim()],
            max: vec![3.0; arch.x_dim()],
        },
        cond: MinMax {
            min: vec![0.0; 2],
            max: vec![1.0; 2],
        },
    };
    m = UnetDenoiser::new(
        arch.clone(),
        m.params().to_vec(),
        norm,
        NoiseSchedule::cosine(100).expect("T"),
    )
    .expect("valid");
    let bytes = m
        .to_bytes(Some(&serde_json::json!({"note": "test"})))
        .expect("serialise");
    let back = PlannerNet::from_bytes(&bytes).expect("load");
    let PlannerNet::Unet(u) = &back else {
        panic!("loaded as {}", back.arch_name())
    };
    assert_eq!(u.params(), m.params());
    assert_eq!(u.architecture(), m.architecture());
    assert_eq!(u.normalization(), m.normalization());
    // The file holds PyTorch layouts: a Conv1d weight is [out, in, k].
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("safetensors");
    let w = st
        .tensor("down_modules.0.0.blocks.0.block.0.weight")
        .expect("tensor");
    assert_eq!(w.shape(), &[4, 3, 3]);
    let w = st.tensor("up_modules.0.2.conv.weight").expect("tensor");
    assert_eq!(w.shape(), &[8, 8, 4], "ConvTranspose1d weight [in, out, k]");
    assert!(st.tensor("diffusion_step_encoder.1.weight").is_ok());
    assert!(st.tensor("final_conv.1.weight").is_ok());
}

#[test]
fn bad_architectures_and_files_are_rejected_with_the_field() {
    let mut a = small_arch(0, true, 3);
    a.down_dims = vec![4, 6, 8];
    a.n_groups = 4;
    let e = a.validate().expect_err("6 channels in 4 groups");
    assert!(
        e.to_string().contains("down_dims") && e.to_string().contains('4'),
        "{e}"
    );
    let mut a = small_arch(0, true, 3);
    a.horizon = 6;
    let e = a.validate().expect_err("6 steps over 3 levels");
    assert!(e.to_string().contains("horizon"), "{e}");
    let mut a = small_arch(0, true, 2);
    a.kernel_size = 4;
    assert!(
        a.validate()
            .expect_err("even kernel")
            .to_string()
            .contains("kernel_size")
    );

    let m = model(&small_arch(0, true, 2), 1);
    let bytes = m.to_bytes(None).expect("serialise");
    // Drop one tensor: re-serialise without it.
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("parse");
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).expect("header");
    let keep: Vec<(String, safetensors::tensor::TensorView<'_>)> = st
        .tensors()
        .into_iter()
        .filter(|(n, _)| n != "mid_modules.1.cond_encoder.1.bias")
        .collect();
    let cut = safetensors::serialize(keep, header.metadata().clone()).expect("serialise");
    match UnetDenoiser::from_bytes(&cut) {
        Err(LoadError::MissingTensor { name }) => {
            assert_eq!(name, "mid_modules.1.cond_encoder.1.bias")
        }
        other => panic!("expected a missing tensor, got {other:?}"),
    }
}

#[test]
fn every_batch_size_gives_a_row_bitwise_the_same_result() {
    // The engine relies on it: a chain's result must not depend on which rows share its forward
    // (chain blocks, the service's jobs, the nested chains' shared first step).
    let arch = small_arch(2, true, 3);
    let m = model(&arch, 5);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let rows = 2 * m.block_samples() + 5;
    let xd = arch.x_dim();
    let x = random_rows(&mut rng, rows * xd);
    let cond = random_rows(&mut rng, rows * 2);
    let level = NoiseLevel {
        timestep: 7,
        alpha_bar: 0.7,
    };
    let mut all = vec![0.0f32; x.len()];
    m.predict_eps(level, &x, &cond, &mut all).expect("forward");
    for n in [
        1usize,
        2,
        3,
        8,
        17,
        m.block_samples(),
        m.block_samples() + 1,
    ] {
        for first in [0usize, 3] {
            let mut part = vec![0.0f32; n * xd];
            m.predict_eps(
                level,
                &x[first * xd..(first + n) * xd],
                &cond[first * 2..(first + n) * 2],
                &mut part,
            )
            .expect("forward");
            assert!(
                part[..] == all[first * xd..(first + n) * xd],
                "rows {first}..{}: differ from the same rows in the full batch",
                first + n
            );
        }
    }
}

#[test]
fn convolutions_at_short_horizons_run_only_their_live_taps() {
    let arch = test_arch(0, true, 4);
    let lay = Layout::new(&arch);
    let mut seen = [false; 3];
    for c in lay.convs().into_iter().filter(|c| c.taps == 5) {
        // A same-padded 5-tap kernel at t steps reads real input only through taps
        // 2 − (t − 1) ..= 2 + (t − 1).
        match c.t_in {
            1 => {
                assert_eq!(c.live, 2..3, "{c:?}");
                assert!(c.is_pointwise(), "one live tap reading its own step: {c:?}");
                seen[0] = true;
            }
            2 => {
                assert_eq!(c.live, 1..4, "{c:?}");
                assert!(!c.is_pointwise());
                seen[1] = true;
            }
            _ => {
                assert_eq!(c.live, 0..5, "{c:?}");
                seen[2] = true;
            }
        }
    }
    assert_eq!(
        seen, [true; 3],
        "the 4-level net has convolutions at 1, 2 and ≥ 4 steps"
    );
}
