//! Metrics of the Donut experiments.

use crate::donut::geometry::dist;

/// Symmetric Chamfer distance between point sets a and b (mean nearest-neighbour distance from a
/// to b plus from b to a). 0 for identical sets; ∞ if one set is empty and the other is not.
pub fn chamfer(a: &[[f64; 2]], b: &[[f64; 2]]) -> f64 {
    if a.is_empty() && b.is_empty() {
        return 0.0;
    }
    if a.is_empty() || b.is_empty() {
        return f64::INFINITY;
    }
    let one_way = |from: &[[f64; 2]], to: &[[f64; 2]]| {
        from.iter()
            .map(|p| {
                to.iter()
                    .map(|q| dist(*p, *q))
                    .fold(f64::INFINITY, f64::min)
            })
            .sum::<f64>()
            / from.len() as f64
    };
    one_way(a, b) + one_way(b, a)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chamfer_closed_forms() {
        let a = [[0.0, 0.0], [1.0, 0.0]];
        assert_eq!(chamfer(&a, &a), 0.0);
        let b = [[0.0, 1.0], [1.0, 1.0]];
        assert!((chamfer(&a, &b) - 2.0).abs() < 1e-12);
        assert!(chamfer(&a, &[]).is_infinite());
    }
}
