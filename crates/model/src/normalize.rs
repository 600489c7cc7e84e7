//! Per-column standardisation fitted on training data and stored with the model.

use serde::{Deserialize, Serialize};

/// Standard deviations below this are treated as 1 (a constant column), as PETS does.
pub const MIN_STD: f64 = 1e-12;

#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Standardizer {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
}

impl Standardizer {
    /// Fits on a row-major matrix with `cols` columns, in double precision.
    pub fn fit(rows: &[f64], cols: usize) -> Self {
        let n = (rows.len() / cols.max(1)).max(1) as f64;
        let mut mean = vec![0.0; cols];
        for row in rows.chunks_exact(cols) {
            for (m, x) in mean.iter_mut().zip(row) {
                *m += x;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n);
        let mut var = vec![0.0; cols];
        for row in rows.chunks_exact(cols) {
            for ((v, x), m) in var.iter_mut().zip(row).zip(&mean) {
                *v += (x - m) * (x - m);
            }
        }
        let std = var
            .into_iter()
            .map(|v| {
                let s = (v / n).sqrt();
                if s < MIN_STD {
                    1.0
                } else {
                    s
                }
            })
            .collect();
        Self { mean, std }
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    pub fn apply(&self, row: &[f64], out: &mut Vec<f32>) {
        for ((x, m), s) in row.iter().zip(&self.mean).zip(&self.std) {
            out.push(((x - m) / s) as f32);
        }
    }

    pub fn invert(&self, column: usize, value: f64) -> f64 {
        value * self.std[column] + self.mean[column]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn standardised_columns_have_zero_mean_and_unit_std_and_constants_pass_through() {
        let rows = [1.0, 5.0, 3.0, 5.0, 5.0, 5.0];
        let s = Standardizer::fit(&rows, 2);
        assert!((s.mean[0] - 3.0).abs() < 1e-12);
        assert!((s.std[0] - (8.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(s.std[1], 1.0);
        let mut out = Vec::new();
        s.apply(&[3.0, 5.0], &mut out);
        assert_eq!(out, vec![0.0, 0.0]);
        assert!((s.invert(0, 1.0) - (3.0 + s.std[0])).abs() < 1e-12);
    }
}
