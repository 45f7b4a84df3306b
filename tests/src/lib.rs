//! Shared pieces of the cross-process tests: the test scenario's potential and context, the
//! exact GMM model, and helpers to start a uniquely named service from the real binaries.

use std::path::PathBuf;
use std::time::Duration;

use iceoryx2::prelude::*;
use jm2d_client::ipc::ShmService;
use jm2d_client::{PoolConfig, ServiceConfig, ServiceProcess, decode_context, encode_context};
use jm2d_service::model::GmmModelFile;
use jm2d_shared::gmm::Component;
use jm2d_shared::potential::check_pair_shapes;
use jm2d_shared::schedule::ScheduleKind;
use jm2d_shared::{Potential, PotentialError};
use serde::{Deserialize, Serialize};

/// Schema version of [`TestContext`].
pub const TEST_CONTEXT_VERSION: u32 = 2;

/// The test scenario: a Gaussian pull of x towards `anchor`, k coupled to x's first
/// coordinates, and a half-plane constraint x_0 + k_0 ≤ `limit` (so some pairs are infeasible).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TestContext {
    pub x_dim: usize,
    pub k_dim: usize,
    pub anchor: Vec<f32>,
    pub lambda: f64,
    pub limit: f32,
}

impl TestContext {
    pub fn encode(&self) -> Vec<u8> {
        encode_context(TEST_CONTEXT_VERSION, self).unwrap_or_default()
    }
}

#[derive(Debug, Clone)]
pub struct TestPotential {
    pub ctx: TestContext,
}

impl Potential for TestPotential {
    fn x_dim(&self) -> usize {
        self.ctx.x_dim
    }
    fn k_dim(&self) -> usize {
        self.ctx.k_dim
    }
    fn log_weights(
        &self,
        xs: &[f32],
        nx: usize,
        ks: &[f32],
        nk: usize,
        out: &mut [f64],
    ) -> Result<(), PotentialError> {
        check_pair_shapes(self, xs, ks, out, nx, nk)?;
        let (xd, kd) = (self.ctx.x_dim, self.ctx.k_dim);
        for j in 0..nx {
            let x = &xs[j * xd..(j + 1) * xd];
            let fit: f64 = x
                .iter()
                .zip(&self.ctx.anchor)
                .map(|(a, b)| (*a as f64 - *b as f64).powi(2))
                .sum::<f64>()
                / (2.0 * self.ctx.lambda);
            for l in 0..nk {
                let k = &ks[l * kd..(l + 1) * kd];
                let x0 = x.first().copied().unwrap_or(0.0);
                let k0 = k.first().copied().unwrap_or(0.0);
                out[j * nk + l] = if x0 + k0 <= self.ctx.limit {
                    let couple: f64 = k
                        .iter()
                        .zip(x)
                        .map(|(kv, xv)| (*kv as f64 - *xv as f64).powi(2))
                        .sum();
                    let prior: f64 = k.iter().map(|v| (*v as f64).powi(2)).sum();
                    -fit - 0.5 * couple - 0.5 * prior
                } else {
                    f64::NEG_INFINITY
                };
            }
        }
        Ok(())
    }
}

/// Builds the test potential from its context bytes (what the test evaluator binary serves).
pub fn test_factory(ctx: &[u8]) -> Result<Box<dyn Potential>, PotentialError> {
    let ctx: TestContext = decode_context(TEST_CONTEXT_VERSION, ctx)?;
    if ctx.anchor.len() != ctx.x_dim {
        return Err(PotentialError::Context(format!(
            "`anchor` has {} values, x_dim is {}",
            ctx.anchor.len(),
            ctx.x_dim
        )));
    }
    Ok(Box::new(TestPotential { ctx }))
}

/// The exact GMM "model" of the tests: two modes in R^2.
pub fn test_model() -> GmmModelFile {
    GmmModelFile {
        train_steps: 100,
        schedule: ScheduleKind::Cosine,
        components: vec![
            Component {
                weight: 0.6,
                mean: vec![0.5, -0.4],
                std: 0.15,
            },
            Component {
                weight: 0.4,
                mean: vec![-0.5, 0.3],
                std: 0.1,
            },
        ],
    }
}

pub fn test_context() -> TestContext {
    TestContext {
        x_dim: 2,
        k_dim: 2,
        anchor: vec![0.2, 0.0],
        lambda: 0.5,
        limit: 0.6,
    }
}

/// A unique instance name per test and process, so tests can run in parallel.
pub fn unique_name(test: &str) -> String {
    format!("t{}-{test}", std::process::id())
}

/// Writes the test model to a per-test file and returns its path.
pub fn write_model(name: &str) -> PathBuf {
    let path = std::env::temp_dir().join(format!("jm2d-test-model-{name}.toml"));
    let text = test_model().to_toml().unwrap_or_default();
    std::fs::write(&path, text).unwrap_or_else(|e| panic!("writing {}: {e}", path.display()));
    path
}

/// A service configuration for the tests' model and evaluator.
pub fn test_config(
    name: &str,
    evaluator: &str,
    denoisers: usize,
    evaluators: usize,
) -> ServiceConfig {
    let model = write_model(name);
    ServiceConfig {
        service_name: name.to_string(),
        denoiser: PoolConfig {
            workers: denoisers,
            command: vec![
                "{exe}".into(),
                "denoiser-worker".into(),
                "--model".into(),
                model.display().to_string(),
            ],
        },
        evaluator: PoolConfig {
            workers: evaluators,
            command: vec![evaluator.to_string()],
        },
        ..ServiceConfig::default()
    }
}

/// Starts the service binary with `cfg` and waits until its workers are ready.
pub fn start(service_bin: &str, cfg: &ServiceConfig) -> ServiceProcess {
    // Warnings only: the children's stderr is not captured by the test harness.
    let log =
        std::env::var("JM2D_TEST_LOG").unwrap_or_else(|_| "warn,iceoryx2_bb_loggers=error".into());
    ServiceProcess::spawn_with_env(
        std::path::Path::new(service_bin),
        cfg,
        Duration::from_secs(60),
        &[("JM2D_LOG", log.as_str())],
    )
    .unwrap_or_else(|e| panic!("starting service `{}`: {e}", cfg.service_name))
}

/// The iceoryx2 services of instance `name` that exist right now (empty after a clean stop).
pub fn services_of(name: &str) -> Vec<String> {
    let prefix = format!("jm2d/{name}/");
    let mut found = Vec::new();
    let Ok(cfg) = jm2d_client::ipc::ipc_config() else {
        return found;
    };
    let _ = ShmService::list(cfg, |s| {
        let n = s.static_details.name().to_string();
        if n.starts_with(&prefix) {
            found.push(n);
        }
        CallbackProgression::Continue
    });
    found
}

/// Whether process `pid` still exists.
pub fn alive(pid: u32) -> bool {
    std::path::Path::new(&format!("/proc/{pid}")).exists()
        && !std::fs::read_to_string(format!("/proc/{pid}/stat"))
            .map(|s| s.contains(") Z "))
            .unwrap_or(true)
}

/// Sampler settings heavy enough that a plan runs for seconds on one denoiser (the requests the
/// fault tests' victim clients leave behind).
pub fn heavy_config() -> jm2d_shared::Jm2dConfig {
    jm2d_shared::Jm2dConfig {
        steps: 25,
        n_chains: 256,
        n_k: 64,
        chain_block: 8,
        ..jm2d_shared::Jm2dConfig::default()
    }
}

/// A plan order of [`heavy_config`] (4 particles: about 0.3 s on one denoiser).
pub fn heavy_order(seed: u64, particles: usize) -> jm2d_client::PlanOrder {
    jm2d_client::PlanOrder::new(
        jm2d_shared::PlanRequest {
            seed,
            particles,
            cond: vec![],
        },
        2,
        test_context().encode(),
    )
    .with_config(heavy_config())
}

/// The in-process reference plan for the test model and potential: what the service must return
/// for the same request (panics on failure: test code).
pub fn in_process_plan(
    seed: u64,
    particles: usize,
    cfg: &jm2d_shared::Jm2dConfig,
) -> jm2d_shared::Plan {
    let denoiser = test_model().denoiser().expect("test model");
    let potential = TestPotential {
        ctx: test_context(),
    };
    let backend = jm2d_shared::InProcessBackend::new(&denoiser, &potential, cfg.chain_block);
    let mut s = jm2d_shared::Jm2dSampler::new(backend, cfg.clone()).expect("test config");
    s.sample(&jm2d_shared::PlanRequest {
        seed,
        particles,
        cond: vec![],
    })
    .expect("in-process plan")
}
