//! Per sensor, the newest scan number `n` such that the lines of scans `1..=n` have all been
//! received. Extractor workers finish in any order; a replay source paces itself on this
//! watermark, so fusion's result never depends on which worker was faster. A live stream
//! loses scans (sensor streams travel with congestion control `Drop`): a gap with more than
//! [`MAX_HELD`] scans received above it is given up, so the watermark goes on and the scans
//! held above a gap stay few (a 1-hour soak grew fusion by 2 MB holding every scan after the
//! first lost one).

use std::collections::BTreeSet;

/// How far above the watermark a scan number may be remembered (a sender that skips or fakes
/// numbers cannot grow the set without bound).
pub const MAX_AHEAD: u64 = 1 << 16;

/// How many scans may wait above a gap before it is given up as lost (25 s of a 10 Hz
/// LIDAR; a paced replay keeps a few scans in flight, far fewer).
pub const MAX_HELD: usize = 256;

#[derive(Debug, Clone, Default, PartialEq)]
pub struct ScanWatermark {
    contiguous: Vec<u64>,
    above: Vec<BTreeSet<u64>>,
    /// Scans given up as lost, per sensor.
    lost: Vec<u64>,
}

/// What a received scan number did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Received {
    /// The watermark moved up.
    Advanced,
    /// Remembered above a gap.
    AboveGap,
    /// At or below the watermark: a repeat.
    Repeat,
    /// More than [`MAX_AHEAD`] above the watermark: not remembered.
    TooFarAhead,
}

impl ScanWatermark {
    pub fn new(sensors: usize) -> ScanWatermark {
        ScanWatermark {
            contiguous: vec![0; sensors],
            above: vec![BTreeSet::new(); sensors],
            lost: vec![0; sensors],
        }
    }

    pub fn contiguous(&self, sensor: usize) -> u64 {
        self.contiguous[sensor]
    }

    /// Scans of `sensor` below the watermark that never arrived (gaps given up).
    pub fn lost(&self, sensor: usize) -> u64 {
        self.lost[sensor]
    }

    /// Scan `seq` (numbered from 1) of `sensor` has been received.
    pub fn receive(&mut self, sensor: usize, seq: u64) -> Received {
        let w = &mut self.contiguous[sensor];
        if seq <= *w {
            return Received::Repeat;
        }
        if seq - *w > MAX_AHEAD {
            return Received::TooFarAhead;
        }
        let above = &mut self.above[sensor];
        above.insert(seq);
        let before = *w;
        if above.len() > MAX_HELD {
            // the lowest gap's scans are not coming: move up to the lowest scan held
            let lowest = *above.first().expect("more than MAX_HELD held");
            self.lost[sensor] += lowest - *w - 1;
            *w = lowest - 1;
        }
        while above.remove(&(*w + 1)) {
            *w += 1;
        }
        if *w > before {
            Received::Advanced
        } else {
            Received::AboveGap
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn watermark_waits_for_the_gap_and_ignores_repeats() {
        let mut w = ScanWatermark::new(2);
        assert_eq!(w.receive(0, 2), Received::AboveGap);
        assert_eq!(w.receive(0, 3), Received::AboveGap);
        assert_eq!(w.contiguous(0), 0);
        assert_eq!(w.receive(0, 1), Received::Advanced);
        assert_eq!(w.contiguous(0), 3);
        assert_eq!(w.receive(0, 2), Received::Repeat);
        assert_eq!(w.contiguous(1), 0, "sensors are independent");
        assert_eq!(w.receive(1, MAX_AHEAD + 1), Received::TooFarAhead);
        assert_eq!(w.receive(1, MAX_AHEAD), Received::AboveGap);
    }

    /// Scan 2 lost: the watermark waits while fewer than MAX_HELD scans are held above it,
    /// then gives it up and goes on; what it holds stays bounded, and the loss is counted.
    #[test]
    fn a_lost_scan_is_given_up_after_max_held_scans() {
        let mut w = ScanWatermark::new(1);
        w.receive(0, 1);
        let last = 3 + MAX_HELD as u64;
        for seq in 3..last {
            assert_eq!(w.receive(0, seq), Received::AboveGap);
        }
        assert_eq!((w.contiguous(0), w.lost(0)), (1, 0));
        assert_eq!(w.receive(0, last), Received::Advanced);
        assert_eq!((w.contiguous(0), w.lost(0)), (last, 1));
        assert!(w.above[0].is_empty());
        for seq in last + 2..last + 10_000 {
            w.receive(0, seq);
            assert!(w.above[0].len() <= MAX_HELD);
        }
        assert_eq!(w.lost(0), 2);
        assert_eq!(
            w.receive(0, 2),
            Received::Repeat,
            "a given-up scan arriving after all"
        );
    }

    #[test]
    fn any_arrival_order_gives_the_same_watermark() {
        let orders: [&[u64]; 3] = [&[1, 2, 3, 4, 5], &[5, 4, 3, 2, 1], &[2, 5, 1, 4, 3]];
        for o in orders {
            let mut w = ScanWatermark::new(1);
            for &s in o {
                w.receive(0, s);
            }
            assert_eq!(w.contiguous(0), 5, "{o:?}");
        }
    }
}
