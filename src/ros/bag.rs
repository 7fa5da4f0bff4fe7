//! rosbag2 folders: `metadata.yaml` and the storage files it lists, MCAP or sqlite3 (`.db3`),
//! read as a stream of raw messages in file order. Nothing holds more than one MCAP chunk (or one
//! sqlite row) at a time, so memory does not grow with the bag.
//!
//! A corrupt MCAP chunk (bad CRC, failed decompression, a malformed record inside) is counted and
//! skipped as a whole; a broken file structure (a record's framing) ends that file, keeping
//! every message read before it.

use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::Read;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

/// The storage plugin of a bag.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Storage {
    Mcap,
    Sqlite3,
}

#[derive(Debug, thiserror::Error)]
pub enum BagError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: metadata.yaml: {why}")]
    Metadata { path: PathBuf, why: String },
    #[error("{path}: storage '{id}' is not supported (mcap, sqlite3)")]
    UnknownStorage { path: PathBuf, id: String },
    #[error("{path}: file compression '{mode}' is not supported (record with storage compression, or decompress the files first)")]
    FileCompression { path: PathBuf, mode: String },
    #[error("{path}: sqlite3: {source}")]
    Sqlite {
        path: PathBuf,
        source: rusqlite::Error,
    },
}

/// A topic as the bag declares it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TopicInfo {
    pub name: String,
    #[serde(rename = "type")]
    pub type_name: String,
    #[serde(default)]
    pub serialization_format: String,
}

#[derive(Debug, Deserialize)]
struct MetadataFile {
    rosbag2_bagfile_information: Info,
}

#[derive(Debug, Deserialize)]
struct Info {
    storage_identifier: String,
    relative_file_paths: Vec<String>,
    #[serde(default)]
    topics_with_message_count: Vec<TopicCount>,
    #[serde(default)]
    compression_mode: String,
    #[serde(default)]
    message_count: u64,
}

#[derive(Debug, Deserialize)]
struct TopicCount {
    topic_metadata: TopicInfo,
}

/// An opened bag folder.
#[derive(Debug, Clone)]
pub struct Bag {
    pub dir: PathBuf,
    pub storage: Storage,
    pub files: Vec<PathBuf>,
    pub topics: Vec<TopicInfo>,
    /// As `metadata.yaml` declares it (for progress).
    pub message_count: u64,
}

/// What reading found besides messages.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ReadCounts {
    pub messages: u64,
    /// MCAP chunks skipped whole (their messages are lost).
    pub corrupt_chunks: u64,
    /// Messages on a channel the file never declared.
    pub unknown_channel: u64,
    /// The reason a file ended early, if one did.
    pub truncated: Option<String>,
}

impl Bag {
    pub fn open(dir: &Path) -> Result<Bag, BagError> {
        let meta_path = dir.join("metadata.yaml");
        let text = std::fs::read_to_string(&meta_path).map_err(|source| BagError::Io {
            path: meta_path.clone(),
            source,
        })?;
        let meta: MetadataFile = serde_norway::from_str(&text).map_err(|e| BagError::Metadata {
            path: dir.to_path_buf(),
            why: e.to_string(),
        })?;
        let info = meta.rosbag2_bagfile_information;
        let storage = match info.storage_identifier.as_str() {
            "mcap" => Storage::Mcap,
            "sqlite3" => Storage::Sqlite3,
            other => {
                return Err(BagError::UnknownStorage {
                    path: dir.to_path_buf(),
                    id: other.into(),
                })
            }
        };
        if !(info.compression_mode.is_empty() || info.compression_mode.eq_ignore_ascii_case("none"))
        {
            return Err(BagError::FileCompression {
                path: dir.to_path_buf(),
                mode: info.compression_mode,
            });
        }
        Ok(Bag {
            dir: dir.to_path_buf(),
            storage,
            message_count: info.message_count,
            files: info
                .relative_file_paths
                .iter()
                .map(|f| dir.join(f))
                .collect(),
            topics: info
                .topics_with_message_count
                .into_iter()
                .map(|t| t.topic_metadata)
                .collect(),
        })
    }

    /// Every message in file order: `f(topic, log_time_ns, cdr_payload)`; `f` may stop early.
    pub fn for_each<F>(&self, mut f: F) -> Result<ReadCounts, BagError>
    where
        F: FnMut(&TopicInfo, i64, &[u8]) -> ControlFlow<()>,
    {
        let mut counts = ReadCounts::default();
        for file in &self.files {
            let flow = match self.storage {
                Storage::Mcap => read_mcap(file, &self.topics, &mut counts, &mut f)?,
                Storage::Sqlite3 => read_sqlite(file, &mut counts, &mut f)?,
            };
            if flow.is_break() {
                break;
            }
        }
        Ok(counts)
    }
}

/// Channel ids of one MCAP file → topics (schema name as the type when metadata lacks it).
#[derive(Default)]
struct Channels {
    schemas: HashMap<u16, String>,
    topics: HashMap<u16, TopicInfo>,
}

impl Channels {
    fn add_record(&mut self, rec: &mcap::records::Record<'_>, declared: &[TopicInfo]) {
        match rec {
            mcap::records::Record::Schema { header, .. } => {
                self.schemas.insert(header.id, header.name.clone());
            }
            mcap::records::Record::Channel(c) => {
                let info = declared.iter().find(|t| t.name == c.topic).cloned();
                let info = info.unwrap_or_else(|| TopicInfo {
                    name: c.topic.clone(),
                    type_name: self.schemas.get(&c.schema_id).cloned().unwrap_or_default(),
                    serialization_format: c.message_encoding.clone(),
                });
                self.topics.insert(c.id, info);
            }
            _ => {}
        }
    }
}

/// One raw message of a chunk, held until the whole chunk has proven sound.
struct Held {
    channel: u16,
    log_time: u64,
    data: Vec<u8>,
}

/// The largest MCAP record read (a chunk, compressed or not, or one message): a length field
/// beyond it is a broken file, not an allocation. Far above rosbag2's chunks (768 KiB by
/// default) and any single 2D-LIDAR, IMU or camera message.
pub const MAX_RECORD_BYTES: usize = 256 << 20;

/// Bytes read from the file per read request: the reader's buffer grows with what the file
/// holds, never with what a length field claims.
const READ_BLOCK: usize = 1 << 20;

/// `mcap::parse_record`, after checking that every length-prefixed string of the record fits in
/// it: mcap's parser reserves a string's claimed length (a `u32`: up to 4 GiB) before reading.
/// Only the records this reader uses are parsed; a chunk holds no others.
fn parse_record(opcode: u8, body: &[u8]) -> Result<mcap::records::Record<'_>, mcap::McapError> {
    use mcap::records::op;
    // fixed bytes before the strings, the strings, and whether a string map follows
    let (fixed, strings, map) = match opcode {
        op::SCHEMA => (2, 2, false),
        op::CHANNEL => (4, 2, true),
        op::CHUNK => (8 + 8 + 8 + 4, 1, false),
        op::MESSAGE => (0, 0, false),
        other => return Err(mcap::McapError::UnexpectedChunkRecord(other)),
    };
    let mut fields = Fields { body, pos: 0 };
    fields.take(opcode, fixed)?;
    for _ in 0..strings {
        fields.string(opcode)?;
    }
    if map {
        let n = fields.u32(opcode)?;
        let start = fields.pos;
        fields.take(opcode, n)?;
        fields.pos = start;
        while fields.pos < start + n {
            fields.string(opcode)?;
            fields.string(opcode)?;
        }
    }
    mcap::parse_record(opcode, body)
}

/// A cursor over a record's fields, refusing a length beyond the record.
struct Fields<'a> {
    body: &'a [u8],
    pos: usize,
}

impl Fields<'_> {
    fn take(&mut self, opcode: u8, n: usize) -> Result<(), mcap::McapError> {
        let end = self.pos.saturating_add(n);
        if end > self.body.len() {
            return Err(mcap::McapError::RecordTooShort {
                opcode,
                len: self.body.len() as u64,
                expected: end as u64,
            });
        }
        self.pos = end;
        Ok(())
    }

    fn u32(&mut self, opcode: u8) -> Result<usize, mcap::McapError> {
        let at = self.pos;
        self.take(opcode, 4)?;
        let b: [u8; 4] = self.body[at..at + 4].try_into().expect("4 bytes");
        Ok(u32::from_le_bytes(b) as usize)
    }

    fn string(&mut self, opcode: u8) -> Result<(), mcap::McapError> {
        let n = self.u32(opcode)?;
        self.take(opcode, n)
    }
}

/// A chunk's records, decompressed (zstd, lz4 or none) within [`MAX_RECORD_BYTES`] and the
/// chunk's own uncompressed size, and checked against its CRC. Decompressed here rather than by
/// mcap's sans-io reader, which spins for ever on a frame that ends before the size it claims.
fn chunk_records(body: &[u8]) -> Result<Vec<u8>, mcap::McapError> {
    let mcap::records::Record::Chunk { header, data } =
        parse_record(mcap::records::op::CHUNK, body)?
    else {
        return Err(mcap::McapError::UnexpectedEoc);
    };
    let size = usize::try_from(header.uncompressed_size)
        .ok()
        .filter(|&n| n <= MAX_RECORD_BYTES)
        .ok_or(mcap::McapError::ChunkTooLarge(header.uncompressed_size))?;
    let mut out = Vec::new();
    let limit = size as u64 + 1;
    match header.compression.as_str() {
        "" => out.extend_from_slice(&data),
        "zstd" => zstd::stream::read::Decoder::with_buffer(&data[..])?
            .take(limit)
            .read_to_end(&mut out)
            .map(drop)?,
        "lz4" => lz4::Decoder::new(&data[..])?
            .take(limit)
            .read_to_end(&mut out)
            .map(drop)?,
        other => return Err(mcap::McapError::UnsupportedCompression(other.into())),
    }
    if out.len() != size {
        return Err(mcap::McapError::DecompressionError(format!(
            "chunk declares {size} bytes, holds {}",
            out.len()
        )));
    }
    let calculated = crc32fast::hash(&out);
    if header.uncompressed_crc != 0 && calculated != header.uncompressed_crc {
        return Err(mcap::McapError::BadChunkCrc {
            saved: header.uncompressed_crc,
            calculated,
        });
    }
    Ok(out)
}

/// The records of one chunk, or the reason it is corrupt.
fn unpack_chunk(
    body: &[u8],
    channels: &mut Channels,
    declared: &[TopicInfo],
) -> Result<Vec<Held>, mcap::McapError> {
    let records = chunk_records(body)?;
    let mut rest = &records[..];
    let mut held = Vec::new();
    while !rest.is_empty() {
        let (head, tail) = rest
            .split_at_checked(9)
            .ok_or(mcap::McapError::UnexpectedEoc)?;
        let len = u64::from_le_bytes(head[1..].try_into().expect("8 bytes"));
        let n = usize::try_from(len)
            .ok()
            .filter(|&n| n <= tail.len())
            .ok_or(mcap::McapError::UnexpectedEoc)?;
        let (record, after) = tail.split_at(n);
        rest = after;
        match parse_record(head[0], record)? {
            mcap::records::Record::Message { header, data } => held.push(Held {
                channel: header.channel_id,
                log_time: header.log_time,
                data: data.into_owned(),
            }),
            other => channels.add_record(&other, declared),
        }
    }
    Ok(held)
}

fn deliver<F>(
    channels: &Channels,
    channel: u16,
    log_time: u64,
    data: &[u8],
    counts: &mut ReadCounts,
    f: &mut F,
) -> ControlFlow<()>
where
    F: FnMut(&TopicInfo, i64, &[u8]) -> ControlFlow<()>,
{
    let Some(topic) = channels.topics.get(&channel) else {
        counts.unknown_channel += 1;
        return ControlFlow::Continue(());
    };
    counts.messages += 1;
    f(topic, log_time as i64, data)
}

fn read_mcap<F>(
    path: &Path,
    declared: &[TopicInfo],
    counts: &mut ReadCounts,
    f: &mut F,
) -> Result<ControlFlow<()>, BagError>
where
    F: FnMut(&TopicInfo, i64, &[u8]) -> ControlFlow<()>,
{
    let io = |source| BagError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut file = std::fs::File::open(path).map_err(io)?;
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_emit_chunks(true)
            .with_record_length_limit(MAX_RECORD_BYTES),
    );
    let mut channels = Channels::default();
    while let Some(event) = reader.next_event() {
        let (opcode, data) = match event {
            Ok(LinearReadEvent::ReadRequest(n)) => {
                let got = file.read(reader.insert(n.min(READ_BLOCK))).map_err(io)?;
                reader.notify_read(got);
                continue;
            }
            Ok(LinearReadEvent::Record { opcode, data }) => (opcode, data),
            Err(e) => {
                counts.truncated = Some(format!("{}: {e}", path.display()));
                break;
            }
        };
        let flow = match opcode {
            mcap::records::op::CHUNK => match unpack_chunk(data, &mut channels, declared) {
                Ok(held) => held.iter().try_for_each(|m| {
                    deliver(&channels, m.channel, m.log_time, &m.data, counts, f)
                }),
                Err(_) => {
                    counts.corrupt_chunks += 1;
                    ControlFlow::Continue(())
                }
            },
            mcap::records::op::MESSAGE => match parse_record(opcode, data) {
                Ok(mcap::records::Record::Message { header, data }) => deliver(
                    &channels,
                    header.channel_id,
                    header.log_time,
                    &data,
                    counts,
                    f,
                ),
                _ => ControlFlow::Continue(()),
            },
            mcap::records::op::SCHEMA | mcap::records::op::CHANNEL => {
                if let Ok(rec) = parse_record(opcode, data) {
                    channels.add_record(&rec, declared);
                }
                ControlFlow::Continue(())
            }
            _ => ControlFlow::Continue(()),
        };
        if flow.is_break() {
            return Ok(flow);
        }
    }
    Ok(ControlFlow::Continue(()))
}

fn read_sqlite<F>(
    path: &Path,
    counts: &mut ReadCounts,
    f: &mut F,
) -> Result<ControlFlow<()>, BagError>
where
    F: FnMut(&TopicInfo, i64, &[u8]) -> ControlFlow<()>,
{
    let sq = |source| BagError::Sqlite {
        path: path.to_path_buf(),
        source,
    };
    let db =
        rusqlite::Connection::open_with_flags(path, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)
            .map_err(sq)?;
    // a row's blob longer than an MCAP record may be is refused (SQLITE_TOOBIG), not allocated
    let limit = i32::try_from(MAX_RECORD_BYTES).expect("the limit fits SQLite's");
    db.set_limit(rusqlite::limits::Limit::SQLITE_LIMIT_LENGTH, limit)
        .map_err(sq)?;
    let mut topics = HashMap::new();
    let mut st = db
        .prepare("SELECT id, name, type, serialization_format FROM topics")
        .map_err(sq)?;
    let rows = st
        .query_map([], |r| {
            Ok((
                r.get::<_, i64>(0)?,
                TopicInfo {
                    name: r.get(1)?,
                    type_name: r.get(2)?,
                    serialization_format: r.get(3)?,
                },
            ))
        })
        .map_err(sq)?;
    for row in rows {
        let (id, info) = row.map_err(sq)?;
        topics.insert(id, info);
    }
    // file order (rosbag2 inserts in arrival order); header stamps are re-ordered downstream
    let mut st = db
        .prepare("SELECT topic_id, timestamp, data FROM messages ORDER BY id")
        .map_err(sq)?;
    let mut rows = st.query([]).map_err(sq)?;
    loop {
        let row = match rows.next() {
            Ok(Some(row)) => row,
            Ok(None) => break,
            Err(e) => {
                counts.truncated = Some(format!("{}: {e}", path.display()));
                break;
            }
        };
        let parsed = (|| {
            let id: i64 = row.get(0)?;
            let t: i64 = row.get(1)?;
            let data = row.get_ref(2)?.as_blob().map_err(rusqlite::Error::from)?;
            Ok::<_, rusqlite::Error>((id, t, data))
        })();
        let Ok((id, t, data)) = parsed else {
            counts.unknown_channel += 1;
            continue;
        };
        let Some(topic) = topics.get(&id) else {
            counts.unknown_channel += 1;
            continue;
        };
        counts.messages += 1;
        if f(topic, t, data).is_break() {
            return Ok(ControlFlow::Break(()));
        }
    }
    Ok(ControlFlow::Continue(()))
}
