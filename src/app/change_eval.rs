//! `lidar-ins eval-changes`: change detection from a simulated fleet. The true city differs
//! from the map (`sim::changes`); N vehicles (distinct names, seeds) drive it round after
//! round against one SQLite map store; their passes' evidence goes through the
//! [`Aggregator`] and its proposals are applied to the store before the next round. Then fresh
//! vehicles drive with the stale, the learned and the correct map, and an unchanged world is
//! driven for as many passes to count false proposals.

use crate::eval::{error_stats, score, ErrorStats, EPOCH_NS};
use crate::fusion::change::{EvidenceCollector, EvidenceConfig};
use crate::log::Header;
use crate::map::change::{Aggregator, ChangeKind, ChangeRule, PassEvidence};
use crate::map::update::{Limits, UpdateAck};
use crate::map::Plane;
use crate::replay::{run, Aiding, RunOutput};
use crate::sim::changes::{changed_world, corrected_map, ChangedWorld, WorldChanges};
use crate::sim::scenario::Scenario;
use crate::sim::sensors::{simulate_world, ScanPolicy};
use crate::sim::world::World;
use crate::store::{map_file, MapBackend};
use anyhow::{anyhow, Context as _, Result};
use serde::Serialize;

/// What to run.
#[derive(Debug, Clone)]
pub struct ChangeEvalArgs {
    pub scenario: String,
    /// Truncate each pass to this (s).
    pub duration_s: f64,
    pub vehicles: usize,
    /// Rounds of the fleet in the changed world (each vehicle drives once per round).
    pub rounds: usize,
    /// Passes in the unchanged world (0: skip).
    pub unchanged_passes: usize,
    /// Fresh vehicles driving after the fleet, with each map.
    pub later_vehicles: usize,
    pub seed: u64,
    /// Where on the drive (s) the moved, removed and added façades are.
    pub change_at_s: [f64; 3],
    pub shift_m: f64,
    pub rule: ChangeRule,
}

impl Default for ChangeEvalArgs {
    fn default() -> Self {
        ChangeEvalArgs {
            scenario: "urban-canyon".into(),
            duration_s: 120.0,
            vehicles: 3,
            rounds: 3,
            unchanged_passes: 51,
            later_vehicles: 3,
            seed: 100,
            change_at_s: [45.0, 70.0, 95.0],
            shift_m: 0.5,
            rule: ChangeRule::default(),
        }
    }
}

/// One vehicle's pass.
#[derive(Debug, Clone, Serialize)]
pub struct PassRow {
    pub pass: usize,
    pub vehicle: String,
    pub seed: u64,
    pub map_version: u64,
    pub rms_lateral_m: f64,
    pub planes_reported: usize,
    pub planes_missed: usize,
    pub offsets: usize,
    pub new_walls: usize,
}

/// One proposal and what the store answered.
#[derive(Debug, Clone, Serialize)]
pub struct ProposalRow {
    /// Passes taken (fleet-wide) when it was proposed.
    pub after_passes: usize,
    pub kind: ChangeKind,
    pub plane_id: u32,
    pub vehicles: Vec<String>,
    pub offset_m: Option<f64>,
    pub sigma_m: Option<f64>,
    pub update_id: String,
    pub result: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct FleetRun {
    pub passes: Vec<PassRow>,
    pub proposals: Vec<ProposalRow>,
}

/// Accuracy of fresh vehicles after the fleet, by map.
#[derive(Debug, Clone, Serialize)]
pub struct LaterAccuracy {
    pub seeds: Vec<u64>,
    pub stale_map: ErrorStats,
    pub learned_map: ErrorStats,
    pub correct_map: ErrorStats,
}

#[derive(Debug, Clone, Serialize)]
pub struct ChangeEvalReport {
    pub scenario: String,
    pub duration_s: f64,
    pub vehicles: usize,
    pub changes: WorldChanges,
    pub rule: ChangeRule,
    pub changed: FleetRun,
    /// Whether each true change was applied (moved, removed, added) and after how many passes.
    pub moved_applied_after: Option<usize>,
    pub removed_applied_after: Option<usize>,
    pub added_applied_after: Option<usize>,
    /// The learned moved wall's offset error against the truth (m).
    pub moved_offset_error_m: Option<f64>,
    pub later: LaterAccuracy,
    pub unchanged_passes: usize,
    pub unchanged_proposals: Vec<ProposalRow>,
    pub wall_s: f64,
}

/// The run's scenario (truncated, its map noise drawn once for the whole fleet).
fn load(args: &ChangeEvalArgs) -> Result<Scenario> {
    let mut sc = Scenario::load(&args.scenario).map_err(anyhow::Error::msg)?;
    sc.duration_s = Some(args.duration_s);
    Ok(sc)
}

/// One pass of one vehicle in `world` with `map`: its evidence and its error figures.
fn drive(
    sc: &Scenario,
    seed: u64,
    world: &World,
    map: Vec<Plane>,
) -> Result<(PassEvidence, ErrorStats)> {
    let (h, recs) = simulate_world(sc, seed, ScanPolicy::AidingOnly, 10.0, world, map)
        .with_context(|| format!("scenario '{}', seed {seed}", sc.name))?;
    let out = run(&h, &recs, Aiding::All, EPOCH_NS)?;
    let ev = pass_evidence(&h, &out, EvidenceConfig::default());
    Ok((ev, error_stats(score(&h, &recs, &out).iter())))
}

/// The evidence of one replayed pass (what fusion collects live, scan by scan).
pub fn pass_evidence(h: &Header, out: &RunOutput, cfg: EvidenceConfig) -> PassEvidence {
    let mut c = EvidenceCollector::new(cfg);
    for s in &out.lidar {
        let range = h
            .lidars
            .get(s.sensor as usize)
            .map_or(0.0, |l| l.range_max_m);
        c.add_scan(&s.report, &s.lines, &h.map, range);
    }
    c.finish(&h.map)
}

/// Drive every `(seed)` on both cores, in order.
fn drive_all(
    sc: &Scenario,
    seeds: &[u64],
    world: &World,
    map: &[Plane],
) -> Result<Vec<(PassEvidence, ErrorStats)>> {
    let mut res: Vec<Option<Result<(PassEvidence, ErrorStats)>>> =
        seeds.iter().map(|_| None).collect();
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .clamp(1, seeds.len().max(1));
    let chunk = seeds.len().div_ceil(threads).max(1);
    std::thread::scope(|s| {
        for (slot, sd) in res.chunks_mut(chunk).zip(seeds.chunks(chunk)) {
            s.spawn(move || {
                for (o, &seed) in slot.iter_mut().zip(sd) {
                    *o = Some(drive(sc, seed, world, map.to_vec()));
                }
            });
        }
    });
    res.into_iter()
        .map(|r| r.ok_or_else(|| anyhow!("a pass did not run"))?)
        .collect()
}

/// The fleet map: an SQLite store in a temporary folder.
struct Fleet {
    _dir: tempfile::TempDir,
    store: Box<dyn MapBackend>,
    agg: Aggregator,
    limits: Limits,
    proposals: Vec<ProposalRow>,
    passes: usize,
}

impl Fleet {
    fn new(map: Vec<Plane>, rule: ChangeRule) -> Result<Fleet> {
        let dir = tempfile::tempdir()?;
        let mut store: Box<dyn MapBackend> = Box::new(crate::store::sqlite::SqliteStore::open(
            &dir.path().join("fleet.sqlite"),
        )?);
        store.load(&map_file(0, None, map))?;
        Ok(Fleet {
            _dir: dir,
            store,
            agg: Aggregator::new(rule),
            limits: Limits::default(),
            proposals: Vec::new(),
            passes: 0,
        })
    }

    fn planes(&mut self) -> Result<(u64, Vec<Plane>)> {
        let f = self.store.export()?;
        Ok((f.version, f.planes))
    }

    /// Take a pass's evidence, then apply every proposal the evidence supports.
    fn ingest(&mut self, vehicle: &str, map_version: u64, ev: &PassEvidence) -> Result<()> {
        self.passes += 1;
        self.agg.ingest(vehicle, map_version, ev);
        let (_, planes) = self.planes()?;
        let by_id: std::collections::BTreeMap<u32, Plane> =
            planes.into_iter().map(|p| (p.id, p)).collect();
        for p in self.agg.proposals(&|id| by_id.get(&id).copied()) {
            let ack = crate::store::apply_proposal(
                self.store.as_mut(),
                &p,
                &self.limits,
                self.passes as i64,
            )?;
            if let UpdateAck::Applied { version, .. } = &ack {
                self.agg.settle(&p, *version);
            }
            self.proposals.push(ProposalRow {
                after_passes: self.passes,
                kind: p.kind,
                plane_id: p.plane_id,
                vehicles: p.vehicles.clone(),
                offset_m: p.offset_m,
                sigma_m: p.sigma_m,
                update_id: p.update.id.clone(),
                result: format!("{ack:?}"),
            });
        }
        Ok(())
    }
}

/// Drive `rounds` of `vehicles` in `world`; every pass's evidence goes to the fleet in order.
fn fleet_rounds(
    sc: &Scenario,
    args: &ChangeEvalArgs,
    world: &World,
    fleet: &mut Fleet,
    rounds: usize,
    first_seed: u64,
) -> Result<Vec<PassRow>> {
    let mut rows = Vec::new();
    for r in 0..rounds {
        let (version, map) = fleet.planes()?;
        let seeds: Vec<u64> = (0..args.vehicles as u64)
            .map(|v| first_seed + 1000 * r as u64 + v)
            .collect();
        for (v, (ev, err)) in drive_all(sc, &seeds, world, &map)?.into_iter().enumerate() {
            let vehicle = format!("car-{v}");
            fleet.ingest(&vehicle, version, &ev)?;
            rows.push(pass_row(
                fleet.passes,
                vehicle,
                seeds[v],
                version,
                &ev,
                &err,
                &args.rule,
            ));
        }
    }
    Ok(rows)
}

fn pass_row(
    pass: usize,
    vehicle: String,
    seed: u64,
    map_version: u64,
    ev: &PassEvidence,
    err: &ErrorStats,
    rule: &ChangeRule,
) -> PassRow {
    PassRow {
        pass,
        vehicle,
        seed,
        map_version,
        rms_lateral_m: err.rms_lateral_m,
        planes_reported: ev.planes.len(),
        planes_missed: ev
            .planes
            .iter()
            .filter(|p| {
                p.in_view >= rule.min_in_view
                    && p.seen as f64 <= rule.missing_seen_frac * p.in_view as f64
            })
            .count(),
        offsets: ev.planes.iter().filter(|p| p.offset.is_some()).count(),
        new_walls: ev.new_walls.len(),
    }
}

/// Error figures of fresh vehicles (seeds) with one map, all epochs pooled.
fn later(sc: &Scenario, seeds: &[u64], world: &World, map: &[Plane]) -> Result<ErrorStats> {
    let res = drive_all(sc, seeds, world, map)?;
    Ok(pool(res.iter().map(|r| &r.1)))
}

/// RMS figures pooled over runs of equal weight by epochs.
fn pool<'a>(it: impl Iterator<Item = &'a ErrorStats>) -> ErrorStats {
    let mut out = ErrorStats::default();
    let (mut l, mut a, mut d, mut y) = (0.0, 0.0, 0.0, 0.0);
    for e in it {
        let n = e.epochs as f64;
        out.epochs += e.epochs;
        l += n * e.rms_lateral_m.powi(2);
        a += n * e.rms_along_m.powi(2);
        d += n * e.rms_down_m.powi(2);
        y += n * e.rms_yaw_deg.powi(2);
        out.max_lateral_m = out.max_lateral_m.max(e.max_lateral_m);
    }
    let n = out.epochs.max(1) as f64;
    (
        out.rms_lateral_m,
        out.rms_along_m,
        out.rms_down_m,
        out.rms_yaw_deg,
    ) = (
        (l / n).sqrt(),
        (a / n).sqrt(),
        (d / n).sqrt(),
        (y / n).sqrt(),
    );
    out
}

fn applied_after(rows: &[ProposalRow], kind: ChangeKind, plane: Option<u32>) -> Option<usize> {
    rows.iter()
        .find(|r| {
            r.kind == kind
                && plane.is_none_or(|p| p == r.plane_id)
                && r.result.starts_with("Applied")
        })
        .map(|r| r.after_passes)
}

/// The whole evaluation (see the module doc).
pub fn eval_changes(args: &ChangeEvalArgs) -> Result<ChangeEvalReport> {
    let t0 = std::time::Instant::now();
    let sc = load(args)?;
    let tr = sc.trajectory()?;
    let cw: ChangedWorld =
        changed_world(&sc, &tr, args.change_at_s, args.shift_m).ok_or_else(|| {
            anyhow!(
                "scenario '{}': no façades to change along the drive",
                sc.name
            )
        })?;
    let stale = sc.noisy_map(&cw.map_world, sc.seed);
    let mut fleet = Fleet::new(stale.clone(), args.rule.clone())?;
    let passes = fleet_rounds(
        &sc,
        args,
        &cw.true_world,
        &mut fleet,
        args.rounds,
        args.seed,
    )?;
    let (_, learned) = fleet.planes()?;
    let (sd, sn) = (sc.map.sigma_d_m, sc.map.sigma_normal_deg.to_radians());
    let correct = corrected_map(&stale, &cw, sd, sn);
    let seeds: Vec<u64> = (0..args.later_vehicles as u64)
        .map(|k| args.seed + 900_000 + k)
        .collect();
    let later_acc = LaterAccuracy {
        stale_map: later(&sc, &seeds, &cw.true_world, &stale)?,
        learned_map: later(&sc, &seeds, &cw.true_world, &learned)?,
        correct_map: later(&sc, &seeds, &cw.true_world, &correct)?,
        seeds,
    };
    let c = cw.changes;
    let moved_offset_error_m = moved_error(&learned, &correct, c.moved, &fleet.proposals);
    let unchanged_proposals = unchanged(&sc, args)?;
    Ok(ChangeEvalReport {
        scenario: sc.name.clone(),
        duration_s: args.duration_s,
        vehicles: args.vehicles,
        changes: c,
        rule: args.rule.clone(),
        moved_applied_after: applied_after(&fleet.proposals, ChangeKind::Moved, Some(c.moved)),
        removed_applied_after: applied_after(
            &fleet.proposals,
            ChangeKind::Removed,
            Some(c.removed),
        ),
        added_applied_after: applied_after(&fleet.proposals, ChangeKind::New, None),
        moved_offset_error_m,
        changed: FleetRun {
            passes,
            proposals: fleet.proposals,
        },
        later: later_acc,
        unchanged_passes: args.unchanged_passes,
        unchanged_proposals,
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

/// How far the learned moved wall is from the correct one along its normal (m).
fn moved_error(learned: &[Plane], correct: &[Plane], id: u32, rows: &[ProposalRow]) -> Option<f64> {
    applied_after(rows, ChangeKind::Moved, Some(id))?;
    let l = learned.iter().find(|p| p.id == id)?;
    let c = correct.iter().find(|p| p.id == id)?;
    Some(l.d * l.normal.dot(&c.normal).signum() - c.d)
}

/// The unchanged world driven for `unchanged_passes`: every proposal made there (none is right).
fn unchanged(sc: &Scenario, args: &ChangeEvalArgs) -> Result<Vec<ProposalRow>> {
    if args.unchanged_passes == 0 {
        return Ok(Vec::new());
    }
    let tr = sc.trajectory()?;
    let world = sc.world(&tr);
    let map = sc.noisy_map(&world, sc.seed);
    let mut fleet = Fleet::new(map, args.rule.clone())?;
    let rounds = args.unchanged_passes.div_ceil(args.vehicles.max(1));
    fleet_rounds(sc, args, &world, &mut fleet, rounds, args.seed + 500_000)?;
    Ok(fleet.proposals)
}
