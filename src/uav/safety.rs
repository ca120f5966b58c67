//! The paper's Safety Period, as the UAV checks it before descending: over the last `T_s`,
//!
//! 1. `sqrt((1/T_s) ∫ ‖e‖² dτ) ≤ ε_p`, e the UAV's own tracking error, and
//! 2. `(1/T_s) ∫ (w_ω‖ω_t‖ + w_φ|φ_t| + w_θ|θ_t|) dτ ≤ ε_t`, the platform's angular velocity,
//!    roll and pitch from himha's Imu messages ([`CalmWindow`], the same metric the robot
//!    reports, computed again here rather than trusted).
//!
//! Both windows must be full: a condition over less than `T_s` of data is not met.

use std::collections::VecDeque;

use crate::link::calm::{CalmParams, CalmWindow};

/// The mean of a sampled signal over a sliding window; each sample's value holds from the
/// previous sample's time to its own.
#[derive(Debug, Clone)]
pub struct WindowMean {
    window_ns: u64,
    max_gap_ns: u64,
    parts: VecDeque<(u64, f64)>,
    covered_ns: u64,
    last_ns: Option<u64>,
}

impl WindowMean {
    pub fn new(window_s: f64, max_gap_s: f64) -> WindowMean {
        WindowMean {
            window_ns: (window_s * 1e9) as u64,
            max_gap_ns: (max_gap_s * 1e9) as u64,
            parts: VecDeque::new(),
            covered_ns: 0,
            last_ns: None,
        }
    }

    pub fn reset(&mut self) {
        self.parts.clear();
        self.covered_ns = 0;
        self.last_ns = None;
    }

    /// A sample; a gap longer than `max_gap_s`, time going back or a non-finite value restart
    /// the window.
    pub fn push(&mut self, t_ns: u64, value: f64) {
        let restart = match self.last_ns {
            None => true,
            Some(last) => t_ns < last || t_ns - last > self.max_gap_ns || !value.is_finite(),
        };
        if restart {
            self.reset();
            if value.is_finite() {
                self.last_ns = Some(t_ns);
            }
            return;
        }
        let last = self.last_ns.unwrap_or(t_ns);
        let dt = t_ns - last;
        self.last_ns = Some(t_ns);
        if dt == 0 {
            return;
        }
        self.parts.push_back((dt, value));
        self.covered_ns += dt;
        while let Some(&(front_dt, _)) = self.parts.front() {
            if self.covered_ns - front_dt < self.window_ns {
                break;
            }
            self.parts.pop_front();
            self.covered_ns -= front_dt;
        }
    }

    pub fn full(&self) -> bool {
        self.covered_ns >= self.window_ns
    }

    pub fn covered_s(&self) -> f64 {
        self.covered_ns as f64 * 1e-9
    }

    /// The time-weighted mean over the covered part (None before two samples).
    pub fn mean(&self) -> Option<f64> {
        (self.covered_ns > 0).then(|| {
            let sum: f64 = self.parts.iter().map(|(dt, v)| *dt as f64 * v).sum();
            sum / self.covered_ns as f64
        })
    }
}

/// ε_p, T_s and the platform term's weights and ε_t.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SafetyParams {
    pub window_s: f64,
    pub eps_p_m: f64,
    pub w_omega: f64,
    pub w_roll: f64,
    pub w_pitch: f64,
    pub eps_t: f64,
    /// A gap in either signal longer than this restarts its window, s.
    pub max_gap_s: f64,
}

/// Where the two conditions stand.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct SafetyState {
    pub tracking_rms_m: Option<f64>,
    pub tracking_full: bool,
    pub platform: Option<f64>,
    pub platform_full: bool,
    pub tracking_ok: bool,
    pub platform_ok: bool,
}

impl SafetyState {
    pub fn both(&self) -> bool {
        self.tracking_ok && self.platform_ok
    }
}

#[derive(Debug, Clone)]
pub struct SafetyPeriod {
    p: SafetyParams,
    error_sq: WindowMean,
    calm: CalmWindow,
}

impl SafetyPeriod {
    pub fn new(p: SafetyParams) -> SafetyPeriod {
        SafetyPeriod {
            p,
            error_sq: WindowMean::new(p.window_s, p.max_gap_s),
            calm: CalmWindow::new(CalmParams {
                window_s: p.window_s,
                w_omega: p.w_omega,
                w_roll: p.w_roll,
                w_pitch: p.w_pitch,
                bound: p.eps_t,
                max_gap_s: p.max_gap_s,
            }),
        }
    }

    pub fn params(&self) -> &SafetyParams {
        &self.p
    }

    pub fn reset(&mut self) {
        self.error_sq.reset();
        self.calm.reset();
    }

    /// Restarts the tracking-error window only (a new tracking phase).
    pub fn reset_tracking(&mut self) {
        self.error_sq.reset();
    }

    /// The tracking error at `t_ns`, m.
    pub fn push_error(&mut self, t_ns: u64, e: [f64; 3]) {
        self.error_sq
            .push(t_ns, e[0] * e[0] + e[1] * e[1] + e[2] * e[2]);
    }

    /// One Imu message of the platform (its stamp, gyroscope, roll and pitch).
    pub fn push_platform(
        &mut self,
        t_ns: u64,
        omega_radps: [f64; 3],
        roll_rad: f64,
        pitch_rad: f64,
    ) {
        self.calm.push(t_ns, omega_radps, roll_rad, pitch_rad);
    }

    pub fn state(&self) -> SafetyState {
        let rms = self.error_sq.mean().map(f64::sqrt);
        let platform = self.calm.metric();
        SafetyState {
            tracking_rms_m: rms,
            tracking_full: self.error_sq.full(),
            platform,
            platform_full: self.calm.full(),
            tracking_ok: self.error_sq.full() && rms.is_some_and(|r| r <= self.p.eps_p_m),
            platform_ok: self.calm.calm(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn params() -> SafetyParams {
        SafetyParams {
            window_s: 1.0,
            // Just above the values the test feeds, so "≤" holds despite rounding.
            eps_p_m: 0.1 + 1e-9,
            w_omega: 1.0,
            w_roll: 2.0,
            w_pitch: 2.0,
            eps_t: 0.2 + 1e-9,
            max_gap_s: 0.2,
        }
    }

    #[test]
    fn the_window_mean_weights_by_time_and_forgets_the_old_part() {
        let mut w = WindowMean::new(1.0, 0.5);
        w.push(0, 9.0);
        // 0.5 s at 1, then 0.5 s at 3: mean 2, full.
        w.push(500 * MS, 1.0);
        assert!(!w.full());
        w.push(1000 * MS, 3.0);
        assert!(w.full());
        assert!((w.mean().unwrap() - 2.0).abs() < 1e-12);
        // Another 0.5 s at 5: the first half drops out, mean (3 + 5) / 2.
        w.push(1500 * MS, 5.0);
        assert!((w.mean().unwrap() - 4.0).abs() < 1e-12);
        // A gap restarts it.
        w.push(2500 * MS, 1.0);
        assert_eq!(w.mean(), None);
    }

    #[test]
    fn both_conditions_by_hand() {
        let mut sp = SafetyPeriod::new(params());
        // Error (0.06, 0.08, 0): 0.1 m, at ε_p; platform: |ω| 0.1, roll 0.02, pitch 0.03:
        // 0.1 + 0.04 + 0.06 = 0.2, at ε_t. Samples every 10 ms for 1 s.
        for k in 0..=100u64 {
            let t = k * 10 * MS;
            sp.push_error(t, [0.06, 0.08, 0.0]);
            sp.push_platform(t, [0.0, 0.06, 0.08], 0.02, -0.03);
            if k < 100 {
                assert!(!sp.state().both(), "window not full at {k}");
            }
        }
        let s = sp.state();
        assert!((s.tracking_rms_m.unwrap() - 0.1).abs() < 1e-12, "{s:?}");
        assert!((s.platform.unwrap() - 0.2).abs() < 1e-12, "{s:?}");
        assert!(s.both(), "{s:?}");
        // A larger error for the last 0.2 s: mean square 0.8*0.01 + 0.2*0.04 = 0.016 -> 0.126 m.
        for k in 101..=120u64 {
            sp.push_error(k * 10 * MS, [0.2, 0.0, 0.0]);
            sp.push_platform(k * 10 * MS, [0.0, 0.06, 0.08], 0.02, -0.03);
        }
        let s = sp.state();
        assert!(
            (s.tracking_rms_m.unwrap() - 0.016f64.sqrt()).abs() < 1e-9,
            "{s:?}"
        );
        assert!(!s.tracking_ok && s.platform_ok, "{s:?}");
    }

    #[test]
    fn a_restless_platform_alone_holds_the_descent() {
        let mut sp = SafetyPeriod::new(params());
        for k in 0..=150u64 {
            let t = k * 10 * MS;
            sp.push_error(t, [0.01, 0.0, 0.0]);
            // Pitch 0.12 rad: 2 x 0.12 = 0.24 > 0.2.
            sp.push_platform(t, [0.0; 3], 0.0, 0.12);
        }
        let s = sp.state();
        assert!(s.tracking_ok && !s.platform_ok, "{s:?}");
    }
}
