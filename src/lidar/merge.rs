//! Line merging (eqn 37): pieces of one wall broken by occluders are joined when their
//! Mahalanobis distance on `P_χi + P_χj` passes a χ² test and the gap between them is either
//! short or explained by an occluder in front of the line.

use super::fit::LineFit;
use super::scan::Scan;
use crate::conventions::wrap_angle;

/// Up to this many index ranges make one line (pieces of a wall between occluders).
pub const MAX_PIECES: usize = 12;

/// A fitted line and the index ranges (into the scan's valid points) it was fitted on.
#[derive(Debug, Clone, Copy)]
pub struct Candidate {
    pub fit: LineFit,
    pub pieces: [(u32, u32); MAX_PIECES],
    pub n_pieces: usize,
    /// First and last beam index covered.
    pub beam_lo: u32,
    pub beam_hi: u32,
}

impl Candidate {
    pub fn ranges(&self) -> &[(u32, u32)] {
        &self.pieces[..self.n_pieces]
    }
}

/// Squared Mahalanobis distance of eqn 37 (φ difference wrapped).
pub fn mahalanobis2(a: &LineFit, b: &LineFit) -> f64 {
    let d = nalgebra::Vector2::new(wrap_angle(a.phi - b.phi), a.rho - b.rho);
    let s = a.cov + b.cov;
    match s.try_inverse() {
        Some(si) => (d.transpose() * si * d)[0],
        None => f64::INFINITY,
    }
}

/// What the beams between two pieces saw, relative to the line `(phi, rho)`.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct GapView {
    pub beams: u32,
    /// Returns in front of the line: an occluder.
    pub in_front: u32,
    /// Returns on the line that belong to no piece.
    pub on_line: u32,
    /// Returns behind the line, or beams where the line is not in view: the wall is absent there.
    pub behind: u32,
    pub no_return: u32,
}

/// Classify the beams strictly between `lo` and `hi` against the line.
#[allow(clippy::too_many_arguments)] // a hot inner call: plain arguments, no packing
pub fn gap_view(
    scan: &Scan,
    cos: &[f64],
    sin: &[f64],
    lo: u32,
    hi: u32,
    phi: f64,
    rho: f64,
    margin: f64,
) -> GapView {
    let mut g = GapView::default();
    let (sp, cp) = phi.sin_cos();
    for k in lo as usize + 1..hi as usize {
        g.beams += 1;
        let c = cp * cos[k] + sp * sin[k]; // cos(θ − φ)
        if c < 0.05 {
            g.behind += 1;
            continue;
        }
        let r_line = rho / c;
        let r = scan.ranges[k];
        if !(r.is_finite()
            && r > 0.0
            && (r as f64) >= scan.range_min
            && (r as f64) < scan.range_max)
        {
            g.no_return += 1;
            continue;
        }
        let r = r as f64;
        if r < r_line - margin {
            g.in_front += 1;
        } else if r <= r_line + margin {
            g.on_line += 1;
        } else {
            g.behind += 1;
        }
    }
    g
}

/// Along-line gap (m) between two lines' extents, measured on `a`'s direction.
pub fn along_gap(a_ends: [[f64; 2]; 2], b_ends: [[f64; 2]; 2], phi: f64) -> f64 {
    let (sp, cp) = phi.sin_cos();
    let t = |p: [f64; 2]| -sp * p[0] + cp * p[1];
    let (a0, a1) = (
        t(a_ends[0]).min(t(a_ends[1])),
        t(a_ends[0]).max(t(a_ends[1])),
    );
    let (b0, b1) = (
        t(b_ends[0]).min(t(b_ends[1])),
        t(b_ends[0]).max(t(b_ends[1])),
    );
    (a0.max(b0) - a1.min(b1)).max(0.0)
}

/// The gap rule: short gaps between lines always merge; a short gap next to a fragment (a piece
/// too small to be a line alone) merges when nothing is seen behind the line there and few beams
/// have no return (the wall may be occluded, not absent); longer gaps only where an occluder
/// explains them (the same, and something in front).
pub fn gap_allows_merge(gap_m: f64, view: &GapView, max_gap_m: f64, fragment: bool) -> bool {
    if gap_m <= max_gap_m && !fragment {
        return true;
    }
    let wall_not_absent = view.behind == 0 && view.no_return * 4 <= view.beams;
    wall_not_absent && (gap_m <= max_gap_m || view.in_front > 0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn view(in_front: u32, behind: u32, no_return: u32) -> GapView {
        GapView {
            beams: 8,
            in_front,
            on_line: 8 - in_front - behind - no_return,
            behind,
            no_return,
        }
    }

    /// A short gap between lines merges whatever its beams saw (a doorway); next to a fragment
    /// it merges only where the wall is not seen to be absent (two tree trunks' arcs do not
    /// join across the gap between them); a long gap needs an occluder as well.
    #[test]
    fn a_fragment_merges_across_a_gap_only_where_the_wall_is_not_absent() {
        let max = 1.5;
        assert!(gap_allows_merge(1.0, &view(0, 5, 0), max, false));
        assert!(!gap_allows_merge(1.0, &view(0, 5, 0), max, true));
        assert!(!gap_allows_merge(1.0, &view(0, 0, 4), max, true));
        assert!(gap_allows_merge(1.0, &view(0, 0, 1), max, true));
        assert!(!gap_allows_merge(3.0, &view(0, 0, 0), max, false));
        assert!(gap_allows_merge(3.0, &view(2, 0, 0), max, true));
    }
}
