//! The zenoh link to the UAV: docking requests in, IMU and estimated velocity out. It talks to
//! the loop only through the iceoryx2 IPC, on its own threads, and never makes the loop wait:
//! the state service drops a slow subscriber's oldest samples, and requests are the same
//! non-blocking request-response every CLI command uses. See docs/uav-link.md.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, SyncSender, TrySendError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use zenoh::Wait;
use zenoh::bytes::Encoding;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::{Sample, SampleKind};

use crate::config::LinkConfig;
use crate::ipc::wake::Wake;

pub mod calm;
pub mod cdr;
pub mod cli;
pub mod rmw;
pub mod status;
pub mod uav;
mod worker;
pub mod zconf;

/// A link that could not start.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("link configuration: {0}")]
    Config(String),
    #[error("zenoh session: {0}")]
    Open(String),
    #[error("zenoh {key}: {message}")]
    Declare { key: String, message: String },
    #[error("link thread: {0}")]
    Thread(String),
}

/// What a finished link saw.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LinkReport {
    /// Samples on the request key (every one, good or bad).
    pub requests_received: u64,
    /// Well-formed requests: `true` and `false`.
    pub requests_on: u64,
    pub requests_off: u64,
    pub rejected_malformed: u64,
    pub rejected_oversized: u64,
    /// Dropped because the link's request queue was full (a flood).
    pub rejected_queue_full: u64,
    /// rmw_zenoh style: dropped for a missing or malformed attachment, and for the labelled
    /// attachment of rmw_zenoh before Jazzy 0.2.4 / Humble 0.1.2.
    pub rejected_attachment: u64,
    pub rejected_old_attachment: u64,
    /// Requests sent to the service over the IPC, repeats included.
    pub forwarded: u64,
    /// DOCK_OFF sent again because the state still showed docking.
    pub off_repeats: u64,
    /// Consecutive equal requests merged while waiting for the IPC.
    pub coalesced: u64,
    pub accepted: u64,
    /// The service answered "no" (e.g. docking from Passive).
    pub refused: u64,
    /// No service, no answer within 1 s, or too old to be worth sending.
    pub undelivered: u64,
    /// Messages published, per key.
    pub published: Vec<(String, u64)>,
    pub publish_errors: u64,
    /// New states read from the IPC.
    pub states_received: u64,
    /// Times the state stream (re)appeared, and disappeared.
    pub ipc_connects: u64,
    pub ipc_losses: u64,
}

impl LinkReport {
    pub fn published_on(&self, key: &str) -> u64 {
        self.published
            .iter()
            .find(|(k, _)| k == key)
            .map_or(0, |(_, n)| *n)
    }

    /// Stream reappearances after the first.
    pub fn ipc_reconnects(&self) -> u64 {
        self.ipc_connects.saturating_sub(1)
    }

    /// Requests dropped by the link or refused by the service.
    pub fn rejected(&self) -> u64 {
        self.rejected_malformed
            + self.rejected_oversized
            + self.rejected_queue_full
            + self.rejected_attachment
            + self.rejected_old_attachment
            + self.refused
    }
}

impl std::fmt::Display for LinkReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "UAV link: requests {} received ({} on, {} off), {} forwarded ({} off repeats, {} merged), {} accepted",
            self.requests_received,
            self.requests_on,
            self.requests_off,
            self.forwarded,
            self.off_repeats,
            self.coalesced,
            self.accepted
        )?;
        writeln!(
            f,
            "  rejected: {} malformed, {} oversized, {} queue full, {} refused by the service; {} undelivered",
            self.rejected_malformed,
            self.rejected_oversized,
            self.rejected_queue_full,
            self.refused,
            self.undelivered
        )?;
        if self.rejected_attachment + self.rejected_old_attachment > 0 {
            writeln!(
                f,
                "  rejected for the rmw_zenoh attachment: {} missing or malformed, {} in the old labelled format",
                self.rejected_attachment, self.rejected_old_attachment
            )?;
        }
        let published: Vec<String> = self
            .published
            .iter()
            .map(|(k, n)| format!("{k} {n}"))
            .collect();
        writeln!(
            f,
            "  published: {} ({} errors)",
            published.join(", "),
            self.publish_errors
        )?;
        write!(
            f,
            "  IPC: {} states, {} connects, {} reconnects, {} losses",
            self.states_received,
            self.ipc_connects,
            self.ipc_reconnects(),
            self.ipc_losses
        )
    }
}

/// A docking request as it leaves the zenoh callback.
#[derive(Debug, Clone, Copy)]
struct UavRequest {
    on: bool,
    at: Instant,
}

/// Counted on zenoh's receive thread.
#[derive(Debug, Default)]
struct Counters {
    received: AtomicU64,
    on: AtomicU64,
    off: AtomicU64,
    malformed: AtomicU64,
    oversized: AtomicU64,
    queue_full: AtomicU64,
    attachment: AtomicU64,
    old_attachment: AtomicU64,
}

impl Counters {
    fn get(c: &AtomicU64) -> u64 {
        c.load(Ordering::Relaxed)
    }

    fn add(c: &AtomicU64) -> u64 {
        c.fetch_add(1, Ordering::Relaxed) + 1
    }
}

/// Log the first few of a kind, then fewer and fewer (a flood must not flood the log).
fn worth_logging(n: u64) -> bool {
    n <= 10 || n.is_power_of_two()
}

/// The sequence number and the send time, on every message: 16 bytes, u64 LE each.
pub fn attachment(seq: u64, sent_utc_ns: u64) -> [u8; 16] {
    let mut a = [0u8; 16];
    a[..8].copy_from_slice(&seq.to_le_bytes());
    a[8..].copy_from_slice(&sent_utc_ns.to_le_bytes());
    a
}

/// The inverse of [`attachment`].
pub fn parse_attachment(a: &[u8]) -> Option<(u64, u64)> {
    if a.len() != 16 {
        return None;
    }
    Some((
        u64::from_le_bytes(a[..8].try_into().ok()?),
        u64::from_le_bytes(a[8..].try_into().ok()?),
    ))
}

/// Now, ns since the Unix epoch.
pub fn utc_now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// The zenoh side: a session, the three publishers and the request subscriber.
struct Outputs {
    session: zenoh::Session,
    imu: Publisher<'static>,
    velocity: Publisher<'static>,
    status: Publisher<'static>,
    _requests: Subscriber<()>,
    /// rmw_zenoh style only.
    rmw: Option<RmwOutputs>,
}

/// What the rmw_zenoh style adds: the publishers' GIDs (imu, velocity, status) for their
/// attachments, and the liveliness tokens that make the node and its topics visible.
struct RmwOutputs {
    gids: [[u8; 16]; 3],
    tokens: Vec<LivelinessToken>,
}

/// How the status travels: rmw_zenoh style always as `std_msgs/msg/String`.
fn status_format(cfg: &LinkConfig) -> status::StatusFormat {
    match rmw::KeyStyle::from_config(&cfg.key_style) {
        rmw::KeyStyle::RmwZenoh => status::StatusFormat::RosString,
        rmw::KeyStyle::Plain => status::StatusFormat::from_config(&cfg.status_format),
    }
}

fn declare_err(key: &str) -> impl FnOnce(zenoh::Error) -> LinkError + '_ {
    move |e| LinkError::Declare {
        key: key.to_owned(),
        message: e.to_string(),
    }
}

impl Outputs {
    fn declare(
        session: zenoh::Session,
        cfg: &LinkConfig,
        tx: SyncSender<UavRequest>,
        counters: Arc<Counters>,
        wake: Arc<Wake>,
    ) -> Result<Outputs, LinkError> {
        let style = rmw::KeyStyle::from_config(&cfg.key_style);
        let graph = (style == rmw::KeyStyle::RmwZenoh)
            .then(|| rmw::Graph::new(cfg, &session.zid().to_string(), REQUEST_QUEUE as u32));
        let key_of = |plain: &str, e: fn(&rmw::Graph) -> &rmw::Entity| {
            graph
                .as_ref()
                .map_or(plain.to_owned(), |g| e(g).key.clone())
        };
        let imu_key = key_of(&cfg.imu_key, |g| &g.imu);
        let velocity_key = key_of(&cfg.velocity_key, |g| &g.velocity);
        let status_key = key_of(&cfg.status_key, |g| &g.status);
        let request_key = key_of(&cfg.request_key, |g| &g.requests);
        // State: newest wins (Drop), no batching, ahead of bulk traffic.
        let state = |key: &str, schema: &str| {
            session
                .declare_publisher(key.to_owned())
                .congestion_control(CongestionControl::Drop)
                .priority(Priority::RealTime)
                .express(true)
                .encoding(Encoding::APPLICATION_CDR.with_schema(schema))
                .wait()
                .map_err(declare_err(key))
        };
        let imu = state(&imu_key, rmw::IMU.name)?;
        let velocity = state(&velocity_key, rmw::TWIST_STAMPED.name)?;
        let status_encoding = match status_format(cfg) {
            status::StatusFormat::Json => Encoding::APPLICATION_JSON,
            status::StatusFormat::RosString => {
                Encoding::APPLICATION_CDR.with_schema(rmw::STRING.name)
            }
        };
        let status = session
            .declare_publisher(status_key.clone())
            .congestion_control(CongestionControl::Drop)
            .priority(Priority::InteractiveHigh)
            .express(true)
            .encoding(status_encoding)
            .wait()
            .map_err(declare_err(&status_key))?;
        let key = request_key.clone();
        let requests = session
            .declare_subscriber(request_key.clone())
            .callback(move |s: Sample| on_request(&s, &key, style, &tx, &counters, &wake))
            .wait()
            .map_err(declare_err(&request_key))?;
        let rmw = match &graph {
            None => None,
            Some(g) => {
                // The node first: a graph that sees an entity looks for its node.
                let mut tokens = Vec::new();
                for t in [
                    g.node.token(),
                    g.imu.token.clone(),
                    g.velocity.token.clone(),
                    g.status.token.clone(),
                    g.requests.token.clone(),
                ] {
                    let token = session
                        .liveliness()
                        .declare_token(t.clone())
                        .wait()
                        .map_err(declare_err(&t))?;
                    tokens.push(token);
                }
                tracing::info!(
                    node = %g.node.token(),
                    imu = %g.imu.key,
                    requests = %g.requests.key,
                    "UAV link: rmw_zenoh node declared"
                );
                Some(RmwOutputs {
                    gids: [g.imu.gid, g.velocity.gid, g.status.gid],
                    tokens,
                })
            }
        };
        Ok(Outputs {
            session,
            imu,
            velocity,
            status,
            _requests: requests,
            rmw,
        })
    }

    /// Undeclares and closes, waiting at most `bound` (closing can hang on a stuck peer).
    fn close(self, bound: Duration) {
        let (tx, rx) = mpsc::channel();
        let spawned = std::thread::Builder::new()
            .name("himha-link-close".into())
            .spawn(move || {
                let Outputs {
                    session,
                    imu,
                    velocity,
                    status,
                    _requests,
                    rmw,
                } = self;
                // Tokens first: the graph forgets the node before its topics go quiet.
                drop(rmw.map(|r| r.tokens));
                drop((imu, velocity, status, _requests));
                if let Err(e) = session.close().wait() {
                    tracing::debug!("zenoh close: {e}");
                }
                let _ = tx.send(());
            });
        if spawned.is_ok() && rx.recv_timeout(bound).is_err() {
            tracing::warn!(
                "zenoh session still closing after {} ms; left to finish on its own",
                bound.as_millis()
            );
        }
    }
}

/// On zenoh's receive thread: check, count, hand over. Never blocks.
fn on_request(
    s: &Sample,
    key: &str,
    style: rmw::KeyStyle,
    tx: &SyncSender<UavRequest>,
    c: &Counters,
    wake: &Wake,
) {
    Counters::add(&c.received);
    if style == rmw::KeyStyle::RmwZenoh {
        let bytes = s.attachment().map(|a| a.to_bytes());
        if let Err(r) = rmw::Attachment::parse(bytes.as_deref()) {
            let n = match r {
                rmw::AttachmentReject::OldFormat => Counters::add(&c.old_attachment),
                _ => Counters::add(&c.attachment),
            };
            if worth_logging(n) {
                tracing::warn!(key, count = n, "docking request dropped: {r}");
            }
            return;
        }
    }
    if s.kind() == SampleKind::Delete {
        let n = Counters::add(&c.malformed);
        if worth_logging(n) {
            tracing::warn!(
                key,
                count = n,
                "docking request dropped: a delete, not a Bool"
            );
        }
        return;
    }
    // Check the size before copying anything.
    let len = s.payload().len();
    let verdict = if len > cdr::MAX_REQUEST_BYTES {
        Err(cdr::RequestReject::Oversized(len))
    } else {
        cdr::decode_bool_request(&s.payload().to_bytes())
    };
    match verdict {
        Ok(on) => {
            Counters::add(if on { &c.on } else { &c.off });
            match tx.try_send(UavRequest {
                on,
                at: Instant::now(),
            }) {
                Ok(()) => wake.signal(),
                Err(TrySendError::Disconnected(_)) => {}
                Err(TrySendError::Full(_)) => {
                    let n = Counters::add(&c.queue_full);
                    if worth_logging(n) {
                        tracing::warn!(key, count = n, "docking request dropped: queue full");
                    }
                }
            }
        }
        Err(r) => {
            let n = match r {
                cdr::RequestReject::Oversized(_) => Counters::add(&c.oversized),
                cdr::RequestReject::Malformed(_) => Counters::add(&c.malformed),
            };
            if worth_logging(n) {
                tracing::warn!(key, count = n, "docking request dropped: {r}");
            }
        }
    }
}

/// Requests waiting between zenoh and the link thread.
const REQUEST_QUEUE: usize = 256;

/// Starts the link on its own thread; it ends when `stop` is set. In peer mode the session is
/// opened here, so a bad endpoint or a busy port is an error now; in client mode a router that
/// is not up yet is retried in the background.
pub fn spawn(
    cfg: &LinkConfig,
    instance: &str,
    stop: Arc<AtomicBool>,
) -> Result<JoinHandle<LinkReport>, LinkError> {
    for key in [
        &cfg.request_key,
        &cfg.imu_key,
        &cfg.velocity_key,
        &cfg.status_key,
    ] {
        zenoh::key_expr::KeyExpr::try_from(key.as_str())
            .map_err(|e| LinkError::Config(format!("key {key:?}: {e}")))?;
    }
    let zcfg = zconf::build(&zconf::ZenohSettings {
        mode: &cfg.mode,
        listen: &cfg.listen,
        connect: &cfg.connect,
        multicast_scouting: cfg.multicast_scouting,
        // rmw_zenoh's peers meet through the router's gossip; a router does not relay between
        // two peers of its own.
        gossip: rmw::KeyStyle::from_config(&cfg.key_style) == rmw::KeyStyle::RmwZenoh,
        file: cfg.zenoh_config.as_deref(),
    })?;
    let counters = Arc::new(Counters::default());
    let wake = Arc::new(Wake::new().map_err(|e| LinkError::Thread(format!("eventfd: {e}")))?);
    let (tx, rx) = mpsc::sync_channel(REQUEST_QUEUE);
    let mut opener = None;
    let outputs = match zenoh::open(zcfg.clone()).wait() {
        Ok(session) => Some(Outputs::declare(
            session,
            cfg,
            tx.clone(),
            Arc::clone(&counters),
            Arc::clone(&wake),
        )?),
        Err(e) if cfg.mode == "client" => {
            tracing::warn!("zenoh router not reachable yet ({e}); retrying in the background");
            opener = Some(worker::open_in_background(
                zcfg,
                cfg.clone(),
                tx.clone(),
                Arc::clone(&counters),
                Arc::clone(&wake),
                Arc::clone(&stop),
            )?);
            None
        }
        Err(e) => return Err(LinkError::Open(e.to_string())),
    };
    drop(tx);
    if outputs.is_some() {
        tracing::info!(
            mode = %cfg.mode,
            listen = ?cfg.listen,
            connect = ?cfg.connect,
            requests = %cfg.request_key,
            key_style = %cfg.key_style,
            "UAV link up"
        );
    }
    let w = worker::Worker::new(cfg, instance, stop, counters, (rx, wake), outputs, opener);
    std::thread::Builder::new()
        .name("himha-link".into())
        .spawn(move || w.run())
        .map_err(|e| LinkError::Thread(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn attachment_round_trip() {
        let a = attachment(0x0102, 0x0A0B);
        assert_eq!(&a[..2], &[0x02, 0x01]);
        assert_eq!(&a[8..10], &[0x0B, 0x0A]);
        assert_eq!(parse_attachment(&a), Some((0x0102, 0x0A0B)));
        assert_eq!(parse_attachment(&a[..15]), None);
    }

    #[test]
    fn report_lists_every_count() {
        let r = LinkReport {
            requests_received: 9,
            rejected_malformed: 2,
            rejected_oversized: 1,
            refused: 1,
            published: vec![("quadruped/imu".into(), 50)],
            ipc_connects: 3,
            ..LinkReport::default()
        };
        let text = r.to_string();
        for s in [
            "9 received",
            "2 malformed",
            "1 oversized",
            "1 refused",
            "quadruped/imu 50",
            "2 reconnects",
        ] {
            assert!(text.contains(s), "{s:?} in {text}");
        }
        assert_eq!(r.rejected(), 4);
        assert_eq!(r.published_on("quadruped/imu"), 50);
    }
}
