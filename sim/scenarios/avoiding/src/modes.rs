//! D3IL's behaviour modes of Avoiding and the mode entropy.
//!
//! A path passes each obstacle level left or right of each obstacle: level 1 (y = −0.1, one
//! obstacle) has 2 gaps, level 2 (y = 0.08, two) has 3 and level 3 (y = 0.26, three) has 4, so
//! 2·3·4 = 24 modes. The gap of a level is read where the current position first reaches the
//! level's y. D3IL's behaviour entropy is the entropy of the mode distribution of successful
//! rollouts in base 24: H = −Σ_m p(m) log₂₄ p(m) ∈ [0, 1] (1 = all 24 modes equally often).

use crate::env::OBSTACLES;

/// Obstacle levels (y) bottom to top.
pub const LEVEL_Y: [f64; 3] = [-0.1, 0.08, 0.26];
/// Number of gaps at each level.
pub const GAPS: [usize; 3] = [2, 3, 4];
/// Number of modes.
pub const N_MODES: usize = 24;

/// The gap (0 = leftmost) of a level at which a path passes at x.
pub fn gap_at(level: usize, x: f64) -> usize {
    let xs: Vec<f64> = OBSTACLES
        .iter()
        .filter(|o| (o.y - LEVEL_Y[level]).abs() < 1e-9)
        .map(|o| o.x)
        .collect();
    xs.iter().filter(|ox| x > **ox).count()
}

/// A mode as its three gaps, encoded as id = g1·12 + g2·4 + g3.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Mode(pub [usize; 3]);

impl Mode {
    pub fn id(&self) -> usize {
        self.0[0] * 12 + self.0[1] * 4 + self.0[2]
    }
    pub fn from_id(id: usize) -> Self {
        Self([id / 12, (id / 4) % 3, id % 4])
    }
    pub fn all() -> impl Iterator<Item = Mode> {
        (0..N_MODES).map(Mode::from_id)
    }
}

/// The mode of a path of current positions, or None when it does not reach the last level.
pub fn mode_of(path: &[[f64; 2]]) -> Option<Mode> {
    let mut gaps = [0usize; 3];
    for (level, g) in gaps.iter_mut().enumerate() {
        let p = path.iter().find(|p| p[1] >= LEVEL_Y[level])?;
        *g = gap_at(level, p[0]);
    }
    Some(Mode(gaps))
}

/// D3IL's behaviour entropy of `modes` (base 24); 0 for an empty list.
pub fn mode_entropy(modes: &[Mode]) -> f64 {
    if modes.is_empty() {
        return 0.0;
    }
    let mut counts = [0usize; N_MODES];
    for m in modes {
        counts[m.id()] += 1;
    }
    let n = modes.len() as f64;
    counts
        .iter()
        .filter(|c| **c > 0)
        .map(|c| {
            let p = *c as f64 / n;
            -p * p.ln()
        })
        .sum::<f64>()
        / (N_MODES as f64).ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_roundtrip_and_entropy_bounds() {
        for id in 0..N_MODES {
            assert_eq!(Mode::from_id(id).id(), id);
        }
        let all: Vec<Mode> = Mode::all().collect();
        assert!((mode_entropy(&all) - 1.0).abs() < 1e-12);
        assert_eq!(mode_entropy(&[Mode([1, 2, 3]); 5]), 0.0);
        let two = [Mode([0, 0, 0]), Mode([1, 1, 1])];
        assert!((mode_entropy(&two) - 2f64.ln() / 24f64.ln()).abs() < 1e-12);
    }

    #[test]
    fn gaps_follow_obstacle_positions() {
        assert_eq!(gap_at(0, 0.45), 0);
        assert_eq!(gap_at(0, 0.55), 1);
        assert_eq!(gap_at(1, 0.3), 0);
        assert_eq!(gap_at(1, 0.5), 1);
        assert_eq!(gap_at(1, 0.7), 2);
        assert_eq!(gap_at(2, 0.3), 0);
        assert_eq!(gap_at(2, 0.45), 1);
        assert_eq!(gap_at(2, 0.6), 2);
        assert_eq!(gap_at(2, 0.7), 3);
        let path = [
            [0.525, -0.28],
            [0.45, -0.1],
            [0.64, 0.08],
            [0.3, 0.26],
            [0.3, 0.4],
        ];
        assert_eq!(mode_of(&path), Some(Mode([0, 2, 0])));
        assert_eq!(mode_of(&path[..3]), None);
    }
}
