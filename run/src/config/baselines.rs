//! `[baselines]`: the baselines a finished run is compared with (`coordinator baselines`).

use super::{ConfigError, invalid};
use serde::{Deserialize, Serialize};

/// Settings of the baselines.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BaselinesConfig {
    /// The weighted-sum baseline `sql_weighted`: soft Q-learning of one Q on `Σ_i w_i r_i`,
    /// where `r_i` is subtask `i`'s reward, one weight per subtask in priority order (e.g.
    /// `[4.0, 1.0, 1.0]`: the constraint weighs four times each goal). Empty: that baseline is
    /// not run.
    pub weights: Vec<f32>,
}

impl BaselinesConfig {
    /// Whether it is as the default (nothing to write into a run's config).
    pub fn is_default(&self) -> bool {
        self == &Self::default()
    }

    /// Checks the weights against a task of `n` subtasks.
    pub(super) fn validate(&self, n: usize) -> Result<(), ConfigError> {
        check_weights(&self.weights, n).map_err(|m| invalid("baselines.weights", m))
    }
}

/// Whether `weights` can weigh a task of `n` subtasks: none (no weighted baseline), or one per
/// subtask, each finite and ≥ 0, at least one > 0. `Err` says what is wrong.
pub fn check_weights(weights: &[f32], n: usize) -> Result<(), String> {
    if weights.is_empty() {
        return Ok(());
    }
    if weights.len() != n {
        return Err(format!(
            "{} weights for {n} subtasks: give one per subtask, in priority order",
            weights.len()
        ));
    }
    if let Some(w) = weights.iter().find(|w| !(w.is_finite() && **w >= 0.0)) {
        return Err(format!("{w} must be finite and ≥ 0"));
    }
    if weights.iter().all(|&w| w == 0.0) {
        return Err("at least one weight must be > 0".into());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_are_none_or_one_per_subtask_finite_and_not_all_zero() {
        assert_eq!(check_weights(&[], 3), Ok(()));
        assert_eq!(check_weights(&[4.0, 1.0, 0.0], 3), Ok(()));
        for (w, says) in [
            (vec![1.0, 1.0], "2 weights for 3 subtasks"),
            (vec![1.0, -1.0, 1.0], "≥ 0"),
            (vec![1.0, f32::INFINITY, 1.0], "finite"),
            (vec![0.0; 3], "at least one"),
        ] {
            let err = check_weights(&w, 3).unwrap_err();
            assert!(err.contains(says), "{w:?}: {err}");
        }
    }
}
