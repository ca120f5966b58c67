//! A small timing harness: runs a closure in batches, reports per-call percentiles and the
//! machine the numbers came from.

use std::time::{Duration, Instant};

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use himha::config::Config;
use himha::control::service::{RunSummary, ServiceOptions, run_service};
use himha::ipc::service as ipcsvc;
use himha::ipc::types::{CommandMsg, kind};

/// The CPU model and core count, for quoting figures with their machine.
pub fn machine() -> String {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = cpuinfo
        .lines()
        .find_map(|l| l.strip_prefix("model name"))
        .map(|l| l.trim_start_matches([' ', '\t', ':']).to_owned())
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{model}, {cores} cores")
}

/// Percentiles of a set of durations (ns).
pub fn percentiles(mut ns: Vec<f64>) -> (f64, f64, f64, f64) {
    ns.sort_by(f64::total_cmp);
    let at = |q: f64| ns[((ns.len() as f64 * q) as usize).min(ns.len() - 1)];
    (at(0.5), at(0.99), at(0.999), *ns.last().unwrap())
}

/// Times `f` in `samples` batches of `batch` calls; prints ns per call.
#[allow(dead_code)]
pub fn bench(name: &str, samples: usize, batch: usize, mut f: impl FnMut()) {
    for _ in 0..batch * 10 {
        f();
    }
    let mut per_call = Vec::with_capacity(samples);
    for _ in 0..samples {
        let t = Instant::now();
        for _ in 0..batch {
            f();
        }
        per_call.push(t.elapsed().as_nanos() as f64 / batch as f64);
    }
    let (p50, p99, p999, max) = percentiles(per_call);
    println!(
        "{name:<40} p50 {:>9.3} us  p99 {:>9.3} us  p99.9 {:>9.3} us  max {:>9.3} us  ({samples} x {batch} calls)",
        p50 / 1e3,
        p99 / 1e3,
        p999 / 1e3,
        max / 1e3
    );
}

/// Stand, walk, then dock with the lease refreshed, like the UAV would.
#[allow(dead_code)]
pub fn drive(instance: String, seconds: f64) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let start = Instant::now();
        let node = ipcsvc::node(&instance, "bench_driver").unwrap();
        let client = loop {
            match ipcsvc::command_client(&node, &instance) {
                Ok(c) => break c,
                Err(_) if start.elapsed() < Duration::from_secs(10) => {
                    std::thread::sleep(Duration::from_millis(20))
                }
                Err(e) => panic!("{e}"),
            }
        };
        let send = |k: u32, args: [f32; 4]| {
            let msg = CommandMsg {
                kind: k,
                source: 0,
                args,
            };
            ipcsvc::call(&client, &instance, msg, Duration::from_secs(1)).unwrap()
        };
        std::thread::sleep(Duration::from_millis(300));
        send(kind::STAND, [0.0; 4]);
        std::thread::sleep(Duration::from_millis(2500));
        send(kind::WALK, [0.3, 0.0, 0.1, 3600.0]);
        let t_dock = start.elapsed().as_secs_f64() + (seconds - 3.0) / 2.0;
        while start.elapsed().as_secs_f64() < seconds - 0.5 {
            if start.elapsed().as_secs_f64() > t_dock {
                send(kind::DOCK_ON, [2.0, 0.0, 0.0, 0.0]);
            }
            std::thread::sleep(Duration::from_millis(300));
        }
    })
}

/// Runs the service for `seconds` while [`drive`] stands, walks and docks it.
#[allow(dead_code)]
pub fn driven_session(cfg: &Config, seconds: f64) -> RunSummary {
    let driver = drive(cfg.ipc.instance.clone(), seconds);
    let summary = run_service(
        cfg,
        ServiceOptions {
            instance: cfg.ipc.instance.clone(),
            duration: Some(Duration::from_secs_f64(seconds)),
            stop: Arc::new(AtomicBool::new(false)),
        },
    )
    .unwrap();
    driver.join().unwrap();
    summary
}
