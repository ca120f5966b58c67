//! The comparison a user would make: the same policy step in Python (numpy + onnxruntime, one
//! thread: `tools/py_policy_bench.py step`) and in himha, in one run, and the CPU time of a
//! 500 Hz tick stream: himha's loop against the stub plant beside a Python loop against another
//! (`tools/py_policy_bench.py loop`: decode -> observation -> ONNX -> PD -> encode, without
//! himha's supervisor, modes, IPC and snapshots). Skips, saying why, without python3, numpy or
//! onnxruntime (`python3 -m pip install -r tools/requirements.txt`).
//! `HIMHA_BENCH_QUICK=1` for a short check; `HIMHA_BENCH_SECONDS` sets the loops' length (20 s).

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

use himha::config::Config;
use himha::control::timing::KindTiming;
use himha::plant::PlantHandle;

fn python(root: &Path, args: &[&str]) -> Result<Value, String> {
    let out = Command::new("python3")
        .arg(root.join("tools/py_policy_bench.py"))
        .args(args)
        .arg("--json")
        .output()
        .map_err(|e| format!("python3: {e}"))?;
    if !out.status.success() {
        return Err(String::from_utf8_lossy(&out.stderr).into_owned());
    }
    serde_json::from_slice(&out.stdout).map_err(|e| e.to_string())
}

fn us(v: &Value, key: &str) -> f64 {
    v[key].as_f64().unwrap_or(f64::NAN)
}

/// CPU per tick of a tick stream with a policy step every 10th tick, µs.
fn walking_cpu_us(policy_us: f64, other_us: f64) -> f64 {
    (policy_us + 9.0 * other_us) / 10.0
}

fn main() {
    println!(
        "himha vs the same step and loop in Python, on {}",
        common::machine()
    );
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let probe = Command::new("python3")
        .args(["-c", "import numpy, onnxruntime"])
        .output();
    match probe {
        Err(e) => return println!("SKIPPED: python3 is not available ({e})"),
        Ok(o) if !o.status.success() => {
            return println!(
                "SKIPPED: python3 cannot import numpy and onnxruntime ({}); `python3 -m pip install -r tools/requirements.txt`",
                String::from_utf8_lossy(&o.stderr)
                    .lines()
                    .last()
                    .unwrap_or("")
            );
        }
        Ok(_) => {}
    }
    let model = root.join("policies/himha_test.onnx");
    let model_s = model.to_string_lossy().into_owned();
    let n = common::size(20_000, 2000);

    // The step, both sides (the loops' policy-step content: observation, network, targets, PD).
    let py = match python(&root, &["step", "--model", &model_s, "--n", &n.to_string()]) {
        Ok(v) => v,
        Err(e) => return println!("SKIPPED: tools/py_policy_bench.py step failed: {e}"),
    };
    println!(
        "Python {}, numpy {}, onnxruntime {}; clock read pair {:.0} ns (inside every sample)",
        py["python"].as_str().unwrap_or("?"),
        py["numpy"].as_str().unwrap_or("?"),
        py["onnxruntime"].as_str().unwrap_or("?"),
        us(&py, "clock_read_pair_ns"),
    );
    let rust_ns = common::policy_step_samples(&root, &model, n);
    let (r50, r99, _, _) = common::percentiles(rust_ns.clone());
    println!(
        "{}",
        common::row("himha: policy step (obs + ONNX + targets + PD)", rust_ns)
    );
    let p = &py["step"];
    println!(
        "{:<44} p50 {:>8.3} us  p99 {:>8.3} us  max {:>8.3} us  (n = {})",
        "Python: the same step",
        us(p, "p50_us"),
        us(p, "p99_us"),
        us(p, "max_us"),
        p["count"]
    );
    let o = &py["onnxruntime_run"];
    println!(
        "{:<44} p50 {:>8.3} us  p99 {:>8.3} us  max {:>8.3} us  (n = {})",
        "Python: onnxruntime run alone",
        us(o, "p50_us"),
        us(o, "p99_us"),
        us(o, "max_us"),
        o["count"]
    );
    println!(
        "policy step, Python / himha: p50 {:.2}x, p99 {:.2}x",
        us(p, "p50_us") / (r50 / 1e3),
        us(p, "p99_us") / (r99 / 1e3)
    );

    // The tick streams, one after the other on their own stub plants.
    let seconds: f64 = std::env::var("HIMHA_BENCH_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(if common::quick() { 6.0 } else { 20.0 });
    let mut cfg = Config::load(&root.join("config/stub.toml")).unwrap();
    cfg.link.enabled = false;
    cfg.ipc.instance = format!("bench-py-{}", std::process::id());
    cfg.robot.bind = "127.0.0.1:0".parse().unwrap();
    let plant = PlantHandle::spawn(&cfg.plant, "127.0.0.1:0".parse().unwrap()).unwrap();
    let py_loop = python(
        &root,
        &[
            "loop",
            "--robot",
            &plant.addr().to_string(),
            "--seconds",
            &seconds.to_string(),
            "--model",
            &model_s,
        ],
    );
    plant.stop();
    let py_loop = match py_loop {
        Ok(v) => v,
        Err(e) => return println!("SKIPPED the loops: tools/py_policy_bench.py loop failed: {e}"),
    };
    let plant = PlantHandle::spawn(&cfg.plant, "127.0.0.1:0".parse().unwrap()).unwrap();
    cfg.robot.address = plant.addr();
    let summary = common::driven_session(&cfg, seconds);
    plant.stop();

    println!("\n500 Hz tick stream, CPU time of the loop thread per tick (wall in brackets):");
    let show = |name: &str, k: &KindTiming| {
        println!(
            "  himha {name:<14} cpu p50 {:>7.1} us  p99 {:>7.1} us  mean {:>7.1} us  [wall p50 {:.1} p99 {:.1}]  (n = {})",
            k.cpu.p50_us, k.cpu.p99_us, k.cpu.mean_us, k.wall.p50_us, k.wall.p99_us, k.ticks
        );
    };
    let t = &summary.timing;
    show("policy ticks", &t.policy_ticks);
    show("other ticks", &t.other_ticks);
    for kind in ["policy_ticks", "other_ticks"] {
        let (c, w) = (&py_loop[kind]["cpu"], &py_loop[kind]["wall"]);
        println!(
            "  Python {:<13} cpu p50 {:>7.1} us  p99 {:>7.1} us  mean {:>7.1} us  [wall p50 {:.1} p99 {:.1}]  (n = {})",
            kind.replace('_', " "),
            us(c, "p50_us"),
            us(c, "p99_us"),
            us(c, "mean_us"),
            us(w, "p50_us"),
            us(w, "p99_us"),
            c["count"]
        );
    }
    let himha_walk = walking_cpu_us(t.policy_ticks.cpu.mean_us, t.other_ticks.cpu.mean_us);
    let py_walk = walking_cpu_us(
        us(&py_loop["policy_ticks"]["cpu"], "mean_us"),
        us(&py_loop["other_ticks"]["cpu"], "mean_us"),
    );
    let period_us = 1e6 / cfg.control_loop.rate_hz;
    println!(
        "walking (a policy step every 10th tick), mean CPU per tick: himha {himha_walk:.1} us ({:.2} % of a core), Python {py_walk:.1} us ({:.2} % of a core): {:.1}x",
        100.0 * himha_walk / period_us,
        100.0 * py_walk / period_us,
        py_walk / himha_walk
    );
    println!(
        "  Python process CPU over its whole run (interpreter included): {:.2} % of a core; {} ticks, {} late",
        100.0 * us(&py_loop, "process_cpu_share"),
        py_loop["ticks"],
        py_loop["late_ticks"]
    );
    println!(
        "  himha's loop also runs the supervisor, the mode machine and the snapshots; the Python loop does not"
    );
}
