//! Map server stage: the fleet map in `map_store/`, served by region through a Zenoh
//! queryable; compare-and-set updates written durably before they are acknowledged, then
//! announced on the notices key so every vehicle's fusion refreshes.

use super::telemetry::HealthStatus;
use super::telemetry::MapMetrics;
use super::Ctx;
use crate::map::store::{MapStore, StoreError};
use crate::msg::{decode, encode, keys, MapNotice, MapQuery, MapReply, MapUpdate, MapUpdateAck};
use anyhow::Context as _;
use std::path::PathBuf;
use zenoh::qos::CongestionControl;

pub const STAGE: &str = "map-server";

/// Serve the map file at `path` until `stop` turns true. `ctx.vehicle` is unused: the map is
/// fleet-wide.
pub async fn run(ctx: Ctx, path: PathBuf) -> anyhow::Result<()> {
    let Ctx {
        session,
        telemetry: tel,
        mut stop,
        ..
    } = ctx;
    let e = |e: zenoh::Error| anyhow::anyhow!(e);
    let m = MapMetrics::register(&tel);
    let mut store = MapStore::open(&path).with_context(|| path.display().to_string())?;
    m.version.set(store.version() as i64);
    m.planes.set(store.len() as i64);
    let _token = super::declare_alive(&session, &keys::fleet(), STAGE).await?;
    let queries = session
        .declare_queryable(keys::map_query())
        .await
        .map_err(e)?;
    let updates = session
        .declare_queryable(keys::map_update())
        .await
        .map_err(e)?;
    let notices = session
        .declare_publisher(keys::map_notices())
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(e)?;
    tel.set_health(
        STAGE,
        HealthStatus::Ok,
        format!("{} planes at version {}", store.len(), store.version()),
    );
    tracing::info!(
        "map server: {} planes at version {} from {}",
        store.len(),
        store.version(),
        path.display()
    );
    loop {
        tokio::select! {
            q = queries.recv_async() => {
                let Ok(q) = q else { break };
                let bytes = q.payload().map(|p| p.to_bytes().to_vec()).unwrap_or_default();
                match decode::<MapQuery>(&bytes) {
                    Ok(mq) => {
                        tel.received(STAGE, "map_query");
                        let reply = MapReply { version: store.version(), planes: store.query(mq.center_ne_m, mq.radius_m) };
                        q.reply(q.key_expr().clone(), encode(&reply)).await.map_err(e)?;
                        tel.published(STAGE, "map_reply");
                    }
                    Err(err) => {
                        tel.rejected(STAGE, "map_query", &err);
                        q.reply_err(err.to_string()).await.map_err(e)?;
                    }
                }
            }
            q = updates.recv_async() => {
                let Ok(q) = q else { break };
                let bytes = q.payload().map(|p| p.to_bytes().to_vec()).unwrap_or_default();
                let ack = match decode::<MapUpdate>(&bytes) {
                    Ok(up) => {
                        tel.received(STAGE, "map_update");
                        // the durable write (fsync) blocks: keep it off the async workers
                        match tokio::task::block_in_place(|| store.apply(&up)) {
                            Ok(v) => MapUpdateAck::Applied { version: v },
                            Err(StoreError::Conflict { current, .. }) => MapUpdateAck::Conflict { current_version: current },
                            Err(err) => MapUpdateAck::Rejected { reason: err.to_string() },
                        }
                    }
                    Err(err) => {
                        tel.rejected(STAGE, "map_update", &err);
                        MapUpdateAck::Rejected { reason: err.to_string() }
                    }
                };
                let result = match &ack { MapUpdateAck::Applied { .. } => "applied", MapUpdateAck::Conflict { .. } => "conflict", MapUpdateAck::Rejected { .. } => "rejected" };
                m.updates.with_label_values(&[result]).inc();
                q.reply(q.key_expr().clone(), encode(&ack)).await.map_err(e)?;
                if let MapUpdateAck::Applied { version } = ack {
                    m.version.set(version as i64);
                    m.planes.set(store.len() as i64);
                    tracing::info!("map server: version {version} ({} planes)", store.len());
                    notices.put(encode(&MapNotice { version })).await.map_err(e)?;
                    tel.published(STAGE, "map_notice");
                }
            }
            _ = stop.changed() => if *stop.borrow() { break },
        }
    }
    tel.set_health(STAGE, HealthStatus::Stopped, "");
    Ok(())
}

/// Send a map update and wait for the server's acknowledgement.
pub async fn send_update(session: &zenoh::Session, up: &MapUpdate) -> anyhow::Result<MapUpdateAck> {
    let replies = session
        .get(keys::map_update())
        .payload(encode(up))
        .timeout(std::time::Duration::from_secs(5))
        .await
        .map_err(anyhow::Error::msg)?;
    match replies.recv_async().await {
        Ok(r) => match r.result() {
            Ok(s) => decode::<MapUpdateAck>(&s.payload().to_bytes()).map_err(anyhow::Error::msg),
            Err(err) => Err(anyhow::anyhow!(
                "map server: {}",
                String::from_utf8_lossy(&err.payload().to_bytes())
            )),
        },
        Err(_) => Err(anyhow::anyhow!("no map server answered")),
    }
}
