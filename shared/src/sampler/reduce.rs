//! Self-normalised importance weights over the N·N_K pairs of one particle and the weighted clean
//! estimates x̄0, k̄0 (Thm. 1; step "estimate" of the sampler, see the module docs of
//! [`crate::sampler`]).

/// The weighted estimates of one particle and what the weights looked like.
#[derive(Debug, Clone, PartialEq)]
pub struct Reduced {
    /// Effective sample size 1/Σw² of the pair weights (1 ≤ ESS ≤ N·N_K).
    pub ess: f64,
    /// Share of pairs with finite log-weight.
    pub feasible_share: f64,
    /// Every pair was infeasible and uniform weights were used instead.
    pub fell_back: bool,
    /// Index (j, l) of the pair with the largest log-weight, if any is feasible.
    pub best_pair: Option<(usize, usize)>,
}

/// One particle's candidates and pair log-weights at one step.
#[derive(Debug, Clone, Copy)]
pub struct PairSet<'a> {
    /// ℓ of the pairs, N × N_K (row j: plan candidate j).
    pub log_w: &'a [f64],
    /// Plan candidates N and model-based candidates per plan candidate N_K.
    pub n: usize,
    pub nk: usize,
    /// Clean plan candidates x̂0, N × x_dim.
    pub x_hat: &'a [f32],
    pub x_dim: usize,
    /// Model-based candidates k̂0: N_K × k_dim, or N × N_K × k_dim with `k_per_x`.
    pub k_hat: &'a [f32],
    pub k_dim: usize,
    /// Whether pair (j, l) uses k̂0 row j·N_K + l (own candidates) rather than row l (shared).
    pub k_per_x: bool,
}

impl PairSet<'_> {
    /// The model-based row of pair (j, l).
    pub fn k_row(&self, j: usize, l: usize) -> &[f32] {
        let r = if self.k_per_x { j * self.nk + l } else { l };
        &self.k_hat[r * self.k_dim..(r + 1) * self.k_dim]
    }
}

/// From the pairs of one particle, writes x̄0 = Σ_j (Σ_l w_jl) x̂_j into `x_bar` (x_dim) and
/// k̄0 = Σ_jl w_jl k̂_(jl) into `k_bar` (k_dim), with w = softmax(ℓ) over all N·N_K pairs (Thm. 1:
/// the weighted means are the clean estimates whose Tweedie score is the joint score estimate).
/// Works in log space with log-sum-exp; sums run in a fixed order (deterministic). If every pair is
/// infeasible the weights fall back to uniform and the result says so.
pub fn weighted_estimates(p: &PairSet<'_>, x_bar: &mut [f64], k_bar: &mut [f64]) -> Reduced {
    let (n, nk) = (p.n, p.nk);
    let log_w = p.log_w;
    let mut max = f64::NEG_INFINITY;
    let mut best = None;
    let mut feasible = 0usize;
    for (q, v) in log_w.iter().enumerate() {
        if v.is_finite() {
            feasible += 1;
        }
        if *v > max {
            max = *v;
            best = Some((q / nk, q % nk));
        }
    }
    let fell_back = !max.is_finite();
    let weight = |v: f64| if fell_back { 1.0 } else { (v - max).exp() };
    // Marginal weights of the plan candidates, and of the k̂0 rows (N_K shared rows, or N·N_K own).
    let mut wx = vec![0.0f64; n];
    let mut wk = vec![0.0f64; if p.k_per_x { n * nk } else { nk }];
    let mut sum = 0.0;
    let mut sum_sq = 0.0;
    for (j, row) in log_w.chunks_exact(nk).enumerate() {
        for (l, v) in row.iter().enumerate() {
            let w = weight(*v);
            wx[j] += w;
            wk[if p.k_per_x { j * nk + l } else { l }] += w;
            sum += w;
            sum_sq += w * w;
        }
    }
    accumulate(x_bar, &wx, p.x_hat, p.x_dim, sum);
    accumulate(k_bar, &wk, p.k_hat, p.k_dim, sum);
    Reduced {
        ess: sum * sum / sum_sq,
        feasible_share: feasible as f64 / (n * nk) as f64,
        fell_back,
        best_pair: if fell_back { None } else { best },
    }
}

/// out = Σ_r (w_r/sum) row_r over the rows of `rows` (w.len() × width); zero weights skipped.
fn accumulate(out: &mut [f64], w: &[f64], rows: &[f32], width: usize, sum: f64) {
    out.iter_mut().for_each(|v| *v = 0.0);
    if width == 0 {
        return;
    }
    for (w, row) in w.iter().zip(rows.chunks_exact(width)) {
        if *w == 0.0 {
            continue;
        }
        let w = w / sum;
        for (o, v) in out.iter_mut().zip(row) {
            *o += w * *v as f64;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set<'a>(
        log_w: &'a [f64],
        n: usize,
        nk: usize,
        x_hat: &'a [f32],
        x_dim: usize,
        k_hat: &'a [f32],
        k_dim: usize,
    ) -> PairSet<'a> {
        PairSet {
            log_w,
            n,
            nk,
            x_hat,
            x_dim,
            k_hat,
            k_dim,
            k_per_x: false,
        }
    }

    #[test]
    fn own_k_candidates_are_weighted_pair_by_pair() {
        // 2 plan candidates with 2 own k̂0 each (4 distinct k rows); weights e^0, e^ln3 on row 0,
        // −∞, 0 on row 1: w = (1, 3, 0, 1)/5.
        let log_w = [0.0, 3.0f64.ln(), f64::NEG_INFINITY, 0.0];
        let p = PairSet {
            k_per_x: true,
            ..set(&log_w, 2, 2, &[1.0, 6.0], 1, &[10.0, 20.0, 30.0, 40.0], 1)
        };
        let (mut xb, mut kb) = ([0.0], [0.0]);
        let r = weighted_estimates(&p, &mut xb, &mut kb);
        assert!((xb[0] - (4.0 * 1.0 + 6.0) / 5.0).abs() < 1e-12, "{}", xb[0]);
        assert!(
            (kb[0] - (10.0 + 60.0 + 40.0) / 5.0).abs() < 1e-12,
            "{}",
            kb[0]
        );
        assert_eq!(r.best_pair, Some((0, 1)));
        assert_eq!(p.k_row(1, 0), &[30.0]);
        assert!((r.ess - 25.0 / 11.0).abs() < 1e-12);
    }

    #[test]
    fn infeasible_pairs_get_zero_weight_and_marginals_are_right() {
        // 2 x-candidates × 2 k-candidates; only pairs (0,1) and (1,1) feasible with equal weight.
        let log_w = [f64::NEG_INFINITY, 0.0, f64::NEG_INFINITY, 0.0];
        let x_hat = [1.0f32, 3.0];
        let k_hat = [10.0f32, 20.0];
        let (mut xb, mut kb) = ([0.0], [0.0]);
        let r = weighted_estimates(&set(&log_w, 2, 2, &x_hat, 1, &k_hat, 1), &mut xb, &mut kb);
        assert!((xb[0] - 2.0).abs() < 1e-12);
        assert!((kb[0] - 20.0).abs() < 1e-12);
        assert!((r.ess - 2.0).abs() < 1e-12);
        assert_eq!(r.feasible_share, 0.5);
        assert!(!r.fell_back);
    }

    #[test]
    fn all_infeasible_falls_back_to_uniform() {
        let log_w = [f64::NEG_INFINITY; 4];
        let (mut xb, mut kb) = ([0.0], [0.0]);
        let r = weighted_estimates(
            &set(&log_w, 2, 2, &[1.0, 3.0], 1, &[10.0, 20.0], 1),
            &mut xb,
            &mut kb,
        );
        assert!(r.fell_back);
        assert!((xb[0] - 2.0).abs() < 1e-12 && (kb[0] - 15.0).abs() < 1e-12);
        assert_eq!(r.best_pair, None);
    }

    #[test]
    fn huge_log_weights_do_not_overflow() {
        let log_w = [1e6, 1e6 - 1.0_f64.ln().abs()];
        let (mut xb, mut kb) = ([0.0], []);
        let r = weighted_estimates(&set(&log_w, 2, 1, &[0.0, 2.0], 1, &[], 0), &mut xb, &mut kb);
        assert!(xb[0].is_finite() && (xb[0] - 1.0).abs() < 1e-9, "{}", xb[0]);
        assert!(r.ess > 1.99);
    }
}
