//! PSQD's priority math (`docs/algorithm.md`): log-sum-exp, indifference-space masks for any number of
//! priority levels with the per-state priority level, and the arbiter's categorical in log space.
//!
//! `ln 0` is [`LN_ZERO`] = `f32::MIN` (finite), never `-inf`, so no sum or difference of
//! log-weights can produce NaN.

use crate::Rng;

/// The representation of `ln 0`.
pub const LN_ZERO: f32 = f32::MIN;

/// `ln Σ exp(xᵢ)`, stable for any finite inputs (max subtracted, sum in f64). Returns
/// [`LN_ZERO`] for an empty slice; NaN inputs give NaN so that callers can detect them.
pub fn logsumexp(xs: &[f32]) -> f32 {
    let m = xs.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if xs.iter().any(|x| x.is_nan()) {
        return f32::NAN;
    }
    if xs.is_empty() || m == f32::NEG_INFINITY {
        return LN_ZERO;
    }
    let s: f64 = xs.iter().map(|&x| ((x as f64) - (m as f64)).exp()).sum();
    ((m as f64) + s.ln()).max(LN_ZERO as f64) as f32
}

/// `ln((1/n) Σ exp(xᵢ))`: the soft value of a set of candidates (quadrature or sampling).
pub fn logmeanexp(xs: &[f32]) -> f32 {
    ((logsumexp(xs) as f64 - (xs.len() as f64).ln()).max(LN_ZERO as f64)) as f32
}

/// A subtask's slack while the levels below it adapt: its `adapt_epsilon` where it names one,
/// else its ε; `None` for a subtask with no ε (the last, which is no constraint). The learner's
/// filter and constrained backup and the actors' adapting arbiter both take it from here; the
/// evaluated and exported agent keeps ε.
pub fn adaptation_slack(epsilon: Option<f32>, adapt_epsilon: Option<f32>) -> Option<f32> {
    epsilon.map(|e| adapt_epsilon.unwrap_or(e))
}

/// Indifference-space mask of one state over K candidates.
///
/// `q_cons[i]` holds `Q_i(s, a_j)` for the constraint (higher-priority) subtask `i` over the K
/// candidates, `eps[i]` its slack. Walking `i = 0, 1, …`, the running product of
/// `c_i(a_j) = 1[Q_i(s,a_j) ≥ max_j' Q_i(s,a_j') − ε_i]` is kept while at least one candidate
/// satisfies it. On return `allowed` is the product over the longest satisfiable prefix, and the
/// result is that prefix's length `m`: the state's priority level is `m + 1` (1-based), and the
/// arbiter uses `Q_{m+1}` masked by `allowed`. The best candidate of `Q_0` is always allowed, so
/// `m ≥ 1` whenever there is a constraint.
pub fn priority_mask<Q: AsRef<[f32]>>(q_cons: &[Q], eps: &[f32], allowed: &mut [bool]) -> usize {
    debug_assert_eq!(q_cons.len(), eps.len());
    allowed.fill(true);
    for (i, (q, &e)) in q_cons.iter().zip(eps).enumerate() {
        let q = q.as_ref();
        debug_assert_eq!(q.len(), allowed.len());
        let best = q.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let threshold = best - e;
        let survives = allowed
            .iter()
            .zip(q.iter())
            .any(|(&ok, &qj)| ok && qj >= threshold);
        if !survives {
            return i;
        }
        for (ok, &qj) in allowed.iter_mut().zip(q.iter()) {
            *ok = *ok && qj >= threshold;
        }
    }
    q_cons.len()
}

/// Reads every value as `min(value, ceiling)`: a constraint's Q where its mask is formed.
///
/// `ceiling` is the largest value the subtask's true Q can take (its rewards' bound,
/// `docs/algorithm.md`); a net's estimate above it is error, and the mask must not prefer one
/// action over another for it. `f32::INFINITY` leaves the values as they are.
pub fn cap_at(values: &mut [f32], ceiling: f32) {
    if ceiling < f32::INFINITY {
        for v in values {
            *v = v.min(ceiling);
        }
    }
}

/// Arbiter log-weights `ln C(s,a_j) + Q_level(s,a_j)` with `ln 0 =` [`LN_ZERO`].
pub fn masked_log_weights(q_level: &[f32], allowed: &[bool], out: &mut [f32]) {
    for ((o, &q), &ok) in out.iter_mut().zip(q_level).zip(allowed) {
        *o = if ok { q } else { LN_ZERO };
    }
}

/// Draws an index from the categorical `p_j ∝ exp(logw_j)`, computed in log space (max
/// subtracted before `exp`). Entries at [`LN_ZERO`] are never drawn unless every entry is.
pub fn sample_log_categorical(logw: &[f32], rng: &mut Rng) -> usize {
    debug_assert!(!logw.is_empty());
    let m = logw.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
    let total: f64 = logw.iter().map(|&l| weight(l, m)).sum();
    let u = rng.uniform_f64() * total;
    let mut acc = 0.0;
    let mut last_positive = 0;
    for (j, &l) in logw.iter().enumerate() {
        let w = weight(l, m);
        if w > 0.0 {
            acc += w;
            last_positive = j;
            if acc > u {
                return j;
            }
        }
    }
    // u·total rounded up to total: the last candidate with weight is the right answer.
    last_positive
}

/// Draws `n` indices i.i.d. from `p_j ∝ exp(logw_j)` (inverse CDF, `O(K + n log K)`), into `out`.
pub fn sample_log_categorical_n(
    logw: &[f32],
    n: usize,
    rng: &mut Rng,
    cdf: &mut Vec<f64>,
    out: &mut Vec<usize>,
) {
    debug_assert!(!logw.is_empty());
    let m = logw.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
    cdf.clear();
    let mut acc = 0.0;
    for &l in logw {
        acc += weight(l, m);
        cdf.push(acc);
    }
    out.clear();
    for _ in 0..n {
        let u = rng.uniform_f64() * acc;
        // First index whose cumulative weight exceeds u: zero-weight entries never qualify.
        let j = cdf.partition_point(|&c| c <= u).min(logw.len() - 1);
        // u rounded up to the total: step back to the last entry with weight.
        let j = if j + 1 == logw.len() && weight(logw[j], m) == 0.0 {
            cdf.iter().rposition(|&c| c < acc).map_or(0, |p| p + 1)
        } else {
            j
        };
        out.push(j);
    }
}

#[inline]
fn weight(l: f32, max: f64) -> f64 {
    if l == LN_ZERO && max > LN_ZERO as f64 {
        0.0
    } else {
        ((l as f64) - max).exp()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::{Just, any, prop_assert, prop_oneof, proptest};

    #[test]
    fn adaptation_slack_is_adapt_epsilon_else_epsilon_and_none_without_epsilon() {
        assert_eq!(adaptation_slack(Some(1.0), Some(1.5)), Some(1.5));
        assert_eq!(adaptation_slack(Some(1.0), None), Some(1.0));
        assert_eq!(adaptation_slack(None, None), None);
    }

    #[test]
    fn logsumexp_is_stable_at_extremes() {
        assert!((logsumexp(&[1e30, 1e30]) - 1e30).abs() <= 1e30 * 1e-6);
        assert!((logsumexp(&[-1e30, -1e30]) + 1e30).abs() <= 1e30 * 1e-6);
        assert_eq!(logsumexp(&[1e30, -1e30]), 1e30);
        let v = logsumexp(&[f32::MIN, f32::MIN, f32::MIN]);
        assert!(v.is_finite() && v == f32::MIN, "{v}");
        let v = logsumexp(&[f32::MIN, 0.0, f32::MIN]);
        assert!(v.abs() < 1e-7, "{v}");
        let v = logsumexp(&[f32::MIN, 1e30]);
        assert_eq!(v, 1e30);
        assert!((logsumexp(&[0.0, 0.0]) - std::f32::consts::LN_2).abs() < 1e-7);
        assert!((logmeanexp(&[3.0; 400]) - 3.0).abs() < 1e-6);
        assert!(logmeanexp(&[f32::MIN; 400]).is_finite());
        assert!(logsumexp(&[0.0, f32::NAN]).is_nan());
    }

    fn grid(n: usize) -> Vec<[f32; 2]> {
        let mut g = Vec::new();
        for i in 0..n {
            for j in 0..n {
                let f = |k: usize| -1.0 + 2.0 * k as f32 / (n - 1) as f32;
                g.push([f(i), f(j)]);
            }
        }
        g
    }

    fn bowl(cands: &[[f32; 2]], centre: [f32; 2]) -> Vec<f32> {
        cands
            .iter()
            .map(|a| -((a[0] - centre[0]).powi(2) + (a[1] - centre[1]).powi(2)))
            .collect()
    }

    /// With Q(a) = −‖a − a*‖² and a* among the candidates (so max Q = 0), `Q ≥ max Q − ε` gives
    /// ‖a − a*‖² ≤ ε: every allowed candidate lies in the disk of radius √ε around a*, and the
    /// best candidate is always allowed. With a* outside the candidate set the bound is
    /// ‖a − a*‖² ≤ ε − max Q.
    #[test]
    fn analytic_bowl_mask_lies_in_disk_and_keeps_the_best() {
        for (centre, eps) in [
            ([0.3, -0.2], 0.1f32),
            ([0.9, 0.9], 0.02),
            ([2.0, 0.0], 0.5),
            ([0.0, 0.0], 0.0),
        ] {
            let mut cands = grid(20);
            let inside = centre[0] <= 1.0;
            if inside {
                cands.push(centre);
            }
            let q = bowl(&cands, centre);
            let mut allowed = vec![false; cands.len()];
            let m = priority_mask(&[&q], &[eps], &mut allowed);
            assert_eq!(m, 1);
            let (best, &max_q) = q
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(b.1))
                .unwrap();
            assert!(allowed[best]);
            let radius2 = if inside { eps } else { eps - max_q };
            let mut n_allowed = 0;
            for (a, &ok) in cands.iter().zip(&allowed) {
                let d2 = (a[0] - centre[0]).powi(2) + (a[1] - centre[1]).powi(2);
                if ok {
                    n_allowed += 1;
                    assert!(
                        d2 <= radius2 + 1e-6,
                        "allowed candidate at squared distance {d2} > {radius2}"
                    );
                } else {
                    assert!(
                        d2 > radius2 - 1e-6,
                        "candidate at squared distance {d2} wrongly masked"
                    );
                }
            }
            assert!(n_allowed >= 1);
        }
    }

    /// n = 3: Q₁ and Q₂ bowls at opposite corners with small ε have disjoint indifference spaces,
    /// so the prefix {c₁, c₂} is infeasible and the state falls back to level 2 (Q₂ under c₁).
    #[test]
    fn mutually_infeasible_constraints_fall_back_to_level_two() {
        let cands = grid(20);
        let q1 = bowl(&cands, [-1.0, -1.0]);
        let q2 = bowl(&cands, [1.0, 1.0]);
        let mut allowed = vec![false; cands.len()];
        assert_eq!(priority_mask(&[&q1, &q2], &[0.1, 0.1], &mut allowed), 1);
        let mut c1 = vec![false; cands.len()];
        priority_mask(&[&q1], &[0.1], &mut c1);
        assert_eq!(allowed, c1);
        // With a large ε₂ the prefix is feasible: level 3 and a strictly smaller set.
        assert_eq!(priority_mask(&[&q1, &q2], &[0.1, 10.0], &mut allowed), 2);
        assert!(allowed.iter().zip(&c1).all(|(&a, &c)| !a || c));
    }

    /// n = 5: four constraints; the third is infeasible together with the first two.
    #[test]
    fn five_levels_stop_at_the_first_infeasible_prefix() {
        let cands = grid(20);
        let q1 = bowl(&cands, [0.0, 0.0]);
        let q2 = bowl(&cands, [0.2, 0.0]);
        let q3 = bowl(&cands, [-1.0, 1.0]);
        let q4 = bowl(&cands, [0.0, 0.0]);
        let mut allowed = vec![false; cands.len()];
        let eps = [0.5, 0.5, 0.05, 1.0];
        assert_eq!(priority_mask(&[&q1, &q2, &q3, &q4], &eps, &mut allowed), 2);
        let mut two = vec![false; cands.len()];
        assert_eq!(priority_mask(&[&q1, &q2], &eps[..2], &mut two), 2);
        assert_eq!(allowed, two);
        let feasible = [0.5, 0.5, 5.0, 1.0];
        assert_eq!(
            priority_mask(&[&q1, &q2, &q3, &q4], &feasible, &mut allowed),
            4
        );
    }

    #[test]
    fn categorical_matches_probabilities() {
        let logw = [0.0f32, (2.0f32).ln(), LN_ZERO, (7.0f32).ln()];
        let mut rng = Rng::new(4);
        let mut counts = [0usize; 4];
        for _ in 0..100_000 {
            counts[sample_log_categorical(&logw, &mut rng)] += 1;
        }
        assert_eq!(counts[2], 0);
        for (c, p) in [(counts[0], 0.1), (counts[1], 0.2), (counts[3], 0.7)] {
            assert!((c as f64 / 1e5 - p).abs() < 0.01, "{counts:?}");
        }
        let (mut cdf, mut idx) = (Vec::new(), Vec::new());
        sample_log_categorical_n(&logw, 100_000, &mut rng, &mut cdf, &mut idx);
        let mut counts = [0usize; 4];
        idx.iter().for_each(|&j| counts[j] += 1);
        assert_eq!(counts[2], 0);
        for (c, p) in [(counts[0], 0.1), (counts[1], 0.2), (counts[3], 0.7)] {
            assert!((c as f64 / 1e5 - p).abs() < 0.01, "{counts:?}");
        }
        // Large magnitudes are handled in log space.
        assert_eq!(sample_log_categorical(&[1e30, LN_ZERO], &mut rng), 0);
        assert_eq!(
            sample_log_categorical(&[-1e30, LN_ZERO, -1e30 - 1e25], &mut rng) % 2,
            0
        );
    }

    proptest! {
        /// Whatever the Q-values and slacks, the arbiter never draws a candidate outside the
        /// indifference spaces of the state's feasible constraints.
        #[test]
        fn arbiter_never_samples_a_forbidden_action(
            n_cons in 1usize..5,
            k in 2usize..40,
            seed in any::<u64>(),
            scale in prop_oneof![Just(1.0f32), Just(1e3), Just(1e-3), Just(1e20)],
        ) {
            let mut rng = Rng::new(seed);
            let qs: Vec<Vec<f32>> = (0..=n_cons)
                .map(|_| (0..k).map(|_| rng.normal_f32() * scale).collect())
                .collect();
            let eps: Vec<f32> = (0..n_cons).map(|_| rng.uniform_f32() * scale).collect();
            let cons: Vec<&[f32]> = qs[..n_cons].iter().map(Vec::as_slice).collect();
            let mut allowed = vec![false; k];
            let m = priority_mask(&cons, &eps, &mut allowed);
            prop_assert!(m >= 1 && m <= n_cons);
            let mut logw = vec![0.0; k];
            masked_log_weights(&qs[m], &allowed, &mut logw);
            let (mut cdf, mut many) = (Vec::new(), Vec::new());
            sample_log_categorical_n(&logw, 50, &mut rng, &mut cdf, &mut many);
            for j in many {
                prop_assert!(allowed[j]);
            }
            for _ in 0..50 {
                let j = sample_log_categorical(&logw, &mut rng);
                prop_assert!(allowed[j]);
                for i in 0..m {
                    let best = qs[i].iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    prop_assert!(qs[i][j] >= best - eps[i]);
                }
            }
        }
    }
}
