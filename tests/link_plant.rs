//! The robot link against the plants over real UDP on 127.0.0.1: motor-side position control
//! converges, and every injected fault is counted while the last good state is kept, on the
//! stub and on the MuJoCo plant alike (one server), and a command latency holds commands back.

mod common;

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use himha::config::{FaultConfig, PlantConfig};
use himha::plant::{MujocoPlant, PlantHandle, PlantOptions, Scene};
use himha::robot::udp::RobotLink;
use himha::robot::wire::{LOWCMD_LEN, LowCmd, MotorCmd};

const DEFAULT_POSE: [f32; 3] = [0.0, 0.8, -1.5];

/// Each test's limit: its waits are bounded one by one, but a plant's thread is joined when
/// the plant is dropped; past this the binary says so and exits instead of hanging.
const PLANT_TEST_BOUND: Duration = Duration::from_secs(120);

fn loopback() -> SocketAddr {
    "127.0.0.1:0".parse().unwrap()
}

#[derive(Clone, Copy, Debug)]
enum Physics {
    Stub,
    Mujoco,
}

fn setup() -> (PlantHandle, RobotLink) {
    setup_with(Physics::Stub, &PlantConfig::default())
}

fn setup_with(physics: Physics, cfg: &PlantConfig) -> (PlantHandle, RobotLink) {
    let plant = match physics {
        Physics::Stub => PlantHandle::spawn(cfg, loopback()).unwrap(),
        Physics::Mujoco => {
            let model =
                std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/aliengo/aliengo.xml");
            let mj = MujocoPlant::new(cfg, &model, Scene::Flat).unwrap();
            PlantHandle::spawn_plant(mj, cfg, loopback(), PlantOptions::default()).unwrap()
        }
    };
    let link = RobotLink::open(loopback(), plant.addr()).unwrap();
    (plant, link)
}

fn hold_pose_frame() -> [u8; LOWCMD_LEN] {
    let mut cmd = LowCmd::default();
    for i in 0..12 {
        cmd.motors[i] = MotorCmd {
            q_rad: DEFAULT_POSE[i % 3],
            dq_radps: 0.0,
            kp: 80.0,
            kd: 3.0,
            ..MotorCmd::SDK_DEFAULT
        };
    }
    let mut frame = [0u8; LOWCMD_LEN];
    cmd.encode(&mut frame).unwrap();
    frame
}

/// Exchanges frames at 500 Hz for `ticks` ticks.
fn exchange(link: &mut RobotLink, frame: &[u8; LOWCMD_LEN], ticks: u32) {
    let start = Instant::now();
    for k in 0..ticks {
        link.poll();
        link.send_unsupervised(frame).unwrap();
        let next = start + Duration::from_micros(2000 * (k as u64 + 1));
        if let Some(d) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
    }
    std::thread::sleep(Duration::from_millis(20));
    link.poll();
}

/// Waits (at most 10 s) until the plant has taken no new command for 50 ms and the link has
/// read every reply the plant sent. Counts taken after it do not depend on how far behind a
/// loaded machine left the plant's thread or the replies. (A plant thread held back long
/// enough lets its socket's receive buffer fill, and the kernel drops the commands beyond it:
/// which is why the fault tests count against the replies the plant sent, not the commands
/// the link sent.)
fn settle(link: &mut RobotLink, plant: &PlantHandle) {
    let start = Instant::now();
    let (mut last, mut since) = (u64::MAX, Instant::now());
    loop {
        link.poll();
        let p = plant.status();
        if p.commands != last {
            (last, since) = (p.commands, Instant::now());
        }
        if since.elapsed() > Duration::from_millis(50) && link.stats().datagrams >= p.replies {
            return;
        }
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "in 10 s the link read {} of the plant's {} replies",
            link.stats().datagrams,
            p.replies
        );
        std::thread::sleep(Duration::from_millis(2));
    }
}

#[test]
fn motor_side_gains_bring_the_joints_to_the_commanded_pose() {
    let _bound = common::bound(PLANT_TEST_BOUND);
    let (plant, mut link) = setup();
    let frame = hold_pose_frame();
    exchange(&mut link, &frame, 1500);
    settle(&mut link, &plant);
    let st = link.latest().expect("the plant answered");
    for i in 0..12 {
        let err = st.motors[i].q_rad - DEFAULT_POSE[i % 3];
        assert!(err.abs() < 0.05, "joint {i}: error {err} rad");
    }
    assert!(link.stats().accepted > 1000, "{:?}", link.stats());
    assert_eq!(link.stats().rejected(), 0);
    let ps = plant.status();
    assert_eq!(ps.rejected_commands, 0);
    // Every command sent on a quiet machine; a held-back plant thread's socket drops some.
    assert!(ps.commands >= 500, "{} of 1500 commands", ps.commands);
}

/// What a run with a fault injected gave.
struct Faulted {
    link: RobotLink,
    /// The robot tick of the last good state before the fault.
    good_tick: u32,
    plant: PlantHandle,
    /// Replies the plant sent while the fault was in force, and replies it dropped.
    replies: u64,
    dropped: u64,
    /// Valid states the link took while the fault was in force (the last good one is kept).
    accepted: u64,
}

impl Faulted {
    /// `count` is at least 90 % of the replies sent under the fault (a few went out before
    /// the plant took the fault), and there were at least 20.
    fn all_counted(&self, count: u64, what: &str) {
        assert!(self.replies >= 20, "{what}: only {} replies", self.replies);
        assert!(
            count * 10 >= self.replies * 9,
            "{what}: {count} of {} replies counted: {:?}",
            self.replies,
            self.link.stats()
        );
    }
}

/// Runs 200 good exchanges, then `faults` for 200 more.
fn with_fault(faults: FaultConfig) -> Faulted {
    with_fault_on(Physics::Stub, faults)
}

fn with_fault_on(physics: Physics, faults: FaultConfig) -> Faulted {
    let (plant, mut link) = setup_with(physics, &PlantConfig::default());
    let frame = hold_pose_frame();
    exchange(&mut link, &frame, 200);
    settle(&mut link, &plant);
    let good_tick = link.latest().unwrap().tick;
    let (before, dropped_before) = (plant.status().replies, plant.status().dropped);
    let accepted_before = link.stats().accepted;
    plant.set_faults(faults);
    std::thread::sleep(Duration::from_millis(5));
    exchange(&mut link, &frame, 200);
    settle(&mut link, &plant);
    let p = plant.status();
    Faulted {
        replies: p.replies - before,
        dropped: p.dropped - dropped_before,
        accepted: link.stats().accepted - accepted_before,
        link,
        good_tick,
        plant,
    }
}

fn every_reply(f: impl FnOnce(&mut FaultConfig)) -> FaultConfig {
    let mut c = FaultConfig::default();
    f(&mut c);
    c
}

#[test]
fn corrupted_crc_is_counted_and_the_last_good_state_kept() {
    let _bound = common::bound(PLANT_TEST_BOUND);
    let f = with_fault(every_reply(|f| f.corrupt_crc_probability = 1.0));
    f.all_counted(f.link.stats().bad_crc, "bad CRC");
    // The last good state is kept: at most a reply already on its way when the fault was set
    // got through.
    let kept = f.link.latest().unwrap().tick;
    assert!(kept >= f.good_tick, "kept {kept}, good {}", f.good_tick);
    assert!(
        f.accepted <= 2,
        "{} states taken under the fault",
        f.accepted
    );
}

#[test]
fn truncated_frames_are_counted_as_wrong_length() {
    let _bound = common::bound(PLANT_TEST_BOUND);
    let f = with_fault(every_reply(|f| f.truncate_probability = 1.0));
    f.all_counted(f.link.stats().wrong_length, "wrong length");
    assert!(
        f.accepted <= 2,
        "{} states taken under the fault",
        f.accepted
    );
}

#[test]
fn nan_in_a_field_is_counted_and_never_becomes_the_state() {
    let _bound = common::bound(PLANT_TEST_BOUND);
    let f = with_fault(every_reply(|f| f.nan_probability = 1.0));
    f.all_counted(f.link.stats().non_finite, "non-finite");
    assert!(f.link.latest().unwrap().is_finite());
}

#[test]
fn old_firmware_frames_are_recognised_by_name() {
    let _bound = common::bound(PLANT_TEST_BOUND);
    let f = with_fault(every_reply(|f| f.old_firmware_probability = 1.0));
    f.all_counted(f.link.stats().old_firmware, "old firmware");
    let e = f.link.last_error().unwrap().to_string();
    assert!(e.contains("3.1") && e.contains("684"), "{e}");
}

#[test]
fn random_and_burst_losses_show_as_missing_replies() {
    let _bound = common::bound(PLANT_TEST_BOUND);
    let f = with_fault(every_reply(|f| {
        f.loss_probability = 0.3;
        f.burst_every = 20;
        f.burst_length = 5;
    }));
    let s = f.link.stats();
    // 30 % at random plus 5 in every 20: about 44 % of the replies; at least a quarter.
    let (dropped, answered) = (f.dropped, f.replies);
    assert!(
        dropped >= 20 && dropped * 4 >= dropped + answered,
        "dropped {dropped}, sent {answered}"
    );
    let dropped = f.plant.status().dropped;
    assert_eq!(s.rejected(), 0);
    assert!(
        s.accepted <= s.sent - dropped + 5,
        "{s:?}, dropped {dropped}"
    );
}

#[test]
fn a_silent_robot_sends_nothing_for_the_configured_time() {
    let _bound = common::bound(PLANT_TEST_BOUND);
    let (plant, mut link) = setup();
    let frame = hold_pose_frame();
    plant.set_faults(every_reply(|f| {
        f.silent_after_ms = Some(200.0);
        f.silent_for_ms = 300.0;
    }));
    exchange(&mut link, &frame, 100); // 0..200 ms: answered
    let before = link.stats().accepted;
    exchange(&mut link, &frame, 100); // 200..400 ms: silent
    let during = link.stats().accepted - before;
    assert!(during < 15, "{during} states arrived while silent");
    exchange(&mut link, &frame, 150); // answering again
    settle(&mut link, &plant);
    // Counts of a loaded machine's plant, whose socket may drop commands: some, not all.
    assert!(
        link.stats().accepted - before - during > 5,
        "{:?}",
        link.stats()
    );
    assert!(plant.status().silenced >= 20, "{:?}", plant.status());
}

#[test]
fn extra_delay_holds_each_reply_back() {
    let _bound = common::bound(PLANT_TEST_BOUND);
    let (plant, mut link) = setup();
    plant.set_faults(every_reply(|f| f.extra_delay_ms = 30.0));
    let frame = hold_pose_frame();
    link.send_unsupervised(&frame).unwrap();
    let sent = Instant::now();
    while !link.poll() {
        assert!(sent.elapsed() < Duration::from_secs(2), "no reply at all");
        std::thread::sleep(Duration::from_micros(200));
    }
    assert!(
        sent.elapsed() >= Duration::from_millis(28),
        "{:?}",
        sent.elapsed()
    );
}

#[test]
fn garbage_from_the_robot_address_never_panics_the_link() {
    let _bound = common::bound(PLANT_TEST_BOUND);
    // A socket bound where the "robot" is, sending junk of every length.
    let robot = std::net::UdpSocket::bind(loopback()).unwrap();
    let mut link = RobotLink::open(loopback(), robot.local_addr().unwrap()).unwrap();
    let us = link.local_addr().unwrap();
    for len in [0usize, 1, 10, 609, 610, 684, 770, 771, 772, 1500] {
        robot.send_to(&vec![0xFFu8; len], us).unwrap();
    }
    std::thread::sleep(Duration::from_millis(20));
    assert!(!link.poll());
    let s = link.stats();
    assert_eq!(s.datagrams, 10, "{s:?}");
    assert_eq!(s.wrong_length, 8, "{s:?}");
    assert_eq!(s.old_firmware, 1);
    assert_eq!(
        s.bad_crc, 1,
        "771 bytes of 0xFF: right length and level, wrong CRC"
    );
    assert!(link.latest().is_none());
}

#[test]
fn a_quaternion_far_from_unit_length_is_refused_and_counted() {
    let _bound = common::bound(PLANT_TEST_BOUND);
    use himha::robot::udp::Implausible;
    use himha::robot::wire::{LOWSTATE_LEN, LowState};
    // A hand-made robot: a plain UDP socket sending well-formed frames (CRC fine).
    let robot = std::net::UdpSocket::bind(loopback()).unwrap();
    let mut link = RobotLink::open(loopback(), robot.local_addr().unwrap()).unwrap();
    let to = link.local_addr().unwrap();
    let send = |quat: [f32; 4], q0: f32| {
        let mut st = LowState::default();
        st.imu.quaternion_wxyz = quat;
        st.motors[0].q_rad = q0;
        let mut buf = [0u8; LOWSTATE_LEN];
        st.encode(&mut buf);
        robot.send_to(&buf, to).unwrap();
    };
    let poll_until = |link: &mut RobotLink, done: &dyn Fn(&RobotLink) -> bool| {
        let t0 = Instant::now();
        while !done(link) {
            link.poll();
            assert!(t0.elapsed() < Duration::from_secs(2), "{:?}", link.stats());
            std::thread::sleep(Duration::from_millis(1));
        }
    };
    send([1.0, 0.0, 0.0, 0.0], 0.25);
    poll_until(&mut link, &|l| l.stats().accepted == 1);
    send([0.0; 4], 0.5); // all zeros: no attitude at all
    send([0.6, 0.0, 0.0, 0.0], 0.5); // norm 0.6
    send([0.0, 0.0, f32::NAN, 0.0], 0.5);
    poll_until(&mut link, &|l| l.stats().implausible() == 3);
    let s = link.stats();
    assert_eq!((s.bad_quaternion, s.non_finite, s.accepted), (2, 1, 1));
    assert_eq!(s.rejected(), 3);
    assert_eq!(
        link.latest().unwrap().motors[0].q_rad,
        0.25,
        "the last good state kept"
    );
    assert_eq!(link.last_implausible(), Some(Implausible::NonFinite));
    // A unit quaternion with float rounding is fine.
    send([0.5, 0.5, 0.5, 0.50001], 0.75);
    poll_until(&mut link, &|l| l.stats().accepted == 2);
}

#[test]
fn the_mujoco_plant_goes_through_the_same_fault_injection() {
    let _bound = common::bound(PLANT_TEST_BOUND);
    let p = Physics::Mujoco;
    let f = with_fault_on(p, every_reply(|f| f.corrupt_crc_probability = 1.0));
    f.all_counted(f.link.stats().bad_crc, "bad CRC");
    assert!(
        f.accepted <= 2,
        "{} states taken under the fault",
        f.accepted
    );
    let f = with_fault_on(p, every_reply(|f| f.truncate_probability = 1.0));
    f.all_counted(f.link.stats().wrong_length, "wrong length");
    let f = with_fault_on(p, every_reply(|f| f.nan_probability = 1.0));
    f.all_counted(f.link.stats().non_finite, "non-finite");
    assert!(f.link.latest().unwrap().is_finite());
    let f = with_fault_on(p, every_reply(|f| f.old_firmware_probability = 1.0));
    f.all_counted(f.link.stats().old_firmware, "old firmware");
    let f = with_fault_on(
        p,
        every_reply(|f| {
            f.loss_probability = 0.3;
            f.burst_every = 20;
            f.burst_length = 5;
        }),
    );
    assert!(
        f.dropped >= 20 && f.dropped * 4 >= f.dropped + f.replies,
        "dropped {}, sent {}",
        f.dropped,
        f.replies
    );
    assert_eq!(f.link.stats().rejected(), 0);
    let f = with_fault_on(
        p,
        every_reply(|f| {
            f.silent_after_ms = Some(0.0);
            f.silent_for_ms = 1e9;
        }),
    );
    // Silent from the fault on: the plant sends nothing more (but a reply already on its way).
    assert!(
        f.replies <= 2,
        "{} replies: {:?}",
        f.replies,
        f.plant.status()
    );
    assert!(f.plant.status().silenced >= 20);
    let (plant, mut link) = setup_with(p, &PlantConfig::default());
    plant.set_faults(every_reply(|f| f.extra_delay_ms = 30.0));
    link.send_unsupervised(&hold_pose_frame()).unwrap();
    let sent = Instant::now();
    while !link.poll() {
        assert!(sent.elapsed() < Duration::from_secs(2), "no reply at all");
        std::thread::sleep(Duration::from_micros(200));
    }
    assert!(
        sent.elapsed() >= Duration::from_millis(28),
        "{:?}",
        sent.elapsed()
    );
}

/// A pure-torque command on FR_thigh (the rest damped), as the SDK spells it.
fn torque_frame(tau_nm: f32) -> [u8; LOWCMD_LEN] {
    let mut cmd = LowCmd::default();
    for i in 0..12 {
        cmd.motors[i] = MotorCmd::damping(3.0);
    }
    cmd.motors[1] = MotorCmd {
        tau_nm,
        kp: 0.0,
        kd: 0.0,
        ..MotorCmd::SDK_DEFAULT
    };
    let mut frame = [0u8; LOWCMD_LEN];
    cmd.encode(&mut frame).unwrap();
    frame
}

/// Time from sending a torque command until a state frame reports it as applied: the least
/// of three tries, so that a stall of the machine in one of them does not count.
fn time_to_torque(link: &mut RobotLink) -> Duration {
    (0..3).map(|_| one_time_to_torque(link)).min().unwrap()
}

fn one_time_to_torque(link: &mut RobotLink) -> Duration {
    exchange(link, &torque_frame(0.0), 50);
    let frame = torque_frame(4.0);
    let start = Instant::now();
    loop {
        link.send_unsupervised(&frame).unwrap();
        std::thread::sleep(Duration::from_millis(1));
        link.poll();
        if link
            .latest()
            .is_some_and(|s| (s.motors[1].tau_est_nm - 4.0).abs() < 0.01)
        {
            return start.elapsed();
        }
        assert!(
            start.elapsed() < Duration::from_secs(2),
            "torque never applied"
        );
    }
}

#[test]
fn a_command_latency_holds_commands_back_on_both_plants() {
    let _bound = common::bound(PLANT_TEST_BOUND);
    for physics in [Physics::Stub, Physics::Mujoco] {
        let (_p, mut link) = setup_with(physics, &PlantConfig::default());
        let prompt = time_to_torque(&mut link);
        let cfg = PlantConfig {
            command_latency_ms: 40.0,
            ..PlantConfig::default()
        };
        let (_p, mut link) = setup_with(physics, &cfg);
        let late = time_to_torque(&mut link);
        println!(
            "{physics:?}: torque applied after {prompt:?} without latency, {late:?} with 40 ms"
        );
        // Each figure is the best of three tries (a stall inflates one try, not all three),
        // and the latency is read against this run's own prompt figure, not an absolute.
        assert!(
            prompt < Duration::from_millis(30),
            "{physics:?}: {prompt:?}"
        );
        assert!(late >= Duration::from_millis(39), "{physics:?}: {late:?}");
        assert!(
            late - prompt < Duration::from_millis(100),
            "{physics:?}: {late:?} against {prompt:?} without latency"
        );
    }
}
