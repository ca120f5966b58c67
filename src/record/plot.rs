//! PNG figures from a recording: torso levelling (g_z, roll, pitch) with the docking periods
//! shaded, commanded vs estimated velocity, joint torques against their limits, and loop timing.
//! Text uses the DejaVu Sans font embedded in the binary, so nothing needs to be installed.

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::FontStyle;
use serde::Deserialize;

use crate::record::recorder::{
    TOPIC_IMU, TOPIC_JOINT_COMMANDS, TOPIC_JOINT_STATES, TOPIC_POLICY, TOPIC_STATE, TOPIC_TRUTH,
};
use crate::record::{RecordError, cdr, read_messages};
use crate::robot::joints::SDK_JOINT_NAMES;

static FONT: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/assets/fonts/DejaVuSans.ttf"
));
const FAMILY: &str = "sans-serif";

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        if plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_err() {
            tracing::error!("the embedded font does not load: figures will have no text");
        }
    });
}

/// The series a recording holds, times in seconds from its first tick.
#[derive(Debug, Default)]
pub struct Series {
    pub t_s: Vec<f64>,
    pub gz: Vec<f64>,
    pub roll_deg: Vec<f64>,
    pub pitch_deg: Vec<f64>,
    pub docking: Vec<bool>,
    pub command: Vec<[f64; 3]>,
    pub period_us: Vec<f64>,
    pub compute_us: Vec<f64>,
    /// Policy steps: time and estimated velocity.
    pub policy_t_s: Vec<f64>,
    pub est_vel_mps: Vec<[f64; 3]>,
    pub imu_t_s: Vec<f64>,
    pub yaw_rate_radps: Vec<f64>,
    pub tau_t_s: Vec<f64>,
    pub tau_est_nm: Vec<[f64; 12]>,
    pub tau_cmd_t_s: Vec<f64>,
    pub tau_cmd_nm: Vec<[f64; 12]>,
    pub torque_limit_nm: Option<[f64; 12]>,
    pub rate_hz: Option<f64>,
    /// Where a safety trip latched: time and cause.
    pub trips: Vec<(f64, String)>,
    /// Log times (ns) of the policy steps, for pairing with the truth.
    pub policy_log_ns: Vec<u64>,
    /// A simulated plant's ground truth: time (s, ns) and the trunk's body-frame velocity.
    pub truth_t_s: Vec<f64>,
    pub truth_log_ns: Vec<u64>,
    pub truth_vel_body_mps: Vec<[f64; 3]>,
}

/// The policy's velocity estimate against the true body-frame velocity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VelocityError {
    /// Policy steps with a truth sample within 10 ms.
    pub pairs: usize,
    /// RMS of estimate − truth, x / y / z, m/s.
    pub rms_mps: [f64; 3],
    /// RMS of the horizontal error, m/s.
    pub rms_xy_mps: f64,
}

impl std::fmt::Display for VelocityError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "velocity estimate vs truth ({} policy steps): RMS x {:.3}, y {:.3}, z {:.3} m/s, horizontal {:.3} m/s",
            self.pairs, self.rms_mps[0], self.rms_mps[1], self.rms_mps[2], self.rms_xy_mps
        )
    }
}

#[derive(Deserialize)]
struct TruthFields {
    vel_body_mps: [f64; 3],
}

/// A policy step further than this from every truth sample is not compared.
const MAX_PAIR_GAP_NS: u64 = 10_000_000;

#[derive(Deserialize)]
struct StateFields {
    docking: u8,
    rpy_rad: [f64; 3],
    gz: f64,
    command: [f64; 3],
    compute_ns: u64,
    period_ns: u64,
    tick: u64,
    trip: Option<String>,
}

#[derive(Deserialize)]
struct PolicyFields {
    est_vel_mps: [f64; 3],
}

fn twelve(v: &[f64]) -> Option<[f64; 12]> {
    v.try_into().ok()
}

impl Series {
    pub fn read(path: &Path) -> Result<Series, RecordError> {
        let mut s = Series::default();
        let mut t0: Option<u64> = None;
        let mut first_tick = true;
        let mut last_trip: Option<String> = None;
        let rep = read_messages(path, |m| {
            let t0 = *t0.get_or_insert(m.log_time_ns);
            let t = m.log_time_ns.saturating_sub(t0) as f64 * 1e-9;
            match m.channel.topic.as_str() {
                TOPIC_STATE => {
                    if s.rate_hz.is_none() {
                        s.rate_hz = m
                            .channel
                            .metadata
                            .get("rate_hz")
                            .and_then(|v| v.parse().ok());
                    }
                    let Ok(f) = serde_json::from_slice::<StateFields>(m.data) else {
                        return;
                    };
                    match (&f.trip, &last_trip) {
                        (Some(c), l) if l.as_ref() != Some(c) => {
                            s.trips.push((t, c.clone()));
                            last_trip = Some(c.clone());
                        }
                        (None, Some(_)) => last_trip = None,
                        _ => {}
                    }
                    s.t_s.push(t);
                    s.gz.push(f.gz);
                    s.roll_deg.push(f.rpy_rad[0].to_degrees());
                    s.pitch_deg.push(f.rpy_rad[1].to_degrees());
                    s.docking.push(f.docking != 0);
                    s.command.push(f.command);
                    // The first tick of a run has no previous tick to measure a period from.
                    if f.tick > 0 && !first_tick {
                        s.period_us.push(f.period_ns as f64 / 1e3);
                    }
                    first_tick = false;
                    s.compute_us.push(f.compute_ns as f64 / 1e3);
                }
                TOPIC_POLICY => {
                    if let Ok(f) = serde_json::from_slice::<PolicyFields>(m.data) {
                        s.policy_t_s.push(t);
                        s.policy_log_ns.push(m.log_time_ns);
                        s.est_vel_mps.push(f.est_vel_mps);
                    }
                }
                TOPIC_TRUTH => {
                    if let Ok(f) = serde_json::from_slice::<TruthFields>(m.data) {
                        s.truth_t_s.push(t);
                        s.truth_log_ns.push(m.log_time_ns);
                        s.truth_vel_body_mps.push(f.vel_body_mps);
                    }
                }
                TOPIC_IMU => {
                    if let Some(imu) = cdr::read_imu(m.data) {
                        s.imu_t_s.push(t);
                        s.yaw_rate_radps.push(imu.gyro_radps[2]);
                    }
                }
                TOPIC_JOINT_STATES => {
                    if let Some(e) = cdr::read_joint_state(m.data).and_then(|j| twelve(&j.effort)) {
                        s.tau_t_s.push(t);
                        s.tau_est_nm.push(e);
                    }
                }
                TOPIC_JOINT_COMMANDS => {
                    if s.torque_limit_nm.is_none() {
                        s.torque_limit_nm =
                            m.channel.metadata.get("effort_limit_nm").and_then(|v| {
                                let v: Vec<f64> =
                                    v.split(',').filter_map(|x| x.parse().ok()).collect();
                                twelve(&v)
                            });
                    }
                    if let Some(e) = cdr::read_joint_state(m.data).and_then(|j| twelve(&j.effort)) {
                        s.tau_cmd_t_s.push(t);
                        s.tau_cmd_nm.push(e);
                    }
                }
                _ => {}
            }
        })?;
        if let Some(why) = rep.damaged_at.and(rep.damage.as_ref()) {
            tracing::warn!("{}: {why}; plotting what was recovered", path.display());
        }
        if s.t_s.is_empty() {
            return Err(RecordError::Format {
                path: path.display().to_string(),
                message: "no /himha/state messages to plot".into(),
            });
        }
        Ok(s)
    }

    /// Each policy step's estimate against the truth sample nearest in time (None without truth).
    pub fn velocity_error(&self) -> Option<VelocityError> {
        let mut truth: Vec<(u64, [f64; 3])> = self
            .truth_log_ns
            .iter()
            .copied()
            .zip(self.truth_vel_body_mps.iter().copied())
            .collect();
        truth.sort_by_key(|t| t.0);
        let mut sum = [0.0; 3];
        let mut pairs = 0usize;
        for (ns, est) in self.policy_log_ns.iter().zip(&self.est_vel_mps) {
            let k = truth.partition_point(|t| t.0 < *ns);
            let near = [k.checked_sub(1), Some(k)]
                .into_iter()
                .flatten()
                .filter_map(|i| truth.get(i))
                .min_by_key(|t| t.0.abs_diff(*ns));
            let Some((tn, v)) = near else { continue };
            if tn.abs_diff(*ns) > MAX_PAIR_GAP_NS {
                continue;
            }
            for a in 0..3 {
                sum[a] += (est[a] - v[a]).powi(2);
            }
            pairs += 1;
        }
        (pairs > 0).then(|| {
            let n = pairs as f64;
            VelocityError {
                pairs,
                rms_mps: sum.map(|x| (x / n).sqrt()),
                rms_xy_mps: ((sum[0] + sum[1]) / n).sqrt(),
            }
        })
    }

    /// [start, end) of each stretch with D = 1, seconds.
    pub fn docking_spans(&self) -> Vec<(f64, f64)> {
        let mut spans = Vec::new();
        let mut start = None;
        for (i, &d) in self.docking.iter().enumerate() {
            match (d, start) {
                (true, None) => start = Some(self.t_s[i]),
                (false, Some(a)) => {
                    spans.push((a, self.t_s[i]));
                    start = None;
                }
                _ => {}
            }
        }
        if let Some(a) = start {
            spans.push((a, *self.t_s.last().unwrap_or(&a)));
        }
        spans
    }
}

/// Points to draw: at most about 2 × `buckets`, keeping each bucket's min and max so spikes stay.
fn decimate(t: &[f64], y: impl Fn(usize) -> f64, buckets: usize) -> Vec<(f64, f64)> {
    let n = t.len();
    if n <= 2 * buckets {
        return (0..n).map(|i| (t[i], y(i))).collect();
    }
    let per = n.div_ceil(buckets);
    let mut out = Vec::with_capacity(2 * buckets + 2);
    for start in (0..n).step_by(per) {
        let end = (start + per).min(n);
        let (mut lo, mut hi) = (start, start);
        for i in start..end {
            if y(i) < y(lo) {
                lo = i;
            }
            if y(i) > y(hi) {
                hi = i;
            }
        }
        let (a, b) = if lo <= hi { (lo, hi) } else { (hi, lo) };
        out.push((t[a], y(a)));
        if b != a {
            out.push((t[b], y(b)));
        }
    }
    out
}

fn range_of(values: impl Iterator<Item = f64>, pad_frac: f64, min_span: f64) -> Range<f64> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return -1.0..1.0;
    }
    let mid = (lo + hi) / 2.0;
    let span = (hi - lo).max(min_span);
    let half = span / 2.0 * (1.0 + pad_frac);
    mid - half..mid + half
}

const DOCK_FILL: RGBColor = RGBColor(120, 170, 255);
const C_BLUE: RGBColor = RGBColor(31, 119, 180);
const C_ORANGE: RGBColor = RGBColor(230, 120, 20);
const C_GREEN: RGBColor = RGBColor(44, 160, 44);
const C_RED: RGBColor = RGBColor(214, 39, 40);
const C_GREY: RGBColor = RGBColor(110, 110, 110);
const BUCKETS: usize = 1500;

type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

fn err(path: &Path) -> impl Fn(String) -> RecordError + '_ {
    move |message| RecordError::Plot {
        path: path.display().to_string(),
        message,
    }
}

macro_rules! tryp {
    ($e:expr, $path:expr) => {
        $e.map_err(|e| err($path)(e.to_string()))?
    };
}

/// Draws the docking spans as shaded bands over the full y range.
fn shade_docking<DB: DrawingBackend>(
    chart: &mut ChartContext<
        '_,
        DB,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
    spans: &[(f64, f64)],
    y: &Range<f64>,
    with_label: bool,
) -> Result<(), String> {
    let s = chart
        .draw_series(spans.iter().map(|&(a, b)| {
            Rectangle::new([(a, y.start), (b, y.end)], DOCK_FILL.mix(0.22).filled())
        }))
        .map_err(|e| e.to_string())?;
    if with_label && !spans.is_empty() {
        s.label("docking (D = 1)").legend(|(x, y)| {
            Rectangle::new([(x, y - 6), (x + 18, y + 6)], DOCK_FILL.mix(0.4).filled())
        });
    }
    Ok(())
}

/// A red vertical line where each safety trip latched, labelled with its cause.
fn mark_trips<DB: DrawingBackend>(
    chart: &mut ChartContext<'_, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
    trips: &[(f64, String)],
    y: &Range<f64>,
    with_label: bool,
) -> Result<(), String> {
    for (k, (t, cause)) in trips.iter().enumerate() {
        let s = chart
            .draw_series(DashedLineSeries::new(
                [(*t, y.start), (*t, y.end)],
                6,
                4,
                C_RED.stroke_width(2),
            ))
            .map_err(|e| e.to_string())?;
        if with_label && k == 0 {
            s.label("safety trip").legend(line_legend(C_RED));
        }
        if with_label {
            chart
                .draw_series([Text::new(
                    format!(" trip: {cause}"),
                    (*t, y.end - (y.end - y.start) * 0.02),
                    (FAMILY, 16).into_font().color(&C_RED),
                )])
                .map_err(|e| e.to_string())?;
        }
    }
    Ok(())
}

fn line_legend(c: RGBColor) -> impl Fn((i32, i32)) -> PathElement<(i32, i32)> {
    move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3))
}

/// One data line, with a legend entry when `label` is given.
fn line<'a, DB: DrawingBackend + 'a>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
    points: impl IntoIterator<Item = (f64, f64)>,
    color: RGBColor,
    width: u32,
    label: Option<&str>,
) -> Result<(), String> {
    let s = chart
        .draw_series(LineSeries::new(points, color.stroke_width(width)))
        .map_err(|e| e.to_string())?;
    if let Some(l) = label {
        s.label(l).legend(line_legend(color));
    }
    Ok(())
}

/// The legend box every figure uses.
fn legend<'a, DB: DrawingBackend + 'a>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
    font_px: u32,
    position: SeriesLabelPosition,
) -> Result<(), String> {
    chart
        .configure_series_labels()
        .label_font((FAMILY, font_px))
        .background_style(WHITE.mix(0.85))
        .border_style(C_GREY)
        .position(position)
        .draw()
        .map_err(|e| e.to_string())
}

/// Writes every figure into `out_dir`; returns their paths.
pub fn plot_recording(file: &Path, out_dir: &Path) -> Result<Vec<PathBuf>, RecordError> {
    register_font();
    let s = Series::read(file)?;
    std::fs::create_dir_all(out_dir).map_err(|source| RecordError::Io {
        path: out_dir.display().to_string(),
        source,
    })?;
    let name = file
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut out = Vec::new();
    for (fig, draw) in [
        ("levelling.png", levelling as FigureFn),
        ("velocity.png", velocity),
        ("torques.png", torques),
        ("loop_timing.png", loop_timing),
    ] {
        let path = out_dir.join(fig);
        draw(&s, &path, &name)?;
        out.push(path);
    }
    Ok(out)
}

type FigureFn = fn(&Series, &Path, &str) -> Result<(), RecordError>;

fn title(root: &Area<'_>, text: &str, sub: &str, path: &Path) -> Result<(), RecordError> {
    let (w, _) = root.dim_in_pixel();
    tryp!(
        root.draw(&Text::new(
            text.to_owned(),
            (w as i32 / 2, 12),
            (FAMILY, 30)
                .into_font()
                .color(&BLACK)
                .pos(plotters::style::text_anchor::Pos::new(
                    plotters::style::text_anchor::HPos::Center,
                    plotters::style::text_anchor::VPos::Top
                ))
        )),
        path
    );
    tryp!(
        root.draw(&Text::new(
            sub.to_owned(),
            (w as i32 / 2, 50),
            (FAMILY, 17)
                .into_font()
                .color(&C_GREY)
                .pos(plotters::style::text_anchor::Pos::new(
                    plotters::style::text_anchor::HPos::Center,
                    plotters::style::text_anchor::VPos::Top
                ))
        )),
        path
    );
    Ok(())
}

fn t_range(s: &Series) -> Range<f64> {
    let end = s.t_s.last().copied().unwrap_or(1.0).max(1e-3);
    0.0..end
}

fn levelling(s: &Series, path: &Path, name: &str) -> Result<(), RecordError> {
    let root = BitMapBackend::new(path, (1600, 1000)).into_drawing_area();
    tryp!(root.fill(&WHITE), path);
    let spans = s.docking_spans();
    // `+ 0.0` turns the empty sum's −0.0 into 0.0.
    let dock_s: f64 = spans.iter().map(|(a, b)| b - a).sum::<f64>() + 0.0;
    title(
        &root,
        "Torso levelling in docking mode",
        &format!(
            "{name}  ·  {:.1} s  ·  docking (D = 1, shaded) for {dock_s:.1} s  ·  g_z = 1 − 2(w² + z²), −1 = level",
            t_range(s).end
        ),
        path,
    )?;
    let body = root.margin(80, 10, 10, 20);
    let (top, bottom) = body.split_vertically(440);
    let x = t_range(s);

    // g_z: the range always shows the level line.
    let y = range_of(s.gz.iter().copied().chain([-1.0]), 0.25, 0.02);
    let y = y.start..y.end.min(1.0);
    let mut c = tryp!(
        ChartBuilder::on(&top)
            .margin(10)
            .x_label_area_size(36)
            .y_label_area_size(80)
            .build_cartesian_2d(x.clone(), y.clone()),
        path
    );
    tryp!(
        c.configure_mesh()
            .y_desc("projected gravity g_z")
            .label_style((FAMILY, 18))
            .axis_desc_style((FAMILY, 20))
            .light_line_style(TRANSPARENT)
            .bold_line_style(RGBColor(228, 228, 228))
            .y_label_formatter(&|v| format!("{v:.3}"))
            .draw(),
        path
    );
    tryp!(shade_docking(&mut c, &spans, &y, true), path);
    tryp!(mark_trips(&mut c, &s.trips, &y, true), path);
    tryp!(
        line(
            &mut c,
            [(x.start, -1.0), (x.end, -1.0)],
            C_GREY,
            1,
            Some("level (g_z = −1)")
        ),
        path
    );
    tryp!(
        line(
            &mut c,
            decimate(&s.t_s, |i| s.gz[i], BUCKETS),
            C_BLUE,
            2,
            Some("g_z")
        ),
        path
    );
    tryp!(legend(&mut c, 18, SeriesLabelPosition::LowerRight), path);

    let y = range_of(
        s.roll_deg.iter().chain(&s.pitch_deg).copied().chain([0.0]),
        0.2,
        2.0,
    );
    let mut c = tryp!(
        ChartBuilder::on(&bottom)
            .margin(10)
            .x_label_area_size(50)
            .y_label_area_size(80)
            .build_cartesian_2d(x.clone(), y.clone()),
        path
    );
    tryp!(
        c.configure_mesh()
            .x_desc("time (s)")
            .y_desc("angle (°)")
            .label_style((FAMILY, 18))
            .axis_desc_style((FAMILY, 20))
            .light_line_style(TRANSPARENT)
            .bold_line_style(RGBColor(228, 228, 228))
            .draw(),
        path
    );
    tryp!(shade_docking(&mut c, &spans, &y, true), path);
    tryp!(mark_trips(&mut c, &s.trips, &y, true), path);
    tryp!(
        line(&mut c, [(x.start, 0.0), (x.end, 0.0)], C_GREY, 1, None),
        path
    );
    tryp!(
        line(
            &mut c,
            decimate(&s.t_s, |i| s.roll_deg[i], BUCKETS),
            C_ORANGE,
            2,
            Some("roll")
        ),
        path
    );
    tryp!(
        line(
            &mut c,
            decimate(&s.t_s, |i| s.pitch_deg[i], BUCKETS),
            C_GREEN,
            2,
            Some("pitch")
        ),
        path
    );
    tryp!(legend(&mut c, 18, SeriesLabelPosition::UpperRight), path);
    tryp!(root.present(), path);
    Ok(())
}

fn velocity(s: &Series, path: &Path, name: &str) -> Result<(), RecordError> {
    let root = BitMapBackend::new(path, (1600, 1100)).into_drawing_area();
    tryp!(root.fill(&WHITE), path);
    let err = s.velocity_error();
    let (heading, sub) = match &err {
        Some(e) => (
            "Commanded, estimated and true velocity",
            format!(
                "{name}  ·  {} policy steps  ·  estimate − truth RMS: vx {:.3}, vy {:.3} m/s (horizontal {:.3})  ·  truth = the plant's trunk velocity, body frame",
                s.policy_t_s.len(),
                e.rms_mps[0],
                e.rms_mps[1],
                e.rms_xy_mps
            ),
        ),
        None => (
            "Commanded vs estimated velocity",
            format!(
                "{name}  ·  {} policy steps  ·  estimate = the policy's body-frame velocity output; yaw rate measured by the IMU",
                s.policy_t_s.len()
            ),
        ),
    };
    title(&root, heading, &sub, path)?;
    let body = root.margin(80, 10, 10, 20);
    let panels = body.split_evenly((3, 1));
    let spans = s.docking_spans();
    let x = t_range(s);
    let rows: [(&str, &str, usize); 3] = [
        ("vx (m/s)", "estimated vx", 0),
        ("vy (m/s)", "estimated vy", 1),
        ("yaw rate (rad/s)", "measured yaw rate", 2),
    ];
    for (k, (area, (ylabel, est_label, axis))) in panels.iter().zip(rows).enumerate() {
        let (est_t, est): (&[f64], Vec<f64>) = if axis < 2 {
            (
                &s.policy_t_s,
                s.est_vel_mps.iter().map(|v| v[axis]).collect(),
            )
        } else {
            (&s.imu_t_s, s.yaw_rate_radps.clone())
        };
        let truth: Vec<f64> = if axis < 2 {
            s.truth_vel_body_mps.iter().map(|v| v[axis]).collect()
        } else {
            Vec::new()
        };
        let y = range_of(
            s.command
                .iter()
                .map(|c| c[axis])
                .chain(est.iter().copied())
                .chain(truth.iter().copied()),
            0.2,
            0.2,
        );
        let mut c = tryp!(
            ChartBuilder::on(area)
                .margin(10)
                .x_label_area_size(if k == 2 { 50 } else { 30 })
                .y_label_area_size(80)
                .build_cartesian_2d(x.clone(), y.clone()),
            path
        );
        let mut mesh = c.configure_mesh();
        mesh.y_desc(ylabel)
            .y_label_formatter(&|v| format!("{:.2}", v + 0.0))
            .label_style((FAMILY, 17))
            .axis_desc_style((FAMILY, 19))
            .light_line_style(TRANSPARENT)
            .bold_line_style(RGBColor(228, 228, 228));
        if k == 2 {
            mesh.x_desc("time (s)");
        }
        tryp!(mesh.draw(), path);
        tryp!(shade_docking(&mut c, &spans, &y, k == 0), path);
        tryp!(mark_trips(&mut c, &s.trips, &y, k == 0), path);
        if !truth.is_empty() {
            tryp!(
                line(
                    &mut c,
                    decimate(&s.truth_t_s, |i| truth[i], BUCKETS),
                    C_GREEN,
                    2,
                    Some(["true vx", "true vy"][axis])
                ),
                path
            );
        }
        tryp!(
            line(
                &mut c,
                decimate(est_t, |i| est[i], BUCKETS),
                C_ORANGE,
                2,
                Some(est_label)
            ),
            path
        );
        tryp!(
            line(
                &mut c,
                decimate(&s.t_s, |i| s.command[i][axis], BUCKETS),
                C_BLUE,
                2,
                Some("commanded")
            ),
            path
        );
        tryp!(legend(&mut c, 16, SeriesLabelPosition::UpperRight), path);
    }
    tryp!(root.present(), path);
    Ok(())
}

fn torques(s: &Series, path: &Path, name: &str) -> Result<(), RecordError> {
    let root = BitMapBackend::new(path, (1800, 1400)).into_drawing_area();
    tryp!(root.fill(&WHITE), path);
    let default_limits = crate::config::JointsConfig::default()
        .torque_limit_nm
        .sdk_array()
        .map(f64::from);
    let (limits, source) = match s.torque_limit_nm {
        Some(l) => (l, "limits from the recording"),
        None => (default_limits, "Aliengo default limits"),
    };
    // Worst use of the limit by the commanded torque, per joint.
    let peak = |j: usize| {
        s.tau_cmd_nm
            .iter()
            .map(|t| t[j].abs())
            .fold(0.0f64, f64::max)
    };
    let worst = (0..12)
        .map(|j| (j, peak(j) / limits[j]))
        .fold((0, 0.0), |a, b| if b.1 > a.1 { b } else { a });
    title(
        &root,
        "Joint torques against their limits",
        &format!(
            "{name}  ·  blue: commanded (feed-forward sent), orange: estimated by the motors, red dashed: ±limit ({source})  ·  peak use {:.0} % ({})",
            worst.1 * 100.0,
            SDK_JOINT_NAMES[worst.0]
        ),
        path,
    )?;
    let body = root.margin(80, 10, 10, 20);
    let cells = body.split_evenly((4, 3));
    let x = t_range(s);
    let spans = s.docking_spans();
    for (j, area) in cells.iter().enumerate() {
        let lim = limits[j];
        let y = -lim * 1.15..lim * 1.15;
        let mut c = tryp!(
            ChartBuilder::on(area)
                .margin(8)
                .caption(SDK_JOINT_NAMES[j], (FAMILY, 19))
                .x_label_area_size(if j >= 9 { 40 } else { 24 })
                .y_label_area_size(55)
                .build_cartesian_2d(x.clone(), y.clone()),
            path
        );
        let mut mesh = c.configure_mesh();
        mesh.label_style((FAMILY, 14))
            .axis_desc_style((FAMILY, 16))
            .light_line_style(TRANSPARENT)
            .bold_line_style(RGBColor(228, 228, 228))
            .y_labels(5);
        if j >= 9 {
            mesh.x_desc("time (s)");
        }
        if j % 3 == 0 {
            mesh.y_desc("N·m");
        }
        tryp!(mesh.draw(), path);
        tryp!(shade_docking(&mut c, &spans, &y, false), path);
        tryp!(mark_trips(&mut c, &s.trips, &y, false), path);
        for sign in [-1.0, 1.0] {
            tryp!(
                c.draw_series(DashedLineSeries::new(
                    [(x.start, sign * lim), (x.end, sign * lim)],
                    8,
                    5,
                    C_RED.stroke_width(2)
                )),
                path
            );
        }
        tryp!(
            line(
                &mut c,
                decimate(&s.tau_t_s, |i| s.tau_est_nm[i][j], BUCKETS / 3),
                C_ORANGE,
                1,
                None
            ),
            path
        );
        tryp!(
            line(
                &mut c,
                decimate(&s.tau_cmd_t_s, |i| s.tau_cmd_nm[i][j], BUCKETS / 3),
                C_BLUE,
                1,
                None
            ),
            path
        );
    }
    tryp!(root.present(), path);
    Ok(())
}

/// Quantile of sorted values.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn loop_timing(s: &Series, path: &Path, name: &str) -> Result<(), RecordError> {
    let root = BitMapBackend::new(path, (1600, 800)).into_drawing_area();
    tryp!(root.fill(&WHITE), path);
    let nominal_us = match s.rate_hz {
        Some(hz) if hz > 0.0 => 1e6 / hz,
        _ => {
            let mut p = s.period_us.clone();
            p.sort_by(f64::total_cmp);
            quantile(&p, 0.5)
        }
    };
    let mut jitter: Vec<f64> = s.period_us.iter().map(|p| p - nominal_us).collect();
    let mut abs: Vec<f64> = jitter.iter().map(|j| j.abs()).collect();
    abs.sort_by(f64::total_cmp);
    jitter.sort_by(f64::total_cmp);
    let mut compute = s.compute_us.clone();
    compute.sort_by(f64::total_cmp);
    let stats = |v: &[f64]| {
        format!(
            "p50 {:.0}  p99 {:.0}  p99.9 {:.0}  max {:.0} µs",
            quantile(v, 0.5),
            quantile(v, 0.99),
            quantile(v, 0.999),
            v.last().copied().unwrap_or(f64::NAN)
        )
    };
    title(
        &root,
        "Loop timing",
        &format!(
            "{name}  ·  {} ticks, nominal period {nominal_us:.0} µs  ·  |period − nominal| {}  ·  compute {}",
            s.period_us.len(),
            stats(&abs),
            stats(&compute)
        ),
        path,
    )?;
    let body = root.margin(80, 10, 10, 20);
    let (left, right) = body.split_horizontally(800);
    histogram(
        &left,
        &jitter,
        "period − nominal (µs)",
        "period jitter",
        C_BLUE,
        None,
        path,
    )?;
    histogram(
        &right,
        &compute,
        "tick compute time (µs)",
        "tick compute time",
        C_ORANGE,
        Some((nominal_us, "period")),
        path,
    )?;
    tryp!(root.present(), path);
    Ok(())
}

/// A histogram on a log count axis (the tails are what matter). The bins span p0.1..p99.9 (so a
/// few extreme ticks cannot squash the rest); what lies beyond is counted in the caption.
/// `marker` draws a labelled vertical line (e.g. the period budget).
fn histogram(
    area: &Area<'_>,
    sorted: &[f64],
    xlabel: &str,
    caption: &str,
    color: RGBColor,
    marker: Option<(f64, &str)>,
    path: &Path,
) -> Result<(), RecordError> {
    let mut lo = quantile(sorted, 0.001);
    let mut hi = quantile(sorted, 0.999);
    if !(lo.is_finite() && hi.is_finite()) {
        (lo, hi) = (-1.0, 1.0);
    }
    if let Some((m, _)) = marker
        && m <= hi * 1.5
    {
        hi = hi.max(m * 1.05);
    }
    if hi - lo < 1.0 {
        (lo, hi) = (lo - 0.5, hi + 0.5);
    }
    const BINS: usize = 60;
    let w = (hi - lo) / BINS as f64;
    let mut counts = [0u64; BINS];
    let (mut below, mut above) = (0usize, 0usize);
    for &v in sorted {
        if v < lo {
            below += 1;
        } else if v > hi {
            above += 1;
        } else {
            counts[(((v - lo) / w) as usize).min(BINS - 1)] += 1;
        }
    }
    let max = counts.iter().copied().max().unwrap_or(1).max(1);
    let outside = if below + above > 0 {
        format!(
            "  ·  {} outside p0.1..p99.9 (max {:.0} µs)",
            below + above,
            sorted.last().copied().unwrap_or(f64::NAN)
        )
    } else {
        String::new()
    };
    let mut c = tryp!(
        ChartBuilder::on(area)
            .margin(12)
            .caption(format!("{caption}{outside}"), (FAMILY, 17))
            .x_label_area_size(50)
            .y_label_area_size(70)
            .build_cartesian_2d(lo..hi, (0.8f64..max as f64 * 3.0).log_scale()),
        path
    );
    tryp!(
        c.configure_mesh()
            .x_desc(xlabel)
            .y_desc("ticks (log scale)")
            .label_style((FAMILY, 16))
            .axis_desc_style((FAMILY, 18))
            .light_line_style(TRANSPARENT)
            .bold_line_style(RGBColor(228, 228, 228))
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| format!("{v:.0}"))
            .draw(),
        path
    );
    tryp!(
        c.draw_series(
            counts
                .iter()
                .enumerate()
                .filter(|(_, n)| **n > 0)
                .map(|(i, &n)| {
                    let x0 = lo + i as f64 * w;
                    Rectangle::new(
                        [(x0, 0.8), (x0 + w * 0.9, n as f64)],
                        color.mix(0.85).filled(),
                    )
                })
        ),
        path
    );
    let top = max as f64 * 3.0;
    if let Some((m, label)) = marker
        && m >= lo
        && m <= hi
    {
        tryp!(
            c.draw_series(DashedLineSeries::new(
                [(m, 0.8), (m, top)],
                6,
                4,
                C_RED.stroke_width(2)
            )),
            path
        );
        tryp!(
            c.draw_series([Text::new(
                format!(" {label}"),
                (m, top / 2.0),
                (FAMILY, 16).into_font().color(&C_RED),
            )]),
            path
        );
    }
    for (q, name) in [(0.99, "p99"), (0.999, "p99.9")] {
        let v = quantile(sorted, q);
        if v >= lo && v <= hi {
            tryp!(
                c.draw_series(DashedLineSeries::new(
                    [(v, 0.8), (v, top)],
                    3,
                    3,
                    C_GREY.stroke_width(1)
                )),
                path
            );
            // Labels near the right edge go left of their line.
            let x = if v > lo + 0.9 * (hi - lo) {
                v - 0.06 * (hi - lo)
            } else {
                v
            };
            tryp!(
                c.draw_series([Text::new(
                    format!(" {name}"),
                    (x, top / if q > 0.995 { 8.0 } else { 20.0 }),
                    (FAMILY, 15).into_font().color(&C_GREY),
                )]),
                path
            );
        }
    }
    Ok(())
}
