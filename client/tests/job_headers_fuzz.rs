//! Job headers as a worker decodes them come from another process: random, mutated and truncated
//! headers and payloads must never panic, and a refusal must name the field at fault. A job the
//! checks accept is run through a small denoiser too (the chain runner must not panic either).

use jm2d_client::ipc::{
    ChainJobHeader, ChainLayout, JobKind, PairJobHeader, PairLayout, chain_schedule,
    check_chain_job, check_pair_job,
};
use jm2d_shared::Denoiser;
use jm2d_shared::chain::{ChainScratch, ChainSpec, run_chain_rows};
use jm2d_shared::gmm::{Component, Gmm, GmmDenoiser};
use jm2d_shared::schedule::{NoiseSchedule, ScheduleKind};
use proptest::prelude::*;

const MAX_BYTES: usize = 1 << 16;
const X_DIM: usize = 2;

/// Every name a refusal may give: the header's fields, the payload and the size limit.
const FIELDS: &[&str] = &[
    "kind",
    "estimator",
    "levels",
    "x_dim",
    "cond_dim",
    "x_rows",
    "x_rows·x_dim",
    "chain_count",
    "noise_scale",
    "eta",
    "clip",
    "substeps",
    "n_chains",
    "chain_begin",
    "particle",
    "step",
    "payload",
    "limits.max_request_bytes",
    "ctx_len",
    "nx·x_dim",
    "nk·k_dim",
    "nx·nk",
];

fn denoiser() -> GmmDenoiser {
    let gmm = Gmm::new(vec![Component {
        weight: 1.0,
        mean: vec![0.3, -0.2],
        std: 0.2,
    }])
    .expect("gmm");
    GmmDenoiser::new(
        gmm,
        NoiseSchedule::new(ScheduleKind::Cosine, 100).expect("schedule"),
    )
}

/// A valid chain job (header + payload) as the service writes it.
fn valid_chain_job(levels: usize, chains: u64) -> (ChainJobHeader, Vec<u64>) {
    let schedule = NoiseSchedule::new(ScheduleKind::Cosine, 100)
        .and_then(|n| n.strided(levels - 1))
        .expect("sampling schedule");
    let layout = ChainLayout::new(levels, X_DIM, 0);
    let mut words = vec![0u64; layout.total / 8];
    {
        let bytes: &mut [u8] = bytemuck::cast_slice_mut(&mut words);
        let a: &mut [f64] = bytemuck::cast_slice_mut(&mut bytes[layout.alphas.clone()]);
        for (i, v) in a.iter_mut().enumerate() {
            *v = schedule.alpha(i);
        }
        let t: &mut [u64] = bytemuck::cast_slice_mut(&mut bytes[layout.timesteps.clone()]);
        for (i, v) in t.iter_mut().enumerate() {
            *v = schedule.timestep(i) as u64;
        }
        let x: &mut [f32] = bytemuck::cast_slice_mut(&mut bytes[layout.x_start.clone()]);
        x.copy_from_slice(&[0.1, -0.1]);
    }
    let h = ChainJobHeader {
        job_id: 1,
        kind: JobKind::Chains as u32,
        seed: 3,
        step: (levels - 1) as u64,
        particle: 0,
        chain_begin: 0,
        chain_count: chains,
        x_dim: X_DIM as u64,
        cond_dim: 0,
        levels: levels as u64,
        stride: 1,
        substeps: 1,
        eta: 1.0,
        noise_scale: 1.0,
        n_chains: chains,
        x_rows: 1,
        ..ChainJobHeader::default()
    };
    (h, words)
}

/// Checks a chain job; on acceptance runs it (bounded work), on refusal checks the field name.
fn exercise_chain(h: &ChainJobHeader, bytes: &[u8]) -> Result<(), String> {
    let d = denoiser();
    match check_chain_job(h, bytes, d.x_dim(), d.cond_dim(), MAX_BYTES) {
        Ok(job) => {
            if job.kind == JobKind::Info {
                return Ok(());
            }
            let schedule = match chain_schedule(&job) {
                Ok(s) => s,
                Err(e) => return named(e.field, &e.to_string()),
            };
            let work = job.rows.count.saturating_mul(schedule.steps() + 1);
            if work > 20_000 {
                return Ok(());
            }
            let spec = ChainSpec {
                schedule,
                substeps: h.substeps as usize,
                estimator: job.estimator,
                eta: h.eta,
                stride: h.stride as usize,
                clip: (h.has_clip != 0).then_some(h.clip),
                noise_scale: h.noise_scale,
            };
            let mut out = vec![0f32; job.rows.count * X_DIM];
            let _ = run_chain_rows(
                &d,
                &spec,
                &job.rows,
                job.x_start,
                job.cond,
                &mut out,
                &mut ChainScratch::default(),
            );
            Ok(())
        }
        Err(e) => named(e.field, &e.to_string()),
    }
}

fn named(field: &str, text: &str) -> Result<(), String> {
    if !FIELDS.contains(&field) {
        return Err(format!("refusal names no known field: {text}"));
    }
    if !text.contains(&format!("`{field}`")) {
        return Err(format!("refusal text does not name `{field}`: {text}"));
    }
    Ok(())
}

fn arb_header() -> impl Strategy<Value = ChainJobHeader> {
    (
        (0u32..4, 0u32..6, any::<u64>(), 0u64..40),
        (0u64..5, 0u64..20, 0u64..40, 0u64..4),
        (0u64..3, 0u64..40, 0u64..5, 0u64..4),
        (-1.0f64..3.0, -1.0f64..2.0, 0u32..3, 0u64..30, 0u64..4),
    )
        .prop_map(
            |(
                (kind, estimator, seed, step),
                (particle, chain_begin, chain_count, x_dim),
                (cond_dim, levels, u, stride),
                (eta, noise_scale, has_clip, n_chains, x_rows),
            )| ChainJobHeader {
                job_id: 9,
                kind,
                estimator,
                seed,
                step,
                particle,
                chain_begin,
                chain_count,
                x_dim,
                cond_dim,
                levels,
                u,
                stride,
                substeps: stride,
                eta,
                noise_scale,
                has_clip,
                clip: 1.0,
                n_chains,
                x_rows,
            },
        )
}

/// One of the header's fields (by index) set to `v` (wide values: the hostile end).
fn set_field(h: &mut ChainJobHeader, i: usize, v: u64) {
    match i % 17 {
        0 => h.kind = v as u32,
        1 => h.estimator = v as u32,
        2 => h.step = v,
        3 => h.particle = v,
        4 => h.chain_begin = v,
        5 => h.chain_count = v,
        6 => h.x_dim = v,
        7 => h.cond_dim = v,
        8 => h.levels = v,
        9 => h.u = v,
        10 => h.stride = v,
        11 => h.substeps = v,
        12 => h.eta = f64::from_bits(v),
        13 => h.noise_scale = f64::from_bits(v),
        14 => h.has_clip = v as u32,
        15 => h.n_chains = v,
        _ => h.x_rows = v,
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(4_000))]

    #[test]
    fn random_chain_headers_and_payloads_never_panic(
        h in arb_header(),
        words in proptest::collection::vec(any::<u64>(), 0..200),
        cut in 0usize..8,
    ) {
        let bytes: &[u8] = bytemuck::cast_slice(&words);
        let bytes = &bytes[..bytes.len().saturating_sub(cut)];
        exercise_chain(&h, bytes).map_err(TestCaseError::fail)?;
    }

    #[test]
    fn mutated_valid_chain_jobs_are_run_or_refused_naming_the_field(
        levels in 2usize..12,
        chains in 1u64..6,
        field in 0usize..17,
        value in prop_oneof![0u64..64, any::<u64>(), Just(u64::MAX), Just(1u64 << 63)],
        flip in proptest::option::of((0usize..4096, any::<u8>())),
        cut in proptest::option::of(0usize..64),
    ) {
        let (mut h, words) = valid_chain_job(levels, chains);
        let mut bytes: Vec<u8> = bytemuck::cast_slice(&words).to_vec();
        // The unmutated job is accepted and runs.
        let d = denoiser();
        prop_assert!(check_chain_job(&h, &bytes, d.x_dim(), d.cond_dim(), MAX_BYTES).is_ok());
        set_field(&mut h, field, value);
        if let Some((at, b)) = flip && !bytes.is_empty() {
            let n = bytes.len();
            bytes[at % n] ^= b;
        }
        if let Some(c) = cut {
            bytes.truncate(bytes.len().saturating_sub(c));
        }
        // Re-align (a Vec<u8> need not be 8-byte aligned): copy into u64 words.
        let mut aligned = vec![0u64; bytes.len().div_ceil(8)];
        bytemuck::cast_slice_mut::<u64, u8>(&mut aligned)[..bytes.len()].copy_from_slice(&bytes);
        let view: &[u8] = &bytemuck::cast_slice::<u64, u8>(&aligned)[..bytes.len()];
        exercise_chain(&h, view).map_err(TestCaseError::fail)?;
    }

    #[test]
    fn random_pair_headers_never_panic_and_refusals_name_the_field(
        fields in proptest::collection::vec(prop_oneof![0u64..64, any::<u64>()], 5),
        words in proptest::collection::vec(any::<u64>(), 0..64),
        cut in 0usize..8,
    ) {
        let h = PairJobHeader {
            job_id: 1,
            nx: fields[0],
            nk: fields[1],
            x_dim: fields[2],
            k_dim: fields[3],
            ctx_len: fields[4],
            ctx_hash: 0,
        };
        let bytes: &[u8] = bytemuck::cast_slice(&words);
        let bytes = &bytes[..bytes.len().saturating_sub(cut)];
        match check_pair_job(&h, bytes, MAX_BYTES) {
            Ok(v) => {
                prop_assert_eq!(v.xs.len() as u64, h.nx * h.x_dim);
                prop_assert_eq!(v.ks.len() as u64, h.nk * h.k_dim);
                prop_assert_eq!(v.ctx.len() as u64, h.ctx_len);
            }
            Err(e) => named(e.field, &e.to_string()).map_err(TestCaseError::fail)?,
        }
    }
}

#[test]
fn a_valid_pair_job_is_accepted() {
    let layout = PairLayout::new(3, 4, 2);
    let words = vec![0u64; layout.total / 8];
    let h = PairJobHeader {
        job_id: 1,
        nx: 2,
        nk: 1,
        x_dim: 2,
        k_dim: 2,
        ctx_len: 3,
        ctx_hash: 0,
    };
    let v = check_pair_job(&h, bytemuck::cast_slice(&words), MAX_BYTES).expect("valid");
    assert_eq!((v.nx, v.nk, v.xs.len(), v.ks.len()), (2, 1, 4, 2));
}

#[test]
fn an_unknown_job_kind_is_refused_naming_kind() {
    let (mut h, words) = valid_chain_job(4, 2);
    h.kind = 7;
    let e =
        check_chain_job(&h, bytemuck::cast_slice(&words), X_DIM, 0, MAX_BYTES).expect_err("kind 7");
    assert_eq!(e.field, "kind");
    assert!(e.to_string().contains("`kind`"), "{e}");
}
