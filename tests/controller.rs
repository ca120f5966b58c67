//! The mode machine tick by tick, on synthetic states and the real test network: allowed and
//! refused edges with their reasons, the 50 Hz policy cadence, sitting down, latching.

use std::path::PathBuf;

use himha::config::Config;
use himha::control::controller::{Refusal, TickInput};
use himha::control::{Controller, Mode, Request, TripCause};
use himha::policy::OnnxPolicy;
use himha::robot::wire::LowState;

fn controller() -> Controller<OnnxPolicy> {
    let cfg = Config {
        base_dir: PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config"),
        ..Config::default()
    };
    let (engine, contract) = OnnxPolicy::load(&cfg.resolve(&cfg.policy.model), &cfg).unwrap();
    Controller::new(&cfg, engine, contract)
}

fn standing() -> LowState {
    let mut st = LowState::default();
    for (i, m) in st.motors[..12].iter_mut().enumerate() {
        m.q_rad = [0.0, 0.8, -1.5][i % 3];
    }
    st
}

fn input(st: &LowState) -> TickInput<'_> {
    TickInput {
        state: Some(st),
        state_age_s: 0.0,
        silence_s: 0.0,
    }
}

fn ticks(c: &mut Controller<OnnxPolicy>, st: &LowState, n: usize) -> Vec<bool> {
    (0..n)
        .map(|_| {
            let before = c.policy().last().steps;
            c.tick(&input(st));
            c.policy().last().steps > before
        })
        .collect()
}

fn refused(c: &mut Controller<OnnxPolicy>, st: Option<&LowState>, r: Request) -> Refusal {
    let reply = c.request(
        r,
        &TickInput {
            state: st,
            state_age_s: 0.0,
            silence_s: 0.0,
        },
    );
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
