//! The scan-to-lines pipeline of Sec. V-B, owning every buffer it needs.

use super::fit::RangeSigma;
use super::fit::{combine, fit_line, BeamNoise, FitConfig, FitError, LineFit, Sums};
use super::gate::Chi2Gate;
use super::merge::{
    along_gap, gap_allows_merge, gap_view_between, Candidate, GapLine, MergePairs, MAX_PIECES,
};
use super::noise::{
    scan_range_sigma, PieceEvidence, RangeNoise, RangeNoiseReport, ScanNoiseScratch,
};
use super::noise_check::NoiseCheck;
use super::scan::{to_points, InvalidCounts, Points, Scan, TrigTable};
use super::segment::{breakpoints, split};
use crate::conventions::TimeNs;
use crate::stats::chi2_quantile;
use nalgebra::Matrix2;
use serde::{Deserialize, Serialize};

/// Extractor parameters. Units: metres, radians unless a name says otherwise.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExtractorConfig {
    /// σ_R of eqn 22 (m).
    pub sigma_range_m: f64,
    /// σ_θ of eqn 22 (rad).
    pub sigma_angle_rad: f64,
    /// Borges–Aldon auxiliary angle λ (deg): smaller λ breaks more eagerly at grazing incidence.
    pub breakpoint_lambda_deg: f64,
    /// Noise allowance of the breakpoint threshold, in σ_R.
    pub breakpoint_sigma: f64,
    /// A range is one segment while every point is within this many σ (eqn 25) of its line.
    pub split_sigma: f64,
    /// Smallest piece fitted (it may still merge into a longer line).
    pub min_piece_points: usize,
    /// A line is reported with at least this many points ...
    pub min_points: usize,
    /// ... and at least this length between its end points (m).
    pub min_length_m: f64,
    /// δ_c of Step 3: stop when ‖χᵏ − χᵏ⁻¹‖ ≤ δ_c.
    pub fit_tolerance: f64,
    pub max_iterations: u32,
    /// Lines closer than this to the origin are rejected: α, β of eqn 28 blow up.
    pub min_rho_m: f64,
    /// A fit is a line if its residual χ² (n − 2 dof) is below this quantile.
    pub line_quality_prob: f64,
    /// δ_d of eqn 37, as a χ²(2) probability.
    pub merge_prob: f64,
    /// Pieces farther apart than this along the line merge only across an occluder (m).
    pub merge_max_gap_m: f64,
    /// Where σ_R(r) comes from; `sigma_range_m` is its prior unless `configured`.
    pub noise: NoiseMode,
}

/// Where the extractor's range noise σ_R(r) comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NoiseMode {
    /// `sigma_range_m` at every range, as configured.
    #[default]
    Configured,
    /// Each scan's own σ_R(r) = c + m r from the triples of its consecutive returns
    /// ([`super::noise::scan_range_sigma`]), `sigma_range_m` a prior worth 10 triples: a wrong
    /// `sigma_range_m` costs nothing once a scan has a few hundred returns on surfaces, and scans
    /// stay independent (sharded workers give identical lines). For scanners whose errors are
    /// white from beam to beam (the simulator's); real scanners' errors correlate between
    /// neighbouring beams, which the triples do not see but the fits do (CARMEN intel: 5 mm
    /// against 7.4 mm). Not the default: that, and it costs about as much as the rest of the
    /// extraction (`bench extract`).
    PerScan,
    /// Learned across scans from the fitted pieces' χ² ([`RangeNoise`]); scans then depend on
    /// the ones before, so sharded workers differ.
    Learned,
}

impl Default for ExtractorConfig {
    fn default() -> Self {
        Self {
            sigma_range_m: 0.02,
            sigma_angle_rad: 2e-4,
            breakpoint_lambda_deg: 10.0,
            breakpoint_sigma: 3.0,
            split_sigma: 5.0,
            min_piece_points: 5,
            min_points: 10,
            min_length_m: 0.6,
            fit_tolerance: 1e-5,
            max_iterations: 20,
            min_rho_m: 0.05,
            line_quality_prob: 0.999,
            merge_prob: 0.999,
            merge_max_gap_m: 1.5,
            noise: NoiseMode::default(),
        }
    }
}

/// An extractor setting out of its domain, by field name.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("extractor {field} must be finite and > 0, got {value}")]
    NotPositive { field: &'static str, value: f64 },
    #[error("extractor {field} must be in (0, 1), got {value}")]
    NotProbability { field: &'static str, value: f64 },
    #[error(
        "extractor needs 3 <= min_piece_points ({min_piece_points}) <= min_points ({min_points})"
    )]
    PointCounts {
        min_piece_points: usize,
        min_points: usize,
    },
    #[error("extractor {field} out of range: {value}")]
    OutOfRange { field: &'static str, value: f64 },
}

impl ExtractorConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        let pos = [
            ("sigma_range_m", self.sigma_range_m),
            ("sigma_angle_rad", self.sigma_angle_rad),
            ("breakpoint_lambda_deg", self.breakpoint_lambda_deg),
            ("split_sigma", self.split_sigma),
            ("fit_tolerance", self.fit_tolerance),
            ("min_rho_m", self.min_rho_m),
        ];
        for (field, value) in pos {
            if !(value.is_finite() && value > 0.0) {
                return Err(ConfigError::NotPositive { field, value });
            }
        }
        for (field, value) in [
            ("line_quality_prob", self.line_quality_prob),
            ("merge_prob", self.merge_prob),
        ] {
            if !(value > 0.0 && value < 1.0) {
                return Err(ConfigError::NotProbability { field, value });
            }
        }
        if self.min_piece_points < 3 || self.min_points < self.min_piece_points {
            return Err(ConfigError::PointCounts {
                min_piece_points: self.min_piece_points,
                min_points: self.min_points,
            });
        }
        for (field, value, ok) in [
            (
                "merge_max_gap_m",
                self.merge_max_gap_m,
                self.merge_max_gap_m >= 0.0,
            ),
            ("min_length_m", self.min_length_m, self.min_length_m >= 0.0),
            (
                "breakpoint_lambda_deg",
                self.breakpoint_lambda_deg,
                self.breakpoint_lambda_deg < 90.0,
            ),
        ] {
            if !ok {
                return Err(ConfigError::OutOfRange { field, value });
            }
        }
        Ok(())
    }
}

/// One line measurement χ = [φ ρ]ᵀ in L with P_χ (eqn 32).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ExtractedLine {
    /// Time of the scan it came from.
    pub t_ns: TimeNs,
    /// φ (rad): direction of the foot of the perpendicular from L's origin.
    pub phi: f64,
    /// ρ (m): distance of the line from L's origin.
    pub rho: f64,
    /// P_χ, order [φ, ρ].
    pub cov: Matrix2<f64>,
    pub n_points: u32,
    /// End points in L (m), in beam order, projected on the line.
    pub endpoints: [[f64; 2]; 2],
    /// RMS of the point-to-line distances (m).
    pub rms_m: f64,
    /// Residual χ² per degree of freedom (≈ 1 when the noise model fits).
    pub chi2_per_dof: f64,
    /// Weighted iterations of the fit.
    pub iterations: u32,
}

/// Why no line (or fewer lines) came out of a scan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum NoLinesReason {
    BadLayout,
    TooFewValidReturns,
}

/// What happened to one scan, for counting and logging.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ScanOutcome {
    pub valid: u32,
    pub invalid: InvalidCounts,
    pub reason: Option<NoLinesReason>,
    pub lines: u32,
    pub merges: u32,
    /// Pieces dropped because the fit was not a line (χ² test), too near the origin, or did not converge.
    pub rejected_fit: u32,
    /// Lines dropped for too few points or too short.
    pub rejected_small: u32,
    /// Valid points that ended in a reported line.
    pub assigned_points: u32,
}

/// The scan-to-lines extractor. Reuse one per sensor: it keeps its buffers between scans.
pub struct Extractor {
    cfg: ExtractorConfig,
    noise: BeamNoise,
    range_noise: RangeNoise,
    /// With a configured σ_R: whether the fits agree with it (a diagnostic; lines unaffected).
    noise_check: Option<NoiseCheck>,
    evidence: Vec<PieceEvidence>,
    scan_noise: ScanNoiseScratch,
    fit_cfg: FitConfig,
    merge_gate: f64,
    /// χ²(n − 2) quantiles of the line-quality test.
    quality_gate: Chi2Gate,
    trig: TrigTable,
    pts: Points,
    runs: Vec<(u32, u32)>,
    pieces: Vec<(u32, u32)>,
    stack: Vec<(u32, u32)>,
    cands: Vec<Candidate>,
    /// The candidate pairs inside eqn 37's gate, kept across merges with what is known of them.
    merge_pairs: MergePairs,
    out_cands: Vec<Candidate>,
}

impl Extractor {
    pub fn new(cfg: ExtractorConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let noise = BeamNoise::uniform(cfg.sigma_range_m, cfg.sigma_angle_rad);
        let range_noise = RangeNoise::new(cfg.sigma_range_m, cfg.noise == NoiseMode::Learned);
        let fit_cfg = FitConfig {
            tolerance: cfg.fit_tolerance,
            max_iterations: cfg.max_iterations,
            min_rho: cfg.min_rho_m,
        };
        let merge_gate = chi2_quantile(2.0, cfg.merge_prob);
        Ok(Self {
            noise,
            range_noise,
            noise_check: (cfg.noise == NoiseMode::Configured)
                .then(|| NoiseCheck::new(cfg.sigma_range_m)),
            evidence: Vec::new(),
            scan_noise: ScanNoiseScratch::default(),
            fit_cfg,
            merge_gate,
            quality_gate: Chi2Gate::new(cfg.line_quality_prob),
            trig: TrigTable::default(),
            pts: Points::default(),
            runs: Vec::new(),
            pieces: Vec::new(),
            stack: Vec::new(),
            cands: Vec::new(),
            merge_pairs: MergePairs::default(),
            out_cands: Vec::new(),
            cfg,
        })
    }

    pub fn config(&self) -> &ExtractorConfig {
        &self.cfg
    }

    /// The range-noise model: learned across scans when [`NoiseMode::Learned`], the last
    /// scan's own when [`NoiseMode::PerScan`], else the configured σ_R.
    pub fn range_noise(&self) -> RangeNoiseReport {
        let mut r = self.range_noise.report();
        if self.cfg.noise == NoiseMode::PerScan {
            r.sigma_m = std::array::from_fn(|b| {
                let (lo, hi) = super::noise::bin_range(b);
                self.noise.range.at(0.5 * (lo + hi.min(2.0 * lo + 1.0)))
            });
        }
        r
    }

    /// Step 1b ([`NoiseMode::PerScan`]): this scan's σ_R(r) from its own returns, into every
    /// point's noise terms.
    fn estimate_scan_noise(&mut self, angle_increment: f64) {
        let n = self.pts.len();
        self.noise.range = scan_range_sigma(
            &self.pts.r[..n],
            &self.pts.beam[..n],
            angle_increment,
            self.cfg.sigma_angle_rad,
            self.cfg.sigma_range_m * self.cfg.sigma_range_m,
            &mut self.scan_noise,
        );
        self.pts.assign_noise(&self.noise);
    }

    /// With a configured σ_R, what the fits say of it ([`NoiseCheck`]); `None` when learned or
    /// estimated per scan (then [`Self::range_noise`] is the fits' own).
    pub fn noise_check(&self) -> Option<&NoiseCheck> {
        self.noise_check.as_ref()
    }

    /// Fold this scan's piece fits into the learned noise and use it from the next scan on
    /// (or, with a configured σ_R, into its check).
    fn learn_noise(&mut self) {
        if let Some(check) = &mut self.noise_check {
            check.observe(&mut self.evidence);
        }
        if self.cfg.noise == NoiseMode::Learned {
            self.range_noise.update(&mut self.evidence);
            self.noise.range = RangeSigma::steps(self.range_noise.variances().map(f64::sqrt));
        }
    }

    fn is_line(&self, f: &LineFit) -> bool {
        let dof = f.n.saturating_sub(2);
        dof > 0 && f.chi2 <= self.quality_gate.quantile(dof)
    }

    /// The valid points of the last scan.
    pub fn points(&self) -> &Points {
        &self.pts
    }

    /// Indices (into [`Self::points`]) of the points of output line `i` of the last scan.
    pub fn line_point_ranges(&self, i: usize) -> &[(u32, u32)] {
        self.out_cands[i].ranges()
    }

    fn fit(
        &mut self,
        ranges: &[(u32, u32)],
        init: Option<(f64, f64)>,
        plain: Option<Sums>,
    ) -> Result<LineFit, FitError> {
        fit_line(&self.pts, ranges, &self.fit_cfg, init, plain)
    }

    fn endpoints(&self, c: &Candidate) -> [[f64; 2]; 2] {
        let r = c.ranges();
        let first = r.iter().map(|p| p.0).min().unwrap_or(0) as usize;
        let last = r.iter().map(|p| p.1).max().unwrap_or(1) as usize - 1;
        let (sp, cp) = c.fit.phi.sin_cos();
        let proj = |i: usize| {
            let d = cp * self.pts.x[i] + sp * self.pts.y[i] - c.fit.rho;
            [self.pts.x[i] - d * cp, self.pts.y[i] - d * sp]
        };
        [proj(first), proj(last)]
    }

    /// Extract the lines of `scan` into `out` (cleared first).
    pub fn extract(&mut self, scan: &Scan, out: &mut Vec<ExtractedLine>) -> ScanOutcome {
        out.clear();
        self.out_cands.clear();
        let mut oc = ScanOutcome::default();
        if scan.layout_error().is_some() {
            self.pts.clear();
            oc.reason = Some(NoLinesReason::BadLayout);
            return oc;
        }
        // 1. returns to points
        oc.invalid = to_points(scan, &mut self.trig, &self.noise, &mut self.pts);
        oc.valid = self.pts.len() as u32;
        if self.pts.len() < self.cfg.min_points {
            oc.reason = Some(NoLinesReason::TooFewValidReturns);
            return oc;
        }
        if self.cfg.noise == NoiseMode::PerScan {
            self.estimate_scan_noise(scan.angle_increment);
        }
        self.segment(scan.angle_increment);
        oc.rejected_fit += self.fit_pieces();
        // 4. merge (eqn 37) until no pair passes
        oc.merges = self.merge_all();
        self.refit_and_report(scan.t_ns, &mut oc, out);
        oc.lines = out.len() as u32;
        self.learn_noise();
        oc
    }

    /// Step 2: breakpoints into runs, each run split into pieces that could be single lines.
    fn segment(&mut self, angle_increment: f64) {
        let lambda = self.cfg.breakpoint_lambda_deg.to_radians();
        breakpoints(
            &self.pts,
            angle_increment,
            lambda,
            self.cfg.breakpoint_sigma,
            &mut self.runs,
        );
        self.pieces.clear();
        for ri in 0..self.runs.len() {
            let run = self.runs[ri];
            split(
                &self.pts,
                run,
                self.cfg.split_sigma,
                self.cfg.min_piece_points,
                &mut self.stack,
                &mut self.pieces,
            );
        }
    }

    /// Step 3: fit every piece (eqns 28–33) and keep those that are lines as merge candidates;
    /// every fit is evidence for the noise learner. Returns the number of pieces rejected.
    fn fit_pieces(&mut self) -> u32 {
        self.cands.clear();
        self.evidence.clear();
        let mut rejected = 0;
        for pi in 0..self.pieces.len() {
            let piece = self.pieces[pi];
            let fitted = self.fit(&[piece], None, None);
            if let Ok(f) = &fitted {
                let r_mid = 0.5 * (self.pts.r[piece.0 as usize] + self.pts.r[piece.1 as usize - 1]);
                self.evidence.extend(PieceEvidence::new(r_mid, f.chi2, f.n));
            }
            match fitted {
                Ok(f) if self.is_line(&f) => {
                    let mut pieces = [(0, 0); MAX_PIECES];
                    pieces[0] = piece;
                    self.cands.push(Candidate {
                        fit: f,
                        pieces,
                        n_pieces: 1,
                        beam_lo: self.pts.beam[piece.0 as usize],
                        beam_hi: self.pts.beam[piece.1 as usize - 1],
                    });
                }
                _ => rejected += 1,
            }
        }
        rejected
    }

    /// Step 5: exact refit of merged lines (eqns 28–33 on the union of their pieces), then
    /// the length and support rules; the survivors are the scan's lines.
    fn refit_and_report(
        &mut self,
        t_ns: TimeNs,
        oc: &mut ScanOutcome,
        out: &mut Vec<ExtractedLine>,
    ) {
        for ci in 0..self.cands.len() {
            let mut c = self.cands[ci];
            if c.fit.iterations == 0 {
                let ranges = c.pieces;
                match self.fit(
                    &ranges[..c.n_pieces],
                    Some((c.fit.phi, c.fit.rho)),
                    Some(c.fit.plain),
                ) {
                    Ok(f) if self.is_line(&f) => c.fit = f,
                    _ => {
                        oc.rejected_fit += 1;
                        continue;
                    }
                }
            }
            let ends = self.endpoints(&c);
            let len =
                ((ends[1][0] - ends[0][0]).powi(2) + (ends[1][1] - ends[0][1]).powi(2)).sqrt();
            if c.fit.n < self.cfg.min_points || len < self.cfg.min_length_m {
                oc.rejected_small += 1;
                continue;
            }
            oc.assigned_points += c.fit.n as u32;
            out.push(ExtractedLine {
                t_ns,
                phi: c.fit.phi,
                rho: c.fit.rho,
                cov: c.fit.cov,
                n_points: c.fit.n as u32,
                endpoints: ends,
                rms_m: c.fit.rms_m,
                chi2_per_dof: c.fit.chi2 / (c.fit.n as f64 - 2.0),
                iterations: c.fit.iterations,
            });
            self.out_cands.push(c);
        }
    }

    /// Step 4: merge the closest eligible pair of candidates (eqn 37) until no pair passes.
    fn merge_all(&mut self) -> u32 {
        self.merge_pairs.reset(&self.cands, self.merge_gate);
        let mut merges = 0;
        let margin = (4.0 * self.cfg.sigma_range_m).max(0.1);
        while let Some(p) = self.best_pair(margin) {
            let (i, j) = (self.merge_pairs.pairs()[p].i, self.merge_pairs.pairs()[p].j);
            let (a, b) = (self.cands[i], self.cands[j]);
            let mut pieces = [(0, 0); MAX_PIECES];
            let n = a.n_pieces + b.n_pieces;
            pieces[..a.n_pieces].copy_from_slice(a.ranges());
            pieces[a.n_pieces..n].copy_from_slice(b.ranges());
            pieces[..n].sort_unstable();
            match self.merged_fit(&a.fit, &b.fit, &pieces[..n]) {
                Ok(f) if self.is_line(&f) => {
                    self.cands[i] = Candidate {
                        fit: f,
                        pieces,
                        n_pieces: n,
                        beam_lo: a.beam_lo.min(b.beam_lo),
                        beam_hi: a.beam_hi.max(b.beam_hi),
                    };
                    self.cands.remove(j);
                    self.merge_pairs.merged(i, j, &self.cands);
                    merges += 1;
                }
                _ => self.merge_pairs.reject(p),
            }
        }
        merges
    }

    /// The line of two candidates' points `pieces`, from the two fits' sums where the Gram route
    /// allows (an exact refit follows once merging is done), else fitted from the nearer line.
    fn merged_fit(
        &mut self,
        a: &LineFit,
        b: &LineFit,
        pieces: &[(u32, u32)],
    ) -> Result<LineFit, FitError> {
        if let Some(f) = combine(a, b, &self.fit_cfg) {
            return Ok(f);
        }
        let init = if a.n >= b.n {
            (a.phi, a.rho)
        } else {
            (b.phi, b.rho)
        };
        self.fit(pieces, Some(init), Some(a.plain.add(&b.plain)))
    }

    /// The gated pair (index into [`MergePairs::pairs`]) of smallest eqn 37 distance that has
    /// not been rejected, can hold the pieces of both and passes the gap rule; the first such
    /// pair on a tie.
    fn best_pair(&mut self, margin: f64) -> Option<usize> {
        let mut best: Option<(usize, f64)> = None;
        for p in 0..self.merge_pairs.pairs().len() {
            let pair = self.merge_pairs.pairs()[p];
            if best.is_some_and(|b| b.1 <= pair.d2) || pair.rejected {
                continue;
            }
            let (a, b) = (&self.cands[pair.i], &self.cands[pair.j]);
            if a.n_pieces + b.n_pieces > MAX_PIECES {
                continue;
            }
            if self.gaps_allow_merge_memo(p, margin) {
                best = Some((p, pair.d2));
            }
        }
        best.map(|b| b.0)
    }

    /// [`Self::gaps_allow_merge`] for gated pair `p`, remembered: the verdict depends only on
    /// the two candidates (their pieces, and the first one's line), and a pair that fails the gap
    /// rule would otherwise be classified again in every round of merging (eqn 37's best pair is
    /// searched anew after each merge).
    fn gaps_allow_merge_memo(&mut self, p: usize, margin: f64) -> bool {
        let pair = self.merge_pairs.pairs()[p];
        if let Some(ok) = pair.gap_ok {
            return ok;
        }
        let ok = self.gaps_allow_merge(&self.cands[pair.i], &self.cands[pair.j], margin);
        self.merge_pairs.set_gap_ok(p, ok);
        ok
    }

    /// Every gap between neighbouring pieces of `a` and `b` (in beam order) must be short, or
    /// explained by an occluder in front of the line; a gap next to a fragment (fewer than
    /// `min_points`) must in any case not see through the line.
    fn gaps_allow_merge(&self, a: &Candidate, b: &Candidate, margin: f64) -> bool {
        let mut all = [((0u32, 0u32), false); 2 * MAX_PIECES];
        let n = a.n_pieces + b.n_pieces;
        for (k, r) in a.ranges().iter().enumerate() {
            all[k] = (*r, false);
        }
        for (k, r) in b.ranges().iter().enumerate() {
            all[a.n_pieces + k] = (*r, true);
        }
        all[..n].sort_unstable_by_key(|e| e.0);
        let phi = a.fit.phi;
        let line = GapLine::new(phi, a.fit.rho, margin);
        // a piece too small to be a line on its own: eqn 37 has little power on its P_χ, so its
        // gap must show the wall (nothing seen through it) however short
        let fragment = a.fit.n.min(b.fit.n) < self.cfg.min_points;
        for w in all[..n].windows(2) {
            let ((_, e0), owner0) = w[0];
            let ((s1, _), owner1) = w[1];
            if owner0 == owner1 {
                continue;
            }
            let (i, j) = (e0 as usize - 1, s1 as usize);
            let p = [self.pts.x[i], self.pts.y[i]];
            let q = [self.pts.x[j], self.pts.y[j]];
            let gap = along_gap([p, p], [q, q], phi);
            if gap <= self.cfg.merge_max_gap_m && !fragment {
                continue; // a short gap between lines merges whatever its beams saw (a doorway)
            }
            let view = gap_view_between(&self.pts, &self.trig, (i, j), &line);
            if !gap_allows_merge(gap, &view, self.cfg.merge_max_gap_m, fragment) {
                return false;
            }
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The noise mode is spelled in configs as `schemas/extractor.md` documents it; a
    /// misspelling is refused with the field's name.
    #[test]
    fn noise_modes_parse_as_documented() {
        for (text, want) in [
            ("configured", NoiseMode::Configured),
            ("learned", NoiseMode::Learned),
            ("per-scan", NoiseMode::PerScan),
        ] {
            let c: ExtractorConfig = toml::from_str(&format!("noise = \"{text}\"")).unwrap();
            assert_eq!(c.noise, want);
        }
        assert_eq!(ExtractorConfig::default().noise, NoiseMode::Configured);
        let e = toml::from_str::<ExtractorConfig>("noise = \"perscan\"").unwrap_err();
        assert!(e.to_string().contains("noise"), "{e}");
        let old = toml::from_str::<ExtractorConfig>("learn_noise = true").unwrap_err();
        assert!(old.to_string().contains("learn_noise"), "{old}");
    }
}
