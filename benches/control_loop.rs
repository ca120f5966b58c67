//! The service loop against the stub plant on loopback, standing, walking and docking with the
//! HIM-HA test network: where each tick's time goes (phases, wall and thread CPU time, policy
//! ticks apart), period jitter and late ticks, beside the machine's floor: a bare thread
//! sleeping to the same absolute deadlines in the same run.
//! `HIMHA_BENCH_SECONDS` sets the length (default 60 s; 8 s with `HIMHA_BENCH_QUICK=1`).

mod common;

use std::path::PathBuf;

use himha::config::Config;
use himha::control::stats::Percentiles;
use himha::control::timing::{FloorSleeper, KindTiming};
use himha::plant::PlantHandle;

fn main() {
    let seconds: f64 = std::env::var("HIMHA_BENCH_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(if common::quick() { 8.0 } else { 60.0 });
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

    let period_ns = (1e9 / cfg.control_loop.rate_hz) as u64;
    let floor = FloorSleeper::start(period_ns).unwrap();
    let summary = common::driven_session(&cfg, seconds);
    let floor = floor.finish();
    let c = summary.counters;
    let show = |name: &str, p: &Percentiles| println!("{name:<34} {p}");
    show("tick compute (wake to send)", &summary.compute);
    show("period", &summary.period);
    show("|period - 2000 us|", &summary.jitter);
    let t = &summary.timing;
    let kind = |name: &str, k: &KindTiming| {
        show(&format!("{name}: wall"), &k.wall);
        show(&format!("{name}: loop thread CPU"), &k.cpu);
        for (phase, p) in [
            ("receive + decode", &k.receive_decode),
            ("supervisor + mode", &k.supervisor_mode),
            ("policy step", &k.policy_step),
            ("encode + send", &k.encode_send),
            ("snapshot", &k.snapshot),
        ] {
            if p.max_us > 0.0 {
                show(&format!("{name}:   {phase}"), p);
            }
        }
    };
    kind("policy ticks", &t.policy_ticks);
    kind("other ticks", &t.other_ticks);
    let m = &summary.measure_cost;
    println!(
        "measuring costs about {:.2} us a tick (monotonic clock read {:.0} ns, thread CPU clock read {:.0} ns)",
        m.per_tick_ns / 1e3,
        m.monotonic_read_ns,
        m.thread_cpu_read_ns
    );
    let cpu_share = (t.policy_ticks.cpu.mean_us * t.policy_ticks.ticks as f64
        + t.other_ticks.cpu.mean_us * t.other_ticks.ticks as f64)
        / (c.ticks.max(1) as f64 * period_ns as f64 / 1e3);
    println!("loop thread CPU: {:.2} % of one core", 100.0 * cpu_share);

    println!("\nwake-up lateness, same run:");
    show("loop: woke late by", &t.lateness);
    show("floor (bare sleeper): woke late by", &floor.lateness);
    let late_pct = |late: u64, n: u64| 100.0 * late as f64 / n.max(1) as f64;
    let ratio = |a: f64, b: f64| if b > 0.0 { a / b } else { f64::NAN };
    let loop_late = late_pct(c.late_ticks, c.ticks);
    let floor_late = late_pct(floor.late, floor.lateness.count);
    println!(
        "late (> 10 % of a period): loop {loop_late:.3} %, floor {floor_late:.3} % ({:.2}x the floor)",
        ratio(loop_late, floor_late)
    );
    println!(
        "woke-late p50 {:.2}x, p99 {:.2}x the floor",
        ratio(t.lateness.p50_us, floor.lateness.p50_us),
        ratio(t.lateness.p99_us, floor.lateness.p99_us)
    );
    println!(
        "ticks {}, late ticks {}, overruns {}, snapshots dropped {}, timings dropped {}, policy steps {}, final mode {}",
        c.ticks,
        c.late_ticks,
        c.overruns,
        c.snapshots_dropped,
        c.timings_dropped,
        summary.last.policy_steps,
        himha::control::Mode::from_u8(summary.last.mode).map_or("?", |m| m.name()),
    );
    assert_eq!(
        summary.last.trip_cause, 0,
        "the run tripped: {:?}",
        summary.events
    );
}
