//! ROS 2 messages in CDR (little-endian XCDR1, as `rmw` writes them) and their `ros2msg`
//! schemas: `sensor_msgs/msg/Imu`, `sensor_msgs/msg/JointState`, `geometry_msgs/msg/TwistStamped`.
//! Alignment counts from the end of the 4-byte encapsulation header.

use crate::cdr::{Reader, Stamp, Writer};

const SEP: &str =
    "================================================================================\n";

fn dep(name: &str, text: &str) -> String {
    format!("{SEP}MSG: {name}\n{text}")
}

const HEADER: &str = "builtin_interfaces/Time stamp\nstring frame_id\n";
const TIME: &str = "int32 sec\nuint32 nanosec\n";
const VECTOR3: &str = "float64 x\nfloat64 y\nfloat64 z\n";
const QUATERNION: &str = "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n";

/// The `ros2msg` schema text of `sensor_msgs/msg/Imu`, dependencies included.
pub fn imu_schema() -> String {
    let mut s = String::from(
        "std_msgs/Header header\n\
         geometry_msgs/Quaternion orientation\n\
         float64[9] orientation_covariance\n\
         geometry_msgs/Vector3 angular_velocity\n\
         float64[9] angular_velocity_covariance\n\
         geometry_msgs/Vector3 linear_acceleration\n\
         float64[9] linear_acceleration_covariance\n",
    );
    s += &dep("std_msgs/Header", HEADER);
    s += &dep("builtin_interfaces/Time", TIME);
    s += &dep("geometry_msgs/Quaternion", QUATERNION);
    s += &dep("geometry_msgs/Vector3", VECTOR3);
    s
}

/// The `ros2msg` schema text of `sensor_msgs/msg/JointState`.
pub fn joint_state_schema() -> String {
    let mut s = String::from(
        "std_msgs/Header header\n\
         string[] name\n\
         float64[] position\n\
         float64[] velocity\n\
         float64[] effort\n",
    );
    s += &dep("std_msgs/Header", HEADER);
    s += &dep("builtin_interfaces/Time", TIME);
    s
}

/// The `ros2msg` schema text of `geometry_msgs/msg/TwistStamped`.
pub fn twist_stamped_schema() -> String {
    let mut s = String::from("std_msgs/Header header\ngeometry_msgs/Twist twist\n");
    s += &dep("std_msgs/Header", HEADER);
    s += &dep("builtin_interfaces/Time", TIME);
    s += &dep(
        "geometry_msgs/Twist",
        "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n",
    );
    s += &dep("geometry_msgs/Vector3", VECTOR3);
    s
}

/// Writes a message into the reused `buf`.
fn write(buf: &mut Vec<u8>, body: impl FnOnce(&mut Writer)) {
    let mut w = Writer::new(std::mem::take(buf));
    body(&mut w);
    *buf = w.finish();
}

/// `sensor_msgs/msg/Imu`; the robot gives the quaternion (w, x, y, z), ROS wants (x, y, z, w).
/// Covariances are unknown (all zero).
pub fn imu(
    buf: &mut Vec<u8>,
    stamp_ns: u64,
    frame_id: &str,
    q_wxyz: [f32; 4],
    gyro_radps: [f32; 3],
    accel_mps2: [f32; 3],
) {
    write(buf, |w| {
        w.header(Stamp::from_utc_ns(stamp_ns), frame_id);
        w.f64s(&[q_wxyz[1], q_wxyz[2], q_wxyz[3], q_wxyz[0]].map(f64::from));
        w.f64s(&[0.0; 9]);
        w.f64s(&gyro_radps.map(f64::from));
        w.f64s(&[0.0; 9]);
        w.f64s(&accel_mps2.map(f64::from));
        w.f64s(&[0.0; 9]);
    });
}

/// `sensor_msgs/msg/JointState`; an empty slice leaves that field empty.
pub fn joint_state(
    buf: &mut Vec<u8>,
    stamp_ns: u64,
    frame_id: &str,
    names: &[&str],
    position: &[f32],
    velocity: &[f32],
    effort: &[f32],
) {
    write(buf, |w| {
        w.header(Stamp::from_utc_ns(stamp_ns), frame_id);
        w.u32(names.len() as u32);
        for n in names {
            w.string(n);
        }
        w.f64_seq(position);
        w.f64_seq(velocity);
        w.f64_seq(effort);
    });
}

/// `geometry_msgs/msg/TwistStamped`.
pub fn twist_stamped(
    buf: &mut Vec<u8>,
    stamp_ns: u64,
    frame_id: &str,
    linear: [f32; 3],
    angular: [f32; 3],
) {
    write(buf, |w| {
        w.header(Stamp::from_utc_ns(stamp_ns), frame_id);
        w.f64s(&linear.map(f64::from));
        w.f64s(&angular.map(f64::from));
    });
}

/// A decoded `sensor_msgs/msg/Imu` (quaternion back in the robot's w, x, y, z order).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuMsg {
    pub stamp_ns: u64,
    pub q_wxyz: [f64; 4],
    pub gyro_radps: [f64; 3],
    pub accel_mps2: [f64; 3],
}

pub fn read_imu(data: &[u8]) -> Option<ImuMsg> {
    let m = crate::cdr::Imu::decode(data).ok()?;
    let [x, y, z, w] = m.orientation_xyzw;
    Some(ImuMsg {
        stamp_ns: m.stamp.utc_ns(),
        q_wxyz: [w, x, y, z],
        gyro_radps: m.angular_velocity_radps,
        accel_mps2: m.linear_acceleration_mps2,
    })
}

/// A decoded `sensor_msgs/msg/JointState`.
#[derive(Debug, Clone, PartialEq)]
pub struct JointStateMsg {
    pub stamp_ns: u64,
    pub name: Vec<String>,
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
    pub effort: Vec<f64>,
}

pub fn read_joint_state(data: &[u8]) -> Option<JointStateMsg> {
    let mut r = Reader::new(data).ok()?;
    let (stamp, _) = r.header().ok()?;
    let n = r.u32().ok()? as usize;
    let name = (0..n.min(data.len()))
        .map(|_| r.string())
        .collect::<Result<Vec<_>, _>>()
        .ok()?;
    Some(JointStateMsg {
        stamp_ns: stamp.utc_ns(),
        name,
        position: r.f64_seq().ok()?,
        velocity: r.f64_seq().ok()?,
        effort: r.f64_seq().ok()?,
    })
}

/// (linear, angular) of a `geometry_msgs/msg/TwistStamped`.
pub fn read_twist_stamped(data: &[u8]) -> Option<(u64, [f64; 3], [f64; 3])> {
    let m = crate::cdr::TwistStamped::decode(data).ok()?;
    Some((m.stamp.utc_ns(), m.linear_mps, m.angular_radps))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn imu_layout_matches_cdr_alignment() {
        let mut b = Vec::new();
        imu(
            &mut b,
            1_500_000_007,
            "imu",
            [1.0, 0.0, 0.0, 0.0],
            [0.1, 0.2, 0.3],
            [0.0, 0.0, 9.81],
        );
        // header: sec 4, nanosec 4, len 4, "imu\0" 4 = 16, already 8-aligned; then 37 f64.
        assert_eq!(b.len(), 4 + 16 + 37 * 8);
        assert_eq!(&b[4..8], &1i32.to_le_bytes());
        assert_eq!(&b[8..12], &500_000_007u32.to_le_bytes());
        let m = read_imu(&b).unwrap();
        assert_eq!(m.stamp_ns, 1_500_000_007);
        assert_eq!(m.q_wxyz, [1.0, 0.0, 0.0, 0.0]);
        assert_eq!(m.gyro_radps[2], 0.3f32 as f64);
    }

    #[test]
    fn joint_state_round_trips_with_empty_fields() {
        let mut b = Vec::new();
        joint_state(
            &mut b,
            5,
            "base",
            &["a", "bc"],
            &[1.0, 2.0],
            &[],
            &[3.5, -4.0],
        );
        let m = read_joint_state(&b).unwrap();
        assert_eq!(m.name, ["a", "bc"]);
        assert_eq!(m.position, [1.0, 2.0]);
        assert!(m.velocity.is_empty());
        assert_eq!(m.effort, [3.5, -4.0]);
    }
}
