//! The ROS 2 messages of the link in OMG CDR (little-endian, XCDR1 as ROS 2 uses it): a 4-byte
//! encapsulation header `00 01 00 00`, then the body. Primitives align to their own size,
//! counted from the first byte after the header. Strings are a u32 length that includes the
//! terminating NUL, the bytes, and the NUL.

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

/// The largest docking request accepted: a Bool is 5 bytes, 8 with padding.
pub const MAX_REQUEST_BYTES: usize = 64;

/// Why a docking request was dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum RequestReject {
    #[error("{0} bytes is more than a std_msgs/msg/Bool ({MAX_REQUEST_BYTES} at most)")]
    Oversized(usize),
    #[error("not a CDR std_msgs/msg/Bool: {0}")]
    Malformed(&'static str),
}

/// A docking request: CDR `std_msgs/msg/Bool`. Any CDR representation is accepted (a Bool reads
/// the same in all), plus up to 3 zero padding bytes; anything else is refused.
pub fn decode_bool_request(p: &[u8]) -> Result<bool, RequestReject> {
    if p.len() > MAX_REQUEST_BYTES {
        return Err(RequestReject::Oversized(p.len()));
    }
    if p.len() < 5 {
        return Err(RequestReject::Malformed(
            "shorter than a 4-byte header and one byte",
        ));
    }
    // CDR_BE, CDR_LE, PLAIN_CDR2_BE, PLAIN_CDR2_LE; the options bytes may carry a padding count.
    if p[0] != 0 || !matches!(p[1], 0x00 | 0x01 | 0x06 | 0x07) {
        return Err(RequestReject::Malformed(
            "unknown CDR encapsulation identifier",
        ));
    }
    let value = match p[4] {
        0 => false,
        1 => true,
        _ => return Err(RequestReject::Malformed("value byte is neither 0 nor 1")),
    };
    let rest = &p[5..];
    if rest.len() > 3 || rest.iter().any(|&b| b != 0) {
        return Err(RequestReject::Malformed("bytes after the value"));
    }
    Ok(value)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn le(v: f64) -> [u8; 8] {
        v.to_le_bytes()
    }

    #[test]
    fn bool_is_header_and_one_byte() {
        assert_eq!(encode_bool(true), [0, 1, 0, 0, 1]);
        assert_eq!(encode_bool(false), [0, 1, 0, 0, 0]);
    }

    #[test]
    fn twist_stamped_bytes_by_hand() {
        let m = TwistStamped {
            stamp: Stamp {
                sec: 0x0102_0304,
                nanosec: 5,
            },
            frame_id: "ab".into(),
            linear_mps: [1.0, 2.0, 3.0],
            angular_radps: [-1.0, 0.5, 0.25],
        };
        let b = m.encode_into(Vec::new());
        let mut want = vec![0x00, 0x01, 0x00, 0x00]; // encapsulation
        want.extend_from_slice(&[0x04, 0x03, 0x02, 0x01]); // sec @0
        want.extend_from_slice(&[5, 0, 0, 0]); // nanosec @4
        want.extend_from_slice(&[3, 0, 0, 0]); // length incl. NUL @8
        want.extend_from_slice(b"ab\0"); // @12..15
        want.push(0); // pad 15 -> 16 for f64
        for v in [1.0, 2.0, 3.0, -1.0, 0.5, 0.25] {
            want.extend_from_slice(&le(v));
        }
        assert_eq!(b, want);
        assert_eq!(b.len(), 4 + 16 + 48);
        assert_eq!(TwistStamped::decode(&b).unwrap(), m);
    }

    #[test]
    fn imu_bytes_by_hand() {
        // frame_id of 8 bytes + NUL: body offset 12 + 9 = 21, padded to 24.
        let m = Imu {
            stamp: Stamp::from_utc_ns(1_700_000_000_123_456_789),
            frame_id: "imu_link".into(),
            orientation_xyzw: [0.1, 0.2, 0.3, 0.9],
            orientation_covariance: [0.0; 9],
            angular_velocity_radps: [0.01, -0.02, 0.03],
            angular_velocity_covariance: [0.0; 9],
            linear_acceleration_mps2: [0.0, 0.0, 9.81],
            linear_acceleration_covariance: [0.0; 9],
        };
        let b = m.encode_into(Vec::new());
        let mut want = vec![0x00, 0x01, 0x00, 0x00];
        want.extend_from_slice(&1_700_000_000i32.to_le_bytes());
        want.extend_from_slice(&123_456_789u32.to_le_bytes());
        want.extend_from_slice(&9u32.to_le_bytes());
        want.extend_from_slice(b"imu_link\0");
        want.extend_from_slice(&[0, 0, 0]);
        for v in [0.1, 0.2, 0.3, 0.9] {
            want.extend_from_slice(&le(v));
        }
        want.extend_from_slice(&[0; 72]);
        for v in [0.01, -0.02, 0.03] {
            want.extend_from_slice(&le(v));
        }
        want.extend_from_slice(&[0; 72]);
        for v in [0.0, 0.0, 9.81] {
            want.extend_from_slice(&le(v));
        }
        want.extend_from_slice(&[0; 72]);
        assert_eq!(b, want);
        assert_eq!(b.len(), 4 + 24 + 37 * 8);
        assert_eq!(Imu::decode(&b).unwrap(), m);
    }

    #[test]
    fn frame_id_that_ends_aligned_needs_no_padding() {
        // 12 + 4 ("abc\0") = 16: the doubles start right away.
        let m = TwistStamped {
            stamp: Stamp::default(),
            frame_id: "abc".into(),
            linear_mps: [0.0; 3],
            angular_radps: [0.0; 3],
        };
        let b = m.encode_into(Vec::new());
        assert_eq!(&b[16..20], b"abc\0");
        assert_eq!(b.len(), 4 + 16 + 48);
        // An empty frame id: 12 + 1 = 13, padded to 16.
        let m = TwistStamped {
            frame_id: String::new(),
            ..m
        };
        let b = m.encode_into(Vec::new());
        assert_eq!(&b[12..17], &[1, 0, 0, 0, 0]);
        assert_eq!(b.len(), 4 + 16 + 48);
    }

    #[test]
    fn string_message() {
        let b = encode_string("{}", Vec::new());
        assert_eq!(b, [0, 1, 0, 0, 3, 0, 0, 0, b'{', b'}', 0]);
        assert_eq!(decode_string(&b).unwrap(), "{}");
    }

    #[test]
    fn stamp_split_and_back() {
        let s = Stamp::from_utc_ns(1_234_567_890_987_654_321);
        assert_eq!(
            s,
            Stamp {
                sec: 1_234_567_890,
                nanosec: 987_654_321
            }
        );
        assert_eq!(s.utc_ns(), 1_234_567_890_987_654_321);
    }

    #[test]
    fn decoders_refuse_damage() {
        let m = TwistStamped {
            stamp: Stamp::default(),
            frame_id: "x".into(),
            linear_mps: [0.0; 3],
            angular_radps: [0.0; 3],
        };
        let b = m.encode_into(Vec::new());
        assert_eq!(
            TwistStamped::decode(&b[..b.len() - 1]),
            Err(DecodeError::Short)
        );
        let mut be = b.clone();
        be[1] = 0;
        assert!(matches!(
            TwistStamped::decode(&be),
            Err(DecodeError::Encapsulation(0, 0))
        ));
        let mut nul = b.clone();
        nul[17] = b'y'; // the NUL after "x"
        assert_eq!(TwistStamped::decode(&nul), Err(DecodeError::BadString));
        let mut long = b.clone();
        long.extend_from_slice(&[0; 8]);
        assert_eq!(TwistStamped::decode(&long), Err(DecodeError::Trailing(8)));
        let mut huge = b.clone();
        huge[12..16].copy_from_slice(&u32::MAX.to_le_bytes());
        assert_eq!(TwistStamped::decode(&huge), Err(DecodeError::Short));
        assert_eq!(Imu::decode(&b), Err(DecodeError::Short));
    }

    #[test]
    fn bool_requests() {
        assert_eq!(decode_bool_request(&[0, 1, 0, 0, 1]), Ok(true));
        assert_eq!(decode_bool_request(&[0, 1, 0, 0, 0]), Ok(false));
        // Padded to 4 bytes, big-endian, XCDR2.
        assert_eq!(decode_bool_request(&[0, 1, 0, 3, 1, 0, 0, 0]), Ok(true));
        assert_eq!(decode_bool_request(&[0, 0, 0, 0, 1]), Ok(true));
        assert_eq!(decode_bool_request(&[0, 7, 0, 0, 0]), Ok(false));
        for bad in [
            &[][..],
            &[0, 1, 0, 0],
            &[0, 1, 0, 0, 2],
            &[1, 0, 0, 0, 1],
            &[0, 2, 0, 0, 1],
            &[0, 1, 0, 0, 1, 1],
            &[0, 1, 0, 0, 1, 0, 0, 0, 0],
            b"true",
            b"{\"data\": true}",
        ] {
            assert!(
                matches!(decode_bool_request(bad), Err(RequestReject::Malformed(_))),
                "{bad:?}"
            );
        }
        assert_eq!(
            decode_bool_request(&[0; 65]),
            Err(RequestReject::Oversized(65))
        );
    }
}
