//! Inputs the fuzzer found, kept as tests of the fixes in `src/ros/bag.rs`. Run against the
//! reader before the fixes: the record-length test aborted on a 2 PB allocation, the string
//! test on a 4 GiB one (refused by this binary's allocator; a 4 GiB reservation elsewhere), the
//! fuzzer's lz4 input on a 36 PB one, the `.db3` row was read whole. The lz4 chunk whose frame
//! ends early passed before too: the endless loop it guards against is in mcap's sans-io
//! decompression, which the fuzzer hit while the reader drove it for every chunk.

use super::engine::measure;
use super::ros::{mcap_bytes, messages, metadata_yaml};
use lidar_ins::ros::bag::{Bag, ReadCounts};
use std::time::Duration;

/// Offsets and opcodes of an MCAP file's top-level records, up to the footer.
fn records(f: &[u8]) -> Vec<(usize, u8)> {
    let mut out = Vec::new();
    let mut i = 8;
    while i + 9 <= f.len() {
        let len = u64::from_le_bytes(f[i + 1..i + 9].try_into().unwrap()) as usize;
        out.push((i, f[i]));
        if f[i] == mcap::records::op::FOOTER {
            break;
        }
        i += 9 + len;
    }
    out
}

fn first(f: &[u8], opcode: u8) -> usize {
    records(f)
        .into_iter()
        .find(|r| r.1 == opcode)
        .expect("the record is in the file")
        .0
}

fn last(f: &[u8], opcode: u8) -> usize {
    records(f)
        .into_iter()
        .rev()
        .find(|r| r.1 == opcode)
        .expect("the record is in the file")
        .0
}

/// Read an MCAP bag of `file`, returning its counts, heap growth and largest allocation.
fn read(file: &[u8]) -> (ReadCounts, usize, usize) {
    let dir = super::seeds::scratch("regression");
    std::fs::write(
        dir.path().join("metadata.yaml"),
        metadata_yaml("mcap", "bag.mcap"),
    )
    .unwrap();
    std::fs::write(dir.path().join("bag.mcap"), file).unwrap();
    let bag = Bag::open(dir.path()).unwrap();
    let (counts, growth, largest) =
        measure(|| bag.for_each(|_, _, _| std::ops::ControlFlow::Continue(())));
    (counts.unwrap(), growth, largest)
}

#[test]
fn a_record_length_beyond_the_file_ends_it_without_allocating_that_length() {
    let mut f = mcap_bytes(None, false);
    let header = first(&f, mcap::records::op::HEADER);
    // the fuzzer's value (ros_mcap, input 0 of the default seed): 2 PB
    f[header + 1..header + 9].copy_from_slice(&2_248_879_252_518_058u64.to_le_bytes());
    let (counts, growth, largest) = read(&f);
    assert!(counts.truncated.is_some(), "{counts:?}");
    assert_eq!(counts.messages, 0);
    assert!(
        growth < 8 << 20 && largest < 4 << 20,
        "{growth} B, largest {largest} B"
    );
}

#[test]
fn a_string_length_beyond_its_record_is_refused_not_reserved() {
    let mut f = mcap_bytes(None, false);
    let schema = first(&f, mcap::records::op::SCHEMA);
    // the schema's name: a u32 length after its u16 id
    f[schema + 11..schema + 15].copy_from_slice(&0xFFFF_FFF0u32.to_le_bytes());
    let (counts, growth, largest) = read(&f);
    assert_eq!(counts.messages, messages(false).len() as u64, "{counts:?}");
    assert!(
        growth < 8 << 20 && largest < 4 << 20,
        "{growth} B, largest {largest} B"
    );
}

#[test]
fn an_lz4_chunk_shorter_than_it_claims_is_skipped_not_spun_on() {
    let mut f = mcap_bytes(Some(mcap::Compression::Lz4), true);
    // the last chunk (the first declares the channels)
    let chunk = last(&f, mcap::records::op::CHUNK);
    assert_ne!(
        chunk,
        first(&f, mcap::records::op::CHUNK),
        "the file has several chunks"
    );
    // uncompressed_size: after the chunk's start and end times
    let at = chunk + 9 + 16;
    let size = u64::from_le_bytes(f[at..at + 8].try_into().unwrap());
    f[at..at + 8].copy_from_slice(&(size + 1000).to_le_bytes());
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || tx.send(read(&f)).unwrap());
    let (counts, _, _) = rx
        .recv_timeout(Duration::from_secs(20))
        .expect("the bag is read within 20 s");
    assert!(counts.corrupt_chunks >= 1, "{counts:?}");
    assert_eq!(counts.corrupt_chunks, 1, "{counts:?}");
    assert!(counts.messages > 0, "the other chunks are read: {counts:?}");
}

/// Not a fuzzer finding but the same rule for sqlite3 storage: a row longer than
/// `MAX_RECORD_BYTES` ends the file (SQLite's "too big"), and the rows before it are read.
#[test]
fn a_db3_row_beyond_the_record_limit_ends_the_file() {
    let dir = super::seeds::scratch("regression-db3");
    let path = dir.path().join("bag.db3");
    std::fs::write(&path, super::ros::db3_bytes(false)).unwrap();
    let db = rusqlite::Connection::open(&path).unwrap();
    let big = lidar_ins::ros::bag::MAX_RECORD_BYTES as i64 + 1;
    db.execute(
        "INSERT INTO messages(topic_id, timestamp, data) VALUES (2, 0, zeroblob(?1))",
        [big],
    )
    .unwrap();
    drop(db);
    std::fs::write(
        dir.path().join("metadata.yaml"),
        metadata_yaml("sqlite3", "bag.db3"),
    )
    .unwrap();
    let bag = Bag::open(dir.path()).unwrap();
    let counts = bag
        .for_each(|_, _, _| std::ops::ControlFlow::Continue(()))
        .unwrap();
    assert_eq!(counts.messages, messages(false).len() as u64, "{counts:?}");
    assert!(
        counts
            .truncated
            .as_deref()
            .is_some_and(|t| t.contains("too big")),
        "{counts:?}"
    );
}

/// The fuzzer's input itself (ros_mcap, input 8898 of the default seed when it was found; the
/// mode byte, then the file): mcap's sans-io chunk decompression spun on it for ever, and the
/// reader before the fixes aborted on it (a 36 PB allocation).
#[test]
fn the_fuzzers_lz4_input_is_read_in_bounded_time() {
    let input = include_bytes!("inputs/mcap-lz4-spin.bin");
    let file = input[1..].to_vec();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || tx.send(read(&file)).unwrap());
    let (counts, growth, _) = rx
        .recv_timeout(Duration::from_secs(20))
        .expect("the bag is read within 20 s");
    assert!(
        counts.corrupt_chunks + counts.truncated.iter().count() as u64 >= 1,
        "{counts:?}"
    );
    assert!(growth < 8 << 20, "{growth} B");
}
