//! Each robot state goes to the UAV when it arrives, not at the loop's next tick, and the
//! controller does not notice: real UDP sockets on 127.0.0.1, real iceoryx2, real zenoh on
//! loopback (no scouting). The assertions are about order and equality, not microseconds.

mod common;

use std::net::{SocketAddr, TcpListener, UdpSocket};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::{SERVICE_TEST_BOUND, ServiceThread, bound, doing, test_name, within};

use himha::clock::monotonic_ns;
use himha::config::Config;
use himha::control::rt::{LoopState, RtLoop};
use himha::control::service::{ServiceOptions, run_service};
use himha::control::{Controller, Envelope, Mode, Request};
use himha::ipc::ring;
use himha::ipc::service as ipcsvc;
use himha::ipc::types::{LocoState, StateArrival};
use himha::ipc::wake::{self, Wake};
use himha::link::cdr::Imu;
use himha::link::zconf;
use himha::link::{LinkError, utc_now_ns};
use himha::policy::OnnxPolicy;
use himha::robot::udp::RobotLink;
use himha::robot::wire::{LOWCMD_LEN, LOWSTATE_LEN, LowState};
use zenoh::Wait;

/// Whether a datagram is ready on the link's socket within `timeout`.
fn readable(link: &RobotLink, timeout: Duration) -> bool {
    wake::wait_readable(&[link.fd()], timeout).unwrap()[0]
}

/// How long a zenoh session on loopback may take to open or close on a loaded machine.
const ZENOH_TIMEOUT: Duration = Duration::from_secs(15);
/// How long the link, the service and the robot may take to end once their stop flag is set.
const STOP_TIMEOUT: Duration = Duration::from_secs(10);

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The n-th state of a made-up but plausible stream: the legs and the IMU move a little.
fn state(n: u32) -> LowState {
    let mut s = LowState::default();
    let t = n as f32 * 0.02;
    let pose = [0.0, 0.8, -1.5];
    for (i, m) in s.motors.iter_mut().take(12).enumerate() {
        m.q_rad = pose[i % 3] + 0.05 * (t + i as f32).sin();
        m.dq_radps = 0.05 * (t + i as f32).cos();
    }
    let (h, c) = ((0.02 * t.sin()) * 0.5, 1.0f32);
    let norm = (c * c + h * h).sqrt();
    s.imu.quaternion_wxyz = [c / norm, h / norm, 0.0, 0.0];
    s.imu.gyroscope_radps = [0.1 * t.cos(), 0.05 * t.sin(), 0.0];
    s.imu.accelerometer_mps2 = [0.0, 0.0, 9.81];
    s.tick = n;
    s
}

/// What the robot answers to command `n`: a state, a frame with a broken CRC, or nothing.
fn answer(n: u32) -> Option<[u8; LOWSTATE_LEN]> {
    if n % 13 == 6 {
        return None;
    }
    let mut frame = [0u8; LOWSTATE_LEN];
    state(n).encode(&mut frame);
    if n % 7 == 3 {
        frame[LOWSTATE_LEN - 1] ^= 0x5A;
    }
    Some(frame)
}

struct Side {
    rt: RtLoop<OnnxPolicy>,
    st: LoopState,
    robot: UdpSocket,
    requests: ring::Producer<(u64, Envelope)>,
    arrivals: ring::Consumer<StateArrival>,
    snapshots: ring::Consumer<LocoState>,
    commands: Vec<[u8; LOWCMD_LEN]>,
}

impl Side {
    fn new(cfg: &Config) -> Side {
        let robot = UdpSocket::bind("127.0.0.1:0").unwrap();
        robot
            .set_read_timeout(Some(Duration::from_secs(10)))
            .unwrap();
        let link =
            RobotLink::open("127.0.0.1:0".parse().unwrap(), robot.local_addr().unwrap()).unwrap();
        let (engine, contract) = OnnxPolicy::load(&cfg.resolve(&cfg.policy.model), cfg).unwrap();
        let (snap_tx, snapshots) = ring::channel(1024);
        let (arr_tx, arrivals) = ring::channel(1024);
        let (requests, req_rx) = ring::channel(8);
        let (rep_tx, _rep_rx) = ring::channel(8);
        // Timings are not compared: a full ring only counts what it drops.
        let (timing_tx, _timing_rx) = ring::channel(8);
        let rt = RtLoop {
            link,
            controller: Controller::new(cfg, engine, contract),
            period_ns: 2_000_000,
            snapshots: snap_tx,
            arrivals: arr_tx,
            wake: Arc::new(Wake::new().unwrap()),
            requests: req_rx,
            urgent: ring::channel(1).1,
            replies: rep_tx,
            timings: timing_tx,
            stop: Arc::new(AtomicBool::new(false)),
            max_ticks: None,
            shutdown_damping_ns: 0,
        };
        Side {
            rt,
            st: LoopState::new(monotonic_ns()),
            robot,
            requests,
            arrivals,
            snapshots,
            commands: Vec::new(),
        }
    }

    /// One tick, then the robot's side: take the command, answer it.
    fn tick_and_answer(&mut self) -> Option<[u8; LOWSTATE_LEN]> {
        self.rt.tick(&mut self.st, monotonic_ns());
        let mut cmd = [0u8; LOWCMD_LEN];
        let (len, from) = self.robot.recv_from(&mut cmd).unwrap();
        assert_eq!(len, LOWCMD_LEN);
        self.commands.push(cmd);
        let reply = answer(self.commands.len() as u32);
        if let Some(frame) = reply {
            self.robot.send_to(&frame, from).unwrap();
        }
        reply
    }
}

#[test]
fn reading_the_answer_between_ticks_changes_no_command() {
    // Each robot read waits at most 10 s; the whole test, 600 ticks, far less than this.
    let _bound = bound(SERVICE_TEST_BOUND);
    let mut cfg = Config {
        base_dir: repo().join("config"),
        ..Config::default()
    };
    cfg.safety.silence_timeout_ms = 1000.0;
    cfg.modes.stand_duration_s = 0.2;
    // The velocity hold runs on the clock, and the two loops tick at different moments: a
    // hold longer than the test keeps the command the same in both.
    cfg.command.timeout_s = 30.0;
    // `early` waits for each answer and hands it over at once; `at_tick` leaves it in the
    // socket until its next tick, as the loop did before.
    let mut early = Side::new(&cfg);
    let mut at_tick = Side::new(&cfg);
    let mut handed_over_early = 0;
    for k in 0..600u64 {
        if k == 20 {
            for s in [&mut early, &mut at_tick] {
                s.requests
                    .push((1, Envelope::operator(Request::Stand, monotonic_ns())))
                    .unwrap();
            }
        }
        if k == 200 {
            let walk = Request::Walk {
                vx_mps: 0.3,
                vy_mps: 0.0,
                wz_radps: 0.2,
                hold_s: 30.0,
            };
            for s in [&mut early, &mut at_tick] {
                s.requests
                    .push((2, Envelope::operator(walk, monotonic_ns())))
                    .unwrap();
            }
        }
        // A tick hands over a state it read itself; none is left at this point.
        while early.arrivals.pop().is_some() {}
        let reply = early.tick_and_answer();
        assert!(
            early.arrivals.pop().is_none(),
            "tick {k}: nothing new to hand over"
        );
        let until = monotonic_ns()
            + if reply.is_some() {
                5_000_000_000
            } else {
                30_000_000
            };
        early.rt.await_state(&mut early.st, until);
        let valid = reply.is_some_and(|f| LowState::decode(&f).is_ok());
        match early.arrivals.pop() {
            Some(a) => {
                assert!(
                    valid,
                    "tick {k}: an arrival for a frame that was not a state"
                );
                // Handed over before the tick that will use it.
                assert_eq!(a.first_tick, k + 1);
                assert_eq!(a.robot_tick, early.commands.len() as u32);
                handed_over_early += 1;
            }
            None => assert!(!valid, "tick {k}: a valid answer not handed over"),
        }

        at_tick.tick_and_answer();
        if reply.is_some() {
            assert!(
                readable(&at_tick.rt.link, Duration::from_secs(5)),
                "tick {k}: answer in the socket"
            );
        } else {
            assert!(!readable(&at_tick.rt.link, Duration::from_millis(30)));
        }
    }
    assert!(
        handed_over_early > 400,
        "{handed_over_early} states handed over early"
    );
    assert_eq!(early.rt.controller.mode(), Mode::Locomotion);
    assert!(
        early.rt.controller.policy().last().steps > 30,
        "the policy ran"
    );
    assert_eq!(early.commands.len(), at_tick.commands.len());
    for (k, (a, b)) in early.commands.iter().zip(&at_tick.commands).enumerate() {
        assert!(a == b, "command {k} differs");
    }
    // The last answer is still in `at_tick`'s socket.
    at_tick.rt.link.drain();
    assert_eq!(early.rt.link.stats(), at_tick.rt.link.stats());
    assert!(early.rt.link.stats().bad_crc > 50);
    // The same snapshots, bar the timing fields.
    let mut n = 0;
    while let (Some(a), Some(b)) = (early.snapshots.pop(), at_tick.snapshots.pop()) {
        assert_eq!(
            (a.tick, a.mode, a.robot_tick),
            (b.tick, b.mode, b.robot_tick)
        );
        assert_eq!(a.q_target_rad, b.q_target_rad, "tick {}", a.tick);
        assert_eq!(a.tau_cmd_nm, b.tau_cmd_nm, "tick {}", a.tick);
        assert_eq!(a.actions, b.actions, "tick {}", a.tick);
        n += 1;
    }
    assert_eq!(n, 600);
}

/// A robot on 127.0.0.1 that answers the n-th command with state n and notes when it got each
/// command and sent each answer (UTC ns, indexed by n). Dropping it stops its thread (bounded).
struct NumberedRobot {
    addr: SocketAddr,
    sent_utc_ns: Arc<Vec<AtomicU64>>,
    command_utc_ns: Arc<Vec<AtomicU64>>,
    _thread: ServiceThread<()>,
}

const FRAMES: usize = 1 << 14;

impl NumberedRobot {
    fn spawn() -> NumberedRobot {
        let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
        socket
            .set_read_timeout(Some(Duration::from_millis(50)))
            .unwrap();
        let table = || Arc::new((0..FRAMES).map(|_| AtomicU64::new(0)).collect::<Vec<_>>());
        let (sent_utc_ns, command_utc_ns) = (table(), table());
        let stop = Arc::new(AtomicBool::new(false));
        let addr = socket.local_addr().unwrap();
        let thread = {
            let (sent, cmd, flag) = (
                Arc::clone(&sent_utc_ns),
                Arc::clone(&command_utc_ns),
                Arc::clone(&stop),
            );
            // It reads with a 50 ms timeout, so it sees its stop flag that often.
            ServiceThread::spawn("the numbered robot", stop, move || {
                let mut buf = [0u8; 2048];
                let mut frame = [0u8; LOWSTATE_LEN];
                let mut n = 0usize;
                while !flag.load(Ordering::Relaxed) && n + 1 < FRAMES {
                    let Ok((_, from)) = socket.recv_from(&mut buf) else {
                        continue;
                    };
                    n += 1;
                    cmd[n].store(utc_now_ns(), Ordering::Relaxed);
                    let mut s = state(n as u32);
                    s.imu.accelerometer_mps2[0] = n as f32;
                    s.encode(&mut frame);
                    sent[n].store(utc_now_ns(), Ordering::Relaxed);
                    let _ = socket.send_to(&frame, from);
                }
            })
        };
        NumberedRobot {
            addr,
            sent_utc_ns,
            command_utc_ns,
            _thread: thread,
        }
    }
}

#[test]
fn the_uav_gets_each_state_before_the_next_tick_stamped_with_its_arrival() {
    let _bound = bound(SERVICE_TEST_BOUND);
    static N: AtomicUsize = AtomicUsize::new(0);
    let mut cfg = Config::load(&repo().join("config/stub.toml")).unwrap();
    cfg.ipc.instance = format!(
        "arrival-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::SeqCst)
    );
    // A slow loop (20 ms periods, the policy every tick: the same 50 Hz policy rate) leaves a
    // wide gap between a state's arrival and the tick that reads it.
    cfg.control_loop.rate_hz = 50.0;
    cfg.control_loop.policy_decimation = 1;
    cfg.safety.silence_timeout_ms = 1000.0;
    cfg.robot.bind = "127.0.0.1:0".parse().unwrap();
    cfg.link.connect = Vec::new();
    cfg.link.publish_always = true;
    cfg.link.publish_rate_hz = 200.0;
    let robot = NumberedRobot::spawn();
    cfg.robot.address = robot.addr;

    // Dropped (a failed test), each thread gets its stop flag set.
    let stop = Arc::new(AtomicBool::new(false));
    let service = {
        let cfg = cfg.clone();
        let opts = ServiceOptions {
            instance: cfg.ipc.instance.clone(),
            duration: Some(Duration::from_secs(120)),
            stop: Arc::clone(&stop),
        };
        ServiceThread::spawn("the service", stop, move || run_service(&cfg, opts))
    };
    let (link, endpoint) = link_on_free_port(&cfg);

    // The UAV: its own session, connecting to the link over loopback, no scouting.
    let zc = zconf::connect_only(std::slice::from_ref(&endpoint)).unwrap();
    let session = within(ZENOH_TIMEOUT, "the UAV's session to open", move || {
        zenoh::open(zc).wait()
    })
    .unwrap();
    // (frame number, header stamp, received at), UTC ns.
    let got: Arc<Mutex<Vec<(usize, u64, u64)>>> = Arc::default();
    let sub = {
        let got = Arc::clone(&got);
        session
            .declare_subscriber(cfg.link.imu_key.clone())
            .callback(move |s| {
                let now = utc_now_ns();
                if let Ok(m) = Imu::decode(&s.payload().to_bytes()) {
                    let n = m.linear_acceleration_mps2[0] as usize;
                    got.lock().unwrap().push((n, m.stamp.utc_ns(), now));
                }
            })
            .wait()
            .unwrap()
    };

    // The service's own record of each state's stamp, from its state topic.
    let node = ipcsvc::node(&cfg.ipc.instance, "arrival_test").unwrap();
    let t0 = Instant::now();
    doing(&test_name(), "the service's state topic");
    let states = loop {
        match ipcsvc::state_subscriber(&node, &cfg.ipc.instance, 512) {
            Ok(s) => break s,
            Err(_) if t0.elapsed() < Duration::from_secs(30) => {
                std::thread::sleep(Duration::from_millis(20))
            }
            Err(e) => panic!("{e}"),
        }
    };
    let mut stamp_of = std::collections::HashMap::new();
    doing(&test_name(), "150 Imu messages");
    let t0 = Instant::now();
    while got.lock().unwrap().len() < 150 && t0.elapsed() < Duration::from_secs(60) {
        while let Ok(Some(s)) = states.receive() {
            stamp_of.insert(s.robot_tick as usize, s.state_utc_ns);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    drop(sub);
    std::thread::sleep(Duration::from_millis(100));
    while let Ok(Some(s)) = states.receive() {
        stamp_of.insert(s.robot_tick as usize, s.state_utc_ns);
    }
    link.stop(STOP_TIMEOUT);
    service.stop(STOP_TIMEOUT).unwrap();
    within(ZENOH_TIMEOUT, "the UAV's session to close", move || {
        session.close().wait()
    })
    .unwrap();

    let got = got.lock().unwrap().clone();
    assert!(got.len() >= 100, "{} Imu messages", got.len());
    let (mut before_next_tick, mut same_stamp, mut checked) = (0, 0, 0);
    for &(n, stamp, received) in &got {
        assert!(n > 0 && n + 1 < FRAMES, "frame number {n}");
        let sent = robot.sent_utc_ns[n].load(Ordering::Relaxed);
        // The stamp is the datagram's arrival: after the robot sent it, before the UAV got it.
        assert!(
            sent <= stamp && stamp <= received,
            "frame {n}: {sent} {stamp} {received}"
        );
        // The service recorded the same stamp for the tick that used the frame.
        if let Some(&s) = stamp_of.get(&n) {
            checked += 1;
            same_stamp += usize::from(s == stamp);
        }
        // The next command is computed from this frame at the loop's next tick.
        let next = robot.command_utc_ns[n + 1].load(Ordering::Relaxed);
        before_next_tick += usize::from(next == 0 || received < next);
    }
    assert!(
        checked > got.len() / 2,
        "{checked} of {} matched to a tick",
        got.len()
    );
    assert_eq!(
        same_stamp, checked,
        "recorded stamps equal the Imu header stamps"
    );
    // Before, the Imu left only after the next tick had read the frame: never before it. A busy
    // machine may hold a thread back now and then; most must still be early.
    assert!(
        before_next_tick * 4 >= got.len() * 3,
        "{before_next_tick} of {} Imu messages before the next tick",
        got.len()
    );
}

/// The link on `cfg`'s settings, listening on a free loopback TCP port; its endpoint. The link
/// does not say which port a `:0` listener got, so the port is picked first (bound, released):
/// another process would have to take this very port in between, and then the link's session
/// fails to open and another port is tried.
fn link_on_free_port(cfg: &Config) -> (ServiceThread<himha::link::LinkReport>, String) {
    const TRIES: usize = 5;
    for attempt in 1..=TRIES {
        let port = TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let mut link_cfg = cfg.link.clone();
        link_cfg.listen = vec![endpoint.clone()];
        let stop = Arc::new(AtomicBool::new(false));
        let (instance, flag) = (cfg.ipc.instance.clone(), Arc::clone(&stop));
        // In peer mode `spawn` opens the zenoh session before it returns.
        let spawned = within(ZENOH_TIMEOUT, "the link to open its session", move || {
            himha::link::spawn(&link_cfg, &instance, flag)
        });
        match spawned {
            Ok(h) => {
                let link =
                    ServiceThread::spawn("the UAV link thread", stop, move || match h.join() {
                        Ok(r) => r,
                        Err(p) => std::panic::resume_unwind(p),
                    });
                return (link, endpoint);
            }
            Err(LinkError::Open(e)) if attempt < TRIES => {
                eprintln!("the link could not listen on {endpoint} ({e}); another port")
            }
            Err(e) => panic!("the link on {endpoint}: {e}"),
        }
    }
    unreachable!()
}
