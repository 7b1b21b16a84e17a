//! Where a value sits on an ascending grid, for linear interpolation between neighbours:
//! the one search behind every interpolated table (a state-space or imported robot's
//! parameter sets, an imported robot's stations, a pose grid).

/// For ascending `grid` (two or more points) and `x` clamped to its ends: the index i of
/// the interval `[grid[i], grid[i+1]]` holding x and the position t ∈ [0, 1] in it, so that
/// a value is (1 − t)·v_i + t·v_{i+1}. At a grid point t is 0 (or 1 at the last).
pub fn bracket(grid: &[f64], x: f64) -> (usize, f64) {
    debug_assert!(grid.len() >= 2, "a bracket needs two grid points");
    let last = grid.len() - 1;
    let x = x.clamp(grid[0], grid[last]);
    let i = grid.partition_point(|&v| v <= x).clamp(1, last) - 1;
    let t = ((x - grid[i]) / (grid[i + 1] - grid[i])).clamp(0.0, 1.0);
    (i, t)
}

/// The two points of ascending `grid` (one or more) to blend at `x` (clamped to its ends)
/// and the weight t of the upper: (i, i, 0) at a grid point or on a one-point grid, so a
/// listed point is taken exactly rather than blended.
pub fn neighbours(grid: &[f64], x: f64) -> (usize, usize, f64) {
    if grid.len() == 1 {
        return (0, 0, 0.0);
    }
    let (i, t) = bracket(grid, x);
    if t == 0.0 {
        (i, i, 0.0)
    } else if t == 1.0 {
        (i + 1, i + 1, 0.0)
    } else {
        (i, i + 1, t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_intervals_and_ends() {
        let g = [0.0, 1.0, 3.0];
        assert_eq!(bracket(&g, 0.0), (0, 0.0));
        assert_eq!(bracket(&g, 1.0), (1, 0.0));
        assert_eq!(bracket(&g, 2.0), (1, 0.5));
        assert_eq!(bracket(&g, 3.0), (1, 1.0));
        assert_eq!(bracket(&g, -5.0), (0, 0.0));
        assert_eq!(bracket(&g, 9.0), (1, 1.0));
        assert_eq!(neighbours(&g, 1.0), (1, 1, 0.0));
        assert_eq!(neighbours(&g, 3.0), (2, 2, 0.0));
        assert_eq!(neighbours(&g, 2.0), (1, 2, 0.5));
        assert_eq!(neighbours(&[4.0], 7.0), (0, 0, 0.0));
    }
}
