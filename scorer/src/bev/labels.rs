//! The six BEV classes, the settings that define them, and a sample's label raster.

use super::BevGrid;

/// The BEV classes of NRSeg, in channel order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BevClass {
    /// Road surface a car may drive on.
    Drivable = 0,
    /// Zebra crossings.
    PedCrossing = 1,
    /// Sidewalks.
    Walkway = 2,
    /// Stop lines.
    StopLine = 3,
    /// Car parks.
    Carpark = 4,
    /// Road and lane dividers.
    Divider = 5,
}

impl BevClass {
    /// All classes in channel order.
    pub const ALL: [BevClass; 6] = [
        BevClass::Drivable,
        BevClass::PedCrossing,
        BevClass::Walkway,
        BevClass::StopLine,
        BevClass::Carpark,
        BevClass::Divider,
    ];

    /// The channel index.
    pub fn index(self) -> usize {
        self as usize
    }

    /// The bit of this class in a packed cell.
    pub fn bit(self) -> u8 {
        1 << (self as u8)
    }

    /// The snake_case name used in files and settings.
    pub fn name(self) -> &'static str {
        match self {
            BevClass::Drivable => "drivable",
            BevClass::PedCrossing => "ped_crossing",
            BevClass::Walkway => "walkway",
            BevClass::StopLine => "stop_line",
            BevClass::Carpark => "carpark",
            BevClass::Divider => "divider",
        }
    }

    /// The class of a snake_case name.
    pub fn from_name(name: &str) -> Option<BevClass> {
        BevClass::ALL.into_iter().find(|c| c.name() == name)
    }
}

/// Which map layers make up the drivable class. NRSeg fills `road_segment` ∪ `lane`; BEVFusion
/// uses `drivable_area`. The choice moves drivable IoU by several points, so it is recorded with
/// every output.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "snake_case")]
pub enum DrivableSource {
    /// `road_segment` ∪ `lane` polygons (NRSeg, LSS).
    #[default]
    RoadSegmentLane,
    /// `drivable_area` polygons (BEVFusion).
    DrivableArea,
}

/// Which cells a map polygon or line fills. Both use the grid's cell centres
/// ([`BevGrid`]: cell `k` centred at `lo + k res`, the devkit's canvas pixels).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "snake_case")]
pub enum RasterRule {
    /// The cells of nuscenes-devkit's `get_map_mask` (`map_expansion/map_api.py`): vertices
    /// rounded to cells, polygons filled with their boundary cells (`cv2.fillPoly`), lines
    /// truncated to cells and drawn `cv2.polylines(thickness=2)`. What published BEV mIoU
    /// figures are measured on. See [`crate::bev::devkit`].
    #[default]
    Devkit,
    /// The NRSeg release's cells: LSS's `get_local_map` (polygon exteriors only, holes filled;
    /// every vertex rounded, dividers included) drawn with `cv2.fillPoly` and 2-pixel
    /// `cv2.polylines`, the labels the paper's numbers were measured on. See
    /// [`crate::bev::local_map`].
    Release,
    /// A cell belongs to a polygon when its centre is inside (exact vertices, half-open
    /// edges), to a line when its centre lies within half the divider width of it. About 6 %
    /// fewer drivable cells than the devkit, and thin classes (stop lines, crossings, dividers)
    /// differ most.
    Centre,
}

impl RasterRule {
    /// The rule of label records written before the rule was recorded.
    fn legacy() -> Self {
        RasterRule::Centre
    }
}

/// Everything that defines a label raster; recorded with every output built from it.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LabelSettings {
    /// Extent and resolution.
    pub grid: BevGrid,
    /// Definition of drivable.
    pub drivable: DrivableSource,
    /// Under [`RasterRule::Centre`], divider polylines are drawn this many cells wide (the
    /// devkit rule always draws OpenCV's 2-pixel lines).
    pub divider_width_cells: f64,
    /// Which cells a polygon or line fills (absent in records older than the setting, which
    /// were made with [`RasterRule::Centre`]).
    #[serde(default = "RasterRule::legacy")]
    pub raster: RasterRule,
}

impl Default for LabelSettings {
    fn default() -> Self {
        LabelSettings {
            grid: BevGrid::default(),
            drivable: DrivableSource::default(),
            divider_width_cells: 2.0,
            raster: RasterRule::default(),
        }
    }
}

/// Widest divider line a recorded setting may ask for, cells.
pub const MAX_DIVIDER_WIDTH_CELLS: f64 = 64.0;

impl LabelSettings {
    /// Checks settings read back from a file ([`BevGrid::check`], a divider width of more
    /// than 0 and at most [`MAX_DIVIDER_WIDTH_CELLS`] cells).
    pub fn check(&self) -> Result<(), String> {
        self.grid.check()?;
        let w = self.divider_width_cells;
        if !(w > 0.0 && w <= MAX_DIVIDER_WIDTH_CELLS) {
            return Err(format!("divider width {w} cells: must be more than 0 and at most {MAX_DIVIDER_WIDTH_CELLS}"));
        }
        Ok(())
    }
}

/// A sample's labels: one byte per cell, bit `c` set when the cell belongs to class `c`
/// (row-major, `grid.size` x `grid.size`, rows = ego x). One extra zero byte at the end serves
/// as the target of out-of-grid lookups, so projection loops need no branch.
#[derive(Debug, Clone, PartialEq)]
pub struct BevLabels {
    /// The grid the cells are on.
    pub grid: BevGrid,
    cells: Vec<u8>,
}

impl BevLabels {
    /// All-empty labels on `grid`.
    pub fn empty(grid: BevGrid) -> Self {
        BevLabels { grid, cells: vec![0; grid.size * grid.size + 1] }
    }

    /// Labels from packed cells (`grid.size²` bytes).
    pub fn from_packed(grid: BevGrid, mut packed: Vec<u8>) -> Option<Self> {
        (packed.len() == grid.size * grid.size).then(|| {
            packed.push(0);
            BevLabels { grid, cells: packed }
        })
    }

    /// The packed cells, row-major, without the trailing sentinel.
    pub fn packed(&self) -> &[u8] {
        &self.cells[..self.cells.len() - 1]
    }

    /// Mutable packed cells, row-major, without the trailing sentinel.
    pub fn packed_mut(&mut self) -> &mut [u8] {
        let n = self.cells.len() - 1;
        &mut self.cells[..n]
    }

    /// Packed cells with the zero sentinel at index `size²`.
    pub fn with_sentinel(&self) -> &[u8] {
        &self.cells
    }

    /// Whether cell (`row`, `col`) has class `c`.
    pub fn get(&self, row: usize, col: usize, c: BevClass) -> bool {
        self.cells[row * self.grid.size + col] & c.bit() != 0
    }

    /// One class as a 0/1 channel, row-major.
    pub fn channel(&self, c: BevClass) -> Vec<u8> {
        self.packed().iter().map(|&b| u8::from(b & c.bit() != 0)).collect()
    }

    /// Number of cells of class `c`.
    pub fn count(&self, c: BevClass) -> usize {
        self.packed().iter().filter(|&&b| b & c.bit() != 0).count()
    }
}
