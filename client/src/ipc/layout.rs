//! Byte layout of the job payloads: sections of plain numbers at 8-byte aligned offsets inside a
//! request slice whose start iceoryx2 aligns to 8 bytes, so every section can be viewed in place
//! as `&[f32]`, `&[f64]` or `&[u64]` (checked by `bytemuck`, never assumed).

use std::ops::Range;

use thiserror::Error;

/// A payload that does not match its header, or breaks a configured limit.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum PayloadError {
    #[error("payload has {got} bytes, its header implies {expected}")]
    Length { expected: usize, got: usize },
    #[error("payload of {bytes} bytes is over the limit `{field}` = {limit}")]
    TooLarge {
        field: &'static str,
        bytes: usize,
        limit: usize,
    },
    #[error("header field `{field}` = {value} is over the limit {limit}")]
    Field {
        field: &'static str,
        value: u64,
        limit: u64,
    },
    #[error("payload section is not aligned for in-place access: {0}")]
    Align(String),
}

/// `n` rounded up to a multiple of 8.
pub fn pad8(n: usize) -> usize {
    n.div_ceil(8) * 8
}

/// Views `bytes` in place as a slice of `T` (alignment and length checked).
pub fn cast<T: bytemuck::Pod>(bytes: &[u8]) -> Result<&[T], PayloadError> {
    bytemuck::try_cast_slice(bytes).map_err(|e| PayloadError::Align(format!("{e:?}")))
}

/// Views `bytes` in place as a mutable slice of `T` (alignment and length checked).
pub fn cast_mut<T: bytemuck::Pod>(bytes: &mut [u8]) -> Result<&mut [T], PayloadError> {
    bytemuck::try_cast_slice_mut(bytes).map_err(|e| PayloadError::Align(format!("{e:?}")))
}

fn check_field(field: &'static str, value: u64, limit: u64) -> Result<usize, PayloadError> {
    if value > limit {
        return Err(PayloadError::Field {
            field,
            value,
            limit,
        });
    }
    usize::try_from(value).map_err(|_| PayloadError::Field {
        field,
        value,
        limit: usize::MAX as u64,
    })
}

/// Sections of a denoiser job: ᾱ (f64 × levels), timesteps (u64 × levels), x_start (f32 × x_dim),
/// cond (f32 × cond_dim).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChainLayout {
    pub alphas: Range<usize>,
    pub timesteps: Range<usize>,
    pub x_start: Range<usize>,
    pub cond: Range<usize>,
    pub total: usize,
}

impl ChainLayout {
    /// `x_values`: the noisy rows of the job's particles (x_rows × x_dim values).
    pub fn new(levels: usize, x_values: usize, cond_dim: usize) -> Self {
        let a = 0..levels * 8;
        let t = a.end..a.end + levels * 8;
        let x = t.end..t.end + x_values * 4;
        let c0 = pad8(x.end);
        let c = c0..c0 + cond_dim * 4;
        let total = pad8(c.end);
        Self {
            alphas: a,
            timesteps: t,
            x_start: x,
            cond: c,
            total,
        }
    }

    /// The layout a received header implies, with every size checked against the limits first
    /// (so a corrupt header cannot make the worker compute absurd sizes).
    #[allow(clippy::too_many_arguments)]
    pub fn checked(
        levels: u64,
        x_rows: u64,
        x_dim: u64,
        cond_dim: u64,
        max_levels: u64,
        max_dim: u64,
        payload_len: usize,
    ) -> Result<Self, PayloadError> {
        let levels = check_field("levels", levels, max_levels)?;
        check_field("x_dim", x_dim, max_dim)?;
        let cd = check_field("cond_dim", cond_dim, max_dim)?;
        let xv = check_field("x_rows·x_dim", x_rows.saturating_mul(x_dim), max_dim)?;
        let l = Self::new(levels, xv, cd);
        if l.total != payload_len {
            return Err(PayloadError::Length {
                expected: l.total,
                got: payload_len,
            });
        }
        Ok(l)
    }
}

/// Sections of an evaluator job: context bytes, xs (f32 × nx·x_dim), ks (f32 × nk·k_dim).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PairLayout {
    pub ctx: Range<usize>,
    pub xs: Range<usize>,
    pub ks: Range<usize>,
    pub total: usize,
}

impl PairLayout {
    pub fn new(ctx_len: usize, x_values: usize, k_values: usize) -> Self {
        let ctx = 0..ctx_len;
        let x0 = pad8(ctx.end);
        let xs = x0..x0 + x_values * 4;
        let k0 = pad8(xs.end);
        let ks = k0..k0 + k_values * 4;
        let total = pad8(ks.end);
        Self { ctx, xs, ks, total }
    }

    /// Checked counterpart of [`PairLayout::new`] for a received header.
    #[allow(clippy::too_many_arguments)]
    pub fn checked(
        ctx_len: u64,
        nx: u64,
        x_dim: u64,
        nk: u64,
        k_dim: u64,
        max_ctx: u64,
        max_values: u64,
        payload_len: usize,
    ) -> Result<Self, PayloadError> {
        let c = check_field("ctx_len", ctx_len, max_ctx)?;
        let xv = check_field("nx·x_dim", nx.saturating_mul(x_dim), max_values)?;
        let kv = check_field("nk·k_dim", nk.saturating_mul(k_dim), max_values)?;
        check_field("nx·nk", nx.saturating_mul(nk), max_values)?;
        let l = Self::new(c, xv, kv);
        if l.total != payload_len {
            return Err(PayloadError::Length {
                expected: l.total,
                got: payload_len,
            });
        }
        Ok(l)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sections_are_aligned_and_disjoint() {
        let l = ChainLayout::new(26, 3, 5);
        assert_eq!(l.alphas, 0..208);
        assert_eq!(l.timesteps, 208..416);
        assert_eq!(l.x_start, 416..428);
        assert_eq!(l.cond.start % 8, 0);
        assert!(l.cond.start >= l.x_start.end);
        assert_eq!(l.total % 8, 0);
        let p = PairLayout::new(13, 7, 4);
        assert_eq!(p.xs.start, 16);
        assert_eq!(p.ks.start % 8, 0);
        assert!(p.ks.start >= p.xs.end);
    }

    #[test]
    fn checked_refuses_sizes_over_limits_and_bad_lengths() {
        assert!(matches!(
            ChainLayout::checked(26, 1, 1 << 40, 0, 100, 4096, 0),
            Err(PayloadError::Field { field: "x_dim", .. })
        ));
        let l = ChainLayout::new(26, 2, 0);
        assert!(matches!(
            ChainLayout::checked(26, 1, 2, 0, 100, 4096, l.total + 8),
            Err(PayloadError::Length { .. })
        ));
        assert!(ChainLayout::checked(26, 1, 2, 0, 100, 4096, l.total).is_ok());
        assert!(matches!(
            ChainLayout::checked(26, 1 << 40, 2, 0, 100, 4096, l.total),
            Err(PayloadError::Field {
                field: "x_rows·x_dim",
                ..
            })
        ));
        let l3 = ChainLayout::new(26, 3 * 2, 0);
        assert!(ChainLayout::checked(26, 3, 2, 0, 100, 4096, l3.total).is_ok());
        assert!(matches!(
            PairLayout::checked(0, 1 << 20, 1 << 20, 1, 1, 10, 1 << 30, 0),
            Err(PayloadError::Field {
                field: "nx·x_dim",
                ..
            })
        ));
    }

    #[test]
    fn cast_checks_alignment() {
        let v = [0u64; 4];
        let bytes: &[u8] = bytemuck::cast_slice(&v);
        assert_eq!(cast::<f32>(&bytes[..16]).map(|s| s.len()), Ok(4));
        assert!(cast::<f64>(&bytes[4..12]).is_err());
    }
}
