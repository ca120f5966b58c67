//! A small MCAP writer and a tolerant reader (format: <https://mcap.dev/spec>, major version 0).
//!
//! The writer keeps the file a complete MCAP after every chunk: each chunk is followed by a
//! provisional tail (`DataEnd`, a `Footer` without summary, the closing magic), which the next
//! chunk replaces. A process killed at any moment leaves a file that standard readers open and
//! read linearly up to the last complete chunk; `close` writes the indexed summary.
//!
//! A tail is replaced in an order that never leaves the end of the file invalid: the new tail is
//! written first, past the end, then the new records into the gap, and only then is the old tail
//! overwritten by a padding record (an opcode reserved for extensions, which readers skip).

use std::collections::BTreeMap;
use std::fs::File;
use std::io;
use std::os::unix::fs::FileExt;
use std::path::Path;

use crc::{CRC_32_ISO_HDLC, Crc, Digest};

/// The bytes every MCAP file begins and ends with.
pub const MAGIC: [u8; 8] = [0x89, b'M', b'C', b'A', b'P', b'0', b'\r', b'\n'];

pub mod op {
    pub const HEADER: u8 = 0x01;
    pub const FOOTER: u8 = 0x02;
    pub const SCHEMA: u8 = 0x03;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const MESSAGE_INDEX: u8 = 0x07;
    pub const CHUNK_INDEX: u8 = 0x08;
    pub const STATISTICS: u8 = 0x0B;
    pub const METADATA: u8 = 0x0C;
    pub const METADATA_INDEX: u8 = 0x0D;
    pub const SUMMARY_OFFSET: u8 = 0x0E;
    pub const DATA_END: u8 = 0x0F;
    /// Padding over a replaced tail (0x80..=0xFF are reserved for extensions; readers skip them).
    pub const PADDING: u8 = 0xA7;
}

const CRC32: Crc<u32> = Crc::<u32>::new(&CRC_32_ISO_HDLC);

/// Record framing and the MCAP primitive types, little-endian.
#[derive(Default)]
struct Rec(Vec<u8>);

impl Rec {
    fn start(&mut self, opcode: u8) -> usize {
        self.0.push(opcode);
        let at = self.0.len();
        self.0.extend_from_slice(&0u64.to_le_bytes());
        at
    }
    fn finish(&mut self, at: usize) {
        let len = (self.0.len() - at - 8) as u64;
        self.0[at..at + 8].copy_from_slice(&len.to_le_bytes());
    }
    fn u16(&mut self, v: u16) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn str(&mut self, s: &str) {
        self.u32(s.len() as u32);
        self.0.extend_from_slice(s.as_bytes());
    }
    fn bytes32(&mut self, b: &[u8]) {
        self.u32(b.len() as u32);
        self.0.extend_from_slice(b);
    }
    fn str_map(&mut self, m: &BTreeMap<String, String>) {
        let at = self.0.len();
        self.u32(0);
        for (k, v) in m {
            self.str(k);
            self.str(v);
        }
        let len = (self.0.len() - at - 4) as u32;
        self.0[at..at + 4].copy_from_slice(&len.to_le_bytes());
    }
}

/// How chunks are compressed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    None,
    /// LZ4 frame format, as MCAP specifies.
    Lz4,
}

impl Compression {
    pub fn name(self) -> &'static str {
        match self {
            Compression::None => "",
            Compression::Lz4 => "lz4",
        }
    }

    /// `"lz4"` or `"none"`, as in the configuration.
    pub fn from_config(s: &str) -> Option<Compression> {
        match s {
            "lz4" => Some(Compression::Lz4),
            "none" => Some(Compression::None),
            _ => None,
        }
    }
}

#[derive(Debug, Clone)]
pub struct Schema {
    pub id: u16,
    pub name: String,
    pub encoding: String,
    pub data: Vec<u8>,
}

#[derive(Debug, Clone)]
pub struct Channel {
    pub id: u16,
    pub schema_id: u16,
    pub topic: String,
    pub message_encoding: String,
    pub metadata: BTreeMap<String, String>,
}

struct ChunkIndex {
    start_ns: u64,
    end_ns: u64,
    offset: u64,
    length: u64,
    index_offsets: Vec<(u16, u64)>,
    index_length: u64,
    compressed: u64,
    uncompressed: u64,
}

/// What a writer has written so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WriterStats {
    pub messages: u64,
    pub chunks: u64,
    /// The file's size now, bytes.
    pub bytes: u64,
    pub first_ns: Option<u64>,
    pub last_ns: u64,
}

/// Writes one MCAP file. Messages go into a chunk held in memory; `flush_chunk` (called by the
/// owner when the chunk is big or old enough) writes it.
pub struct McapWriter {
    file: File,
    compression: Compression,
    schemas: Vec<Schema>,
    channels: Vec<Channel>,
    /// Where the next data record goes (the provisional tail starts here).
    data_end: u64,
    tail_len: u64,
    data_crc: Digest<'static, u32>,
    chunk: Vec<u8>,
    chunk_start_ns: u64,
    chunk_end_ns: u64,
    chunk_index: BTreeMap<u16, Vec<(u64, u64)>>,
    chunk_indexes: Vec<ChunkIndex>,
    metadata_indexes: Vec<(u64, u64, String)>,
    channel_counts: BTreeMap<u16, u64>,
    stats: WriterStats,
}

impl McapWriter {
    /// Creates `path` (it must not exist) and writes the header, schemas and channels.
    pub fn create(
        path: &Path,
        profile: &str,
        compression: Compression,
        schemas: Vec<Schema>,
        channels: Vec<Channel>,
    ) -> io::Result<McapWriter> {
        let file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(path)?;
        let mut r = Rec::default();
        r.0.extend_from_slice(&MAGIC);
        let at = r.start(op::HEADER);
        r.str(profile);
        r.str(concat!("himha ", env!("CARGO_PKG_VERSION")));
        r.finish(at);
        for s in &schemas {
            write_schema(&mut r, s);
        }
        for c in &channels {
            write_channel(&mut r, c);
        }
        let mut data_crc = CRC32.digest();
        data_crc.update(&r.0);
        let data_end = r.0.len() as u64;
        let tail = provisional_tail();
        r.0.extend_from_slice(&tail);
        file.write_all_at(&r.0, 0)?;
        Ok(McapWriter {
            file,
            compression,
            schemas,
            channels,
            data_end,
            tail_len: tail.len() as u64,
            data_crc,
            chunk: Vec::with_capacity(1 << 20),
            chunk_start_ns: u64::MAX,
            chunk_end_ns: 0,
            chunk_index: BTreeMap::new(),
            chunk_indexes: Vec::new(),
            metadata_indexes: Vec::new(),
            channel_counts: BTreeMap::new(),
            stats: WriterStats {
                bytes: data_end + tail.len() as u64,
                ..WriterStats::default()
            },
        })
    }

    /// Adds a message to the current chunk (nothing is written until the chunk is flushed).
    pub fn add_message(
        &mut self,
        channel_id: u16,
        sequence: u32,
        log_time_ns: u64,
        publish_time_ns: u64,
        data: &[u8],
    ) {
        let offset = self.chunk.len() as u64;
        self.chunk.push(op::MESSAGE);
        let len = 2 + 4 + 8 + 8 + data.len() as u64;
        self.chunk.extend_from_slice(&len.to_le_bytes());
        self.chunk.extend_from_slice(&channel_id.to_le_bytes());
        self.chunk.extend_from_slice(&sequence.to_le_bytes());
        self.chunk.extend_from_slice(&log_time_ns.to_le_bytes());
        self.chunk.extend_from_slice(&publish_time_ns.to_le_bytes());
        self.chunk.extend_from_slice(data);
        self.chunk_index
            .entry(channel_id)
            .or_default()
            .push((log_time_ns, offset));
        self.chunk_start_ns = self.chunk_start_ns.min(log_time_ns);
        self.chunk_end_ns = self.chunk_end_ns.max(log_time_ns);
        *self.channel_counts.entry(channel_id).or_default() += 1;
        self.stats.messages += 1;
        self.stats.first_ns = Some(
            self.stats
                .first_ns
                .map_or(log_time_ns, |t| t.min(log_time_ns)),
        );
        self.stats.last_ns = self.stats.last_ns.max(log_time_ns);
    }

    /// Bytes in the current chunk, before compression.
    pub fn pending_bytes(&self) -> usize {
        self.chunk.len()
    }

    pub fn stats(&self) -> WriterStats {
        self.stats
    }

    /// Writes the current chunk and its message indexes; the file stays a valid MCAP.
    pub fn flush_chunk(&mut self) -> io::Result<()> {
        if self.chunk.is_empty() {
            return Ok(());
        }
        let uncompressed_crc = CRC32.checksum(&self.chunk);
        let compressed = match self.compression {
            Compression::None => None,
            Compression::Lz4 => Some(lz4_frame(&self.chunk)?),
        };
        let body = compressed.as_deref().unwrap_or(&self.chunk);
        // The records land after the padding that replaces the current tail.
        let chunk_offset = self.data_end + self.tail_len;
        let mut r = Rec::default();
        let at = r.start(op::CHUNK);
        r.u64(self.chunk_start_ns);
        r.u64(self.chunk_end_ns);
        r.u64(self.chunk.len() as u64);
        r.u32(uncompressed_crc);
        r.str(self.compression.name());
        r.u64(body.len() as u64);
        r.0.extend_from_slice(body);
        r.finish(at);
        let chunk_length = r.0.len() as u64;
        let mut index_offsets = Vec::with_capacity(self.chunk_index.len());
        for (&channel_id, entries) in &self.chunk_index {
            index_offsets.push((channel_id, chunk_offset + r.0.len() as u64));
            let at = r.start(op::MESSAGE_INDEX);
            r.u16(channel_id);
            r.u32((entries.len() * 16) as u32);
            for &(t, o) in entries {
                r.u64(t);
                r.u64(o);
            }
            r.finish(at);
        }
        self.chunk_indexes.push(ChunkIndex {
            start_ns: self.chunk_start_ns,
            end_ns: self.chunk_end_ns,
            offset: chunk_offset,
            length: chunk_length,
            index_offsets,
            index_length: r.0.len() as u64 - chunk_length,
            compressed: body.len() as u64,
            uncompressed: self.chunk.len() as u64,
        });
        let tail = provisional_tail();
        self.append(&r.0, &tail)?;
        self.chunk.clear();
        self.chunk_index.clear();
        self.chunk_start_ns = u64::MAX;
        self.chunk_end_ns = 0;
        self.stats.chunks += 1;
        Ok(())
    }

    /// Writes the pending chunk, a metadata record, and the indexed summary.
    pub fn close(mut self, metadata: &[(&str, BTreeMap<String, String>)]) -> io::Result<u64> {
        self.flush_chunk()?;
        let records_at = self.data_end + self.tail_len;
        let mut r = Rec::default();
        for (name, map) in metadata {
            let offset = records_at + r.0.len() as u64;
            let at = r.start(op::METADATA);
            r.str(name);
            r.str_map(map);
            r.finish(at);
            let len = records_at + r.0.len() as u64 - offset;
            self.metadata_indexes
                .push((offset, len, (*name).to_owned()));
        }
        let records = std::mem::take(&mut r.0);
        // The data CRC covers the padding that will replace the current tail, in file order.
        let mut crc = self.data_crc.clone();
        crc.update(&padding(self.tail_len));
        crc.update(&records);
        let data_crc = crc.finalize();

        let mut t = Rec::default();
        let at = t.start(op::DATA_END);
        t.u32(data_crc);
        t.finish(at);
        let summary_start = records_at + records.len() as u64 + t.0.len() as u64;
        let base = t.0.len();
        let mut groups: Vec<(u8, u64, u64)> = Vec::new();
        let mut group = |t: &mut Rec, opcode: u8, start: usize| {
            if t.0.len() > start {
                groups.push((
                    opcode,
                    summary_start + (start - base) as u64,
                    (t.0.len() - start) as u64,
                ));
            }
        };
        let g = t.0.len();
        for s in &self.schemas {
            write_schema(&mut t, s);
        }
        group(&mut t, op::SCHEMA, g);
        let g = t.0.len();
        for c in &self.channels {
            write_channel(&mut t, c);
        }
        group(&mut t, op::CHANNEL, g);
        let g = t.0.len();
        let at = t.start(op::STATISTICS);
        t.u64(self.stats.messages);
        t.u16(self.schemas.len() as u16);
        t.u32(self.channels.len() as u32);
        t.u32(0); // attachments
        t.u32(self.metadata_indexes.len() as u32);
        t.u32(self.chunk_indexes.len() as u32);
        t.u64(self.stats.first_ns.unwrap_or(0));
        t.u64(self.stats.last_ns);
        t.u32((self.channel_counts.len() * 10) as u32);
        for (&id, &n) in &self.channel_counts {
            t.u16(id);
            t.u64(n);
        }
        t.finish(at);
        group(&mut t, op::STATISTICS, g);
        let g = t.0.len();
        for c in &self.chunk_indexes {
            let at = t.start(op::CHUNK_INDEX);
            t.u64(c.start_ns);
            t.u64(c.end_ns);
            t.u64(c.offset);
            t.u64(c.length);
            t.u32((c.index_offsets.len() * 10) as u32);
            for &(id, o) in &c.index_offsets {
                t.u16(id);
                t.u64(o);
            }
            t.u64(c.index_length);
            t.str(self.compression.name());
            t.u64(c.compressed);
            t.u64(c.uncompressed);
            t.finish(at);
        }
        group(&mut t, op::CHUNK_INDEX, g);
        let g = t.0.len();
        for (offset, len, name) in &self.metadata_indexes {
            let at = t.start(op::METADATA_INDEX);
            t.u64(*offset);
            t.u64(*len);
            t.str(name);
            t.finish(at);
        }
        group(&mut t, op::METADATA_INDEX, g);
        let summary_offset_start = summary_start + (t.0.len() - base) as u64;
        for (opcode, start, len) in groups {
            let at = t.start(op::SUMMARY_OFFSET);
            t.0.push(opcode);
            t.u64(start);
            t.u64(len);
            t.finish(at);
        }
        t.0.push(op::FOOTER);
        t.u64(8 + 8 + 4);
        t.u64(summary_start);
        t.u64(summary_offset_start);
        let summary_crc = CRC32.checksum(&t.0[base..]);
        t.u32(summary_crc);
        t.0.extend_from_slice(&MAGIC);
        self.append(&records, &t.0)?;
        self.file.sync_all()?;
        Ok(self.stats.bytes)
    }

    /// Adds `records` to the data section and replaces the tail, never leaving the file's end
    /// invalid (see the module comment).
    fn append(&mut self, records: &[u8], new_tail: &[u8]) -> io::Result<()> {
        let records_at = self.data_end + self.tail_len;
        let tail_at = records_at + records.len() as u64;
        self.file.write_all_at(new_tail, tail_at)?;
        self.file.write_all_at(records, records_at)?;
        let pad = padding(self.tail_len);
        self.file.write_all_at(&pad, self.data_end)?;
        self.data_crc.update(&pad);
        self.data_crc.update(records);
        self.data_end = tail_at;
        self.tail_len = new_tail.len() as u64;
        self.stats.bytes = tail_at + self.tail_len;
        Ok(())
    }
}

fn write_schema(r: &mut Rec, s: &Schema) {
    let at = r.start(op::SCHEMA);
    r.u16(s.id);
    r.str(&s.name);
    r.str(&s.encoding);
    r.bytes32(&s.data);
    r.finish(at);
}

fn write_channel(r: &mut Rec, c: &Channel) {
    let at = r.start(op::CHANNEL);
    r.u16(c.id);
    r.u16(c.schema_id);
    r.str(&c.topic);
    r.str(&c.message_encoding);
    r.str_map(&c.metadata);
    r.finish(at);
}

/// `DataEnd` (no CRC yet), a `Footer` without summary, and the closing magic.
fn provisional_tail() -> Vec<u8> {
    let mut r = Rec::default();
    let at = r.start(op::DATA_END);
    r.u32(0);
    r.finish(at);
    let at = r.start(op::FOOTER);
    r.u64(0);
    r.u64(0);
    r.u32(0);
    r.finish(at);
    r.0.extend_from_slice(&MAGIC);
    r.0
}

/// A skippable record of exactly `len` bytes (len ≥ 9).
fn padding(len: u64) -> Vec<u8> {
    let mut p = vec![0u8; len as usize];
    p[0] = op::PADDING;
    p[1..9].copy_from_slice(&(len - 9).to_le_bytes());
    p
}

fn lz4_frame(data: &[u8]) -> io::Result<Vec<u8>> {
    use std::io::Write;
    let mut enc = lz4_flex::frame::FrameEncoder::new(Vec::with_capacity(data.len() / 2));
    enc.write_all(data)?;
    enc.finish().map_err(io::Error::other)
}

// ---------------------------------------------------------------------------------------------
// Reading

/// Why an MCAP file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum McapReadError {
    #[error("{path}: {source}")]
    Io { path: String, source: io::Error },
    #[error("{path}: not an MCAP file (no leading magic)")]
    NotMcap { path: String },
    #[error("{path}: message on unknown channel {channel}")]
    UnknownChannel { path: String, channel: u16 },
}

/// One message as read.
#[derive(Debug, Clone, Copy)]
pub struct MessageRef<'a> {
    pub channel: &'a Channel,
    pub sequence: u32,
    pub log_time_ns: u64,
    pub publish_time_ns: u64,
    pub data: &'a [u8],
}

/// What a linear read of a file found besides the messages.
#[derive(Debug, Clone, Default)]
pub struct ReadReport {
    pub schemas: BTreeMap<u16, Schema>,
    pub channels: BTreeMap<u16, Channel>,
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    pub messages: u64,
    pub chunks: u64,
    /// A footer with a summary was found: the file was closed.
    pub closed: bool,
    /// The data ended without a footer, or in an incomplete or corrupt record, at this offset
    /// (what a killed writer leaves); everything before it was read.
    pub damaged_at: Option<u64>,
    pub damage: Option<String>,
}

struct Cur<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Cur<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let s = self.b.get(self.at..self.at.checked_add(n)?)?;
        self.at += n;
        Some(s)
    }
    fn u8(&mut self) -> Option<u8> {
        Some(self.take(1)?[0])
    }
    fn u16(&mut self) -> Option<u16> {
        Some(u16::from_le_bytes(self.take(2)?.try_into().ok()?))
    }
    fn u32(&mut self) -> Option<u32> {
        Some(u32::from_le_bytes(self.take(4)?.try_into().ok()?))
    }
    fn u64(&mut self) -> Option<u64> {
        Some(u64::from_le_bytes(self.take(8)?.try_into().ok()?))
    }
    fn str(&mut self) -> Option<String> {
        let n = self.u32()? as usize;
        Some(String::from_utf8_lossy(self.take(n)?).into_owned())
    }
    fn bytes32(&mut self) -> Option<Vec<u8>> {
        let n = self.u32()? as usize;
        Some(self.take(n)?.to_vec())
    }
    fn str_map(&mut self) -> Option<BTreeMap<String, String>> {
        let n = self.u32()? as usize;
        let mut inner = Cur {
            b: self.take(n)?,
            at: 0,
        };
        let mut m = BTreeMap::new();
        while inner.at < inner.b.len() {
            let k = inner.str()?;
            let v = inner.str()?;
            m.insert(k, v);
        }
        Some(m)
    }
    /// One record: (opcode, content).
    fn record(&mut self) -> Option<(u8, &'a [u8])> {
        let start = self.at;
        let r = (|| {
            let opcode = self.u8()?;
            let len = usize::try_from(self.u64()?).ok()?;
            Some((opcode, self.take(len)?))
        })();
        if r.is_none() {
            self.at = start;
        }
        r
    }
}

fn parse_schema(c: &[u8]) -> Option<Schema> {
    let mut c = Cur { b: c, at: 0 };
    Some(Schema {
        id: c.u16()?,
        name: c.str()?,
        encoding: c.str()?,
        data: c.bytes32()?,
    })
}

fn parse_channel(c: &[u8]) -> Option<Channel> {
    let mut c = Cur { b: c, at: 0 };
    Some(Channel {
        id: c.u16()?,
        schema_id: c.u16()?,
        topic: c.str()?,
        message_encoding: c.str()?,
        metadata: c.str_map()?,
    })
}

/// Reads `path` from the start, calling `on_message` for each message in file order. A file
/// cut short (a killed writer) is read up to its last complete chunk and reported, not refused.
pub fn read_messages(
    path: &Path,
    mut on_message: impl FnMut(&MessageRef<'_>),
) -> Result<ReadReport, McapReadError> {
    let name = path.display().to_string();
    let data = std::fs::read(path).map_err(|source| McapReadError::Io {
        path: name.clone(),
        source,
    })?;
    if data.len() < MAGIC.len() || data[..8] != MAGIC {
        return Err(McapReadError::NotMcap { path: name });
    }
    let mut rep = ReadReport::default();
    let mut cur = Cur { b: &data, at: 8 };
    let damaged = |rep: &mut ReadReport, at: usize, why: &str| {
        rep.damaged_at = Some(at as u64);
        rep.damage = Some(why.to_owned());
    };
    loop {
        let at = cur.at;
        if at == data.len() {
            damaged(&mut rep, at, "the file ends without a footer");
            break;
        }
        let Some((opcode, content)) = cur.record() else {
            damaged(&mut rep, at, "the file ends inside a record");
            break;
        };
        match opcode {
            op::SCHEMA => match parse_schema(content) {
                Some(s) => {
                    rep.schemas.insert(s.id, s);
                }
                None => {
                    damaged(&mut rep, at, "malformed schema record");
                    break;
                }
            },
            op::CHANNEL => match parse_channel(content) {
                Some(c) => {
                    rep.channels.insert(c.id, c);
                }
                None => {
                    damaged(&mut rep, at, "malformed channel record");
                    break;
                }
            },
            op::MESSAGE => {
                read_message(content, &rep.channels, &name, &mut on_message)?;
                rep.messages += 1;
            }
            op::CHUNK => match unpack_chunk(content) {
                Ok(records) => {
                    let mut inner = Cur { b: &records, at: 0 };
                    while let Some((o, c)) = inner.record() {
                        match o {
                            op::SCHEMA => {
                                if let Some(s) = parse_schema(c) {
                                    rep.schemas.insert(s.id, s);
                                }
                            }
                            op::CHANNEL => {
                                if let Some(ch) = parse_channel(c) {
                                    rep.channels.insert(ch.id, ch);
                                }
                            }
                            op::MESSAGE => {
                                read_message(c, &rep.channels, &name, &mut on_message)?;
                                rep.messages += 1;
                            }
                            _ => {}
                        }
                    }
                    rep.chunks += 1;
                }
                Err(why) => {
                    damaged(&mut rep, at, why);
                    break;
                }
            },
            op::METADATA => {
                let mut c = Cur { b: content, at: 0 };
                if let (Some(n), Some(m)) = (c.str(), c.str_map()) {
                    rep.metadata.push((n, m));
                }
            }
            op::FOOTER => {
                let mut c = Cur { b: content, at: 0 };
                rep.closed = c.u64().is_some_and(|s| s != 0);
                if !rep.closed {
                    // A provisional footer: fine for a file whose writer was killed.
                    rep.damage = Some("no summary (the writer did not close the file)".into());
                }
                break;
            }
            // The summary repeats what the data section holds.
            op::DATA_END => {}
            _ => {}
        }
    }
    Ok(rep)
}

fn read_message(
    content: &[u8],
    channels: &BTreeMap<u16, Channel>,
    path: &str,
    on_message: &mut impl FnMut(&MessageRef<'_>),
) -> Result<(), McapReadError> {
    let mut c = Cur { b: content, at: 0 };
    let (Some(id), Some(sequence), Some(log), Some(publish)) = (c.u16(), c.u32(), c.u64(), c.u64())
    else {
        return Ok(());
    };
    let channel = channels.get(&id).ok_or(McapReadError::UnknownChannel {
        path: path.to_owned(),
        channel: id,
    })?;
    on_message(&MessageRef {
        channel,
        sequence,
        log_time_ns: log,
        publish_time_ns: publish,
        data: &content[c.at..],
    });
    Ok(())
}

fn unpack_chunk(content: &[u8]) -> Result<Vec<u8>, &'static str> {
    let mut c = Cur { b: content, at: 0 };
    let head = (|| {
        let _start = c.u64()?;
        let _end = c.u64()?;
        let size = c.u64()?;
        let crc = c.u32()?;
        let compression = c.str()?;
        let len = usize::try_from(c.u64()?).ok()?;
        Some((size, crc, compression, c.take(len)?))
    })();
    let (size, crc, compression, body) = head.ok_or("malformed chunk record")?;
    let records = match compression.as_str() {
        "" => body.to_vec(),
        "lz4" => {
            use std::io::Read;
            let mut out = Vec::with_capacity(size as usize);
            lz4_flex::frame::FrameDecoder::new(body)
                .read_to_end(&mut out)
                .map_err(|_| "corrupt lz4 chunk")?;
            out
        }
        _ => return Err("chunk compression not supported (only lz4 and none)"),
    };
    if records.len() as u64 != size || (crc != 0 && CRC32.checksum(&records) != crc) {
        return Err("chunk fails its size or CRC check");
    }
    Ok(records)
}
