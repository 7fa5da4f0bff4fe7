//! The filter that starts and keeps itself: self-alignment (see [`super::init`]) or a map search
//! (see [`super::map_search`]) gives the first state, the engine runs from it, the integrity
//! monitor (see [`super::integrity`]) watches it, and on `Lost` the map search re-initializes.

use super::deskew::Sweep;
use super::engine::{Engine, LidarUse, Output};
use super::init::{initial_cov, AlignConfig, AlignPriors, Aligned, Aligner, Level};
use super::integrity::{IntegrityConfig, IntegrityMonitor, NavStatus};
use super::map_search::{
    search, Pose2, Scorer, SearchConfig, SearchLine, SearchPrior, SearchResult,
};
use super::reanchor::{judge, ReanchorConfig};
use super::{Filter, FilterConfig, GnssFix};
use crate::conventions::{exp_so3, idx, s_to_ns, yaw_pitch_roll, Quat, TimeNs, Vec3};
use crate::ins::error_model::Mat15;
use crate::ins::{ImuSample, NavState};
use crate::lidar::ExtractedLine;
use crate::map::Plane;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NavigatorConfig {
    pub align: AlignConfig,
    pub search: SearchConfig,
    pub integrity: IntegrityConfig,
    /// On `Lost` with GNSS refused, take the fix when the LIDAR fits there (see
    /// [`super::reanchor`]); tried before a map search.
    pub reanchor: ReanchorConfig,
    /// Radius of the map search around the last GNSS fix or the estimate when lost (m).
    pub reinit_radius_m: f64,
    /// Search the map at rest when no GNSS fix came for this long (s).
    pub search_without_gnss_s: f64,
    /// A search while moving uses the scans of this many seconds (s); each search that
    /// declines makes the next one's window `search_retry_s` longer, up to
    /// `search_window_max_s` (see [`NavigatorConfig::search_window_after`]).
    pub search_window_s: f64,
    pub search_window_max_s: f64,
    /// A declined search is tried again this long after (s), with the scans driven since.
    pub search_retry_s: f64,
    /// 1σ the filter starts with after a map search: horizontal position (m), yaw (deg),
    /// velocity (m/s) when moving.
    pub search_sigma_pos_m: f64,
    pub search_sigma_yaw_deg: f64,
    pub search_sigma_vel_mps: f64,
    /// Re-initialize on `Lost` (off: only report it).
    pub reinit_on_lost: bool,
}

impl Default for NavigatorConfig {
    fn default() -> Self {
        Self {
            align: AlignConfig::default(),
            search: SearchConfig::default(),
            integrity: IntegrityConfig::default(),
            reanchor: ReanchorConfig::default(),
            reinit_radius_m: 30.0,
            search_without_gnss_s: 2.0,
            search_window_s: 2.0,
            // the windows' relative motion is the INS's: with a velocity error of 0.05 m/s (1σ)
            // the oldest scans are misplaced enough for wrong answers, 8 in 300 trials with 6 s,
            // 2 with 3 s (`bench map-search --drive-s 10 --vel-err-mps 0.05`); 3 s did not
            // recover from the mis-mapped block of tests/service.rs a_wrong_map, 6 s does
            search_window_max_s: 6.0,
            search_retry_s: 1.0,
            search_sigma_pos_m: 0.5,
            search_sigma_yaw_deg: 0.5,
            search_sigma_vel_mps: 0.3,
            // off by default: a wrong re-initialization is worse than a reported `lost`; the
            // bench's trials (README) are 0 wrong-but-confident in 300 with the relative motion
            // exact or off by 0.02 m/s, but 8 in 300 at 0.05 m/s
            reinit_on_lost: false,
        }
    }
}

impl NavigatorConfig {
    /// The window of scans (s) of a search after `declines` searches in a row declined: the
    /// scans of the street driven meanwhile are scored jointly with the earlier ones (their
    /// relative placement is the INS's, right to centimetres over seconds), so a mirror image
    /// of the street or a façade pattern repeated along it that one window cannot tell from the
    /// truth meets the corner or the asymmetric stretch that can. Capped: INS drift grows with
    /// the window, and the search's time with its lines (`lidar-ins bench map-search`).
    pub fn search_window_after(&self, declines: u32) -> f64 {
        (self.search_window_s + declines as f64 * self.search_retry_s)
            .min(self.search_window_max_s.max(self.search_window_s))
    }
}

/// How the filter got a state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StartedBy {
    GnssAlignment,
    MapSearch,
    /// The initial state the log or vehicle description gives.
    Given,
    /// A restarted fusion continuing from the propagator's state.
    Resumed,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum NavEvent {
    Started {
        t_ns: TimeNs,
        by: StartedBy,
        moving_since_ns: Option<TimeNs>,
    },
    Status {
        t_ns: TimeNs,
        status: NavStatus,
    },
    /// A map search when lost: whether it was confident and applied.
    Reinit {
        t_ns: TimeNs,
        applied: bool,
        score_m: f64,
        runner_up_m: f64,
    },
    /// A refused GNSS fix judged by the LIDAR when lost (see [`super::reanchor`]): the
    /// horizontal distance from the estimate to the fix, the LIDAR's score at each, whether
    /// the estimate was moved to the fix.
    Reanchor {
        t_ns: TimeNs,
        applied: bool,
        offset_m: f64,
        score_estimate_m: f64,
        score_fix_m: f64,
        /// The velocity correction taken with it (see `Navigator::velocity_error`; m/s).
        velocity_mps: f64,
    },
}

impl NavEvent {
    pub fn t_ns(&self) -> TimeNs {
        match self {
            NavEvent::Started { t_ns, .. }
            | NavEvent::Status { t_ns, .. }
            | NavEvent::Reinit { t_ns, .. }
            | NavEvent::Reanchor { t_ns, .. } => *t_ns,
        }
    }

    /// The status after this event, `before` it: a (re)started filter is `Degraded` until the
    /// monitor has a full window (see [`IntegrityMonitor::restart`]).
    pub fn status_after(&self, before: NavStatus) -> NavStatus {
        match self {
            NavEvent::Started { .. } => NavStatus::Degraded,
            NavEvent::Status { status, .. } => *status,
            NavEvent::Reinit { .. } | NavEvent::Reanchor { .. } => before,
        }
    }
}

/// The status at `t_ns` of a run with `events` (in time order).
pub fn status_at(events: &[NavEvent], t_ns: TimeNs) -> NavStatus {
    events
        .iter()
        .take_while(|e| e.t_ns() <= t_ns)
        .fold(NavStatus::Initializing, |s, e| e.status_after(s))
}

/// A refused GNSS fix, its offset from the estimate and the velocity error it shows.
#[derive(Debug, Clone, Copy)]
struct Refusal {
    fix: GnssFix,
    delta: Vec3,
    dv: Option<Vec3>,
}

#[derive(Debug, Clone)]
struct Recent {
    t_ns: TimeNs,
    sensor: u8,
    lines: Vec<ExtractedLine>,
    x: Option<NavState>,
}

pub struct Navigator {
    cfg: NavigatorConfig,
    filter_cfg: FilterConfig,
    lidars: Vec<LidarUse>,
    map: Vec<Plane>,
    pri: AlignPriors,
    prior: Option<SearchPrior>,
    aligner: Aligner,
    engine: Option<Engine>,
    monitor: IntegrityMonitor,
    /// Recent scans' lines, with the filter's state at their time once it processed them.
    recent: VecDeque<Recent>,
    last_fix: Option<GnssFix>,
    /// The last refused fix: its time and its offset from the estimate (the change of that
    /// offset between fixes is the estimate's velocity error, see `velocity_error`).
    last_refused: Option<(TimeNs, Vec3)>,
    last_imu: Option<ImuSample>,
    first_imu_ns: Option<TimeNs>,
    last_search_ns: Option<TimeNs>,
    /// Searches in a row that declined (they lengthen the next one's window).
    declines: u32,
    /// A given initial state, started at the first IMU sample.
    given: Option<(NavState, Mat15)>,
    given_unstarted: bool,
    pub snapshot_every_ns: TimeNs,
    /// The NHC period of the engine (0: off), see [`Engine::nhc_every_ns`].
    pub nhc_every_ns: TimeNs,
    pub events: Vec<NavEvent>,
}

impl Navigator {
    /// `prior`: where the car is known to be roughly (for a map search before any GNSS).
    pub fn new(
        cfg: NavigatorConfig,
        filter_cfg: FilterConfig,
        lidars: Vec<LidarUse>,
        mut map: Vec<Plane>,
        pri: AlignPriors,
        prior: Option<SearchPrior>,
    ) -> Self {
        // the engine's order, whatever the map's source (a file, a query reply)
        map.sort_by_key(|p| p.id);
        Self {
            aligner: Aligner::new(cfg.align.clone(), pri),
            monitor: IntegrityMonitor::new(cfg.integrity.clone()),
            recent: VecDeque::new(),
            cfg,
            filter_cfg,
            lidars,
            map,
            pri,
            prior,
            engine: None,
            last_fix: None,
            last_refused: None,
            last_imu: None,
            first_imu_ns: None,
            last_search_ns: None,
            declines: 0,
            given: None,
            given_unstarted: false,
            snapshot_every_ns: 0,
            nhc_every_ns: 0,
            events: Vec::new(),
        }
    }

    /// Start from a given state and covariance at the first IMU sample instead of aligning:
    /// the engine of a log with `init_state` (the same filter `replay` always built).
    pub fn start_from(&mut self, x0: NavState, p0: Mat15) {
        self.given = Some((x0, p0));
    }

    /// Continue from `x`, `p` standing on IMU sample `s` (a restarted fusion resuming from the
    /// propagator's state); later samples only are taken.
    pub fn resume(&mut self, x: NavState, p: Mat15, s: &ImuSample) {
        self.given = None;
        self.given_unstarted = false;
        self.first_imu_ns.get_or_insert(s.t_ns);
        // a running engine's counters carry on (they feed monotone counters downstream)
        let counts = self.engine.as_ref().map(|e| e.counts.clone());
        self.start_engine(x, p, s, StartedBy::Resumed, None);
        if let (Some(e), Some(c)) = (&mut self.engine, counts) {
            e.counts = c;
        }
    }

    /// Replace the map (a refreshed region or a fleet update); see [`Engine::set_map`].
    pub fn set_map(&mut self, mut planes: Vec<Plane>) -> bool {
        planes.sort_by_key(|p| p.id);
        if planes == self.map {
            return false;
        }
        if let Some(e) = &mut self.engine {
            e.set_map(planes.clone());
        }
        self.map = planes;
        true
    }

    pub fn map(&self) -> &[Plane] {
        &self.map
    }

    pub fn push_odometry(&mut self, w: super::WheelSpeed) {
        self.build_given();
        if let Some(e) = &mut self.engine {
            e.push_odometry(w);
        }
    }

    /// The engine of a given state, built at the first input (the periods are set by then).
    fn build_given(&mut self) {
        let Some((x0, p0)) = self.given.take() else {
            return;
        };
        let filter = Filter::new(x0, p0, self.filter_cfg.clone());
        self.install(Engine::new(
            filter,
            self.lidars.clone(),
            self.map.clone(),
            0,
        ));
        self.given_unstarted = true;
    }

    /// The monitor of a given state starts with its first IMU sample.
    fn start_given(&mut self, s: &ImuSample) {
        self.build_given();
        if std::mem::take(&mut self.given_unstarted) {
            self.monitor.restart(s.t_ns);
            self.events.push(NavEvent::Started {
                t_ns: s.t_ns,
                by: StartedBy::Given,
                moving_since_ns: None,
            });
        }
    }

    fn install(&mut self, mut e: Engine) {
        e.snapshot_every_ns = self.snapshot_every_ns;
        e.nhc_every_ns = self.nhc_every_ns;
        self.engine = Some(e);
    }

    pub fn status(&self) -> NavStatus {
        self.monitor.status()
    }

    pub fn engine(&self) -> Option<&Engine> {
        self.engine.as_ref()
    }

    pub fn push_gnss(&mut self, fix: GnssFix) {
        self.build_given();
        self.last_fix = Some(fix);
        match &mut self.engine {
            Some(e) => e.push_gnss(fix),
            None => self.aligner.push_gnss(&fix),
        }
    }

    /// The lines of an instantaneous scan.
    pub fn push_lines(&mut self, sensor: u8, t_ns: TimeNs, lines: Vec<ExtractedLine>) {
        self.push_swept_lines(sensor, t_ns, lines, Sweep::default());
    }

    /// The lines of a scan whose beams were measured over `sweep` (the engine deskews them;
    /// the map search takes them as they are).
    pub fn push_swept_lines(
        &mut self,
        sensor: u8,
        t_ns: TimeNs,
        lines: Vec<ExtractedLine>,
        sweep: Sweep,
    ) {
        self.build_given();
        if (sensor as usize) < self.lidars.len() {
            let keep = s_to_ns(self.cfg.search_window_after(u32::MAX) + 0.5);
            while self.recent.front().is_some_and(|r| r.t_ns < t_ns - keep) {
                self.recent.pop_front();
            }
            self.recent.push_back(Recent {
                t_ns,
                sensor,
                lines: lines.clone(),
                x: None,
            });
        }
        if let Some(e) = &mut self.engine {
            e.push_swept_lines(sensor, t_ns, lines, sweep);
        }
    }

    /// Take an IMU sample; outputs of the running engine are appended to `out`.
    pub fn push_imu(&mut self, s: ImuSample, out: &mut Vec<Output>) {
        self.first_imu_ns.get_or_insert(s.t_ns);
        self.start_given(&s);
        let from = out.len();
        match &mut self.engine {
            Some(e) => e.push_imu(s, out),
            None => self.initialize(&s),
        }
        self.last_imu = Some(s);
        if self.engine.is_some() {
            self.watch(&out[from..], &s);
        }
    }

    fn initialize(&mut self, s: &ImuSample) {
        self.aligner.push_imu(s);
        if let Some(a) = self.aligner.poll() {
            self.start_aligned(a, s);
            return;
        }
        let quiet = self
            .last_fix
            .map_or(s.t_ns - self.first_imu_ns.unwrap_or(s.t_ns), |f| {
                s.t_ns - f.t_ns
            });
        if quiet < s_to_ns(self.cfg.search_without_gnss_s) {
            return;
        }
        if let (Some(level), Some(prior)) = (self.aligner.level_at_rest(), self.prior) {
            self.start_by_search(&level, &prior, s);
        }
    }

    fn start_engine(
        &mut self,
        x: NavState,
        p: Mat15,
        s: &ImuSample,
        by: StartedBy,
        moving: Option<TimeNs>,
    ) {
        let filter = Filter::resumed(x, p, *s, self.filter_cfg.clone());
        let mut e = Engine::new(filter, self.lidars.clone(), self.map.clone(), 0);
        e.resume_after(s.t_ns);
        self.install(e);
        self.monitor.restart(s.t_ns);
        self.events.push(NavEvent::Started {
            t_ns: s.t_ns,
            by,
            moving_since_ns: moving,
        });
    }

    fn start_aligned(&mut self, a: Aligned, s: &ImuSample) {
        self.start_engine(
            a.state,
            a.cov,
            s,
            StartedBy::GnssAlignment,
            Some(a.moving_since_ns),
        );
    }

    /// At rest: the lines of every scanner at the newest scan time, levelled by `q_level`.
    fn lines_at_rest(&self, q_level: &Quat) -> Option<(TimeNs, Vec<SearchLine>)> {
        let t = self.recent.back()?.t_ns;
        let lines = self
            .recent
            .iter()
            .filter(|r| r.t_ns == t)
            .flat_map(|r| {
                let ext = self.lidars[r.sensor as usize].extrinsics;
                r.lines
                    .iter()
                    .map(move |l| SearchLine::at_reference(ext, *l, q_level))
            })
            .collect();
        Some((t, lines))
    }

    /// Moving: the lines of the last `window_s`, placed by the filter's relative motion
    /// (right over seconds even when its absolute pose is lost), in H of the newest one.
    fn lines_moving(&self, window_s: f64) -> Option<(TimeNs, Vec<SearchLine>)> {
        let newest = self.recent.iter().rev().find_map(|r| r.x)?;
        let (yaw, _, _) = yaw_pitch_roll(&newest.q_g_i);
        let q_h_g = exp_so3(&Vec3::new(0.0, 0.0, -yaw));
        let from = newest.t_ns - s_to_ns(window_s);
        let lines = self
            .recent
            .iter()
            .filter(|r| r.t_ns >= from)
            .filter_map(|r| r.x.map(|x| (r, x)))
            .flat_map(|(r, x)| {
                let ext = self.lidars[r.sensor as usize].extrinsics;
                r.lines.iter().map(move |l| SearchLine {
                    ext,
                    line: *l,
                    p_h_i: q_h_g * (x.p_g_i - newest.p_g_i),
                    q_h_i: q_h_g * x.q_g_i,
                })
            })
            .collect();
        Some((newest.t_ns, lines))
    }

    fn run_search(
        &mut self,
        at_rest: Option<&Quat>,
        prior: &SearchPrior,
        now: TimeNs,
    ) -> Option<(TimeNs, SearchResult)> {
        let retry = s_to_ns(self.cfg.search_retry_s);
        if self.last_search_ns.is_some_and(|t| now - t < retry) {
            return None;
        }
        if self.last_search_ns.is_none_or(|t| now - t > 2 * retry) {
            // a new episode: the declines of an earlier one say nothing about this street
            self.declines = 0;
        }
        let (t, lines) = match at_rest {
            Some(q) => self.lines_at_rest(q)?,
            None => self.lines_moving(self.cfg.search_window_after(self.declines))?,
        };
        if now - t > s_to_ns(0.25) {
            return None;
        }
        self.last_search_ns = Some(now);
        let r = search(&lines, &self.map, prior, &self.cfg.search).ok()?;
        self.declines = if r.confident { 0 } else { self.declines + 1 };
        Some((t, r))
    }

    fn start_by_search(&mut self, level: &Level, prior: &SearchPrior, s: &ImuSample) {
        let Some((_, r)) = self.run_search(Some(&level.q_h_i), prior, s.t_ns) else {
            return;
        };
        let (Some(pose), true) = (r.pose, r.confident) else {
            return;
        };
        let q = exp_so3(&Vec3::new(0.0, 0.0, pose.yaw_rad)) * level.q_h_i;
        let x = NavState {
            t_ns: s.t_ns,
            p_g_i: Vec3::new(pose.north_m, pose.east_m, prior.center.z),
            v_g_i: Vec3::zeros(),
            q_g_i: q,
            b_a: Vec3::zeros(),
            b_g: level.b_g,
        };
        let sp = self.cfg.search_sigma_pos_m;
        // height: the prior's, known to its radius
        let pos_sigma = Vec3::new(sp, sp, prior.radius_m);
        let p = initial_cov(
            &self.pri,
            level,
            &x,
            &pos_sigma,
            self.cfg.search_sigma_yaw_deg.to_radians(),
            self.cfg.align.velocity_sigma_floor_mps,
            0.0,
        );
        self.start_engine(x, p, s, StartedBy::MapSearch, None);
    }

    /// Feed the monitor with the engine's outputs; on `Lost`, judge a refused fix for a
    /// re-anchor, else (with `reinit_on_lost`) search the map.
    fn watch(&mut self, outs: &[Output], s: &ImuSample) {
        let (mut changed, mut refused) = (false, false);
        for o in outs {
            match o {
                Output::Lidar {
                    t_ns,
                    sensor,
                    report,
                    lines,
                } => {
                    if let Some(e) = &self.engine {
                        // the state at the scan: the filter stands at most one IMU step past it
                        let mut x = e.filter.x;
                        x.p_g_i -= x.v_g_i * crate::conventions::dt_s(*t_ns, x.t_ns);
                        x.t_ns = *t_ns;
                        if let Some(r) = self
                            .recent
                            .iter_mut()
                            .rev()
                            .find(|r| r.t_ns == *t_ns && r.sensor == *sensor)
                        {
                            r.x = Some(x);
                        }
                    }
                    let nis: f64 = report.lines.iter().filter_map(|l| l.nis).sum();
                    self.monitor.on_lidar(
                        *t_ns,
                        lines.len() as u32,
                        report.associated as u32,
                        nis,
                        !report.predictions.is_empty(),
                    );
                    changed = true;
                }
                Output::Gnss { t_ns, .. } => {
                    self.monitor.on_gnss(*t_ns, true);
                    changed = true;
                }
                Output::GnssRejected { t_ns, .. } => {
                    self.monitor.on_gnss(*t_ns, false);
                    (changed, refused) = (true, true);
                }
                _ => {}
            }
        }
        if !changed {
            return;
        }
        let before = self.monitor.status();
        let sigma_h = self
            .engine
            .as_ref()
            .map_or(f64::INFINITY, |e| e.filter.sigma_horizontal());
        let now = self.monitor.evaluate(s.t_ns, sigma_h);
        if now != before {
            self.events.push(NavEvent::Status {
                t_ns: s.t_ns,
                status: now,
            });
        }
        let refusal = if refused { self.refusal() } else { None };
        if now != NavStatus::Lost {
            return;
        }
        let anchored = refusal.is_some_and(|r| {
            self.cfg.reanchor.enabled && self.monitor.gnss_disagrees() && self.reanchor(s, r)
        });
        if !anchored && self.cfg.reinit_on_lost {
            self.reinit(s);
        }
    }

    /// The newest fix, just refused: its offset from the estimate (of I, at the fix time) and
    /// the estimate's velocity error if the fix before it was refused too.
    fn refusal(&mut self) -> Option<Refusal> {
        let (e, fix) = (self.engine.as_ref()?, self.last_fix?);
        let x = e.filter.x;
        let finite = fix.p_g_ant.iter().all(|v| v.is_finite())
            && [fix.sigma_h, fix.sigma_v]
                .iter()
                .all(|s| s.is_finite() && *s > 0.0);
        // a malformed fix is refused by the filter too, but says nothing about the estimate
        if !finite || (x.t_ns - fix.t_ns).abs() > s_to_ns(0.5) {
            return None;
        }
        let p_fix = fix.p_g_ant - x.q_g_i * e.filter.cfg.gnss_lever_arm;
        let delta = p_fix - (x.p_g_i + x.v_g_i * crate::conventions::dt_s(x.t_ns, fix.t_ns));
        let dv = self.velocity_error(fix.t_ns, delta);
        Some(Refusal { fix, delta, dv })
    }

    /// Judge a refused fix by the LIDAR's fit there and at the estimate, and move the estimate
    /// to it when the LIDAR does not object (see [`super::reanchor`]).
    fn reanchor(&mut self, s: &ImuSample, r: Refusal) -> bool {
        let Some(e) = &self.engine else { return false };
        let x = e.filter.x;
        let Refusal { fix, delta, dv } = r;
        let newest = self.recent.iter().rev().find_map(|r| r.x).unwrap_or(x);
        // the newest scans only: a lost estimate's velocity can be metres per second off, and
        // a window placed by it would be misplaced by as much
        let (_, lines) = self.lines_moving(0.0).unwrap_or((x.t_ns, Vec::new()));
        let est = Pose2 {
            north_m: newest.p_g_i.x,
            east_m: newest.p_g_i.y,
            yaw_rad: yaw_pitch_roll(&newest.q_g_i).0,
        };
        let offset = [delta.x, delta.y];
        let half_gap = 0.5 * offset[0].hypot(offset[1]);
        let prior = SearchPrior {
            center: Vec3::new(est.north_m, est.east_m, x.p_g_i.z + delta.z)
                + 0.5 * Vec3::new(delta.x, delta.y, 0.0),
            radius_m: half_gap + self.cfg.search.range_m,
        };
        let scorer = Scorer::new(&lines, &self.map, &prior, &self.cfg.search);
        let v = judge(&scorer, &est, offset, fix.sigma_h, &self.cfg.reanchor);
        self.events.push(NavEvent::Reanchor {
            t_ns: s.t_ns,
            applied: v.take,
            offset_m: 2.0 * half_gap,
            score_estimate_m: v.score_estimate_m,
            score_fix_m: v.score_fix_m,
            velocity_mps: dv.map_or(0.0, |d| d.norm()),
        });
        if v.take {
            self.anchor_at_fix(delta, dv, &fix, s.t_ns);
        }
        v.take
    }

    /// The estimate's velocity error from two refused fixes in a row (0.5–2 s apart): the
    /// change of their offsets from the estimate, the INS's own accelerations cancelled.
    fn velocity_error(&mut self, t_ns: TimeNs, delta: Vec3) -> Option<Vec3> {
        let prev = self.last_refused.replace((t_ns, delta));
        let (t0, d0) = prev?;
        let dt = crate::conventions::dt_s(t0, t_ns);
        (0.5..=2.0).contains(&dt).then(|| (delta - d0) / dt)
    }

    /// Move the estimate by `delta` onto `fix` and its velocity by `dv`: position known to the
    /// fix's σ, velocity to at least `reanchor.sigma_vel_mps`, their correlations and the map-error states forgotten;
    /// attitude and biases keep what they knew. The recent scans' states move along, so a
    /// later search window does not straddle the jump.
    fn anchor_at_fix(&mut self, delta: Vec3, dv: Option<Vec3>, fix: &GnssFix, now: TimeNs) {
        let sv = self.cfg.reanchor.sigma_vel_mps;
        self.last_refused = None;
        let Some(e) = &mut self.engine else { return };
        let f = &mut e.filter;
        f.x.p_g_i += delta;
        f.x.v_g_i += dv.unwrap_or_default();
        let var_v: Vec<f64> = (0..3).map(|i| f.p[(idx::V + i, idx::V + i)]).collect();
        for i in idx::P..idx::P + 6 {
            for j in 0..15 {
                f.p[(i, j)] = 0.0;
                f.p[(j, i)] = 0.0;
            }
        }
        let var_p = [fix.sigma_h, fix.sigma_h, fix.sigma_v].map(|v| v * v);
        for i in 0..3 {
            f.p[(idx::P + i, idx::P + i)] = var_p[i];
            f.p[(idx::V + i, idx::V + i)] = var_v[i].max(sv * sv);
        }
        f.map_err.clear();
        for r in &mut self.recent {
            if let Some(x) = &mut r.x {
                x.p_g_i += delta;
            }
        }
        self.monitor.restart(now);
        self.events.push(NavEvent::Status {
            t_ns: now,
            status: NavStatus::Degraded,
        });
    }

    /// Re-initialize position and heading by a map search around the last GNSS fix (if recent)
    /// or the estimate; roll, pitch, biases and speed are kept.
    fn reinit(&mut self, s: &ImuSample) {
        let Some(e) = &self.engine else { return };
        let x = e.filter.x;
        let center = match self.last_fix {
            Some(f) if s.t_ns - f.t_ns < s_to_ns(2.0) => f.p_g_ant,
            _ => x.p_g_i,
        };
        let prior = SearchPrior {
            center,
            radius_m: self.cfg.reinit_radius_m,
        };
        let Some((t_lines, r)) = self.run_search(None, &prior, s.t_ns) else {
            return;
        };
        let applied = r.confident && r.pose.is_some();
        self.events.push(NavEvent::Reinit {
            t_ns: s.t_ns,
            applied,
            score_m: r.score_m,
            runner_up_m: r.runner_up_m,
        });
        if let (true, Some(pose)) = (applied, r.pose) {
            self.apply_pose(&pose, t_lines, s.t_ns);
        }
    }

    fn apply_pose(&mut self, pose: &super::map_search::Pose2, t_lines: TimeNs, now: TimeNs) {
        let cfg = self.cfg.clone();
        let Some(e) = &mut self.engine else { return };
        let f = &mut e.filter;
        let (yaw, _, _) = yaw_pitch_roll(&f.x.q_g_i);
        let rz = exp_so3(&Vec3::new(
            0.0,
            0.0,
            crate::conventions::wrap_angle(pose.yaw_rad - yaw),
        ));
        f.x.q_g_i = rz * f.x.q_g_i;
        f.x.v_g_i = rz * f.x.v_g_i;
        let dt = crate::conventions::dt_s(t_lines, now);
        f.x.p_g_i.x = pose.north_m + f.x.v_g_i.x * dt;
        f.x.p_g_i.y = pose.east_m + f.x.v_g_i.y * dt;
        // position, velocity and yaw start afresh; tilt and biases keep what they knew
        for i in (idx::P..idx::P + 6).chain([idx::TH + 2]) {
            for j in 0..15 {
                f.p[(i, j)] = 0.0;
                f.p[(j, i)] = 0.0;
            }
        }
        let (sp, sv) = (cfg.search_sigma_pos_m, cfg.search_sigma_vel_mps);
        for (i, v) in [sp, sp, cfg.reinit_radius_m.min(5.0), sv, sv, sv]
            .iter()
            .enumerate()
        {
            f.p[(i, i)] = v * v;
        }
        f.p[(idx::TH + 2, idx::TH + 2)] = cfg.search_sigma_yaw_deg.to_radians().powi(2);
        f.map_err.clear();
        self.monitor.restart(now);
        self.events.push(NavEvent::Status {
            t_ns: now,
            status: NavStatus::Degraded,
        });
    }

    /// What a kidnapped (teleported) vehicle looks like to the filter: the estimate jumps by
    /// `dp` and `dyaw` while the covariance still claims it is right.
    pub fn kidnap(&mut self, dp: Vec3, dyaw_rad: f64) {
        if let Some(e) = &mut self.engine {
            let rz = exp_so3(&Vec3::new(0.0, 0.0, dyaw_rad));
            e.filter.x.p_g_i += dp;
            e.filter.x.q_g_i = rz * e.filter.x.q_g_i;
            e.filter.x.v_g_i = rz * e.filter.x.v_g_i;
        }
    }

    pub fn flush(&mut self, out: &mut Vec<Output>) {
        if let Some(e) = &mut self.engine {
            e.flush(out);
        }
    }
}
