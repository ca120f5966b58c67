//! ROS 2 messages in CDR (little-endian XCDR1, as `rmw` writes them) and their `ros2msg`
//! schemas: `sensor_msgs/msg/Imu`, `sensor_msgs/msg/JointState`, `geometry_msgs/msg/TwistStamped`.
//! Alignment counts from the end of the 4-byte encapsulation header.

/// The encapsulation header: CDR, little-endian.
const ENCAPSULATION: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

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

/// Appends CDR to a reused buffer.
pub struct CdrWriter<'a> {
    buf: &'a mut Vec<u8>,
}

impl<'a> CdrWriter<'a> {
    /// Clears `buf` and writes the encapsulation header.
    pub fn new(buf: &'a mut Vec<u8>) -> CdrWriter<'a> {
        buf.clear();
        buf.extend_from_slice(&ENCAPSULATION);
        CdrWriter { buf }
    }
    fn align(&mut self, n: usize) {
        let pos = self.buf.len() - ENCAPSULATION.len();
        let pad = (n - pos % n) % n;
        self.buf.extend(std::iter::repeat_n(0u8, pad));
    }
    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }
    /// `std_msgs/Header`.
    pub fn header(&mut self, stamp_ns: u64, frame_id: &str) {
        self.i32((stamp_ns / 1_000_000_000) as i32);
        self.u32((stamp_ns % 1_000_000_000) as u32);
        self.string(frame_id);
    }
    pub fn f64s(&mut self, v: impl IntoIterator<Item = f64>) {
        for x in v {
            self.f64(x);
        }
    }
    /// A sequence of float64.
    pub fn f64_seq(&mut self, v: &[f32]) {
        self.u32(v.len() as u32);
        for &x in v {
            self.f64(x as f64);
        }
    }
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
    let mut w = CdrWriter::new(buf);
    w.header(stamp_ns, frame_id);
    w.f64s([q_wxyz[1], q_wxyz[2], q_wxyz[3], q_wxyz[0]].map(f64::from));
    w.f64s([0.0; 9]);
    w.f64s(gyro_radps.map(f64::from));
    w.f64s([0.0; 9]);
    w.f64s(accel_mps2.map(f64::from));
    w.f64s([0.0; 9]);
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
    let mut w = CdrWriter::new(buf);
    w.header(stamp_ns, frame_id);
    w.u32(names.len() as u32);
    for n in names {
        w.string(n);
    }
    w.f64_seq(position);
    w.f64_seq(velocity);
    w.f64_seq(effort);
}

/// `geometry_msgs/msg/TwistStamped`.
pub fn twist_stamped(
    buf: &mut Vec<u8>,
    stamp_ns: u64,
    frame_id: &str,
    linear: [f32; 3],
    angular: [f32; 3],
) {
    let mut w = CdrWriter::new(buf);
    w.header(stamp_ns, frame_id);
    w.f64s(linear.map(f64::from));
    w.f64s(angular.map(f64::from));
}

/// Reads CDR written as above (for the plots and replay).
pub struct CdrReader<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> CdrReader<'a> {
    /// None unless the data starts with the little-endian CDR header.
    pub fn new(b: &'a [u8]) -> Option<CdrReader<'a>> {
        (b.get(..4)? == ENCAPSULATION).then_some(CdrReader { b, at: 4 })
    }
    fn align(&mut self, n: usize) {
        let pos = self.at - 4;
        self.at += (n - pos % n) % n;
    }
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let s = self.b.get(self.at..self.at.checked_add(n)?)?;
        self.at += n;
        Some(s)
    }
    pub fn i32(&mut self) -> Option<i32> {
        self.align(4);
        Some(i32::from_le_bytes(self.take(4)?.try_into().ok()?))
    }
    pub fn u32(&mut self) -> Option<u32> {
        self.align(4);
        Some(u32::from_le_bytes(self.take(4)?.try_into().ok()?))
    }
    pub fn f64(&mut self) -> Option<f64> {
        self.align(8);
        Some(f64::from_le_bytes(self.take(8)?.try_into().ok()?))
    }
    pub fn string(&mut self) -> Option<String> {
        let n = self.u32()? as usize;
        let s = self.take(n)?;
        let s = s.strip_suffix(&[0]).unwrap_or(s);
        Some(String::from_utf8_lossy(s).into_owned())
    }
    /// (stamp ns, frame_id).
    pub fn header(&mut self) -> Option<(u64, String)> {
        let sec = self.i32()?;
        let nsec = self.u32()?;
        let frame = self.string()?;
        Some((sec as u64 * 1_000_000_000 + nsec as u64, frame))
    }
    pub fn f64_array<const N: usize>(&mut self) -> Option<[f64; N]> {
        let mut a = [0.0; N];
        for x in &mut a {
            *x = self.f64()?;
        }
        Some(a)
    }
    pub fn f64_seq(&mut self) -> Option<Vec<f64>> {
        let n = self.u32()? as usize;
        (0..n).map(|_| self.f64()).collect()
    }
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
    let mut r = CdrReader::new(data)?;
    let (stamp_ns, _) = r.header()?;
    let [x, y, z, w] = r.f64_array::<4>()?;
    r.f64_array::<9>()?;
    let gyro_radps = r.f64_array::<3>()?;
    r.f64_array::<9>()?;
    let accel_mps2 = r.f64_array::<3>()?;
    Some(ImuMsg {
        stamp_ns,
        q_wxyz: [w, x, y, z],
        gyro_radps,
        accel_mps2,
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
    let mut r = CdrReader::new(data)?;
    let (stamp_ns, _) = r.header()?;
    let n = r.u32()? as usize;
    let name = (0..n).map(|_| r.string()).collect::<Option<Vec<_>>>()?;
    Some(JointStateMsg {
        stamp_ns,
        name,
        position: r.f64_seq()?,
        velocity: r.f64_seq()?,
        effort: r.f64_seq()?,
    })
}

/// (linear, angular) of a `geometry_msgs/msg/TwistStamped`.
pub fn read_twist_stamped(data: &[u8]) -> Option<(u64, [f64; 3], [f64; 3])> {
    let mut r = CdrReader::new(data)?;
    let (stamp_ns, _) = r.header()?;
    Some((stamp_ns, r.f64_array::<3>()?, r.f64_array::<3>()?))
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
