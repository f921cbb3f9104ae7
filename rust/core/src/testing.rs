//! Helpers of the unit tests (compiled with `cfg(test)` only).

use faer::Mat;

/// A `rows x cols` matrix of uniform entries in `[-scale / 2, scale / 2)` from a 64-bit LCG.
pub(crate) fn lcg_mat(seed: u64, rows: usize, cols: usize, scale: f64) -> Mat<f64> {
    let mut s = seed;
    Mat::from_fn(rows, cols, |_, _| {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * scale
    })
}
