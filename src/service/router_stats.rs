//! What a router dropped, counted where it happened: Zenoh's own statistics (its `stats`
//! feature), read from the router's admin space (`@/<zid>/router/metrics`, OpenMetrics text),
//! as `lins_router_dropped_messages_total{direction,reason,message}`. A router refuses what its
//! access control denies without telling the sender; without this the refusals of a router
//! show only in its trace log, and a sensor message a loaded link drops (congestion control
//! `Drop`) only as a gap at its receiver (`service::gaps`).

use std::collections::BTreeMap;

/// One series of dropped network messages: the direction (`ingress`: received and dropped;
/// `egress`: dropped on the way out), Zenoh's reason (`access-control`, `congestion`, …) and
/// the message kind (`put`, `declare`, `query`, …). Zenoh counts access-control drops per
/// router, not per remote: who sent a refused message is in the router's trace log.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct DropKey {
    pub direction: &'static str,
    pub reason: String,
    pub message: String,
}

/// The admin-space selector of a router's metrics: with the transports since closed (their
/// counts stay), uncompressed, without descriptors.
pub fn metrics_selector(zid: &str) -> String {
    format!(
        "@/{zid}/router/metrics?compression=false;descriptors=false;per_link=false;\
         per_key=false;disconnected=true"
    )
}

/// The dropped-message counts in Zenoh's metrics text, summed per [`DropKey`] (over
/// priorities, protocols and transports). Lines of other metrics are ignored.
pub fn parse_drops(text: &str) -> BTreeMap<DropKey, u64> {
    let mut out = BTreeMap::new();
    for line in text.lines().filter(|l| !l.starts_with('#')) {
        let Some((series, value)) = line.rsplit_once(' ') else {
            continue;
        };
        let (name, labels) = series.split_once('{').unwrap_or((series, ""));
        let direction = match name {
            "zenoh_rx_network_message_dropped_payload_bytes_count" => "ingress",
            "zenoh_tx_network_message_dropped_payload_bytes_count" => "egress",
            _ => continue,
        };
        let Ok(n) = value.trim().parse::<f64>() else {
            continue;
        };
        let labels = parse_labels(labels.trim_end_matches('}'));
        let label = |k: &str| labels.get(k).cloned().unwrap_or_default();
        let key = DropKey {
            direction,
            reason: label("reason"),
            message: label("message"),
        };
        *out.entry(key).or_insert(0) += n.max(0.0) as u64;
    }
    out
}

/// `k="v",k2="v2"` (OpenMetrics label values escape `\`, `"` and newlines).
fn parse_labels(s: &str) -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    let mut rest = s;
    while let Some((key, after)) = rest.split_once("=\"") {
        let mut value = String::new();
        let mut chars = after.char_indices();
        let mut end = after.len();
        while let Some((i, c)) = chars.next() {
            match c {
                '\\' => match chars.next() {
                    Some((_, 'n')) => value.push('\n'),
                    Some((_, c)) => value.push(c),
                    None => {}
                },
                '"' => {
                    end = i + 1;
                    break;
                }
                c => value.push(c),
            }
        }
        out.insert(key.trim_start_matches(',').trim().to_string(), value);
        rest = &after[end..];
    }
    out
}

/// The router's drop counts as Prometheus counters: each refresh adds what Zenoh counted
/// since the last (a count that went down, its transport's statistics gone, counts anew).
pub struct RouterDrops {
    counter: prometheus::IntCounterVec,
    seen: BTreeMap<DropKey, u64>,
}

impl RouterDrops {
    pub fn new(counter: prometheus::IntCounterVec) -> RouterDrops {
        RouterDrops {
            counter,
            seen: BTreeMap::new(),
        }
    }

    /// Take a new reading of Zenoh's counts (`parse_drops`).
    pub fn update(&mut self, now: BTreeMap<DropKey, u64>) {
        for (k, n) in now {
            let before = self.seen.get(&k).copied().unwrap_or(0);
            let added = if n >= before { n - before } else { n };
            self.counter
                .with_label_values(&[k.direction, &k.reason, &k.message])
                .inc_by(added);
            self.seen.insert(k, n);
        }
    }
}

/// Zenoh's drop counts of the router `session` (opened in router mode, with the admin space).
pub async fn read_drops(session: &zenoh::Session) -> anyhow::Result<BTreeMap<DropKey, u64>> {
    Ok(parse_drops(&read_metrics(session).await?))
}

/// Zenoh's metrics text of the router `session` ([`metrics_selector`]).
pub async fn read_metrics(session: &zenoh::Session) -> anyhow::Result<String> {
    let selector = metrics_selector(&session.zid().to_string());
    let replies = session
        .get(selector.as_str())
        .await
        .map_err(|e| anyhow::anyhow!("router metrics query: {e}"))?;
    let mut text = String::new();
    while let Ok(reply) = replies.recv_async().await {
        match reply.result() {
            Ok(sample) => text.push_str(&sample.payload().try_to_string()?),
            Err(e) => anyhow::bail!("router metrics: {}", e.payload().try_to_string()?),
        }
    }
    Ok(text)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Counts are summed over the series' other labels, per direction, reason and message;
    /// payload histograms' other lines do not count (the lines as a router printed them).
    #[test]
    fn drops_are_summed_per_direction_reason_and_message() {
        let text = r#"zenoh_tx_network_message_dropped_payload_bytes_count{local_id="21e5",local_whatami="router",priority="control",message="declare",protocol="",reason="access-control"} 3
zenoh_rx_network_message_dropped_payload_bytes_count{local_id="21e5",local_whatami="router",priority="data",message="put",protocol="",reason="access-control"} 25
zenoh_rx_network_message_dropped_payload_bytes_count{local_id="21e5",local_whatami="router",priority="data_low",message="put",protocol="",reason="access-control"} 2
zenoh_rx_network_message_dropped_payload_bytes_sum{local_id="21e5",local_whatami="router",priority="data",message="put",protocol="",reason="access-control"} 999
zenoh_tx_network_message_dropped_payload_bytes_count{local_id="21e5",remote_zid="r2",priority="data",message="put",protocol="tcp",reason="congestion"} 7
zenoh_rx_network_message_bytes_count{local_id="21e5"} 5
# EOF"#;
        let d = parse_drops(text);
        let k = |direction, reason: &str, message: &str| DropKey {
            direction,
            reason: reason.into(),
            message: message.into(),
        };
        assert_eq!(d.len(), 3, "{d:?}");
        assert_eq!(d[&k("ingress", "access-control", "put")], 27);
        assert_eq!(d[&k("egress", "access-control", "declare")], 3);
        assert_eq!(d[&k("egress", "congestion", "put")], 7);
    }

    #[test]
    fn label_values_are_unescaped() {
        let l = parse_labels(r#"a="x\"y",b="p\\q",c="""#);
        assert_eq!(l["a"], "x\"y");
        assert_eq!(l["b"], "p\\q");
        assert_eq!(l["c"], "");
    }

    /// A reading adds what is new; a count that went down counts anew from zero.
    #[test]
    fn readings_add_what_is_new() {
        let c = prometheus::IntCounterVec::new(
            prometheus::Opts::new("t", "t"),
            &["direction", "reason", "message"],
        )
        .unwrap();
        let mut r = RouterDrops::new(c.clone());
        let key = DropKey {
            direction: "ingress",
            reason: "access-control".into(),
            message: "put".into(),
        };
        let at = |n| BTreeMap::from([(key.clone(), n)]);
        r.update(at(4));
        r.update(at(6));
        r.update(at(1));
        let got = c
            .with_label_values(&["ingress", "access-control", "put"])
            .get();
        assert_eq!(got, 7);
    }
}
