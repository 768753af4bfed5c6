//! Statistics pooled over recent frames, so that a frame with few candidate places (the start
//! of a single run, a small map) is normalised and judged with more than its own handful of
//! values: each frame's estimate is its own row's, shrunk towards the pool by the weight of
//! `prior` values (Bayesian shrinkage with the pool as the prior).

/// Exponentially forgotten sums of values (weight, sum, sum of squares).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub(crate) struct Pool {
    weight: f64,
    sum: f64,
    sq: f64,
}

/// A mean and variance estimate and how many values stand behind it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Estimate {
    pub mean: f64,
    pub var: f64,
    /// The row's own values plus the prior's weight.
    pub support: f64,
}

impl Pool {
    /// The estimate for a row of `n` values with sum `sum` and sum of squares `sq`, shrunk
    /// towards the pool with at most `prior` values' weight.
    pub fn estimate(&self, n: usize, sum: f64, sq: f64, prior: f64) -> Estimate {
        let k = self.weight.min(prior);
        let n = n as f64;
        if n + k <= 0.0 {
            return Estimate { mean: 0.0, var: 0.0, support: 0.0 };
        }
        let (pm, pv) = self.moments();
        let (rm, rv) = if n > 0.0 {
            let m = sum / n;
            (m, (sq / n - m * m).max(0.0))
        } else {
            (0.0, 0.0)
        };
        let mean = (n * rm + k * pm) / (n + k);
        // The pooled second moment about the shrunk mean.
        let var = (n * (rv + (rm - mean).powi(2)) + k * (pv + (pm - mean).powi(2))) / (n + k);
        Estimate { mean, var, support: n + k }
    }

    /// Adds a row's values after forgetting the old ones by `keep` (0..=1).
    pub fn add(&mut self, n: usize, sum: f64, sq: f64, keep: f64) {
        self.weight = self.weight * keep + n as f64;
        self.sum = self.sum * keep + sum;
        self.sq = self.sq * keep + sq;
    }

    fn moments(&self) -> (f64, f64) {
        if self.weight <= 0.0 {
            return (0.0, 0.0);
        }
        let m = self.sum / self.weight;
        (m, (self.sq / self.weight - m * m).max(0.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_large_row_keeps_its_own_statistics_and_a_small_one_borrows_the_pool() {
        let mut pool = Pool::default();
        // A pool of 1000 values with mean 1, variance 0.04.
        pool.add(1000, 1000.0, 1000.0 * (1.0 + 0.04), 1.0);
        // A row of 10 000 values, mean 2, variance 0.
        let e = pool.estimate(10_000, 20_000.0, 40_000.0, 20.0);
        assert!((e.mean - 2.0).abs() < 0.01 && e.support == 10_020.0, "{e:?}");
        // A row of 2 values, mean 2: mostly the pool.
        let e = pool.estimate(2, 4.0, 8.0, 20.0);
        assert!((e.mean - (2.0 * 2.0 + 20.0) / 22.0).abs() < 1e-9, "{e:?}");
        assert!(e.var > 0.04, "{e:?}");
        // No pool, no row: no support.
        assert_eq!(Pool::default().estimate(0, 0.0, 0.0, 20.0).support, 0.0);
    }
}
