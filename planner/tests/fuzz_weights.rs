//! Property tests of the weights loader, the parser of every `weights` message the planner
//! hot-swaps (and of checkpoint files): arbitrary or mutated safetensors bytes never panic,
//! and wrong names, shapes, dtypes or non-finite values are refused with an error naming the
//! tensor and the reason. Small case counts (CI runs them in seconds; `PROPTEST_CASES` raises
//! them); a tiny model keeps each case cheap.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use std::collections::HashMap;
use std::sync::OnceLock;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use diver_padg::{PadgConfig, load_weights_from_safetensors, weights_to_safetensors};
use proptest::prelude::*;

/// A tiny model's variables and their valid safetensors bytes.
fn model() -> &'static (VarMap, Vec<u8>) {
    static MODEL: OnceLock<(VarMap, Vec<u8>)> = OnceLock::new();
    MODEL.get_or_init(|| {
        let cfg = PadgConfig {
            d_model: 16,
            n_heads: 2,
            modes: 4,
            n_decoder_layers: 1,
            image_channels: [4, 8, 8],
            ..PadgConfig::default()
        };
        let (vm, _) = diver_padg::build_seeded(&cfg, 0, &Device::Cpu).expect("tiny model");
        let bytes = weights_to_safetensors(&vm).expect("serialize");
        (vm, bytes)
    })
}

fn tensors() -> Vec<(String, Tensor)> {
    let (vm, bytes) = model();
    let _ = vm;
    let mut t: Vec<(String, Tensor)> = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)
        .expect("valid bytes")
        .into_iter()
        .collect();
    t.sort_by(|a, b| a.0.cmp(&b.0));
    t
}

fn serialize(t: Vec<(String, Tensor)>) -> Vec<u8> {
    safetensors::serialize(t, None).expect("serialize")
}

/// Loads `bytes`; an accepted set must be exactly the model's names, shapes, f32 and finite.
fn check(bytes: &[u8]) -> Result<(), String> {
    let (vm, _) = model();
    match load_weights_from_safetensors(bytes, vm) {
        Ok(w) => {
            let want: HashMap<String, Vec<usize>> = vm
                .data()
                .lock()
                .expect("varmap lock")
                .iter()
                .map(|(k, v)| (k.clone(), v.dims().to_vec()))
                .collect();
            assert_eq!(w.len(), want.len());
            for (k, t) in &w {
                assert_eq!(Some(&t.dims().to_vec()), want.get(k), "{k}");
                assert_eq!(t.dtype(), DType::F32, "{k}");
                let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                assert!(
                    v.iter().all(|x| x.is_finite()),
                    "{k} accepted with a non-finite value"
                );
            }
            Ok(())
        }
        Err(e) => Err(e.to_string()),
    }
}

/// One way to spoil one tensor of a valid set.
#[derive(Debug, Clone)]
enum Spoil {
    Shape,
    DType(DType),
    NonFinite(f32, usize),
    Missing,
    Extra,
}

fn spoil() -> impl Strategy<Value = Spoil> {
    prop_oneof![
        Just(Spoil::Shape),
        prop::sample::select(vec![
            DType::F64,
            DType::F16,
            DType::BF16,
            DType::I64,
            DType::U8
        ])
        .prop_map(Spoil::DType),
        (
            prop::sample::select(vec![f32::NAN, f32::INFINITY, f32::NEG_INFINITY]),
            any::<usize>()
        )
            .prop_map(|(v, i)| Spoil::NonFinite(v, i)),
        Just(Spoil::Missing),
        Just(Spoil::Extra),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 128, ..ProptestConfig::default() })]

    #[test]
    fn arbitrary_bytes_are_refused(bytes in prop::collection::vec(any::<u8>(), 0..600)) {
        prop_assert!(check(&bytes).is_err());
    }

    /// Any header length (the first 8 bytes) is refused without allocating it.
    #[test]
    fn any_header_length_is_safe(n in any::<u64>()) {
        let mut bytes = model().1.clone();
        if n as usize != u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize {
            bytes[..8].copy_from_slice(&n.to_le_bytes());
            prop_assert!(check(&bytes).is_err());
        }
    }

    #[test]
    fn mutated_bytes_never_panic(
        edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8),
        cut in prop::option::of(any::<prop::sample::Index>()),
    ) {
        let mut bytes = model().1.clone();
        for (at, b) in edits {
            let i = at.index(bytes.len());
            bytes[i] = b;
        }
        if let Some(c) = cut {
            bytes.truncate(c.index(bytes.len()));
        }
        let _ = check(&bytes);
    }

    /// Edits inside the JSON header, where the parser has the most to get wrong.
    #[test]
    fn mutated_headers_never_panic(
        edits in prop::collection::vec((any::<prop::sample::Index>(), prop::sample::select(b"{}[]\":,0123456789-eE.FUI_ abcxyz".to_vec())), 1..6),
    ) {
        let mut bytes = model().1.clone();
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        for (at, b) in edits {
            let i = 8 + at.index(n);
            bytes[i] = b;
        }
        let _ = check(&bytes);
    }

    #[test]
    fn spoiled_tensors_are_refused_by_name(which in any::<prop::sample::Index>(), how in spoil()) {
        let mut t = tensors();
        let i = which.index(t.len());
        let name = t[i].0.clone();
        let why = match &how {
            Spoil::Shape => {
                let n = t[i].1.elem_count();
                t[i].1 = Tensor::zeros(n + 1, DType::F32, &Device::Cpu).unwrap();
                "shape"
            }
            Spoil::DType(d) => {
                t[i].1 = t[i].1.to_dtype(*d).unwrap();
                "expected f32"
            }
            Spoil::NonFinite(v, at) => {
                let mut data = t[i].1.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                let k = at % data.len();
                data[k] = *v;
                t[i].1 = Tensor::from_vec(data, t[i].1.dims(), &Device::Cpu).unwrap();
                "non-finite"
            }
            Spoil::Missing => {
                t.remove(i);
                "missing"
            }
            Spoil::Extra => {
                t.push((format!("{name}.extra"), Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap()));
                "unknown"
            }
        };
        let err = check(&serialize(t)).expect_err("spoiled weights accepted");
        prop_assert!(err.contains(why), "{:?}: {}", how, err);
        prop_assert!(err.contains(&name), "{:?}: {} does not name {}", how, err, name);
    }
}

#[test]
fn the_valid_bytes_load() {
    assert_eq!(check(&model().1), Ok(()));
}
