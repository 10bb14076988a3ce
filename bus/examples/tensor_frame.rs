//! Publish and receive one tensor frame between two processes:
//! `cargo run -p diver-bus --example tensor_frame -- sub` in one shell, then `-- pub` in another.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a short example: a failure panics with its cause

use std::time::Duration;

use diver_bus::schema::scene::{COMMAND, GT};
use diver_bus::{Bus, TensorSpec, TensorsMut, topics};

fn main() -> diver_bus::Result<()> {
    let bus = Bus::new("tensor_frame_example")?;
    if std::env::args().nth(1).as_deref() == Some("pub") {
        let mut publisher = bus.publisher(&topics::TEST_LATEST)?;
        let mut loan = publisher.loan(&[
            TensorSpec::f32(GT.name, &[6, 2]),
            TensorSpec::i32(COMMAND.name, &[1]),
        ])?;
        loan.header_mut().sim_time_ns = 500_000_000;
        for (i, v) in loan.f32_mut(GT.name)?.iter_mut().enumerate() {
            *v = i as f32 * 0.5; // written in place, in shared memory
        }
        loan.i32_mut(COMMAND.name)?[0] = 1;
        println!("sent sequence {}", loan.send()?);
    } else {
        let mut subscriber = bus.subscriber(&topics::TEST_LATEST)?;
        println!("waiting (asleep in a WaitSet)...");
        while let Some(frame) = subscriber.recv_timeout(Duration::from_secs(30))? {
            let gt = frame.f32(GT.name)?; // a borrowed view into the sample, no copy
            println!(
                "seq {} gt {:?} = {:?}",
                frame.header().sequence,
                gt.shape(),
                gt.data
            );
        }
    }
    Ok(())
}
