//! Optimal one-to-one assignment (Hungarian / Kuhn–Munkres) of predicted modes to reference GTs.
//!
//! Uses `pathfinding::kuhn_munkres_min`, which needs an exact (`Ord`) cost type: costs in metres
//! are quantised to micrometres as `i64`, far below any distance that matters to a trajectory.

use pathfinding::matrix::Matrix;
use pathfinding::prelude::kuhn_munkres_min;

/// Quantisation of costs (units per metre).
const COST_SCALE: f64 = 1e6;

/// Errors of the assignment.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum AssignError {
    #[error("cost matrix has {rows} rows but only {cols} columns (need rows ≤ columns)")]
    TooFewColumns { rows: usize, cols: usize },
    #[error("cost matrix holds {got} values, expected {rows}×{cols}")]
    Shape {
        rows: usize,
        cols: usize,
        got: usize,
    },
    #[error("cost at ({row}, {col}) is not finite: {value}")]
    NotFinite { row: usize, col: usize, value: f32 },
}

/// For each row (mode) the column (reference) it is assigned to, minimising the summed cost.
/// `costs` is row-major `rows × cols`, `rows ≤ cols`; every row gets a distinct column.
pub fn assign(costs: &[f32], rows: usize, cols: usize) -> Result<Vec<usize>, AssignError> {
    if costs.len() != rows * cols {
        return Err(AssignError::Shape {
            rows,
            cols,
            got: costs.len(),
        });
    }
    if rows > cols {
        return Err(AssignError::TooFewColumns { rows, cols });
    }
    if rows == 0 {
        return Ok(Vec::new());
    }
    if let Some(i) = costs.iter().position(|c| !c.is_finite()) {
        return Err(AssignError::NotFinite {
            row: i / cols,
            col: i % cols,
            value: costs[i],
        });
    }
    let matrix = Matrix::from_fn(rows, cols, |(r, c)| {
        (f64::from(costs[r * cols + c]) * COST_SCALE).round() as i64
    });
    let (_, assignment) = kuhn_munkres_min(&matrix);
    Ok(assignment)
}

/// Summed cost of an assignment.
pub fn assignment_cost(costs: &[f32], cols: usize, assignment: &[usize]) -> f32 {
    assignment
        .iter()
        .enumerate()
        .map(|(r, c)| costs[r * cols + c])
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Minimum over all injective row → column maps, by exhaustive search.
    fn brute_force(costs: &[f32], rows: usize, cols: usize) -> f32 {
        fn go(
            r: usize,
            rows: usize,
            cols: usize,
            used: &mut Vec<bool>,
            costs: &[f32],
            acc: f32,
            best: &mut f32,
        ) {
            if r == rows {
                *best = best.min(acc);
                return;
            }
            for c in 0..cols {
                if !used[c] {
                    used[c] = true;
                    go(
                        r + 1,
                        rows,
                        cols,
                        used,
                        costs,
                        acc + costs[r * cols + c],
                        best,
                    );
                    used[c] = false;
                }
            }
        }
        let mut best = f32::INFINITY;
        go(0, rows, cols, &mut vec![false; cols], costs, 0.0, &mut best);
        best
    }

    #[test]
    fn equals_brute_force_on_random_6x6() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..200 {
            let costs: Vec<f32> = (0..36).map(|_| rng.random_range(0.0..20.0)).collect();
            let a = assign(&costs, 6, 6).unwrap();
            let mut seen = a.clone();
            seen.sort_unstable();
            assert_eq!(seen, (0..6).collect::<Vec<_>>(), "not a permutation");
            let got = assignment_cost(&costs, 6, &a);
            let want = brute_force(&costs, 6, 6);
            assert!((got - want).abs() < 1e-4, "{got} vs {want}");
        }
    }

    #[test]
    fn rectangular_and_errors() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        for _ in 0..50 {
            let costs: Vec<f32> = (0..4 * 7).map(|_| rng.random_range(0.0..5.0)).collect();
            let a = assign(&costs, 4, 7).unwrap();
            assert!((assignment_cost(&costs, 7, &a) - brute_force(&costs, 4, 7)).abs() < 1e-4);
        }
        assert_eq!(
            assign(&[0.0; 6], 3, 2),
            Err(AssignError::TooFewColumns { rows: 3, cols: 2 })
        );
        assert!(matches!(
            assign(&[0.0, f32::NAN], 1, 2),
            Err(AssignError::NotFinite { .. })
        ));
        assert_eq!(assign(&[], 0, 0), Ok(vec![]));
    }
}
