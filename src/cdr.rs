//! ROS 2 messages in OMG CDR (little-endian, XCDR1 as ROS 2 uses it), shared by the UAV link
//! and the recorder: a 4-byte encapsulation header `00 01 00 00`, then the body. Primitives
//! align to their own size, counted from the first byte after the header. Strings are a u32
//! length that includes the terminating NUL, the bytes, and the NUL.

/// `sensor_msgs/msg/Imu`.
#[derive(Debug, Clone, PartialEq)]
pub struct Imu {
    pub stamp: Stamp,
    pub frame_id: String,
    /// ROS order (x, y, z, w).
    pub orientation_xyzw: [f64; 4],
    pub orientation_covariance: [f64; 9],
    pub angular_velocity_radps: [f64; 3],
    pub angular_velocity_covariance: [f64; 9],
    pub linear_acceleration_mps2: [f64; 3],
    pub linear_acceleration_covariance: [f64; 9],
}

/// `geometry_msgs/msg/TwistStamped`.
#[derive(Debug, Clone, PartialEq)]
pub struct TwistStamped {
    pub stamp: Stamp,
    pub frame_id: String,
    pub linear_mps: [f64; 3],
    pub angular_radps: [f64; 3],
}

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Stamp {
    pub sec: i32,
    pub nanosec: u32,
}

impl Stamp {
    /// From nanoseconds since the Unix epoch (saturates past 2038, where `sec: i32` ends).
    pub fn from_utc_ns(ns: u64) -> Stamp {
        Stamp {
            sec: (ns / 1_000_000_000).min(i32::MAX as u64) as i32,
            nanosec: (ns % 1_000_000_000) as u32,
        }
    }

    /// Nanoseconds since the Unix epoch (0 for stamps before it).
    pub fn utc_ns(&self) -> u64 {
        if self.sec < 0 {
            0
        } else {
            self.sec as u64 * 1_000_000_000 + self.nanosec as u64
        }
    }
}

/// The encapsulation header of little-endian CDR.
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Writes little-endian CDR into a reusable buffer.
#[derive(Debug, Default)]
pub struct Writer {
    buf: Vec<u8>,
}

impl Writer {
    /// Starts a message in `buf` (cleared; its capacity is kept).
    pub fn new(mut buf: Vec<u8>) -> Writer {
        buf.clear();
        buf.extend_from_slice(&CDR_LE_HEADER);
        Writer { buf }
    }

    fn align(&mut self, n: usize) {
        let pos = self.buf.len() - CDR_LE_HEADER.len();
        let pad = (n - pos % n) % n;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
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

    pub fn f64s(&mut self, v: &[f64]) {
        for x in v {
            self.f64(*x);
        }
    }

    /// A `float64[]` from single-precision values.
    pub fn f64_seq(&mut self, v: &[f32]) {
        self.u32(v.len() as u32);
        for x in v {
            self.f64(*x as f64);
        }
    }

    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }

    pub fn header(&mut self, stamp: Stamp, frame_id: &str) {
        self.i32(stamp.sec);
        self.u32(stamp.nanosec);
        self.string(frame_id);
    }

    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

/// Why bytes are not the expected message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("not little-endian CDR (encapsulation {0:02x} {1:02x})")]
    Encapsulation(u8, u8),
    #[error("ends early")]
    Short,
    #[error("string is not NUL-terminated UTF-8")]
    BadString,
    #[error("{0} bytes left over")]
    Trailing(usize),
}

/// Reads little-endian CDR.
pub struct Reader<'a> {
    body: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    pub fn new(bytes: &'a [u8]) -> Result<Reader<'a>, DecodeError> {
        if bytes.len() < 4 {
            return Err(DecodeError::Short);
        }
        if bytes[0..2] != CDR_LE_HEADER[0..2] {
            return Err(DecodeError::Encapsulation(bytes[0], bytes[1]));
        }
        Ok(Reader {
            body: &bytes[4..],
            pos: 0,
        })
    }

    fn take(&mut self, n: usize, align: usize) -> Result<&'a [u8], DecodeError> {
        let start = self.pos.next_multiple_of(align);
        let end = start.checked_add(n).ok_or(DecodeError::Short)?;
        let s = self.body.get(start..end).ok_or(DecodeError::Short)?;
        self.pos = end;
        Ok(s)
    }

    pub fn u8(&mut self) -> Result<u8, DecodeError> {
        Ok(self.take(1, 1)?[0])
    }

    pub fn i32(&mut self) -> Result<i32, DecodeError> {
        Ok(i32::from_le_bytes(self.take(4, 4)?.try_into().unwrap()))
    }

    pub fn u32(&mut self) -> Result<u32, DecodeError> {
        Ok(u32::from_le_bytes(self.take(4, 4)?.try_into().unwrap()))
    }

    pub fn f64(&mut self) -> Result<f64, DecodeError> {
        Ok(f64::from_le_bytes(self.take(8, 8)?.try_into().unwrap()))
    }

    pub fn f64s<const N: usize>(&mut self) -> Result<[f64; N], DecodeError> {
        let mut out = [0.0; N];
        for x in &mut out {
            *x = self.f64()?;
        }
        Ok(out)
    }

    /// A `float64[]`: u32 count, then the values.
    pub fn f64_seq(&mut self) -> Result<Vec<f64>, DecodeError> {
        let n = self.u32()? as usize;
        // A count larger than the bytes left is malformed, not a reason to allocate.
        if n > (self.body.len() - self.pos) / 8 {
            return Err(DecodeError::Short);
        }
        (0..n).map(|_| self.f64()).collect()
    }

    pub fn string(&mut self) -> Result<String, DecodeError> {
        let n = self.u32()? as usize;
        let bytes = self.take(n, 1)?;
        match bytes.split_last() {
            Some((0, text)) => std::str::from_utf8(text)
                .map(str::to_owned)
                .map_err(|_| DecodeError::BadString),
            _ => Err(DecodeError::BadString),
        }
    }

    pub fn header(&mut self) -> Result<(Stamp, String), DecodeError> {
        let sec = self.i32()?;
        let nanosec = self.u32()?;
        Ok((Stamp { sec, nanosec }, self.string()?))
    }

    /// Only alignment padding (at most 3 bytes, as some writers add) may follow.
    pub fn end(&self) -> Result<(), DecodeError> {
        let left = self.body.len() - self.pos;
        if left > 3 {
            return Err(DecodeError::Trailing(left));
        }
        Ok(())
    }
}

impl Imu {
    pub fn encode_into(&self, buf: Vec<u8>) -> Vec<u8> {
        let mut w = Writer::new(buf);
        w.header(self.stamp, &self.frame_id);
        w.f64s(&self.orientation_xyzw);
        w.f64s(&self.orientation_covariance);
        w.f64s(&self.angular_velocity_radps);
        w.f64s(&self.angular_velocity_covariance);
        w.f64s(&self.linear_acceleration_mps2);
        w.f64s(&self.linear_acceleration_covariance);
        w.finish()
    }

    pub fn decode(bytes: &[u8]) -> Result<Imu, DecodeError> {
        let mut r = Reader::new(bytes)?;
        let (stamp, frame_id) = r.header()?;
        let m = Imu {
            stamp,
            frame_id,
            orientation_xyzw: r.f64s()?,
            orientation_covariance: r.f64s()?,
            angular_velocity_radps: r.f64s()?,
            angular_velocity_covariance: r.f64s()?,
            linear_acceleration_mps2: r.f64s()?,
            linear_acceleration_covariance: r.f64s()?,
        };
        r.end()?;
        Ok(m)
    }
}

impl TwistStamped {
    pub fn encode_into(&self, buf: Vec<u8>) -> Vec<u8> {
        let mut w = Writer::new(buf);
        w.header(self.stamp, &self.frame_id);
        w.f64s(&self.linear_mps);
        w.f64s(&self.angular_radps);
        w.finish()
    }

    pub fn decode(bytes: &[u8]) -> Result<TwistStamped, DecodeError> {
        let mut r = Reader::new(bytes)?;
        let (stamp, frame_id) = r.header()?;
        let m = TwistStamped {
            stamp,
            frame_id,
            linear_mps: r.f64s()?,
            angular_radps: r.f64s()?,
        };
        r.end()?;
        Ok(m)
    }
}

/// `std_msgs/msg/Bool`.
pub fn encode_bool(v: bool) -> Vec<u8> {
    let mut w = Writer::new(Vec::with_capacity(5));
    w.u8(v as u8);
    w.finish()
}

/// `std_msgs/msg/String`.
pub fn encode_string(s: &str, buf: Vec<u8>) -> Vec<u8> {
    let mut w = Writer::new(buf);
    w.string(s);
    w.finish()
}

pub fn decode_string(bytes: &[u8]) -> Result<String, DecodeError> {
    let mut r = Reader::new(bytes)?;
    let s = r.string()?;
    r.end()?;
    Ok(s)
}
