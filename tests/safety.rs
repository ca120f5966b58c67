//! Safety end to end: `himha run` against a fake robot on 127.0.0.1 (a UDP socket that answers
//! every command with the state the test chooses and keeps every command with the time it
//! came), driven through the CLI as the operator drives it and through the command service as
//! the UAV link drives it. Each wait is bounded and says what it waited for; the service, the
//! fake robot and any stopped process are ended on drop.

use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use himha::ipc::service::{self as ipcsvc, CommandClient, PendingReply};
use himha::ipc::types::{CommandMsg, ReplyMsg, SOURCE_UAV_LINK, kind};
use himha::robot::wire::{LOWSTATE_LEN, LowCmd, LowState};
use serde_json::Value;

mod common;
use common::{ONE_AT_A_TIME, Running, is_damping, root, unique_instance};

const DEFAULT_POSE: [f32; 3] = [0.0, 0.8, -1.5];
/// `modes.stand_kp` (the default): the gain of the still stand.
const STAND_KP: f32 = 80.0;

/// What the fake robot answers.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Answer {
    /// Standing still at the default pose, level.
    Standing,
    /// Standing, with one joint reporting this velocity.
    JointVelocity { joint: usize, dq_radps: f32 },
    /// The same for the next `frames` states only (an impact), then `Standing`.
    JointVelocityFor {
        joint: usize,
        dq_radps: f32,
        frames: u32,
    },
    /// A standing state with a broken CRC.
    BadCrc,
}

/// One command as the fake robot received it.
#[derive(Debug, Clone, Copy)]
struct Received {
    at: Instant,
    cmd: LowCmd,
    /// What the robot answered to it.
    answered: Answer,
}

/// A robot on loopback that answers each command at once.
struct FakeRobot {
    addr: SocketAddr,
    answer: Arc<Mutex<Answer>>,
    log: Arc<Mutex<Vec<Received>>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

fn standing_state(tick: u32) -> LowState {
    let mut st = LowState {
        tick,
        ..LowState::default()
    };
    for (i, m) in st.motors[..12].iter_mut().enumerate() {
        m.q_rad = DEFAULT_POSE[i % 3];
    }
    st
}

impl FakeRobot {
    fn spawn() -> FakeRobot {
        let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
        socket
            .set_read_timeout(Some(Duration::from_millis(20)))
            .unwrap();
        let addr = socket.local_addr().unwrap();
        let answer = Arc::new(Mutex::new(Answer::Standing));
        let log = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (answer, log, stop) = (answer.clone(), log.clone(), stop.clone());
            std::thread::spawn(move || {
                let mut buf = [0u8; 2048];
                let mut tick = 0u32;
                while !stop.load(Ordering::Relaxed) {
                    let Ok((n, from)) = socket.recv_from(&mut buf) else {
                        continue;
                    };
                    let at = Instant::now();
                    let Ok(cmd) = LowCmd::decode(&buf[..n]) else {
                        continue;
                    };
                    tick += 1;
                    let a = {
                        let mut next = answer.lock().unwrap();
                        let a = *next;
                        if let Answer::JointVelocityFor {
                            joint,
                            dq_radps,
                            frames,
                        } = a
                        {
                            *next = match frames {
                                0 | 1 => Answer::Standing,
                                n => Answer::JointVelocityFor {
                                    joint,
                                    dq_radps,
                                    frames: n - 1,
                                },
                            };
                        }
                        a
                    };
                    let mut st = standing_state(tick);
                    match a {
                        Answer::JointVelocity { joint, dq_radps }
                        | Answer::JointVelocityFor {
                            joint, dq_radps, ..
                        } => st.motors[joint].dq_radps = dq_radps,
                        _ => {}
                    }
                    let mut frame = [0u8; LOWSTATE_LEN];
                    st.encode(&mut frame);
                    if a == Answer::BadCrc {
                        frame[LOWSTATE_LEN - 1] ^= 0x5A;
                    }
                    log.lock().unwrap().push(Received {
                        at,
                        cmd,
                        answered: a,
                    });
                    let _ = socket.send_to(&frame, from);
                }
            })
        };
        FakeRobot {
            addr,
            answer,
            log,
            stop,
            thread: Some(thread),
        }
    }

    fn set(&self, a: Answer) {
        *self.answer.lock().unwrap() = a;
    }

    fn log(&self) -> Vec<Received> {
        self.log.lock().unwrap().clone()
    }

    fn commands(&self) -> usize {
        self.log.lock().unwrap().len()
    }
}

impl Drop for FakeRobot {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The service under test and its fake robot; the service ends first.
struct Service {
    run: Running,
    robot: FakeRobot,
    _turn: MutexGuard<'static, ()>,
}

impl std::ops::Deref for Service {
    type Target = Running;
    fn deref(&self) -> &Running {
        &self.run
    }
}

/// Starts `himha run` on the fake robot with `[safety]` lines added.
fn start(extra_safety: &str) -> Service {
    let extra_safety = if extra_safety.contains("silence_timeout_ms") {
        extra_safety.to_owned()
    } else {
        // Generous: a shared machine can stall a process for tens of ms.
        format!("silence_timeout_ms = 400\n{extra_safety}")
    };
    let turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let robot = FakeRobot::spawn();
    let config = format!(
        "[policy]\nmodel = {:?}\n[safety]\n{extra_safety}\n\
         [link]\nenabled = false\n[modes]\nstand_feedforward = false\nstand_duration_s = 0.5\n",
        root().join("policies/himha_test.onnx")
    );
    let run = Running::spawn(&config, robot.addr, unique_instance("safety"), &[]);
    let s = Service {
        run,
        robot,
        _turn: turn,
    };
    s.wait(
        "the service to talk to the robot",
        Duration::from_secs(20),
        |v| v["robot_ok"] == true,
    );
    s
}

impl Service {
    fn wait(&self, what: &str, timeout: Duration, mut cond: impl FnMut(&Value) -> bool) {
        self.run.wait_until(
            what,
            timeout,
            || self.status().is_some_and(|v| cond(&v)),
            || format!("; robot received {} commands", self.robot.commands()),
        );
    }

    fn walk(&self) {
        self.stand();
        self.walk_in_background(&["--vx", "0.2", "--for", "60"]);
    }

    fn pid(&self) -> i32 {
        self.run.child.as_ref().expect("the service runs").id() as i32
    }

    /// Stops the service's process (SIGSTOP) until the guard is dropped (SIGCONT).
    fn stopped(&self) -> Stopped {
        // SAFETY: plain kill(2) on our own child.
        assert_eq!(unsafe { libc::kill(self.pid(), libc::SIGSTOP) }, 0);
        Stopped(self.pid())
    }

    /// Waits for a trip with `cause`, in Damping.
    fn tripped(&self, cause: &str) -> Value {
        self.wait(&format!("a trip '{cause}'"), Duration::from_secs(3), |v| {
            v["trip"] == cause && v["mode"] == "Damping"
        });
        self.must_status()
    }
}

/// A stopped process, continued on drop (so a failing test leaves nothing stopped).
struct Stopped(i32);

impl Drop for Stopped {
    fn drop(&mut self) {
        // SAFETY: plain kill(2) on our own child.
        unsafe { libc::kill(self.0, libc::SIGCONT) };
    }
}

/// The command service as the UAV link speaks to it (source: the link).
struct Uav {
    instance: String,
    client: CommandClient,
    _node: iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
}

impl Uav {
    fn new(instance: &str, name: &str) -> Uav {
        let node = ipcsvc::node(instance, name).unwrap();
        let client = ipcsvc::command_client(&node, instance).unwrap();
        Uav {
            instance: instance.to_owned(),
            client,
            _node: node,
        }
    }

    fn msg(k: u32, source: u32) -> CommandMsg {
        CommandMsg {
            kind: k,
            source,
            args: [if k == kind::DOCK_ON { 1.0 } else { 0.0 }, 0.0, 0.0, 0.0],
        }
    }

    /// One docking request, and the service's answer (bounded).
    fn dock_on(&self) -> ReplyMsg {
        ipcsvc::call(
            &self.client,
            &self.instance,
            Uav::msg(kind::DOCK_ON, SOURCE_UAV_LINK),
            Duration::from_secs(2),
        )
        .expect("an answer to the UAV's request")
    }

    /// Requests docking every 200 ms (5 Hz) for `for_`; the answers.
    fn dock_on_at_5_hz(&self, for_: Duration) -> Vec<ReplyMsg> {
        let t0 = Instant::now();
        let mut replies = Vec::new();
        while t0.elapsed() < for_ {
            replies.push(self.dock_on());
            std::thread::sleep(Duration::from_millis(200));
        }
        replies
    }

    /// A status request, answered (so this client is connected to the service).
    fn status(&self) {
        ipcsvc::call(
            &self.client,
            &self.instance,
            Uav::msg(kind::STATUS, 0),
            Duration::from_secs(2),
        )
        .expect("status");
    }

    /// Sends without waiting for the answer.
    fn send(&self, k: u32) -> PendingReply {
        self.client.send_copy(Uav::msg(k, 0)).expect("request sent")
    }
}

/// The answer to a request sent with [`Uav::send`] (at most 3 s).
fn receive(p: &PendingReply, what: &str) -> ReplyMsg {
    let deadline = Instant::now() + Duration::from_secs(3);
    loop {
        if let Some(r) = p.receive().unwrap() {
            return *r.payload();
        }
        assert!(Instant::now() < deadline, "no answer to {what} within 3 s");
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// True for the still stand at the default pose (motor-side PD at the stand's gains).
fn is_still_stand(c: &LowCmd) -> bool {
    c.motors[..12]
        .iter()
        .enumerate()
        .all(|(i, m)| m.kp == STAND_KP && (m.q_rad - DEFAULT_POSE[i % 3]).abs() < 1e-4)
}

/// Checks that every command the robot received from `from` on is the still stand.
fn stood_still_since(s: &Service, from: Instant, what: &str) {
    let log = s.robot.log();
    let since: Vec<_> = log.iter().filter(|r| r.at >= from).collect();
    assert!(since.len() > 100, "{what}: only {} commands", since.len());
    if let Some(k) = since.iter().position(|r| !is_still_stand(&r.cmd)) {
        panic!(
            "{what}: command {k} of {} is not the still stand: {:?}",
            since.len(),
            &since[k].cmd.motors[..3]
        );
    }
}

#[test]
fn after_stand_a_uav_requesting_at_5_hz_leaves_the_robot_standing_while_walking_it_docks() {
    let s = start("");
    s.stand();
    // From a finished stand-up, 5 s of a UAV asking to dock.
    let t0 = Instant::now();
    let uav = Uav::new(&s.instance, "fake_uav");
    let replies = uav.dock_on_at_5_hz(Duration::from_secs(5));
    assert!(replies.len() >= 20, "{} requests", replies.len());
    for r in &replies {
        assert!(
            r.accepted == 0 && r.text().contains("held by the operator") && r.mode == 1,
            "after stand, a UAV's request: {} (mode {})",
            r.text(),
            r.mode
        );
    }
    let v = s.must_status();
    assert_eq!(v["mode"], "StandUp", "{v}");
    assert_eq!(v["uav_held"], true, "{v}");
    let held = v["requests"]["uav_refused_held"].as_u64().unwrap();
    assert!(held >= replies.len() as u64, "{v}");
    stood_still_since(&s, t0, "stand, then 5 s of UAV requests");

    // The operator walks: the same requests dock.
    s.walk_in_background(&["--vx", "0.2", "--for", "60"]);
    let r = uav.dock_on();
    assert!(r.accepted != 0, "walking, a UAV's request: {}", r.text());
    s.wait("docking", Duration::from_secs(2), |v| {
        v["mode"] == "Docking" && v["uav_held"] == false
    });

    // `stand` from docking: the short ramp, then the still stand, whatever the UAV asks.
    assert!(s.ok(&["stand"]).contains("stand: mode StandUp"));
    let t_stand = Instant::now();
    let replies = uav.dock_on_at_5_hz(Duration::from_secs(5));
    for r in &replies {
        assert!(
            r.accepted == 0 && r.mode == 1,
            "after stand from docking: {}",
            r.text()
        );
    }
    assert_eq!(s.must_status()["mode"], "StandUp");
    // The ramp back from walking takes a quarter of the stand-up (0.125 s here).
    stood_still_since(
        &s,
        t_stand + Duration::from_millis(300),
        "stand from docking",
    );

    // `dock on` from the CLI stays the operator's own: it docks.
    assert!(
        s.ok(&["dock", "on", "--lease", "5"])
            .contains("dock on: mode Docking")
    );
    let r = uav.dock_on();
    assert!(r.accepted != 0, "after the CLI's dock on: {}", r.text());
}

#[test]
fn after_the_operators_dock_off_a_uav_requesting_at_5_hz_does_not_dock_again() {
    let s = start("");
    s.stand();
    s.walk_in_background(&["--vx", "0.2", "--for", "60"]);
    let uav = Uav::new(&s.instance, "fake_uav_off");
    let r = uav.dock_on();
    assert!(r.accepted != 0, "walking, a UAV's request: {}", r.text());
    s.wait("docking", Duration::from_secs(2), |v| {
        v["mode"] == "Docking"
    });
    // The operator ends docking while the UAV keeps asking: it stays ended.
    assert!(s.ok(&["dock", "off"]).contains("dock off: mode Locomotion"));
    let replies = uav.dock_on_at_5_hz(Duration::from_secs(2));
    assert!(replies.len() >= 8, "{} requests", replies.len());
    for r in &replies {
        assert!(
            r.accepted == 0 && r.text().contains("held by the operator"),
            "after the operator's dock off, a UAV's request: {} (mode {})",
            r.text(),
            r.mode
        );
    }
    let v = s.must_status();
    assert_eq!(v["mode"], "Locomotion", "{v}");
    assert_eq!(v["uav_held"], true, "{v}");
    // The operator's next walk hands docking back to the UAV.
    s.walk_in_background(&["--vx", "0.2", "--for", "60"]);
    s.wait("walking again", Duration::from_secs(2), |v| {
        v["uav_held"] == false
    });
    let r = uav.dock_on();
    assert!(r.accepted != 0, "after the operator's walk: {}", r.text());
}

/// Commands a loaded machine may add to a reaction: a state that lands just after the loop's
/// read waits one tick, and a scheduling hiccup on a busy two-core machine can do so twice.
/// The reaction's time is bounded separately (`REACTION_BOUND`).
const LATE_STATE_SLACK: usize = 2;
/// From the first faulty frame the robot sent to the damping command it received.
const REACTION_BOUND: Duration = Duration::from_millis(100);

/// The first command the robot answered with `a` from `since` on, and how many commands after
/// it the first damping one came.
fn damping_after(s: &Service, a: Answer, since: Instant) -> (usize, usize) {
    let log = s.robot.log();
    let first = log
        .iter()
        .position(|r| r.at >= since && r.answered == a)
        .expect("the robot answered the fault");
    let damp = log[first..]
        .iter()
        .position(|r| is_damping(&r.cmd))
        .expect("a damping command after the fault");
    (first, damp)
}

#[test]
fn a_joint_velocity_beyond_its_limit_trips_and_an_implausible_one_is_refused() {
    let s = start("");
    s.walk();
    std::thread::sleep(Duration::from_millis(300));
    // FL thigh at 25 rad/s: beyond its 20 rad/s limit, plausible.
    let fast = Answer::JointVelocity {
        joint: 4,
        dq_radps: 25.0,
    };
    let t0 = Instant::now();
    s.robot.set(fast);
    let v = s.tripped("joint-velocity");
    assert_eq!(v["trip_joint"], "FL_thigh", "{v}");
    assert!(
        (v["trip_value"].as_f64().unwrap() - 25.0).abs() < 1e-3,
        "{v}"
    );
    // The overspeed must last safety.joint_velocity_persist_ms (10 ms, five periods) before
    // it trips; the next command damps.
    let (first, damp) = damping_after(&s, fast, t0);
    assert!(
        damp <= 5 + 1 + LATE_STATE_SLACK,
        "damping {damp} commands after the first fast state"
    );
    assert_reaction_within_bound(&s, first, damp);

    // 1e6 rad/s is no measurement: refused, counted, a bad state.
    s.robot.set(Answer::Standing);
    std::thread::sleep(Duration::from_millis(100));
    s.ok(&["clear"]);
    s.walk();
    std::thread::sleep(Duration::from_millis(300));
    let wild = Answer::JointVelocity {
        joint: 2,
        dq_radps: 1e6,
    };
    let t1 = Instant::now();
    s.robot.set(wild);
    let v = s.tripped("bad-state");
    assert!(v["link"]["bad_velocity"].as_u64().unwrap() > 0, "{v}");
    // Tripped on the first such state: the next command damps.
    let (first, damp) = damping_after(&s, wild, t1);
    assert!(
        damp <= 1 + LATE_STATE_SLACK,
        "damping {damp} commands after the first dq = 1e6"
    );
    assert_reaction_within_bound(&s, first, damp);
}

/// The damping command `damp` commands after log entry `first` reached the robot within
/// `REACTION_BOUND` of the faulty answer.
fn assert_reaction_within_bound(s: &Service, first: usize, damp: usize) {
    let log = s.robot.log();
    let after = log[first + damp].at.duration_since(log[first].at);
    assert!(after < REACTION_BOUND, "damping after {after:?}");
}

#[test]
fn one_state_beyond_the_speed_limit_an_impact_does_not_trip() {
    let s = start("");
    s.walk();
    std::thread::sleep(Duration::from_millis(300));
    // FL calf at 17 rad/s (its limit 15.89) in one state, as a foot strike back-drives it.
    let spike = Answer::JointVelocityFor {
        joint: 5,
        dq_radps: 17.0,
        frames: 1,
    };
    let t0 = Instant::now();
    s.robot.set(spike);
    let answered = || {
        s.robot
            .log()
            .iter()
            .any(|r| r.at >= t0 && r.answered == spike)
    };
    while !answered() {
        assert!(
            t0.elapsed() < Duration::from_secs(3),
            "the robot never answered the spike"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    let sent = s.robot.commands();
    while s.robot.commands() < sent + 50 {
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "the loop stopped sending"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    let v = s.must_status();
    assert_eq!(v["mode"], "Locomotion", "{v}");
    assert_eq!(v["trip"], Value::Null, "{v}");
    let log = s.robot.log();
    assert!(
        log[sent..].iter().all(|r| !is_damping(&r.cmd)),
        "a damping command after one fast state"
    );
}

#[test]
fn a_run_of_bad_crc_frames_trips_bad_frame_at_once_not_silence() {
    let s = start("");
    // Passive: counted, nothing to stop.
    s.robot.set(Answer::BadCrc);
    s.wait("bad CRC counted in Passive", Duration::from_secs(2), |v| {
        v["link"]["bad_crc"].as_u64().unwrap() > 10
    });
    s.robot.set(Answer::Standing);
    let accepted = s.must_status()["link"]["accepted"].as_u64().unwrap();
    s.wait("the robot answering", Duration::from_secs(2), |v| {
        v["robot_ok"] == true && v["link"]["accepted"].as_u64().unwrap() > accepted + 10
    });
    assert!(s.must_status()["trip"].is_null());

    s.walk();
    std::thread::sleep(Duration::from_millis(300));
    let t0 = Instant::now();
    s.robot.set(Answer::BadCrc);
    let v = s.tripped("bad-frame");
    assert!(v["link"]["bad_crc"].as_u64().unwrap() >= 3, "{v}");
    // Three refused frames in a row, read before the next tick: not the 400 ms of silence.
    let (first, damp) = damping_after(&s, Answer::BadCrc, t0);
    assert!(
        damp <= 4,
        "damping {damp} commands after the first bad frame"
    );
    assert_reaction_within_bound(&s, first, damp);
}

#[test]
fn a_150_ms_stall_of_the_service_trips_stall_within_two_ticks_of_resuming() {
    // 100 ms: below the 150 ms stop, above what a test machine usually stalls by itself.
    let s = start("stall_timeout_ms = 100\n");
    // A loaded machine may stall the service by itself: that trips `stall` as it should, and
    // the walk starts again (three attempts at most).
    let mut walker = None;
    for attempt in 1.. {
        s.ok(&["stand"]);
        walker = None;
        s.wait(
            "the stand-up ramp or a trip",
            Duration::from_secs(10),
            |v| v["ramp_done"] == true || !v["trip"].is_null(),
        );
        if s.must_status()["trip"].is_null() {
            walker = Some(s.cli_running(&["walk", "--vx", "0.2", "--for", "60"]));
            s.wait("walking or a trip", Duration::from_secs(5), |v| {
                v["mode"] == "Locomotion" || !v["trip"].is_null()
            });
            std::thread::sleep(Duration::from_millis(300));
        }
        let v = s.must_status();
        if v["trip"].is_null() {
            break;
        }
        assert!(
            v["trip"] == "stall" && attempt < 3,
            "before the stop, attempt {attempt}: {v}"
        );
        eprintln!("attempt {attempt}: the machine stalled the service by itself: {v}");
        s.ok(&["clear"]);
    }
    let t_stop = Instant::now();
    let stop = s.stopped();
    std::thread::sleep(Duration::from_millis(150));
    drop(stop);
    let v = s.tripped("stall");
    drop(walker);
    assert!(v["trip_value"].as_f64().unwrap() >= 0.14, "{v}");
    // Skipping what was already on its way when the signal landed, the first command after the
    // stop is the first after the gap (the robot gets nothing while the service is stopped).
    let settled = t_stop + Duration::from_millis(20);
    let log: Vec<Received> = s
        .robot
        .log()
        .into_iter()
        .filter(|r| r.at >= settled)
        .collect();
    assert!(
        log[0].at.duration_since(t_stop) >= Duration::from_millis(140),
        "a command {:?} into the stop",
        log[0].at.duration_since(t_stop)
    );
    let damp = log
        .iter()
        .position(|r| is_damping(&r.cmd))
        .expect("damping after the stall");
    assert!(
        damp <= 1,
        "damping at the {}th command after resuming",
        damp + 1
    );
}

#[test]
fn a_burst_of_64_requests_then_damp_damps() {
    let s = start("");
    // 16 clients with 4 requests each (the most each may have open), and `damp` behind them,
    // all sent while the service is stopped so that one wake-up finds all 65.
    let clients: Vec<Uav> = (0..17)
        .map(|k| Uav::new(&s.instance, &format!("burst_{k}")))
        .collect();
    for c in &clients {
        // Connected to the server before the burst.
        c.status();
    }
    let stop = s.stopped();
    let mut pending: Vec<PendingReply> = Vec::new();
    for c in &clients[..16] {
        for _ in 0..4 {
            pending.push(c.send(kind::STATUS));
        }
    }
    let damp = clients[16].send(kind::DAMP);
    std::thread::sleep(Duration::from_millis(100));
    drop(stop);
    let reply = receive(&damp, "damp");
    assert!(reply.accepted != 0, "damp after a burst: {}", reply.text());
    let v = s.tripped("cli-estop");
    let n = s.robot.commands();
    s.run.wait_until(
        "damping frames",
        Duration::from_secs(2),
        || s.robot.log()[n..].iter().any(|r| is_damping(&r.cmd)),
        String::new,
    );
    // Every one of the burst is answered, none refused for lack of room.
    for (k, p) in pending.iter().enumerate() {
        let r = receive(p, &format!("status request {k} of the burst"));
        assert!(r.accepted != 0, "request {k}: {}; status {v}", r.text());
    }
}

#[test]
fn a_request_that_reaches_the_loop_too_late_is_dropped_not_executed() {
    let s = start("");
    let op = Uav::new(&s.instance, "operator");
    op.status();
    // The CLI waits 1 s for its answer; the service is stopped for 0.7 s of it.
    let stop = s.stopped();
    let stand = op.send(kind::STAND);
    std::thread::sleep(Duration::from_millis(700));
    drop(stop);
    let r = receive(&stand, "the late stand");
    assert!(
        r.accepted == 0 && r.text().contains("dropped"),
        "a stand that took 0.7 s: {}",
        r.text()
    );
    let v = s.must_status();
    assert_eq!(v["mode"], "Passive", "a late stand moved the robot: {v}");
    assert!(v["requests"]["stale"].as_u64().unwrap() >= 1, "{v}");
}

#[test]
fn the_velocity_hold_runs_on_time_not_on_ticks() {
    // A stall below the stall timeout (the silence timeout, 1 s here): the command's 0.4 s
    // have passed when the loop resumes, however few ticks ran.
    let s = start("silence_timeout_ms = 1000\n");
    s.stand();
    let op = Uav::new(&s.instance, "operator");
    op.status();
    let walk = CommandMsg {
        kind: kind::WALK,
        source: 0,
        args: [0.2, 0.0, 0.0, 0.4],
    };
    let r = ipcsvc::call(&op.client, &s.instance, walk, Duration::from_secs(2)).unwrap();
    assert!(r.accepted != 0, "{}", r.text());
    let stop = s.stopped();
    std::thread::sleep(Duration::from_millis(600));
    drop(stop);
    let t = Instant::now();
    let v = s.must_status();
    assert!(
        t.elapsed() < Duration::from_millis(300),
        "status took {:?}",
        t.elapsed()
    );
    assert_eq!(v["command"][0], 0.0, "0.6 s after a 0.4 s walk: {v}");
    assert!(v["trip"].is_null(), "{v}");
}

#[test]
fn shutdown_damping_runs_on_time_not_on_ticks() {
    let mut s = start("");
    s.stand();
    let child = s.run.terminate();
    // Stopped right after SIGTERM, for longer than `safety.shutdown_damping_s` (1 s).
    std::thread::sleep(Duration::from_millis(50));
    let pid = child.id() as i32;
    // SAFETY: plain kill(2) on our own child.
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    let stop = Stopped(pid);
    let n = s.robot.commands();
    std::thread::sleep(Duration::from_millis(1200));
    drop(stop);
    // Bounded: past 5 s it is killed and the test fails with what it printed.
    child.finish(Duration::from_secs(5));
    let after = s.robot.commands() - n;
    // The second was spent stopped: a few frames at most, not another 500 ticks of damping.
    assert!(after < 100, "{after} damping frames after resuming");
}

#[test]
fn a_flood_from_the_robots_address_is_read_32_datagrams_a_drain_and_counted() {
    use himha::robot::udp::{MAX_DATAGRAMS_PER_DRAIN, RobotLink};
    let robot = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut link =
        RobotLink::open("127.0.0.1:0".parse().unwrap(), robot.local_addr().unwrap()).unwrap();
    let to = link.local_addr().unwrap();
    let mut frame = [0u8; LOWSTATE_LEN];
    // 60: more than a drain reads, fewer than the socket's buffer holds.
    for n in 0..60 {
        standing_state(n).encode(&mut frame);
        robot.send_to(&frame, to).unwrap();
    }
    // Loopback delivers at once; wait (bounded) until the socket has them.
    let deadline = Instant::now() + Duration::from_secs(2);
    while !himha::ipc::wake::wait_readable(&[link.fd()], Duration::from_millis(10)).unwrap()[0] {
        assert!(Instant::now() < deadline, "nothing arrived");
    }
    std::thread::sleep(Duration::from_millis(20));
    assert!(link.poll());
    let s = *link.stats();
    assert_eq!(s.datagrams, MAX_DATAGRAMS_PER_DRAIN, "{s:?}");
    assert_eq!(s.floods, 1, "{s:?}");
    // The rest waits for the next drain; the newest state wins in the end.
    assert!(link.poll());
    assert_eq!(link.stats().datagrams, 60);
    assert_eq!(link.stats().floods, 1);
    assert_eq!(link.latest().unwrap().tick, 59);
}

#[test]
fn in_mujoco_a_uav_requesting_after_stand_leaves_the_trunk_where_it_stood() {
    use himha::config::PlantConfig;
    use himha::plant::{GroundTruth, MujocoPlant, PlantHandle, PlantOptions, Scene};
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let instance = unique_instance("safety-mj");
    let cfg = PlantConfig::default();
    let model = root().join("assets/aliengo/aliengo.xml");
    let mj = MujocoPlant::new(&cfg, &model, "flat".parse::<Scene>().unwrap()).unwrap();
    let plant = PlantHandle::spawn_plant(
        mj,
        &cfg,
        "127.0.0.1:0".parse().unwrap(),
        PlantOptions {
            truth_instance: Some(instance.clone()),
        },
    )
    .unwrap();
    let config = format!(
        "[policy]\nmodel = {:?}\n[safety]\nsilence_timeout_ms = 400\n[link]\nenabled = false\n",
        root().join("policies/himha_test.onnx")
    );
    let run = Running::spawn(&config, plant.addr(), instance, &[]);
    let truth = || -> GroundTruth { plant.status().truth.expect("MuJoCo's ground truth") };
    run.wait_until(
        "the service to talk to the plant",
        Duration::from_secs(20),
        || run.status().is_some_and(|v| v["robot_ok"] == true),
        String::new,
    );
    run.stand();
    std::thread::sleep(Duration::from_millis(500));
    let before = truth();
    let uav = Uav::new(&run.instance, "fake_uav_mj");
    let t0 = Instant::now();
    let mut moved = 0.0f64;
    let mut refused = 0;
    while t0.elapsed() < Duration::from_secs(5) {
        let r = uav.dock_on();
        assert!(r.accepted == 0 && r.mode == 1, "{}", r.text());
        refused += 1;
        let t = truth();
        let d = ((t.pos_m[0] - before.pos_m[0]).powi(2) + (t.pos_m[1] - before.pos_m[1]).powi(2))
            .sqrt();
        moved = moved.max(d);
        std::thread::sleep(Duration::from_millis(200));
    }
    let after = truth();
    let v = run.must_status();
    assert_eq!(v["mode"], "StandUp", "{v}");
    assert!(refused >= 20, "{refused} requests");
    // Trotting in place drifts about 5 cm in 5 s; the still stand does not move.
    assert!(
        moved < 0.01,
        "the trunk moved {moved:.3} m: {before:?} -> {after:?}"
    );
    assert!((after.height_m - before.height_m).abs() < 0.01, "{after:?}");
}
