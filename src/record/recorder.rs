//! The recorder: a subscriber to the service's state that writes every tick to MCAP files.
//!
//! It is one more iceoryx2 subscriber with safe overflow, so the service never waits for it: if
//! it falls behind, its queue loses the oldest states, which show up as gaps in `tick` and are
//! counted. It runs niced, below the loop.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use serde::Serialize;

use crate::config::Config;
use crate::control::signals;
use crate::control::{Mode, TripCause};
use crate::ipc::service::{self as ipcsvc, IpcError};
use crate::ipc::types::{LocoState, PlantTruth};
use crate::record::RecordError;
use crate::record::cdr;
use crate::record::mcap::{Channel, Compression, McapWriter, Schema};
use crate::robot::joints::SDK_JOINT_NAMES;

pub const TOPIC_IMU: &str = "/himha/imu";
pub const TOPIC_JOINT_STATES: &str = "/himha/joint_states";
pub const TOPIC_JOINT_COMMANDS: &str = "/himha/joint_commands";
pub const TOPIC_STATE: &str = "/himha/state";
pub const TOPIC_POLICY: &str = "/himha/policy";
pub const TOPIC_EST_VELOCITY: &str = "/himha/est_velocity";
pub const TOPIC_RECORDER: &str = "/himha/recorder";
/// The plant's ground truth (simulated plants), as JSON, stamped with its wall-clock time.
pub const TOPIC_TRUTH: &str = "/himha/truth";
/// The simulated UAV's ground truth and the plate's (`himha sim --uav`), as JSON.
pub const TOPIC_UAV_TRUTH: &str = "/himha/uav_truth";

/// Name of the metadata record a closed file ends with.
pub const METADATA_RECORDER: &str = "himha.recorder";

const CH_IMU: u16 = 1;
const CH_JOINT_STATES: u16 = 2;
const CH_JOINT_COMMANDS: u16 = 3;
const CH_STATE: u16 = 4;
const CH_POLICY: u16 = 5;
const CH_EST_VELOCITY: u16 = 6;
const CH_RECORDER: u16 = 7;
const CH_TRUTH: u16 = 8;
const CH_UAV_TRUTH: u16 = 9;

/// How the recorder writes (from `[record]`, plus what the plots want to know of the robot).
#[derive(Debug, Clone)]
pub struct RecorderSettings {
    pub instance: String,
    pub dir: PathBuf,
    pub max_file_bytes: u64,
    pub max_file_duration: Duration,
    pub chunk_bytes: usize,
    pub chunk_interval: Duration,
    pub compression: Compression,
    pub queue_samples: usize,
    pub nice: i32,
    /// `frame_id` of the IMU messages.
    pub imu_frame_id: String,
    /// Written into the channel metadata, so a recording carries its own limits.
    pub torque_limit_nm: [f32; 12],
    pub rate_hz: f64,
}

impl RecorderSettings {
    /// The settings of a loaded (validated) configuration; `dir` resolved against its file.
    pub fn from_config(cfg: &Config) -> RecorderSettings {
        let r = &cfg.record;
        RecorderSettings {
            instance: cfg.ipc.instance.clone(),
            dir: cfg.resolve(&r.dir),
            max_file_bytes: (r.max_file_size_mb * 1e6) as u64,
            max_file_duration: Duration::from_secs_f64(r.max_file_duration_s),
            chunk_bytes: r.chunk_size_kb as usize * 1024,
            chunk_interval: Duration::from_secs_f64(r.chunk_interval_s),
            compression: Compression::from_config(&r.compression).unwrap_or(Compression::Lz4),
            queue_samples: r.queue_samples,
            nice: r.nice,
            imu_frame_id: cfg.link.frame_id.clone(),
            torque_limit_nm: cfg.joints.torque_limit_nm.sdk_array(),
            rate_hz: cfg.control_loop.rate_hz,
        }
    }
}

/// When a recording ends.
#[derive(Debug, Clone)]
pub struct RecordOptions {
    /// How long to wait for the service at the start (None = until stopped).
    pub wait_for_service: Option<Duration>,
    /// End when the service has been silent this long (None = close the file and wait for it).
    pub exit_when_idle: Option<Duration>,
    pub duration: Option<Duration>,
    pub stop: Arc<AtomicBool>,
    /// Also end on SIGINT/SIGTERM (a standalone process).
    pub honour_signals: bool,
}

/// One file written.
#[derive(Debug, Clone, PartialEq)]
pub struct FileReport {
    pub path: PathBuf,
    pub bytes: u64,
    pub messages: u64,
    pub first_tick: u64,
    pub last_tick: u64,
    /// Ticks written (each has its IMU, joint and state messages).
    pub ticks_recorded: u64,
    /// Ticks between `first_tick` and `last_tick` that the queue lost.
    pub ticks_dropped: u64,
    pub gaps: u64,
    /// States recorded under an already recorded tick number (see `Session::on_state`), so
    /// `ticks_recorded = last_tick − first_tick + 1 − ticks_dropped + ticks_repeated`.
    pub ticks_repeated: u64,
}

/// What a recording did.
#[derive(Debug, Clone, Default)]
pub struct RecordReport {
    pub files: Vec<FileReport>,
    pub ticks_recorded: u64,
    pub ticks_dropped: u64,
    pub gaps: u64,
    pub ended_because: String,
}

impl std::fmt::Display for RecordReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "recorder: {} ticks recorded, {} dropped in {} gaps, {} file(s); ended: {}",
            self.ticks_recorded,
            self.ticks_dropped,
            self.gaps,
            self.files.len(),
            self.ended_because
        )?;
        for r in &self.files {
            writeln!(
                f,
                "  {}  {:.1} MB, ticks {}..={} ({} recorded, {} dropped, {} repeated), {} messages",
                r.path.display(),
                r.bytes as f64 / 1e6,
                r.first_tick,
                r.last_tick,
                r.ticks_recorded,
                r.ticks_dropped,
                r.ticks_repeated,
                r.messages
            )?;
        }
        Ok(())
    }
}

/// Starts the recorder on its own thread (for `himha run`). It waits for the service, closes its
/// file whenever the service goes silent, and ends when `stop` is set.
pub fn spawn(
    cfg: &Config,
    stop: Arc<AtomicBool>,
) -> std::io::Result<std::thread::JoinHandle<Result<RecordReport, RecordError>>> {
    let settings = RecorderSettings::from_config(cfg);
    let opts = RecordOptions {
        wait_for_service: None,
        exit_when_idle: None,
        duration: None,
        stop,
        honour_signals: false,
    };
    std::thread::Builder::new()
        .name("himha-record".into())
        .spawn(move || record(&settings, &opts))
}

/// Records until the options say stop. Blocks.
pub fn record(s: &RecorderSettings, opts: &RecordOptions) -> Result<RecordReport, RecordError> {
    lower_priority(s.nice);
    std::fs::create_dir_all(&s.dir).map_err(|source| RecordError::Io {
        path: s.dir.display().to_string(),
        source,
    })?;
    let started = Instant::now();
    let should_stop = || {
        opts.stop.load(Ordering::Relaxed)
            || (opts.honour_signals && signals::received())
            || opts.duration.is_some_and(|d| started.elapsed() >= d)
    };
    let node = ipcsvc::node(&s.instance, &format!("himha_record_{}", std::process::id()))?;
    let sub = loop {
        match ipcsvc::state_subscriber(&node, &s.instance, s.queue_samples) {
            Ok(sub) => break sub,
            Err(IpcError::NoService(_)) => {
                if should_stop() {
                    return Ok(RecordReport {
                        ended_because: "stopped before the service appeared".into(),
                        ..RecordReport::default()
                    });
                }
                if opts
                    .wait_for_service
                    .is_some_and(|w| started.elapsed() >= w)
                {
                    return Err(IpcError::NoService(s.instance.clone()).into());
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(e) => return Err(e.into()),
        }
    };
    tracing::info!(instance = %s.instance, dir = %s.dir.display(), "recorder subscribed");

    let mut rec = Session::new(s);
    let mut last_sample = Instant::now();
    let mut seen_any = false;
    // A simulated plant's ground truth, once it appears (a real robot has none).
    let mut truth = None;
    let mut truth_checked = Instant::now() - Duration::from_secs(1);
    // The simulated UAV's, where `himha sim --uav` flies one.
    let mut uav_truth = None;
    let mut uav_checked = truth_checked;
    let ended_because = loop {
        if truth.is_none() && truth_checked.elapsed() >= Duration::from_secs(1) {
            truth_checked = Instant::now();
            truth = ipcsvc::truth_subscriber(&node, &s.instance, 256)?;
        }
        if let Some(t) = &truth {
            while let Ok(Some(sample)) = t.receive() {
                rec.on_truth(sample.payload());
            }
        }
        if uav_truth.is_none() && uav_checked.elapsed() >= Duration::from_secs(1) {
            uav_checked = Instant::now();
            uav_truth = ipcsvc::uav_subscriber::<crate::ipc::types::UavTruthMsg>(
                &node,
                &s.instance,
                "uav_truth",
                256,
            )?;
        }
        if let Some(t) = &uav_truth {
            while let Ok(Some(sample)) = t.receive() {
                rec.on_uav_truth(sample.payload());
            }
        }
        let mut got = 0usize;
        loop {
            let sample = match sub.receive() {
                Ok(Some(x)) => x,
                Ok(None) => break,
                Err(e) => {
                    return Err(IpcError::Iceoryx {
                        what: "receive state",
                        message: e.to_string(),
                    }
                    .into());
                }
            };
            rec.on_state(sample.payload())?;
            got += 1;
            // Bounded batches keep the chunk timer and the stop flag responsive.
            if got >= 256 {
                break;
            }
        }
        let now = Instant::now();
        if got > 0 {
            last_sample = now;
            seen_any = true;
        }
        rec.maybe_flush()?;
        if should_stop() {
            // What is already queued belongs to the recording.
            while let Ok(Some(sample)) = sub.receive() {
                rec.on_state(sample.payload())?;
            }
            break if opts.stop.load(Ordering::Relaxed) || signals::received() {
                "stopped".to_owned()
            } else {
                "duration reached".to_owned()
            };
        }
        let idle = now - last_sample;
        if seen_any && idle >= IDLE_CLOSE {
            // The service is gone (or stalled): make the file complete now.
            rec.close_file("the service went silent")?;
            if let Some(limit) = opts.exit_when_idle
                && idle >= limit
            {
                break format!("the service was silent for {:.1} s", idle.as_secs_f64());
            }
        }
        if got == 0 {
            std::thread::sleep(POLL);
        }
    };
    rec.close_file(&ended_because)?;
    let mut report = rec.report;
    report.ended_because = ended_because;
    Ok(report)
}

/// A full queue (512 states) lasts 1 s at 500 Hz; polling every 4 ms leaves a wide margin.
const POLL: Duration = Duration::from_millis(4);
/// Silence after which the current file is closed.
const IDLE_CLOSE: Duration = Duration::from_millis(1500);

fn lower_priority(nice: i32) {
    if nice == 0 {
        return;
    }
    // SAFETY: plain syscalls; on Linux PRIO_PROCESS with a thread id sets that thread only.
    let r = unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::setpriority(libc::PRIO_PROCESS, tid, nice)
    };
    if r != 0 {
        tracing::warn!(
            nice,
            "recorder: cannot lower its priority: {}",
            std::io::Error::last_os_error()
        );
    }
}

/// The recording across files: tick accounting, the time base, the open file.
struct Session<'a> {
    s: &'a RecorderSettings,
    file: Option<OpenFile>,
    /// log time = offset + LocoState.time_ns (the loop's clock mapped to UTC once per run).
    time_offset_ns: Option<u64>,
    last_tick: Option<u64>,
    last_time_ns: u64,
    report: RecordReport,
    buf: Vec<u8>,
    last_status_ns: u64,
    last_policy_steps: Option<u64>,
}

struct OpenFile {
    w: McapWriter,
    path: PathBuf,
    opened: Instant,
    chunk_started: Option<Instant>,
    first_tick: u64,
    last_tick: u64,
    ticks: u64,
    dropped: u64,
    gaps: u64,
    repeated: u64,
}

impl<'a> Session<'a> {
    fn new(s: &'a RecorderSettings) -> Session<'a> {
        Session {
            s,
            file: None,
            time_offset_ns: None,
            last_tick: None,
            last_time_ns: 0,
            report: RecordReport::default(),
            buf: Vec::with_capacity(4096),
            last_status_ns: 0,
            last_policy_steps: None,
        }
    }

    fn on_state(&mut self, st: &LocoState) -> Result<(), RecordError> {
        let mut gap = 0;
        let mut repeated = false;
        match self.last_tick {
            Some(last) if st.tick == last => {
                if st.time_ns == self.last_time_ns {
                    return Ok(()); // the same sample again (a late subscriber's history)
                }
                // A later state under the same tick number: the service's shutdown damping
                // does not advance `tick`. Recorded, and counted apart.
                repeated = true;
            }
            Some(last) if st.tick < last => {
                // Ticks went back: a new service run. A new file and a new time base.
                self.close_file("the service restarted")?;
                self.time_offset_ns = None;
            }
            Some(last) => gap = st.tick - last - 1,
            None => {}
        }
        let offset = *self
            .time_offset_ns
            .get_or_insert_with(|| utc_now_ns().saturating_sub(st.time_ns));
        let log_ns = offset + st.time_ns;
        if let Some(f) = &self.file {
            let w = f.w.stats();
            if w.bytes + f.w.pending_bytes() as u64 >= self.s.max_file_bytes
                || f.opened.elapsed() >= self.s.max_file_duration
            {
                self.close_file("rotated")?;
            }
        }
        match &mut self.file {
            None => self.open_file(st.tick)?,
            Some(f) if gap > 0 => {
                f.dropped += gap;
                f.gaps += 1;
            }
            Some(_) => {}
        }
        if gap > 0 {
            self.report.ticks_dropped += gap;
            self.report.gaps += 1;
        }
        if repeated && let Some(f) = &mut self.file {
            f.repeated += 1;
        }
        self.last_tick = Some(st.tick);
        self.last_time_ns = st.time_ns;
        self.write_tick(st, log_ns, gap);
        Ok(())
    }

    fn open_file(&mut self, first_tick: u64) -> Result<(), RecordError> {
        let s = self.s;
        let stamp = utc_file_stamp(utc_now_ns());
        let mut path = s.dir.join(format!("himha-{}-{stamp}.mcap", s.instance));
        let mut n = 1;
        let w = loop {
            match McapWriter::create(&path, "", s.compression, schemas(), channels(s)) {
                Ok(w) => break w,
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && n < 100 => {
                    path = s.dir.join(format!("himha-{}-{stamp}-{n}.mcap", s.instance));
                    n += 1;
                }
                Err(source) => {
                    return Err(RecordError::Io {
                        path: path.display().to_string(),
                        source,
                    });
                }
            }
        };
        tracing::info!(path = %path.display(), "recording");
        self.file = Some(OpenFile {
            w,
            path,
            opened: Instant::now(),
            chunk_started: None,
            first_tick,
            last_tick: first_tick,
            ticks: 0,
            dropped: 0,
            gaps: 0,
            repeated: 0,
        });
        Ok(())
    }

    /// A ground-truth sample goes into the open file at its own wall-clock time.
    fn on_truth(&mut self, t: &PlantTruth) {
        let Some(f) = self.file.as_mut() else {
            return;
        };
        let b = &mut self.buf;
        b.clear();
        serde_json::to_writer(&mut *b, &TruthJson::new(t)).expect("JSON into memory");
        f.w.add_message(CH_TRUTH, t.seq as u32, t.utc_ns, t.utc_ns, b);
    }

    /// A UAV ground-truth sample, like the robot's.
    fn on_uav_truth(&mut self, t: &crate::ipc::types::UavTruthMsg) {
        let Some(f) = self.file.as_mut() else {
            return;
        };
        let b = &mut self.buf;
        b.clear();
        let v = serde_json::json!({
            "seq": t.seq, "utc_ns": t.utc_ns, "sim_time_s": t.sim_time_ns as f64 * 1e-9,
            "pos_m": t.pos_m, "quat_wxyz": t.quat_wxyz, "vel_world_mps": t.vel_world_mps,
            "ang_vel_body_radps": t.ang_vel_body_radps, "rotor_speed_radps": t.rotor_speed_radps,
            "command": t.command, "feet": t.feet, "frame": t.frame,
            "plate_pos_m": t.plate_pos_m, "plate_quat_wxyz": t.plate_quat_wxyz,
            "plate_vel_mps": t.plate_vel_mps,
        });
        serde_json::to_writer(&mut *b, &v).expect("JSON into memory");
        f.w.add_message(CH_UAV_TRUTH, t.seq as u32, t.utc_ns, t.utc_ns, b);
    }

    fn write_tick(&mut self, st: &LocoState, log_ns: u64, gap: u64) {
        let s = self.s;
        let f = self.file.as_mut().expect("a file is open");
        let seq = st.tick as u32;
        let stamp_ns = if st.state_utc_ns != 0 {
            st.state_utc_ns
        } else {
            log_ns
        };
        let b = &mut self.buf;
        cdr::imu(
            b,
            stamp_ns,
            &s.imu_frame_id,
            st.quaternion_wxyz,
            st.gyroscope_radps,
            st.accelerometer_mps2,
        );
        f.w.add_message(CH_IMU, seq, log_ns, log_ns, b);
        cdr::joint_state(
            b,
            stamp_ns,
            "",
            &SDK_JOINT_NAMES,
            &st.q_rad,
            &st.dq_radps,
            &st.tau_est_nm,
        );
        f.w.add_message(CH_JOINT_STATES, seq, log_ns, log_ns, b);
        cdr::joint_state(
            b,
            stamp_ns,
            "",
            &SDK_JOINT_NAMES,
            &st.q_target_rad,
            &[],
            &st.tau_cmd_nm,
        );
        f.w.add_message(CH_JOINT_COMMANDS, seq, log_ns, log_ns, b);
        b.clear();
        serde_json::to_writer(&mut *b, &StateJson::new(st)).expect("JSON into memory");
        f.w.add_message(CH_STATE, seq, log_ns, log_ns, b);
        // `policy_ran` stays set on the repeated shutdown states: count steps instead.
        if st.policy_ran != 0 && self.last_policy_steps != Some(st.policy_steps) {
            self.last_policy_steps = Some(st.policy_steps);
            let n = (st.obs_len as usize).min(st.obs.len());
            let p = PolicyJson {
                tick: st.tick,
                policy_steps: st.policy_steps,
                docking: st.docking,
                command: st.command,
                est_vel_mps: st.est_vel_mps,
                actions: st.actions,
                q_target_rad: st.q_target_rad,
                obs: &st.obs[..n],
            };
            b.clear();
            serde_json::to_writer(&mut *b, &p).expect("JSON into memory");
            f.w.add_message(CH_POLICY, seq, log_ns, log_ns, b);
            cdr::twist_stamped(b, stamp_ns, "base", st.est_vel_mps, [0.0; 3]);
            f.w.add_message(CH_EST_VELOCITY, seq, log_ns, log_ns, b);
        }
        f.ticks += 1;
        f.last_tick = st.tick;
        self.report.ticks_recorded += 1;
        // Once a second, and at every gap: the counts so far (a killed file keeps them too).
        if gap > 0 || log_ns >= self.last_status_ns + 1_000_000_000 {
            self.last_status_ns = log_ns;
            let r = RecorderJson {
                tick: st.tick,
                first_tick: f.first_tick,
                ticks_recorded: f.ticks,
                ticks_dropped: f.dropped,
                gaps: f.gaps,
                gap_ticks: gap,
                ticks_repeated: f.repeated,
            };
            b.clear();
            serde_json::to_writer(&mut *b, &r).expect("JSON into memory");
            f.w.add_message(CH_RECORDER, seq, log_ns, log_ns, b);
        }
        if f.chunk_started.is_none() {
            f.chunk_started = Some(Instant::now());
        }
    }

    /// Writes the chunk if it is big or old enough.
    fn maybe_flush(&mut self) -> Result<(), RecordError> {
        let Some(f) = self.file.as_mut() else {
            return Ok(());
        };
        let due = f.w.pending_bytes() >= self.s.chunk_bytes
            || f.chunk_started
                .is_some_and(|t| t.elapsed() >= self.s.chunk_interval);
        if due {
            f.w.flush_chunk().map_err(|source| RecordError::Io {
                path: f.path.display().to_string(),
                source,
            })?;
            f.chunk_started = None;
        }
        Ok(())
    }

    fn close_file(&mut self, why: &str) -> Result<(), RecordError> {
        let Some(f) = self.file.take() else {
            return Ok(());
        };
        let meta: BTreeMap<String, String> = [
            ("instance", self.s.instance.clone()),
            ("first_tick", f.first_tick.to_string()),
            ("last_tick", f.last_tick.to_string()),
            ("ticks_recorded", f.ticks.to_string()),
            ("ticks_dropped", f.dropped.to_string()),
            ("gaps", f.gaps.to_string()),
            ("ticks_repeated", f.repeated.to_string()),
            ("closed_because", why.to_owned()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_owned(), v))
        .collect();
        let messages = f.w.stats().messages;
        let bytes =
            f.w.close(&[(METADATA_RECORDER, meta)])
                .map_err(|source| RecordError::Io {
                    path: f.path.display().to_string(),
                    source,
                })?;
        tracing::info!(path = %f.path.display(), ticks = f.ticks, dropped = f.dropped, "closed ({why})");
        self.report.files.push(FileReport {
            path: f.path,
            bytes,
            messages,
            first_tick: f.first_tick,
            last_tick: f.last_tick,
            ticks_recorded: f.ticks,
            ticks_dropped: f.dropped,
            gaps: f.gaps,
            ticks_repeated: f.repeated,
        });
        Ok(())
    }
}

#[derive(Serialize)]
struct LinkJson {
    datagrams: u64,
    accepted: u64,
    wrong_length: u64,
    wrong_level: u64,
    bad_crc: u64,
    old_firmware: u64,
    non_finite: u64,
    sent: u64,
    send_errors: u64,
}

/// `/himha/state`: everything of a tick that has no standard message.
#[derive(Serialize)]
struct StateJson {
    tick: u64,
    time_ns: u64,
    state_utc_ns: u64,
    robot_tick: u32,
    mode: u8,
    mode_name: &'static str,
    docking: u8,
    lease_valid: bool,
    lease_expired: bool,
    ramp_done: bool,
    robot_ok: bool,
    dry_run: bool,
    remote_active: bool,
    trip_cause: u8,
    trip: Option<&'static str>,
    trip_joint: Option<&'static str>,
    trip_value: f32,
    trips: u32,
    state_age_s: f32,
    command: [f32; 3],
    rpy_rad: [f32; 3],
    /// Projected gravity z: −1 when level.
    gz: f32,
    foot_force: [i16; 4],
    power_w: f32,
    policy_steps: u64,
    compute_ns: u32,
    period_ns: u32,
    late_ticks: u64,
    overruns: u64,
    snapshots_dropped: u64,
    link: LinkJson,
}

/// Projected gravity z from a (w, x, y, z) quaternion: −1 = level.
pub fn gz_from_quaternion(q: [f32; 4]) -> f32 {
    1.0 - 2.0 * (q[0] * q[0] + q[3] * q[3])
}

impl StateJson {
    fn new(s: &LocoState) -> StateJson {
        StateJson {
            tick: s.tick,
            time_ns: s.time_ns,
            state_utc_ns: s.state_utc_ns,
            robot_tick: s.robot_tick,
            mode: s.mode,
            mode_name: Mode::from_u8(s.mode).map_or("?", |m| m.name()),
            docking: s.docking,
            lease_valid: s.lease_valid != 0,
            lease_expired: s.lease_expired != 0,
            ramp_done: s.ramp_done != 0,
            robot_ok: s.robot_ok != 0,
            dry_run: s.dry_run != 0,
            remote_active: s.remote_active != 0,
            trip_cause: s.trip_cause,
            trip: TripCause::from_u8(s.trip_cause).map(|c| c.name()),
            trip_joint: (s.trip_cause != 0 && s.trip_joint < 12)
                .then(|| SDK_JOINT_NAMES[s.trip_joint as usize]),
            trip_value: s.trip_value,
            trips: s.trips,
            state_age_s: s.state_age_s,
            command: s.command,
            rpy_rad: s.rpy_rad,
            gz: gz_from_quaternion(s.quaternion_wxyz),
            foot_force: s.foot_force,
            power_w: s.power_w,
            policy_steps: s.policy_steps,
            compute_ns: s.compute_ns,
            period_ns: s.period_ns,
            late_ticks: s.late_ticks,
            overruns: s.overruns,
            snapshots_dropped: s.snapshots_dropped,
            link: LinkJson {
                datagrams: s.datagrams,
                accepted: s.accepted,
                wrong_length: s.wrong_length,
                wrong_level: s.wrong_level,
                bad_crc: s.bad_crc,
                old_firmware: s.old_firmware,
                non_finite: s.non_finite,
                sent: s.sent,
                send_errors: s.send_errors,
            },
        }
    }
}

/// `/himha/policy`: one policy step.
#[derive(Serialize)]
struct PolicyJson<'a> {
    tick: u64,
    policy_steps: u64,
    docking: u8,
    command: [f32; 3],
    est_vel_mps: [f32; 3],
    actions: [f32; 12],
    q_target_rad: [f32; 12],
    obs: &'a [f32],
}

/// `/himha/recorder`: the recorder's own counts.
#[derive(Serialize)]
struct RecorderJson {
    tick: u64,
    first_tick: u64,
    ticks_recorded: u64,
    ticks_dropped: u64,
    gaps: u64,
    gap_ticks: u64,
    ticks_repeated: u64,
}

fn json_schema(title: &str, properties: serde_json::Value) -> Vec<u8> {
    let v = serde_json::json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": properties,
    });
    serde_json::to_vec_pretty(&v).expect("schema")
}

/// `/himha/truth`: a [`PlantTruth`] as JSON.
#[derive(Serialize, serde::Deserialize, Debug, Clone, PartialEq)]
pub struct TruthJson {
    pub seq: u64,
    pub utc_ns: u64,
    pub sim_time_s: f64,
    pub pos_m: [f64; 3],
    pub quat_wxyz: [f32; 4],
    pub vel_world_mps: [f32; 3],
    pub vel_body_mps: [f32; 3],
    pub ang_vel_body_radps: [f32; 3],
    pub rpy_rad: [f32; 3],
    pub tilt_rad: f32,
    pub height_m: f32,
    pub q_rad: [f32; 12],
    pub foot_force_n: [f32; 4],
    pub foot_contact: [u8; 4],
    pub falls: u32,
}

impl TruthJson {
    fn new(t: &PlantTruth) -> TruthJson {
        TruthJson {
            seq: t.seq,
            utc_ns: t.utc_ns,
            sim_time_s: t.sim_time_ns as f64 * 1e-9,
            pos_m: t.pos_m,
            quat_wxyz: t.quat_wxyz,
            vel_world_mps: t.vel_world_mps,
            vel_body_mps: t.vel_body_mps,
            ang_vel_body_radps: t.ang_vel_body_radps,
            rpy_rad: t.rpy_rad,
            tilt_rad: t.tilt_rad,
            height_m: t.height_m,
            q_rad: t.q_rad,
            foot_force_n: t.foot_force_n,
            foot_contact: t.foot_contact,
            falls: t.falls,
        }
    }
}

fn schemas() -> Vec<Schema> {
    use serde_json::json;
    let int = json!({"type": "integer"});
    let num = json!({"type": "number"});
    let boolean = json!({"type": "boolean"});
    let vec_n = |n: usize| json!({"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n});
    let text = json!({"type": ["string", "null"]});
    let obj = |pairs: &[(&str, &serde_json::Value)]| -> serde_json::Value {
        serde_json::Value::Object(
            pairs
                .iter()
                .map(|(k, v)| ((*k).to_owned(), (*v).clone()))
                .collect(),
        )
    };
    let counters = [
        "datagrams",
        "accepted",
        "wrong_length",
        "wrong_level",
        "bad_crc",
        "old_firmware",
        "non_finite",
        "sent",
        "send_errors",
    ];
    let link = json!({"type": "object", "properties": obj(&counters.map(|k| (k, &int)))});
    let (s3, s4, string) = (vec_n(3), vec_n(4), json!({"type": "string"}));
    let state = obj(&[
        ("tick", &int),
        ("time_ns", &int),
        ("state_utc_ns", &int),
        ("robot_tick", &int),
        ("mode", &int),
        ("mode_name", &string),
        ("docking", &int),
        ("lease_valid", &boolean),
        ("lease_expired", &boolean),
        ("ramp_done", &boolean),
        ("robot_ok", &boolean),
        ("dry_run", &boolean),
        ("remote_active", &boolean),
        ("trip_cause", &int),
        ("trip", &text),
        ("trip_joint", &text),
        ("trip_value", &num),
        ("trips", &int),
        ("state_age_s", &num),
        ("command", &s3),
        ("rpy_rad", &s3),
        ("gz", &num),
        ("foot_force", &s4),
        ("power_w", &num),
        ("policy_steps", &int),
        ("compute_ns", &int),
        ("period_ns", &int),
        ("late_ticks", &int),
        ("overruns", &int),
        ("snapshots_dropped", &int),
        ("link", &link),
    ]);
    let policy = json!({
        "tick": int, "policy_steps": int, "docking": int, "command": vec_n(3),
        "est_vel_mps": vec_n(3), "actions": vec_n(12), "q_target_rad": vec_n(12),
        "obs": {"type": "array", "items": {"type": "number"}},
    });
    let recorder = json!({
        "tick": int, "first_tick": int, "ticks_recorded": int, "ticks_dropped": int,
        "gaps": int, "gap_ticks": int, "ticks_repeated": int,
    });
    let truth = json!({
        "seq": int, "utc_ns": int, "sim_time_s": num, "pos_m": vec_n(3), "quat_wxyz": vec_n(4),
        "vel_world_mps": vec_n(3), "vel_body_mps": vec_n(3), "ang_vel_body_radps": vec_n(3),
        "rpy_rad": vec_n(3), "tilt_rad": num, "height_m": num, "q_rad": vec_n(12),
        "foot_force_n": vec_n(4), "foot_contact": vec_n(4), "falls": int,
    });
    let uav_truth = json!({
        "seq": int, "utc_ns": int, "sim_time_s": num, "pos_m": vec_n(3), "quat_wxyz": vec_n(4),
        "vel_world_mps": vec_n(3), "ang_vel_body_radps": vec_n(3),
        "rotor_speed_radps": vec_n(4), "command": vec_n(4), "feet": vec_n(4), "frame": int,
        "plate_pos_m": vec_n(3), "plate_quat_wxyz": vec_n(4), "plate_vel_mps": vec_n(3),
    });
    let ros = |id, name: &str, text: String| Schema {
        id,
        name: name.to_owned(),
        encoding: "ros2msg".into(),
        data: text.into_bytes(),
    };
    let js = |id, name: &str, props| Schema {
        id,
        name: name.to_owned(),
        encoding: "jsonschema".into(),
        data: json_schema(name, props),
    };
    vec![
        ros(1, "sensor_msgs/msg/Imu", cdr::imu_schema()),
        ros(2, "sensor_msgs/msg/JointState", cdr::joint_state_schema()),
        ros(
            3,
            "geometry_msgs/msg/TwistStamped",
            cdr::twist_stamped_schema(),
        ),
        js(4, "himha.State", state),
        js(5, "himha.PolicyStep", policy),
        js(6, "himha.Recorder", recorder),
        js(7, "himha.PlantTruth", truth),
        js(8, "himha.UavTruth", uav_truth),
    ]
}

fn channels(s: &RecorderSettings) -> Vec<Channel> {
    let meta = |pairs: &[(&str, String)]| -> BTreeMap<String, String> {
        pairs
            .iter()
            .map(|(k, v)| ((*k).to_owned(), v.clone()))
            .collect()
    };
    let list = |v: &[f32]| {
        v.iter()
            .map(|x| x.to_string())
            .collect::<Vec<_>>()
            .join(",")
    };
    let ch = |id, schema_id, topic: &str, enc: &str, metadata| Channel {
        id,
        schema_id,
        topic: topic.to_owned(),
        message_encoding: enc.to_owned(),
        metadata,
    };
    vec![
        ch(CH_IMU, 1, TOPIC_IMU, "cdr", BTreeMap::new()),
        ch(
            CH_JOINT_STATES,
            2,
            TOPIC_JOINT_STATES,
            "cdr",
            meta(&[("order", "sdk".into())]),
        ),
        ch(
            CH_JOINT_COMMANDS,
            2,
            TOPIC_JOINT_COMMANDS,
            "cdr",
            meta(&[
                ("order", "sdk".into()),
                ("position", "q_target_rad".into()),
                ("effort", "tau_cmd_nm (feed-forward torque sent)".into()),
                ("effort_limit_nm", list(&s.torque_limit_nm)),
            ]),
        ),
        ch(
            CH_STATE,
            4,
            TOPIC_STATE,
            "json",
            meta(&[
                ("instance", s.instance.clone()),
                ("rate_hz", s.rate_hz.to_string()),
            ]),
        ),
        ch(CH_POLICY, 5, TOPIC_POLICY, "json", BTreeMap::new()),
        ch(
            CH_EST_VELOCITY,
            3,
            TOPIC_EST_VELOCITY,
            "cdr",
            BTreeMap::new(),
        ),
        ch(CH_RECORDER, 6, TOPIC_RECORDER, "json", BTreeMap::new()),
        ch(
            CH_TRUTH,
            7,
            TOPIC_TRUTH,
            "json",
            meta(&[(
                "frame",
                "trunk origin; vel_body_mps in the trunk frame".into(),
            )]),
        ),
        ch(
            CH_UAV_TRUTH,
            8,
            TOPIC_UAV_TRUTH,
            "json",
            meta(&[(
                "frame",
                "UAV centre of mass, world frame; plate top centre; feet 0 nothing 1 plate 2 ground 3 robot".into(),
            )]),
        ),
    ]
}

fn utc_now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// `20250612T143015.123Z` for a time in ns since the Unix epoch (UTC, sortable, no colons).
pub fn utc_file_stamp(ns: u64) -> String {
    let secs = ns / 1_000_000_000;
    let ms = (ns / 1_000_000) % 1000;
    let days = (secs / 86400) as i64;
    let rem = secs % 86400;
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}{month:02}{day:02}T{:02}{:02}{:02}.{ms:03}Z",
        rem / 3600,
        (rem / 60) % 60,
        rem % 60
    )
}

/// The recording files in `dir`, oldest first (names sort by start time).
pub fn recordings_in(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    v.sort();
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_stamps_are_utc_civil_dates() {
        assert_eq!(utc_file_stamp(0), "19700101T000000.000Z");
        // 2024-02-29 23:59:58.5 UTC (a leap day).
        assert_eq!(
            utc_file_stamp(1_709_251_198_500_000_000),
            "20240229T235958.500Z"
        );
    }

    #[test]
    fn level_torso_has_gz_minus_one() {
        assert_eq!(gz_from_quaternion([1.0, 0.0, 0.0, 0.0]), -1.0);
        // 90° roll: gravity lies in the body's y axis.
        let h = std::f32::consts::FRAC_1_SQRT_2;
        assert!(gz_from_quaternion([h, h, 0.0, 0.0]).abs() < 1e-6);
        // Yaw alone does not tilt.
        assert!((gz_from_quaternion([h, 0.0, 0.0, h]) + 1.0).abs() < 1e-6);
    }
}
