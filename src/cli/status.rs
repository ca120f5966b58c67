//! `himha status`: the running service's state, once or watched.

use std::time::{Duration, Instant};

use anyhow::Result;
use serde_json::json;

use himha::control::timing::{TimingSummary, latest_timing, receive_latest, timing_subscriber};
use himha::control::{Mode, TripCause, signals};
use himha::ipc::service::{self as ipcsvc, IpcError};
use himha::ipc::types::LocoState;
use himha::robot::joints::SDK_JOINT_NAMES;

pub fn mode_name(m: u8) -> &'static str {
    Mode::from_u8(m).map_or("?", |m| m.name())
}

pub fn state_json(s: &LocoState) -> serde_json::Value {
    let trip = TripCause::from_u8(s.trip_cause).map(|c| c.name());
    let mut v = json!({
        "tick": s.tick,
        "time_s": s.time_ns as f64 * 1e-9,
        "mode": mode_name(s.mode),
        "docking": s.docking,
        "lease_valid": s.lease_valid != 0,
        "lease_expired": s.lease_expired != 0,
        "ramp_done": s.ramp_done != 0,
        "robot_ok": s.robot_ok != 0,
        "state_age_ms": s.state_age_s * 1e3,
        "dry_run": s.dry_run != 0,
        "trip": trip,
        "trip_joint": (s.trip_joint < 12).then(|| SDK_JOINT_NAMES[s.trip_joint as usize]),
        "trip_value": s.trip_value,
        "trips": s.trips,
        "command": s.command,
        "est_vel_mps": s.est_vel_mps,
        "quaternion_wxyz": s.quaternion_wxyz,
        "gyroscope_radps": s.gyroscope_radps,
        "rpy_rad": s.rpy_rad,
        "q_rad": s.q_rad,
        "dq_radps": s.dq_radps,
        "tau_est_nm": s.tau_est_nm,
        "q_target_rad": s.q_target_rad,
        "tau_cmd_nm": s.tau_cmd_nm,
        "policy_steps": s.policy_steps,
        "obs_docking_signal": if s.obs_len >= 46 { Some(s.obs[45]) } else { None },
        "power_w": s.power_w,
        "loop": {"late_ticks": s.late_ticks, "overruns": s.overruns, "compute_us": s.compute_ns as f64 / 1e3,
                 "period_us": s.period_ns as f64 / 1e3, "snapshots_dropped": s.snapshots_dropped},
        "link": {"datagrams": s.datagrams, "accepted": s.accepted, "wrong_length": s.wrong_length,
                 "wrong_level": s.wrong_level, "bad_crc": s.bad_crc, "old_firmware": s.old_firmware,
                 "non_finite": s.non_finite, "bad_quaternion": s.bad_quaternion, "sent": s.sent, "send_errors": s.send_errors},
    });
    // A second object: one `json!` of everything exceeds the macro's recursion limit.
    let authority = json!({
        "uav_held": s.uav_held != 0,
        "requests": {"uav_refused_held": s.uav_refused, "stale": s.requests_stale, "delayed": s.requests_delayed},
        "stale_obs": s.stale_obs,
    });
    if let (Some(v), serde_json::Value::Object(more)) = (v.as_object_mut(), authority) {
        v.extend(more);
    }
    v["link"]["bad_velocity"] = json!(s.bad_velocity);
    v["link"]["bad_frame_run"] = json!(s.bad_frame_run);
    v["link"]["floods"] = json!(s.floods);
    v
}

pub fn status_line(s: &LocoState) -> String {
    let trip = TripCause::from_u8(s.trip_cause)
        .map(|c| format!("  TRIP {} (latched)", c.name()))
        .unwrap_or_default();
    let held = if s.uav_held != 0 {
        "  UAV held off"
    } else {
        ""
    };
    let lease = if s.docking != 0 {
        if s.lease_valid != 0 {
            " lease ok"
        } else {
            " lease EXPIRED (holding, zero velocity)"
        }
    } else {
        ""
    };
    format!(
        "mode {:<10} D={}{lease} robot {} cmd [{:+.2} {:+.2} {:+.2}] est_vel [{:+.2} {:+.2} {:+.2}] m/s  rpy [{:+.3} {:+.3}] rad  steps {}  late {}{trip}{held}",
        mode_name(s.mode),
        s.docking,
        if s.robot_ok != 0 { "ok" } else { "SILENT" },
        s.command[0],
        s.command[1],
        s.command[2],
        s.est_vel_mps[0],
        s.est_vel_mps[1],
        s.est_vel_mps[2],
        s.rpy_rad[0],
        s.rpy_rad[1],
        s.policy_steps,
        s.late_ticks,
    )
}

/// Where the loop's time goes since the service started, in one line.
pub fn timing_line(t: &TimingSummary) -> String {
    let (p, o) = (&t.policy_ticks, &t.other_ticks);
    format!(
        "time per tick (p50/p99 us): policy ticks wall {:.1}/{:.1} cpu {:.1}/{:.1} (policy step {:.1}/{:.1}); other ticks wall {:.1}/{:.1} cpu {:.1}/{:.1}; woke late {:.1}/{:.1}",
        p.wall.p50_us,
        p.wall.p99_us,
        p.cpu.p50_us,
        p.cpu.p99_us,
        p.policy_step.p50_us,
        p.policy_step.p99_us,
        o.wall.p50_us,
        o.wall.p99_us,
        o.cpu.p50_us,
        o.cpu.p99_us,
        t.lateness.p50_us,
        t.lateness.p99_us,
    )
}

pub fn status(instance: &str, as_json: bool, watch: bool) -> Result<i32> {
    if !watch {
        let s = ipcsvc::latest_state(instance, Duration::from_millis(500))?;
        // Published once a second; a new reader gets the newest at once.
        let timing = latest_timing(instance, Duration::from_millis(100))?.map(|m| m.summary());
        if as_json {
            let mut v = state_json(&s);
            v["timing"] = serde_json::to_value(&timing)?;
            println!("{}", serde_json::to_string_pretty(&v)?);
        } else {
            println!("{}", status_line(&s));
            if let Some(t) = &timing {
                println!("{}", timing_line(t));
            }
        }
        return Ok(0);
    }
    signals::install();
    let node = ipcsvc::node(instance, &format!("himha_watch_{}", std::process::id()))?;
    let sub = ipcsvc::state_subscriber(&node, instance, 8)?;
    // The service publishes its timing once a second, from its first second on.
    let mut timing_sub = None;
    let mut timing: Option<TimingSummary> = None;
    let mut last_print = Instant::now() - Duration::from_secs(1);
    let mut last_seen = Instant::now();
    while !signals::received() {
        let mut latest = None;
        while let Some(s) = sub.receive().map_err(|e| anyhow::anyhow!("{e}"))? {
            latest = Some(*s.payload());
        }
        if timing_sub.is_none() {
            timing_sub = timing_subscriber(&node, instance)?;
        }
        let new_timing = match &timing_sub {
            Some(t) => receive_latest(t)?.map(|m| m.summary()),
            None => None,
        };
        if let Some(t) = new_timing {
            if !as_json {
                println!("{}", timing_line(&t));
            }
            timing = Some(t);
        }
        if let Some(s) = latest {
            last_seen = Instant::now();
            if last_print.elapsed() >= Duration::from_millis(200) {
                last_print = Instant::now();
                if as_json {
                    let mut v = state_json(&s);
                    v["timing"] = serde_json::to_value(&timing)?;
                    println!("{}", serde_json::to_string(&v)?);
                } else {
                    println!("{}", status_line(&s));
                }
            }
        } else if last_seen.elapsed() > Duration::from_secs(2) {
            return Err(IpcError::NoService(instance.to_owned()).into());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    Ok(0)
}
