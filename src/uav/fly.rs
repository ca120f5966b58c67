//! `himha uav fly`: the only thing that flies the simulated UAV. It reaches himha only over
//! the zenoh link (Imu, TwistStamped and docking status in; docking requests out, refreshed
//! while it wants docking, cancelled after landing or on abort) and its own sensors and rotors
//! over the UAV's iceoryx2 instance (`himha/<instance>-uav/...`, made by the plant). It runs
//! the [`Pilot`] at a fixed rate to absolute deadlines.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use serde::Serialize;
use zenoh::Wait;
use zenoh::handlers::RingChannel;
use zenoh::qos::{CongestionControl, Priority};

use crate::ipc::service as ipcsvc;
use crate::ipc::types::{UavDetection, UavMotors, UavOdometry, detection};
use crate::link::cdr::{self, Imu, TwistStamped};
use crate::link::status::DockingStatus;
use crate::link::{LinkError, utc_now_ns, zconf};
use crate::uav::phase::{Phase, Transition};
use crate::uav::pilot::{Pilot, PilotParams, RobotMode, RobotStatus};

#[derive(Debug, thiserror::Error)]
pub enum FlyError {
    #[error(transparent)]
    Link(#[from] LinkError),
    #[error(transparent)]
    Ipc(#[from] ipcsvc::IpcError),
    #[error(
        "no UAV sensors on the iceoryx2 instance {0:?} within {1:?} (is the plant running with a UAV?)"
    )]
    NoSensors(String, Duration),
}

#[derive(Debug, Clone)]
pub struct FlyOptions {
    pub connect: Vec<String>,
    pub zenoh_config: Option<PathBuf>,
    pub imu_key: String,
    pub velocity_key: String,
    pub status_key: String,
    pub request_key: String,
    /// The UAV's own iceoryx2 instance ([`ipcsvc::uav_instance`]).
    pub uav_instance: String,
    pub params: PilotParams,
    pub rate_hz: f64,
    /// Docking requests per second while docking is wanted.
    pub refresh_hz: f64,
    /// The flight ends after this long in the air (outcome `timeout`).
    pub duration: Duration,
    /// Take off only once the robot's status says it walks (or docks).
    pub wait_for_walking: bool,
    /// Give up waiting for that after this long.
    pub wait_limit: Duration,
    /// After landing (rotors stopped), keep the rotors stopped this long before leaving.
    pub after_landed: Duration,
}

/// How many of each message came and went.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct FlyCounts {
    pub imu_received: u64,
    pub velocity_received: u64,
    pub status_received: u64,
    pub malformed: u64,
    pub requests_sent: u64,
    pub requests_on: u64,
    pub requests_off: u64,
    pub odometry_received: u64,
    pub markers_received: u64,
    pub robot_detections_received: u64,
    pub motor_commands_sent: u64,
    pub late_ticks: u64,
}

/// What the client did, for the summary.
#[derive(Debug, Clone, Serialize)]
pub struct FlyReport {
    /// landed, aborted (gave up), timeout, no_takeoff, stopped
    pub outcome: String,
    pub controller: &'static str,
    pub velocity_feed: bool,
    /// UTC of the first control tick (take-off), ns.
    pub takeoff_utc_ns: Option<u64>,
    /// Phase changes, seconds after take-off.
    pub transitions: Vec<Transition>,
    pub counts: FlyCounts,
    /// The Safety Period's two terms when the descent began.
    pub safety_at_landing: Option<crate::uav::safety::SafetyState>,
    pub params: PilotParams,
}

fn zerr(e: impl std::fmt::Display) -> LinkError {
    LinkError::Open(e.to_string())
}

/// Flies until landed (plus `after_landed`), given up, `duration` or `stop()`.
pub fn fly(o: &FlyOptions, stop: &dyn Fn() -> bool) -> Result<FlyReport, FlyError> {
    let zcfg = zconf::build(&zconf::ZenohSettings {
        mode: "peer",
        listen: &[],
        connect: &o.connect,
        multicast_scouting: false,
        gossip: false,
        file: o.zenoh_config.as_deref(),
    })?;
    let session = zenoh::open(zcfg).wait().map_err(zerr)?;
    let sub = |key: &str| {
        session
            .declare_subscriber(key.to_owned())
            .with(RingChannel::new(64))
            .wait()
            .map_err(|e| LinkError::Declare {
                key: key.to_owned(),
                message: e.to_string(),
            })
    };
    let imu_sub = sub(&o.imu_key)?;
    let vel_sub = sub(&o.velocity_key)?;
    let status_sub = sub(&o.status_key)?;
    let requests = session
        .declare_publisher(o.request_key.clone())
        .congestion_control(CongestionControl::Block)
        .priority(Priority::InteractiveHigh)
        .express(true)
        .wait()
        .map_err(|e| LinkError::Declare {
            key: o.request_key.clone(),
            message: e.to_string(),
        })?;

    let inst = &o.uav_instance;
    let node = ipcsvc::node(inst, &format!("himha_uav_fly_{}", std::process::id()))?;
    let motors = ipcsvc::uav_publisher::<UavMotors>(&node, inst, "motors")?;
    let wait_for = Duration::from_secs(20);
    let opened = Instant::now();
    let (odometry, detections) = loop {
        let odo = ipcsvc::uav_subscriber::<UavOdometry>(&node, inst, "odometry", 64)?;
        let det = ipcsvc::uav_subscriber::<UavDetection>(&node, inst, "detection", 64)?;
        if let (Some(a), Some(b)) = (odo, det) {
            break (a, b);
        }
        if opened.elapsed() > wait_for || stop() {
            return Err(FlyError::NoSensors(inst.clone(), wait_for));
        }
        std::thread::sleep(Duration::from_millis(100));
    };

    let mut pilot = Pilot::new(o.params);
    let mut c = FlyCounts::default();
    let period = Duration::from_secs_f64(1.0 / o.rate_hz.max(1.0));
    let refresh = Duration::from_secs_f64(1.0 / o.refresh_hz.max(0.5));
    let mut deadline = Instant::now();
    let mut started: Option<(Instant, u64)> = None;
    let waiting_since = Instant::now();
    let mut next_request = Instant::now();
    let mut wanted = false;
    let mut offs_left = 0u32;
    let mut landed_at: Option<Instant> = None;
    let mut seq = 0u64;
    let mut safety_at_landing = None;
    let send_request = |v: bool, c: &mut FlyCounts| match requests.put(cdr::encode_bool(v)).wait() {
        Ok(()) => {
            c.requests_sent += 1;
            if v {
                c.requests_on += 1;
            } else {
                c.requests_off += 1;
            }
        }
        Err(e) => tracing::warn!("docking request: {e}"),
    };
    let outcome = loop {
        deadline += period;
        let now = Instant::now();
        match deadline.checked_duration_since(now) {
            Some(d) => std::thread::sleep(d),
            None => {
                c.late_ticks += 1;
                if now - deadline > 4 * period {
                    deadline = now;
                }
            }
        }
        if stop() {
            break "stopped";
        }
        let now = Instant::now();
        let now_ns = utc_now_ns();
        while let Ok(Some(s)) = odometry.receive() {
            let m = *s.payload();
            c.odometry_received += 1;
            pilot.on_odometry(
                m.utc_ns,
                m.pos_m,
                m.quat_wxyz,
                m.vel_world_mps,
                m.ang_vel_body_radps,
            );
        }
        while let Ok(Some(s)) = detections.receive() {
            let d = *s.payload();
            if d.kind == detection::MARKER {
                c.markers_received += 1;
                pilot.on_marker(d.capture_utc_ns, d.rel_pos_body_m, d.rel_yaw_rad);
            } else if d.kind == detection::ROBOT {
                c.robot_detections_received += 1;
                pilot.on_robot_detection(d.capture_utc_ns, d.rel_pos_body_m);
            }
        }
        while let Ok(Some(sample)) = imu_sub.try_recv() {
            match Imu::decode(&sample.payload().to_bytes()) {
                Ok(m) => {
                    c.imu_received += 1;
                    let [x, y, z, w] = m.orientation_xyzw;
                    pilot.on_robot_imu(m.stamp.utc_ns(), [w, x, y, z], m.angular_velocity_radps);
                }
                Err(_) => c.malformed += 1,
            }
        }
        while let Ok(Some(sample)) = vel_sub.try_recv() {
            match TwistStamped::decode(&sample.payload().to_bytes()) {
                Ok(m) => {
                    c.velocity_received += 1;
                    pilot.on_robot_velocity(m.stamp.utc_ns(), m.linear_mps);
                }
                Err(_) => c.malformed += 1,
            }
        }
        while let Ok(Some(sample)) = status_sub.try_recv() {
            match DockingStatus::decode(&sample.payload().to_bytes()) {
                Ok(st) => {
                    c.status_received += 1;
                    pilot.on_status(RobotStatus {
                        received_ns: now_ns,
                        service: st.service,
                        mode: RobotMode::from_name(&st.mode),
                        docking: st.docking,
                        held_by_operator: st.held_by_operator,
                    });
                    if started.is_none() && matches!(st.mode.as_str(), "Locomotion" | "Docking") {
                        started = Some((now, now_ns));
                    }
                }
                Err(_) => c.malformed += 1,
            }
        }
        if started.is_none() && !o.wait_for_walking {
            started = Some((now, now_ns));
        }
        let Some((t0, _)) = started else {
            if waiting_since.elapsed() > o.wait_limit {
                break "no_takeoff";
            }
            continue;
        };
        let out = pilot.tick(now_ns);
        seq += 1;
        let _ = motors.send_copy(UavMotors {
            seq,
            utc_ns: now_ns,
            command: out.motors.map(|m| m as f32),
        });
        c.motor_commands_sent += 1;
        if let Some(tr) = out.transition {
            tracing::info!(
                "uav: {:?} at {:.2} s{}",
                tr.to,
                tr.t_s,
                tr.abort
                    .map_or(String::new(), |a| format!(" (abort: {a:?})"))
            );
            if tr.to == Phase::Landing {
                safety_at_landing = Some(out.safety);
            }
        }
        // Docking wanted over the plate; cancelled (a few times, a lost one must not leave the
        // robot docked) when that ends.
        if out.want_docking {
            if !wanted || now >= next_request {
                send_request(true, &mut c);
                next_request = now + refresh;
            }
        } else if wanted {
            offs_left = 3;
            next_request = now;
        }
        wanted = out.want_docking;
        if !wanted && offs_left > 0 && now >= next_request {
            send_request(false, &mut c);
            offs_left -= 1;
            next_request = now + Duration::from_millis(100);
        }
        match out.phase {
            Phase::Landed => {
                let at = *landed_at.get_or_insert(now);
                if now - at >= o.after_landed && offs_left == 0 {
                    break "landed";
                }
            }
            Phase::GaveUp if offs_left == 0 => break "aborted",
            _ => {}
        }
        if now - t0 > o.duration {
            break "timeout";
        }
    };
    if wanted || offs_left > 0 {
        send_request(false, &mut c);
    }
    Ok(FlyReport {
        outcome: outcome.into(),
        controller: o.params.law.name(),
        velocity_feed: o.params.velocity_feed,
        takeoff_utc_ns: started.map(|s| s.1),
        transitions: pilot.transitions().to_vec(),
        counts: c,
        safety_at_landing,
        params: o.params,
    })
}
