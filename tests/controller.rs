//! The mode machine tick by tick, on synthetic states and the real test network: allowed and
//! refused edges with their reasons, the 50 Hz policy cadence, sitting down, latching.
#![allow(clippy::needless_range_loop)] // joint loops index several arrays at once

use std::path::PathBuf;

use himha::config::{Config, PdMode};
use std::cell::Cell;

use himha::control::controller::{
    BadFrame, ClearRefusal, REQUEST_MAX_AGE_NS, Refusal, TickInput, Watch,
};
use himha::control::{Controller, Envelope, Mode, Reply, Request, Source, TripCause};
use himha::ipc::types::LocoState;
use himha::policy::OnnxPolicy;
use himha::robot::udp::Implausible;
use himha::robot::wire::{LowState, MODE_SERVO};

fn config() -> Config {
    Config {
        base_dir: PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config"),
        ..Config::default()
    }
}

fn controller_with(cfg: &Config) -> Controller<OnnxPolicy> {
    let (engine, contract) = OnnxPolicy::load(&cfg.resolve(&cfg.policy.model), cfg).unwrap();
    Controller::new(cfg, engine, contract)
}

fn controller() -> Controller<OnnxPolicy> {
    controller_with(&config())
}

fn standing() -> LowState {
    let mut st = LowState::default();
    st.imu.quaternion_wxyz = [1.0, 0.0, 0.0, 0.0];
    for (i, m) in st.motors[..12].iter_mut().enumerate() {
        m.q_rad = [0.0, 0.8, -1.5][i % 3];
    }
    st
}

/// The tick period of the tests' clock, ns (500 Hz).
const PERIOD_NS: u64 = 2_000_000;

thread_local! {
    /// The tests' monotonic clock: [`ticks`] advances it a period per tick.
    static NOW_NS: Cell<u64> = const { Cell::new(1_000_000_000) };
}

fn now_ns() -> u64 {
    NOW_NS.with(|n| n.get())
}

fn advance(ns: u64) {
    NOW_NS.with(|n| n.set(n.get() + ns));
}

fn input_of(st: Option<&LowState>) -> TickInput<'_> {
    TickInput {
        state: st,
        state_age_s: 0.0,
        now_ns: now_ns(),
        watch: Watch {
            tick_gap_s: PERIOD_NS as f32 * 1e-9,
            fresh: true,
            ..Watch::default()
        },
        bad_frame: None,
    }
}

fn input(st: &LowState) -> TickInput<'_> {
    input_of(Some(st))
}

fn ticks(c: &mut Controller<OnnxPolicy>, st: &LowState, n: usize) -> Vec<bool> {
    (0..n)
        .map(|_| {
            let before = c.policy().last().steps;
            c.tick(&input(st));
            advance(PERIOD_NS);
            c.policy().last().steps > before
        })
        .collect()
}

fn refused(c: &mut Controller<OnnxPolicy>, st: Option<&LowState>, r: Request) -> Refusal {
    let reply = c.request(r, &input_of(st));
    reply
        .refused
        .unwrap_or_else(|| panic!("{r:?} accepted in {}", reply.mode))
}

fn accepted(c: &mut Controller<OnnxPolicy>, st: &LowState, r: Request) {
    let reply = c.request(r, &input(st));
    assert!(reply.refused.is_none(), "{reply}");
}

const WALK: Request = Request::Walk {
    vx_mps: 0.5,
    vy_mps: 0.0,
    wz_radps: 0.0,
    hold_s: 60.0,
};

#[test]
fn edges_outside_the_machine_are_refused_with_a_reason() {
    let mut c = controller();
    let st = standing();
    assert_eq!(refused(&mut c, None, Request::Stand), Refusal::NoState);
    assert_eq!(
        refused(&mut c, Some(&st), WALK),
        Refusal::NotFrom(Mode::Passive)
    );
    assert_eq!(
        refused(&mut c, Some(&st), Request::DockOn { lease_s: 1.0 }),
        Refusal::NotFrom(Mode::Passive)
    );
    assert_eq!(
        refused(&mut c, Some(&st), Request::Sit),
        Refusal::NotFrom(Mode::Passive)
    );
    accepted(&mut c, &st, Request::Stand);
    ticks(&mut c, &st, 10);
    assert_eq!(refused(&mut c, Some(&st), WALK), Refusal::StandNotDone);
    let text = c.request(WALK, &input(&st)).to_string();
    assert_eq!(
        text,
        "walk refused: stand-up has not reached the default pose yet (mode StandUp)"
    );
}

#[test]
fn the_policy_keeps_its_50_hz_cadence_across_docking_toggles() {
    let mut c = controller();
    let st = standing();
    accepted(&mut c, &st, Request::Stand);
    ticks(&mut c, &st, 1001);
    accepted(&mut c, &st, WALK);
    assert_eq!(c.mode(), Mode::Locomotion);
    let mut ran = ticks(&mut c, &st, 23);
    accepted(&mut c, &st, Request::DockOn { lease_s: 5.0 });
    assert_eq!(c.mode(), Mode::Docking);
    assert_eq!(
        c.policy().obs_history()[45],
        0.0,
        "D enters with the next policy step"
    );
    ran.extend(ticks(&mut c, &st, 14));
    assert_eq!(c.policy().obs_history()[45], 1.0);
    accepted(&mut c, &st, Request::DockOff);
    ran.extend(ticks(&mut c, &st, 13));
    assert_eq!(c.policy().obs_history()[45], 0.0);
    let at: Vec<usize> = ran
        .iter()
        .enumerate()
        .filter(|(_, r)| **r)
        .map(|(i, _)| i)
        .collect();
    assert_eq!(at, vec![0, 10, 20, 30, 40]);
}

#[test]
fn docking_limits_the_command_and_sitting_ends_in_damping_without_a_trip() {
    let mut c = controller();
    let st = standing();
    accepted(&mut c, &st, Request::Stand);
    ticks(&mut c, &st, 1001);
    accepted(&mut c, &st, WALK);
    ticks(&mut c, &st, 10);
    accepted(&mut c, &st, Request::DockOn { lease_s: 5.0 });
    ticks(&mut c, &st, 11);
    // vx 0.5 commanded, docking limit 0.3: the observation carries 0.3 x 2.0.
    assert!((c.policy().obs_history()[0] - 0.6).abs() < 1e-6);
    accepted(&mut c, &st, Request::Sit);
    assert_eq!(c.mode(), Mode::SitDown);
    ticks(&mut c, &st, 1001);
    assert_eq!(c.mode(), Mode::Damping);
    assert!(c.supervisor().latched().is_none());
    accepted(&mut c, &st, Request::Stand);
}

#[test]
fn the_software_estop_latches_until_cleared() {
    let mut c = controller();
    let st = standing();
    accepted(&mut c, &st, Request::Stand);
    accepted(&mut c, &st, Request::Damp);
    assert_eq!(c.mode(), Mode::Damping);
    let frame = c.tick(&input(&st));
    assert!(frame.is_damping());
    assert_eq!(
        refused(&mut c, Some(&st), Request::Stand),
        Refusal::Latched(TripCause::CliEstop)
    );
    accepted(&mut c, &st, Request::Clear);
    assert_eq!(c.mode(), Mode::Damping, "clear does not move the robot");
    accepted(&mut c, &st, Request::Stand);
    assert_eq!(c.mode(), Mode::StandUp);
}

#[test]
fn passive_sends_zero_torque_and_no_gains() {
    let mut c = controller();
    let st = standing();
    for _ in 0..20 {
        let f = c.tick(&input(&st));
        assert!(
            f.frame()
                .motors
                .iter()
                .all(|m| m.kp == 0.0 && m.kd == 0.0 && m.tau_nm == 0.0)
        );
    }
}

#[test]
fn a_stopping_service_damps_and_refuses_to_move_again() {
    let mut c = controller();
    let st = standing();
    accepted(&mut c, &st, Request::Stand);
    ticks(&mut c, &st, 5);
    c.shutdown();
    assert!(c.tick(&input(&st)).is_damping());
    assert_eq!(c.mode(), Mode::Damping);
    assert!(c.supervisor().latched().is_none(), "stopping is not a trip");
    assert_eq!(
        refused(&mut c, Some(&st), Request::Stand),
        Refusal::ShuttingDown
    );
}

/// The velocity command the controller is applying now, as a snapshot shows it.
fn command(c: &Controller<OnnxPolicy>, st: &LowState) -> [f32; 3] {
    let mut snap = LocoState::default();
    c.snapshot(&input(st), &mut snap);
    snap.command
}

/// Passive -> StandUp, ramp done.
fn stood(c: &mut Controller<OnnxPolicy>, st: &LowState) {
    accepted(c, st, Request::Stand);
    ticks(c, st, 1001);
    assert!(c.request(Request::Status, &input(st)).refused.is_none());
}

const DOCK: Request = Request::DockOn { lease_s: 30.0 };

#[test]
fn a_stopped_robot_stays_stopped_when_docking_is_asked_for() {
    // stand, walk 0.5 m/s for 60 s, stand: the robot stops; a UAV asks to dock.
    let mut c = controller();
    let st = standing();
    stood(&mut c, &st);
    accepted(&mut c, &st, WALK);
    ticks(&mut c, &st, 20);
    assert_eq!(command(&c, &st), [0.5, 0.0, 0.0], "walking");
    accepted(&mut c, &st, Request::Stand);
    ticks(&mut c, &st, 300);
    accepted(&mut c, &st, DOCK);
    ticks(&mut c, &st, 20);
    assert_eq!(c.mode(), Mode::Docking);
    assert_eq!(command(&c, &st), [0.0; 3], "docking from a still stand");

    // The same after damp, clear, stand; and after sitting down.
    accepted(&mut c, &st, Request::DockOff);
    accepted(&mut c, &st, WALK);
    ticks(&mut c, &st, 20);
    accepted(&mut c, &st, Request::Damp);
    ticks(&mut c, &st, 5);
    accepted(&mut c, &st, Request::Clear);
    stood(&mut c, &st);
    accepted(&mut c, &st, DOCK);
    ticks(&mut c, &st, 20);
    assert_eq!(command(&c, &st), [0.0; 3], "after damp, clear, stand");

    accepted(&mut c, &st, Request::DockOff);
    accepted(&mut c, &st, WALK);
    ticks(&mut c, &st, 20);
    accepted(&mut c, &st, Request::Sit);
    ticks(&mut c, &st, 1001);
    assert_eq!(c.mode(), Mode::Damping);
    stood(&mut c, &st);
    accepted(&mut c, &st, DOCK);
    ticks(&mut c, &st, 20);
    assert_eq!(command(&c, &st), [0.0; 3], "after sit, stand");

    // A new walk moves it again.
    accepted(&mut c, &st, WALK);
    ticks(&mut c, &st, 2);
    assert_eq!(
        command(&c, &st),
        [0.3, 0.0, 0.0],
        "walk, at the docking limit"
    );
}

#[test]
fn a_trip_ends_the_velocity_command() {
    let mut c = controller();
    let st = standing();
    stood(&mut c, &st);
    accepted(&mut c, &st, WALK);
    ticks(&mut c, &st, 20);
    let mut tilted = st;
    let h = std::f32::consts::FRAC_1_SQRT_2;
    tilted.imu.quaternion_wxyz = [h, h, 0.0, 0.0];
    ticks(&mut c, &tilted, 1);
    assert_eq!(c.supervisor().latched().unwrap().cause, TripCause::Fall);
    accepted(&mut c, &st, Request::Clear);
    stood(&mut c, &st);
    accepted(&mut c, &st, DOCK);
    ticks(&mut c, &st, 20);
    assert_eq!(command(&c, &st), [0.0; 3]);
}

#[test]
fn a_velocity_command_lapses_after_the_configured_timeout_unless_renewed() {
    let mut cfg = config();
    cfg.command.timeout_s = 0.5;
    let mut c = controller_with(&cfg);
    let st = standing();
    stood(&mut c, &st);
    // `--for 60` asks for more than the cap: it holds 0.5 s (250 ticks).
    accepted(&mut c, &st, WALK);
    ticks(&mut c, &st, 250);
    assert_eq!(command(&c, &st), [0.5, 0.0, 0.0], "in force for 250 ticks");
    ticks(&mut c, &st, 1);
    assert_eq!(command(&c, &st), [0.0; 3], "lapsed on the 251st");
    assert_eq!(c.mode(), Mode::Locomotion);
    // A lapsed command cannot be renewed; a renewal never starts walking.
    let renew = |hold_s| Request::Renew {
        vx_mps: 0.5,
        vy_mps: 0.0,
        wz_radps: 0.0,
        hold_s,
    };
    assert_eq!(refused(&mut c, Some(&st), renew(1.0)), Refusal::NoCommand);
    // Less than the cap is honoured; renewals keep it going.
    accepted(
        &mut c,
        &st,
        Request::Walk {
            vx_mps: 0.5,
            vy_mps: 0.0,
            wz_radps: 0.0,
            hold_s: 0.1,
        },
    );
    ticks(&mut c, &st, 51);
    assert_eq!(command(&c, &st), [0.0; 3], "--for 0.1 holds 50 ticks");
    accepted(&mut c, &st, WALK);
    for _ in 0..10 {
        ticks(&mut c, &st, 200);
        accepted(&mut c, &st, renew(10.0));
    }
    ticks(&mut c, &st, 200);
    assert_eq!(command(&c, &st), [0.5, 0.0, 0.0], "renewed for 4.2 s");
    // A newer command is not renewed by the older one's sender.
    accepted(
        &mut c,
        &st,
        Request::Walk {
            vx_mps: 0.2,
            vy_mps: 0.0,
            wz_radps: 0.0,
            hold_s: 10.0,
        },
    );
    assert_eq!(refused(&mut c, Some(&st), renew(10.0)), Refusal::NoCommand);
    // Stand ends it: its renewal is refused and the robot stays in StandUp.
    accepted(&mut c, &st, Request::Stand);
    assert_eq!(
        refused(
            &mut c,
            Some(&st),
            Request::Renew {
                vx_mps: 0.2,
                vy_mps: 0.0,
                wz_radps: 0.0,
                hold_s: 10.0
            }
        ),
        Refusal::NoCommand
    );
    assert_eq!(c.mode(), Mode::StandUp);
}

fn with_q(st: &LowState, sdk: usize, q: f32) -> LowState {
    let mut s = *st;
    s.motors[sdk].q_rad = q;
    s
}

fn walking() -> (Controller<OnnxPolicy>, LowState) {
    let mut c = controller();
    let st = standing();
    stood(&mut c, &st);
    accepted(&mut c, &st, WALK);
    ticks(&mut c, &st, 5);
    (c, st)
}

#[test]
fn joints_trip_before_their_mechanical_stop_and_not_before_the_rule_says() {
    // (SDK joint, last position that must not trip, first that must), Locomotion.
    // Calf upper: the stop is -0.646, the trip 0.05 before it (-0.696), well before the SDK's
    // -0.611 + 0.05. Calf lower: 0.05 inside the stop at -2.775. Thigh and hip: the SDK
    // range + 0.05 (their stops are further out). FR hip is mirrored.
    for (joint, fine, trips) in [
        (2, -0.70, -0.69),
        (5, -2.72, -2.73),
        (1, -0.57, -0.58),
        (4, 3.97, 3.98),
        (3, -0.92, -0.93),
        (3, 1.09, 1.10),
        (0, 0.92, 0.93),
        (0, -1.09, -1.10),
    ] {
        let (mut c, st) = walking();
        ticks(&mut c, &with_q(&st, joint, fine), 3);
        assert!(
            c.supervisor().latched().is_none(),
            "joint {joint} at {fine}"
        );
        ticks(&mut c, &with_q(&st, joint, trips), 1);
        let t = c.supervisor().latched();
        assert!(
            t.is_some_and(|t| t.cause == TripCause::JointLimit && t.joint as usize == joint),
            "joint {joint} at {trips}: {t:?}"
        );
        assert_eq!(c.mode(), Mode::Damping);
    }
}

/// Lying on the ground, legs folded: calves at their stop, thighs high, hips abducted.
fn lying() -> LowState {
    let mut st = LowState::default();
    for (i, m) in st.motors[..12].iter_mut().enumerate() {
        let hip = if i / 3 % 2 == 0 { -0.5 } else { 0.5 };
        m.q_rad = [hip, 1.45, -2.77][i % 3];
    }
    st
}

fn toward(from: &LowState, to: &LowState, s: f32) -> LowState {
    let mut st = *from;
    for i in 0..12 {
        st.motors[i].q_rad = from.motors[i].q_rad + (to.motors[i].q_rad - from.motors[i].q_rad) * s;
    }
    st
}

#[test]
fn standing_up_from_lying_folded_is_allowed_but_not_folding_further() {
    let mut c = controller();
    let down = lying();
    let up = standing();
    // -2.77 is beyond the walking trip window (-2.725): clear and stand accept it.
    accepted(&mut c, &down, Request::Damp);
    accepted(&mut c, &down, Request::Clear);
    accepted(&mut c, &down, Request::Stand);
    for k in 0..=100 {
        ticks(&mut c, &toward(&down, &up, k as f32 / 100.0), 10);
        assert!(c.supervisor().latched().is_none(), "step {k}");
    }
    // Stood up; sit lays it down again (the sit pose lies inside the window).
    accepted(&mut c, &up, Request::Sit);
    ticks(&mut c, &up, 1001);
    assert_eq!(c.mode(), Mode::Damping);
    assert!(c.supervisor().latched().is_none());

    // Starting folded and folding further trips.
    let mut c = controller();
    accepted(&mut c, &down, Request::Stand);
    ticks(&mut c, &down, 10);
    ticks(&mut c, &with_q(&down, 8, -2.83), 1);
    let t = c.supervisor().latched().expect("tripped");
    assert_eq!((t.cause, t.joint), (TripCause::JointLimit, 8));
    // A knee may sag onto its stop under load part-way up (and when sitting), not past it;
    // walking, the same knee trips well before the stop.
    let mut c = controller();
    accepted(&mut c, &down, Request::Stand);
    let half = toward(&down, &up, 0.5);
    ticks(&mut c, &half, 10);
    ticks(&mut c, &with_q(&half, 2, -2.80), 10);
    assert!(c.supervisor().latched().is_none());
    ticks(&mut c, &with_q(&half, 2, -2.83), 1);
    assert_eq!(
        c.supervisor().latched().map(|t| t.cause),
        Some(TripCause::JointLimit)
    );
    // Beyond a mechanical stop is a fault: never cleared.
    let mut c = controller();
    accepted(&mut c, &down, Request::Damp);
    let beyond = with_q(&down, 2, -2.9);
    assert!(matches!(
        refused(&mut c, Some(&beyond), Request::Clear),
        Refusal::CauseRemains(ClearRefusal::JointOutside { joint: 2, .. })
    ));
}

#[test]
fn sitting_down_starts_from_the_target_being_held() {
    let mut c = controller();
    let st = standing();
    stood(&mut c, &st);
    // The legs sag under load: measured 0.2 rad below the target the motors hold.
    let mut sagging = st;
    for i in 0..12 {
        sagging.motors[i].q_rad -= 0.2;
    }
    let held = c.tick(&input(&sagging));
    accepted(&mut c, &sagging, Request::Sit);
    let first = c.tick(&input(&sagging));
    for i in 0..12 {
        let (a, b) = (held.frame().motors[i].q_rad, first.frame().motors[i].q_rad);
        assert!(
            (a - b).abs() < 1e-3,
            "joint {i}: held {a}, sit starts at {b}"
        );
    }
}

#[test]
fn the_stand_carries_the_weight_blended_in_over_the_stand_up_and_out_over_the_sit() {
    let calf_ff = |f: &himha::control::SafeCmd| [2, 5, 8, 11].map(|i| f.frame().motors[i].tau_nm);
    let mut c = controller();
    let st = standing();
    accepted(&mut c, &st, Request::Stand);
    // From lying the feet carry nothing yet: the feed-forward starts at zero ...
    let first = c.tick(&input(&st));
    assert!(
        calf_ff(&first).iter().all(|t| t.abs() < 0.01),
        "{:?}",
        calf_ff(&first)
    );
    // ... and carries the whole weight once up: about 60 N a foot, 10 N·m a calf.
    let mut last = first;
    for _ in 0..1000 {
        last = c.tick(&input(&st));
    }
    assert!(
        calf_ff(&last).iter().all(|t| (5.0..15.0).contains(t)),
        "{:?}",
        calf_ff(&last)
    );
    // Sitting down hands the weight back to the ground smoothly, ending in Damping.
    accepted(&mut c, &st, Request::Sit);
    let sit = c.tick(&input(&st));
    for k in 0..4 {
        assert!((calf_ff(&sit)[k] - calf_ff(&last)[k]).abs() < 0.1);
    }
    let mut frames = Vec::new();
    while c.mode() == Mode::SitDown {
        frames.push(c.tick(&input(&st)));
    }
    let steps = frames
        .windows(2)
        .map(|w| (calf_ff(&w[1])[0] - calf_ff(&w[0])[0]).abs());
    assert!(
        steps.fold(0.0, f32::max) < 0.05,
        "no jump in the feed-forward"
    );
    assert!(calf_ff(&frames[frames.len() - 2])[0].abs() < 0.01);

    // Off (a robot on a test stand): no feed-forward at all.
    let mut cfg = config();
    cfg.modes.stand_feedforward = false;
    let mut c = controller_with(&cfg);
    stood(&mut c, &st);
    assert!(calf_ff(&c.tick(&input(&st))).iter().all(|t| *t == 0.0));
}

#[test]
fn motor_side_targets_never_ask_for_more_than_the_torque_limit() {
    let mut cfg = config();
    cfg.policy.pd = PdMode::Motor;
    let tau_max = cfg.joints.torque_limit_nm.sdk_array();
    let check = |f: &himha::control::SafeCmd, st: &LowState, what: &str| {
        for i in 0..12 {
            let m = &f.frame().motors[i];
            assert_eq!(m.mode, MODE_SERVO);
            let asked = (m.tau_nm + m.kp * (m.q_rad - st.motors[i].q_rad)).abs()
                + m.kd * st.motors[i].dq_radps.abs();
            assert!(
                asked <= tau_max[i] + 1e-3,
                "{what}: joint {i} asks {asked} N·m"
            );
        }
    };
    let mut c = controller_with(&cfg);
    let st = standing();
    stood(&mut c, &st);
    // A leg pushed 1 rad away while standing (Kp 80: 80 N·m asked without the limit).
    let mut pushed = st;
    pushed.motors[1].q_rad += 1.0;
    pushed.motors[2].dq_radps = 4.0;
    let f = c.tick(&input(&pushed));
    check(&f, &pushed, "StandUp");
    accepted(&mut c, &st, WALK);
    for _ in 0..30 {
        let f = c.tick(&input(&pushed));
        assert_eq!(c.mode(), Mode::Locomotion);
        assert!(f.frame().motors[0].kp == 40.0 && f.frame().motors[0].kd == 2.0);
        check(&f, &pushed, "Locomotion");
    }
    // A joint that is where it should be gets its target unchanged.
    let f = c.tick(&input(&st));
    let mut snap = LocoState::default();
    c.snapshot(&input(&st), &mut snap);
    assert_eq!(f.frame().motors[5].q_rad, snap.q_target_rad[5]);
}

#[test]
fn an_implausible_state_frame_trips_at_once_with_its_own_cause() {
    for what in [Implausible::NonFinite, Implausible::QuaternionNorm(0.0)] {
        let (mut c, st) = walking();
        let bad = |fresh, age_s| TickInput {
            bad_frame: Some(BadFrame { what, age_s, fresh }),
            ..input(&st)
        };
        let f = c.tick(&bad(true, 0.0));
        assert!(f.is_damping(), "{what:?}: the same tick damps");
        let t = c.supervisor().latched().unwrap();
        assert_eq!(t.cause, TripCause::BadState);
        assert_eq!(TripCause::BadState.name(), "bad-state");
        // Not cleared while such frames keep coming.
        let r = c.request(Request::Clear, &bad(false, 0.004));
        assert!(
            matches!(
                r.refused,
                Some(Refusal::CauseRemains(ClearRefusal::BadState { .. }))
            ),
            "{r}"
        );
        assert!(
            c.request(Request::Clear, &bad(false, 1.0))
                .refused
                .is_none()
        );
    }
    // Passive: nothing moves, nothing to stop.
    let mut c = controller();
    let st = standing();
    let f = c.tick(&TickInput {
        bad_frame: Some(BadFrame {
            what: Implausible::NonFinite,
            age_s: 0.0,
            fresh: true,
        }),
        ..input(&st)
    });
    assert!(c.supervisor().latched().is_none());
    assert!(
        f.frame()
            .motors
            .iter()
            .all(|m| m.kp == 0.0 && m.tau_nm == 0.0)
    );
}

#[test]
fn remote_blocks_from_the_independent_encoder_drive_the_estop_and_the_sticks() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/remote_blocks.json");
    let f: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let cases = f["cases"].as_array().unwrap();
    assert!(cases.len() >= 8);
    let cfg = config();
    for case in cases {
        let name = case["name"].as_str().unwrap();
        let hex = case["hex"].as_str().unwrap();
        let bytes: Vec<u8> = (0..hex.len())
            .step_by(2)
            .map(|k| u8::from_str_radix(&hex[k..k + 2], 16).unwrap())
            .collect();
        let held: Vec<&str> = case["buttons"]
            .as_array()
            .unwrap()
            .iter()
            .map(|b| b.as_str().unwrap())
            .collect();
        let estop = held.contains(&"L2") && held.contains(&"B");
        let stick = |k: &str| case[k].as_f64().unwrap() as f32;
        let mut st = standing();
        st.wireless_remote = bytes.try_into().unwrap();

        // The e-stop works in every mode, Passive included.
        let mut c = controller();
        c.tick(&input(&st));
        assert_eq!(
            c.supervisor().latched().map(|t| t.cause),
            estop.then_some(TripCause::RemoteEstop),
            "{name}: Passive"
        );

        // Walking: the e-stop damps; deflected sticks take over the CLI's command.
        let (mut c, _) = walking();
        let f = c.tick(&input(&st));
        if estop {
            assert!(f.is_damping(), "{name}");
            continue;
        }
        assert!(c.supervisor().latched().is_none(), "{name}");
        let sticks = [stick("ly"), -stick("lx"), -stick("rx")];
        let want = if sticks.iter().any(|s| s.abs() > cfg.command.remote_deadband) {
            let max = [
                cfg.command.max_vx_mps,
                cfg.command.max_vy_mps,
                cfg.command.max_wz_radps,
            ];
            std::array::from_fn(|k| sticks[k] * max[k])
        } else {
            [0.5, 0.0, 0.0]
        };
        let got = command(&c, &st);
        for k in 0..3 {
            assert!(
                (got[k] - want[k]).abs() < 1e-6,
                "{name}: {got:?} vs {want:?}"
            );
        }
    }
}

#[test]
fn a_custom_joint_order_reaches_the_observation_and_the_targets() {
    use himha::control::policy_step::PolicyRunner;
    use himha::policy::observation::ObsInput;
    use himha::robot::joints::Sdk;
    // A cycle, not its own inverse: policy joint i is SDK joint (i + 4) % 12. A builder or a
    // target mapping that used the inverse permutation would put values on other joints.
    let order: [usize; 12] = std::array::from_fn(|i| (i + 4) % 12);
    let mut cfg = config();
    cfg.joints.sdk_index_of_policy = order;
    cfg.policy.model = "../tests/fixtures/no_metadata.onnx".into();
    // Actions clipped well below the observation clip.
    cfg.policy.clip_actions = 0.2;
    cfg.policy.clip_obs = 100.0;
    cfg.validate().unwrap();
    let (engine, contract) = OnnxPolicy::load(&cfg.resolve(&cfg.policy.model), &cfg).unwrap();
    assert_eq!(contract.clip_actions, 0.2);
    let mut runner = PolicyRunner::new(engine, contract.clone(), &cfg);
    let q_sdk: [f32; 12] = std::array::from_fn(|i| [0.0, 0.8, -1.5][i % 3] + 0.01 * i as f32);
    let input = ObsInput {
        quaternion_wxyz: [1.0, 0.0, 0.0, 0.0],
        gyroscope_radps: [0.0; 3],
        q_rad: Sdk(q_sdk),
        dq_radps: Sdk(std::array::from_fn(|i| 0.1 * i as f32)),
    };
    let out = *runner.step(&input, [0.2, 0.0, 0.0], false).unwrap();
    let obs = runner.obs_history().to_vec();
    // One-step layout: command 3, ang vel 3, gravity 3, dof pos 12, dof vel 12, action 12.
    let default = contract.default_pose.0;
    for i in 0..12 {
        let want_pos = (q_sdk[order[i]] - default[i]) * cfg.policy.obs_scales.dof_pos;
        assert!((obs[9 + i] - want_pos).abs() < 1e-6, "dof_pos[{i}]");
        let want_vel = 0.1 * order[i] as f32 * cfg.policy.obs_scales.dof_vel;
        assert!((obs[21 + i] - want_vel).abs() < 1e-6, "dof_vel[{i}]");
    }
    // The random network's actions exceed 0.2 here; each is clipped to it, and
    // policy joint i's action moves SDK joint order[i].
    let a = out.actions.0;
    assert!(a.iter().all(|x| x.abs() <= 0.2 + 1e-7), "{a:?}");
    assert!(
        a.iter().any(|x| x.abs() == 0.2),
        "no action reached the clip: {a:?}"
    );
    let limits = himha::control::pd::JointLimits::from_config(&cfg.joints);
    for i in 0..12 {
        let j = order[i];
        let want = (default[i] + cfg.policy.action_scale * a[i])
            .clamp(limits.q_min_rad.0[j], limits.q_max_rad.0[j]);
        assert!(
            (out.q_target.0[j] - want).abs() < 1e-6,
            "policy {i} -> SDK {j}"
        );
    }
    // The clipped action is the next step's last-action term.
    runner.step(&input, [0.2, 0.0, 0.0], false).unwrap();
    let obs = runner.obs_history();
    for i in 0..12 {
        assert!((obs[33 + i] - a[i]).abs() < 1e-6, "last action[{i}]");
    }
}

/// A UAV's docking request through the link: received by the link at `origin_ns`, sent now.
fn uav(c: &mut Controller<OnnxPolicy>, st: &LowState, r: Request, origin_ns: u64) -> Reply {
    let env = Envelope {
        request: r,
        source: Source::Uav,
        sent_ns: now_ns(),
        origin_ns,
    };
    c.request_from(&env, &input(st))
}

#[test]
fn the_operator_outranks_the_uav_and_an_older_uav_request_never_applies() {
    let mut c = controller();
    let st = standing();
    stood(&mut c, &st);
    // From the still stand the UAV is held off; the operator's `dock on` is not.
    let r = uav(&mut c, &st, DOCK, now_ns());
    assert_eq!(r.refused, Some(Refusal::HeldByOperator), "{r}");
    assert_eq!(c.mode(), Mode::StandUp);
    assert!(c.uav_held());
    // Only docking is the UAV's to ask for.
    assert_eq!(
        uav(&mut c, &st, WALK, now_ns()).refused,
        Some(Refusal::OperatorOnly)
    );
    // Received by the link before the operator's walk, delivered after it: refused.
    let before_walk = now_ns();
    ticks(&mut c, &st, 5);
    accepted(&mut c, &st, WALK);
    assert!(!c.uav_held());
    ticks(&mut c, &st, 5);
    let r = uav(&mut c, &st, DOCK, before_walk);
    assert_eq!(r.refused, Some(Refusal::HeldByOperator), "{r}");
    assert_eq!(c.mode(), Mode::Locomotion);
    // A new one docks.
    let r = uav(&mut c, &st, DOCK, now_ns());
    assert!(r.refused.is_none(), "{r}");
    assert_eq!(c.mode(), Mode::Docking);
    // A trip holds it too, and so do clear and stand after it.
    accepted(&mut c, &st, Request::Damp);
    ticks(&mut c, &st, 5);
    accepted(&mut c, &st, Request::Clear);
    stood(&mut c, &st);
    assert!(c.uav_held());
    assert_eq!(
        uav(&mut c, &st, DOCK, now_ns()).refused,
        Some(Refusal::HeldByOperator)
    );
    let mut snap = LocoState::default();
    c.snapshot(&input(&st), &mut snap);
    assert_eq!(snap.uav_held, 1);
    assert_eq!(snap.uav_refused, 3);
}

#[test]
fn the_operators_dock_off_holds_the_uav_off_until_the_operator_says_otherwise() {
    let mut c = controller();
    let st = standing();
    stood(&mut c, &st);
    accepted(&mut c, &st, WALK);
    assert!(uav(&mut c, &st, DOCK, now_ns()).refused.is_none());
    ticks(&mut c, &st, 5);
    assert_eq!(c.mode(), Mode::Docking);
    // The operator ends docking; the UAV's next renewal of its request does not bring it back.
    accepted(&mut c, &st, Request::DockOff);
    assert_eq!(c.mode(), Mode::Locomotion);
    assert!(c.uav_held());
    ticks(&mut c, &st, 5);
    let r = uav(&mut c, &st, DOCK, now_ns());
    assert_eq!(r.refused, Some(Refusal::HeldByOperator), "{r}");
    assert_eq!(c.mode(), Mode::Locomotion);
    // The UAV may still end docking itself (nothing to end here: no refusal for holding).
    assert_ne!(
        uav(&mut c, &st, Request::DockOff, now_ns()).refused,
        Some(Refusal::HeldByOperator)
    );
    // The operator's next walk hands docking back to the UAV.
    accepted(&mut c, &st, WALK);
    assert!(!c.uav_held());
    ticks(&mut c, &st, 5);
    assert!(uav(&mut c, &st, DOCK, now_ns()).refused.is_none());
    assert_eq!(c.mode(), Mode::Docking);
}

#[test]
fn the_docking_lease_runs_on_time_not_on_ticks() {
    let mut c = controller();
    let st = standing();
    stood(&mut c, &st);
    accepted(&mut c, &st, WALK);
    accepted(&mut c, &st, Request::DockOn { lease_s: 1.0 });
    ticks(&mut c, &st, 10);
    let mut snap = LocoState::default();
    c.snapshot(&input(&st), &mut snap);
    assert_eq!(snap.lease_valid, 1);
    // One tick, 1.5 s later (the loop stalled): the lease has run out.
    advance(1_500_000_000);
    c.tick(&input(&st));
    c.snapshot(&input(&st), &mut snap);
    assert_eq!((snap.lease_valid, snap.lease_expired), (0, 1));
    assert_eq!(snap.command, [0.0; 3]);
}

#[test]
fn a_request_older_than_its_bound_is_dropped_but_damp_never() {
    let mut c = controller();
    let st = standing();
    let old = |r| Envelope {
        sent_ns: now_ns() - REQUEST_MAX_AGE_NS - 1_000_000,
        ..Envelope::operator(r, now_ns())
    };
    let r = c.request_from(&old(Request::Stand), &input(&st));
    assert!(
        matches!(r.refused, Some(Refusal::Stale { age_ms: 501 })),
        "{r}"
    );
    assert_eq!(c.mode(), Mode::Passive);
    let r = c.request_from(&old(Request::Damp), &input(&st));
    assert!(r.refused.is_none(), "{r}");
    assert_eq!(c.mode(), Mode::Damping);
}
