//! Model files: round trip, and every kind of bad file is a typed error naming what is wrong.

#![allow(clippy::unwrap_used)] // unwrap_err() in tests asserts the error path

mod common;

use std::collections::HashMap;

use common::{arch, random_model};
use jm2d_network::{LoadError, MlpDenoiser, NormError};
use safetensors::SafeTensors;
use safetensors::tensor::{Dtype, TensorView};

/// The tensors and metadata of a valid file, to tamper with.
struct Parts {
    tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)>,
    meta: HashMap<String, String>,
}

fn parts(m: &MlpDenoiser) -> Parts {
    let bytes = m.to_bytes(None).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
    let tensors = st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, v.dtype(), v.shape().to_vec(), v.data().to_vec()))
        .collect();
    Parts {
        tensors,
        meta: header.metadata().clone().unwrap(),
    }
}

fn build(p: &Parts) -> Vec<u8> {
    let views: Vec<(String, TensorView<'_>)> = p
        .tensors
        .iter()
        .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    safetensors::serialize(views, Some(p.meta.clone())).unwrap()
}

fn load_err(p: &Parts) -> LoadError {
    MlpDenoiser::from_bytes(&build(p)).unwrap_err()
}

fn model() -> MlpDenoiser {
    random_model(&arch(4, 2, 8, 2), 7)
}

#[test]
fn save_load_round_trip_is_exact() {
    let m = model();
    let dir = std::env::temp_dir().join(format!("jm2d-io-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.safetensors");
    let info = serde_json::json!({"steps": 3});
    m.save(&path, Some(&info)).unwrap();
    let back = MlpDenoiser::load(&path).unwrap();
    assert_eq!(back.weights(), m.weights());
    assert_eq!(back.architecture(), m.architecture());
    assert_eq!(back.normalization(), m.normalization());
    std::fs::remove_dir_all(&dir).ok();
    let err = MlpDenoiser::load(&dir.join("missing.safetensors")).unwrap_err();
    assert!(matches!(err, LoadError::Io { .. }), "{err}");
}

#[test]
fn wrong_shape_names_the_tensor() {
    let mut p = parts(&model());
    let t = p
        .tensors
        .iter_mut()
        .find(|t| t.0 == "blocks.1.fc2.weight")
        .unwrap();
    t.2 = vec![4, 16];
    let err = load_err(&p);
    match &err {
        LoadError::Shape {
            name,
            expected,
            got,
        } => {
            assert_eq!(name, "blocks.1.fc2.weight");
            assert_eq!(expected, &vec![8, 8]);
            assert_eq!(got, &vec![4, 16]);
        }
        other => panic!("{other}"),
    }
    assert!(err.to_string().contains("blocks.1.fc2.weight"));
}

#[test]
fn missing_and_unexpected_tensors_are_named() {
    let mut p = parts(&model());
    p.tensors.retain(|t| t.0 != "output.bias");
    assert!(matches!(load_err(&p), LoadError::MissingTensor { name } if name == "output.bias"));
    let mut p = parts(&model());
    p.tensors.push((
        "blocks.2.fc1.weight".into(),
        Dtype::F32,
        vec![1],
        vec![0; 4],
    ));
    assert!(
        matches!(load_err(&p), LoadError::UnexpectedTensor { name } if name == "blocks.2.fc1.weight")
    );
}

#[test]
fn non_finite_weights_and_wrong_dtype_are_named() {
    let mut p = parts(&model());
    let t = p
        .tensors
        .iter_mut()
        .find(|t| t.0 == "input.weight")
        .unwrap();
    t.3[12..16].copy_from_slice(&f32::NAN.to_le_bytes());
    assert!(
        matches!(load_err(&p), LoadError::NonFinite { name, index: 3 } if name == "input.weight")
    );
    let mut p = parts(&model());
    let t = p.tensors.iter_mut().find(|t| t.0 == "output.bias").unwrap();
    t.1 = Dtype::F16;
    t.3.truncate(t.3.len() / 2);
    assert!(matches!(load_err(&p), LoadError::Dtype { name, .. } if name == "output.bias"));
}

#[test]
fn f64_tensors_are_accepted() {
    let m = model();
    let mut p = parts(&m);
    for t in &mut p.tensors {
        let vals: Vec<f64> =
            t.3.chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64)
                .collect();
        t.1 = Dtype::F64;
        t.3 = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
    }
    let back = MlpDenoiser::from_bytes(&build(&p)).unwrap();
    assert_eq!(back.weights(), m.weights());
}

#[test]
fn missing_or_bad_metadata_is_named() {
    for key in [
        "format",
        "format_version",
        "architecture",
        "schedule",
        "normalization",
    ] {
        let mut p = parts(&model());
        p.meta.remove(key);
        let err = load_err(&p);
        assert!(
            matches!(err, LoadError::MissingMetadata { key: k } if k == key),
            "{key}: {err}"
        );
    }
    let mut p = parts(&model());
    p.meta.insert(
        "architecture".into(),
        r#"{"x_dim":4,"cond_dim":2,"hidden":8,"blocks":2,"time_embed_dim":16,"activation":"relu"}"#
            .into(),
    );
    assert!(matches!(
        load_err(&p),
        LoadError::BadMetadata {
            key: "architecture",
            ..
        }
    ));
    let mut p = parts(&model());
    p.meta.insert(
        "architecture".into(),
        r#"{"x_dim":4,"cond_dim":2,"hidden":8,"blocks":2,"time_embed_dim":15,"activation":"silu"}"#
            .into(),
    );
    assert!(matches!(load_err(&p), LoadError::Arch(_)));
    let mut p = parts(&model());
    p.meta.insert(
        "normalization".into(),
        r#"{"x":{"min":[0,0,0],"max":[1,1,1]},"cond":{"min":[0,0],"max":[1,1]}}"#.into(),
    );
    assert!(matches!(
        load_err(&p),
        LoadError::Norm(NormError::Length {
            field: "x_min",
            expected: 4,
            got: 3
        })
    ));
    let mut p = parts(&model());
    p.meta.insert("format".into(), "something-else".into());
    assert!(matches!(
        load_err(&p),
        LoadError::BadMetadata { key: "format", .. }
    ));
    let mut p = parts(&model());
    p.meta.insert(
        "schedule".into(),
        r#"{"kind":"cosine","train_steps":0}"#.into(),
    );
    assert!(matches!(
        load_err(&p),
        LoadError::BadMetadata {
            key: "schedule",
            ..
        }
    ));
    let err = MlpDenoiser::from_bytes(b"not a safetensors file").unwrap_err();
    assert!(matches!(err, LoadError::Format(_)), "{err}");
}
