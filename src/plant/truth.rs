//! The plant's ground truth (what really happens to the trunk and the feet) and the statistics
//! a run summary reports of it.

use serde::Serialize;

use crate::plant::Scene;
use crate::robot::wire::NUM_JOINTS;

/// A fall: the trunk's up axis more than this far from vertical (the supervisor's own roll /
/// pitch limits are tighter, 0.8 rad by default, so a trip comes first).
pub const FALL_TILT_RAD: f64 = 1.0;
/// A fall is over once the tilt is back below this.
const FALL_REARM_RAD: f64 = 0.5;
/// A foot touches the ground above this normal force.
pub const CONTACT_FORCE_N: f64 = 1.0;

/// The true state of the robot at one instant.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct GroundTruth {
    /// Simulated time, s.
    pub time_s: f64,
    /// Trunk origin, world frame, m.
    pub pos_m: [f64; 3],
    pub quat_wxyz: [f64; 4],
    pub vel_world_mps: [f64; 3],
    /// The trunk's linear velocity in its own frame: what the policy estimates.
    pub vel_body_mps: [f64; 3],
    pub ang_vel_body_radps: [f64; 3],
    pub rpy_rad: [f64; 3],
    /// Angle between the trunk's up axis and the world's, rad.
    pub tilt_rad: f64,
    /// Trunk origin above the terrain under it, m.
    pub height_m: f64,
    pub q_rad: [f64; NUM_JOINTS],
    /// Normal force on each foot (FR, FL, RR, RL), N.
    pub foot_force_n: [f64; 4],
}

impl GroundTruth {
    pub fn contacts(&self) -> [bool; 4] {
        self.foot_force_n.map(|f| f > CONTACT_FORCE_N)
    }
}

/// Running statistics of the ground truth over a run.
#[derive(Debug, Clone, Default)]
pub struct TruthStats {
    first: Option<GroundTruth>,
    last: GroundTruth,
    path_m: f64,
    max_x_m: f64,
    heights: Vec<f32>,
    roll: Vec<f32>,
    pitch: Vec<f32>,
    falls: u32,
    first_fall_s: Option<f64>,
    fallen: bool,
}

/// Percentiles of one quantity.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Spread {
    pub min: f64,
    pub p5: f64,
    pub p50: f64,
    pub p95: f64,
    pub max: f64,
    pub mean: f64,
    pub last: f64,
}

impl Spread {
    fn of(v: &[f32]) -> Spread {
        if v.is_empty() {
            return Spread::default();
        }
        let mut s = v.to_vec();
        s.sort_by(f32::total_cmp);
        let at = |p: f64| s[((s.len() - 1) as f64 * p).round() as usize] as f64;
        Spread {
            min: s[0] as f64,
            p5: at(0.05),
            p50: at(0.5),
            p95: at(0.95),
            max: s[s.len() - 1] as f64,
            mean: v.iter().map(|x| *x as f64).sum::<f64>() / v.len() as f64,
            last: v[v.len() - 1] as f64,
        }
    }
}

/// What the summary says of the ground truth.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct TruthSummary {
    pub scene: String,
    pub duration_s: f64,
    pub samples: usize,
    pub start_m: [f64; 3],
    pub end_m: [f64; 3],
    /// Straight-line horizontal distance from start to end, m.
    pub displacement_m: f64,
    /// Horizontal path length, m.
    pub distance_travelled_m: f64,
    pub max_forward_m: f64,
    /// The track level reached (0-based), on a scene with levels.
    pub level_reached: Option<u32>,
    pub base_height_m: Spread,
    pub roll_rad: Spread,
    pub pitch_rad: Spread,
    pub falls: u32,
    pub first_fall_s: Option<f64>,
}

impl TruthStats {
    /// Adds one sample (the plant takes one every few milliseconds).
    pub fn add(&mut self, t: &GroundTruth) {
        let first = *self.first.get_or_insert(*t);
        if self.heights.is_empty() {
            self.max_x_m = t.pos_m[0] - first.pos_m[0];
        } else {
            let (dx, dy) = (
                t.pos_m[0] - self.last.pos_m[0],
                t.pos_m[1] - self.last.pos_m[1],
            );
            self.path_m += (dx * dx + dy * dy).sqrt();
        }
        self.max_x_m = self.max_x_m.max(t.pos_m[0] - first.pos_m[0]);
        self.heights.push(t.height_m as f32);
        self.roll.push(t.rpy_rad[0] as f32);
        self.pitch.push(t.rpy_rad[1] as f32);
        if !self.fallen && t.tilt_rad > FALL_TILT_RAD {
            self.fallen = true;
            self.falls += 1;
            self.first_fall_s.get_or_insert(t.time_s);
        } else if self.fallen && t.tilt_rad < FALL_REARM_RAD {
            self.fallen = false;
        }
        self.last = *t;
    }

    pub fn falls(&self) -> u32 {
        self.falls
    }

    pub fn summary(&self, scene: Option<&Scene>) -> TruthSummary {
        let first = self.first.unwrap_or_default();
        let last = self.last;
        let (dx, dy) = (
            last.pos_m[0] - first.pos_m[0],
            last.pos_m[1] - first.pos_m[1],
        );
        TruthSummary {
            scene: scene.map(|s| s.to_string()).unwrap_or_default(),
            duration_s: last.time_s - first.time_s,
            samples: self.heights.len(),
            start_m: first.pos_m,
            end_m: last.pos_m,
            displacement_m: (dx * dx + dy * dy).sqrt(),
            distance_travelled_m: self.path_m,
            max_forward_m: self.max_x_m,
            level_reached: scene.and_then(|s| s.level_at(first.pos_m[0] + self.max_x_m)),
            base_height_m: Spread::of(&self.heights),
            roll_rad: Spread::of(&self.roll),
            pitch_rad: Spread::of(&self.pitch),
            falls: self.falls,
            first_fall_s: self.first_fall_s,
        }
    }
}

impl std::fmt::Display for TruthSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let h = &self.base_height_m;
        writeln!(
            f,
            "ground truth ({}, {:.1} s): displacement {:.2} m, path {:.2} m, furthest {:+.2} m{}",
            self.scene,
            self.duration_s,
            self.displacement_m,
            self.distance_travelled_m,
            self.max_forward_m,
            self.level_reached
                .map(|l| format!(", level {} of 10", l + 1))
                .unwrap_or_default()
        )?;
        writeln!(
            f,
            "  base height {:.3} m now (min {:.3}, p50 {:.3}, max {:.3}); |roll| max {:.1}°, |pitch| max {:.1}°",
            h.last,
            h.min,
            h.p50,
            h.max,
            self.roll_rad
                .min
                .abs()
                .max(self.roll_rad.max.abs())
                .to_degrees(),
            self.pitch_rad
                .min
                .abs()
                .max(self.pitch_rad.max.abs())
                .to_degrees(),
        )?;
        write!(
            f,
            "  falls: {}{}",
            self.falls,
            self.first_fall_s
                .map(|t| format!(" (first at {t:.2} s)"))
                .unwrap_or_default()
        )
    }
}

/// The policy's velocity estimate against the true body-frame velocity, over the policy steps
/// of a run (Locomotion and Docking).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EstimateError {
    pub pairs: u64,
    sum_sq: [f64; 3],
}

/// What a summary says of the estimate's error.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct EstimateErrorSummary {
    pub pairs: u64,
    /// RMS of estimate − truth per axis (x forward, y left, z up), m/s.
    pub rms_mps: [f64; 3],
    /// RMS of the horizontal error vector, m/s (what the UAV's landing prediction uses).
    pub rms_xy_mps: f64,
}

impl EstimateError {
    pub fn add(&mut self, est_mps: [f64; 3], truth_mps: [f64; 3]) {
        for k in 0..3 {
            let e = est_mps[k] - truth_mps[k];
            self.sum_sq[k] += e * e;
        }
        self.pairs += 1;
    }

    pub fn summary(&self) -> Option<EstimateErrorSummary> {
        (self.pairs > 0).then(|| {
            let n = self.pairs as f64;
            EstimateErrorSummary {
                pairs: self.pairs,
                rms_mps: self.sum_sq.map(|s| (s / n).sqrt()),
                rms_xy_mps: ((self.sum_sq[0] + self.sum_sq[1]) / n).sqrt(),
            }
        })
    }
}

/// Pairs each policy step's estimate with the truth sample nearest in time (within
/// `MAX_PAIR_GAP_NS`), both on the wall clock (the state frame's arrival, the truth's sampling).
#[derive(Debug, Default)]
pub struct EstimatePairing {
    truths: std::collections::VecDeque<(u64, [f64; 3])>,
    pub error: EstimateError,
}

/// A policy step further than this from every truth sample is not compared.
pub const MAX_PAIR_GAP_NS: u64 = 10_000_000;

impl EstimatePairing {
    pub fn add_truth(&mut self, utc_ns: u64, vel_body_mps: [f64; 3]) {
        self.truths.push_back((utc_ns, vel_body_mps));
        while self.truths.len() > 512 {
            self.truths.pop_front();
        }
    }

    /// Wall-clock time of the newest truth sample (0 = none yet).
    pub fn newest_truth_ns(&self) -> u64 {
        self.truths.back().map_or(0, |t| t.0)
    }

    /// Compares one estimate, if a truth sample is close enough in time.
    pub fn add_estimate(&mut self, utc_ns: u64, est_mps: [f64; 3]) -> bool {
        let best = self
            .truths
            .iter()
            .min_by_key(|(t, _)| t.abs_diff(utc_ns))
            .copied();
        match best {
            Some((t, v)) if t.abs_diff(utc_ns) <= MAX_PAIR_GAP_NS => {
                self.error.add(est_mps, v);
                true
            }
            _ => false,
        }
    }
}
