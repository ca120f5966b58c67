//! The UAV's pilot flying the quadrotor of the MuJoCo plant in simulated time, from the
//! plant's simulated sensors only (no IPC, no wall clock): the closed loop of `himha uav fly`
//! without its channels, so gains and phases can be checked quickly and deterministically.

use std::path::Path;

use himha::config::PlantConfig;
use himha::ipc::types::detection;
use himha::plant::uav::UavStart;
use himha::plant::uav_judge::{UavJudge, Verdict};
use himha::plant::uav_sensors::{SensorOut, SensorParams, UavSensors};
use himha::plant::{MujocoPlant, Plant, Scene};
use himha::uav::law::LawKind;
use himha::uav::phase::{Abort, Phase};
use himha::uav::pilot::{Pilot, PilotParams, RobotMode, RobotStatus};

const T0_NS: u64 = 1_000_000_000;

struct Run {
    verdict: Verdict,
    judge: UavJudge,
    phases: Vec<(f64, Phase)>,
    aborts: Vec<Abort>,
    seconds: f64,
    /// (t, the UAV's height above the ground), s and m, at 50 Hz.
    heights: Vec<(f64, f64)>,
}

/// Flies for at most `limit_s` of simulated time over the lying robot (a still plate), whose
/// docking status reports `mode`.
fn fly(law: LawKind, start: (f64, f64), seed: u64, limit_s: f64, mode: RobotMode) -> Run {
    fly_with(law, start, seed, limit_s, &|_| (mode, false))
}

/// As [`fly`], the status at simulated time t saying `status(t)`: (mode, held by the operator).
fn fly_with(
    law: LawKind,
    start: (f64, f64),
    seed: u64,
    limit_s: f64,
    status: &dyn Fn(f64) -> (RobotMode, bool),
) -> Run {
    let cfg = PlantConfig {
        gyro_noise_std_radps: 0.0,
        ..PlantConfig::default()
    };
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/aliengo/aliengo.xml");
    let st = UavStart {
        x_m: start.0,
        y_m: start.1,
        ground_z_m: 0.0,
        yaw_rad: 0.4,
    };
    let mut plant = MujocoPlant::with_uav(&cfg, &model, Scene::Flat, Some(st)).unwrap();
    let mut sensors = UavSensors::new(SensorParams::default(), seed);
    let mut pilot = Pilot::new(PilotParams::defaults(law));
    let mut judge = UavJudge::default();
    let mut out = Vec::new();
    let dt = plant.dt_s();
    let steps = (limit_s / dt) as usize;
    let mut phases = Vec::new();
    let mut last_phase = None;
    let mut aborts = Vec::new();
    let mut seconds = limit_s;
    let mut heights = Vec::new();
    for k in 0..steps {
        let t_s = k as f64 * dt;
        let now = T0_NS + (t_s * 1e9) as u64;
        let truth = plant.uav_truth().unwrap();
        out.clear();
        sensors.step(&truth, &mut out);
        for o in &out {
            match o {
                SensorOut::Odometry(m) => pilot.on_odometry(
                    now,
                    m.pos_m,
                    m.quat_wxyz,
                    m.vel_world_mps,
                    m.ang_vel_body_radps,
                ),
                SensorOut::Detection(d) => {
                    let at = T0_NS + (d.capture_s * 1e9) as u64;
                    if d.kind == detection::MARKER {
                        pilot.on_marker(at, d.rel_pos_body_m, d.rel_yaw_rad);
                    } else {
                        pilot.on_robot_detection(at, d.rel_pos_body_m);
                    }
                }
            }
        }
        // himha's side at 50 Hz: the trunk's Imu, its (zero) velocity, a docking status.
        let (mode, held) = status(t_s);
        if k % 20 == 0 {
            heights.push((t_s, truth.pos_m[2]));
            let r = plant.truth().unwrap();
            pilot.on_robot_imu(now, r.quat_wxyz, r.ang_vel_body_radps);
            pilot.on_robot_velocity(now, r.vel_body_mps);
            pilot.on_status(RobotStatus {
                received_ns: now,
                service: true,
                mode,
                docking: mode == RobotMode::Docking,
                held_by_operator: held,
            });
        }
        if k % 4 == 0 {
            let o = pilot.tick(now);
            if let Some(tr) = o.transition
                && tr.abort.is_some()
            {
                aborts.push((t_s, tr.abort, o.error_m));
            }
            plant.set_uav_command(o.motors);
            if last_phase != Some(o.phase) {
                phases.push((t_s, o.phase));
                last_phase = Some(o.phase);
            }
        }
        plant.step();
        judge.add(&plant.uav_truth().unwrap());
        if judge.verdict() != Verdict::Pending {
            seconds = t_s;
            break;
        }
    }
    if !aborts.is_empty() {
        println!("aborts: {aborts:?}");
    }
    Run {
        verdict: judge.verdict(),
        judge,
        phases,
        aborts: aborts.iter().filter_map(|a| a.1).collect(),
        seconds,
        heights,
    }
}

#[test]
fn nftsmc_bf_lands_on_the_still_plate_from_the_side() {
    let r = fly(LawKind::NftsmcBf, (-1.5, 1.0), 1, 40.0, RobotMode::Docking);
    let td = r.judge.touchdown;
    println!(
        "{:?} after {:.1} s, phases {:?}, touchdown {td:?}",
        r.verdict, r.seconds, r.phases
    );
    assert_eq!(r.verdict, Verdict::Landed, "{:?}", r.judge);
    let td = td.unwrap();
    assert!(
        td.offset_m[0].abs() < 0.1 && td.offset_m[1].abs() < 0.1,
        "{td:?}"
    );
    assert!(td.rel_vel_mps[2] > -0.45, "{td:?}");
    let kinds: Vec<Phase> = r.phases.iter().map(|p| p.1).collect();
    assert_eq!(
        kinds,
        [
            Phase::Acquisition,
            Phase::Tracking,
            Phase::Landing,
            Phase::Landed
        ]
    );
}

#[test]
fn every_tracking_law_lands_on_the_still_plate() {
    for law in [LawKind::Pid, LawKind::Smc, LawKind::Nftsmc] {
        let r = fly(law, (1.2, -1.4), 2, 40.0, RobotMode::Docking);
        println!(
            "{law:?}: {:?} after {:.1} s, phases {:?}",
            r.verdict, r.seconds, r.phases
        );
        assert_eq!(r.verdict, Verdict::Landed, "{law:?}: {:?}", r.judge);
    }
}

#[test]
fn no_landing_on_a_robot_whose_operator_holds_it_off() {
    // The robot stands but never grants docking, and its status does not say it is held (a
    // robot that cannot dock, or a himha without `held_by_operator`): the UAV tracks above the
    // calm plate, never descends, and its tracking times out as refused.
    let r = fly(LawKind::NftsmcBf, (-1.5, 1.0), 1, 32.0, RobotMode::Moving);
    println!(
        "{:?} after {:.1} s, phases {:?}",
        r.verdict, r.seconds, r.phases
    );
    assert_ne!(r.verdict, Verdict::Landed, "{:?}", r.judge);
    assert!(r.judge.touchdown.is_none(), "{:?}", r.judge);
    let kinds: Vec<Phase> = r.phases.iter().map(|p| p.1).collect();
    assert!(kinds.contains(&Phase::Tracking), "{kinds:?}");
    assert!(!kinds.contains(&Phase::Landing), "{kinds:?}");
    assert_eq!(
        r.aborts.first(),
        Some(&Abort::DockingRefused),
        "{:?}",
        r.aborts
    );
}

#[test]
fn while_the_operator_holds_the_robot_the_uav_waits_high_and_lands_once_released() {
    // The operator stands the robot for the first 20 s (its status: not docking, held); then
    // walks it and the UAV's request is granted (docking).
    let release_s = 20.0;
    let r = fly_with(LawKind::NftsmcBf, (-1.5, 1.0), 1, 60.0, &|t| {
        if t < release_s {
            (RobotMode::Moving, true)
        } else {
            (RobotMode::Docking, false)
        }
    });
    // Over the plate from 10 s on, held: it waits at the acquisition height (1.5 m above the
    // plate, itself 0.1-0.2 m above the ground), never down at the tracking height (0.8 m).
    let lowest = r
        .heights
        .iter()
        .filter(|(t, _)| (10.0..release_s).contains(t))
        .map(|h| h.1)
        .fold(f64::INFINITY, f64::min);
    println!(
        "{:?} after {:.1} s, phases {:?}, lowest from 10 s while held {lowest:.2} m",
        r.verdict, r.seconds, r.phases
    );
    assert!(
        lowest > 1.5,
        "the UAV came down to {lowest:.2} m while held"
    );
    assert!(
        r.phases
            .iter()
            .all(|&(t, p)| t >= release_s || p == Phase::Acquisition),
        "{:?}",
        r.phases
    );
    assert_eq!(r.verdict, Verdict::Landed, "{:?}", r.judge);
}
