//! The UAV link end to end: the service in-process on the stub plant (127.0.0.1), the link
//! beside it, and a separate zenoh peer on loopback playing the UAV. No multicast; every test
//! has its own ports and IPC instance, so they run in parallel with the rest of `cargo test`.

mod common;

use std::fmt::Write as _;
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, Once};
use std::time::{Duration, Instant};

use common::{Proc, SERVICE_TEST_BOUND, ServiceThread, bound, doing};
use common::{output_within, test_name, within};
use himha::config::Config;
use himha::control::Mode;
use himha::control::service::{RunSummary, ServiceError, ServiceOptions, run_service};
use himha::ipc::service::{self as ipcsvc, CommandClient, StateSubscriber};
use himha::ipc::types::{CommandMsg, LocoState, ReplyMsg, kind};
use himha::link::calm::CalmParams;
use himha::link::cdr::{self, Imu, TwistStamped};
use himha::link::status::DockingStatus;
use himha::link::uav::{self, DockPlan, UavOptions};
use himha::link::{LinkError, LinkReport, parse_attachment};
use himha::plant::PlantHandle;
use iceoryx2::prelude::{Node, ipc};
use zenoh::Wait;
use zenoh::qos::CongestionControl;

const REQUEST_KEY: &str = "quadruped/docking/request";
const IMU_KEY: &str = "quadruped/imu";
const VELOCITY_KEY: &str = "quadruped/velocity";
const STATUS_KEY: &str = "quadruped/docking/status";

/// How long opening or closing a zenoh session on loopback may take on a loaded machine.
const ZENOH_TIMEOUT: Duration = Duration::from_secs(15);
/// How long the link (and a refresher) may take to end once its stop flag is set.
const STOP_TIMEOUT: Duration = Duration::from_secs(5);
/// How long the service may take to end once its stop flag is set (it ends in damping).
const SERVICE_STOP_TIMEOUT: Duration = Duration::from_secs(10);
/// A command-line process that runs for a few seconds (`himha uav --duration 3`).
const CLI_TIMEOUT: Duration = Duration::from_secs(30);

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn unique_instance() -> String {
    static N: AtomicUsize = AtomicUsize::new(0);
    format!(
        "uavlink-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::SeqCst)
    )
}

/// A loopback TCP port for a zenoh listener. The link does not report which port a `:0`
/// listener got, so one is picked here (bound once, then released): another process would have
/// to bind this very port in the moment between, and the kernel hands ephemeral ports out in
/// turn, not the same one again at once. The listeners that bind it retry on another port.
fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// How many ports a listener tries before the test gives up.
const PORT_TRIES: usize = 5;

fn open_session(cfg: zenoh::Config, what: &str) -> zenoh::Result<zenoh::Session> {
    within(ZENOH_TIMEOUT, what, move || zenoh::open(cfg).wait())
}

fn close_session(session: zenoh::Session, what: &str) {
    within(ZENOH_TIMEOUT, what, move || session.close().wait()).unwrap();
}

/// config/stub.toml on loopback, with a quick stand, a short lease and a loop that tolerates
/// a busy test machine (the supervisor is not what these tests are about). The link listens on
/// `listen`; [`Link::listen`] replaces it with a free port.
fn test_config(listen: &str) -> Config {
    let mut cfg = Config::load(&repo().join("config/stub.toml")).unwrap();
    cfg.ipc.instance = unique_instance();
    cfg.robot.bind = "127.0.0.1:0".parse().unwrap();
    common::tolerant_of_load(&mut cfg);
    cfg.link.enabled = true;
    cfg.link.mode = "peer".into();
    cfg.link.listen = vec![listen.to_owned()];
    cfg.link.connect = Vec::new();
    cfg.link.lease_s = 0.5;
    cfg.link.publish_rate_hz = 50.0;
    cfg.link.publish_always = false;
    cfg.validate().unwrap();
    cfg
}

/// `run_service` on its own thread against a stub plant; a test that fails stops it (the
/// thread's stop flag is set when it is dropped).
struct Service {
    thread: Option<ServiceThread<Result<RunSummary, ServiceError>>>,
    plant: Option<PlantHandle>,
}

impl Service {
    fn start(cfg: &Config) -> Service {
        let plant = PlantHandle::spawn(&cfg.plant, "127.0.0.1:0".parse().unwrap()).unwrap();
        let mut cfg = cfg.clone();
        cfg.robot.address = plant.addr();
        let stop = Arc::new(AtomicBool::new(false));
        let opts = ServiceOptions {
            instance: cfg.ipc.instance.clone(),
            duration: Some(Duration::from_secs(180)),
            stop: Arc::clone(&stop),
        };
        let what = format!("the service {}", cfg.ipc.instance);
        let thread = ServiceThread::spawn(what, stop, move || run_service(&cfg, opts));
        Service {
            thread: Some(thread),
            plant: Some(plant),
        }
    }

    fn plant(&self) -> &PlantHandle {
        self.plant.as_ref().unwrap()
    }

    fn stop(mut self) -> RunSummary {
        doing(&test_name(), "the service to stop");
        let s = self
            .thread
            .take()
            .unwrap()
            .stop(SERVICE_STOP_TIMEOUT)
            .unwrap();
        self.plant.take().unwrap().stop();
        s
    }
}

/// The link thread and its stop flag; dropping it (a failed test) sets the flag.
struct Link {
    thread: ServiceThread<LinkReport>,
}

impl Link {
    /// Starts the link as `cfg` says (an endpoint the test chose, or a client's `connect`).
    fn start(cfg: &Config) -> Link {
        Link::try_start(cfg).unwrap_or_else(|e| panic!("the link: {e}"))
    }

    fn try_start(cfg: &Config) -> Result<Link, LinkError> {
        let stop = Arc::new(AtomicBool::new(false));
        let (link_cfg, instance, flag) = (cfg.link.clone(), cfg.ipc.instance.clone(), stop.clone());
        // In peer mode `spawn` opens the zenoh session before it returns.
        let handle = within(ZENOH_TIMEOUT, "the link to open its session", move || {
            himha::link::spawn(&link_cfg, &instance, flag)
        })?;
        let thread = ServiceThread::spawn(
            "the UAV link thread (its stop flag is set: it takes long to stop)",
            stop,
            move || match handle.join() {
                Ok(r) => r,
                Err(p) => std::panic::resume_unwind(p),
            },
        );
        Ok(Link { thread })
    }

    /// Starts the link listening on a free loopback port with `scheme` (tcp, tls), another port
    /// if that one was taken in the meantime; `cfg`'s listen endpoint says which it got.
    fn listen(cfg: &mut Config, scheme: &str) -> Link {
        for attempt in 1..=PORT_TRIES {
            cfg.link.listen = vec![format!("{scheme}/127.0.0.1:{}", free_port())];
            match Link::try_start(cfg) {
                Ok(link) => return link,
                Err(LinkError::Open(e)) if attempt < PORT_TRIES => {
                    eprintln!(
                        "the link could not listen on {:?} ({e}); another port",
                        cfg.link.listen
                    )
                }
                Err(e) => panic!("the link on {:?}: {e}", cfg.link.listen),
            }
        }
        unreachable!()
    }

    /// Stops the link: it must end within [`STOP_TIMEOUT`] of its stop flag, else the test
    /// fails saying it took long to stop.
    fn stop(self) -> LinkReport {
        doing(&test_name(), "the link to stop");
        let r = self.thread.stop(STOP_TIMEOUT);
        println!("{r}");
        r
    }
}

/// The test's own view of the service over the IPC (a separate node, like `himha status`).
struct Observer {
    _node: Node<ipc::Service>,
    sub: StateSubscriber,
    client: CommandClient,
    instance: String,
    last: Option<LocoState>,
}

impl Observer {
    fn connect(instance: &str) -> Observer {
        let t0 = Instant::now();
        loop {
            let attempt = ipcsvc::node(instance, "uavlink_test").and_then(|node| {
                let sub = ipcsvc::state_subscriber(&node, instance, 512)?;
                let client = ipcsvc::command_client(&node, instance)?;
                Ok((node, sub, client))
            });
            match attempt {
                Ok((node, sub, client)) => {
                    return Observer {
                        _node: node,
                        sub,
                        client,
                        instance: instance.to_owned(),
                        last: None,
                    };
                }
                Err(e) if t0.elapsed() > Duration::from_secs(20) => panic!("no service: {e}"),
                Err(_) => std::thread::sleep(Duration::from_millis(20)),
            }
        }
    }

    fn latest(&mut self) -> Option<LocoState> {
        while let Some(s) = self.sub.receive().unwrap() {
            self.last = Some(*s.payload());
        }
        self.last
    }

    fn wait(
        &mut self,
        what: &str,
        timeout: Duration,
        ok: impl Fn(&LocoState) -> bool,
    ) -> LocoState {
        let t0 = Instant::now();
        loop {
            if let Some(s) = self.latest()
                && ok(&s)
            {
                return s;
            }
            if t0.elapsed() > timeout {
                let s = self.latest();
                panic!(
                    "timed out waiting for {what}; last: {}",
                    s.map_or("no state".into(), |s| describe(&s))
                );
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    fn call(&self, k: u32, args: [f32; 4]) -> ReplyMsg {
        let msg = CommandMsg {
            kind: k,
            source: 0,
            args,
        };
        ipcsvc::call(&self.client, &self.instance, msg, Duration::from_secs(2)).unwrap()
    }

    /// Passive -> StandUp (ramp done) -> Locomotion at `vx`.
    fn stand_and_walk(&mut self, vx: f32) {
        self.wait("the robot's state", Duration::from_secs(10), |s| {
            s.robot_ok == 1 && s.state_utc_ns != 0
        });
        let r = self.call(kind::STAND, [0.0; 4]);
        assert!(r.accepted != 0, "stand: {}", r.text());
        self.wait("the stand to finish", Duration::from_secs(10), |s| {
            s.mode == Mode::StandUp as u8 && s.ramp_done != 0
        });
        let r = self.call(kind::WALK, [vx, 0.0, 0.0, 120.0]);
        assert!(r.accepted != 0, "walk: {}", r.text());
        self.wait("Locomotion", Duration::from_secs(5), |s| {
            s.mode == Mode::Locomotion as u8 && s.policy_steps > 0
        });
    }
}

fn describe(s: &LocoState) -> String {
    format!(
        "mode {} D={} lease_valid={} lease_expired={} obs[45]={} command {:?} trip {} \
         (joint {}, value {})",
        Mode::from_u8(s.mode).map_or("?", |m| m.name()),
        s.docking,
        s.lease_valid,
        s.lease_expired,
        s.obs[45],
        s.command,
        s.trip_cause,
        s.trip_joint,
        s.trip_value
    )
}

/// D as the policy saw it in its newest observation (46 values per step, newest first).
fn policy_d(s: &LocoState) -> f32 {
    assert!(s.obs_len >= 46, "obs_len {}", s.obs_len);
    s.obs[45]
}

/// One message as the UAV received it.
#[derive(Clone)]
struct Got {
    at: Instant,
    payload: Vec<u8>,
    attachment: Option<Vec<u8>>,
}

/// Everything that arrives on one key, kept in order.
#[derive(Clone, Default)]
struct Inbox(Arc<Mutex<Vec<Got>>>);

impl Inbox {
    fn count(&self) -> usize {
        self.0.lock().unwrap().len()
    }

    /// Whether anything has arrived within `timeout` (polled; the caller says why not).
    fn any_within(&self, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        while self.count() == 0 && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(10));
        }
        self.count() > 0
    }

    fn count_between(&self, a: Instant, b: Instant) -> usize {
        self.0
            .lock()
            .unwrap()
            .iter()
            .filter(|g| g.at >= a && g.at < b)
            .count()
    }

    fn last(&self) -> Option<Got> {
        self.0.lock().unwrap().last().cloned()
    }

    fn all(&self) -> Vec<Got> {
        self.0.lock().unwrap().clone()
    }

    fn status(&self) -> Option<DockingStatus> {
        self.last()
            .map(|g| DockingStatus::decode(&g.payload).expect("status decodes"))
    }

    fn wait_status(
        &self,
        what: &str,
        timeout: Duration,
        ok: impl Fn(&DockingStatus) -> bool,
    ) -> DockingStatus {
        let t0 = Instant::now();
        loop {
            if let Some(s) = self.status()
                && ok(&s)
            {
                return s;
            }
            assert!(
                t0.elapsed() < timeout,
                "timed out waiting for status {what}; last: {:?}",
                self.status()
            );
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

/// The UAV: a zenoh peer that connects to the robot, nothing else (no listener, no scouting).
struct Uav {
    session: zenoh::Session,
    imu: Inbox,
    velocity: Inbox,
    status: Inbox,
    _subs: Vec<zenoh::pubsub::Subscriber<()>>,
}

fn peer_config(endpoint: &str, tls_file: Option<&Path>) -> zenoh::Config {
    loopback_peer(&[], &[endpoint], tls_file)
}

/// A zenoh peer on the given endpoints only (no scouting), with `tls_file`'s settings if any.
fn loopback_peer(listen: &[&str], connect: &[&str], tls_file: Option<&Path>) -> zenoh::Config {
    let mut c = match tls_file {
        Some(f) => zenoh::Config::from_file(f).unwrap(),
        None => zenoh::Config::default(),
    };
    c.insert_json5("mode", r#""peer""#).unwrap();
    let list = |e: &[&str]| serde_json::to_string(e).unwrap();
    c.insert_json5("listen/endpoints", &list(listen)).unwrap();
    c.insert_json5("connect/endpoints", &list(connect)).unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    c.insert_json5("scouting/gossip/enabled", "false").unwrap();
    c
}

impl Uav {
    fn connect(endpoint: &str, tls_file: Option<&Path>) -> Uav {
        let session = open_session(peer_config(endpoint, tls_file), "the UAV's session to open")
            .unwrap_or_else(|e| panic!("the UAV's session to {endpoint}: {e}"));
        let (imu, velocity, status) = (Inbox::default(), Inbox::default(), Inbox::default());
        let mut subs = Vec::new();
        for (key, inbox) in [
            (IMU_KEY, &imu),
            (VELOCITY_KEY, &velocity),
            (STATUS_KEY, &status),
        ] {
            let inbox = inbox.clone();
            subs.push(
                session
                    .declare_subscriber(key)
                    .callback(move |s| {
                        inbox.0.lock().unwrap().push(Got {
                            at: Instant::now(),
                            payload: s.payload().to_bytes().into_owned(),
                            attachment: s.attachment().map(|a| a.to_bytes().into_owned()),
                        })
                    })
                    .wait()
                    .unwrap(),
            );
        }
        Uav {
            session,
            imu,
            velocity,
            status,
            _subs: subs,
        }
    }

    /// One request, sent as a UAV must send it: reliable, never dropped locally.
    fn request(&self, payload: Vec<u8>) {
        self.session
            .put(REQUEST_KEY, payload)
            .congestion_control(CongestionControl::Block)
            .wait()
            .unwrap();
    }

    /// Refreshes "docking on" every 100 ms until stopped; its result is how many it sent.
    fn keep_docking(&self) -> ServiceThread<u64> {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&stop);
        let session = self.session.clone();
        ServiceThread::spawn("the UAV's docking refresher", stop, move || {
            let mut n = 0;
            while !flag.load(Ordering::Relaxed) {
                session
                    .put(REQUEST_KEY, cdr::encode_bool(true))
                    .congestion_control(CongestionControl::Block)
                    .wait()
                    .unwrap();
                n += 1;
                std::thread::sleep(Duration::from_millis(100));
            }
            n
        })
    }

    /// The peers this UAV's session is connected to.
    fn peers(&self) -> Vec<zenoh::session::ZenohId> {
        self.session.info().peers_zid().wait().collect()
    }

    fn close(self) {
        drop(self._subs);
        close_session(self.session, "the UAV's session to close");
    }
}

#[test]
fn docking_over_zenoh_streams_at_rate_and_the_lease_holds_the_posture() {
    let _bound = bound(SERVICE_TEST_BOUND);
    let mut cfg = test_config("tcp/127.0.0.1:0");
    // The link first: it waits for the service.
    let link = Link::listen(&mut cfg, "tcp");
    let service = Service::start(&cfg);
    let mut obs = Observer::connect(&cfg.ipc.instance);
    let uav = Uav::connect(&cfg.link.listen[0], None);

    obs.stand_and_walk(0.2);
    let s = obs.wait("a policy step without D", Duration::from_secs(2), |s| {
        policy_d(s) == 0.0
    });
    assert_eq!(s.docking, 0);
    // Outside docking only the status flows.
    let t0 = Instant::now();
    uav.status
        .wait_status("Locomotion", Duration::from_secs(5), |s| {
            s.service && s.mode == "Locomotion" && !s.docking
        });
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(uav.imu.count_between(t0, Instant::now()), 0);

    // Docking on, refreshed like a UAV does.
    let refresher = uav.keep_docking();
    let s = obs.wait("Docking with D = 1", Duration::from_secs(3), |s| {
        s.mode == Mode::Docking as u8 && s.docking == 1 && policy_d(s) == 1.0
    });
    assert_eq!(s.lease_valid, 1);
    assert!((s.command[0] - 0.2).abs() < 1e-6, "{}", describe(&s));

    // The rate, over a 2 s window after the stream settled. Never above it; and the cadence,
    // from the link's own send stamps, is the period: a loaded machine holds the link thread
    // back now and then (missed slots are skipped, not caught up), which leaves a few long gaps
    // and fewer messages (69 of 100 seen with two suites at once, load 12 on 2 cores), but
    // not a different median interval.
    std::thread::sleep(Duration::from_millis(300));
    let a = Instant::now();
    std::thread::sleep(Duration::from_secs(2));
    let b = Instant::now();
    let expected = 2.0 * cfg.link.publish_rate_hz as f64;
    let period_s = 1.0 / cfg.link.publish_rate_hz as f64;
    for (key, inbox) in [(IMU_KEY, &uav.imu), (VELOCITY_KEY, &uav.velocity)] {
        let n = inbox.count_between(a, b);
        assert!(
            n as f64 <= 1.2 * expected && n as f64 >= 0.5 * expected,
            "{key}: {n} messages in 2 s, expected {expected} (at most 20% more, at least half)"
        );
        let mut gaps_s: Vec<f64> = inbox
            .all()
            .iter()
            .filter(|g| g.at >= a && g.at < b)
            .map(|g| {
                parse_attachment(g.attachment.as_deref().unwrap())
                    .unwrap()
                    .1
            })
            .collect::<Vec<u64>>()
            .windows(2)
            .map(|w| w[1].saturating_sub(w[0]) as f64 * 1e-9)
            .collect();
        gaps_s.sort_by(f64::total_cmp);
        let median_s = gaps_s[gaps_s.len() / 2];
        assert!(
            (median_s - period_s).abs() <= 0.1 * period_s,
            "{key}: median interval {median_s} s, period {period_s} s"
        );
    }
    let st = uav
        .status
        .wait_status("docking", Duration::from_secs(1), |s| {
            s.docking && s.lease_valid
        });
    assert_eq!(st.mode, "Docking");

    // What arrived is the robot's state, in ROS conventions, with rising sequence numbers.
    let got = uav.imu.last().unwrap();
    let imu = Imu::decode(&got.payload).unwrap();
    assert_eq!(imu.frame_id, cfg.link.frame_id);
    let half = (cfg.plant.tilt_pitch_deg as f64).to_radians() / 2.0;
    let [x, y, z, w] = imu.orientation_xyzw;
    assert!(
        x.abs() < 1e-3 && (y - half.sin()).abs() < 1e-3 && z.abs() < 1e-3,
        "{:?}",
        imu.orientation_xyzw
    );
    assert!((w - half.cos()).abs() < 1e-3);
    let g = imu.linear_acceleration_mps2;
    assert!(((g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt() - 9.81).abs() < 0.05);
    assert_eq!(imu.orientation_covariance, [0.0; 9]);
    let age_ms = (himha::link::utc_now_ns() as f64 - imu.stamp.utc_ns() as f64) * 1e-6;
    assert!((0.0..1000.0).contains(&age_ms), "age {age_ms} ms");
    let seqs: Vec<u64> = uav
        .imu
        .all()
        .iter()
        .map(|g| {
            parse_attachment(g.attachment.as_deref().unwrap())
                .unwrap()
                .0
        })
        .collect();
    // In order, each number once. The link publishes with congestion control "drop", so a
    // loaded machine may lose one now and then (seen with two suites at once): the numbers say
    // how many, and most must arrive.
    assert!(
        seqs.windows(2).all(|w| w[1] > w[0]),
        "imu seqs out of order"
    );
    let missing = (seqs[seqs.len() - 1] - seqs[0] + 1) as usize - seqs.len();
    assert!(
        missing * 10 <= seqs.len(),
        "{missing} Imu messages lost of {}",
        seqs.len() + missing
    );
    let tw = TwistStamped::decode(&uav.velocity.last().unwrap().payload).unwrap();
    assert_eq!(tw.frame_id, cfg.link.frame_id);

    // The UAV goes silent: the lease runs out, the robot stays docked, level, and still.
    let sent = refresher.stop(STOP_TIMEOUT);
    let s = obs.wait("lease expiry", Duration::from_secs(3), |s| {
        s.lease_expired == 1
    });
    assert_eq!(s.mode, Mode::Docking as u8, "{}", describe(&s));
    assert_eq!(s.docking, 1);
    // The first expired snapshot may still carry the command of the tick before.
    obs.wait("zero command", Duration::from_millis(50), |s| {
        s.lease_expired == 1 && s.command == [0.0; 3]
    });
    std::thread::sleep(Duration::from_millis(300));
    let s = obs.latest().unwrap();
    assert_eq!(s.mode, Mode::Docking as u8, "{}", describe(&s));
    assert_eq!((s.lease_expired, s.command), (1, [0.0; 3]));
    assert_eq!(policy_d(&s), 1.0);
    let st = uav
        .status
        .wait_status("lease expired", Duration::from_secs(1), |s| s.lease_expired);
    assert!(st.docking && !st.lease_valid && !st.ready);
    let before = uav.imu.count();
    std::thread::sleep(Duration::from_millis(200));
    assert!(uav.imu.count() > before, "the stream goes on while docked");

    // One "off", sent once: Locomotion again.
    uav.request(cdr::encode_bool(false));
    let s = obs.wait("Locomotion after off", Duration::from_secs(2), |s| {
        s.mode == Mode::Locomotion as u8
    });
    assert_eq!(s.docking, 0);
    obs.wait("a policy step without D", Duration::from_secs(2), |s| {
        policy_d(s) == 0.0
    });
    uav.status
        .wait_status("Locomotion", Duration::from_secs(2), |s| {
            s.mode == "Locomotion"
        });
    std::thread::sleep(Duration::from_millis(100));
    let n = uav.imu.count();
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(uav.imu.count(), n, "the stream stops with docking");

    let r = link.stop();
    assert_eq!(r.requests_on, sent);
    assert_eq!(r.requests_off, 1);
    assert_eq!(r.requests_received, sent + 1);
    assert_eq!(r.rejected(), 0, "{r}");
    assert!(r.accepted >= sent, "{r}");
    assert!(r.published_on(IMU_KEY) as f64 >= expected, "{r}");
    assert_eq!(r.ipc_connects, 1, "{r}");
    service.stop();
    uav.close();
}

#[test]
fn malformed_and_oversized_requests_are_counted_and_dropped() {
    let _bound = bound(SERVICE_TEST_BOUND);
    let mut cfg = test_config("tcp/127.0.0.1:0");
    cfg.link.status_idle_rate_hz = 20.0;
    // No service at all: the link must cope alone.
    let link = Link::listen(&mut cfg, "tcp");
    let uav = Uav::connect(&cfg.link.listen[0], None);
    uav.status
        .wait_status("the link", Duration::from_secs(5), |s| {
            !s.service && s.mode == "unknown"
        });
    let bad: Vec<Vec<u8>> = vec![
        vec![],
        vec![0, 1, 0, 0],
        vec![0, 1, 0, 0, 2],
        b"true".to_vec(),
        vec![0, 1, 0, 0, 1, 1, 1],
        vec![0x7f; 65],
        vec![0; 100_000],
    ];
    for p in &bad {
        uav.request(p.clone());
    }
    uav.session
        .delete(REQUEST_KEY)
        .congestion_control(CongestionControl::Block)
        .wait()
        .unwrap();
    uav.request(cdr::encode_bool(true));
    let st = uav
        .status
        .wait_status("all requests seen", Duration::from_secs(5), |s| {
            s.requests_received == 9
        });
    assert_eq!(st.requests_rejected, 8);
    // The link goes on.
    let n = uav.status.count();
    std::thread::sleep(Duration::from_millis(700));
    assert!(uav.status.count() > n);
    let r = link.stop();
    assert_eq!(r.requests_received, 9, "{r}");
    assert_eq!(r.rejected_malformed, 6, "{r}");
    assert_eq!(r.rejected_oversized, 2, "{r}");
    assert_eq!((r.requests_on, r.requests_off), (1, 0), "{r}");
    // Nobody to deliver the one good request to, and after the lease it is worth nothing.
    assert_eq!((r.forwarded, r.undelivered), (0, 1), "{r}");
    uav.close();
}

#[test]
fn the_link_waits_for_the_service_and_survives_its_restart() {
    let _bound = bound(SERVICE_TEST_BOUND);
    let mut cfg = test_config("tcp/127.0.0.1:0");
    let link = Link::listen(&mut cfg, "tcp");
    let uav = Uav::connect(&cfg.link.listen[0], None);
    uav.status
        .wait_status("no service", Duration::from_secs(5), |s| !s.service);

    let first = Service::start(&cfg);
    uav.status
        .wait_status("service up", Duration::from_secs(20), |s| {
            s.service && s.mode == "Passive"
        });
    // Docking from Passive: forwarded and refused by the service, counted as such.
    for n in 1..=3 {
        uav.request(cdr::encode_bool(true));
        uav.status
            .wait_status("a refusal", Duration::from_secs(3), |s| {
                s.requests_rejected == n
            });
    }
    first.stop();
    uav.status
        .wait_status("service gone", Duration::from_secs(3), |s| !s.service);

    let second = Service::start(&cfg);
    let mut obs = Observer::connect(&cfg.ipc.instance);
    uav.status
        .wait_status("service back", Duration::from_secs(20), |s| s.service);
    obs.stand_and_walk(0.0);
    let refresher = uav.keep_docking();
    obs.wait("Docking after the restart", Duration::from_secs(3), |s| {
        s.mode == Mode::Docking as u8
    });
    refresher.stop(STOP_TIMEOUT);
    uav.request(cdr::encode_bool(false));
    obs.wait("Locomotion", Duration::from_secs(2), |s| {
        s.mode == Mode::Locomotion as u8
    });
    let r = link.stop();
    assert_eq!(r.ipc_connects, 2, "{r}");
    assert_eq!(r.ipc_reconnects(), 1, "{r}");
    assert_eq!(r.ipc_losses, 1, "{r}");
    assert_eq!(r.refused, 3, "{r}");
    assert_eq!(r.rejected_malformed + r.rejected_oversized, 0, "{r}");
    second.stop();
    uav.close();
}

/// A new P-256 key, unencrypted.
const EC_KEY: &[&str] = &[
    "-newkey",
    "ec",
    "-pkeyopt",
    "ec_paramgen_curve:prime256v1",
    "-nodes",
];

/// Runs openssl in `dir`, bounded; a failure shows what it printed.
fn openssl(dir: &Path, args: &[&str]) {
    let out = output_within(
        Command::new("openssl").args(args).current_dir(dir),
        Duration::from_secs(30),
    );
    assert!(
        out.status.success(),
        "openssl {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A throwaway CA and certificates (IP SAN 127.0.0.1) made with openssl in a temp dir.
fn make_pki(dir: &Path, ca: &str, names: &[&str]) {
    let (ca_key, ca_pem) = (format!("{ca}.key"), format!("{ca}.pem"));
    openssl(
        dir,
        &[
            &["req", "-x509"][..],
            EC_KEY,
            &[
                "-keyout",
                &ca_key,
                "-out",
                &ca_pem,
                "-days",
                "2",
                "-subj",
                &format!("/CN={ca}"),
                "-addext",
                "basicConstraints=critical,CA:TRUE",
                "-addext",
                "keyUsage=critical,keyCertSign,cRLSign",
            ],
        ]
        .concat(),
    );
    for n in names {
        leaf(dir, ca, n, n, "IP:127.0.0.1", false);
    }
}

/// A certificate `file`.pem (and key) for common name `cn`, signed by `ca`, with subject
/// alternative names `san`; `expired` makes it valid for one day in January 2020 only.
fn leaf(dir: &Path, ca: &str, file: &str, cn: &str, san: &str, expired: bool) {
    let (ca_key, ca_pem) = (format!("{ca}.key"), format!("{ca}.pem"));
    let (key, csr, pem, ext) = (
        format!("{file}.key"),
        format!("{file}.csr"),
        format!("{file}.pem"),
        format!("{file}.ext"),
    );
    std::fs::write(
        dir.join(&ext),
        format!(
            "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\n\
             extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName={san}\n"
        ),
    )
    .unwrap();
    openssl(
        dir,
        &[
            &["req"][..],
            EC_KEY,
            &["-keyout", &key, "-out", &csr, "-subj", &format!("/CN={cn}")],
        ]
        .concat(),
    );
    if !expired {
        openssl(
            dir,
            &[
                "x509",
                "-req",
                "-in",
                &csr,
                "-CA",
                &ca_pem,
                "-CAkey",
                &ca_key,
                "-CAcreateserial",
                "-out",
                &pem,
                "-days",
                "2",
                "-extfile",
                &ext,
            ],
        );
        return;
    }
    // OpenSSL 3.0's x509 cannot set a start date; its `ca` command can (it wants a database).
    let db = format!("{file}.db");
    std::fs::write(dir.join(&db), "").unwrap();
    std::fs::write(
        dir.join(format!("{file}.cnf")),
        format!(
            "[ca]\ndefault_ca = test\n[test]\ndatabase = {db}\nnew_certs_dir = .\n\
             serial = {file}.srl\ndefault_md = sha256\npolicy = any\n\
             [any]\ncommonName = supplied\n"
        ),
    )
    .unwrap();
    std::fs::write(dir.join(format!("{file}.srl")), "01\n").unwrap();
    openssl(
        dir,
        &[
            "ca",
            "-batch",
            "-notext",
            "-config",
            &format!("{file}.cnf"),
            "-cert",
            &ca_pem,
            "-keyfile",
            &ca_key,
            "-in",
            &csr,
            "-out",
            &pem,
            "-startdate",
            "20200101000000Z",
            "-enddate",
            "20200102000000Z",
            "-extfile",
            &ext,
        ],
    );
}

/// An example file from config/, with its /etc/himha/tls/ paths pointed at `dir` and the
/// `replace` pairs applied, written to `dir`/`out`.
fn example_as(name: &str, dir: &Path, replace: &[(&str, &str)], out: &str) -> PathBuf {
    let mut text = std::fs::read_to_string(repo().join("config").join(name)).unwrap();
    text = text.replace("/etc/himha/tls/", &format!("{}/", dir.display()));
    for (a, b) in replace {
        assert!(text.contains(a), "{name} has no {a:?}");
        text = text.replace(a, b);
    }
    let out = dir.join(out);
    std::fs::write(&out, text).unwrap();
    out
}

/// The UAV's side of the pairing (config/zenoh-uav-mtls.json5.example) with certificate
/// `cert` (its .pem and .key) and root `ca`, plus `replace`.
fn uav_file(dir: &Path, cert: &str, ca: &str, replace: &[(&str, &str)]) -> PathBuf {
    let (pem, key) = (format!("/{cert}.pem"), format!("/{cert}.key"));
    let ca_pem = format!("/{ca}.pem");
    let mut all = vec![
        ("/uav1.pem", pem.as_str()),
        ("/uav1.key", key.as_str()),
        ("/ca.pem", ca_pem.as_str()),
    ];
    all.extend_from_slice(replace);
    static N: AtomicUsize = AtomicUsize::new(0);
    let out = format!("uav-{cert}-{}.json5", N.fetch_add(1, Ordering::Relaxed));
    example_as("zenoh-uav-mtls.json5.example", dir, &all, &out)
}

/// What zenoh logged in this process, for the tests that check why a peer was refused: the
/// link's TLS accepts and refusals, its access control's decisions, a peer's failed connect.
static ZENOH_LOG: Mutex<Vec<String>> = Mutex::new(Vec::new());

struct ZenohLog;

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for ZenohLog {
    fn on_event(&self, e: &tracing::Event<'_>, _: tracing_subscriber::layer::Context<'_, S>) {
        struct Text(String);
        impl tracing::field::Visit for Text {
            fn record_debug(&mut self, f: &tracing::field::Field, v: &dyn std::fmt::Debug) {
                if f.name() == "message" {
                    let _ = write!(self.0, "{v:?}");
                } else {
                    let _ = write!(self.0, " {}={v:?}", f.name());
                }
            }
        }
        let mut text = Text(String::new());
        e.record(&mut text);
        // The access control's routine grants (one per message sent) are never looked for.
        if text.0.contains(" is authorized ") {
            return;
        }
        let m = e.metadata();
        let line = format!("{} {}: {}", m.level(), m.target(), text.0);
        ZENOH_LOG.lock().unwrap().push(line);
    }
}

/// Starts keeping [`ZENOH_LOG`] (once per test binary).
fn keep_zenoh_log() {
    use tracing::Level;
    use tracing_subscriber::layer::SubscriberExt;
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let only = tracing_subscriber::filter::Targets::new()
            .with_target("zenoh_link_tls", Level::DEBUG)
            .with_target(
                "zenoh::net::routing::interceptor::access_control",
                Level::TRACE,
            )
            .with_target("zenoh::net::runtime::orchestrator", Level::WARN);
        let subscriber = tracing_subscriber::registry()
            .with(tracing_subscriber::Layer::with_filter(ZenohLog, only));
        tracing::subscriber::set_global_default(subscriber).expect("the only subscriber");
    });
}

/// The lines of [`ZENOH_LOG`] that contain every one of `parts`.
fn logged(parts: &[&str]) -> Vec<String> {
    ZENOH_LOG
        .lock()
        .unwrap()
        .iter()
        .filter(|l| parts.iter().all(|p| l.contains(p)))
        .cloned()
        .collect()
}

/// Waits (bounded) for a line of [`ZENOH_LOG`] with every one of `parts`; returns it.
fn wait_logged(what: &str, timeout: Duration, parts: &[&str]) -> String {
    doing(&test_name(), what);
    let t0 = Instant::now();
    loop {
        if let Some(l) = logged(parts).pop() {
            return l;
        }
        if t0.elapsed() > timeout {
            let tail: Vec<String> = ZENOH_LOG
                .lock()
                .unwrap()
                .iter()
                .rev()
                .take(30)
                .cloned()
                .collect();
            panic!(
                "no zenoh log line with {parts:?} ({what}) in {timeout:?}; the last ones (newest first, grants left out): {tail:#?}"
            );
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Whether a publisher on `key` in `u`'s session sees a subscriber for it (the other side's
/// declaration came through), waiting up to `timeout` for it to.
fn sees_subscriber(u: &Uav, key: &'static str, timeout: Duration) -> bool {
    let p = u.session.declare_publisher(key).wait().unwrap();
    let t0 = Instant::now();
    loop {
        if p.matching_status().wait().unwrap().matching() {
            return true;
        }
        if t0.elapsed() > timeout {
            return false;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn only_the_paired_uav_may_request_docking_over_mutual_tls() {
    let _bound = bound(SERVICE_TEST_BOUND);
    keep_zenoh_log();
    let dir = tempfile::tempdir().unwrap();
    make_pki(dir.path(), "ca", &["robot", "uav1", "monitor", "rogue"]);
    make_pki(dir.path(), "other-ca", &["stranger"]);
    let mut cfg = test_config("tls/127.0.0.1:0");
    cfg.link.zenoh_config = Some(example_as(
        "zenoh-mtls.json5.example",
        dir.path(),
        &[],
        "zenoh-mtls.json5",
    ));
    cfg.link.status_idle_rate_hz = 10.0;
    let link = Link::listen(&mut cfg, "tls");
    let endpoint = cfg.link.listen[0].clone();
    let port = endpoint.rsplit(':').next().unwrap().to_owned();
    let service = Service::start(&cfg);
    let mut obs = Observer::connect(&cfg.ipc.instance);
    obs.stand_and_walk(0.0);

    // A plain tcp peer cannot even connect to a tls/ endpoint; a certificate from another CA
    // (its holder trusts the robot's) fails the handshake; a listed read-only peer sees the
    // state but may not ask; an unlisted one gets nothing through.
    let plain = Uav::connect(&format!("tcp/127.0.0.1:{port}"), None);
    let stranger = Uav::connect(
        &endpoint,
        Some(&uav_file(dir.path(), "stranger", "ca", &[])),
    );
    let monitor = Uav::connect(&endpoint, Some(&uav_file(dir.path(), "monitor", "ca", &[])));
    let rogue = Uav::connect(&endpoint, Some(&uav_file(dir.path(), "rogue", "ca", &[])));
    monitor
        .status
        .wait_status("the monitor sees the robot", Duration::from_secs(5), |s| {
            s.service && s.mode == "Locomotion"
        });
    // The rogue is connected: its TLS handshake with the link went through (the link accepted
    // its certificate, common name "rogue"), it has a zenoh session with the link, and the
    // link's access control found no subject for it, so its default, deny, covers everything.
    wait_logged(
        "the link to accept the rogue's TLS connection",
        Duration::from_secs(5),
        &["Accepted TLS connection", "Common Name: rogue."],
    );
    let rogue_zid = rogue.session.zid().to_string();
    let link_peers = rogue.peers();
    assert_eq!(
        link_peers.len(),
        1,
        "the rogue's session is connected to the link"
    );
    wait_logged(
        "the link's access control to classify the rogue",
        Duration::from_secs(5),
        &[
            &rogue_zid,
            "did not match any configured ACL subject",
            "Deny",
        ],
    );
    // Its own declarations are refused at the link (its subscriber for the status) ...
    wait_logged(
        "the link's access control to refuse the rogue's subscriber",
        Duration::from_secs(5),
        &[
            &rogue_zid,
            "is unauthorized to Declare Subscriber (ingress) on quadruped/docking/status",
        ],
    );
    // ... and the link's are withheld from it: zenoh sends a put only towards a subscriber it
    // knows of, so the rogue's requests never leave it, while the monitor (listed, declarations
    // allowed) sees the request subscriber and its puts reach the link (refused below).
    assert!(
        sees_subscriber(&monitor, REQUEST_KEY, Duration::from_secs(5)),
        "the monitor sees the link's request subscriber"
    );
    assert!(
        !sees_subscriber(&rogue, REQUEST_KEY, Duration::from_millis(500)),
        "the rogue sees the link's request subscriber"
    );
    // Neither the plain peer nor the stranger has a session: both reached the link's TLS
    // listener and were refused there.
    assert!(plain.peers().is_empty(), "the plain tcp peer connected");
    wait_logged(
        "the link to refuse the plain tcp peer",
        Duration::from_secs(5),
        &[
            "zenoh_link_tls",
            "corrupt message of type InvalidContentType",
        ],
    );
    assert!(stranger.peers().is_empty(), "the stranger connected");
    wait_logged(
        "the link to refuse the stranger's certificate",
        Duration::from_secs(5),
        &["zenoh_link_tls", "invalid peer certificate: UnknownIssuer"],
    );
    for _ in 0..10 {
        for u in [&plain, &stranger, &monitor, &rogue] {
            u.request(cdr::encode_bool(true));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    // The monitor's requests reach the link and its access control refuses them: a put, from
    // the monitor's session, on the request key.
    let monitor_zid = monitor.session.zid().to_string();
    wait_logged(
        "the link's access control to deny the monitor's request",
        Duration::from_secs(5),
        &[
            &monitor_zid,
            "is unauthorized to Put (ingress) on quadruped/docking/request",
        ],
    );
    std::thread::sleep(Duration::from_millis(500));
    let s = obs.latest().unwrap();
    assert_eq!(s.mode, Mode::Locomotion as u8, "{}", describe(&s));
    let st = monitor.status.status().unwrap();
    assert_eq!(st.requests_received, 0, "{st:?}");
    for (name, u) in [
        ("plain", &plain),
        ("stranger", &stranger),
        ("rogue", &rogue),
    ] {
        assert_eq!(u.status.count(), 0, "{name} received the status");
    }

    // The paired UAV is let through.
    let uav = Uav::connect(&endpoint, Some(&uav_file(dir.path(), "uav1", "ca", &[])));
    let refresher = uav.keep_docking();
    obs.wait("Docking for the paired UAV", Duration::from_secs(5), |s| {
        s.mode == Mode::Docking as u8 && policy_d(s) == 1.0
    });
    assert!(
        uav.imu.any_within(Duration::from_secs(2)),
        "no IMU for the paired UAV"
    );
    // The monitor has been connected for seconds, so its IMU needs no more than a short wait
    // (under the whole suite's load it has come late); if it has none, the link's access
    // control says why (its decisions on the monitor's session).
    if !monitor.imu.any_within(Duration::from_secs(2)) {
        let monitor_zid = monitor.session.zid().to_string();
        panic!(
            "the monitor may read the IMU but received none ({} status messages); the access \
             control's lines on it: {:#?}",
            monitor.status.count(),
            logged(&[&monitor_zid])
        );
    }
    let sent = refresher.stop(STOP_TIMEOUT);
    uav.request(cdr::encode_bool(false));
    obs.wait("Locomotion", Duration::from_secs(2), |s| {
        s.mode == Mode::Locomotion as u8
    });
    let r = link.stop();
    assert_eq!(r.requests_received, sent + 1, "{r}");
    assert_eq!(r.rejected(), 0, "{r}");
    service.stop();
    for u in [plain, stranger, monitor, rogue, uav] {
        u.close();
    }
}

/// A UAV's session that must connect now or fail: no retries in the background, so a refused
/// handshake is `zenoh::open`'s error (with zenoh's reason) instead of a peer that never shows.
fn connect_once(endpoint: &str, tls_file: &Path) -> zenoh::Result<zenoh::Session> {
    let mut c = peer_config(endpoint, Some(tls_file));
    c.insert_json5("connect/timeout_ms", "0").unwrap();
    c.insert_json5("connect/exit_on_failure", "true").unwrap();
    open_session(c, &format!("a UAV session with {}", tls_file.display()))
}

/// The first line of [`ZENOH_LOG`] since `from` with every one of `parts`.
fn logged_since(from: usize, parts: &[&str]) -> Option<String> {
    ZENOH_LOG.lock().unwrap()[from..]
        .iter()
        .find(|l| parts.iter().all(|p| l.contains(p)))
        .cloned()
}

fn log_len() -> usize {
    ZENOH_LOG.lock().unwrap().len()
}

#[test]
fn a_uav_without_a_valid_certificate_or_at_the_wrong_name_never_connects() {
    let _bound = bound(SERVICE_TEST_BOUND);
    keep_zenoh_log();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    make_pki(d, "ca", &["robot", "uav1"]);
    // The paired UAV's name and CA, but out of date; a robot whose certificate names another
    // host than the one the UAV dials.
    leaf(d, "ca", "uav1-expired", "uav1", "IP:127.0.0.1", true);
    leaf(d, "ca", "impostor", "robot", "DNS:robot.invalid", false);
    let mut cfg = test_config("tls/127.0.0.1:0");
    cfg.link.zenoh_config = Some(example_as(
        "zenoh-mtls.json5.example",
        d,
        &[],
        "zenoh-mtls.json5",
    ));
    cfg.link.status_idle_rate_hz = 10.0;
    // The link alone (no service): the handshake is what this test is about.
    let link = Link::listen(&mut cfg, "tls");
    let endpoint = cfg.link.listen[0].clone();

    // The paired UAV connects: the setup itself is right.
    let good = uav_file(d, "uav1", "ca", &[]);
    let s = connect_once(&endpoint, &good).unwrap_or_else(|e| panic!("uav1: {e}"));
    assert_eq!(
        s.info().peers_zid().wait().count(),
        1,
        "uav1 has the link as its peer"
    );
    close_session(s, "uav1's session to close");

    // Each refused one: `zenoh::open` fails, and the link (this process) says why.
    let cases: [(&str, PathBuf, &[&str], &[&str]); 2] = [
        (
            "no client certificate",
            uav_file(
                d,
                "uav1",
                "ca",
                &[
                    ("enable_mtls: true", "enable_mtls: false"),
                    ("connect_certificate:", "// connect_certificate:"),
                    ("connect_private_key:", "// connect_private_key:"),
                ],
            ),
            &["zenoh_link_tls", "peer sent no certificates"],
            &["CertificateRequired"],
        ),
        (
            "an expired certificate",
            uav_file(d, "uav1-expired", "ca", &[]),
            &[
                "zenoh_link_tls",
                "certificate expired",
                "not valid after 1577923200",
            ],
            &["CertificateExpired"],
        ),
    ];
    for (what, file, link_says, uav_says) in cases {
        let from = log_len();
        let err = match connect_once(&endpoint, &file) {
            Ok(s) => {
                let peers = s.info().peers_zid().wait().count();
                close_session(s, "a session that should not be");
                panic!("{what}: connected ({peers} peers)");
            }
            Err(e) => e.to_string(),
        };
        println!("{what}: the UAV's zenoh::open: {err}");
        for p in uav_says {
            assert!(err.contains(p), "{what}: {err:?} does not say {p:?}");
        }
        let t0 = Instant::now();
        let line = loop {
            if let Some(l) = logged_since(from, link_says) {
                break l;
            }
            let lines = ZENOH_LOG.lock().unwrap()[from..].to_vec();
            assert!(
                t0.elapsed() < Duration::from_secs(5),
                "{what}: the link never logged {link_says:?}; it logged {lines:#?}"
            );
            std::thread::sleep(Duration::from_millis(10));
        };
        println!("{what}: the link: {line}");
    }

    // A robot whose certificate (same CA) names robot.invalid, not the 127.0.0.1 the UAV
    // dials: the UAV refuses it. With the name check off the same UAV connects to it, so the
    // name is the reason.
    let mut impostor = None;
    for attempt in 1..=PORT_TRIES {
        let ep = format!("tls/127.0.0.1:{}", free_port());
        let f = example_as(
            "zenoh-mtls.json5.example",
            d,
            &[
                ("/robot.pem", "/impostor.pem"),
                ("/robot.key", "/impostor.key"),
            ],
            "impostor.json5",
        );
        let c = loopback_peer(&[&ep], &[], Some(&f));
        match open_session(c, "the impostor's session to open") {
            Ok(s) => {
                impostor = Some((s, ep));
                break;
            }
            Err(e) if attempt < PORT_TRIES => eprintln!("the impostor on {ep}: {e}; another port"),
            Err(e) => panic!("the impostor on {ep}: {e}"),
        }
    }
    let (impostor, impostor_ep) = impostor.unwrap();
    let err = match connect_once(&impostor_ep, &good) {
        Ok(_) => panic!("uav1 connected to a robot certified for robot.invalid"),
        Err(e) => e.to_string(),
    };
    println!("wrong name: the UAV's zenoh::open: {err}");
    assert!(
        err.contains(r#"certificate not valid for name "127.0.0.1""#)
            && err.contains("robot.invalid"),
        "wrong name: {err}"
    );
    let unchecked = uav_file(
        d,
        "uav1",
        "ca",
        &[(
            "verify_name_on_connect: true",
            "verify_name_on_connect: false",
        )],
    );
    let s = connect_once(&impostor_ep, &unchecked)
        .unwrap_or_else(|e| panic!("uav1 without the name check: {e}"));
    // The handshake went through (open did not fail); the peer's entry in the session's list
    // can come a moment after open returns (seen once in CI: none at once).
    let t0 = Instant::now();
    while s.info().peers_zid().wait().count() != 1 {
        assert!(
            t0.elapsed() < Duration::from_secs(3),
            "the unchecked UAV has no peer 3 s after its session opened"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    close_session(s, "the unchecked session to close");
    close_session(impostor, "the impostor's session to close");

    let r = link.stop();
    assert_eq!(r.requests_received, 0, "{r}");
}

#[test]
fn the_uav_tool_checks_the_safety_period_itself() {
    let _bound = bound(SERVICE_TEST_BOUND);
    let mut cfg = test_config("tcp/127.0.0.1:0");
    cfg.plant.tilt_pitch_deg = 0.0;
    cfg.plant.tilt_roll_deg = 0.0;
    let link = Link::listen(&mut cfg, "tcp");
    let service = Service::start(&cfg);
    let mut obs = Observer::connect(&cfg.ipc.instance);
    obs.stand_and_walk(0.0);

    let opts = |secs: f64| UavOptions {
        mode: "peer".into(),
        listen: Vec::new(),
        connect: cfg.link.listen.clone(),
        zenoh_config: None,
        request_key: REQUEST_KEY.into(),
        imu_key: IMU_KEY.into(),
        velocity_key: VELOCITY_KEY.into(),
        status_key: STATUS_KEY.into(),
        dock: Some(DockPlan::On),
        refresh_hz: 5.0,
        duration: Duration::from_secs_f64(secs),
        calm: CalmParams::from_link(&cfg.link, 0.2),
        max_age: Duration::from_millis(200),
        json: true,
    };
    // A level, still stand: calm; ready once a full window of docking data is in.
    let o = opts(3.0);
    let mut out = Vec::new();
    let s = uav::run(&o, &|| false, &mut out).unwrap();
    let text = String::from_utf8(out).unwrap();
    println!("{}", s.render(&o, false));
    assert!(s.requests_sent >= 14, "{}", s.requests_sent);
    assert!(s.imu.count >= 80, "{} IMU messages", s.imu.count);
    assert_eq!(
        s.imu.malformed + s.velocity.malformed + s.status.malformed,
        0
    );
    assert_eq!(s.imu.seq_gaps, 0);
    assert!(s.imu.age_quantile_ms(0.99).unwrap() < 100.0);
    // The window is the messages' stamps (the robot's receive times), and a message reaches
    // the tool up to its age after its stamp: the first one in may be stamped before the tool
    // started, by at most the oldest age seen.
    let first = s.first_ready_s.expect("ready at some point");
    let oldest_s = s.imu.age_quantile_ms(1.0).unwrap() / 1e3;
    assert!(
        first >= cfg.link.calm_window_s as f64 - oldest_s,
        "ready after {first} s (window {} s, oldest message {oldest_s} s)",
        cfg.link.calm_window_s
    );
    assert!(s.ready && s.robot_ready_seen);
    assert!(s.metric.unwrap() < 0.05, "{:?}", s.metric);
    // Every message line carries its age.
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let imu_lines: Vec<_> = lines.iter().filter(|v| v["key"] == IMU_KEY).collect();
    assert_eq!(imu_lines.len() as u64, s.imu.count);
    assert!(imu_lines.iter().all(|v| v["age_ms"].as_f64().is_some()));
    assert!(lines.iter().any(|v| v["ready"] == true));

    // A 15° stand: never calm, by both the robot's and the UAV's reckoning.
    // The robot's own window still holds level data for one window length.
    service.plant().set_tilt_deg(0.0, 15.0);
    std::thread::sleep(Duration::from_secs_f64(cfg.link.calm_window_s as f64 + 0.3));
    let o = opts(2.0);
    let s = uav::run(&o, &|| false, &mut Vec::new()).unwrap();
    println!("{}", s.render(&o, false));
    assert!(s.imu.count >= 50);
    assert!(s.first_ready_s.is_none() && !s.ready && !s.robot_ready_seen);
    let m = s.metric.unwrap();
    assert!((m - 15f64.to_radians()).abs() < 0.05, "metric {m}");
    let st = s.last_status.unwrap();
    assert!(st.docking && !st.calm && !st.ready);

    link.stop();
    service.stop();
}

/// `himha link` as a process listening on a free loopback port (another port if that one was
/// taken in the meantime: the process exits at once when it cannot listen). Returns the process
/// and its endpoint once the port accepts connections.
fn link_process(instance: &str) -> (Proc, String) {
    for attempt in 1..=PORT_TRIES {
        let port = free_port();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let mut link = Proc::piped(
            Command::new(common::BIN)
                .args(["link", "--config"])
                .arg(repo().join("config/stub.toml"))
                .args(["--instance", instance, "--zenoh-listen", &endpoint])
                .env("HIMHA_LOG", "warn"),
            format!("himha link --zenoh-listen {endpoint}"),
        );
        doing(&test_name(), "himha link to listen");
        let t0 = Instant::now();
        loop {
            if link.try_wait().is_some() {
                let out = link.kill_and_collect();
                let err = String::from_utf8_lossy(&out.stderr).into_owned();
                assert!(
                    attempt < PORT_TRIES,
                    "himha link exited ({}): {err}",
                    out.status
                );
                eprintln!("himha link could not listen on {endpoint}: {err}; another port");
                break;
            }
            let addr = ([127, 0, 0, 1], port).into();
            if TcpStream::connect_timeout(&addr, Duration::from_millis(200)).is_ok() {
                return (link, endpoint);
            }
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "himha link does not listen on {endpoint} after 10 s"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    unreachable!()
}

#[test]
fn himha_link_and_himha_uav_as_processes() {
    let _bound = bound(SERVICE_TEST_BOUND);
    let cfg = test_config("tcp/127.0.0.1:0");
    let service = Service::start(&cfg);
    let mut obs = Observer::connect(&cfg.ipc.instance);
    let bin = common::BIN;
    let (link, endpoint) = link_process(&cfg.ipc.instance);
    obs.stand_and_walk(0.0);
    // The UAV tool refreshes the lease for 3 s; its lease is config/stub.toml's (1 s).
    doing(&test_name(), "himha uav --dock on");
    let out = output_within(
        Command::new(bin)
            .args([
                "uav",
                "--connect",
                &endpoint,
                "--dock",
                "on",
                "--duration",
                "3",
            ])
            .args(["--refresh-hz", "5", "--json"]),
        CLI_TIMEOUT,
    );
    let text = String::from_utf8(out.stdout).unwrap();
    assert_eq!(
        out.status.code(),
        Some(0),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let summary = &lines.last().unwrap()["summary"];
    assert!(summary["imu"]["count"].as_u64().unwrap() >= 80, "{summary}");
    // config/stub.toml's stand is tilted 15°: docked, but never calm.
    assert_eq!(summary["last_status"]["mode"], "Docking", "{summary}");
    assert_eq!(summary["robot_ready_seen"], false, "{summary}");
    assert_eq!(summary["ready"], false, "{summary}");
    assert!(
        lines
            .iter()
            .any(|v| v["key"] == IMU_KEY && v["age_ms"].is_number())
    );
    let s = obs.wait("docking", Duration::from_secs(1), |s| s.docking == 1);
    assert_eq!(policy_d(&s), 1.0);

    doing(&test_name(), "himha uav --dock off");
    let out = output_within(
        Command::new(bin).args([
            "uav",
            "--connect",
            &endpoint,
            "--dock",
            "off",
            "--duration",
            "1",
        ]),
        CLI_TIMEOUT,
    );
    let human = String::from_utf8(out.stdout).unwrap();
    assert_eq!(out.status.code(), Some(0), "{human}");
    assert!(human.contains("== himha uav"), "{human}");
    obs.wait("Locomotion", Duration::from_secs(2), |s| {
        s.mode == Mode::Locomotion as u8
    });

    // Ended as Ctrl-C would: it prints its report and exits.
    link.signal(libc::SIGINT);
    doing(&test_name(), "himha link to end on SIGINT");
    let out = link.finish(Duration::from_secs(10));
    let report = String::from_utf8_lossy(&out.stdout);
    assert!(report.contains("UAV link: requests"), "{report}");
    assert!(report.contains("0 malformed, 0 oversized"), "{report}");
    service.stop();
}

#[test]
fn client_mode_reaches_a_router_that_comes_up_later() {
    let _bound = bound(SERVICE_TEST_BOUND);
    // The link connects to this port before anything listens there, so it is picked first; the
    // router below binds it some 0.7 s later (see `free_port` on why a race is unlikely).
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut cfg = test_config(&endpoint);
    cfg.link.mode = "client".into();
    cfg.link.listen = Vec::new();
    cfg.link.connect = vec![endpoint.clone()];
    cfg.link.status_idle_rate_hz = 10.0;
    cfg.validate().unwrap();
    // Nothing listens yet: the link starts anyway and keeps trying.
    let link = Link::start(&cfg);
    std::thread::sleep(Duration::from_millis(700));
    // A listening peer stands in for the router (zenoh peers accept clients).
    let c = loopback_peer(&[&endpoint], &[], None);
    let router = open_session(c, "the router's session to open")
        .unwrap_or_else(|e| panic!("the router on {endpoint}: {e}"));
    let status = Inbox::default();
    let inbox = status.clone();
    let sub = router
        .declare_subscriber(STATUS_KEY)
        .callback(move |s| {
            inbox.0.lock().unwrap().push(Got {
                at: Instant::now(),
                payload: s.payload().to_bytes().into_owned(),
                attachment: None,
            })
        })
        .wait()
        .unwrap();
    status.wait_status(
        "the link through the router",
        Duration::from_secs(10),
        |s| !s.service,
    );
    let r = link.stop();
    assert!(r.published_on(STATUS_KEY) > 0, "{r}");
    drop(sub);
    close_session(router, "the router's session to close");
}

#[test]
fn after_stand_the_uav_is_held_off_and_reads_why_in_its_status() {
    let port = free_port();
    let cfg = test_config(&format!("tcp/127.0.0.1:{port}"));
    let link = Link::start(&cfg);
    let service = Service::start(&cfg);
    let mut obs = Observer::connect(&cfg.ipc.instance);
    let uav = Uav::connect(&format!("tcp/127.0.0.1:{port}"), None);
    obs.stand_and_walk(0.2);
    let r = obs.call(kind::STAND, [0.0; 4]);
    assert!(r.accepted != 0, "stand: {}", r.text());
    obs.wait("the still stand", Duration::from_secs(5), |s| {
        s.mode == Mode::StandUp as u8 && s.ramp_done != 0
    });

    // The UAV asks to dock at 10 Hz: refused, and its status says why.
    let refresher = uav.keep_docking();
    let st = uav
        .status
        .wait_status("held by the operator", Duration::from_secs(3), |s| {
            s.held_by_operator
                && s.refusal
                    .as_deref()
                    .is_some_and(|r| r.contains("held by the operator"))
                && s.requests_rejected > 0
        });
    assert_eq!(st.mode, "StandUp");
    assert!(!st.docking && !st.ready);
    std::thread::sleep(Duration::from_secs(2));
    let s = obs.latest().unwrap();
    assert_eq!(s.mode, Mode::StandUp as u8, "{}", describe(&s));
    assert_eq!(s.uav_held, 1);
    assert!(s.uav_refused >= 10, "{} refused", s.uav_refused);

    // The operator walks: the same requests dock, and the status no longer refuses.
    let r = obs.call(kind::WALK, [0.2, 0.0, 0.0, 120.0]);
    assert!(r.accepted != 0, "walk: {}", r.text());
    obs.wait("Docking", Duration::from_secs(3), |s| {
        s.mode == Mode::Docking as u8
    });
    uav.status
        .wait_status("docking, not held", Duration::from_secs(2), |s| {
            s.docking && !s.held_by_operator && s.refusal.is_none()
        });
    refresher.stop(STOP_TIMEOUT);
    link.stop();
    service.stop();
    uav.close();
}
