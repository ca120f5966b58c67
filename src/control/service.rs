//! The service: the real-time loop thread plus the IPC thread that carries its snapshots,
//! arrivals and requests to iceoryx2 and turns what it sees into log lines. The loop never waits
//! for it; the IPC thread sleeps until the loop's eventfd or a client's `command_ready` event
//! wakes it (about once per loop period).

use std::io;
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::Duration;

use iceoryx2::port::update_connections::UpdateConnections;

use crate::config::{Config, LoopConfig};
use crate::control::controller::{Controller, Envelope, Mode, Reply, Request, Source};
use crate::control::rt::{LoopCounters, RtLoop};
use crate::control::stats::{Histogram, Percentiles};
use crate::control::supervisor::TripCause;
use crate::control::timing::{
    MeasureCost, TickStats, TickTiming, TimingMsg, TimingPublisher, TimingSummary, measure_cost,
    timing_publisher,
};
use crate::ipc::ring;
use crate::ipc::service::{self as ipcsvc, IpcError, PendingCommand};
use crate::ipc::types::{
    CommandMsg, LocoState, ReplyMsg, RequestStamp, SOURCE_UAV_LINK, StateArrival, kind,
};
use crate::ipc::wake::{self, Wake};
use crate::policy::contract::PolicyContract;
use crate::policy::{OnnxPolicy, PolicyLoadError};
use crate::robot::udp::RobotLink;

/// What a service run is asked to do.
#[derive(Debug, Clone)]
pub struct ServiceOptions {
    pub instance: String,
    /// End after this long (None = until a signal or `stop`).
    pub duration: Option<Duration>,
    pub stop: Arc<AtomicBool>,
}

/// Why the service could not start.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error(transparent)]
    Policy(#[from] PolicyLoadError),
    #[error("robot link: cannot bind {bind} / connect {robot}: {source}")]
    Link {
        bind: SocketAddr,
        robot: SocketAddr,
        source: io::Error,
    },
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error("real-time settings refused and loop.realtime_required = true: {0}")]
    Realtime(String),
    #[error("a service thread failed: {0}")]
    Thread(String),
    #[error("eventfd for the IPC thread: {0}")]
    Wake(io::Error),
}

/// What a finished run saw.
#[derive(Debug, Clone)]
pub struct RunSummary {
    pub counters: LoopCounters,
    pub nominal_period_us: f64,
    pub compute: Percentiles,
    pub period: Percentiles,
    /// |period − nominal|.
    pub jitter: Percentiles,
    /// The histograms behind `compute` and `jitter` (to pool several runs).
    pub compute_histogram: Histogram,
    pub jitter_histogram: Histogram,
    /// Where each tick's time went: phases, wall and CPU time, policy ticks apart; wake-up
    /// lateness.
    pub timing: TimingSummary,
    /// What the timing itself costs a tick.
    pub measure_cost: MeasureCost,
    pub last: LocoState,
    pub events: Vec<String>,
    /// Every mode entered, with the loop time it was entered at (s).
    pub modes: Vec<(f64, Mode)>,
    pub trips: Vec<TripRecord>,
    pub requests: u64,
    /// Times the IPC thread woke up (about one per tick; it never polls).
    pub ipc_wakeups: u64,
    pub contract: PolicyContract,
    pub realtime_notes: Vec<String>,
}

/// A safety trip as the run summary reports it.
#[derive(Debug, Clone, PartialEq)]
pub struct TripRecord {
    /// Loop time, s.
    pub time_s: f64,
    pub cause: &'static str,
    pub joint: Option<&'static str>,
    pub value: f32,
}

/// Applies SCHED_FIFO, CPU affinity and mlockall to the calling thread, and the CPUs' idle
/// latency limit to the machine, as configured.
/// Returns what was refused (each refusal is also logged loudly by the caller).
pub fn apply_realtime(cfg: &LoopConfig) -> Vec<String> {
    let mut refused = Vec::new();
    if cfg.mlockall {
        // SAFETY: plain syscall.
        if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
            refused.push(format!("mlockall: {}", io::Error::last_os_error()));
        }
    }
    if !cfg.cpu_affinity.is_empty() {
        // SAFETY: cpu_set_t is plain data; CPU_SET indexes within its size.
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            for &cpu in &cfg.cpu_affinity {
                libc::CPU_SET(cpu, &mut set);
            }
            if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
                refused.push(format!(
                    "CPU affinity {:?}: {}",
                    cfg.cpu_affinity,
                    io::Error::last_os_error()
                ));
            }
        }
    }
    if cfg.cpu_dma_latency_us >= 0 {
        // The kernel holds the request while the file stays open: for the whole process.
        static DMA_LATENCY: std::sync::OnceLock<std::fs::File> = std::sync::OnceLock::new();
        let held = std::fs::OpenOptions::new()
            .write(true)
            .open("/dev/cpu_dma_latency")
            .and_then(|mut f| {
                io::Write::write_all(&mut f, &cfg.cpu_dma_latency_us.to_ne_bytes())?;
                Ok(f)
            });
        match held {
            Ok(f) => {
                let _ = DMA_LATENCY.set(f);
            }
            Err(e) => refused.push(format!(
                "cpu_dma_latency {} us: {e} (needs root or write access to /dev/cpu_dma_latency)",
                cfg.cpu_dma_latency_us
            )),
        }
    }
    if cfg.sched_fifo_priority > 0 {
        let param = libc::sched_param {
            sched_priority: cfg.sched_fifo_priority,
        };
        // SAFETY: valid param for the calling thread.
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
            refused.push(format!(
                "SCHED_FIFO priority {}: {} (needs root or CAP_SYS_NICE and an rtprio limit)",
                cfg.sched_fifo_priority,
                io::Error::last_os_error()
            ));
        }
    }
    refused
}

/// Loads the policy, opens the link and runs the service until it is stopped.
pub fn run_service(cfg: &Config, opts: ServiceOptions) -> Result<RunSummary, ServiceError> {
    let model = cfg.resolve(&cfg.policy.model);
    let (engine, contract) = OnnxPolicy::load(&model, cfg)?;
    let link = RobotLink::open(cfg.robot.bind, cfg.robot.address).map_err(|source| {
        ServiceError::Link {
            bind: cfg.robot.bind,
            robot: cfg.robot.address,
            source,
        }
    })?;
    tracing::info!(
        robot = %cfg.robot.address,
        local = %link.local_addr().map(|a| a.to_string()).unwrap_or_default(),
        model = %model.display(),
        obs_dim = contract.obs_dim,
        history = contract.history_len,
        "service starting in Passive (nothing moves until `himha stand`)"
    );
    if cfg.safety.dry_run {
        tracing::warn!("dry run: only damping frames are sent");
    }

    let (snap_tx, snap_rx) = ring::channel::<LocoState>(1024);
    let (arr_tx, arr_rx) = ring::channel::<StateArrival>(256);
    let wake = Arc::new(Wake::new().map_err(ServiceError::Wake)?);
    let (req_tx, req_rx) = ring::channel::<(u64, Envelope)>(32);
    let (urgent_tx, urgent_rx) = ring::channel::<(u64, Envelope)>(8);
    // Room for the answers to a full request ring and a full urgent one in the same tick.
    let (rep_tx, rep_rx) = ring::channel::<(u64, Reply)>(64);
    let (timing_tx, timing_rx) = ring::channel::<TickTiming>(1024);
    let ipc_stop = Arc::new(AtomicBool::new(false));

    // The IPC thread builds its iceoryx2 ports itself (they cannot move between threads).
    let (ready_tx, ready_rx) = mpsc::channel();
    let bridge = {
        let instance = opts.instance.clone();
        let stop = Arc::clone(&ipc_stop);
        let lease_s = cfg.link.lease_s;
        let period_ns = (1e9 / cfg.control_loop.rate_hz) as u64;
        let queues = Queues {
            snapshots: snap_rx,
            timings: timing_rx,
            arrivals: arr_rx,
            requests: req_tx,
            urgent: urgent_tx,
            replies: rep_rx,
            wake: Arc::clone(&wake),
        };
        std::thread::Builder::new()
            .name("himha-ipc".into())
            .spawn(move || {
                let mut b = match Bridge::new(&instance, queues, lease_s, period_ns) {
                    Ok(b) => {
                        let _ = ready_tx.send(Ok(()));
                        b
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return None;
                    }
                };
                b.run(&stop);
                Some(b.finish())
            })
            .map_err(|e| ServiceError::Thread(e.to_string()))?
    };
    ready_rx
        .recv()
        .map_err(|e| ServiceError::Thread(e.to_string()))??;

    let controller = Controller::new(cfg, engine, contract.clone());
    let period_ns = (1e9 / cfg.control_loop.rate_hz) as u64;
    let rt = RtLoop {
        link,
        controller,
        period_ns,
        snapshots: snap_tx,
        arrivals: arr_tx,
        wake: Arc::clone(&wake),
        requests: req_rx,
        urgent: urgent_rx,
        replies: rep_tx,
        timings: timing_tx,
        stop: Arc::clone(&opts.stop),
        max_ticks: opts
            .duration
            .map(|d| (d.as_secs_f64() * cfg.control_loop.rate_hz) as u64),
        shutdown_damping_ns: (cfg.safety.shutdown_damping_s as f64 * 1e9) as u64,
    };
    let loop_cfg = cfg.control_loop.clone();
    let (rt_ready_tx, rt_ready_rx) = mpsc::channel();
    let rt_thread = std::thread::Builder::new()
        .name("himha-rt".into())
        .spawn(move || {
            let refused = apply_realtime(&loop_cfg);
            let fatal = loop_cfg.realtime_required && !refused.is_empty();
            let _ = rt_ready_tx.send((refused, fatal));
            if fatal {
                return None;
            }
            // Measured where the loop runs, with its scheduling.
            let cost = measure_cost();
            let (counters, _rt) = rt.run();
            Some((counters, cost))
        })
        .map_err(|e| ServiceError::Thread(e.to_string()))?;
    let (realtime_notes, fatal) = rt_ready_rx
        .recv()
        .map_err(|e| ServiceError::Thread(e.to_string()))?;
    for r in &realtime_notes {
        tracing::error!("REAL-TIME SETTING REFUSED: {r}");
    }
    let counters = rt_thread
        .join()
        .map_err(|_| ServiceError::Thread("the real-time thread panicked".into()))?;
    ipc_stop.store(true, Ordering::Relaxed);
    wake.signal();
    let bridged = bridge
        .join()
        .map_err(|_| ServiceError::Thread("the IPC thread panicked".into()))?;
    if fatal {
        return Err(ServiceError::Realtime(realtime_notes.join("; ")));
    }
    let (counters, measure_cost) =
        counters.ok_or_else(|| ServiceError::Thread("loop did not run".into()))?;
    let b = bridged.ok_or_else(|| ServiceError::Thread("IPC thread did not run".into()))?;
    Ok(RunSummary {
        counters,
        nominal_period_us: period_ns as f64 / 1000.0,
        compute: b.compute.percentiles(),
        period: b.period.percentiles(),
        jitter: b.jitter.percentiles(),
        compute_histogram: b.compute,
        jitter_histogram: b.jitter,
        timing: b.timing.summary(),
        measure_cost,
        last: b.last,
        events: b.events,
        modes: b.modes,
        trips: b.trips,
        requests: b.requests,
        ipc_wakeups: b.wakeups,
        contract,
        realtime_notes,
    })
}

/// A decoded request with its source and stamps. Unstamped requests read as sent at 0, so
/// the loop drops them as stale.
fn envelope(request: Request, msg: &CommandMsg, stamp: &RequestStamp) -> Envelope {
    Envelope {
        request,
        source: if msg.source == SOURCE_UAV_LINK {
            Source::Uav
        } else {
            Source::Operator
        },
        sent_ns: stamp.sent_ns,
        origin_ns: stamp.origin_ns,
    }
}

/// What the IPC thread hands back at the end.
struct Bridged {
    compute: Histogram,
    period: Histogram,
    jitter: Histogram,
    timing: TickStats,
    last: LocoState,
    events: Vec<String>,
    modes: Vec<(f64, Mode)>,
    trips: Vec<TripRecord>,
    requests: u64,
    wakeups: u64,
}

/// The IPC thread's ends of the loop's queues, and the loop's wake-up.
struct Queues {
    snapshots: ring::Consumer<LocoState>,
    timings: ring::Consumer<TickTiming>,
    arrivals: ring::Consumer<StateArrival>,
    requests: ring::Producer<(u64, Envelope)>,
    /// `damp` alone, which the loop takes first.
    urgent: ring::Producer<(u64, Envelope)>,
    replies: ring::Consumer<(u64, Reply)>,
    wake: Arc<Wake>,
}

/// The IPC thread: iceoryx2 on one side, the loop's queues on the other.
struct Bridge {
    instance: String,
    _node: iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    publisher: ipcsvc::StatePublisher,
    timing_publisher: TimingPublisher,
    /// Ticks recorded when the timing was last published.
    timing_published_at: u64,
    arrival_publisher: ipcsvc::ArrivalPublisher,
    state_ready: ipcsvc::EventNotifier,
    server: ipcsvc::CommandServer,
    command_ready: ipcsvc::EventListener,
    q: Queues,
    pending: Vec<(u64, PendingCommand)>,
    /// Requests waiting for room in the loop's queue (a burst): never refused for lack of room;
    /// iceoryx2 bounds them (clients x active requests each), the loop drops the stale ones.
    backlog: std::collections::VecDeque<(u64, Envelope)>,
    /// Requests that had to wait in the backlog.
    delayed: u64,
    next_id: u64,
    default_lease_s: f32,
    period_ns: u64,
    out: Bridged,
    reported_rejections: u64,
    reported_old_firmware: bool,
    publish_errors: u64,
}

const MAX_EVENTS: usize = 500;
/// The longest sleep of the IPC thread with no wake-up (the loop wakes it every period).
const IPC_IDLE: Duration = Duration::from_millis(100);

impl Bridge {
    fn new(
        instance: &str,
        q: Queues,
        default_lease_s: f32,
        period_ns: u64,
    ) -> Result<Bridge, IpcError> {
        let node = ipcsvc::node(instance, "himha_service")?;
        // The events first: whoever finds the state or command service then only opens them.
        let state_ready = ipcsvc::ready_notifier(&node, instance, ipcsvc::STATE_READY)?;
        let command_ready = ipcsvc::ready_listener(&node, instance, ipcsvc::COMMAND_READY)?;
        let publisher = ipcsvc::state_publisher(&node, instance)?;
        let timing_publisher = timing_publisher(&node, instance)?;
        let arrival_publisher = ipcsvc::arrival_publisher(&node, instance)?;
        let server = ipcsvc::command_server(&node, instance)?;
        Ok(Bridge {
            instance: instance.to_owned(),
            _node: node,
            publisher,
            timing_publisher,
            timing_published_at: 0,
            arrival_publisher,
            state_ready,
            server,
            command_ready,
            q,
            pending: Vec::new(),
            backlog: std::collections::VecDeque::new(),
            delayed: 0,
            next_id: 1,
            default_lease_s,
            period_ns,
            out: Bridged {
                compute: Histogram::default(),
                period: Histogram::default(),
                jitter: Histogram::default(),
                timing: TickStats::default(),
                last: LocoState::default(),
                events: Vec::new(),
                modes: Vec::new(),
                trips: Vec::new(),
                requests: 0,
                wakeups: 0,
            },
            reported_rejections: 0,
            reported_old_firmware: false,
            publish_errors: 0,
        })
    }

    fn run(&mut self, stop: &AtomicBool) {
        tracing::debug!(instance = %self.instance, "IPC ready");
        let fds = [self.q.wake.fd(), ipcsvc::listener_fd(&self.command_ready)];
        while !stop.load(Ordering::Relaxed) {
            if let Err(e) = wake::wait_readable(&fds, IPC_IDLE) {
                tracing::warn!("IPC thread wait: {e}");
                std::thread::sleep(Duration::from_millis(1));
            }
            self.out.wakeups += 1;
            self.q.wake.clear();
            ipcsvc::clear_listener(&self.command_ready);
            self.serve_requests();
            self.publish();
        }
        // Whatever the loop produced before it ended.
        self.publish();
        self.serve_requests();
        self.publish_timing();
    }

    /// Arrivals first (the UAV waits for them), then the tick snapshots; one notification.
    fn publish(&mut self) {
        let mut any = false;
        while let Some(a) = self.q.arrivals.pop() {
            any = true;
            if self.arrival_publisher.send_copy(a).is_err() {
                self.publish_errors += 1;
            }
        }
        any |= self.drain_snapshots();
        if any && self.state_ready.notify().is_err() {
            self.publish_errors += 1;
        }
    }

    fn finish(self) -> Bridged {
        if self.publish_errors > 0 {
            tracing::warn!(errors = self.publish_errors, "state samples not published");
        }
        self.out
    }

    fn serve_requests(&mut self) {
        loop {
            let active = match self.server.receive() {
                Ok(Some(a)) => a,
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!("command service: {e}");
                    break;
                }
            };
            self.out.requests += 1;
            let msg = *active.payload();
            let stamp = *active.user_header();
            let Some(req) = self.decode(&msg) else {
                let text = format!("unknown request kind {}", msg.kind);
                tracing::warn!("{text}");
                let _ = active.send_copy(ReplyMsg::new(false, self.out.last.mode, &text));
                continue;
            };
            let id = self.next_id;
            self.next_id += 1;
            let env = envelope(req, &msg, &stamp);
            self.pending.push((id, active));
            // `damp` goes ahead of everything, and into a queue of its own.
            if req == Request::Damp {
                if let Err(e) = self.q.urgent.push((id, env)) {
                    self.delayed += 1;
                    self.backlog.push_front(e);
                }
            } else if !self.backlog.is_empty() {
                self.delayed += 1;
                self.backlog.push_back((id, env));
            } else if let Err(e) = self.q.requests.push((id, env)) {
                self.delayed += 1;
                self.backlog.push_back(e);
            }
        }
        while let Some(&(id, env)) = self.backlog.front() {
            let queue = if env.request == Request::Damp {
                &mut self.q.urgent
            } else {
                &mut self.q.requests
            };
            if queue.push((id, env)).is_err() {
                break;
            }
            self.backlog.pop_front();
        }
        while let Some((id, reply)) = self.q.replies.pop() {
            let text = reply.to_string();
            // Refreshes (a UAV renewing its lease) are not news; changes and refusals are.
            if reply.refused.is_some() {
                tracing::warn!("{text}");
            } else if reply.request != Request::Status && reply.mode as u8 != self.out.last.mode {
                tracing::info!("{text}");
            } else {
                tracing::debug!("{text}");
            }
            if let Some(k) = self.pending.iter().position(|(pid, _)| *pid == id) {
                let (_, active) = self.pending.swap_remove(k);
                let msg = ReplyMsg::new(reply.refused.is_none(), reply.mode as u8, &text);
                let _ = active.send_copy(msg);
            }
        }
    }

    fn decode(&self, m: &CommandMsg) -> Option<Request> {
        let a = m.args;
        Some(match m.kind {
            kind::STATUS => Request::Status,
            kind::STAND => Request::Stand,
            kind::WALK => Request::Walk {
                vx_mps: a[0],
                vy_mps: a[1],
                wz_radps: a[2],
                hold_s: a[3],
            },
            kind::WALK_RENEW => Request::Renew {
                vx_mps: a[0],
                vy_mps: a[1],
                wz_radps: a[2],
                hold_s: a[3],
            },
            kind::DOCK_ON => Request::DockOn {
                lease_s: if a[0] > 0.0 && a[0].is_finite() {
                    a[0]
                } else {
                    self.default_lease_s
                },
            },
            kind::DOCK_OFF => Request::DockOff,
            kind::SIT => Request::Sit,
            kind::DAMP => Request::Damp,
            kind::CLEAR => Request::Clear,
            _ => return None,
        })
    }

    fn drain_snapshots(&mut self) -> bool {
        let mut any = false;
        while let Some(mut s) = self.q.snapshots.pop() {
            any = true;
            s.requests_delayed = self.delayed;
            if self.publisher.send_copy(s).is_err() {
                self.publish_errors += 1;
            }
            self.observe(&s);
        }
        while let Some(t) = self.q.timings.pop() {
            self.out.timing.record(&t);
        }
        // A new `himha status` gets the last timing now, not at the next publication.
        let _ = self.timing_publisher.update_connections();
        // Once a second: percentiles cost a pass over the histograms.
        let ticks_per_s = 1_000_000_000 / self.period_ns.max(1);
        if self.out.timing.ticks() >= self.timing_published_at + ticks_per_s {
            self.publish_timing();
        }
        any
    }

    fn publish_timing(&mut self) {
        self.timing_published_at = self.out.timing.ticks();
        let msg = TimingMsg::from_summary(&self.out.timing.summary());
        if self.timing_publisher.send_copy(msg).is_err() {
            self.publish_errors += 1;
        }
    }

    fn event(&mut self, line: String) {
        if self.out.events.len() < MAX_EVENTS {
            self.out.events.push(line);
        }
    }

    /// Statistics and log lines from the snapshots (the loop itself never logs).
    fn observe(&mut self, s: &LocoState) {
        let prev = self.out.last;
        self.out.compute.record_ns(s.compute_ns as u64);
        if s.tick > 0 {
            self.out.period.record_ns(s.period_ns as u64);
            self.out
                .jitter
                .record_ns((s.period_ns as i64 - self.period_ns as i64).unsigned_abs());
        }
        let t = s.time_ns as f64 * 1e-9;
        if s.mode != prev.mode || s.tick == 0 {
            let mode = Mode::from_u8(s.mode).map_or("?", |m| m.name());
            tracing::info!(tick = s.tick, "mode {mode}");
            self.event(format!("{t:8.3} s  mode {mode}"));
            if let Some(m) = Mode::from_u8(s.mode)
                && self.out.modes.len() < MAX_EVENTS
            {
                self.out.modes.push((t, m));
            }
        }
        if s.trip_cause != 0 && s.trip_cause != prev.trip_cause {
            let cause = TripCause::from_u8(s.trip_cause).map_or("?", |c| c.name());
            if self.out.trips.len() < MAX_EVENTS {
                self.out.trips.push(TripRecord {
                    time_s: t,
                    cause,
                    joint: (s.trip_joint < 12)
                        .then(|| crate::robot::joints::SDK_JOINT_NAMES[s.trip_joint as usize]),
                    value: s.trip_value,
                });
            }
            let joint = if s.trip_joint < 12 {
                format!(
                    " joint {}",
                    crate::robot::joints::SDK_JOINT_NAMES[s.trip_joint as usize]
                )
            } else {
                String::new()
            };
            tracing::error!(
                tick = s.tick,
                value = s.trip_value,
                "SAFETY TRIP {cause}{joint}: damping until `himha clear`"
            );
            self.event(format!(
                "{t:8.3} s  SAFETY TRIP {cause}{joint} (value {:.3})",
                s.trip_value
            ));
        }
        if s.trip_cause == 0 && prev.trip_cause != 0 {
            tracing::info!(tick = s.tick, "trip cleared");
            self.event(format!("{t:8.3} s  trip cleared"));
        }
        if s.old_firmware > 0 && !self.reported_old_firmware {
            self.reported_old_firmware = true;
            let e = crate::robot::wire::DecodeError::OldFirmware;
            tracing::error!("{e}");
            self.event(format!("{t:8.3} s  {e}"));
        }
        let rejected = s.wrong_length + s.wrong_level + s.bad_crc + s.non_finite + s.bad_quaternion;
        // At most one line a second about rejected frames.
        if rejected > self.reported_rejections && s.tick.is_multiple_of(500) {
            tracing::warn!(
                wrong_length = s.wrong_length,
                wrong_level = s.wrong_level,
                bad_crc = s.bad_crc,
                non_finite = s.non_finite,
                bad_quaternion = s.bad_quaternion,
                "state frames rejected"
            );
            self.reported_rejections = rejected;
        }
        self.out.last = *s;
    }
}
