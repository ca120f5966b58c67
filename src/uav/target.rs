//! Where the plate is between marker updates. Each marker fix (taken `latency` ago) is blended
//! into an α-β estimate; between fixes the estimate moves at the target's velocity. With the
//! velocity feed on, that velocity is himha's estimate (the robot's body-frame velocity,
//! rotated by its roll and pitch from its Imu and by its yaw in the UAV's frame from the
//! marker); with it off (or stale), it is the α-β filter's own, from marker differences alone.

use nalgebra::{UnitQuaternion, Vector3};

/// himha's velocity older than this is not used, ns.
const FEED_MAX_AGE_NS: u64 = 200_000_000;
/// Fixes further apart than this restart the estimate, ns.
const MAX_FIX_GAP_NS: u64 = 1_000_000_000;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetParams {
    /// Share of a fix's innovation taken into the position.
    pub alpha: f64,
    /// Share (per second of fix interval) taken into the velocity.
    pub beta: f64,
    pub velocity_feed: bool,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetEstimate {
    p: TargetParams,
    pos: Option<[f64; 3]>,
    own_vel: [f64; 3],
    fix_ns: u64,
    /// The plate's yaw in the UAV's world frame (from the newest fix).
    pub yaw_rad: f64,
    feed: Option<(u64, [f64; 3])>,
}

impl TargetEstimate {
    pub fn new(p: TargetParams) -> TargetEstimate {
        TargetEstimate {
            p,
            pos: None,
            own_vel: [0.0; 3],
            fix_ns: 0,
            yaw_rad: 0.0,
            feed: None,
        }
    }

    pub fn velocity_feed(&self) -> bool {
        self.p.velocity_feed
    }

    /// The velocity used between fixes at `t_ns`, world frame.
    pub fn velocity(&self, t_ns: u64) -> [f64; 3] {
        match self.feed {
            Some((at, v)) if self.p.velocity_feed && t_ns.saturating_sub(at) <= FEED_MAX_AGE_NS => {
                v
            }
            _ => self.own_vel,
        }
    }

    /// A marker fix: the plate centre (world frame, m) and yaw as captured at `t_ns`.
    pub fn on_fix(&mut self, t_ns: u64, pos_m: [f64; 3], yaw_rad: f64) {
        self.yaw_rad = yaw_rad;
        let fresh = self
            .pos
            .filter(|_| t_ns > self.fix_ns && t_ns - self.fix_ns <= MAX_FIX_GAP_NS);
        let Some(p) = fresh else {
            self.pos = Some(pos_m);
            self.own_vel = [0.0; 3];
            self.fix_ns = t_ns;
            return;
        };
        let dt = (t_ns - self.fix_ns) as f64 * 1e-9;
        let v = self.velocity(t_ns);
        let mut next = [0.0; 3];
        for i in 0..3 {
            let predicted = p[i] + v[i] * dt;
            let r = pos_m[i] - predicted;
            next[i] = predicted + self.p.alpha * r;
            self.own_vel[i] += self.p.beta / dt * r;
        }
        self.pos = Some(next);
        self.fix_ns = t_ns;
    }

    /// himha's velocity estimate (body frame of the trunk) with the trunk's roll and pitch
    /// (its Imu), stamped `t_ns`; rotated into the UAV's world frame with the plate's yaw.
    pub fn on_robot_velocity(
        &mut self,
        t_ns: u64,
        v_body_mps: [f64; 3],
        roll_rad: f64,
        pitch_rad: f64,
    ) {
        let r = UnitQuaternion::from_euler_angles(roll_rad, pitch_rad, self.yaw_rad);
        let v = r * Vector3::from(v_body_mps);
        self.feed = Some((t_ns, [v.x, v.y, v.z]));
    }

    /// The predicted plate centre and its velocity at `t_ns` (None before the first fix).
    pub fn predict(&self, t_ns: u64) -> Option<([f64; 3], [f64; 3])> {
        let p = self.pos?;
        let v = self.velocity(t_ns);
        let dt = t_ns.saturating_sub(self.fix_ns) as f64 * 1e-9;
        Some((std::array::from_fn(|i| p[i] + v[i] * dt), v))
    }

    pub fn reset(&mut self) {
        self.pos = None;
        self.own_vel = [0.0; 3];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn the_feed_carries_the_estimate_between_fixes_rotated_by_the_plates_yaw() {
        let mut t = TargetEstimate::new(TargetParams {
            alpha: 0.5,
            beta: 0.1,
            velocity_feed: true,
        });
        // The plate faces +y in the UAV's frame (yaw 90 deg) and walks forward at 0.3 m/s.
        t.on_fix(1000 * MS, [2.0, 1.0, 0.5], std::f64::consts::FRAC_PI_2);
        t.on_robot_velocity(1000 * MS, [0.3, 0.0, 0.0], 0.0, 0.0);
        let (p, v) = t.predict(1100 * MS).unwrap();
        assert!((v[1] - 0.3).abs() < 1e-12 && v[0].abs() < 1e-12, "{v:?}");
        assert!(
            (p[1] - 1.03).abs() < 1e-12 && (p[0] - 2.0).abs() < 1e-12,
            "{p:?}"
        );
        // Pitched nose down by 0.1 rad: part of the forward speed is downward.
        t.on_robot_velocity(1100 * MS, [0.3, 0.0, 0.0], 0.0, 0.1);
        let v = t.velocity(1100 * MS);
        assert!((v[2] + 0.3 * 0.1f64.sin()).abs() < 1e-12, "{v:?}");
        // The next fix off the prediction (made with that velocity): half of it is taken.
        t.on_fix(1100 * MS, [2.0, 1.04, 0.5], std::f64::consts::FRAC_PI_2);
        let (p, _) = t.predict(1100 * MS).unwrap();
        let predicted = 1.0 + 0.3 * 0.1f64.cos() * 0.1;
        assert!(
            (p[1] - (predicted + 0.5 * (1.04 - predicted))).abs() < 1e-9,
            "{p:?}"
        );
        // A stale feed is not used.
        assert_eq!(t.velocity(1400 * MS), t.own_vel);
    }

    #[test]
    fn without_the_feed_the_velocity_comes_from_the_fixes() {
        let mut t = TargetEstimate::new(TargetParams {
            alpha: 0.5,
            beta: 0.2,
            velocity_feed: false,
        });
        t.on_robot_velocity(0, [5.0, 0.0, 0.0], 0.0, 0.0);
        // A plate moving at 0.3 m/s in x, fixes every 33 ms: the velocity converges.
        for k in 0..120u64 {
            let ts = k * 33 * MS;
            t.on_robot_velocity(ts, [5.0, 0.0, 0.0], 0.0, 0.0);
            t.on_fix(ts, [0.3 * ts as f64 * 1e-9, 0.0, 0.5], 0.0);
        }
        let v = t.velocity(119 * 33 * MS);
        assert!((v[0] - 0.3).abs() < 0.01, "{v:?}");
    }
}
