//! The run summary as JSON (`himha sim --summary-json FILE`), for scripts and checks.

use serde_json::{Value, json};

use himha::config::Config;
use himha::control::TripCause;
use himha::control::service::RunSummary;
use himha::control::stats::Percentiles;
use himha::control::timing::Floor;
use himha::plant::{EstimateErrorSummary, PlantStatus, TruthSummary};

use crate::cli::status::mode_name;

fn pct(p: &Percentiles) -> Value {
    serde_json::to_value(p).unwrap_or(Value::Null)
}

pub fn run_json(
    s: &RunSummary,
    cfg: &Config,
    plant: &str,
    ps: &PlantStatus,
    truth: Option<&TruthSummary>,
    estimate: Option<&EstimateErrorSummary>,
    floor: Option<&Floor>,
) -> Value {
    let c = &s.counters;
    let l = &s.last;
    let end_s = c.ticks as f64 * s.nominal_period_us * 1e-6;
    let modes: Vec<Value> = s
        .modes
        .iter()
        .enumerate()
        .map(|(k, (t, m))| {
            let until = s.modes.get(k + 1).map_or(end_s.max(*t), |n| n.0);
            json!({"mode": m.name(), "from_s": t, "for_s": until - t})
        })
        .collect();
    let trips: Vec<Value> = s
        .trips
        .iter()
        .map(|t| json!({"time_s": t.time_s, "cause": t.cause, "joint": t.joint, "value": t.value}))
        .collect();
    json!({
        "plant": {
            "physics": cfg.plant.physics,
            "scene": (cfg.plant.physics == himha::config::PlantPhysics::Mujoco)
                .then(|| cfg.plant.mujoco.scene.clone()),
            "scene_extent": (cfg.plant.physics == himha::config::PlantPhysics::Mujoco)
                .then(|| cfg.plant.mujoco.scene.parse::<himha::scene::Scene>().ok())
                .flatten()
                .and_then(|s| s.extent()),
            "describe": plant,
            "commands": ps.commands,
            "replies": ps.replies,
            "rejected_commands": ps.rejected_commands,
            "dropped": ps.dropped,
            "physics_steps": ps.physics_steps,
            "physics_step_us": if ps.physics_steps > 0 {
                ps.physics_ns as f64 / ps.physics_steps as f64 / 1e3
            } else { 0.0 },
            "sim_time_s": ps.time_s,
            "pauses": ps.pauses,
            "paused_s": ps.paused_s,
        },
        "loop": {
            "rate_hz": 1e6 / s.nominal_period_us,
            "ticks": c.ticks,
            "late_ticks": c.late_ticks,
            "overruns": c.overruns,
            "snapshots_dropped": c.snapshots_dropped,
            "arrivals_dropped": c.arrivals_dropped,
            "timings_dropped": c.timings_dropped,
            "ipc_wakeups": s.ipc_wakeups,
            "compute": pct(&s.compute),
            "period": pct(&s.period),
            "jitter": pct(&s.jitter),
            "timing": s.timing,
            "measure_cost": s.measure_cost,
            "floor": floor,
            "realtime_refused": s.realtime_notes,
        },
        "robot_link": {
            "datagrams": l.datagrams, "accepted": l.accepted, "wrong_length": l.wrong_length,
            "wrong_level": l.wrong_level, "bad_crc": l.bad_crc, "non_finite": l.non_finite, "bad_quaternion": l.bad_quaternion,
            "old_firmware": l.old_firmware, "sent": l.sent, "send_errors": l.send_errors,
        },
        "policy": {
            "steps": l.policy_steps,
            "with_docking": s.contract.with_docking,
            "last_est_vel_mps": l.est_vel_mps,
        },
        "requests": s.requests,
        "modes": modes,
        "final_mode": mode_name(l.mode),
        "trip_latched": TripCause::from_u8(l.trip_cause).map(|c| c.name()),
        "trips": trips,
        "events": s.events,
        "ground_truth": truth,
        "velocity_estimate_error": estimate,
    })
}
