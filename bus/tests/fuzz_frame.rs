//! Property tests of the frame validator, which checks every sample another process wrote
//! (and every recorded frame read back): any header and tensor table over any payload is
//! accepted or refused with a frame error — never a panic — and an accepted frame's views all
//! lie inside its payload. Small case counts (CI runs them in seconds; `PROPTEST_CASES`
//! raises them).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use diver_bus::{
    BusError, CONTRACT_VERSION, DType, FrameHeader, FrameLayout, FrameView, HEADER_BYTES,
    OwnedFrame, TensorSpec, validate,
};
use proptest::prelude::*;

/// Validates and, when accepted, reads every tensor through every typed accessor.
fn check(header: &FrameHeader, payload: &[u8]) {
    // Typed views need the payload 64-byte aligned, as shared memory and OwnedFrame keep it.
    let owned = OwnedFrame::from_parts(*header, payload);
    for finite in [false, true] {
        match validate(owned.header(), owned.payload(), finite) {
            Ok(()) => {
                let view = FrameView::new(owned.header(), owned.payload(), finite)
                    .expect("validate accepted it");
                assert!(view.payload_bytes().len() <= owned.payload().len());
                let names: Vec<String> = view.tensors().map(|t| t.name.to_string()).collect();
                assert_eq!(names.len(), owned.header().entries().len());
                for n in &names {
                    for r in [
                        view.f32(n).map(|t| t.data.len()),
                        view.f64(n).map(|t| t.data.len()),
                        view.i32(n).map(|t| t.data.len()),
                        view.i64(n).map(|t| t.data.len()),
                        view.u8(n).map(|t| t.data.len()),
                    ] {
                        if let Err(e) = r {
                            assert!(e.is_frame_error(), "{e}");
                        }
                    }
                }
                let _ = view.to_owned();
            }
            Err(e) => assert!(
                e.is_frame_error(),
                "validation failed with a non-frame error: {e}"
            ),
        }
    }
}

fn dtype() -> impl Strategy<Value = DType> {
    prop::sample::select(vec![
        DType::F32,
        DType::F64,
        DType::I32,
        DType::I64,
        DType::U8,
    ])
}

/// A valid frame: 0–6 tensors of random dtype and shape, random payload bytes.
fn valid_frame() -> impl Strategy<Value = OwnedFrame> {
    prop::collection::vec((dtype(), prop::collection::vec(0usize..5, 0..=4)), 0..6)
        .prop_flat_map(|tensors| {
            let specs: Vec<TensorSpec> = tensors
                .iter()
                .enumerate()
                .map(|(i, (d, shape))| TensorSpec::new(&format!("t{i}"), *d, shape))
                .collect();
            let layout = FrameLayout::new(&specs).expect("valid specs");
            let len = layout.payload_len();
            (Just(layout), prop::collection::vec(any::<u8>(), len..=len))
        })
        .prop_map(|(layout, bytes)| {
            let f = OwnedFrame::with_layout(&layout);
            OwnedFrame::from_parts(*f.header(), &bytes)
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// Any 1 800 header bytes, with the version and table size forced plausible half the time
    /// (else nearly every case stops at the version check).
    #[test]
    fn arbitrary_headers_never_panic(
        header in prop::collection::vec(any::<u8>(), HEADER_BYTES..=HEADER_BYTES),
        payload in prop::collection::vec(any::<u8>(), 0..256),
        plausible in any::<bool>(),
        n in 0u32..=30,
        payload_len in prop::option::of(0u64..300),
    ) {
        let mut h = FrameHeader::from_bytes(&header).expect("1 800 bytes");
        if plausible {
            h.contract_version = CONTRACT_VERSION;
            h.n_tensors = n;
            if let Some(l) = payload_len {
                h.payload_len = l;
            }
        }
        check(&h, &payload);
    }

    /// Valid frames with a few bytes of the header changed and the payload cut or extended.
    #[test]
    fn mutated_valid_frames_never_panic(
        frame in valid_frame(),
        edits in prop::collection::vec((0..HEADER_BYTES, any::<u8>()), 0..6),
        resize in -64i64..64,
    ) {
        check(frame.header(), frame.payload());
        let mut bytes = frame.header().as_bytes().to_vec();
        for (at, b) in edits {
            bytes[at] = b;
        }
        let h = FrameHeader::from_bytes(&bytes).expect("1 800 bytes");
        let mut payload = frame.payload().to_vec();
        let len = (payload.len() as i64 + resize).max(0) as usize;
        payload.resize(len, 0xff);
        check(&h, &payload);
    }

    /// Edits aimed at the fields validation reasons about: the table's offsets, lengths,
    /// ranks, shapes and dtypes, with extreme values.
    #[test]
    fn extreme_table_values_never_panic(
        frame in valid_frame(),
        field in 0usize..6,
        row in 0usize..6,
        value in prop_oneof![Just(u64::MAX), Just(u64::MAX - 7), Just(1u64 << 32), Just(0), any::<u64>()],
    ) {
        let mut h = *frame.header();
        let n = h.entries().len().max(1);
        let e = &mut h.tensors[row % n];
        match field {
            0 => e.offset = value,
            1 => e.len = value,
            2 => e.rank = value as u32,
            3 => e.shape[(value % 4) as usize] = (value >> 2) as u32,
            4 => e.dtype = value as u32,
            _ => h.payload_len = value,
        }
        check(&h, frame.payload());
    }
}

/// A NaN is refused only with the finite check, and named.
#[test]
fn a_nan_is_a_frame_error_with_its_index() {
    let layout = FrameLayout::new(&[TensorSpec::f32("x", &[3])]).unwrap();
    let mut f = OwnedFrame::with_layout(&layout);
    use diver_bus::TensorsMut;
    f.f32_mut("x")
        .unwrap()
        .copy_from_slice(&[0.0, f32::NAN, 1.0]);
    assert!(validate(f.header(), f.payload(), false).is_ok());
    match validate(f.header(), f.payload(), true) {
        Err(BusError::NonFinite { tensor, index }) => {
            assert_eq!((tensor.as_str(), index), ("x", 1))
        }
        other => panic!("{other:?}"),
    }
}
