//! The phase machine of a docking attempt: acquisition (fly toward the coarse robot estimate
//! at `δ_A` above it), tracking (hold `δ_T` above the marker until the Safety Period holds),
//! landing (descend at a bounded speed onto the plate), landed (rotors stopped). Tracking and
//! landing abort on a lost marker, a violated FOV barrier, a Safety Period not reached in time
//! or a robot trip, and landing on the robot's docking ending (a landing starts only on a
//! docking robot): the UAV climbs back to acquisition and retries, and gives up after
//! `max_retries`, or when the robot went down and stays down.

use serde::Serialize;

/// The land detector wants the UAV within this of its rest height above the plate, m ...
pub const SEATED_M: f64 = 0.04;
/// ... by a plate estimate whose newest marker fix is younger than this, s.
pub const SEATED_MARKER_AGE_S: f64 = 1.0;
/// Tracking starts once the horizontal error is within this share of d_s.
pub const ENTER_FRACTION: f64 = 0.6;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    Acquisition,
    Tracking,
    Landing,
    Landed,
    GaveUp,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Abort {
    MarkerLost,
    FovViolated,
    SafetyPeriodTimeout,
    RobotTrip,
    /// Tracking timed out and the robot never reported docking, though its status did not say
    /// its operator holds it: it cannot dock. A retry is spent.
    DockingRefused,
    /// The robot's status says its operator holds it: tracking stops at once without a retry
    /// spent, and the UAV gives up after [`PhaseParams::robot_held_give_up_s`] of it.
    OperatorHeld,
    /// Docking ended under the descending UAV (the operator's `dock off`, or the robot's own).
    DockingEnded,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PhaseParams {
    /// Acquisition height above the robot's plate, m.
    pub delta_a_m: f64,
    /// Tracking height above the plate, m.
    pub delta_t_m: f64,
    /// Descent speed in the landing phase, m/s.
    pub descent_mps: f64,
    /// Detections within the last [`PhaseParams::marker_lost_s`] needed to start tracking.
    pub acquire_detections: u32,
    /// No marker for this long aborts tracking or landing, s.
    pub marker_lost_s: f64,
    /// Below this height above the plate the marker may vanish (the camera is too close to
    /// see the whole tag): the landing goes on, on prediction, m.
    pub blind_below_m: f64,
    /// The FOV barrier's radius d_s: a horizontal error beyond it aborts, m.
    pub d_s_m: f64,
    /// Tracking this long without the Safety Period aborts, s.
    pub sp_timeout_s: f64,
    pub max_retries: u32,
    /// A robot once seen up that stays down (tripped, damped, sitting) or silent this long
    /// while the UAV waits in acquisition: it gives up rather than hover until its battery
    /// runs out, s.
    pub robot_down_give_up_s: f64,
    /// A robot whose operator holds it (docking refused until they release it) this long while
    /// the UAV waits in acquisition: it gives up, s.
    pub robot_held_give_up_s: f64,
    /// The land detector: the descent setpoint below the gear and the vertical speed relative
    /// to the plate under `touchdown_speed_mps` for `touchdown_hold_s`.
    pub touchdown_speed_mps: f64,
    pub touchdown_hold_s: f64,
    /// The gear's height under the centre of mass (where "on the plate" is), m.
    pub rest_height_m: f64,
    /// The landing setpoint goes this far below the rest height, pressing the gear down, m.
    pub press_m: f64,
}

/// What the machine looks at, once a control period.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PhaseInputs {
    pub t_s: f64,
    /// Marker detections within the last `marker_lost_s`.
    pub recent_detections: u32,
    /// Time since the newest marker detection (its capture), s (None: never seen).
    pub marker_age_s: Option<f64>,
    /// Horizontal distance from the (predicted) plate centre, m.
    pub horizontal_error_m: Option<f64>,
    /// Height of the centre of mass above the (predicted) plate, m.
    pub height_above_plate_m: Option<f64>,
    /// The UAV's vertical speed minus the plate's, m/s.
    pub relative_vz_mps: f64,
    /// Both Safety Period conditions hold.
    pub safety_period: bool,
    /// The robot is there and has not tripped (docking status).
    pub robot_ok: bool,
    /// ... and is docking: the UAV's request was granted and nobody ended it. A landing starts
    /// and goes on only on a docking robot, slowed to the docking limits.
    pub robot_docking: bool,
    /// The robot's operator holds it (its `stand`, `dock off`, ...): docking requests are
    /// refused until the operator releases it. The UAV waits at the acquisition height.
    pub robot_held: bool,
}

/// One change, for logs and the report.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Transition {
    pub t_s: f64,
    pub to: Phase,
    pub abort: Option<Abort>,
}

#[derive(Debug, Clone)]
pub struct PhaseMachine {
    p: PhaseParams,
    phase: Phase,
    since_s: f64,
    retries: u32,
    landing_from_m: f64,
    quiet_since_s: Option<f64>,
    /// The robot has been up (a platform) at least once.
    robot_seen_up: bool,
    /// Since when the robot has been down, once seen up.
    robot_down_since_s: Option<f64>,
    /// Since when the robot, up, has been held by its operator.
    robot_held_since_s: Option<f64>,
    pub transitions: Vec<Transition>,
}

impl PhaseMachine {
    pub fn new(p: PhaseParams, t_s: f64) -> PhaseMachine {
        PhaseMachine {
            p,
            phase: Phase::Acquisition,
            since_s: t_s,
            retries: 0,
            landing_from_m: p.delta_t_m,
            quiet_since_s: None,
            robot_seen_up: false,
            robot_down_since_s: None,
            robot_held_since_s: None,
            transitions: vec![Transition {
                t_s,
                to: Phase::Acquisition,
                abort: None,
            }],
        }
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    pub fn params(&self) -> &PhaseParams {
        &self.p
    }

    pub fn retries(&self) -> u32 {
        self.retries
    }

    /// Seconds in the current phase.
    pub fn in_phase_s(&self, t_s: f64) -> f64 {
        t_s - self.since_s
    }

    /// The height above the plate the UAV should hold now: `δ_A`, `δ_T`, or the descent
    /// (from where landing began, at `descent_mps`, down to `press_m` below the rest height).
    pub fn height_setpoint_m(&self, t_s: f64) -> f64 {
        match self.phase {
            Phase::Acquisition | Phase::GaveUp => self.p.delta_a_m,
            Phase::Tracking => self.p.delta_t_m,
            Phase::Landing | Phase::Landed => {
                let floor = self.p.rest_height_m - self.p.press_m;
                (self.landing_from_m - self.p.descent_mps * self.in_phase_s(t_s)).max(floor)
            }
        }
    }

    fn go(&mut self, t_s: f64, to: Phase, abort: Option<Abort>) -> Transition {
        self.phase = to;
        self.since_s = t_s;
        self.quiet_since_s = None;
        let tr = Transition { t_s, to, abort };
        self.transitions.push(tr);
        tr
    }

    fn abort(&mut self, t_s: f64, why: Abort) -> Transition {
        self.retries += 1;
        let to = if self.retries > self.p.max_retries {
            Phase::GaveUp
        } else {
            Phase::Acquisition
        };
        self.go(t_s, to, Some(why))
    }

    /// One step; returns the transition it made, if any.
    pub fn update(&mut self, i: &PhaseInputs) -> Option<Transition> {
        let p = self.p;
        let t = i.t_s;
        let marker_lost = i.marker_age_s.is_none_or(|a| a > p.marker_lost_s);
        let outside = i.horizontal_error_m.is_some_and(|e| e >= p.d_s_m);
        self.robot_seen_up |= i.robot_ok;
        let down_for_s = lasting(
            !i.robot_ok && self.robot_seen_up,
            &mut self.robot_down_since_s,
            t,
        );
        let held_for_s = lasting(i.robot_ok && i.robot_held, &mut self.robot_held_since_s, t);
        match self.phase {
            // A robot that went down and stayed down is not coming back soon.
            Phase::Acquisition if down_for_s >= p.robot_down_give_up_s => {
                Some(self.go(t, Phase::GaveUp, Some(Abort::RobotTrip)))
            }
            Phase::Acquisition if held_for_s >= p.robot_held_give_up_s => {
                Some(self.go(t, Phase::GaveUp, Some(Abort::OperatorHeld)))
            }
            // Tracking starts over the plate, well inside the barrier, on a robot whose
            // operator lets it dock.
            Phase::Acquisition => (i.recent_detections >= p.acquire_detections
                && i.robot_ok
                && !i.robot_held
                && i.horizontal_error_m
                    .is_some_and(|e| e < ENTER_FRACTION * p.d_s_m))
            .then(|| self.go(t, Phase::Tracking, None)),
            Phase::Tracking => {
                if !i.robot_ok {
                    Some(self.abort(t, Abort::RobotTrip))
                } else if i.robot_held {
                    // The operator's decision, not a failed attempt: back to the acquisition
                    // height at once, no retry spent.
                    Some(self.go(t, Phase::Acquisition, Some(Abort::OperatorHeld)))
                } else if marker_lost {
                    Some(self.abort(t, Abort::MarkerLost))
                } else if outside {
                    Some(self.abort(t, Abort::FovViolated))
                } else if i.safety_period && i.robot_docking {
                    self.landing_from_m = i.height_above_plate_m.unwrap_or(p.delta_t_m);
                    Some(self.go(t, Phase::Landing, None))
                } else if self.in_phase_s(t) > p.sp_timeout_s {
                    let why = if i.robot_docking {
                        Abort::SafetyPeriodTimeout
                    } else {
                        Abort::DockingRefused
                    };
                    Some(self.abort(t, why))
                } else {
                    None
                }
            }
            Phase::Landing => {
                let low = i.height_above_plate_m.is_some_and(|h| h < p.blind_below_m);
                if !i.robot_ok {
                    Some(self.abort(t, Abort::RobotTrip))
                } else if !i.robot_docking {
                    // The operator's word outranks the UAV's, down to the plate.
                    Some(self.abort(t, Abort::DockingEnded))
                } else if marker_lost && !low {
                    Some(self.abort(t, Abort::MarkerLost))
                } else if outside && !low {
                    Some(self.abort(t, Abort::FovViolated))
                } else {
                    // On the plate by its own estimate too: the set point alone is no proof
                    // (a plate predicted too low would land the UAV in the air).
                    let pressing = self.height_setpoint_m(t) < p.rest_height_m;
                    let seated = i
                        .height_above_plate_m
                        .is_some_and(|h| h < p.rest_height_m + SEATED_M)
                        && i.marker_age_s.is_some_and(|a| a < SEATED_MARKER_AGE_S);
                    let quiet =
                        pressing && seated && i.relative_vz_mps.abs() < p.touchdown_speed_mps;
                    if !quiet {
                        self.quiet_since_s = None;
                        None
                    } else {
                        let since = *self.quiet_since_s.get_or_insert(t);
                        (t - since >= p.touchdown_hold_s).then(|| self.go(t, Phase::Landed, None))
                    }
                }
            }
            Phase::Landed | Phase::GaveUp => None,
        }
    }
}

/// How long `now` has held without a break up to `t_s` (0 when it does not hold), with `since`
/// the time it began.
fn lasting(now: bool, since: &mut Option<f64>, t_s: f64) -> f64 {
    if !now {
        *since = None;
        return 0.0;
    }
    t_s - *since.get_or_insert(t_s)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> PhaseParams {
        PhaseParams {
            delta_a_m: 1.5,
            delta_t_m: 0.8,
            descent_mps: 0.3,
            acquire_detections: 3,
            marker_lost_s: 0.5,
            blind_below_m: 0.3,
            d_s_m: 0.6,
            sp_timeout_s: 10.0,
            max_retries: 1,
            robot_down_give_up_s: 5.0,
            robot_held_give_up_s: 20.0,
            touchdown_speed_mps: 0.1,
            touchdown_hold_s: 0.2,
            rest_height_m: 0.112,
            press_m: 0.05,
        }
    }

    /// A machine with retries to spare.
    fn patient() -> PhaseMachine {
        PhaseMachine::new(
            PhaseParams {
                max_retries: 5,
                ..params()
            },
            0.0,
        )
    }

    fn seen(t_s: f64) -> PhaseInputs {
        PhaseInputs {
            t_s,
            recent_detections: 10,
            marker_age_s: Some(0.04),
            horizontal_error_m: Some(0.05),
            height_above_plate_m: Some(0.8),
            relative_vz_mps: 0.0,
            safety_period: false,
            robot_ok: true,
            robot_docking: true,
            robot_held: false,
        }
    }

    #[test]
    fn a_clean_attempt_goes_through_every_phase_and_descends_at_its_speed() {
        let mut m = PhaseMachine::new(params(), 0.0);
        let few = PhaseInputs {
            recent_detections: 2,
            ..seen(1.0)
        };
        assert_eq!(m.update(&few), None);
        // Seen, but 0.4 m off (more than 0.6 d_s): not yet.
        let off = PhaseInputs {
            horizontal_error_m: Some(0.4),
            ..seen(1.05)
        };
        assert_eq!(m.update(&off), None);
        assert_eq!(m.update(&seen(1.1)).unwrap().to, Phase::Tracking);
        assert_eq!(m.height_setpoint_m(1.2), 0.8);
        assert_eq!(m.update(&seen(3.0)), None);
        let sp = PhaseInputs {
            safety_period: true,
            height_above_plate_m: Some(0.75),
            ..seen(4.0)
        };
        assert_eq!(m.update(&sp).unwrap().to, Phase::Landing);
        // 0.75 m down at 0.3 m/s: 0.45 m one second in; the floor 0.062 m after 2.3 s.
        assert!((m.height_setpoint_m(5.0) - 0.45).abs() < 1e-12);
        assert!((m.height_setpoint_m(9.0) - 0.062).abs() < 1e-12);
        // Marker gone close to the plate: the landing goes on.
        let blind = PhaseInputs {
            marker_age_s: Some(2.0),
            height_above_plate_m: Some(0.2),
            relative_vz_mps: -0.3,
            ..seen(6.5)
        };
        assert_eq!(m.update(&blind), None);
        // The setpoint is below the gear from 6.13 s on; still for 0.2 s: landed.
        // Still, but its estimate puts it 0.2 m above the plate: not landed.
        let hovering = PhaseInputs {
            relative_vz_mps: 0.02,
            marker_age_s: Some(0.2),
            ..blind
        };
        assert_eq!(m.update(&hovering.at(6.6)), None);
        assert_eq!(m.update(&hovering.at(6.9)), None);
        let still = |t| {
            PhaseInputs {
                height_above_plate_m: Some(0.12),
                ..hovering
            }
            .at(t)
        };
        assert_eq!(m.update(&still(6.7)), None);
        assert_eq!(m.update(&still(6.85)), None);
        assert_eq!(m.update(&still(6.9)).unwrap().to, Phase::Landed);
        let phases: Vec<Phase> = m.transitions.iter().map(|t| t.to).collect();
        assert_eq!(
            phases,
            [
                Phase::Acquisition,
                Phase::Tracking,
                Phase::Landing,
                Phase::Landed
            ]
        );
    }

    impl PhaseInputs {
        fn at(self, t_s: f64) -> PhaseInputs {
            PhaseInputs { t_s, ..self }
        }
    }

    #[test]
    fn aborts_retry_then_give_up() {
        let mut m = PhaseMachine::new(params(), 0.0);
        m.update(&seen(1.0));
        // Marker lost for 0.6 s while tracking: back to acquisition.
        let lost = PhaseInputs {
            marker_age_s: Some(0.6),
            ..seen(2.0)
        };
        let tr = m.update(&lost).unwrap();
        assert_eq!(
            (tr.to, tr.abort),
            (Phase::Acquisition, Some(Abort::MarkerLost))
        );
        assert_eq!(m.height_setpoint_m(2.1), 1.5);
        m.update(&seen(3.0));
        // The second abort (FOV) exceeds max_retries = 1.
        let out = PhaseInputs {
            horizontal_error_m: Some(0.6),
            ..seen(4.0)
        };
        let tr = m.update(&out).unwrap();
        assert_eq!((tr.to, tr.abort), (Phase::GaveUp, Some(Abort::FovViolated)));
        assert_eq!(m.update(&seen(5.0)), None);
    }

    #[test]
    fn a_trip_or_a_slow_safety_period_aborts() {
        let mut m = patient();
        m.update(&seen(1.0));
        assert_eq!(m.update(&seen(11.0)), None);
        let tr = m.update(&seen(11.2)).unwrap();
        assert_eq!(tr.abort, Some(Abort::SafetyPeriodTimeout));
        m.update(&seen(12.0));
        let trip = PhaseInputs {
            robot_ok: false,
            ..seen(12.5)
        };
        assert_eq!(m.update(&trip).unwrap().abort, Some(Abort::RobotTrip));
        // No acquisition of a robot that is not there.
        assert_eq!(m.update(&trip.at(13.0)), None);
        assert_eq!(m.retries(), 2);
    }

    #[test]
    fn no_landing_on_a_robot_that_is_not_docking() {
        let mut m = patient();
        m.update(&seen(1.0));
        // Calm, but the robot has not granted docking (and its status does not say why): no
        // descent, and the tracking timeout spends a retry.
        let refusing = PhaseInputs {
            safety_period: true,
            robot_docking: false,
            ..seen(2.0)
        };
        assert_eq!(m.update(&refusing), None);
        assert_eq!(m.phase(), Phase::Tracking);
        assert_eq!(m.height_setpoint_m(2.0), 0.8);
        let tr = m.update(&refusing.at(11.2)).unwrap();
        assert_eq!(
            (tr.to, tr.abort),
            (Phase::Acquisition, Some(Abort::DockingRefused))
        );
        // Granted: it lands; docking ended under it: it climbs away.
        m.update(&seen(12.0));
        let sp = PhaseInputs {
            safety_period: true,
            ..seen(13.0)
        };
        assert_eq!(m.update(&sp).unwrap().to, Phase::Landing);
        let ended = PhaseInputs {
            robot_docking: false,
            height_above_plate_m: Some(0.2),
            ..seen(14.0)
        };
        let tr = m.update(&ended).unwrap();
        assert_eq!(
            (tr.to, tr.abort),
            (Phase::Acquisition, Some(Abort::DockingEnded))
        );
        assert_eq!(m.height_setpoint_m(14.1), 1.5);
    }

    #[test]
    fn a_held_robot_is_waited_for_at_the_acquisition_height_without_spending_retries() {
        let mut m = PhaseMachine::new(params(), 0.0);
        let held = PhaseInputs {
            robot_held: true,
            robot_docking: false,
            ..seen(1.0)
        };
        // Over the plate, but its operator holds it: no tracking.
        assert_eq!(m.update(&held), None);
        assert_eq!(m.update(&held.at(15.0)), None);
        assert_eq!(m.height_setpoint_m(15.0), 1.5);
        // Released: tracking. Held again: back up at once, and no retry spent (one allowed).
        assert_eq!(m.update(&seen(16.0)).unwrap().to, Phase::Tracking);
        let tr = m.update(&held.at(17.0)).unwrap();
        assert_eq!(
            (tr.to, tr.abort),
            (Phase::Acquisition, Some(Abort::OperatorHeld))
        );
        assert_eq!(m.retries(), 0);
        assert_eq!(m.update(&seen(18.0)).unwrap().to, Phase::Tracking);
        m.update(&held.at(18.5));
        // Held for robot_held_give_up_s (20 s) in acquisition: it gives up.
        assert_eq!(m.update(&held.at(38.0)), None);
        let tr = m.update(&held.at(38.6)).unwrap();
        assert_eq!(
            (tr.to, tr.abort),
            (Phase::GaveUp, Some(Abort::OperatorHeld))
        );
    }

    #[test]
    fn a_robot_that_stays_down_is_given_up_on_but_not_one_still_starting() {
        let mut m = PhaseMachine::new(params(), 0.0);
        // Not up yet (the service starting, the stand-up not begun): the UAV waits.
        let down = PhaseInputs {
            robot_ok: false,
            ..seen(1.0)
        };
        assert_eq!(m.update(&down.at(1.0)), None);
        assert_eq!(m.update(&down.at(30.0)), None);
        assert_eq!(m.phase(), Phase::Acquisition);
        // Up, tracking, then a trip: back to acquisition, and a short trip (cleared, stood up)
        // is waited out.
        assert_eq!(m.update(&seen(31.0)).unwrap().to, Phase::Tracking);
        let tr = m.update(&down.at(32.0)).unwrap();
        assert_eq!(
            (tr.to, tr.abort),
            (Phase::Acquisition, Some(Abort::RobotTrip))
        );
        assert_eq!(m.update(&down.at(36.9)), None);
        assert_eq!(m.update(&seen(37.0)).unwrap().to, Phase::Tracking);
        // A second trip is one retry too many.
        m.update(&down.at(38.0));
        assert_eq!(m.phase(), Phase::GaveUp);
        // With retries to spare, a robot down for 5 s in acquisition is given up on.
        let mut m = patient();
        m.update(&seen(1.0));
        m.update(&down.at(2.0));
        assert_eq!(m.update(&down.at(6.9)), None);
        let tr = m.update(&down.at(7.0)).unwrap();
        assert_eq!((tr.to, tr.abort), (Phase::GaveUp, Some(Abort::RobotTrip)));
    }
}
