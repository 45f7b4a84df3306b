//! [`AlignedVec`]: f32 buffers starting on a cache line, for the serving GEMMs' operands.
//!
//! Why: glibc hands out large blocks at 16 B past a page boundary, so a plain `Vec<f32>` of
//! weights or activations starts 16 B into a cache line and every other 32-byte AVX load of a
//! row splits across two lines.

use std::ops::{Deref, DerefMut};

/// Floats per 64-byte cache line.
const LINE: usize = 16;

/// A zero-initialised `len`-float buffer whose first element is 64-byte aligned.
#[derive(Debug, Default)]
pub struct AlignedVec {
    storage: Vec<f32>,
    offset: usize,
    len: usize,
}

impl AlignedVec {
    pub fn zeroed(len: usize) -> Self {
        let storage = vec![0.0f32; len + LINE];
        // Floats to skip to the next line (the storage itself is at least 4-byte aligned).
        let offset = storage.as_ptr().align_offset(LINE * 4).min(LINE);
        Self {
            storage,
            offset,
            len,
        }
    }

    pub fn from_slice(values: &[f32]) -> Self {
        let mut v = Self::zeroed(values.len());
        v.copy_from_slice(values);
        v
    }
}

impl Clone for AlignedVec {
    // Not derived: a clone's storage is a new allocation with its own offset.
    fn clone(&self) -> Self {
        Self::from_slice(self)
    }
}

impl Deref for AlignedVec {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.storage[self.offset..self.offset + self.len]
    }
}

impl DerefMut for AlignedVec {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.storage[self.offset..self.offset + self.len]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buffers_and_their_clones_start_on_a_cache_line() {
        for len in [0usize, 1, 7, 300, 65_536] {
            let v = AlignedVec::from_slice(&(0..len).map(|i| i as f32).collect::<Vec<_>>());
            let c = v.clone();
            for b in [&v, &c] {
                assert_eq!(b.len(), len);
                assert_eq!(b.as_ptr() as usize % 64, 0, "len {len}");
                assert!(b.iter().enumerate().all(|(i, x)| *x == i as f32));
            }
        }
    }
}
