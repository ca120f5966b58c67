//! The link thread: reads states from the IPC, forwards docking requests to the service,
//! publishes to the UAV at the configured rate. It sleeps until something is due: a request
//! (the zenoh callback's eventfd), a new arrival while a publication waits for one (the
//! service's `state_ready` event), or its next timer.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender};
use std::time::{Duration, Instant};

use iceoryx2::prelude::{Node, ipc};
use zenoh::Wait;

use crate::clock::monotonic_ns;
use crate::config::LinkConfig;
use crate::control::Mode;
use crate::ipc::service::{
    self as ipcsvc, ArrivalSubscriber, CommandClient, EventListener, PendingReply, StateSubscriber,
};
use crate::ipc::types::{CommandMsg, LocoState, SOURCE_UAV_LINK, StateArrival, kind};
use crate::ipc::wake::{self, Wake};
use crate::link::calm::{CalmParams, CalmWindow, roll_pitch};
use crate::link::cdr::{Imu, Stamp, TwistStamped};
use crate::link::rmw;
use crate::link::status::{DockingStatus, StatusFormat};
use crate::link::{
    Counters, LinkError, LinkReport, Outputs, UavRequest, attachment, status_format, utc_now_ns,
    worth_logging,
};

/// The status's refusal while the operator holds the robot.
const HELD_BY_OPERATOR: &str = "held by the operator: docking requests are refused until the \
     operator's next walk or dock on";
/// How often a missing IPC service is looked for.
const IPC_RETRY: Duration = Duration::from_millis(200);
/// No new state for this long: the service is gone (for the status and the counts).
const IPC_SILENCE: Duration = Duration::from_millis(500);
/// No new state for this long: drop the ports and open them again.
const IPC_REOPEN: Duration = Duration::from_secs(1);
/// States buffered in the subscriber between two wake-ups (0.5 s at 500 Hz).
const STATE_BUFFER: usize = 256;
/// Arrivals buffered: only the newest counts.
const ARRIVAL_BUFFER: usize = 8;
/// The service takes 4 active requests per client; one is kept free.
const MAX_IN_FLIGHT: usize = 3;
/// Requests waiting for the service at most (alternating on/off while it is away).
const MAX_QUEUED: usize = 64;
const REPLY_TIMEOUT: Duration = Duration::from_secs(1);
const OFF_REPEAT: Duration = Duration::from_millis(100);
const OFF_GIVE_UP: Duration = Duration::from_secs(5);
/// The longest sleep of the thread when nothing is due (IPC retries, silence, request repeats).
const IDLE_MAX: Duration = Duration::from_millis(50);
const CLOSE_BOUND: Duration = Duration::from_secs(2);
/// Typical encoded sizes (a buffer per message: zenoh keeps the bytes it is given).
const IMU_BYTES: usize = 384;
const STATUS_BYTES: usize = 512;

/// Everything the thread starts with (Send; the iceoryx2 ports are made on the thread).
pub(super) struct Worker {
    cfg: LinkConfig,
    instance: String,
    stop: Arc<AtomicBool>,
    counters: Arc<Counters>,
    requests: Receiver<UavRequest>,
    /// Signalled by the zenoh callback after each request it queued.
    request_wake: Arc<Wake>,
    outputs: Option<Outputs>,
    opener: Option<Receiver<Outputs>>,
}

/// Client mode: keeps trying to reach the router until it answers or the link stops.
pub(super) fn open_in_background(
    zcfg: zenoh::Config,
    cfg: LinkConfig,
    tx: SyncSender<UavRequest>,
    counters: Arc<Counters>,
    request_wake: Arc<Wake>,
    stop: Arc<AtomicBool>,
) -> Result<Receiver<Outputs>, LinkError> {
    let (out_tx, out_rx) = mpsc::channel();
    std::thread::Builder::new()
        .name("himha-link-open".into())
        .spawn(move || {
            let mut attempts = 1u64;
            while !stop.load(Ordering::Relaxed) {
                for _ in 0..20 {
                    if stop.load(Ordering::Relaxed) {
                        return;
                    }
                    std::thread::sleep(Duration::from_millis(50));
                }
                attempts += 1;
                match zenoh::open(zcfg.clone()).wait() {
                    Ok(session) => {
                        match Outputs::declare(session, &cfg, tx, counters, request_wake) {
                            Ok(o) => {
                                tracing::info!(attempts, "UAV link up (zenoh router reached)");
                                let _ = out_tx.send(o);
                            }
                            Err(e) => tracing::error!("UAV link: {e}"),
                        }
                        return;
                    }
                    Err(e) if worth_logging(attempts) => {
                        tracing::warn!(attempts, "zenoh router not reachable: {e}");
                    }
                    Err(_) => {}
                }
            }
        })
        .map_err(|e| LinkError::Thread(e.to_string()))?;
    Ok(out_rx)
}

impl Worker {
    pub(super) fn new(
        cfg: &LinkConfig,
        instance: &str,
        stop: Arc<AtomicBool>,
        counters: Arc<Counters>,
        (requests, request_wake): (Receiver<UavRequest>, Arc<Wake>),
        outputs: Option<Outputs>,
        opener: Option<Receiver<Outputs>>,
    ) -> Worker {
        Worker {
            cfg: cfg.clone(),
            instance: instance.to_owned(),
            stop,
            counters,
            requests,
            request_wake,
            outputs,
            opener,
        }
    }

    pub(super) fn run(self) -> LinkReport {
        let Worker {
            cfg,
            instance,
            stop,
            counters,
            requests,
            request_wake,
            outputs,
            opener,
        } = self;
        let mut l = Link {
            period: Duration::from_secs_f64(1.0 / cfg.publish_rate_hz as f64),
            idle_status_period: (cfg.status_idle_rate_hz > 0.0)
                .then(|| Duration::from_secs_f64(1.0 / cfg.status_idle_rate_hz as f64)),
            format: status_format(&cfg),
            calm: CalmWindow::new(CalmParams::from_link(&cfg, 0.1)),
            ipc: Ipc::new(&instance),
            fwd: Forwarder::new(cfg.lease_s),
            report: LinkReport::default(),
            counters,
            outputs,
            opener,
            seq: [0; 3],
            published: [0; 3],
            last_imu_utc_ns: 0,
            last_status_shape: None,
            cfg,
        };
        let mut next_pub = Instant::now();
        let mut next_status = Instant::now();
        // While a publication waits: for an arrival newer than this stamp, until this instant.
        let mut due: Option<(u64, Instant)> = None;
        while !stop.load(Ordering::Relaxed) {
            let now = Instant::now();
            l.poll_opener();
            l.ipc.maintain(now, &mut l.fwd, &mut l.report);
            // Cleared before reading: a notification from now on is for data not read yet.
            request_wake.clear();
            if let Some(listener) = &l.ipc.ready {
                ipcsvc::clear_listener(listener);
            }
            l.ipc.drain(&mut l.calm, &mut l.report);
            while let Ok(r) = requests.try_recv() {
                // Each request goes out at once; only a backlog is merged.
                l.fwd.accept(r, &mut l.report);
                l.fwd
                    .pump(now, l.ipc.client.as_ref(), l.ipc.current(), &mut l.report);
            }
            l.fwd
                .pump(now, l.ipc.client.as_ref(), l.ipc.current(), &mut l.report);

            let streaming = l.cfg.publish_always || l.ipc.current().is_some_and(|s| s.docking != 0);
            if now >= next_pub {
                // Publish the next frame to arrive, not the one already waiting: the UAV
                // gets the freshest data (a fresh frame comes every loop period).
                // At high rates the wait is cut short (half a period) to keep the rate.
                let newest = l.ipc.arrival().map_or(0, |a| a.arrival_utc_ns);
                due = streaming.then_some((newest, now + l.period / 2));
                next_pub += l.period;
                if next_pub < now {
                    // Missed slots are skipped, not caught up.
                    next_pub = now + l.period;
                }
            }
            if !streaming {
                due = None;
            }
            let mut status_now = l.status_changed();
            if let Some((after, give_up)) = due
                && let Some(a) = l.ipc.arrival().copied()
                && a.arrival_utc_ns > l.last_imu_utc_ns
                && (a.arrival_utc_ns > after || now >= give_up)
            {
                l.publish_imu(&a);
                due = None;
                status_now = true;
            }
            if status_now || now >= next_status {
                l.publish_status();
                let period = if streaming {
                    // While streaming the status rides with the IMU; this is the fallback.
                    Some(l.period * 2)
                } else {
                    l.idle_status_period
                };
                next_status = now + period.unwrap_or(Duration::from_secs(3600));
            }

            let mut until = next_pub.min(next_status);
            // The service's notifications matter only while a publication waits for a state.
            let mut fds = [request_wake.fd(), -1];
            if let Some((_, give_up)) = due {
                // Past the give-up, any new arrival goes out as soon as it comes.
                if give_up > now {
                    until = until.min(give_up);
                }
                if let Some(listener) = &l.ipc.ready {
                    fds[1] = ipcsvc::listener_fd(listener);
                }
            }
            let wait = until.saturating_duration_since(now).min(IDLE_MAX);
            let n = if fds[1] < 0 { 1 } else { 2 };
            if let Err(e) = wake::wait_readable(&fds[..n], wait) {
                tracing::warn!("UAV link: wait: {e}");
                std::thread::sleep(wait);
            }
        }
        // Last words: what the UAV should see when the link goes away.
        l.ipc.drain(&mut l.calm, &mut l.report);
        l.publish_status();
        l.finish()
    }
}

/// The thread's state.
struct Link {
    cfg: LinkConfig,
    period: Duration,
    idle_status_period: Option<Duration>,
    format: StatusFormat,
    calm: CalmWindow,
    ipc: Ipc,
    fwd: Forwarder,
    report: LinkReport,
    counters: Arc<Counters>,
    outputs: Option<Outputs>,
    opener: Option<Receiver<Outputs>>,
    /// imu, velocity, status.
    seq: [u64; 3],
    published: [u64; 3],
    last_imu_utc_ns: u64,
    /// (service, mode, lease_valid) of the last status, to send changes at once.
    last_status_shape: Option<(bool, u8, u8)>,
}

impl Link {
    fn poll_opener(&mut self) {
        if let Some(rx) = &self.opener
            && let Ok(o) = rx.try_recv()
        {
            self.outputs = Some(o);
            self.opener = None;
        }
    }

    fn status_shape(&self) -> (bool, u8, u8) {
        match self.ipc.current() {
            Some(s) if self.ipc.alive => (true, s.mode, s.lease_valid),
            _ => (false, 255, 0),
        }
    }

    fn status_changed(&self) -> bool {
        self.last_status_shape
            .is_some_and(|last| last != self.status_shape())
    }

    fn put(&mut self, which: usize, bytes: Vec<u8>) {
        let Some(o) = &self.outputs else {
            return;
        };
        let p = match which {
            0 => &o.imu,
            1 => &o.velocity,
            _ => &o.status,
        };
        let seq = self.seq[which];
        self.seq[which] += 1;
        let now = utc_now_ns();
        let mut a = [0u8; rmw::ATTACHMENT_BYTES];
        let n = match &o.rmw {
            None => {
                a[..16].copy_from_slice(&attachment(seq, now));
                16
            }
            // rmw_zenoh counts from 1.
            Some(r) => {
                a = rmw::Attachment {
                    sequence_number: seq as i64 + 1,
                    source_timestamp_ns: now as i64,
                    gid: r.gids[which],
                }
                .encode();
                rmw::ATTACHMENT_BYTES
            }
        };
        match p.put(bytes).attachment(&a[..n]).wait() {
            Ok(()) => self.published[which] += 1,
            Err(e) => {
                self.report.publish_errors += 1;
                if worth_logging(self.report.publish_errors) {
                    tracing::warn!("UAV link: publish failed: {e}");
                }
            }
        }
    }

    /// The IMU and velocity messages of one arrival, stamped with its kernel receive time.
    fn publish_imu(&mut self, s: &StateArrival) {
        self.last_imu_utc_ns = s.arrival_utc_ns;
        let stamp = Stamp::from_utc_ns(s.arrival_utc_ns);
        let [w, x, y, z] = s.quaternion_wxyz.map(f64::from);
        let gyro = s.gyroscope_radps.map(f64::from);
        let imu = Imu {
            stamp,
            frame_id: self.cfg.frame_id.clone(),
            orientation_xyzw: [x, y, z, w],
            // All zeros: unknown covariance (REP 145).
            orientation_covariance: [0.0; 9],
            angular_velocity_radps: gyro,
            angular_velocity_covariance: [0.0; 9],
            linear_acceleration_mps2: s.accelerometer_mps2.map(f64::from),
            linear_acceleration_covariance: [0.0; 9],
        };
        self.put(0, imu.encode_into(Vec::with_capacity(IMU_BYTES)));
        let twist = TwistStamped {
            stamp,
            frame_id: self.cfg.frame_id.clone(),
            linear_mps: s.est_vel_mps.map(f64::from),
            angular_radps: gyro,
        };
        self.put(1, twist.encode_into(Vec::with_capacity(IMU_BYTES)));
    }

    fn publish_status(&mut self) {
        self.last_status_shape = Some(self.status_shape());
        let alive = self.ipc.alive;
        let s = self.ipc.current().filter(|_| alive);
        let docking = s.is_some_and(|s| s.docking != 0);
        let lease_valid = s.is_some_and(|s| s.lease_valid != 0);
        let calm = self.calm.calm();
        let c = &self.counters;
        let received = Counters::get(&c.received);
        let bad_attachment = Counters::get(&c.attachment);
        let old_attachment = Counters::get(&c.old_attachment);
        let rejected = Counters::get(&c.malformed)
            + Counters::get(&c.oversized)
            + Counters::get(&c.queue_full)
            + bad_attachment
            + old_attachment
            + self.report.refused;
        let p = self.calm.params();
        let held = s.is_some_and(|s| s.uav_held != 0);
        let st = DockingStatus {
            seq: self.seq[2],
            stamp_ns: s.map_or(0, |s| s.state_utc_ns),
            sent_ns: utc_now_ns(),
            service: s.is_some(),
            mode: s
                .map_or("unknown", |s| {
                    Mode::from_u8(s.mode).map_or("unknown", |m| m.name())
                })
                .to_owned(),
            docking,
            lease_valid,
            lease_expired: s.is_some_and(|s| s.lease_expired != 0),
            calm_metric: self.calm.metric(),
            calm_bound: p.bound,
            calm_window_s: p.window_s,
            calm_covered_s: self.calm.covered_s(),
            calm,
            ready: docking && lease_valid && calm,
            est_vel_mps: s.map_or([0.0; 3], |s| s.est_vel_mps),
            requests_received: received,
            requests_rejected: rejected,
            held_by_operator: held,
            refusal: held.then(|| HELD_BY_OPERATOR.to_owned()),
            requests_bad_attachment: bad_attachment,
            requests_old_attachment: old_attachment,
        };
        self.put(2, st.encode(self.format, Vec::with_capacity(STATUS_BYTES)));
    }

    fn finish(mut self) -> LinkReport {
        self.fwd.abandon(&mut self.report);
        let c = &self.counters;
        let mut r = self.report;
        r.requests_received = Counters::get(&c.received);
        r.requests_on = Counters::get(&c.on);
        r.requests_off = Counters::get(&c.off);
        r.rejected_malformed = Counters::get(&c.malformed);
        r.rejected_oversized = Counters::get(&c.oversized);
        r.rejected_queue_full = Counters::get(&c.queue_full);
        r.rejected_attachment = Counters::get(&c.attachment);
        r.rejected_old_attachment = Counters::get(&c.old_attachment);
        r.published = vec![
            (self.cfg.imu_key.clone(), self.published[0]),
            (self.cfg.velocity_key.clone(), self.published[1]),
            (self.cfg.status_key.clone(), self.published[2]),
        ];
        drop(self.ipc);
        if let Some(o) = self.outputs.take() {
            o.close(CLOSE_BOUND);
        }
        r
    }
}

/// The IPC side: found when it appears, dropped and found again when it goes quiet.
struct Ipc {
    instance: String,
    node: Option<Node<ipc::Service>>,
    sub: Option<StateSubscriber>,
    arrivals: Option<ArrivalSubscriber>,
    /// `state_ready`: readable when the service has published.
    ready: Option<EventListener>,
    client: Option<CommandClient>,
    next_try: Instant,
    opened_at: Instant,
    latest: Option<Box<LocoState>>,
    /// The newest arrival read.
    arrival: Option<StateArrival>,
    last_key: (u64, u64),
    last_new: Option<Instant>,
    alive: bool,
    logged_wait: bool,
}

impl Ipc {
    fn new(instance: &str) -> Ipc {
        let now = Instant::now();
        Ipc {
            instance: instance.to_owned(),
            node: None,
            sub: None,
            arrivals: None,
            ready: None,
            client: None,
            next_try: now,
            opened_at: now,
            latest: None,
            arrival: None,
            last_key: (u64::MAX, u64::MAX),
            last_new: None,
            alive: false,
            logged_wait: false,
        }
    }

    /// The newest state while the service is seen.
    fn current(&self) -> Option<&LocoState> {
        self.latest.as_deref().filter(|_| self.alive)
    }

    /// The newest arrival while the service is seen.
    fn arrival(&self) -> Option<&StateArrival> {
        self.arrival.as_ref().filter(|_| self.alive)
    }

    fn maintain(&mut self, now: Instant, fwd: &mut Forwarder, report: &mut LinkReport) {
        if self.alive && self.last_new.is_some_and(|t| now - t > IPC_SILENCE) {
            self.alive = false;
            report.ipc_losses += 1;
            tracing::warn!(instance = %self.instance, "UAV link: the service went quiet");
        }
        let since = self
            .last_new
            .map_or(self.opened_at, |t| t.max(self.opened_at));
        if (self.sub.is_some() || self.client.is_some()) && now - since > IPC_REOPEN {
            // Whatever the service left behind, start again from nothing.
            fwd.abandon(report);
            self.sub = None;
            self.arrivals = None;
            self.ready = None;
            self.client = None;
            self.next_try = now;
        }
        if (self.sub.is_some() && self.client.is_some()) || now < self.next_try {
            return;
        }
        self.next_try = now + IPC_RETRY;
        if self.node.is_none() {
            match ipcsvc::node(&self.instance, "himha_link") {
                Ok(n) => self.node = Some(n),
                Err(e) => {
                    tracing::debug!("UAV link: IPC node: {e}");
                    return;
                }
            }
        }
        let node = self.node.as_ref().expect("just made");
        if self.sub.is_none() {
            let ports =
                ipcsvc::state_subscriber(node, &self.instance, STATE_BUFFER).and_then(|s| {
                    let a = ipcsvc::arrival_subscriber(node, &self.instance, ARRIVAL_BUFFER)?;
                    Ok((
                        s,
                        a,
                        ipcsvc::ready_listener(node, &self.instance, ipcsvc::STATE_READY)?,
                    ))
                });
            match ports {
                Ok((s, a, r)) => {
                    self.sub = Some(s);
                    self.arrivals = Some(a);
                    self.ready = Some(r);
                    self.opened_at = now;
                }
                Err(e) => {
                    if !self.logged_wait {
                        self.logged_wait = true;
                        tracing::info!("UAV link: waiting for the service ({e})");
                    }
                }
            }
        }
        if self.client.is_none() {
            match ipcsvc::command_client(node, &self.instance) {
                Ok(c) => self.client = Some(c),
                Err(e) => tracing::debug!("UAV link: command client: {e}"),
            }
        }
    }

    /// Reads every new state (the calm window sees all of them) and the newest arrival.
    fn drain(&mut self, calm: &mut CalmWindow, report: &mut LinkReport) {
        if let Some(sub) = &self.arrivals {
            loop {
                match sub.receive() {
                    Ok(Some(sample)) => {
                        let a = *sample.payload();
                        // The history sample repeats one already read.
                        if self
                            .arrival
                            .is_none_or(|b| a.arrival_utc_ns > b.arrival_utc_ns)
                        {
                            self.arrival = Some(a);
                        }
                    }
                    Ok(None) => break,
                    Err(e) => {
                        tracing::warn!("UAV link: arrival receive: {e}");
                        self.arrivals = None;
                        break;
                    }
                }
            }
        }
        let Some(sub) = &self.sub else {
            return;
        };
        loop {
            let s = match sub.receive() {
                Ok(Some(sample)) => *sample.payload(),
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!("UAV link: state receive: {e}");
                    self.sub = None;
                    break;
                }
            };
            // The history sample of a service that is gone repeats the last one seen.
            let key = (s.tick, s.time_ns);
            if key == self.last_key {
                continue;
            }
            self.last_key = key;
            report.states_received += 1;
            self.last_new = Some(Instant::now());
            if !self.alive {
                self.alive = true;
                report.ipc_connects += 1;
                self.logged_wait = false;
                if report.ipc_connects > 1 {
                    tracing::info!(instance = %self.instance, "UAV link: service back");
                } else {
                    tracing::info!(instance = %self.instance, "UAV link: service found");
                }
            }
            let q = s.quaternion_wxyz.map(f64::from);
            let (roll, pitch) = roll_pitch(q);
            calm.push(s.time_ns, s.gyroscope_radps.map(f64::from), roll, pitch);
            match &mut self.latest {
                Some(b) => **b = s,
                None => self.latest = Some(Box::new(s)),
            }
        }
    }
}

struct Queued {
    kind: u32,
    received: Instant,
    repeat: bool,
    next_attempt: Instant,
}

struct InFlight {
    pending: PendingReply,
    sent: Instant,
}

/// Requests from the UAV to the service: each one at once, in order, without waiting.
struct Forwarder {
    lease_s: f32,
    queue: VecDeque<Queued>,
    in_flight: Vec<InFlight>,
    /// An "off" not yet seen in the state.
    off_since: Option<Instant>,
    last_off_sent: Option<Instant>,
}

impl Forwarder {
    fn new(lease_s: f32) -> Forwarder {
        Forwarder {
            lease_s,
            queue: VecDeque::new(),
            in_flight: Vec::new(),
            off_since: None,
            last_off_sent: None,
        }
    }

    fn accept(&mut self, r: UavRequest, report: &mut LinkReport) {
        if r.on {
            self.off_since = None;
            self.push(kind::DOCK_ON, r.at, false, report);
        } else {
            self.off_since.get_or_insert(r.at);
            self.push(kind::DOCK_OFF, r.at, false, report);
        }
    }

    fn push(&mut self, k: u32, at: Instant, repeat: bool, report: &mut LinkReport) {
        if let Some(last) = self.queue.back_mut()
            && last.kind == k
        {
            // Same request twice in a row: the newer one stands for both.
            last.received = at;
            report.coalesced += 1;
            return;
        }
        if self.queue.len() >= MAX_QUEUED {
            // Only the newest requests matter; an old backlog is not worth keeping.
            self.queue.pop_front();
            report.undelivered += 1;
        }
        self.queue.push_back(Queued {
            kind: k,
            received: at,
            repeat,
            next_attempt: at,
        });
    }

    /// Drops what is in flight (the ports are going away).
    fn abandon(&mut self, report: &mut LinkReport) {
        report.undelivered += self.in_flight.len() as u64;
        self.in_flight.clear();
    }

    fn pump(
        &mut self,
        now: Instant,
        client: Option<&CommandClient>,
        state: Option<&LocoState>,
        report: &mut LinkReport,
    ) {
        self.in_flight.retain(|f| match f.pending.receive() {
            Ok(Some(reply)) => {
                if reply.accepted != 0 {
                    report.accepted += 1;
                } else {
                    report.refused += 1;
                    if worth_logging(report.refused) {
                        tracing::warn!("UAV docking request refused: {}", reply.text());
                    }
                }
                false
            }
            Ok(None) if now - f.sent > REPLY_TIMEOUT => {
                report.undelivered += 1;
                false
            }
            Ok(None) => true,
            Err(e) => {
                tracing::debug!("UAV link: reply: {e}");
                report.undelivered += 1;
                false
            }
        });

        // A lease request older than the lease is worth nothing; an old "off" is given up.
        let lease = Duration::from_secs_f32(self.lease_s);
        let before = self.queue.len();
        self.queue.retain(|q| {
            let max_age = if q.kind == kind::DOCK_ON {
                lease
            } else {
                OFF_GIVE_UP
            };
            now - q.received < max_age
        });
        let expired = (before - self.queue.len()) as u64;
        if expired > 0 {
            report.undelivered += expired;
            if worth_logging(report.undelivered) {
                tracing::warn!(expired, "UAV docking requests not delivered: no service");
            }
        }

        if let Some(client) = client {
            while self.in_flight.len() < MAX_IN_FLIGHT {
                let Some(q) = self.queue.front_mut() else {
                    break;
                };
                if q.next_attempt > now {
                    break;
                }
                let msg = CommandMsg {
                    kind: q.kind,
                    source: SOURCE_UAV_LINK,
                    args: [
                        if q.kind == kind::DOCK_ON {
                            self.lease_s
                        } else {
                            0.0
                        },
                        0.0,
                        0.0,
                        0.0,
                    ],
                };
                // The service compares when the UAV asked with when the operator last spoke.
                let age_ns = Instant::now()
                    .saturating_duration_since(q.received)
                    .as_nanos();
                let origin_ns = monotonic_ns().saturating_sub(age_ns as u64);
                match client.send_stamped(msg, origin_ns) {
                    Ok(p) if p.number_of_server_connections() == 0 => {
                        // Nobody serves the requests (yet): keep it and try again soon.
                        q.next_attempt = now + Duration::from_millis(50);
                        break;
                    }
                    Ok(p) => {
                        report.forwarded += 1;
                        if q.repeat {
                            report.off_repeats += 1;
                        }
                        if q.kind == kind::DOCK_OFF {
                            self.last_off_sent = Some(now);
                        }
                        self.in_flight.push(InFlight {
                            pending: p,
                            sent: now,
                        });
                        self.queue.pop_front();
                    }
                    Err(e) => {
                        tracing::debug!("UAV link: send request: {e}");
                        q.next_attempt = now + Duration::from_millis(10);
                        break;
                    }
                }
            }
        }

        // "Off" is repeated until the state shows it: a UAV that leaves must not leave the
        // robot docked.
        if let Some(since) = self.off_since {
            match state {
                Some(s) if s.docking == 0 => self.off_since = None,
                _ if now - since > OFF_GIVE_UP => {
                    tracing::warn!("UAV link: docking still on {OFF_GIVE_UP:?} after \"off\"");
                    self.off_since = None;
                }
                Some(_) => {
                    let waiting = self.queue.iter().any(|q| q.kind == kind::DOCK_OFF);
                    let recent = self.last_off_sent.is_some_and(|t| now - t < OFF_REPEAT);
                    if !waiting && !recent {
                        self.push(kind::DOCK_OFF, now, true, report);
                    }
                }
                None => {}
            }
        }
    }
}
