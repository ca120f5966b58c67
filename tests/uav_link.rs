//! The UAV link end to end: the service in-process on the stub plant (127.0.0.1), the link
//! beside it, and a separate zenoh peer on loopback playing the UAV. No multicast; every test
//! has its own ports and IPC instance, so they run in parallel with the rest of `cargo test`.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use himha::config::Config;
use himha::control::Mode;
use himha::control::service::{RunSummary, ServiceError, ServiceOptions, run_service};
use himha::ipc::service::{self as ipcsvc, CommandClient, StateSubscriber};
use himha::ipc::types::{CommandMsg, LocoState, ReplyMsg, kind};
use himha::link::calm::CalmParams;
use himha::link::cdr::{self, Imu, TwistStamped};
use himha::link::status::DockingStatus;
use himha::link::uav::{self, DockPlan, UavOptions};
use himha::link::{LinkReport, parse_attachment};
use himha::plant::PlantHandle;
use iceoryx2::prelude::{Node, ipc};
use zenoh::Wait;
use zenoh::qos::CongestionControl;

const REQUEST_KEY: &str = "quadruped/docking/request";
const IMU_KEY: &str = "quadruped/imu";
const VELOCITY_KEY: &str = "quadruped/velocity";
const STATUS_KEY: &str = "quadruped/docking/status";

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

/// A free loopback TCP port (bound once, then released for zenoh).
fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// config/stub.toml on loopback, with a quick stand, a short lease and a loop that tolerates
/// a busy test machine (the supervisor is not what these tests are about).
fn test_config(listen: &str) -> Config {
    let mut cfg = Config::load(&repo().join("config/stub.toml")).unwrap();
    cfg.ipc.instance = unique_instance();
    cfg.robot.bind = "127.0.0.1:0".parse().unwrap();
    cfg.modes.stand_duration_s = 0.5;
    cfg.safety.silence_timeout_ms = 400.0;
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

/// `run_service` on its own thread against a stub plant.
struct Service {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<Result<RunSummary, ServiceError>>>,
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
        let thread = std::thread::spawn(move || run_service(&cfg, opts));
        Service {
            stop,
            thread: Some(thread),
            plant: Some(plant),
        }
    }

    fn plant(&self) -> &PlantHandle {
        self.plant.as_ref().unwrap()
    }

    fn stop(mut self) -> RunSummary {
        self.stop.store(true, Ordering::Relaxed);
        let s = self.thread.take().unwrap().join().unwrap().unwrap();
        self.plant.take().unwrap().stop();
        s
    }
}

impl Drop for Service {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The link thread and its stop flag.
struct Link {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<LinkReport>>,
}

impl Link {
    fn start(cfg: &Config) -> Link {
        let stop = Arc::new(AtomicBool::new(false));
        let thread = himha::link::spawn(&cfg.link, &cfg.ipc.instance, Arc::clone(&stop)).unwrap();
        Link {
            stop,
            thread: Some(thread),
        }
    }

    fn stop(mut self) -> LinkReport {
        self.stop.store(true, Ordering::Relaxed);
        let t0 = Instant::now();
        let r = self.thread.take().unwrap().join().unwrap();
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "link took long to stop"
        );
        println!("{r}");
        r
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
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
        "mode {} D={} lease_valid={} lease_expired={} obs[45]={} command {:?} trip {}",
        Mode::from_u8(s.mode).map_or("?", |m| m.name()),
        s.docking,
        s.lease_valid,
        s.lease_expired,
        s.obs[45],
        s.command,
        s.trip_cause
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
    let mut c = match tls_file {
        Some(f) => zenoh::Config::from_file(f).unwrap(),
        None => zenoh::Config::default(),
    };
    c.insert_json5("mode", r#""peer""#).unwrap();
    c.insert_json5("listen/endpoints", "[]").unwrap();
    c.insert_json5("connect/endpoints", &format!(r#"["{endpoint}"]"#))
        .unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    c.insert_json5("scouting/gossip/enabled", "false").unwrap();
    c
}

impl Uav {
    fn connect(endpoint: &str, tls_file: Option<&Path>) -> Uav {
        let session = zenoh::open(peer_config(endpoint, tls_file)).wait().unwrap();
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

    /// Refreshes "docking on" every 100 ms until the returned flag is cleared.
    fn keep_docking(&self) -> (Arc<AtomicBool>, JoinHandle<u64>) {
        let on = Arc::new(AtomicBool::new(true));
        let flag = Arc::clone(&on);
        let session = self.session.clone();
        let t = std::thread::spawn(move || {
            let mut n = 0;
            while flag.load(Ordering::Relaxed) {
                session
                    .put(REQUEST_KEY, cdr::encode_bool(true))
                    .congestion_control(CongestionControl::Block)
                    .wait()
                    .unwrap();
                n += 1;
                std::thread::sleep(Duration::from_millis(100));
            }
            n
        });
        (on, t)
    }

    fn close(self) {
        drop(self._subs);
        // Bounded: closing must not hang the test.
        let (tx, rx) = std::sync::mpsc::channel();
        let s = self.session;
        std::thread::spawn(move || {
            let _ = s.close().wait();
            let _ = tx.send(());
        });
        let _ = rx.recv_timeout(Duration::from_secs(3));
    }
}

#[test]
fn docking_over_zenoh_streams_at_rate_and_the_lease_holds_the_posture() {
    let port = free_port();
    let cfg = test_config(&format!("tcp/127.0.0.1:{port}"));
    // The link first: it waits for the service.
    let link = Link::start(&cfg);
    let service = Service::start(&cfg);
    let mut obs = Observer::connect(&cfg.ipc.instance);
    let uav = Uav::connect(&format!("tcp/127.0.0.1:{port}"), None);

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
    let (refreshing, refresher) = uav.keep_docking();
    let s = obs.wait("Docking with D = 1", Duration::from_secs(3), |s| {
        s.mode == Mode::Docking as u8 && s.docking == 1 && policy_d(s) == 1.0
    });
    assert_eq!(s.lease_valid, 1);
    assert!((s.command[0] - 0.2).abs() < 1e-6, "{}", describe(&s));

    // The rate, over a 2 s window after the stream settled.
    std::thread::sleep(Duration::from_millis(300));
    let a = Instant::now();
    std::thread::sleep(Duration::from_secs(2));
    let b = Instant::now();
    let n_imu = uav.imu.count_between(a, b);
    let n_vel = uav.velocity.count_between(a, b);
    let expected = 2.0 * cfg.link.publish_rate_hz as f64;
    for (key, n) in [(IMU_KEY, n_imu), (VELOCITY_KEY, n_vel)] {
        assert!(
            (n as f64 - expected).abs() <= 0.2 * expected,
            "{key}: {n} messages in 2 s, expected {expected} ± 20%"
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
    assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1), "imu seq gaps");
    let tw = TwistStamped::decode(&uav.velocity.last().unwrap().payload).unwrap();
    assert_eq!(tw.frame_id, cfg.link.frame_id);

    // The UAV goes silent: the lease runs out, the robot stays docked, level, and still.
    refreshing.store(false, Ordering::Relaxed);
    let sent = refresher.join().unwrap();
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
    let port = free_port();
    let mut cfg = test_config(&format!("tcp/127.0.0.1:{port}"));
    cfg.link.status_idle_rate_hz = 20.0;
    // No service at all: the link must cope alone.
    let link = Link::start(&cfg);
    let uav = Uav::connect(&format!("tcp/127.0.0.1:{port}"), None);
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
    let port = free_port();
    let cfg = test_config(&format!("tcp/127.0.0.1:{port}"));
    let link = Link::start(&cfg);
    let uav = Uav::connect(&format!("tcp/127.0.0.1:{port}"), None);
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
    let (refreshing, refresher) = uav.keep_docking();
    obs.wait("Docking after the restart", Duration::from_secs(3), |s| {
        s.mode == Mode::Docking as u8
    });
    refreshing.store(false, Ordering::Relaxed);
    refresher.join().unwrap();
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

/// A throwaway CA and certificates (IP SAN 127.0.0.1) made with openssl in a temp dir.
fn make_pki(dir: &Path, ca: &str, names: &[&str]) {
    let run = |args: &[&str]| {
        let out = Command::new("openssl")
            .args(args)
            .current_dir(dir)
            .output()
            .expect("openssl is installed");
        assert!(
            out.status.success(),
            "openssl {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    let (ca_key, ca_pem) = (format!("{ca}.key"), format!("{ca}.pem"));
    run(&[
        "req",
        "-x509",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:prime256v1",
        "-nodes",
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
    ]);
    std::fs::write(
        dir.join("leaf.ext"),
        "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\n\
         extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=IP:127.0.0.1\n",
    )
    .unwrap();
    for n in names {
        let (key, csr, pem) = (format!("{n}.key"), format!("{n}.csr"), format!("{n}.pem"));
        run(&[
            "req",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
            "-nodes",
            "-keyout",
            &key,
            "-out",
            &csr,
            "-subj",
            &format!("/CN={n}"),
        ]);
        run(&[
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
            "leaf.ext",
        ]);
    }
}

/// An example file from config/, with its /etc/himha/tls/ paths pointed at `dir`.
fn example(name: &str, dir: &Path, replace: &[(&str, &str)]) -> PathBuf {
    let mut text = std::fs::read_to_string(repo().join("config").join(name)).unwrap();
    text = text.replace("/etc/himha/tls/", &format!("{}/", dir.display()));
    for (a, b) in replace {
        text = text.replace(a, b);
    }
    let out = dir.join(name.trim_end_matches(".example"));
    std::fs::write(&out, text).unwrap();
    out
}

#[test]
fn only_the_paired_uav_may_request_docking_over_mutual_tls() {
    let dir = tempfile::tempdir().unwrap();
    make_pki(dir.path(), "ca", &["robot", "uav1", "monitor", "rogue"]);
    make_pki(dir.path(), "other-ca", &["stranger"]);
    let port = free_port();
    let endpoint = format!("tls/127.0.0.1:{port}");
    let mut cfg = test_config(&endpoint);
    cfg.link.zenoh_config = Some(example("zenoh-mtls.json5.example", dir.path(), &[]));
    cfg.link.status_idle_rate_hz = 10.0;
    let link = Link::start(&cfg);
    let service = Service::start(&cfg);
    let mut obs = Observer::connect(&cfg.ipc.instance);
    obs.stand_and_walk(0.0);

    let uav_file = |cn: &str, ca: &str| {
        let f = example(
            "zenoh-uav-mtls.json5.example",
            dir.path(),
            &[
                ("uav1.", &format!("{cn}.")),
                ("ca.pem", &format!("{ca}.pem")),
            ],
        );
        let renamed = dir.path().join(format!("uav-{cn}.json5"));
        std::fs::rename(f, &renamed).unwrap();
        renamed
    };
    // A plain tcp peer cannot even connect to a tls/ endpoint; a certificate from another CA
    // fails the handshake; a listed read-only peer sees the state but may not ask; an unlisted
    // one gets nothing through.
    let plain = Uav::connect(&format!("tcp/127.0.0.1:{port}"), None);
    let stranger = Uav::connect(&endpoint, Some(&uav_file("stranger", "other-ca")));
    let monitor = Uav::connect(&endpoint, Some(&uav_file("monitor", "ca")));
    let rogue = Uav::connect(&endpoint, Some(&uav_file("rogue", "ca")));
    monitor
        .status
        .wait_status("the monitor sees the robot", Duration::from_secs(5), |s| {
            s.service && s.mode == "Locomotion"
        });
    for _ in 0..10 {
        for u in [&plain, &stranger, &monitor, &rogue] {
            u.request(cdr::encode_bool(true));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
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
    let uav = Uav::connect(&endpoint, Some(&uav_file("uav1", "ca")));
    let (refreshing, refresher) = uav.keep_docking();
    obs.wait("Docking for the paired UAV", Duration::from_secs(5), |s| {
        s.mode == Mode::Docking as u8 && policy_d(s) == 1.0
    });
    let t = Instant::now() + Duration::from_secs(2);
    while uav.imu.count() == 0 {
        assert!(Instant::now() < t, "no IMU for the paired UAV");
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(monitor.imu.count() > 0, "the monitor may read the IMU");
    refreshing.store(false, Ordering::Relaxed);
    let sent = refresher.join().unwrap();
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

#[test]
fn the_uav_tool_checks_the_safety_period_itself() {
    let port = free_port();
    let mut cfg = test_config(&format!("tcp/127.0.0.1:{port}"));
    cfg.plant.tilt_pitch_deg = 0.0;
    cfg.plant.tilt_roll_deg = 0.0;
    let link = Link::start(&cfg);
    let service = Service::start(&cfg);
    let mut obs = Observer::connect(&cfg.ipc.instance);
    obs.stand_and_walk(0.0);

    let opts = |secs: f64| UavOptions {
        mode: "peer".into(),
        listen: Vec::new(),
        connect: vec![format!("tcp/127.0.0.1:{port}")],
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
    let first = s.first_ready_s.expect("ready at some point");
    assert!(
        first >= cfg.link.calm_window_s as f64,
        "ready after {first} s"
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

/// A child process that is killed if the test fails before it ends.
struct Child(std::process::Child);

impl Drop for Child {
    fn drop(&mut self) {
        if self.0.try_wait().ok().flatten().is_none() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

/// Ends a child process with SIGINT (as Ctrl-C would), bounded.
fn interrupt(child: &mut std::process::Child) {
    // SAFETY: plain syscall on our own child.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGINT);
    }
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed() > Duration::from_secs(10) {
            let _ = child.kill();
            panic!("child did not stop on SIGINT");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn himha_link_and_himha_uav_as_processes() {
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let cfg = test_config(&endpoint);
    let service = Service::start(&cfg);
    let mut obs = Observer::connect(&cfg.ipc.instance);
    let bin = env!("CARGO_BIN_EXE_himha");
    let mut link = Child(
        Command::new(bin)
            .args(["link", "--config"])
            .arg(repo().join("config/stub.toml"))
            .args(["--instance", &cfg.ipc.instance, "--zenoh-listen", &endpoint])
            .env("HIMHA_LOG", "warn")
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    obs.stand_and_walk(0.0);
    // The UAV tool refreshes the lease for 3 s; its lease is config/stub.toml's (1 s).
    let out = Command::new(bin)
        .args([
            "uav",
            "--connect",
            &endpoint,
            "--dock",
            "on",
            "--duration",
            "3",
        ])
        .args(["--refresh-hz", "5", "--json"])
        .output()
        .unwrap();
    let text = String::from_utf8(out.stdout).unwrap();
    assert_eq!(out.status.code(), Some(0), "{text}");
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

    let out = Command::new(bin)
        .args([
            "uav",
            "--connect",
            &endpoint,
            "--dock",
            "off",
            "--duration",
            "1",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0));
    let human = String::from_utf8(out.stdout).unwrap();
    assert!(human.contains("== himha uav"), "{human}");
    obs.wait("Locomotion", Duration::from_secs(2), |s| {
        s.mode == Mode::Locomotion as u8
    });

    interrupt(&mut link.0);
    let mut report = String::new();
    std::io::Read::read_to_string(link.0.stdout.as_mut().unwrap(), &mut report).unwrap();
    assert!(report.contains("UAV link: requests"), "{report}");
    assert!(report.contains("0 malformed, 0 oversized"), "{report}");
    service.stop();
}

#[test]
fn client_mode_reaches_a_router_that_comes_up_later() {
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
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
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", r#""peer""#).unwrap();
    c.insert_json5("listen/endpoints", &format!(r#"["{endpoint}"]"#))
        .unwrap();
    c.insert_json5("connect/endpoints", "[]").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    c.insert_json5("scouting/gossip/enabled", "false").unwrap();
    let router = zenoh::open(c).wait().unwrap();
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
    let _ = router.close().wait();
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
    let (refreshing, refresher) = uav.keep_docking();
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
    refreshing.store(false, Ordering::Relaxed);
    refresher.join().unwrap();
    link.stop();
    service.stop();
    uav.close();
}
