//! Messages that never arrived, counted by the receiver. The live sensor streams travel with
//! `CongestionControl::Drop` (a blocked sensor publisher would stall every stream its router
//! forwards: tests/deploy.rs, the A ↔ B partition), so a loaded computer or link loses some,
//! and only the receiver can tell. A stream qualifies when its values advance by a fixed step:
//! the stamps of a fixed-rate stream (IMU, wheel speed: they never pause), or the numbers a
//! scan shard receives (`seq` consecutive per sensor, every `shards`-th to one shard). A step
//! of k steps means k − 1 messages missing; the step is the smallest seen so far (a stream
//! whose first steps all lost a message is counted from its first normal step on).
//!
//! A message lost at the very end of a stream leaves no gap behind it and is not counted. GNSS
//! does not qualify: it pauses when the receiver has no fix, so its gaps are outages.

/// Gaps of one stream of evenly stepped values.
#[derive(Debug, Clone, Default)]
pub struct StepGaps {
    step: Option<i64>,
    last: Option<i64>,
}

impl StepGaps {
    /// The messages missing between the latest value so far and `value` (0 for one out of
    /// order or repeated, which does not move the stream on).
    pub fn observe(&mut self, value: i64) -> u64 {
        let Some(last) = self.last else {
            self.last = Some(value);
            return 0;
        };
        let advance = value.saturating_sub(last);
        if advance <= 0 {
            return 0;
        }
        self.last = Some(value);
        let step = *self.step.get_or_insert(advance);
        if advance < step {
            self.step = Some(advance);
            return 0;
        }
        // an advance of k steps (to within half a step either way) skipped k − 1 messages
        let k = advance.saturating_add(step / 2) / step;
        (k - 1) as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 200 Hz stamps with samples 3, 7 and 8 dropped: 3 missing, whatever the stamps' jitter;
    /// a repeated or late sample counts nothing and does not move the stream back.
    #[test]
    fn a_fixed_rate_stream_counts_the_samples_it_skipped() {
        let period = 5_000_000;
        let mut g = StepGaps::default();
        let mut missing = 0;
        for k in (0..20i64).filter(|k| ![3, 7, 8].contains(k)) {
            let jitter = [0, 400_000, -300_000][k as usize % 3];
            missing += g.observe(k * period + jitter);
        }
        assert_eq!(missing, 3);
        assert_eq!(g.observe(10 * period), 0, "late");
        assert_eq!(g.observe(19 * period), 0, "repeated");
        assert_eq!(g.observe(22 * period), 2);
    }

    /// A stream whose first step already lost a message learns the step at its first normal
    /// one; the loss before is not counted (the module doc says so).
    #[test]
    fn the_step_is_the_smallest_seen() {
        let mut g = StepGaps::default();
        assert_eq!(g.observe(0) + g.observe(20) + g.observe(30), 0);
        assert_eq!(g.observe(60), 2);
    }

    /// Shard 1 of 3 receives seq 1, 4, 7, …: 10 after 4 is one missing (7), 13 none.
    #[test]
    fn a_shard_counts_the_numbers_it_should_have_had() {
        let mut g = StepGaps::default();
        assert_eq!(g.observe(1) + g.observe(4), 0);
        assert_eq!(g.observe(10), 1);
        assert_eq!(g.observe(13), 0);
        assert_eq!(g.observe(13) + g.observe(2), 0);
        assert_eq!(g.observe(i64::MIN), 0, "no overflow");
        assert_eq!(g.observe(i64::MAX), (i64::MAX - 13) as u64 / 3 - 1);
    }
}
