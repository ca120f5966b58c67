//! `himha run`: the service against the robot (or a plant), with the UAV link and the recorder
//! beside it, and the run summary at the end.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use anyhow::{Context, Result};

use himha::config::Config;
use himha::control::TripCause;
use himha::control::service::{RunSummary, run_service};
use himha::control::signals;
use himha::control::timing::{Floor, KindTiming};

use crate::cli::status::mode_name;
use crate::cli::{Overrides, load_config, options};

pub fn run(config: &Path, over: &Overrides, duration: Option<f64>) -> Result<i32> {
    let cfg = load_config(config, over)?;
    signals::install();
    let link = start_link(&cfg)?;
    let recorder = start_recorder(&cfg)?;
    let summary = run_service(&cfg, options(&cfg, duration));
    stop_link(link);
    stop_recorder(recorder);
    print_summary(&summary?);
    Ok(0)
}

pub type LinkThread = (
    Arc<AtomicBool>,
    std::thread::JoinHandle<himha::link::LinkReport>,
);

/// Starts the UAV link beside the service when the configuration enables it.
pub fn start_link(cfg: &Config) -> Result<Option<LinkThread>> {
    if !cfg.link.enabled {
        return Ok(None);
    }
    let stop = Arc::new(AtomicBool::new(false));
    let handle = himha::link::spawn(&cfg.link, &cfg.ipc.instance, Arc::clone(&stop))
        .context("UAV link (disable it with --no-link or link.enabled = false)")?;
    Ok(Some((stop, handle)))
}

pub fn stop_link(link: Option<LinkThread>) {
    if let Some((stop, handle)) = link {
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        match handle.join() {
            Ok(report) => println!("{report}"),
            Err(_) => println!("UAV link thread panicked"),
        }
    }
}

pub type RecorderThread = (
    Arc<AtomicBool>,
    std::thread::JoinHandle<Result<himha::record::RecordReport, himha::record::RecordError>>,
);

/// Starts the flight recorder beside the service when `record.enabled`.
pub fn start_recorder(cfg: &Config) -> Result<Option<RecorderThread>> {
    if !cfg.record.enabled {
        return Ok(None);
    }
    let stop = Arc::new(AtomicBool::new(false));
    let handle = himha::record::spawn(cfg, Arc::clone(&stop)).context("flight recorder")?;
    Ok(Some((stop, handle)))
}

pub fn stop_recorder(recorder: Option<RecorderThread>) {
    if let Some((stop, handle)) = recorder {
        // The recorder writes what is still queued and closes its file.
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        match handle.join() {
            Ok(Ok(report)) => print!("{report}"),
            Ok(Err(e)) => println!("recorder: {e}"),
            Err(_) => println!("recorder thread panicked"),
        }
    }
}

/// The bare sleeper's lateness beside the loop's.
pub fn print_floor(f: &Floor, s: &RunSummary) {
    let n = f.lateness.count.max(1) as f64;
    let loop_late = 100.0 * s.counters.late_ticks as f64 / s.counters.ticks.max(1) as f64;
    let floor_late = 100.0 * f.late as f64 / n;
    println!(
        "machine floor (a bare thread sleeping to the same deadlines): woke late by {}",
        f.lateness
    );
    println!(
        "  late (> 10 % of a period): loop {loop_late:.2} %, floor {floor_late:.2} %; woke-late p99: loop {:.0} us, floor {:.0} us ({:.1}x)",
        s.timing.lateness.p99_us,
        f.lateness.p99_us,
        s.timing.lateness.p99_us / f.lateness.p99_us.max(1e-3)
    );
}

pub fn print_summary(s: &RunSummary) {
    let c = &s.counters;
    let l = &s.last;
    println!("\n== himha run summary ==");
    println!(
        "policy: {} inputs = {} steps x {} ({}), metadata {}",
        s.contract.obs_dim * s.contract.history_len,
        s.contract.history_len,
        s.contract.obs_dim,
        if s.contract.with_docking {
            "HIM-HA, with D"
        } else {
            "HIMLoco, no D"
        },
        if s.contract.from_metadata {
            "checked"
        } else {
            "absent (config used)"
        }
    );
    println!(
        "loop: {} ticks at {:.0} Hz, {} late, {} overruns, {} snapshots dropped",
        c.ticks,
        1e6 / s.nominal_period_us,
        c.late_ticks,
        c.overruns,
        c.snapshots_dropped
    );
    println!(
        "IPC thread: {} wake-ups ({:.2} a tick); {} arrivals and {} tick timings dropped",
        s.ipc_wakeups,
        s.ipc_wakeups as f64 / c.ticks.max(1) as f64,
        c.arrivals_dropped,
        c.timings_dropped
    );
    let p = |name: &str, x: &himha::control::stats::Percentiles| println!("  {name:<18} {x}");
    p("tick compute", &s.compute);
    p("period", &s.period);
    p("|period - nominal|", &s.jitter);
    p("woke late by", &s.timing.lateness);
    let kind = |name: &str, k: &KindTiming| {
        println!("time per tick, {name}:");
        p("wall", &k.wall);
        p("loop thread CPU", &k.cpu);
        println!("  {}", k.line());
    };
    kind("policy ticks", &s.timing.policy_ticks);
    kind("other ticks", &s.timing.other_ticks);
    let m = &s.measure_cost;
    println!(
        "  measuring costs about {:.2} us a tick (monotonic clock read {:.0} ns, thread CPU clock read {:.0} ns)",
        m.per_tick_ns / 1e3,
        m.monotonic_read_ns,
        m.thread_cpu_read_ns
    );
    println!(
        "robot link: {} datagrams, {} accepted, rejected: {} length, {} level, {} crc, {} non-finite, {} bad quaternion, {} old firmware; {} sent",
        l.datagrams,
        l.accepted,
        l.wrong_length,
        l.wrong_level,
        l.bad_crc,
        l.non_finite,
        l.bad_quaternion,
        l.old_firmware,
        l.sent
    );
    println!(
        "policy steps: {}, last est_vel [{:+.3} {:+.3} {:+.3}] m/s, requests served: {}",
        l.policy_steps, l.est_vel_mps[0], l.est_vel_mps[1], l.est_vel_mps[2], s.requests
    );
    for n in &s.realtime_notes {
        println!("REAL-TIME SETTING REFUSED: {n}");
    }
    println!("events:");
    for e in &s.events {
        println!("  {e}");
    }
    println!(
        "final mode: {}{}",
        mode_name(l.mode),
        TripCause::from_u8(l.trip_cause)
            .map(|c| format!(" (trip {} latched)", c.name()))
            .unwrap_or_default()
    );
}
