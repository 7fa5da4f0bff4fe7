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

/// A pair of merge candidates `i < j` inside eqn 37's gate, and what one scan's merging has
/// learnt of it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GatedPair {
    pub i: usize,
    pub j: usize,
    /// [`mahalanobis2`] of `i`'s fit and `j`'s, in that order.
    pub d2: f64,
    /// Their merged fit was not a line (forgotten at the next merge, which renumbers).
    pub rejected: bool,
    /// The gap rule's verdict, once asked: it depends only on the two candidates.
    pub gap_ok: Option<bool>,
}

/// The pairs of one scan's merge candidates whose eqn 37 distance is not beyond the gate, in
/// candidate order (`(i, j)` ascending), kept across the rounds of merging. Each round looks for
/// the closest eligible pair; without this it computed every pair's distance again, though a
/// merge changes only the pairs with the merged line, and walked every pair, though most are far
/// beyond the gate. A pair is taken lower index first as a full search takes it (the wrapped φ
/// difference is not exactly odd); a merge removes one candidate and keeps the others' order.
/// A NaN distance is "not beyond" (`!(d2 >= gate)`), as in the full search.
#[derive(Debug, Default, Clone)]
pub struct MergePairs {
    gate: f64,
    pairs: Vec<GatedPair>,
}

impl MergePairs {
    /// The gated pairs of `cands` (the buffer only grows: no allocation per scan once warm).
    pub fn reset(&mut self, cands: &[Candidate], gate: f64) {
        self.gate = gate;
        self.pairs.clear();
        for i in 0..cands.len() {
            for j in i + 1..cands.len() {
                self.push_if_gated(cands, i, j);
            }
        }
    }

    fn push_if_gated(&mut self, cands: &[Candidate], i: usize, j: usize) {
        let d2 = mahalanobis2(&cands[i].fit, &cands[j].fit);
        if !(d2 >= self.gate) {
            self.pairs.push(GatedPair {
                i,
                j,
                d2,
                rejected: false,
                gap_ok: None,
            });
        }
    }

    pub fn pairs(&self) -> &[GatedPair] {
        &self.pairs
    }

    pub fn reject(&mut self, p: usize) {
        self.pairs[p].rejected = true;
    }

    pub fn set_gap_ok(&mut self, p: usize, ok: bool) {
        self.pairs[p].gap_ok = Some(ok);
    }

    /// After candidate `j` merged into `i` (`i < j`; `cands` no longer holds `j`): drop the
    /// pairs with either, renumber the candidates after `j` (one down, same order), forget the
    /// rejections, and gate `i`'s pairs anew.
    pub fn merged(&mut self, i: usize, j: usize, cands: &[Candidate]) {
        let involved = |k: usize| k == i || k == j;
        self.pairs.retain(|p| !involved(p.i) && !involved(p.j));
        let shift = |k: usize| if k > j { k - 1 } else { k };
        for p in &mut self.pairs {
            (p.i, p.j, p.rejected) = (shift(p.i), shift(p.j), false);
        }
        for k in (0..cands.len()).filter(|&k| k != i) {
            self.push_if_gated(cands, i.min(k), i.max(k));
        }
        self.pairs.sort_unstable_by_key(|p| (p.i, p.j));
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

    /// A candidate with a random line near `phi`, `rho` and a random P_χ.
    fn random_candidate(rng: &mut impl rand::Rng, phi: f64, rho: f64) -> Candidate {
        let (a, b, c) = (
            rng.random_range(1e-6..1e-3),
            rng.random_range(1e-5..1e-2),
            rng.random_range(-1e-6..1e-6),
        );
        let fit = LineFit {
            phi: phi + rng.random_range(-0.05..0.05),
            rho: rho + rng.random_range(-0.2..0.2),
            cov: nalgebra::Matrix2::new(a, c, c, b),
            n: 10,
            chi2: 8.0,
            rms_m: 0.01,
            iterations: 1,
            plain: Default::default(),
            info: Default::default(),
        };
        Candidate {
            fit,
            pieces: [(0, 0); MAX_PIECES],
            n_pieces: 1,
            beam_lo: 0,
            beam_hi: 1,
        }
    }

    /// Through any sequence of merges the kept pairs are those a full search finds inside the
    /// gate, in its order and with its distances bit for bit (lines on either side of φ = ±π,
    /// where the wrapped difference is not odd); the gap verdicts of untouched pairs are kept,
    /// and rejections are forgotten.
    #[test]
    fn kept_pairs_are_the_full_search_ones() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let (mut mp, gate) = (MergePairs::default(), 13.8);
        let (mut inside, mut outside) = (0, 0);
        for _ in 0..50 {
            let n = rng.random_range(2..30);
            let mut cands: Vec<Candidate> = (0..n)
                .map(|_| {
                    let phi = if rng.random_bool(0.5) { 3.13 } else { -3.13 };
                    random_candidate(&mut rng, phi, 5.0)
                })
                .collect();
            // a candidate's identity across renumbering, and the verdicts given by pair of ids
            let (mut id, mut next_id): (Vec<usize>, usize) = ((0..n).collect(), n);
            let mut verdicts = std::collections::HashMap::new();
            mp.reset(&cands, gate);
            loop {
                let mut want = Vec::new();
                for i in 0..cands.len() {
                    for j in i + 1..cands.len() {
                        let d2 = mahalanobis2(&cands[i].fit, &cands[j].fit);
                        if !(d2 >= gate) {
                            want.push((i, j, d2.to_bits(), verdicts.get(&(id[i], id[j])).copied()));
                        }
                    }
                }
                let got: Vec<_> = mp
                    .pairs()
                    .iter()
                    .map(|p| (p.i, p.j, p.d2.to_bits(), p.gap_ok))
                    .collect();
                assert_eq!(got, want);
                assert!(mp.pairs().iter().all(|p| !p.rejected));
                (inside, outside) = (
                    inside + want.len(),
                    outside + cands.len() * (cands.len() - 1) / 2 - want.len(),
                );
                if cands.len() < 2 {
                    break;
                }
                for p in 0..mp.pairs().len() {
                    if rng.random_bool(0.3) {
                        let ok = rng.random_bool(0.5);
                        let (i, j) = (mp.pairs()[p].i, mp.pairs()[p].j);
                        mp.set_gap_ok(p, ok);
                        verdicts.insert((id[i], id[j]), ok);
                        mp.reject(p);
                    }
                }
                let j = rng.random_range(1..cands.len());
                let i = rng.random_range(0..j);
                cands[i] = random_candidate(&mut rng, cands[i].fit.phi, 5.0);
                cands.remove(j);
                (id[i], next_id) = (next_id, next_id + 1);
                id.remove(j);
                mp.merged(i, j, &cands);
            }
        }
        assert!(
            inside > 1000 && outside > 1000,
            "{inside} inside, {outside} outside the gate"
        );
    }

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
