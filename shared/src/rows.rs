//! Row views of flat row-major buffers.
//!
//! Buffers throughout the engine are `count × width` values, row-major. A width can be 0 (no plan
//! variable in MBD, no model-based variable in conditional generation), where `chunks_exact(0)`
//! would panic; these helpers yield `count` empty rows instead, so every loop pairs row for row.

/// The `count` rows of `buf` (count × width values).
pub fn rows<T>(buf: &[T], width: usize, count: usize) -> impl Iterator<Item = &[T]> {
    debug_assert_eq!(buf.len(), width * count);
    let (chunks, empty) = if width == 0 {
        (None, count)
    } else {
        (Some(buf.chunks_exact(width)), 0)
    };
    chunks
        .into_iter()
        .flatten()
        .chain(std::iter::repeat_n(&[][..], empty))
}

/// The `count` rows of `buf` (count × width values), mutably.
pub fn rows_mut<T>(buf: &mut [T], width: usize, count: usize) -> impl Iterator<Item = &mut [T]> {
    debug_assert_eq!(buf.len(), width * count);
    let (chunks, empty) = if width == 0 {
        (None, count)
    } else {
        (Some(buf.chunks_exact_mut(width)), 0)
    };
    chunks
        .into_iter()
        .flatten()
        .chain(std::iter::repeat_with(|| &mut [][..]).take(empty))
}

/// Row `r` of `buf` (rows of `width` values).
pub fn row<T>(buf: &[T], width: usize, r: usize) -> &[T] {
    &buf[r * width..(r + 1) * width]
}

/// Row `r` of `buf` (rows of `width` values), mutably.
pub fn row_mut<T>(buf: &mut [T], width: usize, r: usize) -> &mut [T] {
    &mut buf[r * width..(r + 1) * width]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_width_buffers_still_have_their_rows() {
        let empty: [f32; 0] = [];
        assert_eq!(rows(&empty, 0, 3).count(), 3);
        let mut e: [f32; 0] = [];
        assert_eq!(rows_mut(&mut e, 0, 2).count(), 2);
        let b = [1, 2, 3, 4, 5, 6];
        let r: Vec<&[i32]> = rows(&b, 2, 3).collect();
        assert_eq!(r, vec![&[1, 2][..], &[3, 4], &[5, 6]]);
        assert_eq!(row(&b, 3, 1), &[4, 5, 6]);
    }
}
