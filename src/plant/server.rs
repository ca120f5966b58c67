//! The robot's side of the UDP protocol around any [`Plant`]: answers each valid command with a
//! state frame, like the Aliengo, hands the command to the motors after the configured latency,
//! and injects the configured faults into the replies. Runs on its own thread, keeping the
//! physics in step with the wall clock; tests steer it (tilt, held joints, remote buttons,
//! faults) through [`PlantHandle`]. A plant with a ground truth publishes it on
//! `himha/<instance>/truth` from this thread (iceoryx2 never waits for a reader) and keeps its
//! statistics for the run summary.

use std::collections::VecDeque;
use std::io;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::config::{FaultConfig, PlantConfig};
use crate::ipc::service::{self as ipcsvc, TruthPublisher};
use crate::ipc::types::PlantTruth;
use crate::plant::model::{Rng, StandPlant, StandPlantAt};
use crate::plant::{GroundTruth, Plant, TruthStats};
use crate::robot::wire::{
    LOWSTATE_LEN, LowCmd, LowState, MODE_SERVO, NUM_JOINTS, OLD_FIRMWARE_STATE_LEN, Remote,
};

/// Longest stretch of physics the plant catches up in one go (after a stall).
const MAX_CATCH_UP_S: f64 = 0.05;

/// What the plant has seen and done, for tests and the `sim` summary.
#[derive(Debug, Clone, Default)]
pub struct PlantStatus {
    pub q_rad: [f64; NUM_JOINTS],
    pub dq_radps: [f64; NUM_JOINTS],
    pub tau_nm: [f64; NUM_JOINTS],
    pub last_cmd: Option<LowCmd>,
    pub commands: u64,
    /// Commands that asked any joint for torque or position stiffness (damping alone is not).
    pub driving_commands: u64,
    pub rejected_commands: u64,
    pub replies: u64,
    pub dropped: u64,
    pub corrupted: u64,
    pub truncated: u64,
    pub nan_frames: u64,
    pub old_firmware_frames: u64,
    pub silenced: u64,
    /// Commands still on their way to the motors (command latency).
    pub commands_in_flight: usize,
    pub time_s: f64,
    /// The newest ground truth, where the plant has one.
    pub truth: Option<GroundTruth>,
    /// Physics steps taken, and the wall time they took (ns).
    pub physics_steps: u64,
    pub physics_ns: u64,
}

/// How a plant thread runs besides its physics.
#[derive(Debug, Clone, Default)]
pub struct PlantOptions {
    /// Publish the ground truth on `himha/<instance>/truth`.
    pub truth_instance: Option<String>,
}

/// What a test may change while the plant runs.
#[derive(Debug, Clone, Default)]
struct Control {
    tilt_deg: Option<(f64, f64)>,
    hold: Vec<(usize, Option<f64>)>,
    faults: Option<FaultConfig>,
    remote: Remote,
}

struct Shared {
    stop: AtomicBool,
    control: Mutex<Control>,
    status: Mutex<PlantStatus>,
    stats: Mutex<TruthStats>,
}

/// A running plant.
pub struct PlantHandle {
    addr: SocketAddr,
    describe: String,
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

impl PlantHandle {
    /// Binds `bind` and starts the stub plant (the robot on its stand).
    pub fn spawn(cfg: &PlantConfig, bind: SocketAddr) -> io::Result<PlantHandle> {
        let stand = StandPlantAt {
            plant: StandPlant::new(cfg),
            dt_s: 1.0 / cfg.physics_rate_hz,
        };
        PlantHandle::spawn_plant(stand, cfg, bind, PlantOptions::default())
    }

    /// Binds `bind` and starts the server thread around `plant`.
    pub fn spawn_plant<P: Plant + 'static>(
        plant: P,
        cfg: &PlantConfig,
        bind: SocketAddr,
        opts: PlantOptions,
    ) -> io::Result<PlantHandle> {
        let socket = UdpSocket::bind(bind)?;
        socket.set_read_timeout(Some(Duration::from_micros(500)))?;
        let addr = socket.local_addr()?;
        let shared = Arc::new(Shared {
            stop: AtomicBool::new(false),
            control: Mutex::new(Control::default()),
            status: Mutex::new(PlantStatus::default()),
            stats: Mutex::new(TruthStats::default()),
        });
        let describe = plant.describe();
        let mut runner = Runner::new(plant, cfg, socket, Arc::clone(&shared));
        let thread = std::thread::Builder::new()
            .name("himha-plant".into())
            .spawn(move || {
                // iceoryx2 ports stay on the thread that made them.
                let truth = opts.truth_instance.as_deref().and_then(|i| {
                    TruthOut::new(i)
                        .map_err(|e| tracing::warn!("plant: no ground truth on IPC: {e}"))
                        .ok()
                });
                runner.run(truth.as_ref())
            })?;
        Ok(PlantHandle {
            addr,
            describe,
            shared,
            thread: Some(thread),
        })
    }

    /// What the plant is, for logs.
    pub fn describe(&self) -> &str {
        &self.describe
    }

    /// Statistics of the ground truth so far (empty for a plant without one).
    pub fn truth_stats(&self) -> TruthStats {
        self.shared.stats.lock().unwrap().clone()
    }

    /// Where the plant listens (the "robot address").
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    pub fn status(&self) -> PlantStatus {
        self.shared.status.lock().unwrap().clone()
    }

    pub fn set_tilt_deg(&self, roll_deg: f64, pitch_deg: f64) {
        self.shared.control.lock().unwrap().tilt_deg = Some((roll_deg, pitch_deg));
    }

    /// Holds SDK joint `i` at `q_rad` as if by hand (`None` lets go).
    pub fn hold_joint(&self, i: usize, q_rad: Option<f64>) {
        self.shared.control.lock().unwrap().hold.push((i, q_rad));
    }

    pub fn set_faults(&self, faults: FaultConfig) {
        self.shared.control.lock().unwrap().faults = Some(faults);
    }

    /// The handheld remote's state carried in every following state frame.
    pub fn set_remote(&self, remote: Remote) {
        self.shared.control.lock().unwrap().remote = remote;
    }

    /// Stops the thread and waits for it.
    pub fn stop(mut self) {
        self.stop_inner();
    }

    fn stop_inner(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for PlantHandle {
    fn drop(&mut self) {
        self.stop_inner();
    }
}

/// The ground truth's iceoryx2 side.
struct TruthOut {
    _node: iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    publisher: TruthPublisher,
}

impl TruthOut {
    fn new(instance: &str) -> Result<TruthOut, ipcsvc::IpcError> {
        let node = ipcsvc::node(instance, &format!("himha_plant_{}", std::process::id()))?;
        let publisher = ipcsvc::truth_publisher(&node, instance)?;
        Ok(TruthOut {
            _node: node,
            publisher,
        })
    }
}

struct Runner<P: Plant> {
    plant: P,
    socket: UdpSocket,
    shared: Arc<Shared>,
    faults: FaultConfig,
    remote: Remote,
    dt_s: f64,
    rng: Rng,
    start: Instant,
    sim_until: Instant,
    first_cmd_at: Option<Instant>,
    peer: Option<SocketAddr>,
    replies_since_burst: u32,
    burst_left: u32,
    pending: VecDeque<(Instant, Vec<u8>, SocketAddr)>,
    /// Commands on their way to the motors, with the (wall-clock) time they arrive there.
    in_flight: VecDeque<(Instant, LowCmd)>,
    command_latency: Duration,
    truth_period_s: f64,
    next_truth_s: f64,
    truth_seq: u64,
    status: PlantStatus,
}

impl<P: Plant> Runner<P> {
    fn new(plant: P, cfg: &PlantConfig, socket: UdpSocket, shared: Arc<Shared>) -> Runner<P> {
        let now = Instant::now();
        Runner {
            plant,
            socket,
            shared,
            faults: cfg.faults.clone(),
            remote: Remote::default(),
            dt_s: 0.0,
            rng: Rng::new(cfg.seed.wrapping_add(17)),
            start: now,
            sim_until: now,
            first_cmd_at: None,
            peer: None,
            replies_since_burst: 0,
            burst_left: 0,
            pending: VecDeque::new(),
            in_flight: VecDeque::new(),
            command_latency: Duration::from_secs_f64(cfg.command_latency_ms / 1000.0),
            truth_period_s: 1.0 / cfg.truth_rate_hz,
            next_truth_s: 0.0,
            truth_seq: 0,
            status: PlantStatus::default(),
        }
    }

    fn run(&mut self, truth: Option<&TruthOut>) {
        self.dt_s = self.plant.dt_s();
        let mut buf = [0u8; 2048];
        let mut last_publish = Instant::now();
        while !self.shared.stop.load(Ordering::Relaxed) {
            let received = self.socket.recv_from(&mut buf);
            let now = Instant::now();
            self.take_control();
            self.advance_to(now, truth);
            if let Ok((n, from)) = received {
                self.on_datagram(&buf[..n], from, now);
            }
            self.flush_due(now);
            if now.duration_since(last_publish) > Duration::from_millis(2) {
                self.publish();
                last_publish = now;
            }
        }
        self.publish();
    }

    fn take_control(&mut self) {
        let mut c = self.shared.control.lock().unwrap();
        if let Some((r, p)) = c.tilt_deg.take()
            && let Err(e) = self.plant.set_tilt_deg(r, p)
        {
            tracing::warn!("plant: {e}");
        }
        for (i, q) in c.hold.drain(..) {
            if let Err(e) = self.plant.hold_joint(i, q) {
                tracing::warn!("plant: {e}");
            }
        }
        if let Some(f) = c.faults.take() {
            self.faults = f;
        }
        self.remote = c.remote;
    }

    fn advance_to(&mut self, now: Instant, truth: Option<&TruthOut>) {
        let behind = now.duration_since(self.sim_until).as_secs_f64();
        if behind > MAX_CATCH_UP_S {
            self.sim_until = now - Duration::from_secs_f64(MAX_CATCH_UP_S);
        }
        let dt = Duration::from_secs_f64(self.dt_s);
        let started = Instant::now();
        let mut steps = 0;
        while self.sim_until + dt <= now {
            // Commands reach the motors at their own time, between physics steps.
            while let Some((due, _)) = self.in_flight.front() {
                if *due > self.sim_until {
                    break;
                }
                let (_, cmd) = self.in_flight.pop_front().unwrap();
                self.plant.apply(&cmd);
            }
            self.plant.step();
            steps += 1;
            self.sim_until += dt;
            if self.plant.time_s() >= self.next_truth_s {
                self.next_truth_s = self.plant.time_s() + self.truth_period_s;
                self.sample_truth(truth);
            }
        }
        if steps > 0 {
            self.status.physics_steps += steps;
            self.status.physics_ns += started.elapsed().as_nanos() as u64;
        }
    }

    fn sample_truth(&mut self, out: Option<&TruthOut>) {
        let Some(t) = self.plant.truth() else {
            return;
        };
        let falls = {
            let mut stats = self.shared.stats.lock().unwrap();
            stats.add(&t);
            stats.falls()
        };
        self.status.truth = Some(t);
        self.truth_seq += 1;
        if let Some(out) = out {
            let utc_ns = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos() as u64);
            let f32s = |v: [f64; 3]| v.map(|x| x as f32);
            let msg = PlantTruth {
                seq: self.truth_seq,
                utc_ns,
                sim_time_ns: (t.time_s * 1e9) as u64,
                pos_m: t.pos_m,
                quat_wxyz: t.quat_wxyz.map(|x| x as f32),
                vel_world_mps: f32s(t.vel_world_mps),
                vel_body_mps: f32s(t.vel_body_mps),
                ang_vel_body_radps: f32s(t.ang_vel_body_radps),
                rpy_rad: f32s(t.rpy_rad),
                tilt_rad: t.tilt_rad as f32,
                height_m: t.height_m as f32,
                q_rad: t.q_rad.map(|x| x as f32),
                foot_force_n: t.foot_force_n.map(|x| x as f32),
                foot_contact: t.contacts().map(u8::from),
                falls,
            };
            // A full subscriber queue loses its oldest sample; the plant never waits.
            let _ = out.publisher.send_copy(msg);
        }
    }

    fn on_datagram(&mut self, data: &[u8], from: SocketAddr, now: Instant) {
        let cmd = match LowCmd::decode(data) {
            Ok(cmd) => cmd,
            Err(_) => {
                self.status.rejected_commands += 1;
                return;
            }
        };
        if self.command_latency.is_zero() {
            self.plant.apply(&cmd);
        } else {
            self.in_flight.push_back((now + self.command_latency, cmd));
        }
        self.status.commands += 1;
        if cmd.motors[..NUM_JOINTS]
            .iter()
            .any(|m| m.mode == MODE_SERVO && (m.kp != 0.0 || m.tau_nm != 0.0))
        {
            self.status.driving_commands += 1;
        }
        self.status.last_cmd = Some(cmd);
        self.peer = Some(from);
        let first = *self.first_cmd_at.get_or_insert(now);
        if self.silent(now.duration_since(first)) {
            self.status.silenced += 1;
            return;
        }
        if self.lose() {
            self.status.dropped += 1;
            return;
        }
        let tick = now.duration_since(self.start).as_millis() as u32;
        let mut state: LowState = self.plant.state(tick);
        state.wireless_remote = self.remote.encode();
        let mut frame = vec![0u8; LOWSTATE_LEN];
        let f = &self.faults;
        let nan = self.rng.uniform() < f.nan_probability;
        let corrupt = self.rng.uniform() < f.corrupt_crc_probability;
        let truncate = self.rng.uniform() < f.truncate_probability;
        let old = self.rng.uniform() < f.old_firmware_probability;
        if nan {
            state.motors[4].q_rad = f32::NAN;
            self.status.nan_frames += 1;
        }
        state.encode((&mut frame[..]).try_into().unwrap());
        if corrupt {
            frame[LOWSTATE_LEN - 1] ^= 0x5A;
            self.status.corrupted += 1;
        }
        if old {
            frame.resize(OLD_FIRMWARE_STATE_LEN, 0);
            self.status.old_firmware_frames += 1;
        } else if truncate {
            frame.truncate(LOWSTATE_LEN - 1 - (self.rng.next_u64() % 300) as usize);
            self.status.truncated += 1;
        }
        let due = now + Duration::from_secs_f64(self.faults.extra_delay_ms / 1000.0);
        self.pending.push_back((due, frame, from));
    }

    fn silent(&self, since_first: Duration) -> bool {
        match self.faults.silent_after_ms {
            Some(after) => {
                let t_ms = since_first.as_secs_f64() * 1000.0;
                t_ms >= after && t_ms < after + self.faults.silent_for_ms
            }
            None => false,
        }
    }

    fn lose(&mut self) -> bool {
        if self.burst_left > 0 {
            self.burst_left -= 1;
            return true;
        }
        if self.faults.burst_every > 0 {
            self.replies_since_burst += 1;
            if self.replies_since_burst >= self.faults.burst_every {
                self.replies_since_burst = 0;
                self.burst_left = self.faults.burst_length.saturating_sub(1);
                return self.faults.burst_length > 0;
            }
        }
        self.rng.uniform() < self.faults.loss_probability
    }

    fn flush_due(&mut self, now: Instant) {
        while let Some((due, _, _)) = self.pending.front() {
            if *due > now {
                break;
            }
            let (_, frame, to) = self.pending.pop_front().unwrap();
            if self.socket.send_to(&frame, to).is_ok() {
                self.status.replies += 1;
            }
        }
    }

    fn publish(&mut self) {
        (self.status.q_rad, self.status.dq_radps, self.status.tau_nm) = self.plant.joints();
        self.status.time_s = self.plant.time_s();
        self.status.commands_in_flight = self.in_flight.len();
        *self.shared.status.lock().unwrap() = self.status.clone();
    }
}
