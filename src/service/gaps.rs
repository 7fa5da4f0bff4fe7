//! Messages that never arrived, counted by the receiver. The live sensor streams travel with
//! `CongestionControl::Drop` (a blocked sensor publisher would stall every stream its router
//! forwards: tests/deploy.rs, the A ↔ B partition), so a loaded computer or link loses some,
//! and only the receiver can tell. A stream qualifies when its values advance by a fixed step:
//! the stamps of a fixed-rate stream (IMU, wheel speed: they never pause), the numbers a scan
//! shard receives (`seq` consecutive per sensor, every `shards`-th to one shard), or GNSS
//! fixes' `seq` (consecutive over the fixes published, step 1: its stamps pause in an outage
//! without a fix, its numbers do not). A step of k steps means k − 1 messages missing; an
//! unknown step is the smallest seen so far (a stream whose first steps all lost a message is
//! counted from its first normal step on).
//!
//! A message lost at the very end of a stream leaves no gap behind it and is not counted, nor
//! are those lost before the first one received (a restarted receiver starts anywhere). A
//! value more than `RESTART_STEPS` steps behind the latest is a restarted publisher (numbers
//! from 1 again, a clock set back), not a late message: the stream is counted on from it.

/// Steps behind the latest beyond which a value starts the stream again (a late message is
/// a few steps behind: the windows that reorder them hold well under a second).
pub const RESTART_STEPS: i64 = 1000;

/// Gaps of one stream of evenly stepped values.
#[derive(Debug, Clone, Default)]
pub struct StepGaps {
    step: Option<i64>,
    last: Option<i64>,
}

impl StepGaps {
    /// A stream whose values advance by `step` (a consecutive `seq`: 1), counted from its
    /// second message on rather than from its first normal step.
    pub fn of_step(step: i64) -> Self {
        StepGaps {
            step: Some(step.max(1)),
            last: None,
        }
    }

    /// [`Self::observe`] for a sequence number (u64 on the wire; beyond `i64::MAX` held there).
    pub fn observe_seq(&mut self, seq: u64) -> u64 {
        self.observe(i64::try_from(seq).unwrap_or(i64::MAX))
    }

    /// The messages missing between the latest value so far and `value` (0 for one out of
    /// order or repeated, which does not move the stream on).
    pub fn observe(&mut self, value: i64) -> u64 {
        let Some(last) = self.last else {
            self.last = Some(value);
            return 0;
        };
        let advance = value.saturating_sub(last);
        if advance <= 0 {
            let restarted = self
                .step
                .is_some_and(|step| advance < -RESTART_STEPS.saturating_mul(step));
            if restarted {
                self.last = Some(value);
            }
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
    /// A publisher restarted (numbers from 1 again after 5000) is counted on from its new
    /// numbers; a message a few steps late is not a restart.
    #[test]
    fn a_restarted_publisher_is_counted_on() {
        let mut g = StepGaps::of_step(1);
        let mut missing = 0;
        for seq in (1..=5000u64).filter(|k| *k != 4000) {
            missing += g.observe_seq(seq);
        }
        assert_eq!(missing, 1);
        assert_eq!(g.observe_seq(4000), 0, "late");
        assert_eq!(g.observe_seq(4990), 0, "late");
        for seq in (1..=100u64).filter(|k| ![10, 11].contains(k)) {
            missing += g.observe_seq(seq);
        }
        assert_eq!(missing, 3);
    }

    #[test]
    fn the_step_is_the_smallest_seen() {
        let mut g = StepGaps::default();
        assert_eq!(g.observe(0) + g.observe(20) + g.observe(30), 0);
        assert_eq!(g.observe(60), 2);
    }

    /// GNSS fixes 1–10 with 4, 5 and 9 lost: 3 missing, counted from the first gap on (the
    /// step is known); a repeated or late fix counts nothing, and an outage (stamps pausing,
    /// numbers going on) counts nothing either: only the numbers are looked at.
    #[test]
    fn consecutive_numbers_count_the_ones_skipped() {
        let mut g = StepGaps::of_step(1);
        let missing: u64 = [1u64, 2, 3, 6, 7, 8, 10]
            .iter()
            .map(|&s| g.observe_seq(s))
            .sum();
        assert_eq!(missing, 3);
        assert_eq!(g.observe_seq(10) + g.observe_seq(9), 0, "repeated, late");
        assert_eq!(g.observe_seq(11), 0, "after the outage");
        let mut first = StepGaps::of_step(1);
        assert_eq!(first.observe_seq(5) + first.observe_seq(7), 1, "first step");
        assert_eq!(first.observe_seq(u64::MAX), (i64::MAX - 8) as u64);
    }

    /// Shard 1 of 3 receives seq 1, 4, 7, …: 10 after 4 is one missing (7), 13 none.
    #[test]
    fn a_shard_counts_the_numbers_it_should_have_had() {
        let mut g = StepGaps::default();
        assert_eq!(g.observe(1) + g.observe(4), 0);
        assert_eq!(g.observe(10), 1);
        assert_eq!(g.observe(13), 0);
        assert_eq!(g.observe(13) + g.observe(2), 0);
        // far behind: a restart, counted on from there; no overflow either way
        assert_eq!(g.observe(i64::MIN), 0, "no overflow");
        assert_eq!(g.observe(i64::MAX), (i64::MAX / 3 - 1) as u64);
    }
}
