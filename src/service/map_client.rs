//! Fetching the map from the map server: a region query over Zenoh.

use crate::msg::{decode, encode, keys, MapQuery, MapReply};
use std::time::Duration;

/// Where fusion's map comes from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MapSource {
    /// The planes of the vehicle description (a log header or scenario), fixed.
    Description,
    /// The map server: the planes within `radius_m` of the vehicle, queried again when the
    /// vehicle is `refresh_m` from the last query's centre and on every fleet update.
    Remote { radius_m: f64, refresh_m: f64 },
}

/// The planes within `radius_m` of `center_ne_m`, at the newest version any map server has.
pub async fn fetch_map(
    session: &zenoh::Session,
    center_ne_m: [f64; 2],
    radius_m: f64,
) -> anyhow::Result<MapReply> {
    let q = MapQuery {
        center_ne_m,
        radius_m,
    };
    let replies = session
        .get(keys::map_query())
        .payload(encode(&q))
        // a region's planes can be large: the reply blocks rather than drops
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .timeout(Duration::from_secs(2))
        .await
        .map_err(anyhow::Error::msg)?;
    let mut best: Option<MapReply> = None;
    let mut why = "no map server answered".to_string();
    while let Ok(r) = replies.recv_async().await {
        match r.result() {
            Ok(s) => match decode::<MapReply>(&s.payload().to_bytes()) {
                Ok(m) if best.as_ref().is_none_or(|b| m.version > b.version) => best = Some(m),
                Ok(_) => {}
                Err(e) => why = format!("bad map reply: {e}"),
            },
            Err(e) => {
                why = format!(
                    "map server error: {}",
                    String::from_utf8_lossy(&e.payload().to_bytes())
                )
            }
        }
    }
    best.ok_or_else(|| anyhow::anyhow!(why))
}
