//! Did the UAV land? Judged from the plant's ground truth alone, whatever the UAV believes:
//!
//! - **landed**: its first touch is a foot on the plate, at a relative speed (UAV minus plate)
//!   of at most [`TOUCHDOWN_SPEED_MAX_MPS`], all four feet come to rest on the plate, and
//!   [`STAY_S`] after the rotors went idle all four are still on it;
//! - **crashed**: the frame hits something, or the first touch is faster than the bound, or
//!   the UAV ends up more than [`CRASH_TILT_RAD`] from level;
//! - **missed**: it touched down anywhere else (ground, legs, trunk), or slid off the plate;
//! - otherwise nothing has happened yet (the client's own outcome — aborted, timeout — says
//!   why).
//!
//! The speed bound is this project's: the landing-on-moving-platform studies set none; the
//! Iris' gear and the acrylic plate take 0.5 m/s (a 1.3 cm free fall) without a bounce here.

use nalgebra::Vector3;
use serde::Serialize;

use crate::plant::uav::{PLATE_HALF_M, REST_HEIGHT_M, Touch, UavTruth, quat};

pub const TOUCHDOWN_SPEED_MAX_MPS: f64 = 0.5;
/// How long the UAV must stay on the plate with its rotors idle.
pub const STAY_S: f64 = 2.0;
pub const CRASH_TILT_RAD: f64 = 1.0;
/// Seated: the centre of mass within this of its rest height above the plate, m.
pub const SEATED_M: f64 = 0.03;
/// Climbed this far, the UAV is in flight, m.
pub const AIRBORNE_M: f64 = 0.2;
/// Rotors slower than this are idle, rad/s.
pub const IDLE_SPEED_RADPS: f64 = 50.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    Landed,
    Missed,
    Crashed,
    /// Nothing decided (in the air, or on the plate for less than [`STAY_S`] idle).
    Pending,
}

/// The first touch of the gear.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Touchdown {
    pub time_s: f64,
    pub what: Touch,
    /// The gear's centre (under the centre of mass) in the plate frame, x and y, m.
    pub offset_m: [f64; 2],
    /// UAV velocity minus the plate's, world frame, m/s.
    pub rel_vel_mps: [f64; 3],
    pub plate_tilt_deg: f64,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct UavJudge {
    /// UTC of the touchdown, where the caller notes it (the plant's server does).
    pub touchdown_utc_ns: Option<u64>,
    /// Touches count once the UAV has left the ground it starts on (every foot free, and
    /// its centre of mass this far above where it stood).
    pub airborne_s: Option<f64>,
    start_z_m: Option<f64>,
    pub touchdown: Option<Touchdown>,
    /// When all four feet were first on the plate together.
    pub all_feet_on_plate_s: Option<f64>,
    /// Since when the rotors have been idle with all four feet on the plate.
    idle_on_plate_since_s: Option<f64>,
    pub stayed: bool,
    pub crashed: Option<String>,
    pub missed: Option<String>,
    /// The last truth seen.
    pub last: Option<UavTruth>,
}

impl UavJudge {
    pub fn add(&mut self, t: &UavTruth) {
        self.last = Some(*t);
        if self.verdict() != Verdict::Pending {
            return;
        }
        let start_z = *self.start_z_m.get_or_insert(t.pos_m[2]);
        if self.airborne_s.is_none() {
            let free = t.feet.iter().all(|f| *f == Touch::Nothing) && t.frame == Touch::Nothing;
            if free && t.pos_m[2] > start_z + AIRBORNE_M {
                self.airborne_s = Some(t.time_s);
            }
            return;
        }
        if t.frame != Touch::Nothing {
            self.crashed = Some(format!("the frame hit the {:?}", t.frame).to_lowercase());
            return;
        }
        let up = quat(t.quat_wxyz) * Vector3::z();
        if up.z.clamp(-1.0, 1.0).acos() > CRASH_TILT_RAD {
            self.crashed = Some("tipped over".into());
            return;
        }
        let touching = t.feet.iter().find(|f| **f != Touch::Nothing);
        if let (None, Some(what)) = (self.touchdown, touching) {
            let centre = Vector3::from(t.pos_m);
            let p = t.in_plate_frame([centre.x, centre.y, centre.z]);
            let rel = std::array::from_fn(|i| t.vel_world_mps[i] - t.plate_vel_mps[i]);
            let td = Touchdown {
                time_s: t.time_s,
                what: *what,
                offset_m: [p[0], p[1]],
                rel_vel_mps: rel,
                plate_tilt_deg: t.plate_tilt_rad().to_degrees(),
            };
            self.touchdown = Some(td);
            if *what != Touch::Plate {
                self.missed = Some(format!("first touch on the {what:?}").to_lowercase());
                return;
            }
            if Vector3::from(rel).norm() > TOUCHDOWN_SPEED_MAX_MPS {
                self.crashed = Some(format!(
                    "touched down at {:.2} m/s relative",
                    Vector3::from(rel).norm()
                ));
                return;
            }
        }
        if self.touchdown.is_none() {
            return;
        }
        if let Some(f) = t
            .feet
            .iter()
            .find(|f| **f != Touch::Plate && **f != Touch::Nothing)
        {
            self.missed = Some(format!("a foot touched the {f:?}").to_lowercase());
            return;
        }
        let all_on = t.feet.iter().all(|f| *f == Touch::Plate);
        if all_on && self.all_feet_on_plate_s.is_none() {
            self.all_feet_on_plate_s = Some(t.time_s);
        }
        // Where the UAV sits: its centre over the plate, the gear down on it (contacts of a
        // foot on a trotting robot flicker, the position does not).
        let p = t.in_plate_frame(t.pos_m);
        let over = p[0].abs() <= PLATE_HALF_M[0] && p[1].abs() <= PLATE_HALF_M[1];
        let seated = over && (p[2] - REST_HEIGHT_M).abs() <= SEATED_M;
        let idle = t.rotor_speed_radps.iter().all(|w| *w < IDLE_SPEED_RADPS);
        match (idle, self.idle_on_plate_since_s) {
            (true, None) if all_on && seated => self.idle_on_plate_since_s = Some(t.time_s),
            (true, Some(since)) => {
                if !over {
                    self.missed = Some("slid off the plate with the rotors idle".into());
                } else if !seated {
                    self.missed = Some("lifted off the plate with the rotors idle".into());
                } else if t.time_s - since >= STAY_S {
                    self.stayed = true;
                }
            }
            (false, _) => self.idle_on_plate_since_s = None,
            _ => {}
        }
    }

    pub fn verdict(&self) -> Verdict {
        if self.crashed.is_some() {
            Verdict::Crashed
        } else if self.missed.is_some() {
            Verdict::Missed
        } else if self.stayed {
            Verdict::Landed
        } else {
            Verdict::Pending
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A judge that has seen the UAV take off from the ground.
    fn flying() -> UavJudge {
        let mut j = UavJudge::default();
        j.add(&at(0.0, 0.112, 0.0, Touch::Ground, 0.0));
        j.add(&at(0.5, 0.8, 0.0, Touch::Nothing, 800.0));
        assert!(j.airborne_s.is_some());
        j
    }

    fn at(t_s: f64, z: f64, vz: f64, feet: Touch, rotors: f64) -> UavTruth {
        UavTruth {
            time_s: t_s,
            pos_m: [1.03, 0.02, z],
            quat_wxyz: [1.0, 0.0, 0.0, 0.0],
            vel_world_mps: [0.3, 0.0, vz],
            rotor_speed_radps: [rotors; 4],
            feet: [feet; 4],
            plate_pos_m: [1.0, 0.0, 0.5],
            plate_quat_wxyz: [1.0, 0.0, 0.0, 0.0],
            plate_vel_mps: [0.28, 0.0, 0.0],
            ..UavTruth::default()
        }
    }

    #[test]
    fn a_slow_touch_on_the_plate_then_two_idle_seconds_is_a_landing() {
        let mut j = flying();
        j.add(&at(0.6, 0.8, -0.3, Touch::Nothing, 800.0));
        j.add(&at(1.0, 0.612, -0.3, Touch::Plate, 800.0));
        let td = j.touchdown.unwrap();
        assert!((td.offset_m[0] - 0.03).abs() < 1e-9 && (td.offset_m[1] - 0.02).abs() < 1e-9);
        assert!((td.rel_vel_mps[0] - 0.02).abs() < 1e-9 && (td.rel_vel_mps[2] + 0.3).abs() < 1e-9);
        j.add(&at(1.2, 0.612, 0.0, Touch::Plate, 10.0));
        j.add(&at(3.1, 0.612, 0.0, Touch::Plate, 0.0));
        assert_eq!(j.verdict(), Verdict::Pending);
        j.add(&at(3.2, 0.612, 0.0, Touch::Plate, 0.0));
        assert_eq!(j.verdict(), Verdict::Landed);
    }

    #[test]
    fn fast_elsewhere_or_sliding_off_is_no_landing() {
        let mut fast = flying();
        fast.add(&at(1.0, 0.612, -0.9, Touch::Plate, 800.0));
        assert_eq!(fast.verdict(), Verdict::Crashed);
        let mut ground = flying();
        ground.add(&at(1.0, 0.112, -0.2, Touch::Ground, 800.0));
        assert_eq!(ground.verdict(), Verdict::Missed);
        let mut slid = flying();
        slid.add(&at(1.0, 0.612, -0.2, Touch::Plate, 0.0));
        // A foot's contact flickers: still seated.
        slid.add(&at(1.5, 0.612, 0.0, Touch::Nothing, 0.0));
        assert_eq!(slid.verdict(), Verdict::Pending);
        let mut off = at(2.0, 0.612, 0.0, Touch::Plate, 0.0);
        off.pos_m[1] = 0.25;
        slid.add(&off);
        assert_eq!(slid.verdict(), Verdict::Missed);
    }
}
