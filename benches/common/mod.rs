//! A small timing harness: times single calls, reports their percentiles (a p99.9 only from
//! 10 000 samples up, else the maximum alone) and the machine the numbers came from.
//! `HIMHA_BENCH_QUICK=1` makes every bench short enough to check that it works.

use std::time::{Duration, Instant};

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use himha::config::Config;
use himha::control::service::{RunSummary, ServiceOptions, run_service};
use himha::control::stats::MIN_COUNT_FOR_P999;
use himha::ipc::service as ipcsvc;
use himha::ipc::types::{CommandMsg, kind};

/// True with `HIMHA_BENCH_QUICK=1`: a run to check the bench works, not to quote.
#[allow(dead_code)]
pub fn quick() -> bool {
    std::env::var("HIMHA_BENCH_QUICK").is_ok_and(|v| v == "1")
}

/// `full` normally, `quick` with `HIMHA_BENCH_QUICK=1`.
#[allow(dead_code)]
pub fn size(full: usize, quick_size: usize) -> usize {
    if quick() { quick_size } else { full }
}

/// The CPU model, cores, memory and kernel, for quoting figures with their machine.
pub fn machine() -> String {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = cpuinfo
        .lines()
        .find_map(|l| l.strip_prefix("model name"))
        .map(|l| l.trim_start_matches([' ', '\t', ':']).to_owned())
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let mem_gib = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|m| {
            m.lines()
                .find_map(|l| l.strip_prefix("MemTotal:"))
                .and_then(|v| v.trim().trim_end_matches(" kB").parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0 / 1024.0);
    let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap_or_default();
    let load = std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default();
    format!(
        "{model}, {cores} cores, {mem_gib:.0} GiB, Linux {}, load average {load}{}",
        kernel.trim(),
        if quick() {
            " (HIMHA_BENCH_QUICK: too short to quote)"
        } else {
            ""
        }
    )
}

/// Percentiles of single samples (ns): p50, p99, p99.9 (None below 10 000 samples), max.
pub fn percentiles(mut ns: Vec<f64>) -> (f64, f64, Option<f64>, f64) {
    ns.sort_by(f64::total_cmp);
    let at = |q: f64| ns[((ns.len() as f64 * q) as usize).min(ns.len() - 1)];
    let p999 = (ns.len() as u64 >= MIN_COUNT_FOR_P999).then(|| at(0.999));
    (at(0.5), at(0.99), p999, *ns.last().unwrap())
}

/// One table-ready line: `name  p50  p99  p99.9 (or -)  max  (n)`, in µs.
pub fn row(name: &str, samples_ns: Vec<f64>) -> String {
    let n = samples_ns.len();
    let (p50, p99, p999, max) = percentiles(samples_ns);
    let p999 = p999.map_or_else(|| "       -".to_owned(), |p| format!("{:>8.3}", p / 1e3));
    format!(
        "{name:<44} p50 {:>8.3} us  p99 {:>8.3} us  p99.9 {p999} us  max {:>8.3} us  (n = {n})",
        p50 / 1e3,
        p99 / 1e3,
        max / 1e3
    )
}

/// What reading the clock around a call costs, ns (p50 of back-to-back `Instant` pairs): it
/// is inside every single-call sample.
#[allow(dead_code)]
pub fn clock_cost_ns() -> f64 {
    let mut ns: Vec<f64> = (0..20_000)
        .map(|_| {
            let t = Instant::now();
            std::hint::black_box(());
            t.elapsed().as_nanos() as f64
        })
        .collect();
    ns.sort_by(f64::total_cmp);
    ns[ns.len() / 2]
}

/// Times `samples` single calls of `f` (after a warm-up); prints one line, returns the samples.
#[allow(dead_code)]
pub fn bench(name: &str, samples: usize, mut f: impl FnMut()) -> Vec<f64> {
    for _ in 0..samples.min(1000) {
        f();
    }
    let ns: Vec<f64> = (0..samples)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_nanos() as f64
        })
        .collect();
    println!("{}", row(name, ns.clone()));
    ns
}

/// `n` hot single-call samples of himha's policy step (observation, ONNX, targets, PD) on
/// `model` with the service's session settings, ns.
#[allow(dead_code)]
pub fn policy_step_samples(root: &std::path::Path, model: &std::path::Path, n: usize) -> Vec<f64> {
    use himha::control::pd::{JointLimits, pd_torques};
    use himha::control::policy_step::PolicyRunner;
    use himha::policy::OnnxPolicy;
    use himha::policy::observation::ObsInput;
    use himha::robot::joints::Sdk;
    use std::hint::black_box;

    let cfg = Config::load(&root.join("config/stub.toml")).unwrap();
    let (engine, contract) = OnnxPolicy::load(model, &cfg).unwrap();
    let (kp, kd) = (contract.kp, contract.kd);
    let mut runner = PolicyRunner::new(engine, contract, &cfg);
    let limits = JointLimits::from_config(&cfg.joints);
    let mut input = ObsInput {
        quaternion_wxyz: [0.99, 0.01, 0.13, 0.0],
        gyroscope_radps: [0.05, -0.1, 0.02],
        q_rad: Sdk(cfg.joints.default_pose_rad.sdk_array()),
        dq_radps: Sdk([0.2; 12]),
    };
    let mut k = 0u32;
    let mut step = || {
        k += 1;
        input.gyroscope_radps[0] = (k % 100) as f32 * 1e-3;
        let out = *runner
            .step(black_box(&input), [0.3, 0.0, 0.1], k.is_multiple_of(2))
            .unwrap();
        black_box(pd_torques(
            &out.q_target,
            &input.q_rad,
            &input.dq_radps,
            kp,
            kd,
            &limits,
        ));
    };
    for _ in 0..1000 {
        step();
    }
    (0..n)
        .map(|_| {
            let t = Instant::now();
            step();
            t.elapsed().as_nanos() as f64
        })
        .collect()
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
        // Each step is asked for until it is accepted (the stand waits for the robot's first
        // state, the walk for the stand-up), within 20 s: a refused step would bench a robot
        // that never walked.
        let until_accepted = |k: u32, args: [f32; 4]| {
            let deadline = Instant::now() + Duration::from_secs(20);
            loop {
                let r = send(k, args);
                if r.accepted != 0 {
                    return;
                }
                assert!(Instant::now() < deadline, "refused for 20 s: {}", r.text());
                std::thread::sleep(Duration::from_millis(50));
            }
        };
        until_accepted(kind::STAND, [0.0; 4]);
        std::thread::sleep(Duration::from_millis(2500));
        until_accepted(kind::WALK, [0.3, 0.0, 0.1, 3600.0]);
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
