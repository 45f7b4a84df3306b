//! A planner file is bytes from outside the process: `PlannerNet::from_bytes` must refuse garbage,
//! truncations and corruptions of a real model with an error, never panic. The seed files are the
//! shipped models, so the corruptions hit real headers, metadata JSON and tensor data.

use jm2d_network::PlannerNet;
use proptest::prelude::*;

fn shipped(name: &str) -> Vec<u8> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../models")
        .join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]

    #[test]
    fn random_bytes_are_refused(bytes in proptest::collection::vec(any::<u8>(), 0..4096)) {
        prop_assert!(PlannerNet::from_bytes(&bytes).is_err());
    }

    #[test]
    fn corrupted_models_never_panic(
        which in 0usize..3,
        flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..6),
        header_only in any::<bool>(),
        cut in any::<usize>(),
    ) {
        let mut bytes = shipped(["avoiding.safetensors", "maze.safetensors", "donut.safetensors"][which]);
        // The 8-byte length and the JSON header are where a parser can go wrong: aim there half
        // of the time.
        let header_len = 8 + u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
        let span = if header_only { header_len.min(bytes.len()) } else { bytes.len() };
        for (at, v) in flips {
            let i = at % span;
            bytes[i] = v;
        }
        let _ = PlannerNet::from_bytes(&bytes);
        let _ = PlannerNet::from_bytes(&bytes[..cut % (bytes.len() + 1)]);
    }
}
