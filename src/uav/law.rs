//! The position laws of the paper's three phases, as plain functions of the state, each
//! returning the force the UAV should produce (world frame, N, gravity included):
//!
//! - acquisition: a PI velocity command toward the coarse robot estimate
//!   `v_cmd = K_p (p_q − p_a) + K_i ∫ (p_q − p_a) dt` ([`PiAcquisition`]), then a velocity loop;
//! - tracking and landing, with `e = p_a − p_t`:
//!   - PID `u = M p̈_t + G − K_p e − K_i ∫e − K_d ė`,
//!   - SMC with `s = ė + λ e`, `u = M (p̈_t − λ ė) + G − K_d s − K_sw sat(s)`,
//!   - NFTSMC with the paper's surface `s = ė + α e + β e^(p/q)` and
//!     `u = M (p̈_t − α ė − β (p/q) diag(|e|^(p/q − 1)) ė) + G − K_d s − K_sw sat(s)`,
//!   - NFTSMC-BF, the same minus `K_b ∇B(e)` with the FOV barrier
//!     `B(e) = log(1 / (d_s² − (e_x² + e_y²)))`.
//!
//! `e^(p/q)` is the real odd root `sign(e) |e|^(p/q)` (p, q odd). `sat(s) = clamp(s / φ, −1, 1)`:
//! the paper's `sgn(s)` with a boundary layer φ, so the switching term does not chatter through
//! the motors; outside the layer it is `sgn(s)`. Gains are per axis (x, y, z, world frame).

use serde::Serialize;

/// Three values, one per world axis.
pub type V3 = [f64; 3];

fn sat(x: f64) -> f64 {
    x.clamp(-1.0, 1.0)
}

/// `sign(e) |e|^r`.
pub fn sig_pow(e: f64, r: f64) -> f64 {
    e.signum() * e.abs().powf(r)
}

/// The PI velocity command of the acquisition phase, with its integral.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PiAcquisition {
    pub kp: V3,
    pub ki: V3,
    /// The integral is clamped to this (per axis, m s) against wind-up.
    pub i_limit: V3,
    /// The command is clamped to this per axis, m/s.
    pub v_max_mps: V3,
    #[serde(skip)]
    integral: V3,
}

impl PiAcquisition {
    pub fn new(kp: V3, ki: V3, i_limit: V3, v_max_mps: V3) -> PiAcquisition {
        PiAcquisition {
            kp,
            ki,
            i_limit,
            v_max_mps,
            integral: [0.0; 3],
        }
    }

    pub fn reset(&mut self) {
        self.integral = [0.0; 3];
    }

    /// `v_cmd` toward `goal` (p_q with the acquisition height) from `p_a`, after `dt_s`.
    pub fn velocity(&mut self, goal: V3, p_a: V3, dt_s: f64) -> V3 {
        std::array::from_fn(|i| {
            let d = goal[i] - p_a[i];
            self.integral[i] =
                (self.integral[i] + d * dt_s).clamp(-self.i_limit[i], self.i_limit[i]);
            (self.kp[i] * d + self.ki[i] * self.integral[i])
                .clamp(-self.v_max_mps[i], self.v_max_mps[i])
        })
    }
}

/// Which law tracks the marker.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum LawKind {
    Pid,
    Smc,
    Nftsmc,
    NftsmcBf,
}

impl LawKind {
    pub fn name(self) -> &'static str {
        match self {
            LawKind::Pid => "pid",
            LawKind::Smc => "smc",
            LawKind::Nftsmc => "nftsmc",
            LawKind::NftsmcBf => "nftsmc-bf",
        }
    }
}

/// Every gain of the tracking laws (each law reads its own).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LawGains {
    pub mass_kg: f64,
    pub gravity_mps2: f64,
    // PID
    pub kp: V3,
    pub ki: V3,
    pub kd: V3,
    pub i_limit: V3,
    // SMC
    pub lambda: V3,
    // NFTSMC
    pub alpha: V3,
    pub beta: V3,
    /// p and q of the exponent p/q (odd, 1 < p/q < 2).
    pub p: u32,
    pub q: u32,
    // sliding-mode reaching law
    pub k_d: V3,
    pub k_sw: V3,
    /// Boundary layer of the switching term, m/s.
    pub phi: V3,
    // barrier
    pub k_b: f64,
    /// FOV radius d_s of the barrier, m.
    pub d_s_m: f64,
}

/// What the laws need at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tracking {
    /// e = p_a − p_t, m.
    pub e: V3,
    /// ė = v_a − v_t, m/s.
    pub e_dot: V3,
    /// p̈_t, m/s².
    pub target_acc: V3,
}

/// The NFTSMC sliding surface `s = ė + α e + β e^(p/q)`.
pub fn nftsmc_surface(g: &LawGains, t: &Tracking) -> V3 {
    let r = g.p as f64 / g.q as f64;
    std::array::from_fn(|i| t.e_dot[i] + g.alpha[i] * t.e[i] + g.beta[i] * sig_pow(t.e[i], r))
}

/// The barrier `B(e) = log(1 / (d_s² − (e_x² + e_y²)))` (None outside the FOV).
pub fn barrier(d_s_m: f64, e: V3) -> Option<f64> {
    let room = d_s_m * d_s_m - (e[0] * e[0] + e[1] * e[1]);
    (room > 0.0).then(|| (1.0 / room).ln())
}

/// The barrier's gradient `2 (e_x, e_y, 0) / (d_s² − e_x² − e_y²)`. At or past the edge the
/// gradient of a point just inside (99 % of d_s) stands in, so the law stays finite; the
/// phase machine aborts there anyway.
pub fn barrier_gradient(d_s_m: f64, e: V3) -> V3 {
    let r2 = e[0] * e[0] + e[1] * e[1];
    let edge2 = (0.99 * d_s_m).powi(2);
    let (ex, ey) = if r2 > edge2 {
        let k = (edge2 / r2).sqrt();
        (e[0] * k, e[1] * k)
    } else {
        (e[0], e[1])
    };
    let room = d_s_m * d_s_m - (ex * ex + ey * ey);
    [2.0 * ex / room, 2.0 * ey / room, 0.0]
}

/// A tracking law with its state (the PID integral).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Law {
    pub kind: LawKind,
    pub gains: LawGains,
    integral: V3,
}

impl Law {
    pub fn new(kind: LawKind, gains: LawGains) -> Law {
        Law {
            kind,
            gains,
            integral: [0.0; 3],
        }
    }

    pub fn reset(&mut self) {
        self.integral = [0.0; 3];
    }

    /// The force to produce, world frame, N (gravity compensation `G = m g ẑ` included).
    pub fn force(&mut self, t: &Tracking, dt_s: f64) -> V3 {
        let g = self.gains;
        let m = g.mass_kg;
        let grav = [0.0, 0.0, m * g.gravity_mps2];
        match self.kind {
            LawKind::Pid => std::array::from_fn(|i| {
                self.integral[i] =
                    (self.integral[i] + t.e[i] * dt_s).clamp(-g.i_limit[i], g.i_limit[i]);
                m * t.target_acc[i] + grav[i]
                    - g.kp[i] * t.e[i]
                    - g.ki[i] * self.integral[i]
                    - g.kd[i] * t.e_dot[i]
            }),
            LawKind::Smc => std::array::from_fn(|i| {
                let s = t.e_dot[i] + g.lambda[i] * t.e[i];
                m * (t.target_acc[i] - g.lambda[i] * t.e_dot[i]) + grav[i]
                    - g.k_d[i] * s
                    - g.k_sw[i] * sat(s / g.phi[i])
            }),
            LawKind::Nftsmc | LawKind::NftsmcBf => {
                let s = nftsmc_surface(&g, t);
                let r = g.p as f64 / g.q as f64;
                let nabla = if self.kind == LawKind::NftsmcBf {
                    barrier_gradient(g.d_s_m, t.e)
                } else {
                    [0.0; 3]
                };
                std::array::from_fn(|i| {
                    let curve = g.beta[i] * r * t.e[i].abs().powf(r - 1.0) * t.e_dot[i];
                    m * (t.target_acc[i] - g.alpha[i] * t.e_dot[i] - curve) + grav[i]
                        - g.k_d[i] * s[i]
                        - g.k_sw[i] * sat(s[i] / g.phi[i])
                        - g.k_b * nabla[i]
                })
            }
        }
    }
}

/// The velocity loop behind the acquisition's PI command: `F = m (k_v (v_cmd − v) + g ẑ)`.
pub fn velocity_force(mass_kg: f64, gravity_mps2: f64, k_v: V3, v_cmd: V3, v: V3) -> V3 {
    std::array::from_fn(|i| {
        let g = if i == 2 { gravity_mps2 } else { 0.0 };
        mass_kg * (k_v[i] * (v_cmd[i] - v[i]) + g)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gains() -> LawGains {
        LawGains {
            mass_kg: 1.5,
            gravity_mps2: 10.0,
            kp: [4.0, 4.0, 6.0],
            ki: [1.0, 1.0, 2.0],
            kd: [3.0, 3.0, 4.0],
            i_limit: [0.5; 3],
            lambda: [2.0; 3],
            alpha: [1.0, 1.0, 2.0],
            beta: [0.5, 0.5, 1.0],
            p: 5,
            q: 3,
            k_d: [2.0; 3],
            k_sw: [0.4; 3],
            phi: [0.1; 3],
            k_b: 0.2,
            d_s_m: 0.6,
        }
    }

    const T: Tracking = Tracking {
        e: [0.2, -0.1, 0.05],
        e_dot: [0.1, 0.3, -0.2],
        target_acc: [0.0, 0.0, 0.0],
    };

    fn close(a: V3, b: V3) {
        for i in 0..3 {
            assert!((a[i] - b[i]).abs() < 1e-9, "axis {i}: {a:?} vs {b:?}");
        }
    }

    #[test]
    fn pi_acquisition_by_hand() {
        let mut pi = PiAcquisition::new([0.5; 3], [0.1; 3], [10.0; 3], [1.0, 1.0, 0.3]);
        // d = (2, -1, 1); after 0.1 s the integral is (0.2, -0.1, 0.1).
        let v = pi.velocity([2.0, -1.0, 1.5], [0.0, 0.0, 0.5], 0.1);
        // 0.5*2 + 0.1*0.2 = 1.02 -> 1.0 (clamped); 0.5*-1 + 0.1*-0.1 = -0.51; z: 0.51 -> 0.3.
        close(v, [1.0, -0.51, 0.3]);
        let v = pi.velocity([2.0, -1.0, 1.5], [0.0, 0.0, 0.5], 0.1);
        // The integral doubles: -0.5 - 0.02 = -0.52.
        assert!((v[1] + 0.52).abs() < 1e-12);
    }

    #[test]
    fn pid_by_hand() {
        let mut law = Law::new(LawKind::Pid, gains());
        let f = law.force(&T, 0.1);
        // x: -4*0.2 - 1*0.02 - 3*0.1 = -1.12; y: 0.4 + 0.01 - 0.9 = -0.49;
        // z: 15 - 0.3 - 2*0.005 + 0.8 = 15.49.
        close(f, [-1.12, -0.49, 15.49]);
    }

    #[test]
    fn smc_by_hand() {
        let mut law = Law::new(LawKind::Smc, gains());
        let f = law.force(&T, 0.01);
        // s = ė + 2e = (0.5, 0.1, -0.1): x and y saturate (±1), z is at the layer's edge.
        // x: 1.5*(-2*0.1) - 2*0.5 - 0.4 = -1.7
        // y: 1.5*(-0.6) - 0.2 - 0.4*1.0 = -1.5
        // z: 15 + 1.5*0.4 + 0.2 + 0.4 = 16.2
        close(f, [-1.7, -1.5, 16.2]);
    }

    #[test]
    fn nftsmc_surface_and_law_by_hand() {
        let g = gains();
        let s = nftsmc_surface(&g, &T);
        // x: 0.1 + 0.2 + 0.5 * 0.2^(5/3); 0.2^(5/3) = 0.068399...
        let p53 = |x: f64| x.powf(5.0 / 3.0);
        let want = [
            0.1 + 0.2 + 0.5 * p53(0.2),
            0.3 - 0.1 - 0.5 * p53(0.1),
            -0.2 + 0.1 + 1.0 * p53(0.05),
        ];
        close(s, want);
        let mut law = Law::new(LawKind::Nftsmc, g);
        let f = law.force(&T, 0.01);
        let r = 5.0 / 3.0;
        let curve = |b: f64, e: f64, ed: f64| b * r * e.abs().powf(r - 1.0) * ed;
        let fx = 1.5 * (-0.1 - curve(0.5, 0.2, 0.1)) - 2.0 * want[0] - 0.4;
        let fy = 1.5 * (-0.3 - curve(0.5, -0.1, 0.3)) - 2.0 * want[1] - 0.4;
        let fz = 1.5 * (2.0 * 0.2 - curve(1.0, 0.05, -0.2)) + 15.0
            - 2.0 * want[2]
            - 0.4 * (want[2] / 0.1);
        close(f, [fx, fy, fz]);
        // The non-singular part: |e|^(p/q - 1) stays finite at e = 0.
        let at_zero = Tracking { e: [0.0; 3], ..T };
        assert!(law.force(&at_zero, 0.01).iter().all(|v| v.is_finite()));
    }

    #[test]
    fn the_barrier_and_its_gradient_by_hand() {
        // d_s = 0.6: room = 0.36 - 0.05 = 0.31.
        let b = barrier(0.6, T.e).unwrap();
        assert!((b - (1.0 / 0.31f64).ln()).abs() < 1e-12);
        close(barrier_gradient(0.6, T.e), [0.4 / 0.31, -0.2 / 0.31, 0.0]);
        assert_eq!(barrier(0.6, [0.6, 0.0, 0.0]), None);
        // Past the edge: the gradient at 99 % of d_s along the same direction.
        let g = barrier_gradient(0.6, [1.2, 0.0, 0.0]);
        let room = 0.36 - 0.594f64.powi(2);
        close(g, [2.0 * 0.594 / room, 0.0, 0.0]);
        // NFTSMC-BF = NFTSMC - k_b grad B.
        let mut bf = Law::new(LawKind::NftsmcBf, gains());
        let mut plain = Law::new(LawKind::Nftsmc, gains());
        let (a, p) = (bf.force(&T, 0.01), plain.force(&T, 0.01));
        close(a, [p[0] - 0.2 * 0.4 / 0.31, p[1] + 0.2 * 0.2 / 0.31, p[2]]);
    }

    #[test]
    fn the_velocity_loop_by_hand() {
        let f = velocity_force(1.5, 10.0, [2.0, 2.0, 3.0], [1.0, 0.0, 0.5], [0.5, 0.2, 0.0]);
        close(f, [1.5, -0.6, 1.5 * (1.5 + 10.0)]);
    }
}
