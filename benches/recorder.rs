//! What the flight recorder costs the loop: the same scripted service run (stub plant on
//! loopback, stand, walk, dock, HIM-HA test network) without and with a recorder subscribed
//! and writing MCAP, alternating (A B A B ...) so a change in the machine's load falls on both
//! alike; tick compute time, loop thread CPU time and period jitter of each condition over all
//! its runs. `HIMHA_BENCH_SECONDS` sets the length of each run (default 10 s),
//! `HIMHA_BENCH_PAIRS` the number of A B pairs (default 4); `HIMHA_BENCH_QUICK=1`: 2 x 4 s.

mod common;

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use himha::config::Config;
use himha::control::service::RunSummary;
use himha::control::stats::Histogram;
use himha::plant::PlantHandle;
use himha::record::{RecordOptions, RecordReport, RecorderSettings};

/// CPU time this process has used so far (all threads), s.
fn process_cpu_s() -> f64 {
    // SAFETY: getrusage fills the struct it is given.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) };
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    tv(u.ru_utime) + tv(u.ru_stime)
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default()
}

fn run(seconds: f64, with_recorder: bool) -> (RunSummary, Option<(RecordReport, u64)>) {
    let mut cfg =
        Config::load(&PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config/stub.toml")).unwrap();
    cfg.link.enabled = false;
    cfg.ipc.instance = format!("bench-rec-{}-{}", std::process::id(), with_recorder as u8);
    cfg.robot.bind = "127.0.0.1:0".parse().unwrap();
    let plant = PlantHandle::spawn(&cfg.plant, "127.0.0.1:0".parse().unwrap()).unwrap();
    cfg.robot.address = plant.addr();
    let dir = tempfile::tempdir().unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let recorder = with_recorder.then(|| {
        let mut settings = RecorderSettings::from_config(&cfg);
        settings.dir = dir.path().to_owned();
        let opts = RecordOptions {
            wait_for_service: Some(Duration::from_secs(30)),
            exit_when_idle: None,
            duration: None,
            stop: Arc::clone(&stop),
            honour_signals: false,
        };
        std::thread::spawn(move || himha::record::record(&settings, &opts))
    });
    let summary = common::driven_session(&cfg, seconds);
    stop.store(true, Ordering::Relaxed);
    let rec = recorder.map(|h| {
        let report = h.join().unwrap().unwrap();
        let bytes = report.files.iter().map(|f| f.bytes).sum();
        (report, bytes)
    });
    plant.stop();
    assert_eq!(
        summary.last.trip_cause, 0,
        "the run tripped: {:?}",
        summary.events
    );
    (summary, rec)
}

/// One condition's figures over all its runs.
#[derive(Default)]
struct Condition {
    /// Every tick of every run of the condition.
    compute: Histogram,
    jitter: Histogram,
    runs: Vec<String>,
}

fn env_or(name: &str, default: f64) -> f64 {
    std::env::var(name)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

fn main() {
    let quick = common::quick();
    let seconds = env_or("HIMHA_BENCH_SECONDS", if quick { 4.0 } else { 10.0 });
    let pairs = env_or("HIMHA_BENCH_PAIRS", if quick { 1.0 } else { 4.0 }) as usize;
    println!(
        "recorder cost to the loop: {pairs} x (without, with) x {seconds} s at 500 Hz, alternating, on {}",
        common::machine()
    );
    let mut conditions = [Condition::default(), Condition::default()];
    for pair in 0..pairs {
        for with in [false, true] {
            let load = loadavg();
            let cpu0 = process_cpu_s();
            let (s, rec) = run(seconds, with);
            let cpu_s = process_cpu_s() - cpu0;
            let c = &s.counters;
            let cond = &mut conditions[with as usize];
            let t = &s.timing;
            let cpu_us = (t.policy_ticks.cpu.mean_us * t.policy_ticks.ticks as f64
                + t.other_ticks.cpu.mean_us * t.other_ticks.ticks as f64)
                / c.ticks.max(1) as f64;
            let mut line = format!(
                "  run {}: {} ticks, {} late, {} overruns; compute p50 {:.1} p99 {:.1} us; loop CPU mean {cpu_us:.1} us a tick; process CPU {:.1} % of a core; load before {load}",
                pair + 1,
                c.ticks,
                c.late_ticks,
                c.overruns,
                s.compute.p50_us,
                s.compute.p99_us,
                100.0 * cpu_s / seconds
            );
            if let Some((r, bytes)) = rec {
                line += &format!(
                    "; recorded {} ticks, {} dropped in {} gaps, {:.2} MB/s",
                    r.ticks_recorded,
                    r.ticks_dropped,
                    r.gaps,
                    bytes as f64 / 1e6 / seconds
                );
            }
            cond.compute.merge(&s.compute_histogram);
            cond.jitter.merge(&s.jitter_histogram);
            cond.runs.push(line);
        }
    }
    for (with, cond) in conditions.iter().enumerate() {
        println!(
            "{}:",
            if with == 1 {
                "with a recorder (lz4 MCAP, niced)"
            } else {
                "without a recorder"
            }
        );
        for r in &cond.runs {
            println!("{r}");
        }
        println!(
            "  {:<22} {}",
            "tick compute, all runs",
            cond.compute.percentiles()
        );
        println!(
            "  {:<22} {}",
            "|period - nominal|",
            cond.jitter.percentiles()
        );
    }
}
