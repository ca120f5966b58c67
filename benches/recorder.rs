//! What the flight recorder costs the loop: the same scripted service run (stub plant on
//! loopback, stand, walk, dock, HIM-HA test network) without and then with a recorder
//! subscribed and writing MCAP, comparing tick compute time (`LocoState.compute_ns`) and period
//! jitter. `HIMHA_BENCH_SECONDS` sets the length of each run (default 20 s).

mod common;

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use himha::config::Config;
use himha::control::service::RunSummary;
use himha::control::stats::Percentiles;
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

fn line(name: &str, p: &Percentiles) {
    println!("  {name:<22} {p}");
}

fn main() {
    let seconds: f64 = std::env::var("HIMHA_BENCH_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20.0);
    println!(
        "recorder cost to the loop: 2 x {seconds} s at 500 Hz on {}",
        common::machine()
    );
    for with in [false, true] {
        let load = loadavg();
        let cpu0 = process_cpu_s();
        let (s, rec) = run(seconds, with);
        let cpu_s = process_cpu_s() - cpu0;
        let c = &s.counters;
        println!(
            "{}: {} ticks, {} late, {} overruns, {} policy steps; process CPU {:.2} s ({:.1} % of a core); load average before {load}",
            if with {
                "with a recorder (lz4 MCAP, niced)"
            } else {
                "without a recorder"
            },
            c.ticks,
            c.late_ticks,
            c.overruns,
            s.last.policy_steps,
            cpu_s,
            100.0 * cpu_s / seconds
        );
        line("tick compute", &s.compute);
        line("|period - nominal|", &s.jitter);
        if let Some((r, bytes)) = rec {
            println!(
                "  recorder: {} ticks recorded, {} dropped in {} gaps, {:.1} MB written ({:.2} MB/s)",
                r.ticks_recorded,
                r.ticks_dropped,
                r.gaps,
                bytes as f64 / 1e6,
                bytes as f64 / 1e6 / seconds
            );
        }
    }
}
