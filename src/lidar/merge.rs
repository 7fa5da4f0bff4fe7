//! Line merging (eqn 37): pieces of one wall broken by occluders are joined when their
//! Mahalanobis distance on `P_χi + P_χj` passes a χ² test and the gap between them is either
//! short or explained by an occluder in front of the line.

use super::fit::LineFit;
use super::scan::{Points, Scan, TrigTable};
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

/// The line `(φ, ρ)` whose gaps [`gap_view_between`] classifies, and the margin (m) of "on it".
#[derive(Debug, Clone, Copy)]
pub struct GapLine {
    sp: f64,
    cp: f64,
    rho: f64,
    margin: f64,
}

impl GapLine {
    pub fn new(phi: f64, rho: f64, margin: f64) -> Self {
        let (sp, cp) = phi.sin_cos();
        Self {
            sp,
            cp,
            rho,
            margin,
        }
    }

    /// `cos(θ − φ)` of a beam at `θ` ([`gap_view`]'s operations).
    #[inline(always)]
    fn cos_to(&self, cos_theta: f64, sin_theta: f64) -> f64 {
        self.cp * cos_theta + self.sp * sin_theta
    }

    /// [`gap_view`]'s verdict on a return at range `r` on a beam `c = cos(θ − φ)`.
    #[inline(always)]
    fn classify_return(&self, g: &mut GapView, c: f64, r: f64) {
        if c < 0.05 {
            g.behind += 1;
            return;
        }
        let r_line = self.rho / c;
        if r < r_line - self.margin {
            g.in_front += 1;
        } else if r <= r_line + self.margin {
            g.on_line += 1;
        } else {
            g.behind += 1;
        }
    }

    /// The returns of points `s..e` into `g`, one at a time.
    fn count_returns(&self, g: &mut GapView, pts: &Points, s: usize, e: usize) {
        let (cos, sin, r) = (&pts.cos[s..e], &pts.sin[s..e], &pts.r[s..e]);
        for ((&c, &s), &r) in cos.iter().zip(sin).zip(r) {
            self.classify_return(g, self.cos_to(c, s), r);
        }
    }

    /// [`Self::count_returns`], four points at a time where the CPU has AVX.
    fn count_valid(&self, g: &mut GapView, pts: &Points, s: usize, e: usize) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: the CPU has AVX, just detected
            return unsafe { self.count_returns_avx(g, pts, s, e) };
        }
        self.count_returns(g, pts, s, e)
    }

    /// [`Self::count_returns`] four points at a time on AVX: the same operations per lane (no
    /// FMA), the three outcomes counted from the lanes' comparison masks.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx")]
    fn count_returns_avx<'p>(&self, g: &mut GapView, pts: &'p Points, s: usize, e: usize) {
        use super::quad::F4;
        let whole = s + (e - s) / 4 * 4;
        let (cp, sp, rho) = (F4::splat(self.cp), F4::splat(self.sp), F4::splat(self.rho));
        let (margin, away) = (F4::splat(self.margin), F4::splat(0.05));
        for q in (s..whole).step_by(4) {
            let at = |v: &'p [f64]| F4::load(v[q..q + 4].try_into().expect("four lanes"));
            let c = cp.mul(at(&pts.cos)).add(sp.mul(at(&pts.sin)));
            let r_line = rho.div(c);
            let r = at(&pts.r);
            let seen = !c.lt_mask(away) & 0b1111;
            let in_front = r.lt_mask(r_line.sub(margin)) & seen;
            let on_line = r.le_mask(r_line.add(margin)) & seen & !in_front;
            let (in_front, on_line) = (lanes_set(in_front), lanes_set(on_line));
            g.in_front += in_front;
            g.on_line += on_line;
            g.behind += 4 - in_front - on_line;
        }
        self.count_returns(g, pts, whole, e);
    }
}

/// How many of the four lanes a comparison mask has set (a table: `count_ones` is a dozen
/// instructions on a CPU without POPCNT, and the AVX code does not assume it).
#[inline(always)]
fn lanes_set(mask: u32) -> u32 {
    const SET: [u32; 16] = [0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4];
    SET[(mask & 0b1111) as usize]
}

/// [`gap_view`] of the beams strictly between the valid points `i < j` of `pts` (a scan's points
/// by [`super::scan::to_points`], whose `trig` it took): the same counts. The valid returns there
/// are points `i + 1..j` (the points are every valid return, in beam order, with their cos, sin
/// and range as `gap_view` computes them), so they need no validity test, and they are
/// contiguous columns: four at a time on AVX. The beams without a point are found by their
/// indices alone.
pub fn gap_view_between(
    pts: &Points,
    trig: &TrigTable,
    (i, j): (usize, usize),
    line: &GapLine,
) -> GapView {
    let mut g = GapView::default();
    line.count_valid(&mut g, pts, i + 1, j);
    g.beams = pts.beam[j] - pts.beam[i] - 1;
    let (cos, sin) = (trig.cos(), trig.sin());
    for_missing_beams(&pts.beam, i, j, &mut |k| {
        if line.cos_to(cos[k], sin[k]) < 0.05 {
            g.behind += 1;
        } else {
            g.no_return += 1;
        }
    });
    g
}

/// Call `f` with every beam strictly between `beam[a]` and `beam[b]` (`a < b`) that is in no
/// entry of `beam` (increasing): a span of entries misses no beam when its ends are as far apart
/// as its length, so bisection finds the few missing beams without a test per entry.
fn for_missing_beams(beam: &[u32], a: usize, b: usize, f: &mut impl FnMut(usize)) {
    if beam[b] - beam[a] == (b - a) as u32 {
        return;
    }
    if b - a == 1 {
        (beam[a] as usize + 1..beam[b] as usize).for_each(f);
        return;
    }
    let m = a + (b - a) / 2;
    for_missing_beams(beam, a, m, f);
    for_missing_beams(beam, m, b, f);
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

    /// A 270° scan of 1081 beams: a wall, occluders in front, returns behind it, and invalid
    /// returns of every kind in runs; its points and their trig table.
    fn gappy_scan(rng: &mut impl rand::Rng) -> (Scan, Points, TrigTable) {
        let invalid = [f32::NAN, f32::INFINITY, 0.0, -1.0, 0.05, 40.0, 55.0];
        let (mut bad_run, mut ranges) = (0, Vec::with_capacity(1081));
        for k in 0..1081 {
            if bad_run == 0 && rng.random_bool(0.03) {
                bad_run = rng.random_range(1..12);
            }
            let theta = -2.356 + k as f64 * 0.25f64.to_radians();
            let wall = 8.0 / (theta - 0.3).cos().max(0.2);
            let r = match rng.random_range(0..10) {
                0 => wall * rng.random_range(0.3..0.9),
                1 => wall + rng.random_range(0.2..3.0),
                _ => wall + rng.random_range(-0.15..0.15),
            };
            ranges.push(if bad_run > 0 {
                bad_run -= 1;
                invalid[rng.random_range(0..invalid.len())]
            } else {
                r.min(39.0) as f32
            });
        }
        let scan = Scan {
            t_ns: 0,
            sensor: "test".into(),
            angle_min: -2.356,
            angle_increment: 0.25f64.to_radians(),
            range_min: 0.1,
            range_max: 40.0,
            ranges,
            intensities: None,
            time_increment_ns: 0,
            scan_time_ns: 0,
        };
        let (mut trig, mut pts) = (TrigTable::default(), Points::default());
        let noise = crate::lidar::fit::BeamNoise::uniform(0.02, 2e-4);
        crate::lidar::scan::to_points(&scan, &mut trig, &noise, &mut pts);
        (scan, pts, trig)
    }

    /// The gap view from the points is the beam-by-beam one, count for count: gaps of every
    /// length, with missing beams or none, lines seen face on and from behind; and the four-lane
    /// count of the returns is the one-by-one count.
    #[test]
    fn gap_view_between_points_is_the_beam_by_beam_one() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(21);
        let (mut with_missing, mut every_kind) = (0, GapView::default());
        for _ in 0..20 {
            let (scan, pts, trig) = gappy_scan(&mut rng);
            for _ in 0..200 {
                let i = rng.random_range(0..pts.len() - 1);
                let j = (i + rng.random_range(1..300)).min(pts.len() - 1);
                let (phi, rho) = (
                    0.3 + rng.random_range(-0.2..0.2),
                    rng.random_range(6.0..10.0),
                );
                let margin = rng.random_range(0.05..0.2);
                let (lo, hi) = (pts.beam[i], pts.beam[j]);
                let want = gap_view(&scan, trig.cos(), trig.sin(), lo, hi, phi, rho, margin);
                let line = GapLine::new(phi, rho, margin);
                assert_eq!(
                    gap_view_between(&pts, &trig, (i, j), &line),
                    want,
                    "{i}..{j}"
                );
                let mut one_by_one = GapView::default();
                line.count_returns(&mut one_by_one, &pts, i + 1, j);
                let mut valid = GapView::default();
                line.count_valid(&mut valid, &pts, i + 1, j);
                assert_eq!(valid, one_by_one, "{i}..{j}");
                with_missing += (want.beams as usize > j - i - 1) as u32;
                for (e, w) in [
                    (&mut every_kind.in_front, want.in_front),
                    (&mut every_kind.on_line, want.on_line),
                    (&mut every_kind.behind, want.behind),
                    (&mut every_kind.no_return, want.no_return),
                ] {
                    *e += (w > 0) as u32;
                }
            }
        }
        assert!(
            with_missing > 1000,
            "{with_missing} gaps with missing beams"
        );
        let GapView {
            in_front,
            on_line,
            behind,
            no_return,
            ..
        } = every_kind;
        assert!(
            [in_front, on_line, behind, no_return]
                .iter()
                .all(|&n| n > 500),
            "{every_kind:?}"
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
