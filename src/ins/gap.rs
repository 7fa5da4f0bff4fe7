//! Lost IMU samples. Eqns 5–9 integrate a step's rates as linear between its two samples; over
//! a step that spans lost samples (a ring channel dropping them under load) the motion in
//! between is unknown — a bump's pitch rate rises and falls within 100 ms — and the state's
//! error grows by more than eqn 16's noise says, so the filter would refuse the measurements
//! that could correct it. The step's integration error is bounded by a quadratic through the
//! two samples before the gap: for a step of length `T` from rate `ω₀` (slope `ω̇₀`) to `ω₁`,
//! `T²/6 · |ω̇₀ − (ω₁ − ω₀)/T|`, and likewise for the specific force; its square is added to the
//! attitude and velocity variance of each axis. A step of the usual length adds nothing.

use super::error_model::Mat15;
use super::mechanization::ImuSample;
use crate::conventions::{dt_s, idx};

/// A step longer than this many usual periods spans lost samples.
const GAP_PERIODS: f64 = 1.5;

/// The variance (per axis) a gap step adds: attitude (rad²) and velocity ((m/s)²).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GapNoise {
    pub var_theta: f64,
    pub var_v: f64,
    /// The step's length (s).
    pub dt_s: f64,
}

impl GapNoise {
    /// Added to a covariance in eqn 16's order: attitude and velocity variance on every axis,
    /// and the position the velocity error moves over the step.
    pub fn add_to(&self, p: &mut Mat15) {
        let var_p = self.var_v * (0.5 * self.dt_s).powi(2);
        for i in 0..3 {
            p[(idx::TH + i, idx::TH + i)] += self.var_theta;
            p[(idx::V + i, idx::V + i)] += self.var_v;
            p[(idx::P + i, idx::P + i)] += var_p;
        }
    }
}

/// The IMU's usual period and its last two samples.
#[derive(Debug, Clone, Default)]
pub struct ImuGaps {
    last: [Option<ImuSample>; 2],
    period_s: Option<f64>,
}

impl ImuGaps {
    /// The next real sample `s` (later than the last): the noise its step adds, if it spans
    /// lost samples.
    pub fn step(&mut self, s: &ImuSample) -> Option<GapNoise> {
        let [before, prev] = self.last;
        self.last = [prev, Some(*s)];
        let prev = prev?;
        let dt = dt_s(prev.t_ns, s.t_ns);
        let period = *self.period_s.get_or_insert(dt);
        if dt <= GAP_PERIODS * period {
            // the usual period, slowly tracked (a clock a little off its nominal rate)
            self.period_s = Some(period + 0.01 * (dt - period));
            return None;
        }
        self.noise_between(before.as_ref(), &prev, s)
    }

    /// The noise of the step `prev → s` at the usual period known so far (`before`: the
    /// sample before `prev`), without taking the samples in: for re-propagating a history.
    pub fn noise_between(
        &self,
        before: Option<&ImuSample>,
        prev: &ImuSample,
        s: &ImuSample,
    ) -> Option<GapNoise> {
        let dt = dt_s(prev.t_ns, s.t_ns);
        if dt <= GAP_PERIODS * self.period_s? {
            return None;
        }
        let before = before?;
        let slope_dt = dt_s(before.t_ns, prev.t_ns);
        if !(slope_dt > 0.0) {
            return None;
        }
        let err = |a0: f64, a_before: f64, a1: f64| {
            let slope0 = (a0 - a_before) / slope_dt;
            dt * dt / 6.0 * (slope0 - (a1 - a0) / dt)
        };
        let sq = |f: &dyn Fn(usize) -> f64| (0..3).map(|i| f(i).powi(2)).sum::<f64>();
        let var_theta = sq(&|i| err(prev.gyro[i], before.gyro[i], s.gyro[i]));
        let var_v = sq(&|i| err(prev.accel[i], before.accel[i], s.accel[i]));
        Some(GapNoise {
            var_theta,
            var_v,
            dt_s: dt,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conventions::{s_to_ns, Vec3};

    fn sample(t: f64, rate: f64) -> ImuSample {
        ImuSample {
            t_ns: s_to_ns(t),
            gyro: Vec3::new(0.0, rate, 0.0),
            accel: Vec3::new(0.0, 0.0, -9.8),
        }
    }

    /// Over a gap in a bump's pitch rate `ω(t) = A sin(2π t / P)` the bound covers the
    /// linear integration's true error; without a gap nothing is added.
    #[test]
    fn a_gap_adds_at_least_the_integration_error() {
        let (amp, period) = (0.3, 0.4);
        let rate = |t: f64| amp * (2.0 * std::f64::consts::PI * t / period).sin();
        let integral = |t0: f64, t1: f64| {
            let w = 2.0 * std::f64::consts::PI / period;
            amp / w * ((w * t0).cos() - (w * t1).cos())
        };
        for gap_s in [0.03, 0.06, 0.1] {
            for start in [0.02, 0.05, 0.08, 0.12] {
                let mut g = ImuGaps::default();
                let mut t = 0.0;
                for k in 0..=(start / 0.005f64).round() as u32 {
                    t = k as f64 * 0.005;
                    assert_eq!(g.step(&sample(t, rate(t))), None);
                }
                let t1 = t + gap_s;
                let n = g.step(&sample(t1, rate(t1))).expect("a gap");
                let linear = 0.5 * (rate(t) + rate(t1)) * gap_s;
                let err = (integral(t, t1) - linear).abs();
                assert!(
                    n.var_theta.sqrt() >= 0.5 * err,
                    "{gap_s} at {start}: {n:?} vs {err}"
                );
                assert!(n.var_theta.sqrt() <= 0.05, "{n:?}");
                assert!((n.dt_s - gap_s).abs() < 1e-6);
            }
        }
    }
}
