//! The map store's commands: `map-import --map FILE.json --store STORE` (a shipped map into
//! either backend), `map-export --store STORE` (back to JSON), `map-history` (the audit) and
//! `map-revert --to VERSION` (an undo sent through the map server as a new update).

use super::stages::{send_checked, StageOverrides};
use super::tools::Written;
use crate::msg::MapUpdateAck;
use crate::store::{revert_update, HistoryEntry, StoreConfig, Summary};
use anyhow::{Context as _, Result};
use std::path::Path;

fn open(store: &str) -> Result<Box<dyn crate::store::MapBackend>> {
    let cfg = StoreConfig::parse(store).map_err(anyhow::Error::msg)?;
    cfg.open().with_context(|| store.to_string())
}

/// Load a `map_store/` JSON map into an empty store.
pub fn map_load(file: &Path, store: &str) -> Result<Summary> {
    let map = crate::map::store::read_map_file(file).with_context(|| file.display().to_string())?;
    let mut s = open(store)?;
    s.load(&map)
        .with_context(|| format!("{store}: loading {}", file.display()))?;
    Ok(s.summary()?)
}

/// Write a store's planes as a `map_store/` JSON map.
pub fn map_dump(store: &str, out: &Path) -> Result<Written> {
    let file = open(store)?.export()?;
    let text = serde_json::to_string_pretty(&file)?;
    std::fs::write(out, text + "\n").with_context(|| out.display().to_string())?;
    Ok(Written {
        path: out.into(),
        items: file.planes.len(),
        what: "planes",
    })
}

/// The applied updates after version `after`, oldest first.
pub fn map_history(store: &str, after: u64) -> Result<Vec<HistoryEntry>> {
    Ok(open(store)?.history(after)?)
}

/// Undo every update after `to` as one new update, sent to the map server (so it is checked,
/// recorded and announced like any other). Its id names the target and the current version:
/// running the command again after a timeout sends the same update.
pub fn map_revert(
    args: &StageOverrides,
    store: &str,
    to: u64,
    timeout_ms: u64,
) -> Result<MapUpdateAck> {
    let mut s = open(store)?;
    let now = s.summary()?.version;
    let history = s.history(to)?;
    drop(s);
    let mut up = revert_update(&history, to, format!("revert-to-{to}-from-{now}"));
    up.sender = "map-revert".into();
    if up.ops.is_empty() {
        anyhow::bail!("nothing to revert: the map has not changed since version {to}");
    }
    send_checked(args, &up, timeout_ms)
}
