//! Summary statistics of a list of errors, as the TUM benchmark scripts print them (RMSE, mean,
//! median, population standard deviation, min, max).

use crate::EvalError;
use serde::{Deserialize, Serialize};

/// RMSE, mean, median, std, min and max of a set of non-negative errors, in the unit of the errors.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ErrorStats {
    /// Root mean square: sqrt(Σe² / n).
    pub rmse: f64,
    /// Arithmetic mean.
    pub mean: f64,
    /// Median (mean of the two middle values for even n, as numpy).
    pub median: f64,
    /// Population standard deviation (divides by n, as numpy's default).
    pub std: f64,
    /// Smallest error.
    pub min: f64,
    /// Largest error.
    pub max: f64,
    /// Number of errors.
    pub n: usize,
}

impl ErrorStats {
    /// Statistics of `errors` (summed in the given order, so results are reproducible).
    /// Empty or non-finite input is an error naming `what`.
    pub fn from_errors(errors: &[f64], what: &str) -> Result<Self, EvalError> {
        if errors.is_empty() {
            return Err(EvalError::Nothing(format!("no {what} errors")));
        }
        if let Some(i) = errors.iter().position(|e| !e.is_finite()) {
            return Err(EvalError::Nothing(format!("{what} error {i} is not finite")));
        }
        let n = errors.len() as f64;
        let mean = errors.iter().sum::<f64>() / n;
        let rmse = (errors.iter().map(|e| e * e).sum::<f64>() / n).sqrt();
        let std = (errors.iter().map(|e| (e - mean) * (e - mean)).sum::<f64>() / n).sqrt();
        let mut sorted = errors.to_vec();
        sorted.sort_by(f64::total_cmp);
        let m = sorted.len();
        let median = if m % 2 == 1 { sorted[m / 2] } else { 0.5 * (sorted[m / 2 - 1] + sorted[m / 2]) };
        Ok(Self { rmse, mean, median, std, min: sorted[0], max: sorted[m - 1], n: m })
    }

    /// The same statistics with every value multiplied by `factor` (unit change).
    pub fn scaled(&self, factor: f64) -> Self {
        Self {
            rmse: self.rmse * factor,
            mean: self.mean * factor,
            median: self.median * factor,
            std: self.std * factor,
            min: self.min * factor,
            max: self.max * factor,
            n: self.n,
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_statistics() {
        // errors 1, 2, 3, 6: mean 3, Σe² = 50, rmse = sqrt(12.5), deviations −2 −1 0 3 → var 14/4.
        let s = ErrorStats::from_errors(&[3.0, 1.0, 6.0, 2.0], "test").unwrap();
        assert_eq!(s.mean, 3.0);
        assert!((s.rmse - 12.5f64.sqrt()).abs() < 1e-15);
        assert!((s.std - 3.5f64.sqrt()).abs() < 1e-15);
        assert_eq!((s.median, s.min, s.max, s.n), (2.5, 1.0, 6.0, 4));
        let odd = ErrorStats::from_errors(&[5.0, 1.0, 4.0], "test").unwrap();
        assert_eq!(odd.median, 4.0);
        let cm = odd.scaled(100.0);
        assert_eq!((cm.median, cm.max, cm.n), (400.0, 500.0, 3));
        assert!(ErrorStats::from_errors(&[], "test").is_err());
        assert!(ErrorStats::from_errors(&[1.0, f64::NAN], "test").is_err());
    }
}
