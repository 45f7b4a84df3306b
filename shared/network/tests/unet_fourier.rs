//! The U-Net's condition Fourier features: a network with `cond_fourier` is exactly the plain
//! network fed the closed-form features (sin 2π f_k c, cos 2π f_k c) as extra condition
//! columns — in the serving forward, in the training forward and in its gradients — and bad
//! feature settings are refused with the field.

use jm2d_network::unet::layout::Layout;
use jm2d_network::unet::net::{self, Tape, Timesteps};
use jm2d_network::unet::{CondFourier, UnetArchitecture, UnetDenoiser};
use jm2d_network::{Normalization, PlannerNet};
use jm2d_shared::{Denoiser, NoiseLevel, NoiseSchedule};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const COND: usize = 3;
const COLUMNS: [usize; 2] = [2, 0];
const OCTAVES: usize = 3;
const LOWEST: i32 = -1;

fn arch(cond_dim: usize, cond_fourier: Option<CondFourier>) -> UnetArchitecture {
    UnetArchitecture {
        horizon: 8,
        transition_dim: 2,
        cond_dim,
        down_dims: vec![4, 8],
        kernel_size: 3,
        n_groups: 2,
        time_embed_dim: 8,
        film_scale: true,
        cond_fourier,
    }
}

fn fourier() -> CondFourier {
    CondFourier {
        columns: COLUMNS.to_vec(),
        octaves: OCTAVES,
        lowest_octave: LOWEST,
    }
}

/// The condition rows widened by the features, computed in f64 from the definition.
fn encoded(cond: &[f32]) -> Vec<f32> {
    let mut out = Vec::new();
    for row in cond.chunks_exact(COND) {
        out.extend_from_slice(row);
        for &c in &COLUMNS {
            for k in 0..OCTAVES {
                let f = 2f64.powi(LOWEST + k as i32);
                let a = std::f64::consts::TAU * f * f64::from(row[c]);
                out.push(a.sin() as f32);
                out.push(a.cos() as f32);
            }
        }
    }
    out
}

fn close(a: &[f32], b: &[f32], tol: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= tol * (1.0 + y.abs()),
            "{what}[{i}]: {x} vs {y}"
        );
    }
}

/// The two networks (with features; plain on the widened condition) with the same weights.
fn pair() -> (UnetDenoiser, UnetDenoiser) {
    let with = arch(COND, Some(fourier()));
    let plain = arch(COND + 2 * COLUMNS.len() * OCTAVES, None);
    assert_eq!(with.global_dim(), plain.global_dim());
    let lay = Layout::new(&with);
    assert_eq!(lay.total, Layout::new(&plain).total);
    let params = lay.init(&mut ChaCha8Rng::seed_from_u64(3));
    let schedule = NoiseSchedule::cosine(100).expect("T");
    let build = |a: &UnetArchitecture| {
        UnetDenoiser::new(
            a.clone(),
            params.clone(),
            Normalization::identity(a.x_dim(), a.cond_dim),
            schedule.clone(),
        )
        .expect("valid model")
    };
    (build(&with), build(&plain))
}

#[test]
fn a_network_with_features_is_the_plain_network_on_the_encoded_condition() {
    let (with, plain) = pair();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let rows = 5;
    let x: Vec<f32> = (0..rows * with.x_dim())
        .map(|_| rng.random_range(-1.5..1.5))
        .collect();
    let cond: Vec<f32> = (0..rows * COND)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let level = NoiseLevel {
        timestep: 40,
        alpha_bar: 0.5,
    };
    let (mut a, mut b) = (vec![0.0; x.len()], vec![0.0; x.len()]);
    with.predict_eps(level, &x, &cond, &mut a).expect("forward");
    plain
        .predict_eps(level, &x, &encoded(&cond), &mut b)
        .expect("forward");
    close(&a, &b, 1e-5, "serving ε");
    // The features matter: without them (zeros in their place) the output differs.
    let mut blank = encoded(&cond);
    for row in blank.chunks_exact_mut(plain.cond_dim()) {
        row[COND..].iter_mut().for_each(|v| *v = 0.0);
    }
    let mut c = vec![0.0; x.len()];
    plain
        .predict_eps(level, &x, &blank, &mut c)
        .expect("forward");
    let diff = a
        .iter()
        .zip(&c)
        .map(|(p, q)| (p - q).abs())
        .fold(0.0, f32::max);
    assert!(diff > 1e-3, "features had no effect ({diff})");

    // Training forward and backward: the same loss gradient for every weight.
    let taus: Vec<usize> = (0..rows).map(|r| 10 * r + 3).collect();
    let dy: Vec<f32> = (0..x.len()).map(|_| rng.random_range(-1.0..1.0)).collect();
    let grads = |m: &UnetDenoiser, cond: &[f32]| {
        let a = m.architecture();
        let mut tape = Tape::new(a, m.layout(), rows);
        net::forward(
            a,
            m.layout(),
            m.params(),
            &mut tape,
            rows,
            &x,
            cond,
            Timesteps::PerSample(&taus),
        );
        let out = tape.output()[..x.len()].to_vec();
        let mut g = vec![0.0; m.layout().total];
        net::backward(a, m.layout(), m.params(), &mut tape, &dy, &mut g);
        (out, g)
    };
    let (ya, ga) = grads(&with, &cond);
    let (yb, gb) = grads(&plain, &encoded(&cond));
    close(&ya, &yb, 1e-5, "training ε");
    close(&ga, &gb, 1e-4, "gradients");
    assert!(ga.iter().any(|g| *g != 0.0));
}

#[test]
fn the_features_round_trip_through_the_model_file() {
    let (with, _) = pair();
    let bytes = with.to_bytes(None).expect("serialise");
    let PlannerNet::Unet(back) = PlannerNet::from_bytes(&bytes).expect("load") else {
        panic!("not a U-Net")
    };
    assert_eq!(back.architecture().cond_fourier, Some(fourier()));
    assert_eq!(back.params(), with.params());
    // A file without the key (every model written before the features existed) has none.
    let (_, plain) = pair();
    let text = String::from_utf8_lossy(&plain.to_bytes(None).expect("serialise")).to_string();
    assert!(
        !text.contains("cond_fourier"),
        "absent features are not written"
    );
}

#[test]
fn bad_feature_settings_are_refused_with_the_field() {
    let cases: [(CondFourier, usize, &str); 5] = [
        (
            CondFourier {
                columns: vec![0, 3],
                ..fourier()
            },
            COND,
            "cond_fourier.columns",
        ),
        (
            CondFourier {
                columns: vec![1, 1],
                ..fourier()
            },
            COND,
            "lists 1 twice",
        ),
        (
            CondFourier {
                octaves: 0,
                ..fourier()
            },
            COND,
            "cond_fourier.octaves",
        ),
        (
            CondFourier {
                lowest_octave: 15,
                ..fourier()
            },
            COND,
            "highest octave",
        ),
        (fourier(), 0, "cond_dim (with cond_fourier)"),
    ];
    for (f, cond_dim, field) in cases {
        let e = arch(cond_dim, Some(f.clone()))
            .validate()
            .expect_err("invalid features");
        assert!(e.to_string().contains(field), "{f:?}: {e}");
    }
    arch(COND, Some(fourier())).validate().expect("valid");
}
