//! How often BEV classes overlap in a dataset's labels, so HLSE clusters can be chosen from
//! data: pairwise overlap counts, which pairs are (nearly) exclusive, and the maximal groups
//! of classes that are pairwise exclusive.
//!
//! The statistics keep a histogram of the per-cell label *pattern* (the set of classes a cell
//! carries, as a `C`-bit mask); every count in the report is a sum over that histogram, so one
//! pass over the labels answers questions about any group of classes.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::Serialize;
use tch::{Kind, Tensor};

/// The most classes a histogram of `2^C` patterns is kept for.
pub const MAX_CLASSES: usize = 16;

/// Default `max_overlap`: a pair is exclusive when at most 1 % of the smaller class's cells
/// carry the other class too.
pub const DEFAULT_MAX_OVERLAP: f64 = 0.01;

/// Labels the statistics cannot read.
#[derive(Debug, thiserror::Error)]
pub enum LabelStatsError {
    /// Too few or too many classes.
    #[error("label statistics need 1 to {MAX_CLASSES} classes, got {0}")]
    Classes(usize),
    /// A grid that is not `[C, H, W]` with the expected `C`.
    #[error("label grid has shape {actual:?}, expected [{expected}, H, W]")]
    Shape {
        /// The expected number of classes.
        expected: usize,
        /// The grid's shape.
        actual: Vec<i64>,
    },
    /// A `.npy` file that libtorch's reader rejects.
    #[error("{}: not a readable .npy file: {message}", path.display())]
    Npy {
        /// The file.
        path: PathBuf,
        /// The reader's complaint.
        message: String,
    },
    /// A `.npy` file of another dtype than `u1` / `b1`.
    #[error("{}: label rasters must be uint8 or bool, found {kind}", path.display())]
    Dtype {
        /// The file.
        path: PathBuf,
        /// The dtype found, as libtorch names it.
        kind: String,
    },
    /// A directory that cannot be listed.
    #[error("cannot list {}: {source}", path.display())]
    Io {
        /// The directory.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// A directory without `.npy` files.
    #[error("no .npy label rasters in {}", .0.display())]
    Empty(PathBuf),
    /// A `max_overlap` outside `[0, 1]`.
    #[error("max_overlap = {0} is outside [0, 1]")]
    MaxOverlap(f64),
}

/// The statistics accumulated over label grids `[C, H, W]` (a cell carries class `c` where
/// its value is non-zero).
///
/// ```
/// use nrseg::label_stats::LabelStats;
/// use tch::Tensor;
///
/// // Two classes on 1 x 3 cells: a = [1, 1, 0], b = [0, 1, 1]; they share one cell.
/// let grid = Tensor::from_slice(&[1_u8, 1, 0, 0, 1, 1]).view([2, 1, 3]);
/// let mut stats = LabelStats::new(vec!["a".into(), "b".into()]).unwrap();
/// stats.add(&grid).unwrap();
/// assert_eq!(stats.class_cells(0), 2);
/// assert_eq!(stats.overlap(0, 1), 1);
/// ```
#[derive(Debug, Clone)]
pub struct LabelStats {
    classes: Vec<String>,
    samples: u64,
    /// `patterns[m]`: cells whose set of classes is the bit mask `m`.
    patterns: Vec<u64>,
}

impl LabelStats {
    /// Empty statistics over the named classes (1 to [`MAX_CLASSES`]).
    pub fn new(classes: Vec<String>) -> Result<Self, LabelStatsError> {
        if classes.is_empty() || classes.len() > MAX_CLASSES {
            return Err(LabelStatsError::Classes(classes.len()));
        }
        let patterns = vec![0; 1 << classes.len()];
        Ok(Self { classes, samples: 0, patterns })
    }

    /// Adds one sample's labels `[C, H, W]` of any kind and device.
    pub fn add(&mut self, grid: &Tensor) -> Result<(), LabelStatsError> {
        let c = self.classes.len();
        let size = grid.size();
        if size.len() != 3 || size[0] != c as i64 {
            return Err(LabelStatsError::Shape { expected: c, actual: size });
        }
        let bits: Vec<i64> = (0..c).map(|i| 1 << i).collect();
        let bits = Tensor::from_slice(&bits).to_device(grid.device()).view([-1, 1, 1]);
        let pattern = (grid.ne(0_i64).to_kind(Kind::Int64) * bits).sum_dim_intlist(0, false, Kind::Int64);
        let counts = pattern.flatten(0, -1).bincount::<Tensor>(None, 1 << c).to_device(tch::Device::Cpu);
        let counts = Vec::<i64>::try_from(&counts).expect("bincount of Int64 is Int64");
        for (total, n) in self.patterns.iter_mut().zip(counts) {
            *total += n as u64;
        }
        self.samples += 1;
        Ok(())
    }

    /// The class names.
    pub fn classes(&self) -> &[String] {
        &self.classes
    }

    /// Samples added.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Cells seen over all samples.
    pub fn cells(&self) -> u64 {
        self.patterns.iter().sum()
    }

    /// Cells that carry class `i`: `n_i`.
    pub fn class_cells(&self, i: usize) -> u64 {
        self.count(|m| m & (1 << i) != 0)
    }

    /// Cells that carry both classes `i` and `j`: `n_ij` (`n_ii = n_i`).
    pub fn overlap(&self, i: usize, j: usize) -> u64 {
        let both = (1 << i) | (1 << j);
        self.count(|m| m & both == both)
    }

    /// `n_ij / min(n_i, n_j)`: the share of the smaller class's cells that also carry the other
    /// (0 when either class never occurs).
    pub fn overlap_fraction(&self, i: usize, j: usize) -> f64 {
        let smaller = self.class_cells(i).min(self.class_cells(j));
        if smaller == 0 { 0.0 } else { self.overlap(i, j) as f64 / smaller as f64 }
    }

    fn count(&self, select: impl Fn(usize) -> bool) -> u64 {
        let selected = self.patterns.iter().enumerate().filter(|&(m, _)| select(m));
        selected.map(|(_, &n)| n).sum()
    }

    /// The report: a pair `(i, j)` is exclusive when `overlap_fraction(i, j) <= max_overlap`,
    /// and the exclusive groups are the maximal sets of pairwise exclusive classes (the maximal
    /// cliques of the exclusivity graph; a class exclusive with no other is a group of one).
    pub fn report(&self, max_overlap: f64) -> Result<LabelStatsReport, LabelStatsError> {
        if !(0.0..=1.0).contains(&max_overlap) {
            return Err(LabelStatsError::MaxOverlap(max_overlap));
        }
        let c = self.classes.len();
        let cells = self.cells();
        let mut pairs = Vec::new();
        let mut adjacent = vec![0_u32; c];
        for i in 0..c {
            for j in i + 1..c {
                let fraction = self.overlap_fraction(i, j);
                let exclusive = fraction <= max_overlap;
                if exclusive {
                    adjacent[i] |= 1 << j;
                    adjacent[j] |= 1 << i;
                }
                pairs.push(PairOverlap {
                    classes: [self.classes[i].clone(), self.classes[j].clone()],
                    overlap_cells: self.overlap(i, j),
                    overlap_fraction: fraction,
                    exclusive,
                });
            }
        }
        let mut groups = maximal_cliques(&adjacent);
        groups.sort_by_key(|&g| (std::cmp::Reverse(g.count_ones()), members(g)));
        let exclusive_groups = groups.into_iter().map(|g| self.group(g as usize, cells)).collect();
        Ok(LabelStatsReport {
            classes: self.classes.clone(),
            samples: self.samples,
            cells,
            max_overlap,
            class_cells: (0..c).map(|i| self.class_cells(i)).collect(),
            cooccurrence: (0..c).map(|i| (0..c).map(|j| self.overlap(i, j)).collect()).collect(),
            pairs,
            exclusive_groups,
        })
    }

    fn group(&self, mask: usize, cells: u64) -> ExclusiveGroup {
        let member_cells = self.count(|m| m & mask != 0);
        let multi_label_cells = self.count(|m| (m & mask).count_ones() >= 2);
        let none_cells = cells - member_cells;
        let share = |n: u64, of: u64| if of == 0 { 0.0 } else { n as f64 / of as f64 };
        ExclusiveGroup {
            classes: members(mask as u32).into_iter().map(|i| self.classes[i].clone()).collect(),
            indices: members(mask as u32),
            multi_label_cells,
            multi_label_fraction: share(multi_label_cells, member_cells),
            none_cells,
            none_fraction: share(none_cells, cells),
        }
    }
}

/// The class indices in a bit mask, ascending.
fn members(mask: u32) -> Vec<usize> {
    (0..32).filter(|i| mask & (1 << i) != 0).collect()
}

/// Maximal cliques of the graph whose vertex `v` has neighbours `adjacent[v]` (Bron–Kerbosch;
/// at most [`MAX_CLASSES`] vertices).
fn maximal_cliques(adjacent: &[u32]) -> Vec<u32> {
    fn extend(clique: u32, mut candidates: u32, mut excluded: u32, adj: &[u32], out: &mut Vec<u32>) {
        if candidates == 0 && excluded == 0 {
            out.push(clique);
        }
        while candidates != 0 {
            let v = candidates.trailing_zeros() as usize;
            let bit = 1 << v;
            extend(clique | bit, candidates & adj[v], excluded & adj[v], adj, out);
            candidates &= !bit;
            excluded |= bit;
        }
    }
    let mut out = Vec::new();
    extend(0, (1 << adjacent.len()) - 1, 0, adjacent, &mut out);
    out
}

/// The overlap of one pair of classes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PairOverlap {
    /// The two classes.
    pub classes: [String; 2],
    /// `n_ij`: cells carrying both.
    pub overlap_cells: u64,
    /// `n_ij / min(n_i, n_j)`.
    pub overlap_fraction: f64,
    /// `overlap_fraction <= max_overlap`.
    pub exclusive: bool,
}

/// A maximal group of pairwise exclusive classes: a candidate HLSE cluster.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ExclusiveGroup {
    /// The member classes.
    pub classes: Vec<String>,
    /// Their channel indices, ascending.
    pub indices: Vec<usize>,
    /// Cells carrying two or more members (where a one-hot Dirichlet target is violated).
    pub multi_label_cells: u64,
    /// `multi_label_cells` over the cells carrying at least one member.
    pub multi_label_fraction: f64,
    /// Cells carrying no member: the cluster's none state.
    pub none_cells: u64,
    /// `none_cells` over all cells.
    pub none_fraction: f64,
}

/// The label statistics, printable as text (`Display`) and serialisable as JSON.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LabelStatsReport {
    /// Class names in channel order.
    pub classes: Vec<String>,
    /// Samples seen.
    pub samples: u64,
    /// Cells seen (samples x H x W).
    pub cells: u64,
    /// The exclusivity threshold on `overlap_fraction`.
    pub max_overlap: f64,
    /// `n_i` per class.
    pub class_cells: Vec<u64>,
    /// `n_ij`, `C x C`, with `n_i` on the diagonal.
    pub cooccurrence: Vec<Vec<u64>>,
    /// Every pair `i < j`.
    pub pairs: Vec<PairOverlap>,
    /// Maximal exclusive groups, largest first.
    pub exclusive_groups: Vec<ExclusiveGroup>,
}

impl fmt::Display for LabelStatsReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let share = |n: u64| {
            if self.cells == 0 { 0.0 } else { n as f64 / self.cells as f64 }
        };
        writeln!(
            f,
            "label statistics: {} samples, {} cells, exclusive when overlap <= {}",
            self.samples, self.cells, self.max_overlap
        )?;
        writeln!(f, "\n{:<16}{:>14}{:>10}", "class", "cells", "share")?;
        for (name, &n) in self.classes.iter().zip(&self.class_cells) {
            writeln!(f, "{name:<16}{n:>14}{:>10.4}", share(n))?;
        }
        writeln!(
            f,
            "\n{:<32}{:>14}{:>10}  (overlap = shared cells / cells of the smaller class)",
            "pair", "shared", "overlap"
        )?;
        for pair in &self.pairs {
            let name = format!("{} & {}", pair.classes[0], pair.classes[1]);
            let verdict = if pair.exclusive { "exclusive" } else { "overlapping" };
            writeln!(f, "{name:<32}{:>14}{:>10.4}  {verdict}", pair.overlap_cells, pair.overlap_fraction)?;
        }
        writeln!(f, "\nmaximal exclusive groups (candidate HLSE clusters):")?;
        for group in &self.exclusive_groups {
            writeln!(
                f,
                "{{{}}}: {:.4} of member cells carry 2+ members, {:.4} of all cells carry none",
                group.classes.join(", "),
                group.multi_label_fraction,
                group.none_fraction
            )?;
        }
        Ok(())
    }
}

/// The `.npy` label rasters in `dir` (one `<sample_token>.npy` per sample), sorted by name;
/// other files are ignored.
pub fn npy_label_files(dir: &Path) -> Result<Vec<PathBuf>, LabelStatsError> {
    let io = |source| LabelStatsError::Io { path: dir.to_owned(), source };
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let path = entry.map_err(io)?.path();
        if path.extension().is_some_and(|e| e == "npy") && path.is_file() {
            files.push(path);
        }
    }
    if files.is_empty() {
        return Err(LabelStatsError::Empty(dir.to_owned()));
    }
    files.sort();
    Ok(files)
}

/// Reads one label raster: a `.npy` of dtype `uint8` or `bool`, shape `[C, H, W]`, C order
/// (`np.save(path, labels.astype(np.uint8))`). The shape is checked by [`LabelStats::add`].
pub fn read_label_npy(path: &Path) -> Result<Tensor, LabelStatsError> {
    let grid =
        Tensor::read_npy(path).map_err(|e| LabelStatsError::Npy { path: path.to_owned(), message: e.to_string() })?;
    match grid.kind() {
        Kind::Uint8 | Kind::Bool => Ok(grid),
        kind => Err(LabelStatsError::Dtype { path: path.to_owned(), kind: format!("{kind:?}") }),
    }
}
