//! Counter-based random streams.
//!
//! Every random draw of a sampling run comes from a stream keyed by
//! (request seed, outer step, particle, lane), where a lane is a chain index or one of the
//! [`Lane`] tags. A stream does not depend on which thread or process draws it, so the result of a
//! plan is the same for 1 or 2 threads, any block size, and in-process or through the service.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// What a stream is used for, besides the per-chain lanes `0..N`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lane {
    /// Chain `j` of the nested denoising chains (Alg. 2).
    Chain(u32),
    /// The N_K model-based candidates k̂0 of one (step, particle).
    KCandidates,
    /// The σ_i z noise of the outer update.
    OuterNoise,
    /// The initial noisy plan x_I.
    Init,
    /// The initial model-based variable k_I (its own lane, so MBD alone and JM2D start alike).
    InitK,
    /// Round m of the final refinement of k ([`crate::sampler::KRefine`]).
    KRefine(u32),
    /// Free use by baselines (e.g. Gibbs rounds), distinguished by the payload.
    Baseline(u32),
}

impl Lane {
    fn code(self) -> u64 {
        match self {
            Lane::Chain(j) => j as u64,
            Lane::KCandidates => 1 << 40,
            Lane::OuterNoise => (1 << 40) + 1,
            Lane::Init => (1 << 40) + 2,
            Lane::InitK => (1 << 40) + 3,
            Lane::Baseline(r) => (2 << 40) + r as u64,
            Lane::KRefine(m) => (3 << 40) + m as u64,
        }
    }
}

/// SplitMix64 finaliser: a bijective 64-bit mixer.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The stream for (seed, step, particle, lane). ChaCha8 keyed by the seed, with the 64-bit stream
/// id a hash of (step, particle, lane): independent streams, reproducible anywhere.
pub fn stream(seed: u64, step: usize, particle: usize, lane: Lane) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    let mut s = seed;
    for chunk in key.chunks_exact_mut(8) {
        s = mix(s);
        chunk.copy_from_slice(&s.to_le_bytes());
    }
    let mut rng = ChaCha8Rng::from_seed(key);
    let id = mix(mix(mix(step as u64) ^ particle as u64) ^ lane.code());
    rng.set_stream(id);
    rng
}

/// A seed derived from a parent seed and a tag, for sub-runs (e.g. one MBD run per particle).
pub fn derive_seed(seed: u64, tag: u64) -> u64 {
    mix(mix(seed) ^ mix(tag.wrapping_add(0x5EED)))
}

/// Fills `out` with independent standard normal draws from `rng`.
pub fn fill_normal(rng: &mut ChaCha8Rng, out: &mut [f32]) {
    for v in out {
        let z: f64 = StandardNormal.sample(rng);
        *v = z as f32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: u64 = stream(7, 3, 2, Lane::Chain(5)).random();
        let b: u64 = stream(7, 3, 2, Lane::Chain(5)).random();
        let c: u64 = stream(7, 3, 2, Lane::Chain(6)).random();
        let d: u64 = stream(8, 3, 2, Lane::Chain(5)).random();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_ne!(a, d);
    }
}
