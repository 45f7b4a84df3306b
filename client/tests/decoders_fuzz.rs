//! Every decoder of bytes that come from another process must refuse garbage with an error, never
//! panic or abort: the service decodes client messages, a client decodes service replies, an
//! evaluator decodes scenario contexts. proptest feeds random bytes, random mutations of valid
//! encodings and valid encodings with hostile length prefixes.

use jm2d_client::proto::{ClientMessage, PlanOrder, ServiceReply, decode, decode_context, encode};
use jm2d_shared::{Jm2dConfig, PlanRequest};
use proptest::prelude::*;

fn valid_order() -> Vec<u8> {
    let order = PlanOrder {
        request: PlanRequest {
            seed: 7,
            particles: 2,
            cond: vec![0.5, -0.25],
        },
        config: Some(Jm2dConfig::default()),
        k_dim: 2,
        context: vec![1, 2, 3],
        deadline_unix_ms: Some(123),
    };
    encode(&ClientMessage::Plan(Box::new(order))).expect("encodes")
}

proptest! {
    // Many cases: the abort this guards against (an unchecked length prefix) was hit by roughly one
    // random input in a few thousand.
    #![proptest_config(ProptestConfig::with_cases(20_000))]

    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        let _ = decode::<ClientMessage>(&bytes);
        let _ = decode::<ServiceReply>(&bytes);
        let _ = decode_context::<(Vec<f32>, String)>(1, &bytes);
        let mut framed = b"JM2C".to_vec();
        framed.extend_from_slice(&1u32.to_le_bytes());
        framed.extend_from_slice(&bytes);
        let _ = decode_context::<(Vec<f32>, String)>(1, &framed);
    }

    #[test]
    fn mutated_requests_never_panic(flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..8),
                                    cut in any::<usize>()) {
        let mut bytes = valid_order();
        for (at, v) in flips {
            let i = at % bytes.len();
            bytes[i] = v;
        }
        let cut = cut % (bytes.len() + 1);
        let _ = decode::<ClientMessage>(&bytes[..cut]);
        let _ = decode::<ClientMessage>(&bytes);
    }
}

#[test]
fn a_huge_length_prefix_is_an_error_not_an_allocation() {
    // A Vec<f32> claiming u64::MAX elements with no data behind it (bincode's varint: 0xFD + u64).
    let mut framed = b"JM2C".to_vec();
    framed.extend_from_slice(&1u32.to_le_bytes());
    framed.push(0xFD);
    framed.extend_from_slice(&u64::MAX.to_le_bytes());
    assert!(decode_context::<Vec<f32>>(1, &framed).is_err());
    let mut msg = valid_order();
    // Overwrite everything after the envelope's version byte with a hostile prefix.
    msg.truncate(2);
    msg.push(0xFD);
    msg.extend_from_slice(&u64::MAX.to_le_bytes());
    assert!(decode::<ClientMessage>(&msg).is_err());
}
