//! What a sweep aggregates per value: the rows of its table and plot, and their mean ± std.

use serde::{Deserialize, Serialize};

/// Mean and sample standard deviation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MeanStd {
    pub mean: f64,
    pub std: f64,
}

impl MeanStd {
    pub fn of(xs: &[f64]) -> Self {
        let n = xs.len() as f64;
        if xs.is_empty() {
            return Self {
                mean: f64::NAN,
                std: f64::NAN,
            };
        }
        let mean = xs.iter().sum::<f64>() / n;
        let var = if xs.len() > 1 {
            xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)
        } else {
            0.0
        };
        Self {
            mean,
            std: var.sqrt(),
        }
    }
}

/// The aggregates of one value over its seeds, for one evaluated phase.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValueRow {
    pub value: Option<String>,
    pub phase: String,
    pub seeds: Vec<u64>,
    /// Per seed, in `seeds` order.
    pub violation_episodes: Vec<u64>,
    pub success_episodes: Vec<u64>,
    pub episodes: Vec<u64>,
    pub wall_seconds: Vec<f64>,
    pub violation_episodes_stats: MeanStd,
    /// Per subtask (priority order): mean ± std over seeds of the mean return.
    pub returns: Vec<(String, MeanStd)>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_and_sample_std_by_hand() {
        let m = MeanStd::of(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(m.mean, 2.5);
        // Σ(x − 2.5)² = 5, / (n − 1) = 5/3.
        assert!((m.std - (5.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(MeanStd::of(&[7.0]).std, 0.0);
        assert!(MeanStd::of(&[]).mean.is_nan());
    }
}
