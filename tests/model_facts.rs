//! The one model file (`assets/aliengo/aliengo.xml`, used by the plant and by the trainer)
//! against the robot facts (`aliengo-robot-facts.md`): masses, joint order and ranges, torque
//! limits, kinematics, sensors, keyframes; and the configuration's limits inside the model's.

use mujoco_rs::prelude::{MjModel, MjtObjBase};

use himha::config::Config;

fn model() -> MjModel {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/aliengo/aliengo.xml");
    MjModel::from_xml(&p).unwrap()
}

const LEGS: [&str; 4] = ["FR", "FL", "RR", "RL"];
const PARTS: [&str; 3] = ["hip", "thigh", "calf"];

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

#[test]
fn masses_match_the_facts() {
    let m = model();
    let body = |n: &str| {
        m.name_to_id(MjtObjBase::mjOBJ_BODY, n)
            .unwrap_or_else(|| panic!("{n}"))
    };
    assert!(close(m.body_mass()[body("trunk")], 12.229, 1e-6));
    for leg in LEGS {
        for (part, kg) in PARTS.iter().zip([2.139, 0.771, 0.267]) {
            let b = body(&format!("{leg}_{part}"));
            assert!(close(m.body_mass()[b], kg, 1e-6), "{leg}_{part}");
        }
    }
    let total: f64 = m.body_mass().iter().sum();
    assert!(close(total, 24.937, 1e-3), "total {total} kg");
    assert!(close(m.totalmass(), 24.937, 1e-3));
}

#[test]
fn joints_and_actuators_are_in_sdk_order_with_the_description_limits() {
    let m = model();
    // Unitree description: hip ±1.2217, thigh −2.094..4.189, calf −2.775..−0.646 (rad).
    let ranges = [[-1.2217, 1.2217], [-2.094, 4.189], [-2.775, -0.646]];
    let torque = [35.278, 35.278, 44.4];
    let cfg = Config::default();
    for (l, leg) in LEGS.iter().enumerate() {
        for (k, part) in PARTS.iter().enumerate() {
            let i = l * 3 + k;
            let j = m
                .name_to_id(MjtObjBase::mjOBJ_JOINT, &format!("{leg}_{part}_joint"))
                .unwrap();
            assert_eq!(m.jnt_qposadr()[j] as usize, 7 + i, "{leg}_{part} qpos");
            assert_eq!(m.jnt_dofadr()[j] as usize, 6 + i, "{leg}_{part} qvel");
            let r = m.jnt_range()[j];
            assert!(close(r[0], ranges[k][0], 1e-6) && close(r[1], ranges[k][1], 1e-6));
            // The SDK's soft limits (the supervisor's) lie inside the mechanical range, except
            // the calf's upper one: the SDK says −0.611, the description's stop is −0.646.
            let [lo, hi] = cfg.joints.limits_rad(i);
            let hi_stop = if k == 2 { -0.611 } else { r[1] };
            assert!(lo as f64 >= r[0] - 1e-6, "{leg}_{part}");
            assert!(hi as f64 <= hi_stop + 1e-6, "{leg}_{part}");
            let a = m
                .name_to_id(MjtObjBase::mjOBJ_ACTUATOR, &format!("{leg}_{part}"))
                .unwrap();
            assert_eq!(a, i, "{leg}_{part} actuator");
            let c = m.actuator_ctrlrange()[a];
            assert!(close(c[0], -torque[k], 1e-6) && close(c[1], torque[k], 1e-6));
            assert!(close(
                cfg.joints.torque_limit_nm.for_sdk_index(i) as f64,
                torque[k],
                1e-4
            ));
        }
    }
}

#[test]
fn kinematics_match_the_facts() {
    let m = model();
    let body = |n: &str| m.name_to_id(MjtObjBase::mjOBJ_BODY, n).unwrap();
    for (leg, sx, sy) in [
        ("FR", 1.0, -1.0),
        ("FL", 1.0, 1.0),
        ("RR", -1.0, -1.0),
        ("RL", -1.0, 1.0),
    ] {
        let hip = m.body_pos()[body(&format!("{leg}_hip"))];
        assert!(
            close(hip[0], 0.2407 * sx, 1e-9) && close(hip[1], 0.051 * sy, 1e-9),
            "{leg}"
        );
        let thigh = m.body_pos()[body(&format!("{leg}_thigh"))];
        assert!(close(thigh[1], 0.0868 * sy, 1e-9), "{leg} thigh offset");
        let calf = m.body_pos()[body(&format!("{leg}_calf"))];
        assert!(close(calf[2], -0.25, 1e-9), "{leg} thigh length");
        let foot = m
            .name_to_id(MjtObjBase::mjOBJ_GEOM, &format!("{leg}_foot"))
            .unwrap();
        assert!(
            close(m.geom_pos()[foot][2], -0.25, 1e-9),
            "{leg} calf length"
        );
        assert!(
            close(m.geom_size()[foot][0], 0.0265, 1e-9),
            "{leg} foot radius"
        );
    }
    let trunk = m.name_to_id(MjtObjBase::mjOBJ_GEOM, "trunk").unwrap();
    let s = m.geom_size()[trunk];
    assert!(
        close(s[0] * 2.0, 0.647, 1e-6)
            && close(s[1] * 2.0, 0.15, 1e-6)
            && close(s[2] * 2.0, 0.112, 1e-6)
    );
}

#[test]
fn sensors_keyframes_and_the_terrain_class_are_there() {
    let m = model();
    for s in [
        "imu_quat", "imu_gyro", "imu_acc", "FR_touch", "FL_touch", "RR_touch", "RL_touch",
    ] {
        assert!(m.name_to_id(MjtObjBase::mjOBJ_SENSOR, s).is_some(), "{s}");
    }
    for k in ["home", "lying"] {
        assert!(m.name_to_id(MjtObjBase::mjOBJ_KEY, k).is_some(), "{k}");
    }
    let floor = m.name_to_id(MjtObjBase::mjOBJ_GEOM, "floor").unwrap();
    assert_eq!(m.geom_priority()[floor], 1);
    assert!(close(m.opt().timestep, 0.001, 1e-12));
}
