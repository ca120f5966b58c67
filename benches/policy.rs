//! One policy step (observation + ONNX inference + targets + PD) and one non-policy tick (PD
//! only), on the HIM-HA test network.

mod common;

use std::hint::black_box;
use std::path::PathBuf;

use himha::config::Config;
use himha::control::pd::{JointLimits, pd_torques};
use himha::control::policy_step::PolicyRunner;
use himha::policy::OnnxPolicy;
use himha::policy::observation::ObsInput;
use himha::robot::joints::Sdk;

fn main() {
    println!("policy runtime on {}", common::machine());
    let cfg =
        Config::load(&PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config/stub.toml")).unwrap();
    let (engine, contract) = OnnxPolicy::load(&cfg.resolve(&cfg.policy.model), &cfg).unwrap();
    let (kp, kd) = (contract.kp, contract.kd);
    let mut runner = PolicyRunner::new(engine, contract, &cfg);
    let limits = JointLimits::from_config(&cfg.joints);
    let q = Sdk(cfg.joints.default_pose_rad.sdk_array());
    let mut input = ObsInput {
        quaternion_wxyz: [0.99, 0.01, 0.13, 0.0],
        gyroscope_radps: [0.05, -0.1, 0.02],
        q_rad: q,
        dq_radps: Sdk([0.2; 12]),
    };
    let mut k = 0u32;
    common::bench("policy step (obs + inference + PD)", 20_000, 1, || {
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
    });
    let target = runner.last().q_target;
    common::bench("non-policy tick (PD only)", 5000, 100, || {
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
