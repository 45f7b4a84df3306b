//! Every invalid configuration or request is refused with an error naming the field and the limit.

use jm2d_shared::baselines::mbd_given_x;
use jm2d_shared::error::PotentialError;
use jm2d_shared::gmm::{Component, Gmm, GmmDenoiser};
use jm2d_shared::potential::Uninformative;
use jm2d_shared::{
    ConfigError, DenoiseError, Denoiser, InProcessBackend, Jm2dConfig, Jm2dSampler, NoiseLevel,
    NoiseSchedule, PlanRequest, Potential, SampleError,
};

fn planner() -> GmmDenoiser {
    let gmm = Gmm::new(vec![Component {
        weight: 1.0,
        mean: vec![0.0, 0.0],
        std: 0.3,
    }])
    .expect("valid");
    GmmDenoiser::new(gmm, NoiseSchedule::cosine(100).expect("valid"))
}

fn config_error(config: Jm2dConfig, k_dim: usize) -> ConfigError {
    let d = planner();
    let v = Uninformative { x_dim: 2, k_dim };
    match Jm2dSampler::new(InProcessBackend::new(&d, &v, 4), config) {
        Err(e) => e,
        Ok(_) => panic!("config was accepted"),
    }
}

#[test]
fn zero_counts_name_the_field() {
    let c = Jm2dConfig::default();
    assert_eq!(
        config_error(
            Jm2dConfig {
                n_chains: 0,
                ..c.clone()
            },
            1
        ),
        ConfigError::Zero { field: "n_chains" }
    );
    assert_eq!(
        config_error(
            Jm2dConfig {
                n_k: 0,
                ..c.clone()
            },
            1
        ),
        ConfigError::Zero { field: "n_k" }
    );
    assert_eq!(
        config_error(
            Jm2dConfig {
                steps: 0,
                ..c.clone()
            },
            1
        ),
        ConfigError::Zero { field: "steps" }
    );
    assert_eq!(
        config_error(
            Jm2dConfig {
                chain_block: 0,
                ..c
            },
            1
        ),
        ConfigError::Zero {
            field: "chain_block"
        }
    );
}

#[test]
fn out_of_range_values_name_the_limit() {
    let c = Jm2dConfig::default();
    // More outer levels than the planner was trained with.
    let e = config_error(
        Jm2dConfig {
            steps: 101,
            ..c.clone()
        },
        1,
    );
    assert_eq!(
        e,
        ConfigError::OutOfRange {
            field: "steps",
            value: 101.0,
            min: 1.0,
            max: 100.0
        }
    );
    let e = config_error(
        Jm2dConfig {
            eta: 1.5,
            ..c.clone()
        },
        1,
    );
    assert!(
        matches!(e, ConfigError::OutOfRange { field: "eta", max, .. } if max == 1.0),
        "{e:?}"
    );
    let e = config_error(
        Jm2dConfig {
            eta: f64::NAN,
            ..c.clone()
        },
        1,
    );
    assert!(
        matches!(e, ConfigError::OutOfRange { field: "eta", .. }),
        "{e:?}"
    );
    let e = config_error(
        Jm2dConfig {
            inner_substeps: 5,
            ..c.clone()
        },
        1,
    );
    assert!(
        matches!(e, ConfigError::OutOfRange { field: "inner_substeps", max, .. } if max == 4.0),
        "{e:?}"
    );
    let e = config_error(
        Jm2dConfig {
            k_beta_end: 1.0,
            ..c
        },
        1,
    );
    assert!(
        matches!(
            e,
            ConfigError::OutOfRange {
                field: "k_beta_end",
                ..
            }
        ),
        "{e:?}"
    );
}

#[test]
fn candidates_for_an_absent_variable_are_refused() {
    let e = config_error(
        Jm2dConfig {
            n_k: 4,
            ..Jm2dConfig::default()
        },
        0,
    );
    assert!(
        matches!(e, ConfigError::Unsupported { field: "n_k", .. }),
        "{e:?}"
    );
    assert!(e.to_string().contains("got 4"), "{e}");
}

fn request_error(req: PlanRequest, config: Jm2dConfig) -> ConfigError {
    let d = planner();
    let v = Uninformative { x_dim: 2, k_dim: 1 };
    let mut s = Jm2dSampler::new(InProcessBackend::new(&d, &v, 4), config).expect("valid");
    match s.sample(&req) {
        Err(SampleError::Config(e)) => e,
        other => panic!("expected a config error, got {other:?}"),
    }
}

#[test]
fn bad_requests_name_the_field() {
    let c = Jm2dConfig {
        steps: 5,
        n_chains: 2,
        n_k: 2,
        ..Jm2dConfig::default()
    };
    let e = request_error(
        PlanRequest {
            seed: 0,
            particles: 0,
            cond: vec![],
        },
        c.clone(),
    );
    assert!(
        matches!(
            e,
            ConfigError::OutOfRange {
                field: "particles",
                ..
            }
        ),
        "{e:?}"
    );
    let e = request_error(
        PlanRequest {
            seed: 0,
            particles: 1,
            cond: vec![1.0],
        },
        c.clone(),
    );
    assert_eq!(
        e,
        ConfigError::DimensionMismatch {
            field: "cond",
            expected: 0,
            got: 1
        }
    );
    let e = request_error(
        PlanRequest {
            seed: 0,
            particles: 1000,
            cond: vec![],
        },
        Jm2dConfig {
            max_buffer_bytes: 4096,
            ..c
        },
    );
    assert!(
        matches!(e, ConfigError::MemoryLimit { limit: 4096, needed } if needed > 4096),
        "{e:?}"
    );
    assert!(e.to_string().contains("max_buffer_bytes"), "{e}");
}

#[test]
fn nan_from_a_potential_is_an_error_not_a_weight() {
    #[derive(Debug)]
    struct Broken;
    impl Potential for Broken {
        fn x_dim(&self) -> usize {
            2
        }
        fn k_dim(&self) -> usize {
            0
        }
        fn log_weights(
            &self,
            _: &[f32],
            _: usize,
            _: &[f32],
            _: usize,
            out: &mut [f64],
        ) -> Result<(), PotentialError> {
            out.iter_mut().for_each(|o| *o = f64::NAN);
            Ok(())
        }
    }
    let d = planner();
    let config = Jm2dConfig {
        steps: 3,
        n_chains: 2,
        n_k: 1,
        ..Jm2dConfig::default()
    };
    let mut s = Jm2dSampler::new(InProcessBackend::new(&d, &Broken, 4), config).expect("valid");
    let e = s
        .sample(&PlanRequest {
            seed: 0,
            particles: 1,
            cond: vec![],
        })
        .unwrap_err();
    assert!(
        matches!(e, SampleError::Potential(PotentialError::NaN { pair: 0 })),
        "{e:?}"
    );
}

#[test]
fn denoiser_shape_and_input_errors() {
    let d = planner();
    let level = NoiseLevel {
        timestep: 10,
        alpha_bar: 0.5,
    };
    let mut eps = vec![0.0; 4];
    let e = d.predict_eps(level, &[0.0; 3], &[], &mut eps).unwrap_err();
    assert!(matches!(e, DenoiseError::Shape { field: "x", .. }), "{e:?}");
    let e = d
        .predict_eps(level, &[0.0, f32::NAN, 0.0, 0.0], &[], &mut eps)
        .unwrap_err();
    assert!(e.to_string().contains("non-finite"), "{e}");
}

#[test]
fn mbd_for_a_wrong_width_plan_is_refused() {
    let v = Uninformative { x_dim: 2, k_dim: 1 };
    let e = mbd_given_x(&v, &[0.0; 3], &Jm2dConfig::default(), 0).unwrap_err();
    assert!(
        matches!(
            e,
            SampleError::Config(ConfigError::DimensionMismatch {
                field: "x",
                expected: 2,
                got: 3
            })
        ),
        "{e:?}"
    );
    let e = mbd_given_x(&v, &[0.0, f32::INFINITY], &Jm2dConfig::default(), 0).unwrap_err();
    assert!(
        matches!(
            e,
            SampleError::Config(ConfigError::NonFinite {
                field: "x",
                index: 1
            })
        ),
        "{e:?}"
    );
}

#[test]
fn invalid_mixtures_are_refused() {
    assert_eq!(
        Gmm::new(vec![]).unwrap_err(),
        ConfigError::Zero {
            field: "components"
        }
    );
    let e = Gmm::new(vec![Component {
        weight: 1.0,
        mean: vec![0.0],
        std: 0.0,
    }])
    .unwrap_err();
    assert!(
        matches!(
            e,
            ConfigError::OutOfRange {
                field: "components.std",
                ..
            }
        ),
        "{e:?}"
    );
}
