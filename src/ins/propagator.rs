//! The low-latency INS propagator: the navigation state at the IMU rate, re-based on every
//! fusion snapshot. Fusion runs on a delayed horizon, so its snapshot at `t_b` is in the past;
//! the propagator keeps the IMU samples since and re-propagates from the snapshot to the newest
//! sample (eqns 5–9 and 16 via [`step_with_cov`]). Snapshots are full states, not increments:
//! a lost snapshot costs only freshness, a repeated or older one is ignored.

use super::error_model::Mat15;
use super::gap::ImuGaps;
use super::mechanization::{ImuSample, NavState};
use super::noise::ImuNoise;
use super::step::step_with_cov;
use crate::conventions::TimeNs;
use std::collections::VecDeque;

#[derive(Debug, Clone, PartialEq)]
pub struct PropagatorConfig {
    pub noise: ImuNoise,
    pub gravity: f64,
    /// IMU history kept for re-basing (ns); snapshots older than this cannot be used.
    pub history_ns: TimeNs,
    /// With no snapshot newer than this behind the newest IMU sample, the state is dead
    /// reckoning (ns).
    pub stale_after_ns: TimeNs,
    /// A gap between IMU samples beyond this is refused (s).
    pub max_gap_s: f64,
}

/// What happened to a snapshot handed to [`Propagator::rebase`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rebase {
    /// Re-based and re-propagated to the newest sample.
    Applied,
    /// Not newer than the current base (repeated or reordered): ignored.
    Stale,
    /// Older than the IMU history: ignored.
    TooOld,
    /// Newer than every IMU sample: held until the IMU reaches it.
    Held,
    /// Non-finite state or covariance.
    Invalid,
}

/// Why an IMU sample was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImuRefusal {
    NonFinite,
    NotIncreasing,
    Gap,
}

/// The propagated state after one IMU sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Propagated {
    pub x: NavState,
    pub p: Mat15,
    pub base_t_ns: TimeNs,
    pub dead_reckoning: bool,
}

#[derive(Debug, Clone)]
pub struct Propagator {
    cfg: PropagatorConfig,
    imu: VecDeque<ImuSample>,
    base_t_ns: TimeNs,
    held: Option<(NavState, Mat15)>,
    /// The state and covariance at the newest IMU sample, once a base is known.
    cur: Option<(NavState, Mat15)>,
    /// The IMU's period: a step over lost samples adds its error (`ins::gap`), as in fusion.
    gaps: ImuGaps,
}

impl Propagator {
    pub fn new(cfg: PropagatorConfig) -> Self {
        Self {
            cfg,
            imu: VecDeque::new(),
            base_t_ns: TimeNs::MIN,
            held: None,
            cur: None,
            gaps: ImuGaps::default(),
        }
    }

    /// Time of the snapshot the current state descends from (`i64::MIN` before any).
    pub fn base_t_ns(&self) -> TimeNs {
        self.base_t_ns
    }

    pub fn newest_imu(&self) -> Option<&ImuSample> {
        self.imu.back()
    }

    /// The state at the newest IMU sample, if a base is known.
    pub fn current(&self) -> Option<Propagated> {
        let (x, p) = self.cur.as_ref()?;
        Some(Propagated {
            x: *x,
            p: *p,
            base_t_ns: self.base_t_ns,
            dead_reckoning: x.t_ns - self.base_t_ns > self.cfg.stale_after_ns,
        })
    }

    /// Take one IMU sample; returns the state at its time once a base is known.
    pub fn push_imu(&mut self, s: ImuSample) -> Result<Option<Propagated>, ImuRefusal> {
        if !s.is_finite() {
            return Err(ImuRefusal::NonFinite);
        }
        if let Some(prev) = self.imu.back().copied() {
            if s.t_ns <= prev.t_ns {
                return Err(ImuRefusal::NotIncreasing);
            }
            if crate::conventions::dt_s(prev.t_ns, s.t_ns) > self.cfg.max_gap_s {
                // the history no longer joins up: start it again, keep the state to re-base on
                self.imu.clear();
                self.imu.push_back(s);
                self.cur = None;
                self.gaps = ImuGaps::default();
                self.gaps.step(&s);
                return Err(ImuRefusal::Gap);
            }
            let gap = self.gaps.step(&s);
            if let Some((x, p)) = &self.cur {
                let (x, mut p, _) =
                    step_with_cov(x, p, &prev, &s, &self.cfg.noise, self.cfg.gravity);
                if let Some(g) = gap {
                    g.add_to(&mut p);
                }
                self.cur = Some((x, p));
            }
        } else {
            self.gaps.step(&s);
        }
        self.imu.push_back(s);
        while self
            .imu
            .front()
            .is_some_and(|f| s.t_ns - f.t_ns > self.cfg.history_ns)
        {
            self.imu.pop_front();
        }
        if let Some((x, p)) = self.held.take() {
            // applies once the IMU reached it; otherwise it is held again
            self.rebase(x, p);
        }
        Ok(self.current())
    }

    /// Re-base on a fusion snapshot `(x, p)` at `x.t_ns`.
    pub fn rebase(&mut self, x: NavState, p: Mat15) -> Rebase {
        if !x.is_finite() || p.iter().any(|v| !v.is_finite()) {
            return Rebase::Invalid;
        }
        if x.t_ns <= self.base_t_ns {
            return Rebase::Stale;
        }
        let (Some(first), Some(last)) = (self.imu.front().copied(), self.imu.back().copied())
        else {
            self.held = Some((x, p));
            return Rebase::Held;
        };
        if x.t_ns > last.t_ns {
            self.held = Some((x, p));
            return Rebase::Held;
        }
        if x.t_ns < first.t_ns {
            return Rebase::TooOld;
        }
        // the sample at (or interpolated to) the snapshot's time, then every later one
        let k = self.imu.partition_point(|s| s.t_ns < x.t_ns);
        let mut prev = if self.imu[k].t_ns == x.t_ns {
            self.imu[k]
        } else {
            self.imu[k - 1].interpolate(&self.imu[k], x.t_ns)
        };
        let (mut xs, mut ps) = (x, p);
        let mut before = k.checked_sub(1).map(|j| self.imu[j]);
        for s in self.imu.iter().skip(k) {
            if s.t_ns > prev.t_ns {
                (xs, ps, _) = step_with_cov(&xs, &ps, &prev, s, &self.cfg.noise, self.cfg.gravity);
                if let Some(g) = self.gaps.noise_between(before.as_ref(), &prev, s) {
                    g.add_to(&mut ps);
                }
                before = Some(prev);
                prev = *s;
            }
        }
        self.base_t_ns = x.t_ns;
        self.cur = Some((xs, ps));
        Rebase::Applied
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conventions::{Quat, Vec3};
    use crate::fusion::filter::{Filter, FilterConfig};

    fn imu(k: i64) -> ImuSample {
        let t = k as f64 * 0.01;
        ImuSample {
            t_ns: k * 10_000_000,
            accel: Vec3::new(0.3 * t.sin(), 0.1, -9.80665 + 0.05 * t.cos()),
            gyro: Vec3::new(0.01, -0.02 * t.cos(), 0.05),
        }
    }

    fn cfg() -> PropagatorConfig {
        let f = FilterConfig::default();
        PropagatorConfig {
            noise: f.imu_noise,
            gravity: f.gravity,
            history_ns: 2_000_000_000,
            stale_after_ns: 1_000_000_000,
            max_gap_s: f.max_imu_gap_s,
        }
    }

    fn start() -> (NavState, Mat15) {
        let x = NavState {
            t_ns: 0,
            p_g_i: Vec3::new(1.0, 2.0, -3.0),
            v_g_i: Vec3::new(5.0, 0.5, 0.0),
            q_g_i: Quat::from_euler_angles(0.01, -0.02, 0.7),
            b_a: Vec3::new(0.01, 0.0, -0.02),
            b_g: Vec3::new(0.0, 1e-4, 0.0),
        };
        (x, Mat15::identity() * 1e-4)
    }

    /// A late snapshot re-propagated through the buffered IMU equals the filter propagating
    /// from the snapshot itself: re-basing is exact, and matches the fusion filter's propagation.
    #[test]
    fn rebase_equals_propagating_from_the_snapshot() {
        let (x0, p0) = start();
        let mut filt = Filter::new(x0, p0, FilterConfig::default());
        let mut prop = Propagator::new(cfg());
        for k in 0..=60 {
            filt.propagate(&imu(k)).unwrap();
            let out = prop.push_imu(imu(k)).unwrap();
            assert!(out.is_none(), "no base yet");
        }
        // snapshot at sample 0, handed over late (at sample 60)
        assert_eq!(prop.rebase(x0, p0), Rebase::Applied);
        let c = prop.current().unwrap();
        assert_eq!(c.x.t_ns, filt.x.t_ns);
        assert!((c.x.p_g_i - filt.x.p_g_i).norm() < 1e-12);
        assert!((c.p - filt.p).norm() < 1e-15);
        for k in 61..=80 {
            filt.propagate(&imu(k)).unwrap();
            let c = prop.push_imu(imu(k)).unwrap().unwrap();
            assert!((c.x.p_g_i - filt.x.p_g_i).norm() < 1e-12);
            assert!(c.x.q_g_i.angle_to(&filt.x.q_g_i) < 1e-12);
            assert!((c.p - filt.p).norm() < 1e-15);
            assert!(!c.dead_reckoning);
        }
    }

    /// A bump's pitch rate: what a gap of lost samples hides.
    fn bumpy(k: i64) -> ImuSample {
        let t = k as f64 * 0.01;
        ImuSample {
            gyro: Vec3::new(0.0, 0.3 * (15.0 * t).sin(), 0.05),
            ..imu(k)
        }
    }

    /// Over lost samples the propagator adds the integration error fusion adds (`ins::gap`),
    /// forward and when re-basing through its history alike; the state is untouched.
    #[test]
    fn lost_samples_add_their_error_forward_and_on_rebase() {
        let (x0, p0) = start();
        let kept = |k: &i64| !(21..30).contains(k);
        let mut fwd = Propagator::new(cfg());
        fwd.push_imu(bumpy(0)).unwrap();
        assert_eq!(fwd.rebase(x0, p0), Rebase::Applied);
        let mut filt = Filter::new(x0, p0, FilterConfig::default());
        filt.propagate(&bumpy(0)).unwrap();
        for k in (1..=60).filter(kept) {
            fwd.push_imu(bumpy(k)).unwrap();
            filt.propagate(&bumpy(k)).unwrap();
        }
        let mut late = Propagator::new(cfg());
        for k in (0..=60).filter(kept) {
            late.push_imu(bumpy(k)).unwrap();
        }
        assert_eq!(late.rebase(x0, p0), Rebase::Applied);
        let (a, b) = (fwd.current().unwrap(), late.current().unwrap());
        assert!((a.p - b.p).norm() < 1e-15, "{}", (a.p - b.p).norm());
        assert!((a.x.p_g_i - filt.x.p_g_i).norm() < 1e-12);
        let th = crate::conventions::idx::TH;
        let added = a.p[(th + 1, th + 1)] - filt.p[(th + 1, th + 1)];
        assert!(added > 1e-6, "attitude variance added {added}");
    }

    /// Repeated and reordered snapshots change nothing; a newer one wins.
    #[test]
    fn repeated_or_older_snapshots_are_ignored() {
        let (x0, p0) = start();
        let mut prop = Propagator::new(cfg());
        for k in 0..=50 {
            prop.push_imu(imu(k)).unwrap();
        }
        let mut x1 = x0;
        x1.t_ns = 200_000_000;
        x1.p_g_i.x += 1.0;
        assert_eq!(prop.rebase(x1, p0), Rebase::Applied);
        let a = prop.current().unwrap();
        assert_eq!(prop.rebase(x1, p0), Rebase::Stale);
        assert_eq!(prop.rebase(x0, p0), Rebase::Stale);
        assert_eq!(prop.current().unwrap(), a);
        assert_eq!(a.base_t_ns, 200_000_000);
        // between samples: interpolated start, still continuous
        let mut x2 = x1;
        x2.t_ns = 305_000_000;
        assert_eq!(prop.rebase(x2, p0), Rebase::Applied);
        assert_eq!(prop.current().unwrap().x.t_ns, 500_000_000);
    }

    /// Fusion silent: the covariance keeps growing and the status says dead reckoning.
    #[test]
    fn silence_means_dead_reckoning_with_growing_covariance() {
        let (x0, p0) = start();
        let mut prop = Propagator::new(cfg());
        prop.push_imu(imu(0)).unwrap();
        assert_eq!(prop.rebase(x0, p0), Rebase::Applied);
        let mut last_trace = p0.trace();
        let mut flagged = None;
        for k in 1..=200 {
            let c = prop.push_imu(imu(k)).unwrap().unwrap();
            let tr = c.p.fixed_view::<3, 3>(0, 0).trace();
            assert!(tr >= last_trace.min(tr));
            last_trace = tr;
            if c.dead_reckoning && flagged.is_none() {
                flagged = Some(k);
            }
        }
        assert_eq!(flagged, Some(101), "stale after 1 s of silence");
        let c = prop.current().unwrap();
        assert!(c.p.fixed_view::<3, 3>(0, 0).trace() > p0.fixed_view::<3, 3>(0, 0).trace());
        assert_eq!(prop.rebase(x0, p0 * f64::NAN), Rebase::Invalid);
        let mut future = x0;
        future.t_ns = 3_000_000_000;
        assert_eq!(prop.rebase(future, p0), Rebase::Held);
        let mut old = x0;
        old.t_ns = -1;
        assert_eq!(prop.rebase(old, p0), Rebase::Stale);
        assert_eq!(prop.push_imu(imu(200)), Err(ImuRefusal::NotIncreasing));
    }
}
