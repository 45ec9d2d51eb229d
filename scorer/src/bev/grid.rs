//! The BEV grid: which cell a ground point falls in.

use nalgebra::{Point2, Vector2};

/// A square grid over the ego frame. Cell `k` along an axis is centred at `lo + k * resolution`
/// and covers points that round to it: `k = round((p - lo) / resolution)` (the LSS label
/// convention, FACTS.md section 2). Rows index ego x (forward; the last row is the front),
/// columns ego y (left).
///
/// ```
/// use nalgebra::Point2;
/// use pgcm::bev::BevGrid;
/// let g = BevGrid::default();
/// assert_eq!(g.size, 200);
/// // 10 m ahead and 2 m to the left: row round(60 / 0.5) = 120, col round(52 / 0.5) = 104.
/// assert_eq!(g.cell(Point2::new(10.0, 2.0)), Some((120, 104)));
/// assert_eq!(g.cell(Point2::new(60.0, 0.0)), None);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BevGrid {
    /// Coordinate of the centre of cell 0 on both axes, metres (default -50).
    pub lo: f64,
    /// Cell size, metres (default 0.5).
    pub resolution: f64,
    /// Cells per side (default 200).
    pub size: usize,
}

impl Default for BevGrid {
    fn default() -> Self {
        BevGrid { lo: -50.0, resolution: 0.5, size: 200 }
    }
}

/// Fewest metres `--bev-range` may give the label grid on each side of the ego.
pub const MIN_RANGE_M: f64 = 5.0;
/// Most metres the label grid may reach on each side of the ego (`--bev-range`).
pub const MAX_RANGE_M: f64 = 200.0;
/// Finest cell size, metres (`--bev-resolution`).
pub const MIN_RESOLUTION_M: f64 = 0.05;
/// Coarsest cell size, metres (`--bev-resolution`).
pub const MAX_RESOLUTION_M: f64 = 5.0;
/// Most cells per side: [`MAX_RANGE_M`] both ways at [`MIN_RESOLUTION_M`]. A recorded size of
/// 1e9 asked for an exabyte and aborted.
pub const MAX_CELLS: usize = 8000;

impl BevGrid {
    /// Checks a grid the flags did not make (one read back from a manifest, a checkpoint or a
    /// label directory) against the bounds the flags have: a cell size of
    /// [`MIN_RESOLUTION_M`] to [`MAX_RESOLUTION_M`], 2 to [`MAX_CELLS`] cells a side, all of
    /// them within [`MAX_RANGE_M`] of the ego.
    ///
    /// ```
    /// use pgcm::bev::BevGrid;
    /// assert!(BevGrid::default().check().is_ok());
    /// assert!(BevGrid { size: 1_000_000_000, ..BevGrid::default() }.check().is_err());
    /// assert!(BevGrid { resolution: 0.0, ..BevGrid::default() }.check().is_err());
    /// assert!(BevGrid { lo: -1e300, ..BevGrid::default() }.check().is_err());
    /// ```
    pub fn check(&self) -> Result<(), String> {
        let BevGrid { lo, resolution, size } = *self;
        if !(MIN_RESOLUTION_M..=MAX_RESOLUTION_M).contains(&resolution) {
            return Err(format!(
                "BEV grid resolution {resolution} m: must lie in {MIN_RESOLUTION_M} to {MAX_RESOLUTION_M} m"
            ));
        }
        if !(2..=MAX_CELLS).contains(&size) {
            return Err(format!("BEV grid of {size} cells a side: must be 2 to {MAX_CELLS}"));
        }
        let (a, b) = self.extent();
        let reach = MAX_RANGE_M + resolution;
        if !(lo.is_finite() && a >= -reach && b <= reach) {
            return Err(format!(
                "BEV grid from {a} m to {b} m: must lie within {MAX_RANGE_M} m of the ego (lo {lo}, {size} cells of \
                 {resolution} m)"
            ));
        }
        Ok(())
    }

    /// A grid covering `[-half_range, half_range)` at `resolution`.
    pub fn square(half_range: f64, resolution: f64) -> Self {
        BevGrid { lo: -half_range, resolution, size: (2.0 * half_range / resolution).round() as usize }
    }

    /// Continuous cell coordinates of an ego-frame point: the cell centres are the integers.
    pub fn continuous(&self, p: Point2<f64>) -> Point2<f64> {
        (p - Vector2::repeat(self.lo)) / self.resolution
    }

    /// The ego-frame centre of cell (`row`, `col`).
    pub fn centre(&self, row: usize, col: usize) -> Point2<f64> {
        Point2::new(self.lo + row as f64 * self.resolution, self.lo + col as f64 * self.resolution)
    }

    /// The (row, col) cell containing an ego-frame point, if inside the grid.
    pub fn cell(&self, p: Point2<f64>) -> Option<(usize, usize)> {
        let q = self.continuous(p);
        let (r, c) = ((q.x + 0.5).floor(), (q.y + 0.5).floor());
        let n = self.size as f64;
        (r >= 0.0 && r < n && c >= 0.0 && c < n).then_some((r as usize, c as usize))
    }

    /// The nominal label range on each axis, `[lo, lo + size * res)` (-50..50 m by default):
    /// what "beyond the label range" means for M_o. The cells themselves, centred on
    /// `lo + k res`, cover [`BevGrid::extent`], half a cell lower.
    pub fn range(&self) -> (f64, f64) {
        (self.lo, self.lo + self.size as f64 * self.resolution)
    }

    /// The range the cells cover on each axis: `[lo - res/2, lo + (size - 1/2) res)`.
    pub fn extent(&self) -> (f64, f64) {
        (self.lo - 0.5 * self.resolution, self.lo + (self.size as f64 - 0.5) * self.resolution)
    }

    /// Radius of the smallest circle around the ego origin that holds the whole grid, metres.
    pub fn reach(&self) -> f64 {
        let (lo, hi) = self.extent();
        let m = lo.abs().max(hi.abs());
        (2.0 * m * m).sqrt()
    }
}
