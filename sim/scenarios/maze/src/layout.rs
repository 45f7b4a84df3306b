//! Maze layouts and scenario files (D4RL maze2d layout strings, DESIGN §5).
//!
//! Geometry convention: the layout's row `r` (top to bottom) and column `c` is the unit square
//! centred at (x, y) = (c, r), i.e. [c − ½, c + ½] × [r − ½, r + ½] (metres). D4RL places cell
//! (i, j) at (i, j); we swap to x = column so that plots read like the layout (y grows downwards).

use std::collections::VecDeque;
use std::path::Path;

use serde::Deserialize;

use crate::error::LayoutError;

/// A scenario file: `name`, `max_steps` and the `layout` rows.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ScenarioFile {
    name: String,
    /// Episode limit in env steps (D4RL v1: umaze 300, medium 600, large 800).
    max_steps: usize,
    layout: Vec<toml::Spanned<String>>,
}

/// A validated maze: an enclosed grid of unit wall cells with one goal cell.
#[derive(Debug, Clone, PartialEq)]
pub struct Maze {
    pub name: String,
    pub rows: usize,
    pub cols: usize,
    /// Row-major rows × cols; true = wall.
    wall: Vec<bool>,
    /// Goal cell (row, col).
    pub goal_cell: (usize, usize),
    /// Episode limit in env steps.
    pub max_steps: usize,
}

/// 1-based (line, column) of byte `offset` in `src`.
fn line_col(src: &str, offset: usize) -> (usize, usize) {
    let before = &src[..offset.min(src.len())];
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, column)
}

impl Maze {
    /// Reads a scenario file.
    pub fn from_file(path: &Path) -> Result<Self, LayoutError> {
        let src = std::fs::read_to_string(path).map_err(|e| LayoutError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::from_toml(&src)
    }

    /// Parses a scenario file's text; layout errors carry the file's line and column.
    pub fn from_toml(src: &str) -> Result<Self, LayoutError> {
        let file: ScenarioFile = toml::from_str(src).map_err(|e| {
            let line_col = e
                .span()
                .map(|s| {
                    let (l, c) = line_col(src, s.start);
                    format!("line {l}, column {c}")
                })
                .unwrap_or_else(|| "position unknown".into());
            LayoutError::Toml {
                line_col,
                message: e.message().to_string(),
            }
        })?;
        if file.max_steps == 0 || file.max_steps > 100_000 {
            return Err(LayoutError::OutOfRange {
                field: "max_steps",
                value: file.max_steps as f64,
                min: 1.0,
                max: 100_000.0,
            });
        }
        // Position of each row's first character in the file: after the opening quote.
        let rows: Vec<(String, usize)> = file
            .layout
            .iter()
            .map(|s| (s.get_ref().clone(), s.span().start + 1))
            .collect();
        let pos = |row: usize, col: usize| line_col(src, rows[row].1 + col);
        Self::build(file.name, file.max_steps, &rows, &pos)
    }

    /// Builds a maze from layout rows (no file; positions are the layout's own rows/columns).
    pub fn from_rows(name: &str, max_steps: usize, rows: &[&str]) -> Result<Self, LayoutError> {
        let owned: Vec<(String, usize)> = rows.iter().map(|r| (r.to_string(), 0)).collect();
        Self::build(name.into(), max_steps, &owned, &|r, c| (r + 1, c + 1))
    }

    fn build(
        name: String,
        max_steps: usize,
        rows: &[(String, usize)],
        pos: &dyn Fn(usize, usize) -> (usize, usize),
    ) -> Result<Self, LayoutError> {
        let Some(first) = rows.first() else {
            return Err(LayoutError::Empty);
        };
        let cols = first.0.chars().count();
        if cols == 0 {
            return Err(LayoutError::Empty);
        }
        let mut wall = Vec::with_capacity(rows.len() * cols);
        let mut goal = None;
        for (r, (text, _)) in rows.iter().enumerate() {
            let n = text.chars().count();
            if n != cols {
                let (line, column) = pos(r, 0);
                return Err(LayoutError::RaggedRow {
                    line,
                    column,
                    row: r + 1,
                    expected: cols,
                    got: n,
                });
            }
            // Byte offsets of characters, for file positions (rows are ASCII when valid).
            for (c, (byte, ch)) in text.char_indices().enumerate() {
                let (line, column) = pos(r, byte);
                match ch {
                    '#' => wall.push(true),
                    'O' => wall.push(false),
                    'G' => {
                        if goal.is_some() {
                            return Err(LayoutError::SecondGoal {
                                line,
                                column,
                                row: r + 1,
                                col: c + 1,
                            });
                        }
                        goal = Some((r, c));
                        wall.push(false);
                    }
                    _ => {
                        return Err(LayoutError::BadChar {
                            line,
                            column,
                            row: r + 1,
                            col: c + 1,
                            ch,
                        });
                    }
                }
                let border = r == 0 || c == 0 || r + 1 == rows.len() || c + 1 == cols;
                if border && ch != '#' {
                    return Err(LayoutError::OpenBorder {
                        line,
                        column,
                        row: r + 1,
                        col: c + 1,
                    });
                }
            }
        }
        let goal_cell = goal.ok_or(LayoutError::NoGoal)?;
        let maze = Maze {
            name,
            rows: rows.len(),
            cols,
            wall,
            goal_cell,
            max_steps,
        };
        let dist = maze.cell_distances(goal_cell);
        for r in 0..maze.rows {
            for c in 0..maze.cols {
                if !maze.is_wall(r, c) && dist[r * maze.cols + c].is_none() {
                    let (line, column) = pos(r, c);
                    return Err(LayoutError::Disconnected {
                        line,
                        column,
                        row: r + 1,
                        col: c + 1,
                    });
                }
            }
        }
        Ok(maze)
    }

    /// Whether cell (row, col) is a wall; outside the grid counts as wall.
    pub fn is_wall(&self, r: usize, c: usize) -> bool {
        r >= self.rows || c >= self.cols || self.wall[r * self.cols + c]
    }

    /// Wall test with signed indices (outside the grid = wall).
    pub fn is_wall_i(&self, r: i64, c: i64) -> bool {
        r < 0 || c < 0 || self.is_wall(r as usize, c as usize)
    }

    /// Free cells (row, col), row-major.
    pub fn free_cells(&self) -> Vec<(usize, usize)> {
        (0..self.rows)
            .flat_map(|r| (0..self.cols).map(move |c| (r, c)))
            .filter(|&(r, c)| !self.is_wall(r, c))
            .collect()
    }

    /// Centre (x, y) = (col, row) of a cell.
    pub fn cell_center(cell: (usize, usize)) -> [f64; 2] {
        [cell.1 as f64, cell.0 as f64]
    }

    /// The cell containing point p (nearest centre).
    pub fn cell_of(p: [f64; 2]) -> (i64, i64) {
        (p[1].round() as i64, p[0].round() as i64)
    }

    /// The evaluation goal: the centre of the `G` cell.
    pub fn goal(&self) -> [f64; 2] {
        Self::cell_center(self.goal_cell)
    }

    /// 4-connected free neighbours of a free cell.
    pub fn neighbours(&self, (r, c): (usize, usize)) -> Vec<(usize, usize)> {
        let mut out = Vec::with_capacity(4);
        let cand = [
            (r.wrapping_sub(1), c),
            (r + 1, c),
            (r, c.wrapping_sub(1)),
            (r, c + 1),
        ];
        for (nr, nc) in cand {
            if !self.is_wall(nr, nc) {
                out.push((nr, nc));
            }
        }
        out
    }

    /// BFS distances (in cells) from `from` to every cell; None for walls / unreachable.
    pub fn cell_distances(&self, from: (usize, usize)) -> Vec<Option<usize>> {
        let mut dist = vec![None; self.rows * self.cols];
        if self.is_wall(from.0, from.1) {
            return dist;
        }
        let mut queue = VecDeque::from([from]);
        dist[from.0 * self.cols + from.1] = Some(0);
        while let Some(cell) = queue.pop_front() {
            let d = dist[cell.0 * self.cols + cell.1].unwrap_or(0);
            for n in self.neighbours(cell) {
                let slot = &mut dist[n.0 * self.cols + n.1];
                if slot.is_none() {
                    *slot = Some(d + 1);
                    queue.push_back(n);
                }
            }
        }
        dist
    }

    /// The three D4RL layouts shipped in `layouts/`, by name.
    pub fn builtin(name: &str) -> Option<Result<Self, LayoutError>> {
        let src = match name {
            "umaze" => include_str!("../layouts/umaze.toml"),
            "medium" => include_str!("../layouts/medium.toml"),
            "large" => include_str!("../layouts/large.toml"),
            _ => return None,
        };
        Some(Self::from_toml(src))
    }

    /// A built-in name or a path to a scenario file.
    pub fn load(name_or_path: &str) -> Result<Self, LayoutError> {
        match Self::builtin(name_or_path) {
            Some(m) => m,
            None => Self::from_file(Path::new(name_or_path)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_layouts_parse() {
        for (name, free, goal) in [
            ("umaze", 7, (1, 1)),
            ("medium", 26, (6, 6)),
            ("large", 46, (7, 9)),
        ] {
            let m = Maze::builtin(name).and_then(Result::ok);
            let Some(m) = m else {
                panic!("{name} did not parse")
            };
            assert_eq!(m.free_cells().len(), free, "{name}");
            assert_eq!(m.goal_cell, goal, "{name}");
        }
    }

    #[test]
    fn malformed_layout_reports_file_line_and_column() {
        let src = "name = \"x\"\nmax_steps = 10\nlayout = [\n  \"#####\",\n  \"#GOx#\",\n  \"#####\",\n]\n";
        let err = Maze::from_toml(src).err();
        // 'x' is on file line 5; the row string starts at column 4 (after `  "`), x is its 4th char.
        assert_eq!(
            err,
            Some(LayoutError::BadChar {
                line: 5,
                column: 7,
                row: 2,
                col: 4,
                ch: 'x'
            })
        );
        let ragged = "name = \"x\"\nmax_steps = 10\nlayout = [\"#####\", \"#GO#\", \"#####\"]\n";
        assert!(matches!(
            Maze::from_toml(ragged),
            Err(LayoutError::RaggedRow {
                line: 3,
                column: 21,
                row: 2,
                expected: 5,
                got: 4
            })
        ));
        let open = Maze::from_rows("o", 10, &["#####", "#GOOO", "#####"]);
        assert!(matches!(
            open,
            Err(LayoutError::OpenBorder { row: 2, col: 5, .. })
        ));
        let split = Maze::from_rows("s", 10, &["#####", "#G#O#", "#####"]);
        assert!(matches!(
            split,
            Err(LayoutError::Disconnected { row: 2, col: 4, .. })
        ));
        let unknown = Maze::from_toml("name = \"x\"\nmax_steps = 1\nlayout = [\"###\"]\nfoo = 1\n");
        assert!(
            matches!(unknown, Err(LayoutError::Toml { .. })),
            "{unknown:?}"
        );
        assert!(matches!(
            Maze::from_rows("n", 10, &["###", "#O#", "###"]),
            Err(LayoutError::NoGoal)
        ));
    }
}
