//! The service loop against the stub plant on loopback, standing, walking and docking with the
//! HIM-HA test network: tick compute time, period jitter and late ticks.
//! `HIMHA_BENCH_SECONDS` sets the length (default 60 s).

mod common;

use std::path::PathBuf;

use himha::config::Config;
use himha::plant::PlantHandle;

fn main() {
    let seconds: f64 = std::env::var("HIMHA_BENCH_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(60.0);
    let mut cfg =
        Config::load(&PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config/stub.toml")).unwrap();
    cfg.link.enabled = false;
    cfg.ipc.instance = format!("bench-loop-{}", std::process::id());
    cfg.robot.bind = "127.0.0.1:0".parse().unwrap();
    let plant = PlantHandle::spawn(&cfg.plant, "127.0.0.1:0".parse().unwrap()).unwrap();
    cfg.robot.address = plant.addr();
    println!(
        "control loop, {seconds} s at {} Hz, on {}",
        cfg.control_loop.rate_hz,
        common::machine()
    );

    let summary = common::driven_session(&cfg, seconds);
    let c = summary.counters;
    let show = |name: &str, p: &himha::control::stats::Percentiles| {
        println!("{name:<24} {p}");
    };
    show("tick compute", &summary.compute);
    show("period", &summary.period);
    show("|period - 2000 us|", &summary.jitter);
    println!(
        "ticks {}, late ticks {} ({:.3} %), overruns {}, snapshots dropped {}, policy steps {}, final mode {}",
        c.ticks,
        c.late_ticks,
        100.0 * c.late_ticks as f64 / c.ticks.max(1) as f64,
        c.overruns,
        c.snapshots_dropped,
        summary.last.policy_steps,
        himha::control::Mode::from_u8(summary.last.mode).map_or("?", |m| m.name()),
    );
    assert_eq!(
        summary.last.trip_cause, 0,
        "the run tripped: {:?}",
        summary.events
    );
}
