//! Routes on the cell graph: every simple path within `slack` cells of the shortest, so that
//! demonstrations take different routes where the maze has them (the planner must be multimodal).

use crate::layout::Maze;

/// Upper bound on enumerated routes per (start, goal) pair (large mazes with wide open areas).
pub const MAX_ROUTES: usize = 512;

/// All simple 4-connected paths from `from` to `to` (both included) with at most
/// shortest + `slack` moves, up to [`MAX_ROUTES`] of them. Empty if `to` is unreachable.
pub fn near_shortest_routes(
    maze: &Maze,
    from: (usize, usize),
    to: (usize, usize),
    slack: usize,
) -> Vec<Vec<(usize, usize)>> {
    let dist = maze.cell_distances(to);
    let Some(shortest) = dist[from.0 * maze.cols + from.1] else {
        return Vec::new();
    };
    let bound = shortest + slack;
    let mut out = Vec::new();
    let mut path = vec![from];
    let mut on_path = vec![false; maze.rows * maze.cols];
    on_path[from.0 * maze.cols + from.1] = true;
    dfs(maze, &dist, to, bound, &mut path, &mut on_path, &mut out);
    out
}

fn dfs(
    maze: &Maze,
    dist: &[Option<usize>],
    to: (usize, usize),
    bound: usize,
    path: &mut Vec<(usize, usize)>,
    on_path: &mut [bool],
    out: &mut Vec<Vec<(usize, usize)>>,
) {
    if out.len() >= MAX_ROUTES {
        return;
    }
    let here = path[path.len() - 1];
    if here == to {
        out.push(path.clone());
        return;
    }
    for n in maze.neighbours(here) {
        let idx = n.0 * maze.cols + n.1;
        let Some(d) = dist[idx] else { continue };
        // Moves so far (path.len()) + this one + the rest must stay within the bound.
        if on_path[idx] || path.len() + d > bound {
            continue;
        }
        on_path[idx] = true;
        path.push(n);
        dfs(maze, dist, to, bound, path, on_path, out);
        path.pop();
        on_path[idx] = false;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn medium_maze_loop_gives_two_equally_short_routes() {
        let m = match Maze::builtin("medium") {
            Some(Ok(m)) => m,
            other => panic!("{other:?}"),
        };
        // Around the loop of the medium maze: down the left side or across the top of it.
        let routes = near_shortest_routes(&m, (3, 2), (6, 3), 0);
        assert_eq!(routes.len(), 2, "{routes:?}");
        assert!(routes.iter().all(|r| r.len() == 7));
        assert!(routes.iter().any(|r| r.contains(&(4, 1))));
        assert!(routes.iter().any(|r| r.contains(&(4, 4))));
        // Slack adds longer detours, never shorter paths; every step is a move to a neighbour.
        let more = near_shortest_routes(&m, (3, 2), (6, 3), 2);
        assert!(more.len() >= routes.len());
        for r in &more {
            for w in r.windows(2) {
                assert!(m.neighbours(w[0]).contains(&w[1]));
            }
        }
        // U-maze: a corridor, one route.
        let u = match Maze::builtin("umaze") {
            Some(Ok(m)) => m,
            other => panic!("{other:?}"),
        };
        assert_eq!(near_shortest_routes(&u, (3, 1), (1, 1), 2).len(), 1);
    }
}
