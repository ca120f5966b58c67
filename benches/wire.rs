//! Encode and decode time per wire frame: percentiles of single calls, each timed on its own
//! (the clock read's own cost, printed first, is inside every sample).
//! `HIMHA_BENCH_QUICK=1` for a short check.

mod common;

use std::hint::black_box;

use himha::robot::wire::{LOWCMD_LEN, LOWSTATE_LEN, LowCmd, LowState, MotorCmd, crc32_frame};

fn main() {
    println!("wire codec on {}", common::machine());
    let n = common::size(200_000, 20_000);
    println!(
        "clock read pair (Instant::now + elapsed), inside every sample: p50 {:.0} ns",
        common::clock_cost_ns()
    );
    let mut cmd = LowCmd::default();
    for i in 0..12 {
        cmd.motors[i] = MotorCmd::torque(0.5 * i as f32 - 3.0);
    }
    let mut out = [0u8; LOWCMD_LEN];
    common::bench("LowCmd encode (610 B, with CRC)", n, || {
        black_box(&cmd).encode(black_box(&mut out)).unwrap();
    });
    let state_frame = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/vectors/lowstate_example_771.bin"
    ))
    .unwrap();
    common::bench("LowState decode (771 B, with CRC)", n, || {
        black_box(LowState::decode(black_box(&state_frame)).unwrap());
    });
    let st = LowState::decode(&state_frame).unwrap();
    let mut sout = [0u8; LOWSTATE_LEN];
    common::bench("LowState encode (stub plant side)", n, || {
        black_box(&st).encode(black_box(&mut sout));
    });
    common::bench("LowCmd decode (stub plant side)", n, || {
        black_box(LowCmd::decode(black_box(&out)).unwrap());
    });
    common::bench("CRC alone over 771 B", n, || {
        black_box(crc32_frame(black_box(&state_frame)));
    });
}
