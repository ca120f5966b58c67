//! The platform-calm part of the Safety Period:
//! `(1/T_s) ∫ (w_ω‖ω‖ + w_φ|φ| + w_θ|θ|) dτ` over the last `T_s`, with ω the body angular
//! velocity and φ, θ roll and pitch. The robot computes it from every state (500 Hz); the UAV
//! bench tool computes it again from the IMU messages it receives.

use std::collections::VecDeque;

use crate::config::LinkConfig;

/// Window and weights.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalmParams {
    pub window_s: f64,
    pub w_omega: f64,
    pub w_roll: f64,
    pub w_pitch: f64,
    pub bound: f64,
    /// A gap between samples longer than this restarts the window (nothing is known about it).
    pub max_gap_s: f64,
}

impl CalmParams {
    pub fn from_link(cfg: &LinkConfig, max_gap_s: f64) -> CalmParams {
        CalmParams {
            window_s: decimal(cfg.calm_window_s),
            w_omega: decimal(cfg.calm_w_omega),
            w_roll: decimal(cfg.calm_w_roll),
            w_pitch: decimal(cfg.calm_w_pitch),
            bound: decimal(cfg.calm_bound),
            max_gap_s,
        }
    }

    /// The integrand at one instant.
    pub fn integrand(&self, omega_radps: [f64; 3], roll_rad: f64, pitch_rad: f64) -> f64 {
        let w = omega_radps;
        self.w_omega * (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt()
            + self.w_roll * roll_rad.abs()
            + self.w_pitch * pitch_rad.abs()
    }
}

/// The f64 nearest to the decimal the f32 was written as (0.15, not 0.15000000596046448).
pub fn decimal(v: f32) -> f64 {
    v.to_string().parse().unwrap_or(v as f64)
}

/// Roll and pitch (rad) of a unit quaternion (w, x, y, z), ZYX convention.
pub fn roll_pitch(q_wxyz: [f64; 4]) -> (f64, f64) {
    let [w, x, y, z] = q_wxyz;
    let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
    let pitch = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin();
    (roll, pitch)
}

/// The sliding-window integral. Each sample's value holds from the previous sample to it.
#[derive(Debug, Clone)]
pub struct CalmWindow {
    p: CalmParams,
    window_ns: u64,
    max_gap_ns: u64,
    /// (dt_ns, value·dt) per sample, oldest first.
    parts: VecDeque<(u64, f64)>,
    sum: f64,
    covered_ns: u64,
    last_t_ns: Option<u64>,
    pushes: u64,
}

impl CalmWindow {
    pub fn new(p: CalmParams) -> CalmWindow {
        CalmWindow {
            p,
            window_ns: (p.window_s * 1e9) as u64,
            max_gap_ns: (p.max_gap_s * 1e9) as u64,
            parts: VecDeque::new(),
            sum: 0.0,
            covered_ns: 0,
            last_t_ns: None,
            pushes: 0,
        }
    }

    pub fn params(&self) -> &CalmParams {
        &self.p
    }

    pub fn reset(&mut self) {
        self.parts.clear();
        self.sum = 0.0;
        self.covered_ns = 0;
        self.last_t_ns = None;
    }

    /// One sample at `t_ns` (any monotonic clock; going back restarts the window).
    pub fn push(&mut self, t_ns: u64, omega_radps: [f64; 3], roll_rad: f64, pitch_rad: f64) {
        let c = self.p.integrand(omega_radps, roll_rad, pitch_rad);
        if !c.is_finite() {
            // A non-finite reading says nothing about calm; start again.
            self.reset();
            return;
        }
        let Some(last) = self.last_t_ns else {
            self.last_t_ns = Some(t_ns);
            return;
        };
        if t_ns == last {
            return;
        }
        if t_ns < last || t_ns - last > self.max_gap_ns {
            self.reset();
            self.last_t_ns = Some(t_ns);
            return;
        }
        let dt = t_ns - last;
        self.last_t_ns = Some(t_ns);
        let part = c * dt as f64 * 1e-9;
        self.parts.push_back((dt, part));
        self.sum += part;
        self.covered_ns += dt;
        while let Some(&(front_dt, front)) = self.parts.front() {
            if self.covered_ns - front_dt < self.window_ns {
                break;
            }
            self.parts.pop_front();
            self.covered_ns -= front_dt;
            self.sum -= front;
        }
        self.pushes += 1;
        if self.pushes.is_multiple_of(4096) {
            // Keep the running sum from drifting.
            self.sum = self.parts.iter().map(|p| p.1).sum();
        }
    }

    /// Seconds of the window that are covered by samples.
    pub fn covered_s(&self) -> f64 {
        self.covered_ns as f64 * 1e-9
    }

    /// True once the samples span a whole window.
    pub fn full(&self) -> bool {
        self.window_ns > 0 && self.covered_ns >= self.window_ns
    }

    /// The mean of the integrand over the covered part (None before two samples).
    pub fn metric(&self) -> Option<f64> {
        (self.covered_ns > 0).then(|| (self.sum / (self.covered_ns as f64 * 1e-9)).max(0.0))
    }

    /// Calm over a full window: the metric is within the bound (≤, as in the paper).
    pub fn calm(&self) -> bool {
        self.full() && self.metric().is_some_and(|m| m <= self.p.bound)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> CalmParams {
        CalmParams {
            window_s: 1.0,
            w_omega: 1.0,
            w_roll: 2.0,
            w_pitch: 3.0,
            bound: 0.5,
            max_gap_s: 0.1,
        }
    }

    #[test]
    fn constant_input_gives_the_integrand() {
        let mut w = CalmWindow::new(params());
        for k in 0..=500 {
            w.push(k * 2_000_000, [0.3, 0.0, 0.4], -0.01, 0.02);
        }
        // 0.5 + 2·0.01 + 3·0.02
        assert!(w.full());
        assert!((w.metric().unwrap() - 0.58).abs() < 1e-12);
        assert!(!w.calm());
    }

    #[test]
    fn not_full_before_a_window() {
        let mut w = CalmWindow::new(params());
        for k in 0..=499 {
            w.push(k * 2_000_000, [0.0; 3], 0.0, 0.0);
        }
        assert!(!w.full());
        assert!(!w.calm());
        w.push(500 * 2_000_000, [0.0; 3], 0.0, 0.0);
        assert!(w.full() && w.calm());
    }

    #[test]
    fn old_motion_leaves_the_window() {
        let mut w = CalmWindow::new(params());
        let mut t = 0;
        for _ in 0..500 {
            t += 2_000_000;
            w.push(t, [2.0, 0.0, 0.0], 0.0, 0.0);
        }
        assert!(!w.calm());
        for _ in 0..499 {
            t += 2_000_000;
            w.push(t, [0.0; 3], 0.0, 0.0);
        }
        // One 2 ms slice of motion is still inside: 2.0 · 0.002 / 1.0.
        assert!((w.metric().unwrap() - 0.004).abs() < 1e-9);
        t += 2_000_000;
        w.push(t, [0.0; 3], 0.0, 0.0);
        assert!(w.metric().unwrap() < 1e-9);
        assert!(w.calm());
    }

    #[test]
    fn gaps_and_time_going_back_restart() {
        let mut w = CalmWindow::new(params());
        for k in 0..=500 {
            w.push(k * 2_000_000, [0.0; 3], 0.0, 0.0);
        }
        assert!(w.full());
        w.push(2_000_000_000, [0.0; 3], 0.0, 0.0); // 1 s gap
        assert!(!w.full());
        assert_eq!(w.covered_s(), 0.0);
        w.push(2_010_000_000, [0.0; 3], 0.0, 0.0);
        assert!((w.covered_s() - 0.01).abs() < 1e-12);
        w.push(5, [0.0; 3], 0.0, 0.0);
        assert_eq!(w.covered_s(), 0.0);
    }

    #[test]
    fn config_values_stay_the_decimals_written() {
        assert_eq!(decimal(0.15), 0.15);
        assert_eq!(decimal(1.0), 1.0);
    }

    #[test]
    fn roll_pitch_of_quaternions() {
        let h = 0.3f64 / 2.0;
        let (r, p) = roll_pitch([h.cos(), h.sin(), 0.0, 0.0]);
        assert!((r - 0.3).abs() < 1e-12 && p.abs() < 1e-12);
        let (r, p) = roll_pitch([h.cos(), 0.0, h.sin(), 0.0]);
        assert!(r.abs() < 1e-12 && (p - 0.3).abs() < 1e-12);
        let (r, p) = roll_pitch([h.cos(), 0.0, 0.0, h.sin()]);
        assert!(r.abs() < 1e-12 && p.abs() < 1e-12);
    }
}
