//! The scenes of the MuJoCo plant: terrain geoms (class `terrain`) added to the one model file.
//!
//! The robot starts lying at the origin facing +x; terrain starts [`START_GAP_M`] ahead of it.
//! Lengths are in metres along x; every terrain piece is [`LANE_WIDTH_M`] wide, centred on y = 0.
//!
//! | name | what |
//! |---|---|
//! | `flat` | the model's floor only |
//! | `slope:<deg>` | the robot lies ON an incline of `<deg>` degrees (uphill toward +x when positive), which runs from 3 m behind to 12 m ahead of it and meets the floor at its low end |
//! | `stairs:<cm>` | one stairs level (below) with `<cm>` steps |
//! | `track:stairs` | 10 stairs levels in a row, steps 10 cm + 1 cm per level |
//! | `track:slopes` | 10 slope levels in a row, 0.15 rad + 0.05 rad per level |
//!
//! A stairs level is 8 m: 20 treads of 0.4 m, the first ten at 1..=10 step heights (up), the
//! next ten at 9..=0 step heights (down), each a solid block from the floor. A slope level is
//! 8 m: 4 m up at the angle, 4 m down at the same angle, back to the floor. The scene XML is the
//! model file with the terrain geoms inserted before its closing `</worldbody>`; the ground
//! friction (sliding coefficient) is then set on every geom of the world body.

use std::fmt::Write as _;

/// Terrain starts this far ahead of the trunk's start (it is 0.65 m long).
pub const START_GAP_M: f64 = 1.0;
/// The width of every terrain piece.
pub const LANE_WIDTH_M: f64 = 4.0;
/// One level of a track.
pub const LEVEL_LENGTH_M: f64 = 8.0;
pub const TRACK_LEVELS: u32 = 10;
const TREAD_M: f64 = 0.4;
const TREADS_PER_SIDE: u32 = 10;
/// A slope scene's incline reaches this far behind and ahead of the start.
const SLOPE_BEHIND_M: f64 = 3.0;
const SLOPE_AHEAD_M: f64 = 12.0;
/// Half the thickness of a ramp slab.
const RAMP_HALF_THICKNESS_M: f64 = 0.05;
pub const MAX_SLOPE_DEG: f64 = 40.0;
pub const MAX_STEP_CM: f64 = 30.0;

/// The terrain's place in the world: x along the lane, y = 0 its centre line.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Extent {
    /// Past |y| = this the trunk is beside the terrain, m.
    pub lane_half_width_m: f64,
    /// The terrain's first and last x, m.
    pub from_x_m: f64,
    pub to_x_m: f64,
}

/// A scene name that is not one of the scenes.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "unknown scene {0:?}: expected flat, slope:<deg> (|deg| <= {MAX_SLOPE_DEG}), \
     stairs:<step cm> (0 < cm <= {MAX_STEP_CM}), track:stairs or track:slopes"
)]
pub struct SceneError(pub String);

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Scene {
    Flat,
    Slope { deg: f64 },
    Stairs { step_m: f64 },
    TrackStairs,
    TrackSlopes,
}

impl std::str::FromStr for Scene {
    type Err = SceneError;

    fn from_str(s: &str) -> Result<Scene, SceneError> {
        let bad = || SceneError(s.to_owned());
        let num = |v: &str| v.trim().parse::<f64>().ok().filter(|x| x.is_finite());
        match s.trim().split_once(':') {
            None if s.trim() == "flat" => Ok(Scene::Flat),
            Some(("slope", v)) => match num(v) {
                Some(deg) if deg.abs() <= MAX_SLOPE_DEG => Ok(Scene::Slope { deg }),
                _ => Err(bad()),
            },
            Some(("stairs", v)) => match num(v) {
                Some(cm) if cm > 0.0 && cm <= MAX_STEP_CM => {
                    Ok(Scene::Stairs { step_m: cm / 100.0 })
                }
                _ => Err(bad()),
            },
            Some(("track", "stairs")) => Ok(Scene::TrackStairs),
            Some(("track", "slopes")) => Ok(Scene::TrackSlopes),
            _ => Err(bad()),
        }
    }
}

impl std::fmt::Display for Scene {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Scene::Flat => write!(f, "flat"),
            Scene::Slope { deg } => write!(f, "slope:{deg}"),
            Scene::Stairs { step_m } => write!(f, "stairs:{}", step_m * 100.0),
            Scene::TrackStairs => write!(f, "track:stairs"),
            Scene::TrackSlopes => write!(f, "track:slopes"),
        }
    }
}

/// Step height of stairs level `level` (0-based) of `track:stairs`.
pub fn track_step_m(level: u32) -> f64 {
    0.10 + 0.01 * level as f64
}

/// Angle of slope level `level` (0-based) of `track:slopes`.
pub fn track_slope_rad(level: u32) -> f64 {
    0.15 + 0.05 * level as f64
}

impl Scene {
    /// The levels of the scene: (start x, kind) in order.
    fn levels(&self) -> Vec<(f64, Level)> {
        let at = |k: u32| START_GAP_M + LEVEL_LENGTH_M * k as f64;
        match *self {
            Scene::Flat | Scene::Slope { .. } => Vec::new(),
            Scene::Stairs { step_m } => vec![(at(0), Level::Stairs(step_m))],
            Scene::TrackStairs => (0..TRACK_LEVELS)
                .map(|k| (at(k), Level::Stairs(track_step_m(k))))
                .collect(),
            Scene::TrackSlopes => (0..TRACK_LEVELS)
                .map(|k| (at(k), Level::Slope(track_slope_rad(k))))
                .collect(),
        }
    }

    /// The incline of a slope scene: z = tan(θ) x + c over x in [−3, 12].
    fn incline(&self) -> Option<(f64, f64)> {
        match *self {
            Scene::Slope { deg } => {
                let t = deg.to_radians().tan();
                let c = -(t * -SLOPE_BEHIND_M).min(t * SLOPE_AHEAD_M);
                Some((t, c))
            }
            _ => None,
        }
    }

    /// Where the terrain lies (None on flat ground): a script tells a walk over it from a walk
    /// off its side or short of its end with these, not with copies of this module's constants.
    pub fn extent(&self) -> Option<Extent> {
        let lane_half_width_m = LANE_WIDTH_M / 2.0;
        if self.incline().is_some() {
            return Some(Extent {
                lane_half_width_m,
                from_x_m: -SLOPE_BEHIND_M,
                to_x_m: SLOPE_AHEAD_M,
            });
        }
        let levels = self.levels();
        let (first, last) = (levels.first()?, levels.last()?);
        Some(Extent {
            lane_half_width_m,
            from_x_m: first.0,
            to_x_m: last.0 + LEVEL_LENGTH_M,
        })
    }

    /// The height of the ground at `x` on the centre line (the terrain's top surface).
    pub fn ground_height_m(&self, x: f64) -> f64 {
        if let Some((t, c)) = self.incline() {
            return if (-SLOPE_BEHIND_M..=SLOPE_AHEAD_M).contains(&x) {
                t * x + c
            } else {
                0.0
            };
        }
        for (x0, level) in self.levels() {
            let u = x - x0;
            if (0.0..LEVEL_LENGTH_M).contains(&u) {
                return level.height_m(u);
            }
        }
        0.0
    }

    /// The 0-based level under `x`, on a scene with levels.
    pub fn level_at(&self, x: f64) -> Option<u32> {
        let levels = self.levels();
        if levels.is_empty() || x < START_GAP_M {
            return None;
        }
        let k = ((x - START_GAP_M) / LEVEL_LENGTH_M).floor() as u32;
        Some(k.min(levels.len() as u32 - 1))
    }

    /// Where the robot starts: the ground height under the trunk and the ground's pitch (rad,
    /// the trunk's pitch when it lies flat on it; nose up is negative, as the IMU reports it).
    pub fn start(&self) -> (f64, f64) {
        match self.incline() {
            Some((t, c)) => (c, -t.atan()),
            None => (0.0, 0.0),
        }
    }

    /// The terrain geoms, MJCF, to go inside `<worldbody>`.
    pub fn terrain_mjcf(&self) -> String {
        let mut out = String::new();
        let half_w = LANE_WIDTH_M / 2.0;
        if self.incline().is_some() {
            let (x_lo, x_hi) = (-SLOPE_BEHIND_M, SLOPE_AHEAD_M);
            let (z_lo, z_hi) = (self.ground_height_m(x_lo), self.ground_height_m(x_hi));
            ramp(&mut out, "slope", [x_lo, z_lo], [x_hi, z_hi], half_w);
            return out;
        }
        for (k, (x0, level)) in self.levels().into_iter().enumerate() {
            match level {
                Level::Stairs(_) => {
                    for i in 0..2 * TREADS_PER_SIDE {
                        let height = level.height_m(i as f64 * TREAD_M + TREAD_M / 2.0);
                        if height <= 0.0 {
                            continue;
                        }
                        let cx = x0 + (i as f64 + 0.5) * TREAD_M;
                        let _ = writeln!(
                            out,
                            r#"    <geom name="stairs{k}_{i}" class="terrain" type="box" pos="{cx:.4} 0 {:.4}" size="{:.4} {half_w:.4} {:.4}"/>"#,
                            height / 2.0,
                            TREAD_M / 2.0,
                            height / 2.0
                        );
                    }
                }
                Level::Slope(a) => {
                    let half = LEVEL_LENGTH_M / 2.0;
                    let top = half * a.tan();
                    ramp(
                        &mut out,
                        &format!("up{k}"),
                        [x0, 0.0],
                        [x0 + half, top],
                        half_w,
                    );
                    ramp(
                        &mut out,
                        &format!("down{k}"),
                        [x0 + half, top],
                        [x0 + LEVEL_LENGTH_M, 0.0],
                        half_w,
                    );
                }
            }
        }
        out
    }

    /// The model file's XML with this scene's terrain in it.
    pub fn compose(&self, model_xml: &str) -> Result<String, String> {
        let at = model_xml
            .rfind("</worldbody>")
            .ok_or("the model file has no </worldbody>")?;
        let mut xml = String::with_capacity(model_xml.len() + 4096);
        xml.push_str(&model_xml[..at]);
        let _ = writeln!(xml, "    <!-- scene {self} -->");
        xml.push_str(&self.terrain_mjcf());
        xml.push_str("  ");
        xml.push_str(&model_xml[at..]);
        Ok(xml)
    }
}

#[derive(Debug, Clone, Copy)]
enum Level {
    Stairs(f64),
    Slope(f64),
}

impl Level {
    /// Height at `u` metres into the level.
    fn height_m(self, u: f64) -> f64 {
        match self {
            Level::Stairs(h) => {
                let i = (u / TREAD_M).floor() as i64;
                let n = TREADS_PER_SIDE as i64;
                let steps = if i < n { i + 1 } else { 2 * n - 1 - i };
                h * steps.clamp(0, n) as f64
            }
            Level::Slope(a) => {
                let half = LEVEL_LENGTH_M / 2.0;
                a.tan() * if u < half { u } else { LEVEL_LENGTH_M - u }
            }
        }
    }
}

/// A slab whose top surface runs from `a` to `b` (x, z) on the centre line.
fn ramp(out: &mut String, name: &str, a: [f64; 2], b: [f64; 2], half_w: f64) {
    let (dx, dz) = (b[0] - a[0], b[1] - a[1]);
    let len = (dx * dx + dz * dz).sqrt();
    let angle = dz.atan2(dx);
    // Top-surface normal (−sin, cos) in x-z; the slab's centre sits half a thickness below.
    let (nx, nz) = (-angle.sin(), angle.cos());
    let cx = (a[0] + b[0]) / 2.0 - RAMP_HALF_THICKNESS_M * nx;
    let cz = (a[1] + b[1]) / 2.0 - RAMP_HALF_THICKNESS_M * nz;
    let _ = writeln!(
        out,
        r#"    <geom name="{name}" class="terrain" type="box" pos="{cx:.5} 0 {cz:.5}" euler="0 {:.6} 0" size="{:.5} {half_w:.4} {RAMP_HALF_THICKNESS_M}"/>"#,
        -angle,
        len / 2.0
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_extent_is_where_the_terrain_geoms_are() {
        assert_eq!(Scene::Flat.extent(), None);
        let e = Scene::Stairs { step_m: 0.12 }.extent().unwrap();
        assert_eq!((e.lane_half_width_m, e.from_x_m, e.to_x_m), (2.0, 1.0, 9.0));
        // the level's last step down (one step high) ends at 8.6 m; its last tread is the floor
        let s = Scene::Stairs { step_m: 0.12 };
        assert!((s.ground_height_m(8.5) - 0.12).abs() < 1e-12);
        assert_eq!((s.ground_height_m(8.7), s.ground_height_m(9.1)), (0.0, 0.0));
        let e = Scene::TrackSlopes.extent().unwrap();
        assert_eq!((e.from_x_m, e.to_x_m), (1.0, 81.0));
        let e = Scene::Slope { deg: 10.0 }.extent().unwrap();
        assert_eq!((e.from_x_m, e.to_x_m), (-3.0, 12.0));
    }

    #[test]
    fn names_parse_and_bad_ones_are_refused() {
        assert_eq!("flat".parse::<Scene>(), Ok(Scene::Flat));
        assert_eq!("slope:15".parse::<Scene>(), Ok(Scene::Slope { deg: 15.0 }));
        assert_eq!(
            "stairs:12".parse::<Scene>(),
            Ok(Scene::Stairs { step_m: 0.12 })
        );
        assert_eq!("track:stairs".parse::<Scene>(), Ok(Scene::TrackStairs));
        for bad in [
            "",
            "hills",
            "slope",
            "slope:x",
            "slope:80",
            "stairs:0",
            "track:ice",
        ] {
            let e = bad.parse::<Scene>().unwrap_err().to_string();
            assert!(e.contains("expected flat"), "{bad}: {e}");
        }
    }

    #[test]
    fn tracks_follow_the_papers_levels() {
        let s = Scene::TrackStairs;
        // Level 0: 10 cm steps; the top of its 10th tread is 1 m high.
        assert!((s.ground_height_m(START_GAP_M + 0.2) - 0.10).abs() < 1e-9);
        assert!((s.ground_height_m(START_GAP_M + 3.9) - 1.0).abs() < 1e-9);
        assert!((s.ground_height_m(START_GAP_M + 7.9)).abs() < 1e-9);
        // Level 9: 19 cm steps.
        assert!((s.ground_height_m(START_GAP_M + 72.2) - 0.19).abs() < 1e-9);
        assert_eq!(s.level_at(START_GAP_M + 72.2), Some(9));
        let p = Scene::TrackSlopes;
        let x = START_GAP_M + 8.0 * 3.0 + 2.0;
        assert!((p.ground_height_m(x) - 2.0 * 0.30f64.tan()).abs() < 1e-9);
        assert_eq!(p.terrain_mjcf().matches("<geom").count(), 20);
    }

    #[test]
    fn the_slope_meets_the_floor_at_its_low_end_and_carries_the_start() {
        let s = Scene::Slope { deg: 15.0 };
        assert!(s.ground_height_m(-3.0).abs() < 1e-9);
        let (z, pitch) = s.start();
        assert!((z - 3.0 * 15f64.to_radians().tan()).abs() < 1e-9);
        assert!((pitch + 15f64.to_radians()).abs() < 1e-9);
        let d = Scene::Slope { deg: -10.0 };
        assert!(d.ground_height_m(12.0).abs() < 1e-9);
    }
}
