//! Step 3 of DESIGN §2: self-normalised importance weights over the N·N_K pairs of one particle
//! and the weighted clean estimates x̄0, k̄0 (Thm. 1).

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

/// From log-weights `log_w` (n × nk), candidates `x_hat` (n × xd) and `k_hat` (nk × kd), writes
/// x̄0 = Σ_j (Σ_l w_jl) x̂_j into `x_bar` (xd) and k̄0 = Σ_l (Σ_j w_jl) k̂_l into `k_bar` (kd).
/// Works in log space with log-sum-exp; sums run in a fixed order (deterministic).
#[allow(clippy::too_many_arguments)]
pub fn weighted_estimates(
    log_w: &[f64],
    n: usize,
    nk: usize,
    x_hat: &[f32],
    xd: usize,
    k_hat: &[f32],
    kd: usize,
    x_bar: &mut [f64],
    k_bar: &mut [f64],
) -> Reduced {
    let mut max = f64::NEG_INFINITY;
    let mut best = None;
    let mut feasible = 0usize;
    for (p, v) in log_w.iter().enumerate() {
        if v.is_finite() {
            feasible += 1;
        }
        if *v > max {
            max = *v;
            best = Some((p / nk, p % nk));
        }
    }
    let fell_back = !max.is_finite();
    let mut wx = vec![0.0f64; n];
    let mut wk = vec![0.0f64; nk];
    let mut sum = 0.0;
    let mut sum_sq = 0.0;
    for j in 0..n {
        for l in 0..nk {
            let w = if fell_back {
                1.0
            } else {
                (log_w[j * nk + l] - max).exp()
            };
            wx[j] += w;
            wk[l] += w;
            sum += w;
            sum_sq += w * w;
        }
    }
    x_bar.iter_mut().for_each(|v| *v = 0.0);
    k_bar.iter_mut().for_each(|v| *v = 0.0);
    for (j, w) in wx.iter().enumerate() {
        if *w == 0.0 {
            continue;
        }
        let w = w / sum;
        for (o, v) in x_bar.iter_mut().zip(&x_hat[j * xd..(j + 1) * xd]) {
            *o += w * *v as f64;
        }
    }
    for (l, w) in wk.iter().enumerate() {
        if *w == 0.0 {
            continue;
        }
        let w = w / sum;
        for (o, v) in k_bar.iter_mut().zip(&k_hat[l * kd..(l + 1) * kd]) {
            *o += w * *v as f64;
        }
    }
    Reduced {
        ess: sum * sum / sum_sq,
        feasible_share: feasible as f64 / (n * nk) as f64,
        fell_back,
        best_pair: if fell_back { None } else { best },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn infeasible_pairs_get_zero_weight_and_marginals_are_right() {
        // 2 x-candidates × 2 k-candidates; only pairs (0,1) and (1,1) feasible with equal weight.
        let log_w = [f64::NEG_INFINITY, 0.0, f64::NEG_INFINITY, 0.0];
        let x_hat = [1.0f32, 3.0];
        let k_hat = [10.0f32, 20.0];
        let (mut xb, mut kb) = ([0.0], [0.0]);
        let r = weighted_estimates(&log_w, 2, 2, &x_hat, 1, &k_hat, 1, &mut xb, &mut kb);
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
            &log_w,
            2,
            2,
            &[1.0, 3.0],
            1,
            &[10.0, 20.0],
            1,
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
        let r = weighted_estimates(&log_w, 2, 1, &[0.0, 2.0], 1, &[], 0, &mut xb, &mut kb);
        assert!(xb[0].is_finite() && (xb[0] - 1.0).abs() < 1e-9, "{}", xb[0]);
        assert!(r.ess > 1.99);
    }
}
