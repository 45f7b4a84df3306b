//! Small helpers for row-major f32 blocks (rows × dims).

/// Writes `count` copies of the row `row` (dims values) into `out` (count × dims).
pub fn replicate(row: &[f32], count: usize, out: &mut Vec<f32>) {
    out.clear();
    out.reserve(row.len() * count);
    for _ in 0..count {
        out.extend_from_slice(row);
    }
}

/// Row `r` of a row-major block with `dims` columns.
pub fn row(block: &[f32], dims: usize, r: usize) -> &[f32] {
    &block[r * dims..(r + 1) * dims]
}

/// Mutable row `r` of a row-major block with `dims` columns.
pub fn row_mut(block: &mut [f32], dims: usize, r: usize) -> &mut [f32] {
    &mut block[r * dims..(r + 1) * dims]
}
