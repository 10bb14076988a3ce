//! A zeroed loan never shows a reader an earlier sample's bytes; an uninitialised loan
//! (`loan_uninit`, for writers that fill everything) carries exactly what was written.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use std::time::Duration;

use diver_bus::{Bus, BusOptions, TensorSpec, TensorsMut, topics};

#[test]
fn zeroed_and_uninitialised_loans_carry_what_was_written() {
    let bus = Bus::with_options(
        "test_loans",
        BusOptions {
            prefix: Some(format!("dvt_{}_loans_", std::process::id())),
            ..BusOptions::default()
        },
    )
    .unwrap();
    let spec = &topics::TEST_LOSSLESS;
    let mut publisher = bus.publisher(spec).unwrap();
    let mut sub = bus.subscriber(spec).unwrap();
    let n = 4096;
    let shape = [TensorSpec::u8("data", &[n])];
    // Cycle through the whole sample pool a few times so later loans reuse dirty samples.
    for round in 0..12u8 {
        let mut dirty = publisher.loan(&shape).unwrap();
        dirty.u8_mut("data").unwrap().fill(0xFF);
        dirty.send().unwrap();
        assert!(sub.recv_timeout(Duration::from_secs(5)).unwrap().is_some());

        // Zeroed loan, half written: the other half reads as zeros, not 0xFF.
        let mut half = publisher.loan(&shape).unwrap();
        half.u8_mut("data").unwrap()[..n / 2].fill(round);
        half.send().unwrap();
        let f = sub.recv_timeout(Duration::from_secs(5)).unwrap().unwrap();
        let d = f.u8("data").unwrap();
        assert!(d.data[..n / 2].iter().all(|&b| b == round));
        assert!(
            d.data[n / 2..].iter().all(|&b| b == 0),
            "stale bytes leaked"
        );
        drop(f);

        // Uninitialised loan, fully written: exactly the written bytes.
        // SAFETY: the single tensor spans the payload and every byte is written.
        let mut full = unsafe { publisher.loan_uninit(&shape).unwrap() };
        for (i, b) in full.u8_mut("data").unwrap().iter_mut().enumerate() {
            *b = (i as u8).wrapping_add(round);
        }
        full.send().unwrap();
        let f = sub.recv_timeout(Duration::from_secs(5)).unwrap().unwrap();
        let d = f.u8("data").unwrap();
        assert!(
            d.data
                .iter()
                .enumerate()
                .all(|(i, &b)| b == (i as u8).wrapping_add(round))
        );
    }
}
