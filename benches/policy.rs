//! The policy step (observation + ONNX inference + targets + PD) on the HIM-HA test network and
//! on the trained one: hot (steps back to back), cold (one step every 20 ms, as in the loop,
//! with a few MB of other memory walked between steps to evict the caches), ONNX Runtime's
//! session options one by one, and one non-policy tick (PD only).
//! `HIMHA_BENCH_QUICK=1` for a short check; `HIMHA_BENCH_MODEL=path.onnx` for one model only.

mod common;

use std::hint::black_box;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use himha::config::Config;
use himha::control::pd::{JointLimits, pd_torques};
use himha::control::policy_step::PolicyRunner;
use himha::policy::observation::ObsInput;
use himha::policy::{OnnxPolicy, SessionSettings};
use himha::robot::joints::Sdk;

/// Bytes walked between cold steps: more than this machine's last-level cache.
const EVICT_BYTES: usize = 8 << 20;
const COLD_PERIOD: Duration = Duration::from_millis(20);

struct Step {
    runner: PolicyRunner<OnnxPolicy>,
    input: ObsInput,
    kp: f32,
    kd: f32,
    limits: JointLimits,
    k: u32,
}

impl Step {
    fn new(cfg: &Config, model: &Path, settings: &SessionSettings) -> Step {
        let (engine, contract) = OnnxPolicy::load_with(model, cfg, settings).unwrap();
        let (kp, kd) = (contract.kp, contract.kd);
        let q = Sdk(cfg.joints.default_pose_rad.sdk_array());
        Step {
            runner: PolicyRunner::new(engine, contract, cfg),
            input: ObsInput {
                quaternion_wxyz: [0.99, 0.01, 0.13, 0.0],
                gyroscope_radps: [0.05, -0.1, 0.02],
                q_rad: q,
                dq_radps: Sdk([0.2; 12]),
            },
            kp,
            kd,
            limits: JointLimits::from_config(&cfg.joints),
            k: 0,
        }
    }

    fn run(&mut self) {
        self.k += 1;
        self.input.gyroscope_radps[0] = (self.k % 100) as f32 * 1e-3;
        let out = *self
            .runner
            .step(
                black_box(&self.input),
                [0.3, 0.0, 0.1],
                self.k.is_multiple_of(2),
            )
            .unwrap();
        black_box(pd_torques(
            &out.q_target,
            &self.input.q_rad,
            &self.input.dq_radps,
            self.kp,
            self.kd,
            &self.limits,
        ));
    }
}

/// One step every 20 ms, `evict_bytes` of other memory walked (read and written) after each.
fn cold(name: &str, step: &mut Step, n: usize, evict_bytes: usize) {
    let mut evict = vec![0u8; evict_bytes];
    let mut ns = Vec::with_capacity(n);
    let mut next = Instant::now();
    for i in 0..n + 10 {
        next += COLD_PERIOD;
        let t = Instant::now();
        step.run();
        if i >= 10 {
            ns.push(t.elapsed().as_nanos() as f64);
        }
        for b in evict.iter_mut().step_by(64) {
            *b = b.wrapping_add(1);
        }
        black_box(&evict);
        if let Some(d) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
    }
    println!("{}", common::row(name, ns));
}

fn main() {
    println!("policy runtime on {}", common::machine());
    println!(
        "clock read pair, inside every sample: p50 {:.0} ns",
        common::clock_cost_ns()
    );
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let cfg = Config::load(&root.join("config/stub.toml")).unwrap();
    let models: Vec<PathBuf> = match std::env::var_os("HIMHA_BENCH_MODEL") {
        Some(m) => vec![m.into()],
        None => vec![
            root.join("policies/himha_test.onnx"),
            root.join("policies/himha_aliengo.onnx"),
        ],
    };
    let hot_n = common::size(20_000, 2000);
    let cold_n = common::size(3000, 100);
    for model in &models {
        let name = model.file_name().unwrap().to_string_lossy();
        println!("\n{name}: one policy step (obs + inference + targets + PD)");
        let mut step = Step::new(&cfg, model, &SessionSettings::default());
        common::bench(&format!("hot, back to back [{name}]"), hot_n, || step.run());
        cold(
            &format!("every 20 ms, nothing between [{name}]"),
            &mut step,
            cold_n,
            0,
        );
        cold(
            &format!("cold, every 20 ms, 8 MB walked between [{name}]"),
            &mut step,
            cold_n,
            EVICT_BYTES,
        );

        // Each option against the service's settings, changed one at a time; the runs of
        // all variants are interleaved so a change in the machine's load hits them alike.
        let base = SessionSettings::default();
        let variants = [
            ("service settings (level 3, pattern, arena)", base),
            (
                "graph optimisation off",
                SessionSettings {
                    optimization_level: 0,
                    ..base
                },
            ),
            (
                "graph optimisation basic (level 1)",
                SessionSettings {
                    optimization_level: 1,
                    ..base
                },
            ),
            (
                "memory pattern off",
                SessionSettings {
                    memory_pattern: false,
                    ..base
                },
            ),
            (
                "CPU arena off",
                SessionSettings {
                    cpu_arena: false,
                    ..base
                },
            ),
            (
                "IoBinding (input and outputs bound once)",
                SessionSettings {
                    io_binding: true,
                    ..base
                },
            ),
        ];
        let mut steps: Vec<Step> = variants
            .iter()
            .map(|(_, s)| Step::new(&cfg, model, s))
            .collect();
        // The same input gives the same output under every setting.
        let reference = {
            steps[0].run();
            steps[0].runner.last().actions
        };
        for s in &mut steps[1..] {
            s.run();
            let d = s
                .runner
                .last()
                .actions
                .0
                .iter()
                .zip(reference.0)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(d < 1e-4, "a session setting changed the output by {d}");
        }
        let rounds = 20;
        let per_round = hot_n / rounds;
        let mut samples: Vec<Vec<f64>> = vec![Vec::new(); variants.len()];
        for _ in 0..rounds {
            for (s, out) in steps.iter_mut().zip(&mut samples) {
                for _ in 0..100 {
                    s.run();
                }
                for _ in 0..per_round {
                    let t = Instant::now();
                    s.run();
                    out.push(t.elapsed().as_nanos() as f64);
                }
            }
        }
        println!("session options, hot, interleaved rounds [{name}]:");
        for ((label, _), ns) in variants.iter().zip(samples) {
            println!("  {}", common::row(label, ns));
        }
    }

    let mut step = Step::new(&cfg, &models[0], &SessionSettings::default());
    step.run();
    let target = step.runner.last().q_target;
    let (input, kp, kd, limits) = (step.input, step.kp, step.kd, step.limits);
    println!();
    common::bench("non-policy tick (PD only, clock-bound)", hot_n * 5, || {
        black_box(pd_torques(
            black_box(&target),
            &input.q_rad,
            &input.dq_radps,
            kp,
            kd,
            &limits,
        ));
    });
}
