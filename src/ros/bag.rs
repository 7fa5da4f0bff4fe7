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

/// The records of one chunk, or the reason it is corrupt.
fn unpack_chunk(
    body: &[u8],
    channels: &mut Channels,
    declared: &[TopicInfo],
) -> Result<Vec<Held>, mcap::McapError> {
    let mcap::records::Record::Chunk { header, data } =
        mcap::parse_record(mcap::records::op::CHUNK, body)?
    else {
        return Ok(Vec::new());
    };
    let mut held = Vec::new();
    for rec in mcap::read::ChunkReader::new(header, &data)? {
        match rec? {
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
    let mut reader =
        LinearReader::new_with_options(LinearReaderOptions::default().with_emit_chunks(true));
    let mut channels = Channels::default();
    while let Some(event) = reader.next_event() {
        let (opcode, data) = match event {
            Ok(LinearReadEvent::ReadRequest(n)) => {
                let got = file.read(reader.insert(n)).map_err(io)?;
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
            mcap::records::op::MESSAGE => match mcap::parse_record(opcode, data) {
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
                if let Ok(rec) = mcap::parse_record(opcode, data) {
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
