//! The simulated UAV's own sensors, made from the plant's ground truth every physics step:
//!
//! - a state estimate (pose, velocity, body rates) at [`SensorParams::odometry_rate_hz`], with
//!   white noise and a slowly drifting position offset, as a VIO or LiDAR odometry gives;
//! - a downward camera's marker detection (the plate centre's position relative to the UAV, in
//!   the UAV's body frame, and the plate's yaw relative to the UAV's) at about 30 Hz, only
//!   while the tag is inside the camera's field of view, between the camera's shortest and
//!   longest detection ranges and facing the camera; with noise growing with range, a
//!   processing latency (the detection is ready that long after its capture, and says when
//!   it was captured) and random dropouts;
//! - the far-range robot detector of the acquisition phase: the robot's position relative to
//!   the UAV, coarse (decimetres of noise), at 10 Hz, with its own latency.
//!
//! The UAV's rotor commands come the other way; the plant applies them ([`super::Plant`]).

use std::collections::VecDeque;

use nalgebra::Vector3;

use crate::plant::model::Rng;
use crate::plant::rpy_of_quat;
use crate::plant::uav::{UavTruth, quat};

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SensorParams {
    pub odometry_rate_hz: f64,
    pub pos_noise_m: f64,
    /// The position offset's random walk, m per √s.
    pub drift_m_per_sqrt_s: f64,
    pub vel_noise_mps: f64,
    pub attitude_noise_rad: f64,
    pub gyro_noise_radps: f64,
    pub marker_rate_hz: f64,
    pub marker_latency_s: f64,
    /// Half the camera's field of view (a cone about the body's −z axis), rad.
    pub camera_half_fov_rad: f64,
    pub marker_min_range_m: f64,
    pub marker_max_range_m: f64,
    /// The tag is read only when the camera sees it within this angle of its normal, rad.
    pub marker_max_view_rad: f64,
    /// Position noise: this plus `marker_noise_per_m` × range, m (1 σ per axis).
    pub marker_noise_m: f64,
    pub marker_noise_per_m: f64,
    pub marker_yaw_noise_rad: f64,
    pub marker_dropout: f64,
    pub robot_rate_hz: f64,
    pub robot_latency_s: f64,
    pub robot_noise_m: f64,
    pub robot_max_range_m: f64,
}

impl Default for SensorParams {
    fn default() -> SensorParams {
        SensorParams {
            odometry_rate_hz: 200.0,
            pos_noise_m: 0.005,
            drift_m_per_sqrt_s: 0.003,
            vel_noise_mps: 0.02,
            attitude_noise_rad: 0.003,
            gyro_noise_radps: 0.01,
            marker_rate_hz: 30.0,
            marker_latency_s: 0.04,
            camera_half_fov_rad: 40f64.to_radians(),
            // A nested small tag at the centre keeps the marker readable down to the gear on
            // the plate (the centre of mass 11 cm above it).
            marker_min_range_m: 0.10,
            marker_max_range_m: 5.0,
            marker_max_view_rad: 60f64.to_radians(),
            marker_noise_m: 0.003,
            marker_noise_per_m: 0.01,
            marker_yaw_noise_rad: 0.02,
            marker_dropout: 0.05,
            robot_rate_hz: 10.0,
            robot_latency_s: 0.1,
            robot_noise_m: 0.15,
            robot_max_range_m: 30.0,
        }
    }
}

/// The state estimate at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Odometry {
    pub time_s: f64,
    pub pos_m: [f64; 3],
    pub quat_wxyz: [f64; 4],
    pub vel_world_mps: [f64; 3],
    pub ang_vel_body_radps: [f64; 3],
}

/// A detection, ready at `ready_s`, taken at `capture_s` (simulated time).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    pub capture_s: f64,
    pub ready_s: f64,
    /// [`crate::ipc::types::detection`] kind.
    pub kind: u32,
    pub rel_pos_body_m: [f64; 3],
    pub rel_yaw_rad: f64,
}

/// What one step produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SensorOut {
    Odometry(Odometry),
    Detection(Detection),
}

/// Why the camera does not see the tag.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Unseen {
    OutsideFov,
    TooClose,
    TooFar,
    /// Seen edge-on or from below.
    FacingAway,
}

fn wrap(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

/// What a perfect camera would report of the tag: its position in the UAV's body frame and
/// its yaw relative to the UAV's; or why it cannot see it.
pub fn marker_view(p: &SensorParams, t: &UavTruth) -> Result<([f64; 3], f64), Unseen> {
    let q = quat(t.quat_wxyz);
    let d_world = Vector3::from(t.plate_pos_m) - Vector3::from(t.pos_m);
    let d = q.inverse() * d_world;
    let range = d.norm();
    if d.z >= 0.0 {
        return Err(Unseen::OutsideFov);
    }
    let off_axis = (d.x * d.x + d.y * d.y).sqrt().atan2(-d.z);
    if off_axis > p.camera_half_fov_rad {
        return Err(Unseen::OutsideFov);
    }
    if range < p.marker_min_range_m {
        return Err(Unseen::TooClose);
    }
    if range > p.marker_max_range_m {
        return Err(Unseen::TooFar);
    }
    let normal = quat(t.plate_quat_wxyz) * Vector3::z();
    if normal.dot(&(-d_world / range)) < p.marker_max_view_rad.cos() {
        return Err(Unseen::FacingAway);
    }
    let yaw = rpy_of_quat(t.plate_quat_wxyz)[2] - rpy_of_quat(t.quat_wxyz)[2];
    Ok(([d.x, d.y, d.z], wrap(yaw)))
}

/// True when a sensor of `rate_hz` whose next sample is at `next` samples at `now`; then
/// schedules the one after (on the rate's grid; a late step does not shift it).
fn due(next: &mut f64, now: f64, rate_hz: f64) -> bool {
    // A nanosecond of slack: the physics clock is a sum of 1 ms steps.
    if now + 1e-9 < *next {
        return false;
    }
    *next += 1.0 / rate_hz;
    if *next <= now {
        *next = now + 1.0 / rate_hz;
    }
    true
}

#[derive(Debug, Clone)]
pub struct UavSensors {
    p: SensorParams,
    rng: Rng,
    next_odometry_s: f64,
    next_marker_s: f64,
    next_robot_s: f64,
    drift_m: [f64; 3],
    last_s: Option<f64>,
    pending: VecDeque<Detection>,
    /// Marker frames by outcome: detected, out of view (any reason), dropped.
    pub markers_detected: u64,
    pub markers_unseen: u64,
    pub markers_dropped: u64,
}

impl UavSensors {
    pub fn new(p: SensorParams, seed: u64) -> UavSensors {
        UavSensors {
            p,
            rng: Rng::new(seed ^ 0x5541_5653),
            next_odometry_s: 0.0,
            next_marker_s: 0.0,
            next_robot_s: 0.0,
            drift_m: [0.0; 3],
            last_s: None,
            pending: VecDeque::new(),
            markers_detected: 0,
            markers_unseen: 0,
            markers_dropped: 0,
        }
    }

    pub fn params(&self) -> &SensorParams {
        &self.p
    }

    fn noisy3(&mut self, v: [f64; 3], sigma: f64) -> [f64; 3] {
        v.map(|x| x + sigma * self.rng.normal())
    }

    /// Takes the truth at its time; appends what became ready to `out`.
    pub fn step(&mut self, t: &UavTruth, out: &mut Vec<SensorOut>) {
        let now = t.time_s;
        if let Some(last) = self.last_s {
            let dt = (now - last).max(0.0);
            let s = self.p.drift_m_per_sqrt_s * dt.sqrt();
            for d in &mut self.drift_m {
                *d += s * self.rng.normal();
            }
        }
        self.last_s = Some(now);
        if due(&mut self.next_odometry_s, now, self.p.odometry_rate_hz) {
            let pos = self.noisy3(t.pos_m, self.p.pos_noise_m);
            let pos = std::array::from_fn(|i| pos[i] + self.drift_m[i]);
            let a = self.noisy3([0.0; 3], self.p.attitude_noise_rad);
            let tilt = nalgebra::UnitQuaternion::from_scaled_axis(Vector3::from(a));
            let q = quat(t.quat_wxyz) * tilt;
            let vel = self.noisy3(t.vel_world_mps, self.p.vel_noise_mps);
            let rates = self.noisy3(t.ang_vel_body_radps, self.p.gyro_noise_radps);
            out.push(SensorOut::Odometry(Odometry {
                time_s: now,
                pos_m: pos,
                quat_wxyz: [q.w, q.i, q.j, q.k],
                vel_world_mps: vel,
                ang_vel_body_radps: rates,
            }));
        }
        if due(&mut self.next_marker_s, now, self.p.marker_rate_hz) {
            match marker_view(&self.p, t) {
                Err(_) => self.markers_unseen += 1,
                Ok(_) if self.rng.uniform() < self.p.marker_dropout => self.markers_dropped += 1,
                Ok((rel, yaw)) => {
                    self.markers_detected += 1;
                    let range = Vector3::from(rel).norm();
                    let sigma = self.p.marker_noise_m + self.p.marker_noise_per_m * range;
                    let rel = self.noisy3(rel, sigma);
                    let yaw = wrap(yaw + self.p.marker_yaw_noise_rad * self.rng.normal());
                    self.pending.push_back(Detection {
                        capture_s: now,
                        ready_s: now + self.p.marker_latency_s,
                        kind: crate::ipc::types::detection::MARKER,
                        rel_pos_body_m: rel,
                        rel_yaw_rad: yaw,
                    });
                }
            }
        }
        if due(&mut self.next_robot_s, now, self.p.robot_rate_hz) {
            let q = quat(t.quat_wxyz);
            let d = q.inverse() * (Vector3::from(t.plate_pos_m) - Vector3::from(t.pos_m));
            if d.norm() <= self.p.robot_max_range_m {
                let rel = self.noisy3([d.x, d.y, d.z], self.p.robot_noise_m);
                self.pending.push_back(Detection {
                    capture_s: now,
                    ready_s: now + self.p.robot_latency_s,
                    kind: crate::ipc::types::detection::ROBOT,
                    rel_pos_body_m: rel,
                    rel_yaw_rad: 0.0,
                });
            }
        }
        // Detections become ready in capture order per kind; latencies differ by kind.
        let mut k = 0;
        while k < self.pending.len() {
            if self.pending[k].ready_s <= now + 1e-9 {
                if let Some(d) = self.pending.remove(k) {
                    out.push(SensorOut::Detection(d));
                }
            } else {
                k += 1;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ipc::types::detection;

    /// The UAV `height` above a level plate at the origin, offset `dx` forward.
    fn above(height: f64, dx: f64, uav_yaw: f64) -> UavTruth {
        let h = uav_yaw / 2.0;
        UavTruth {
            pos_m: [dx, 0.0, 0.5 + height],
            quat_wxyz: [h.cos(), 0.0, 0.0, h.sin()],
            plate_pos_m: [0.0, 0.0, 0.5],
            plate_quat_wxyz: [1.0, 0.0, 0.0, 0.0],
            ..UavTruth::default()
        }
    }

    #[test]
    fn the_camera_sees_the_tag_only_inside_its_cone_and_ranges() {
        let p = SensorParams::default();
        // 1 m above, 0.5 m behind the plate (the plate is ahead): 26.6 deg off the axis.
        let (rel, yaw) = marker_view(&p, &above(1.0, -0.5, 0.0)).unwrap();
        assert!(
            (rel[0] - 0.5).abs() < 1e-12 && rel[1].abs() < 1e-12 && (rel[2] + 1.0).abs() < 1e-12
        );
        assert!(yaw.abs() < 1e-12);
        // Turned by 90 deg: the plate ahead in the world is to the UAV's right; the plate's
        // yaw relative to the UAV is -90 deg.
        let (rel, yaw) = marker_view(&p, &above(1.0, -0.5, std::f64::consts::FRAC_PI_2)).unwrap();
        assert!(
            (rel[1] + 0.5).abs() < 1e-9 && rel[0].abs() < 1e-9,
            "{rel:?}"
        );
        assert!((yaw + std::f64::consts::FRAC_PI_2).abs() < 1e-9);
        // tan(40 deg) = 0.839: at 1 m height, 0.83 m off is inside, 0.85 m outside.
        assert!(marker_view(&p, &above(1.0, 0.83, 0.0)).is_ok());
        assert_eq!(
            marker_view(&p, &above(1.0, 0.85, 0.0)),
            Err(Unseen::OutsideFov)
        );
        assert_eq!(
            marker_view(&p, &above(0.1, 0.0, 0.0)),
            Err(Unseen::TooClose)
        );
        assert_eq!(marker_view(&p, &above(5.5, 0.0, 0.0)), Err(Unseen::TooFar));
        assert_eq!(
            marker_view(&p, &above(-0.3, 0.0, 0.0)),
            Err(Unseen::OutsideFov)
        );
        // A UAV rolled by 45 deg sees past a plate straight below it.
        let mut rolled = above(1.0, 0.0, 0.0);
        let r = 45f64.to_radians() / 2.0;
        rolled.quat_wxyz = [r.cos(), r.sin(), 0.0, 0.0];
        assert_eq!(marker_view(&p, &rolled), Err(Unseen::OutsideFov));
        // A plate tilted by 70 deg is seen too edge-on to read.
        let mut edge = above(1.0, 0.0, 0.0);
        let a = 70f64.to_radians() / 2.0;
        edge.plate_quat_wxyz = [a.cos(), 0.0, a.sin(), 0.0];
        assert_eq!(marker_view(&p, &edge), Err(Unseen::FacingAway));
    }

    #[test]
    fn detections_come_at_30_hz_after_their_latency_and_say_when_they_were_taken() {
        let p = SensorParams {
            marker_dropout: 0.0,
            ..SensorParams::default()
        };
        let mut s = UavSensors::new(p, 7);
        let mut truth = above(1.0, 0.0, 0.0);
        let mut markers = Vec::new();
        let mut odometry = 0;
        let mut out = Vec::new();
        for k in 0..=2000 {
            truth.time_s = k as f64 * 1e-3;
            out.clear();
            s.step(&truth, &mut out);
            for o in &out {
                match o {
                    SensorOut::Detection(d) if d.kind == detection::MARKER => {
                        markers.push((truth.time_s, *d))
                    }
                    SensorOut::Odometry(_) => odometry += 1,
                    _ => {}
                }
            }
        }
        // 2 s at 30 Hz (frames 33 or 34 ms apart on a 1 ms step): 61 frames, the last one
        // or two still in processing.
        assert!((57..=60).contains(&markers.len()), "{}", markers.len());
        assert!((399..=401).contains(&odometry), "{odometry}");
        for (published_s, d) in &markers {
            assert!(
                (published_s - d.capture_s - 0.04).abs() < 1.01e-3,
                "{d:?} at {published_s}"
            );
            assert!((d.rel_pos_body_m[2] + 1.0).abs() < 0.05, "{d:?}");
        }
        let gaps: Vec<f64> = markers
            .windows(2)
            .map(|w| w[1].1.capture_s - w[0].1.capture_s)
            .collect();
        assert!(
            gaps.iter().all(|g| (0.0325..0.0345).contains(g)),
            "{gaps:?}"
        );
        // The noise has the size it says: 3 mm + 1 cm/m at 1 m.
        let n = markers.len() as f64;
        let sd = (markers
            .iter()
            .map(|(_, d)| d.rel_pos_body_m[0].powi(2))
            .sum::<f64>()
            / n)
            .sqrt();
        assert!((0.008..0.020).contains(&sd), "{sd}");
    }

    #[test]
    fn dropouts_and_an_unseen_tag_publish_nothing() {
        let mut s = UavSensors::new(SensorParams::default(), 3);
        let mut out = Vec::new();
        let mut truth = above(1.0, 0.0, 0.0);
        for k in 0..=30_000 {
            truth.time_s = k as f64 * 1e-3;
            s.step(&truth, &mut out);
        }
        let frames = (s.markers_detected + s.markers_dropped) as f64;
        let rate = s.markers_dropped as f64 / frames;
        assert!((0.03..0.075).contains(&rate), "dropout {rate} of {frames}");
        let before = s.markers_detected;
        let far = above(1.0, 3.0, 0.0);
        for k in 30_001..=31_000 {
            let t = UavTruth {
                time_s: k as f64 * 1e-3,
                ..far
            };
            s.step(&t, &mut out);
        }
        assert_eq!(s.markers_detected, before);
        assert!(s.markers_unseen >= 29);
    }
}
