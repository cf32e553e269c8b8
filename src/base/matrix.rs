//! A small dense matrix of `f64`, row-major: what covariances and other
//! results travel in, so that no caller indexes `c[i * n + j]` by hand.
//! The numerics live in `engine::solve::linalg`; this type only holds and
//! addresses numbers.

use std::ops::{Index, IndexMut};

/// A dense `rows x cols` matrix, stored row by row.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Matrix {
    rows: usize,
    cols: usize,
    data: Vec<f64>,
}

impl Matrix {
    /// A matrix of zeros.
    pub fn zeros(rows: usize, cols: usize) -> Matrix {
        Matrix { rows, cols, data: vec![0.0; rows * cols] }
    }

    /// Takes `data` as `rows x cols` in row-major order.
    ///
    /// # Panics
    /// If `data.len() != rows * cols`: a caller's bug, never bad input.
    pub fn from_row_major(rows: usize, cols: usize, data: Vec<f64>) -> Matrix {
        assert_eq!(data.len(), rows * cols, "a {rows}x{cols} matrix needs {} entries", rows * cols);
        Matrix { rows, cols, data }
    }

    /// A square matrix from row-major data (`n = sqrt(len)`), `None` if the
    /// length is not a square.
    pub fn square(data: Vec<f64>) -> Option<Matrix> {
        let n = (data.len() as f64).sqrt().round() as usize;
        (n * n == data.len()).then_some(Matrix { rows: n, cols: n, data })
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Number of columns.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Entry `(i, j)`, `None` outside the matrix.
    pub fn get(&self, i: usize, j: usize) -> Option<f64> {
        (i < self.rows && j < self.cols).then(|| self.data[i * self.cols + j])
    }

    /// Row `i` as a slice.
    pub fn row(&self, i: usize) -> &[f64] {
        &self.data[i * self.cols..(i + 1) * self.cols]
    }

    /// Every entry, row-major.
    pub fn as_slice(&self) -> &[f64] {
        &self.data
    }

    /// Every entry, row-major, to change in place.
    pub fn as_mut_slice(&mut self) -> &mut [f64] {
        &mut self.data
    }

    /// The diagonal (of the leading square part).
    pub fn diagonal(&self) -> Vec<f64> {
        (0..self.rows.min(self.cols)).map(|i| self.data[i * self.cols + i]).collect()
    }

    /// Rows as vectors (for serialisation as nested arrays).
    pub fn to_rows(&self) -> Vec<Vec<f64>> {
        (0..self.rows).map(|i| self.row(i).to_vec()).collect()
    }
}

impl Index<(usize, usize)> for Matrix {
    type Output = f64;
    fn index(&self, (i, j): (usize, usize)) -> &f64 {
        assert!(i < self.rows && j < self.cols, "({i}, {j}) outside a {}x{} matrix", self.rows, self.cols);
        &self.data[i * self.cols + j]
    }
}

impl IndexMut<(usize, usize)> for Matrix {
    fn index_mut(&mut self, (i, j): (usize, usize)) -> &mut f64 {
        assert!(i < self.rows && j < self.cols, "({i}, {j}) outside a {}x{} matrix", self.rows, self.cols);
        &mut self.data[i * self.cols + j]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_row_major() {
        let m = Matrix::from_row_major(2, 3, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert_eq!(m[(1, 0)], 4.0);
        assert_eq!(m.get(0, 2), Some(3.0));
        assert_eq!(m.get(2, 0), None);
        assert_eq!(m.row(1), &[4.0, 5.0, 6.0]);
        assert_eq!(m.diagonal(), vec![1.0, 5.0]);
        assert_eq!(Matrix::square(vec![0.0; 5]), None);
        assert_eq!(Matrix::square(vec![1.0, 0.0, 0.0, 1.0]).map(|m| m.rows()), Some(2));
    }
}
