//! The link in the rmw_zenoh key style, seen by a zenoh peer that knows only rmw_zenoh's
//! documented format (docs/uav-link.md, "rmw_zenoh's wire format"): the keys, the 33-byte
//! attachment, the liveliness tokens and the GIDs are built and parsed here from that text,
//! never by himha's encoder. The topology is a ROS 2 machine's: a zenoh router (as
//! `rmw_zenohd`), the link and the UAV as peers that connect to it and meet through its gossip.
//! Loopback only, multicast off, free ports, every wait bounded.

mod common;

use std::collections::BTreeMap;
use std::net::TcpListener;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::{SERVICE_TEST_BOUND, ServiceThread, bound, doing, test_name, within};
use himha::config::Config;
use himha::control::Mode;
use himha::control::service::{RunSummary, ServiceError, ServiceOptions, run_service};
use himha::ipc::service::{self as ipcsvc, CommandClient, StateSubscriber};
use himha::ipc::types::{CommandMsg, LocoState, kind};
use himha::link::{LinkError, LinkReport};
use himha::plant::PlantHandle;
use iceoryx2::prelude::{Node, ipc};
use zenoh::Wait;
use zenoh::qos::CongestionControl;

// The documented format, written out (the hashes as the spec gives them; the Python test
// recomputes them from the message definitions).
const IMU_HASH: &str = "RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b";
const TWIST_HASH: &str = "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64";
const BOOL_HASH: &str = "RIHS01_feb91e995ff9ebd09c0cb3d2aed18b11077585839fb5db80193b62d74528f6c9";
const STRING_HASH: &str = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18";
const DOMAIN: u32 = 3;

fn data_key(topic: &str, dds_type: &str, hash: &str) -> String {
    format!("{DOMAIN}/{topic}/{dds_type}/{hash}")
}

const ZENOH_TIMEOUT: Duration = Duration::from_secs(15);
const STOP_TIMEOUT: Duration = Duration::from_secs(5);

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A zenoh config on loopback: no multicast; gossip on, as rmw_zenoh's sessions have it.
fn loopback(mode: &str, listen: &[String], connect: &[String]) -> zenoh::Config {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", &serde_json::to_string(mode).unwrap())
        .unwrap();
    c.insert_json5("listen/endpoints", &serde_json::to_string(listen).unwrap())
        .unwrap();
    c.insert_json5(
        "connect/endpoints",
        &serde_json::to_string(connect).unwrap(),
    )
    .unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    c.insert_json5("scouting/gossip/enabled", "true").unwrap();
    c
}

/// The router (what `rmw_zenohd` is), on a free port.
fn router() -> (zenoh::Session, String) {
    for _ in 0..5 {
        let ep = format!("tcp/127.0.0.1:{}", free_port());
        let cfg = loopback("router", std::slice::from_ref(&ep), &[]);
        match within(ZENOH_TIMEOUT, "the router to open", move || {
            zenoh::open(cfg).wait()
        }) {
            Ok(s) => return (s, ep),
            Err(e) => eprintln!("router on {ep}: {e}; another port"),
        }
    }
    panic!("no port for the router");
}

fn close(s: zenoh::Session, what: &str) {
    within(ZENOH_TIMEOUT, what, move || s.close().wait()).unwrap();
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn test_config(router: &str) -> Config {
    static N: AtomicUsize = AtomicUsize::new(0);
    let mut cfg = Config::load(&repo().join("config/stub.toml")).unwrap();
    cfg.ipc.instance = format!(
        "rmwz-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::SeqCst)
    );
    cfg.robot.bind = "127.0.0.1:0".parse().unwrap();
    common::tolerant_of_load(&mut cfg);
    cfg.link.enabled = true;
    cfg.link.key_style = "rmw_zenoh".into();
    cfg.link.ros_domain_id = DOMAIN;
    cfg.link.mode = "peer".into();
    // As rmw_zenoh's default (tcp/localhost:0), on 127.0.0.1.
    cfg.link.listen = vec!["tcp/127.0.0.1:0".into()];
    cfg.link.connect = vec![router.to_owned()];
    cfg.link.lease_s = 0.5;
    cfg.link.publish_rate_hz = 50.0;
    cfg.link.status_idle_rate_hz = 20.0;
    cfg.validate().unwrap();
    cfg
}

/// The service and its stub plant; dropped (a failed test), the service is stopped.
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
        Service {
            thread: Some(ServiceThread::spawn(what, stop, move || {
                run_service(&cfg, opts)
            })),
            plant: Some(plant),
        }
    }

    fn stop(mut self) {
        doing(&test_name(), "the service to stop");
        self.thread
            .take()
            .unwrap()
            .stop(Duration::from_secs(10))
            .unwrap();
        self.plant.take().unwrap().stop();
    }
}

fn start_link(cfg: &Config) -> ServiceThread<LinkReport> {
    let stop = Arc::new(AtomicBool::new(false));
    let (link_cfg, instance, flag) = (cfg.link.clone(), cfg.ipc.instance.clone(), stop.clone());
    let handle: Result<_, LinkError> =
        within(ZENOH_TIMEOUT, "the link to open its session", move || {
            himha::link::spawn(&link_cfg, &instance, flag)
        });
    let handle = handle.unwrap_or_else(|e| panic!("the link: {e}"));
    ServiceThread::spawn("the UAV link thread", stop, move || match handle.join() {
        Ok(r) => r,
        Err(p) => std::panic::resume_unwind(p),
    })
}

/// The test's own view of the service over the IPC.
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
            let attempt = ipcsvc::node(instance, "rmwz_test").and_then(|node| {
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

    fn wait(&mut self, what: &str, timeout: Duration, ok: impl Fn(&LocoState) -> bool) {
        doing(&test_name(), what);
        let t0 = Instant::now();
        loop {
            while let Some(s) = self.sub.receive().unwrap() {
                self.last = Some(*s.payload());
            }
            if self.last.as_ref().is_some_and(&ok) {
                return;
            }
            assert!(
                t0.elapsed() < timeout,
                "timed out waiting for {what}; last mode {:?} docking {:?}",
                self.last.map(|s| s.mode),
                self.last.map(|s| s.docking)
            );
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    fn call(&self, k: u32, args: [f32; 4]) {
        let msg = CommandMsg {
            kind: k,
            source: 0,
            args,
        };
        let r = ipcsvc::call(&self.client, &self.instance, msg, Duration::from_secs(2)).unwrap();
        assert!(r.accepted != 0, "command {k}: {}", r.text());
    }

    fn stand_and_walk(&mut self) {
        self.wait("the robot's state", Duration::from_secs(10), |s| {
            s.robot_ok == 1 && s.state_utc_ns != 0
        });
        self.call(kind::STAND, [0.0; 4]);
        self.wait("the stand to finish", Duration::from_secs(10), |s| {
            s.mode == Mode::StandUp as u8 && s.ramp_done != 0
        });
        self.call(kind::WALK, [0.2, 0.0, 0.0, 120.0]);
        self.wait("Locomotion", Duration::from_secs(5), |s| {
            s.mode == Mode::Locomotion as u8
        });
    }
}

/// rmw_zenoh's attachment as the documentation describes it, parsed here.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Attachment {
    seq: i64,
    stamp_ns: i64,
    gid: [u8; 16],
}

fn parse_attachment(a: &[u8]) -> Result<Attachment, String> {
    if a.len() != 33 {
        return Err(format!("{} bytes, not 33", a.len()));
    }
    if a[16] != 16 {
        return Err(format!("GID length byte {}", a[16]));
    }
    Ok(Attachment {
        seq: i64::from_le_bytes(a[..8].try_into().unwrap()),
        stamp_ns: i64::from_le_bytes(a[8..16].try_into().unwrap()),
        gid: a[17..].try_into().unwrap(),
    })
}

fn make_attachment(seq: i64, gid: &[u8; 16]) -> Vec<u8> {
    let mut a = seq.to_le_bytes().to_vec();
    a.extend_from_slice(&(now_ns() as i64).to_le_bytes());
    a.push(16);
    a.extend_from_slice(gid);
    a
}

/// The labelled attachment of rmw_zenoh before Jazzy 0.2.4 / Humble 0.1.2: each value after
/// its name (zenoh-ext strings: a length byte, the bytes).
fn old_attachment(seq: i64, gid: &[u8; 16]) -> Vec<u8> {
    let mut a = Vec::new();
    let label = |a: &mut Vec<u8>, s: &str| {
        a.push(s.len() as u8);
        a.extend_from_slice(s.as_bytes());
    };
    label(&mut a, "sequence_number");
    a.extend_from_slice(&seq.to_le_bytes());
    label(&mut a, "source_timestamp");
    a.extend_from_slice(&(now_ns() as i64).to_le_bytes());
    label(&mut a, "source_gid");
    a.push(16);
    a.extend_from_slice(gid);
    a
}

/// GID: XXH3-128 of the whole liveliness token, low 64 bits then high, little-endian.
fn gid_of(token: &str) -> [u8; 16] {
    let h = xxhash_rust::xxh3::xxh3_128(token.as_bytes());
    let mut g = [0u8; 16];
    g[..8].copy_from_slice(&(h as u64).to_le_bytes());
    g[8..].copy_from_slice(&((h >> 64) as u64).to_le_bytes());
    g
}

fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64
}

/// One liveliness token, split by the grammar of the documentation.
#[derive(Debug, Clone, PartialEq)]
struct Token {
    key: String,
    domain: String,
    zid: String,
    nid: String,
    id: String,
    kind: String,
    enclave: String,
    namespace: String,
    node: String,
    /// topic, type, hash, qos for MP/MS/SS/SC.
    topic: Option<[String; 4]>,
}

fn parse_token(key: &str) -> Result<Token, String> {
    let p: Vec<&str> = key.split('/').collect();
    if p.first() != Some(&"@ros2_lv") {
        return Err(format!("{key}: not in @ros2_lv"));
    }
    if p.iter().any(|s| s.is_empty()) {
        return Err(format!("{key}: an empty chunk"));
    }
    let kind = *p.get(5).ok_or(format!("{key}: too short"))?;
    let n = match kind {
        "NN" => 9,
        "MP" | "MS" | "SS" | "SC" => 13,
        k => return Err(format!("{key}: entity {k}")),
    };
    if p.len() != n {
        return Err(format!("{key}: {} chunks for {kind}, not {n}", p.len()));
    }
    let demangle = |s: &str| s.replace('%', "/");
    Ok(Token {
        key: key.to_owned(),
        domain: p[1].into(),
        zid: p[2].into(),
        nid: p[3].into(),
        id: p[4].into(),
        kind: kind.into(),
        enclave: demangle(p[6]),
        namespace: demangle(p[7]),
        node: demangle(p[8]),
        topic: (n == 13).then(|| {
            [
                demangle(p[9]),
                demangle(p[10]),
                demangle(p[11]),
                p[12].to_owned(),
            ]
        }),
    })
}

/// QoS chunk `rel:dur:hist,depth:dl_s,dl_ns:life_s,life_ns:liv,lease_s,lease_ns` with the
/// defaults (reliable=1, volatile=2, keep_last=1, depth 42, infinite, automatic) filled in.
fn parse_qos(q: &str) -> Result<BTreeMap<&'static str, String>, String> {
    let parts: Vec<&str> = q.split(':').collect();
    if parts.len() != 6 {
        return Err(format!("qos {q:?}: {} parts", parts.len()));
    }
    let sub = |i: usize, n: usize| -> Result<Vec<String>, String> {
        let v: Vec<String> = parts[i].split(',').map(str::to_owned).collect();
        if v.len() == n {
            Ok(v)
        } else {
            Err(format!("qos {q:?}: part {i}"))
        }
    };
    let or = |s: &str, d: &str| {
        if s.is_empty() {
            d.to_owned()
        } else {
            s.to_owned()
        }
    };
    let hist = sub(2, 2)?;
    sub(3, 2)?;
    sub(4, 2)?;
    sub(5, 3)?;
    Ok(BTreeMap::from([
        ("reliability", or(parts[0], "1")),
        ("durability", or(parts[1], "2")),
        ("history", or(&hist[0], "1")),
        ("depth", or(&hist[1], "42")),
    ]))
}

/// A sample's payload and attachment.
type Got = (Vec<u8>, Option<Vec<u8>>);

/// Every sample of one key.
#[derive(Clone, Default)]
struct Inbox(Arc<Mutex<Vec<Got>>>);

impl Inbox {
    fn all(&self) -> Vec<Got> {
        self.0.lock().unwrap().clone()
    }

    fn count(&self) -> usize {
        self.0.lock().unwrap().len()
    }
}

fn subscribe(s: &zenoh::Session, key: &str, inbox: &Inbox) -> zenoh::pubsub::Subscriber<()> {
    let inbox = inbox.clone();
    s.declare_subscriber(key.to_owned())
        .callback(move |smp| {
            inbox.0.lock().unwrap().push((
                smp.payload().to_bytes().into_owned(),
                smp.attachment().map(|a| a.to_bytes().into_owned()),
            ))
        })
        .wait()
        .unwrap()
}

/// A peer like a ROS 2 node: it joins the router and listens for the peers it hears of.
fn ros_peer(router_ep: &str) -> zenoh::Session {
    let cfg = loopback("peer", &["tcp/127.0.0.1:0".into()], &[router_ep.to_owned()]);
    within(ZENOH_TIMEOUT, "the UAV's session", move || {
        zenoh::open(cfg).wait()
    })
    .unwrap()
}

/// The tokens the session sees once the link's five are there (or after 10 s).
fn graph(s: &zenoh::Session) -> Vec<String> {
    let t0 = Instant::now();
    loop {
        let found = tokens(s);
        if found.len() >= 5 || t0.elapsed() > Duration::from_secs(10) {
            return found;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// All `@ros2_lv/<domain>/**` tokens the session can see now, each once: a liveliness query
/// can answer the same token twice (seen once in CI: three of the five), and a graph cache,
/// rmw_zenoh's too, keys the graph by the token's key.
fn tokens(s: &zenoh::Session) -> Vec<String> {
    let found = Arc::new(Mutex::new(Vec::new()));
    let f = Arc::clone(&found);
    let s = s.clone();
    within(ZENOH_TIMEOUT, "a liveliness query", move || {
        let replies = s
            .liveliness()
            .get(format!("@ros2_lv/{DOMAIN}/**"))
            .timeout(Duration::from_secs(2))
            .wait()
            .unwrap();
        while let Ok(r) = replies.recv() {
            if let Ok(sample) = r.result() {
                f.lock()
                    .unwrap()
                    .push(sample.key_expr().as_str().to_owned());
            }
        }
    });
    let mut keys = found.lock().map(|v| v.clone()).unwrap();
    keys.sort();
    keys.dedup();
    keys
}

/// The docking status (a std_msgs/String: CDR header, u32 length with NUL, text, NUL) as JSON.
fn status_json(payload: &[u8]) -> serde_json::Value {
    assert_eq!(&payload[..4], &[0, 1, 0, 0], "CDR little-endian header");
    let n = u32::from_le_bytes(payload[4..8].try_into().unwrap()) as usize;
    assert_eq!(payload.len(), 8 + n, "string length");
    assert_eq!(payload[8 + n - 1], 0, "NUL");
    serde_json::from_slice(&payload[8..8 + n - 1]).unwrap()
}

#[test]
fn a_peer_that_knows_only_rmw_zenoh_sees_the_node_and_docks_the_robot() {
    sees_the_node_and_docks(false);
}

/// himha as a client of a router elsewhere (the UAV's): the router relays everything, the UAV's
/// nodes never reach himha directly.
#[test]
fn as_a_client_of_the_router_the_same() {
    sees_the_node_and_docks(true);
}

fn sees_the_node_and_docks(client: bool) {
    let _bound = bound(SERVICE_TEST_BOUND);
    let (router, router_ep) = router();
    let mut cfg = test_config(&router_ep);
    if client {
        cfg.link.mode = "client".into();
        cfg.link.listen = Vec::new();
    }
    let link = start_link(&cfg);
    let service = Service::start(&cfg);
    let mut obs = Observer::connect(&cfg.ipc.instance);

    // The UAV: a peer like a ROS 2 node, on the same router.
    let uav = ros_peer(&router_ep);
    let imu_key = data_key("quadruped/imu", "sensor_msgs::msg::dds_::Imu_", IMU_HASH);
    let twist_key = data_key(
        "quadruped/velocity",
        "geometry_msgs::msg::dds_::TwistStamped_",
        TWIST_HASH,
    );
    let status_key = data_key(
        "quadruped/docking/status",
        "std_msgs::msg::dds_::String_",
        STRING_HASH,
    );
    let request_key = data_key(
        "quadruped/docking/request",
        "std_msgs::msg::dds_::Bool_",
        BOOL_HASH,
    );
    let (imu, twist, status) = (Inbox::default(), Inbox::default(), Inbox::default());
    let _subs = [
        subscribe(&uav, &imu_key, &imu),
        subscribe(&uav, &twist_key, &twist),
        subscribe(&uav, &status_key, &status),
    ];

    // The graph: the node and its entities, by their tokens.
    let found: Vec<Token> = graph(&uav)
        .iter()
        .map(|k| parse_token(k).unwrap_or_else(|e| panic!("token grammar: {e}")))
        .collect();
    let node = found
        .iter()
        .find(|t| t.kind == "NN")
        .unwrap_or_else(|| panic!("no node token in {found:?}"));
    assert_eq!(
        (
            node.domain.as_str(),
            node.enclave.as_str(),
            node.namespace.as_str(),
            node.node.as_str()
        ),
        (DOMAIN.to_string().as_str(), "/", "/", "himha")
    );
    assert_eq!(node.nid, node.id, "a node token repeats its id");
    let entity = |kind: &str, topic: &str| {
        found
            .iter()
            .find(|t| t.kind == kind && t.topic.as_ref().is_some_and(|x| x[0] == topic))
            .unwrap_or_else(|| panic!("no {kind} token for {topic} in {found:?}"))
            .clone()
    };
    let imu_tok = entity("MP", "/quadruped/imu");
    let twist_tok = entity("MP", "/quadruped/velocity");
    entity("MP", "/quadruped/docking/status");
    let req_tok = entity("MS", "/quadruped/docking/request");
    for t in [&imu_tok, &twist_tok, &req_tok] {
        assert_eq!((&t.zid, &t.nid), (&node.zid, &node.nid), "{}", t.key);
        assert_eq!((&t.node, &t.namespace), (&node.node, &node.namespace));
    }
    let ids: std::collections::BTreeSet<&str> = found.iter().map(|t| t.id.as_str()).collect();
    assert_eq!(ids.len(), found.len(), "entity ids are unique: {found:?}");
    let [_, ty, hash, qos] = imu_tok.topic.clone().unwrap();
    assert_eq!(
        (ty.as_str(), hash.as_str()),
        ("sensor_msgs::msg::dds_::Imu_", IMU_HASH)
    );
    let q = parse_qos(&qos).unwrap();
    assert_eq!(q["reliability"], "1", "sensor data is announced reliable");
    assert_eq!(q["durability"], "2", "volatile");
    assert_eq!(q["history"], "1", "keep last");
    let [_, ty, hash, qos] = req_tok.topic.clone().unwrap();
    assert_eq!(
        (ty.as_str(), hash.as_str()),
        ("std_msgs::msg::dds_::Bool_", BOOL_HASH)
    );
    parse_qos(&qos).unwrap();
    // The link's session is the token's zid; as a peer, the UAV reached it directly (gossip).
    let peers: Vec<String> = uav
        .info()
        .peers_zid()
        .wait()
        .map(|z| z.to_string())
        .collect();
    assert_eq!(
        peers.contains(&node.zid),
        !client,
        "{peers:?} vs {}",
        node.zid
    );

    // The UAV's own publisher, announced like a ROS 2 node's, its GID from its token.
    let uav_zid = uav.zid().to_string();
    let uav_node = format!("@ros2_lv/{DOMAIN}/{uav_zid}/0/0/NN/%/%/uav");
    let uav_pub = format!(
        "@ros2_lv/{DOMAIN}/{uav_zid}/0/1/MP/%/%/uav/%quadruped%docking%request/std_msgs::msg::dds_::Bool_/{BOOL_HASH}/::,1:,:,:,,"
    );
    let uav_gid = gid_of(&uav_pub);
    let _uav_tokens =
        [&uav_node, &uav_pub].map(|t| uav.liveliness().declare_token(t.clone()).wait().unwrap());

    obs.stand_and_walk();
    assert_eq!(imu.count(), 0, "no stream outside docking");

    // Docking on, refreshed at 10 Hz, each request with a proper attachment.
    let seq = Arc::new(AtomicUsize::new(0));
    let refresher = {
        let (s, key, seq) = (uav.clone(), request_key.clone(), Arc::clone(&seq));
        let stop = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&stop);
        ServiceThread::spawn("the UAV's refresher", stop, move || {
            while !flag.load(Ordering::Relaxed) {
                let n = seq.fetch_add(1, Ordering::SeqCst) as i64 + 1;
                s.put(key.clone(), vec![0u8, 1, 0, 0, 1])
                    .attachment(make_attachment(n, &uav_gid))
                    .congestion_control(CongestionControl::Block)
                    .wait()
                    .unwrap();
                std::thread::sleep(Duration::from_millis(100));
            }
        })
    };
    obs.wait("Docking", Duration::from_secs(3), |s| {
        s.mode == Mode::Docking as u8 && s.docking == 1
    });
    let t0 = Instant::now();
    while imu.count() < 50 && t0.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(20));
    }
    refresher.stop(STOP_TIMEOUT);
    let on_sent = seq.load(Ordering::SeqCst) as u64;

    // Every sample: a valid 33-byte attachment, sequence numbers 1, 2, 3 ..., the publisher's
    // GID, a recent source timestamp.
    for (name, inbox, tok) in [("imu", &imu, &imu_tok), ("twist", &twist, &twist_tok)] {
        let got = inbox.all();
        assert!(got.len() >= 20, "{name}: {} samples", got.len());
        let atts: Vec<Attachment> = got
            .iter()
            .map(|(_, a)| parse_attachment(a.as_deref().expect("an attachment")).unwrap())
            .collect();
        let seqs: Vec<i64> = atts.iter().map(|a| a.seq).collect();
        let want: Vec<i64> = (1..=seqs.len() as i64).collect();
        assert_eq!(seqs, want, "{name}: sequence numbers");
        let gid = gid_of(&tok.key);
        assert!(
            atts.iter().all(|a| a.gid == gid),
            "{name}: GID of {}",
            tok.key
        );
        let age_ns = now_ns() as i64 - atts.last().unwrap().stamp_ns;
        assert!(
            (0..5_000_000_000).contains(&age_ns),
            "{name}: age {age_ns} ns"
        );
    }
    // The payloads: CDR, the header's frame id where the documentation puts it.
    let (p, _) = imu.all()[0].clone();
    assert_eq!(p.len(), 332, "sensor_msgs/Imu with the default frame id");
    assert_eq!(&p[..4], &[0, 1, 0, 0]);
    assert_eq!(&p[12..30], b"\x0e\0\0\0quadruped_imu\0");
    assert_eq!(twist.all()[0].0.len(), 84);

    // Off, then requests the link must drop: none without an attachment, none in the old
    // labelled format, none with a broken one.
    uav.put(request_key.clone(), vec![0u8, 1, 0, 0, 0])
        .attachment(make_attachment(on_sent as i64 + 1, &uav_gid))
        .congestion_control(CongestionControl::Block)
        .wait()
        .unwrap();
    obs.wait("Locomotion after off", Duration::from_secs(3), |s| {
        s.mode == Mode::Locomotion as u8 && s.docking == 0
    });
    let put = |a: Option<Vec<u8>>| {
        let b = uav
            .put(request_key.clone(), vec![0u8, 1, 0, 0, 1])
            .congestion_control(CongestionControl::Block);
        match a {
            Some(a) => b.attachment(a).wait().unwrap(),
            None => b.wait().unwrap(),
        }
    };
    for _ in 0..3 {
        put(None);
    }
    put(Some(old_attachment(100, &uav_gid)));
    put(Some(old_attachment(101, &uav_gid)));
    put(Some(crate_plain_attachment()));
    std::thread::sleep(Duration::from_millis(500));
    obs.wait("still Locomotion", Duration::from_millis(100), |s| {
        s.mode == Mode::Locomotion as u8 && s.docking == 0
    });
    // The status, on its rmw_zenoh key as a std_msgs/String, says why.
    let t0 = Instant::now();
    let st = loop {
        let last = status.all().last().cloned();
        if let Some((p, a)) = last {
            parse_attachment(a.as_deref().expect("status attachment")).unwrap();
            let v = status_json(&p);
            if v["requests_old_attachment"] == 2 || t0.elapsed() > Duration::from_secs(3) {
                break v;
            }
        }
        assert!(t0.elapsed() < Duration::from_secs(5), "no status");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(st["requests_bad_attachment"], 4, "{st}");
    assert_eq!(st["requests_old_attachment"], 2, "{st}");
    assert_eq!(st["mode"], "Locomotion", "{st}");

    doing(&test_name(), "the link to stop");
    let r = link.stop(STOP_TIMEOUT);
    println!("{r}");
    assert_eq!(r.requests_on, on_sent, "{r}");
    assert_eq!(r.requests_off, 1, "{r}");
    assert_eq!(r.rejected_attachment, 4, "{r}");
    assert_eq!(r.rejected_old_attachment, 2, "{r}");
    assert_eq!(r.requests_received, on_sent + 1 + 6, "{r}");
    assert!(
        r.to_string().contains("2 in the old labelled format"),
        "{r}"
    );
    service.stop();
    drop(_subs);
    close(uav, "the UAV's session to close");
    close(router, "the router to close");
}

/// The plain style's 16-byte attachment (u64 seq, u64 time): not rmw_zenoh's.
fn crate_plain_attachment() -> Vec<u8> {
    let mut a = 7u64.to_le_bytes().to_vec();
    a.extend_from_slice(&now_ns().to_le_bytes());
    a
}

/// The access control of docs/uav-link.md for this style (rules on the rmw_zenoh keys and the
/// `@ros2_lv` tokens), for every peer on loopback; without `request_in`, no request reaches the
/// link while the graph and the status still do.
fn acl_file(dir: &std::path::Path, with_requests: bool) -> PathBuf {
    let requests = if with_requests {
        r#"{ id: "request_in", permission: "allow", flows: ["ingress"], messages: ["put"],
             key_exprs: ["*/quadruped/docking/request/**"] },"#
    } else {
        ""
    };
    let policy_rules = if with_requests {
        r#"["declare", "state_out", "request_in"]"#
    } else {
        r#"["declare", "state_out"]"#
    };
    let text = format!(
        r#"{{ access_control: {{ enabled: true, default_permission: "deny",
          rules: [
            {{ id: "declare", permission: "allow", flows: ["ingress", "egress"],
               messages: ["declare_subscriber", "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
               key_exprs: ["*/quadruped/**", "@ros2_lv/**"] }},
            {{ id: "state_out", permission: "allow", flows: ["egress"], messages: ["put"],
               key_exprs: ["*/quadruped/imu/**", "*/quadruped/velocity/**", "*/quadruped/docking/status/**"] }},
            {requests}
          ],
          subjects: [{{ id: "loopback", interfaces: ["lo"] }}],
          policies: [{{ rules: {policy_rules}, subjects: ["loopback"] }}] }} }}"#
    );
    let f = dir.join("acl.json5");
    std::fs::write(&f, text).unwrap();
    f
}

fn acl_lets_requests_in(with_requests: bool) {
    let _bound = bound(SERVICE_TEST_BOUND);
    let dir = tempfile::tempdir().unwrap();
    let (router, router_ep) = router();
    let mut cfg = test_config(&router_ep);
    cfg.link.zenoh_config = Some(acl_file(dir.path(), with_requests));
    // No service: the link and its status alone.
    let link = start_link(&cfg);
    let uav = ros_peer(&router_ep);
    let status = Inbox::default();
    let status_key = data_key(
        "quadruped/docking/status",
        "std_msgs::msg::dds_::String_",
        STRING_HASH,
    );
    let _sub = subscribe(&uav, &status_key, &status);
    let found = graph(&uav);
    assert_eq!(
        found.len(),
        5,
        "the node's tokens through the ACL: {found:?}"
    );
    let t0 = Instant::now();
    while status.count() == 0 {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "no status through the ACL"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let request_key = data_key(
        "quadruped/docking/request",
        "std_msgs::msg::dds_::Bool_",
        BOOL_HASH,
    );
    let gid = gid_of("a publisher of the test");
    for seq in 1..=3 {
        uav.put(request_key.clone(), vec![0u8, 1, 0, 0, 1])
            .attachment(make_attachment(seq, &gid))
            .congestion_control(CongestionControl::Block)
            .wait()
            .unwrap();
    }
    let want = if with_requests { 3 } else { 0 };
    let t0 = Instant::now();
    let received = loop {
        let (p, _) = status.all().last().cloned().unwrap();
        let n = status_json(&p)["requests_received"].as_u64().unwrap();
        if (with_requests && n == want) || t0.elapsed() > Duration::from_secs(2) {
            break n;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(received, want, "requests through the ACL");
    doing(&test_name(), "the link to stop");
    let r = link.stop(STOP_TIMEOUT);
    assert_eq!(r.requests_received, want, "{r}");
    assert_eq!(r.rejected_attachment + r.rejected_old_attachment, 0, "{r}");
    drop(_sub);
    close(uav, "the UAV's session to close");
    close(router, "the router to close");
}

#[test]
fn access_control_on_the_rmw_zenoh_keys_lets_the_graph_status_and_requests_through() {
    acl_lets_requests_in(true);
}

#[test]
fn access_control_without_the_request_rule_keeps_requests_out() {
    acl_lets_requests_in(false);
}

#[test]
fn himha_uav_refuses_the_rmw_zenoh_style_with_a_reason() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("rmw.toml");
    let stub = std::fs::read_to_string(repo().join("config/stub.toml")).unwrap();
    // stub.toml has a [link] table: the key goes into it.
    let text = stub.replacen("[link]\n", "[link]\nkey_style = \"rmw_zenoh\"\n", 1);
    assert_ne!(text, stub, "config/stub.toml has a [link] table");
    std::fs::write(&f, text).unwrap();
    let out = common::output_within(
        std::process::Command::new(common::BIN)
            .args(["uav", "--duration", "0.1", "--config"])
            .arg(&f),
        common::CLI_TIMEOUT,
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("plain key style only"), "{err}");
}
