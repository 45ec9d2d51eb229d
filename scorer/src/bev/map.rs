//! Map-expansion geometry resolved into compact polygons and polylines with a spatial index.
//!
//! A real city map holds tens of thousands of polygons; one sample's 100 m x 100 m window
//! touches a few hundred. Items are bucketed on a coarse grid by bounding box, so rasterizing a
//! sample costs a lookup of the buckets under its window instead of a scan of the city.
//!
//! A file is checked before it is resolved ([`MapExpansion::check`]: finite nodes on the canvas,
//! unambiguous tokens), because one node at 1e30 m would otherwise size the bucket grid beyond
//! memory. A map that fails to load fails the frames of its location only, and is not re-read
//! for each of them.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, PoisonError};

use nalgebra::Point2;
use nrseg_schemas::map_expansion::{MapCheckError, MapExpansion};

/// Errors while loading a map expansion file.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    /// The location's file is not there.
    #[error(
        "no map expansion for location `{location}`: {path} does not exist (install nuScenes-map-expansion-v1.3 under <dataroot>/maps/expansion/)"
    )]
    Missing {
        /// The location asked for.
        location: String,
        /// Where it was looked for.
        path: PathBuf,
    },
    /// The file could not be read.
    #[error("cannot read map expansion {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file is not a map expansion.
    #[error("map expansion {path} is malformed: {source}")]
    Json {
        /// The file.
        path: PathBuf,
        /// What serde found.
        source: serde_json::Error,
    },
    /// The geometry is unusable (a node off the canvas, an ambiguous token).
    #[error("map expansion {path} is unusable: {source}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What the check found.
        source: MapCheckError,
    },
    /// A layer record points at geometry the file does not have.
    #[error("map expansion {path}: {layer} record {record} references {kind} {missing}, which is not in the file")]
    Dangling {
        /// The file.
        path: PathBuf,
        /// The layer of the referencing record.
        layer: &'static str,
        /// Its token.
        record: String,
        /// `polygon`, `line` or `node`.
        kind: &'static str,
        /// The unresolved token.
        missing: String,
    },
}

/// Map layers drawn as filled polygons.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PolygonLayer {
    /// `road_segment`.
    RoadSegment,
    /// `lane`.
    Lane,
    /// `drivable_area`.
    DrivableArea,
    /// `ped_crossing`.
    PedCrossing,
    /// `walkway`.
    Walkway,
    /// `stop_line`.
    StopLine,
    /// `carpark_area`.
    CarparkArea,
}

/// Map layers drawn as polylines.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LineLayer {
    /// `road_divider`.
    RoadDivider,
    /// `lane_divider`.
    LaneDivider,
}

/// A polygon with holes in global coordinates; the first ring is the exterior.
#[derive(Debug, Clone, PartialEq)]
pub struct MapPolygon {
    /// Its layer.
    pub layer: PolygonLayer,
    /// Exterior then holes, each implicitly closed.
    pub rings: Vec<Vec<Point2<f64>>>,
}

/// A polyline in global coordinates.
#[derive(Debug, Clone, PartialEq)]
pub struct MapLine {
    /// Its layer.
    pub layer: LineLayer,
    /// The vertices in order.
    pub points: Vec<Point2<f64>>,
}

/// Edge length of a spatial-index bucket, metres.
const BUCKET_M: f64 = 32.0;

/// Most buckets along an axis (32 km at 32 m). A checked map needs at most 625; geometry from
/// elsewhere that is larger shares the edge buckets instead of sizing the grid beyond memory.
const MAX_BUCKETS: usize = 1024;

/// Bounding-box buckets over the map.
#[derive(Debug, Default)]
struct Buckets {
    origin: Point2<f64>,
    cols: usize,
    rows: usize,
    cells: Vec<Vec<u32>>,
}

impl Buckets {
    fn new(min: Point2<f64>, max: Point2<f64>) -> Self {
        let n = |extent: f64| ((extent / BUCKET_M).floor() as usize).saturating_add(1).min(MAX_BUCKETS);
        let (cols, rows) = (n(max.x - min.x), n(max.y - min.y));
        Buckets { origin: min, cols, rows, cells: vec![Vec::new(); cols * rows] }
    }

    fn range(&self, min: Point2<f64>, max: Point2<f64>) -> (usize, usize, usize, usize) {
        let c = |v: f64, o: f64, n: usize| (((v - o) / BUCKET_M).floor().max(0.0) as usize).min(n - 1);
        (
            c(min.x, self.origin.x, self.cols),
            c(max.x, self.origin.x, self.cols),
            c(min.y, self.origin.y, self.rows),
            c(max.y, self.origin.y, self.rows),
        )
    }

    fn insert(&mut self, id: u32, min: Point2<f64>, max: Point2<f64>) {
        let (x0, x1, y0, y1) = self.range(min, max);
        for y in y0..=y1 {
            for x in x0..=x1 {
                self.cells[y * self.cols + x].push(id);
            }
        }
    }

    fn query(&self, min: Point2<f64>, max: Point2<f64>, out: &mut Vec<u32>) {
        out.clear();
        if self.cells.is_empty() {
            return;
        }
        let (x0, x1, y0, y1) = self.range(min, max);
        for y in y0..=y1 {
            for x in x0..=x1 {
                out.extend_from_slice(&self.cells[y * self.cols + x]);
            }
        }
        out.sort_unstable();
        out.dedup();
    }
}

fn bounds<'a>(points: impl IntoIterator<Item = &'a Point2<f64>>) -> (Point2<f64>, Point2<f64>) {
    let empty = (Point2::new(f64::INFINITY, f64::INFINITY), Point2::new(f64::NEG_INFINITY, f64::NEG_INFINITY));
    points.into_iter().fold(empty, |(lo, hi), p| (lo.inf(p), hi.sup(p)))
}

/// The drawable content of one location's map expansion.
#[derive(Debug)]
pub struct MapGeometry {
    /// Location name, e.g. `boston-seaport`.
    pub location: String,
    polygons: Vec<MapPolygon>,
    lines: Vec<MapLine>,
    polygon_buckets: Buckets,
    line_buckets: Buckets,
}

impl MapGeometry {
    /// Reads `<dataroot>/maps/expansion/<location>.json`.
    pub fn load(dataroot: &Path, location: &str) -> Result<Self, MapError> {
        let path = dataroot.join("maps/expansion").join(format!("{location}.json"));
        if !path.is_file() {
            return Err(MapError::Missing { location: location.to_owned(), path });
        }
        let file = std::fs::File::open(&path).map_err(|source| MapError::Io { path: path.clone(), source })?;
        let raw: MapExpansion = serde_json::from_reader(std::io::BufReader::with_capacity(1 << 20, file))
            .map_err(|source| MapError::Json { path: path.clone(), source })?;
        Self::from_expansion(location, &raw, &path)
    }

    /// Resolves a parsed map expansion; `path` names it in errors.
    pub fn from_expansion(location: &str, raw: &MapExpansion, path: &Path) -> Result<Self, MapError> {
        raw.check().map_err(|source| MapError::Invalid { path: path.to_path_buf(), source })?;
        let nodes: HashMap<&str, Point2<f64>> =
            raw.node.iter().map(|n| (n.token.as_str(), Point2::new(n.x, n.y))).collect();
        let polygons: HashMap<&str, &nrseg_schemas::map_expansion::Polygon> =
            raw.polygon.iter().map(|p| (p.token.as_str(), p)).collect();
        let lines: HashMap<&str, &nrseg_schemas::map_expansion::Line> =
            raw.line.iter().map(|l| (l.token.as_str(), l)).collect();
        let dangling = |layer: &'static str, record: &str, kind: &'static str, missing: &str| MapError::Dangling {
            path: path.to_path_buf(),
            layer,
            record: record.to_owned(),
            kind,
            missing: missing.to_owned(),
        };
        let ring = |layer: &'static str, record: &str, tokens: &[String]| -> Result<Vec<Point2<f64>>, MapError> {
            tokens
                .iter()
                .map(|t| nodes.get(t.as_str()).copied().ok_or_else(|| dangling(layer, record, "node", t)))
                .collect()
        };
        let polygon = |layer_name: &'static str,
                       layer: PolygonLayer,
                       record: &str,
                       token: &str|
         -> Result<MapPolygon, MapError> {
            let p = polygons.get(token).ok_or_else(|| dangling(layer_name, record, "polygon", token))?;
            let mut rings = vec![ring(layer_name, record, &p.exterior_node_tokens)?];
            for h in &p.holes {
                rings.push(ring(layer_name, record, &h.node_tokens)?);
            }
            Ok(MapPolygon { layer, rings })
        };
        let line =
            |layer_name: &'static str, layer: LineLayer, record: &str, token: &str| -> Result<MapLine, MapError> {
                let l = lines.get(token).ok_or_else(|| dangling(layer_name, record, "line", token))?;
                Ok(MapLine { layer, points: ring(layer_name, record, &l.node_tokens)? })
            };

        let mut out_polygons = Vec::new();
        for r in &raw.road_segment {
            out_polygons.push(polygon("road_segment", PolygonLayer::RoadSegment, &r.token, &r.polygon_token)?);
        }
        for r in &raw.lane {
            out_polygons.push(polygon("lane", PolygonLayer::Lane, &r.token, &r.polygon_token)?);
        }
        for r in &raw.drivable_area {
            for t in &r.polygon_tokens {
                out_polygons.push(polygon("drivable_area", PolygonLayer::DrivableArea, &r.token, t)?);
            }
        }
        for r in &raw.ped_crossing {
            out_polygons.push(polygon("ped_crossing", PolygonLayer::PedCrossing, &r.token, &r.polygon_token)?);
        }
        for r in &raw.walkway {
            out_polygons.push(polygon("walkway", PolygonLayer::Walkway, &r.token, &r.polygon_token)?);
        }
        for r in &raw.stop_line {
            out_polygons.push(polygon("stop_line", PolygonLayer::StopLine, &r.token, &r.polygon_token)?);
        }
        for r in &raw.carpark_area {
            out_polygons.push(polygon("carpark_area", PolygonLayer::CarparkArea, &r.token, &r.polygon_token)?);
        }
        let mut out_lines = Vec::new();
        for r in &raw.road_divider {
            out_lines.push(line("road_divider", LineLayer::RoadDivider, &r.token, &r.line_token)?);
        }
        for r in &raw.lane_divider {
            out_lines.push(line("lane_divider", LineLayer::LaneDivider, &r.token, &r.line_token)?);
        }
        out_polygons.retain(|p| p.rings[0].len() >= 3);
        out_lines.retain(|l| !l.points.is_empty());
        Ok(Self::new(location, out_polygons, out_lines))
    }

    /// A map from already-resolved geometry (used by tests and by callers with their own maps).
    pub fn new(location: &str, polygons: Vec<MapPolygon>, lines: Vec<MapLine>) -> Self {
        let (min, max) = bounds(polygons.iter().flat_map(|p| &p.rings[0]).chain(lines.iter().flat_map(|l| &l.points)));
        let (min, max) = if min.x.is_finite() { (min, max) } else { (Point2::origin(), Point2::origin()) };
        let mut polygon_buckets = Buckets::new(min, max);
        for (i, p) in polygons.iter().enumerate() {
            let (lo, hi) = bounds(&p.rings[0]);
            polygon_buckets.insert(i as u32, lo, hi);
        }
        let mut line_buckets = Buckets::new(min, max);
        for (i, l) in lines.iter().enumerate() {
            let (lo, hi) = bounds(&l.points);
            line_buckets.insert(i as u32, lo, hi);
        }
        MapGeometry { location: location.to_owned(), polygons, lines, polygon_buckets, line_buckets }
    }

    /// Polygons whose bounding box meets the axis-aligned box `[min, max]`.
    pub fn polygons_near(&self, min: Point2<f64>, max: Point2<f64>) -> impl Iterator<Item = &MapPolygon> {
        let mut ids = Vec::new();
        self.polygon_buckets.query(min, max, &mut ids);
        ids.into_iter().map(|i| &self.polygons[i as usize])
    }

    /// Polylines whose bounding box meets the axis-aligned box `[min, max]`.
    pub fn lines_near(&self, min: Point2<f64>, max: Point2<f64>) -> impl Iterator<Item = &MapLine> {
        let mut ids = Vec::new();
        self.line_buckets.query(min, max, &mut ids);
        ids.into_iter().map(|i| &self.lines[i as usize])
    }

    /// The same map with every vertex moved by `f`: how a world model's known rigid drift of the
    /// road structure is reproduced on the reference side.
    pub fn transformed(&self, f: impl Fn(Point2<f64>) -> Point2<f64>) -> MapGeometry {
        let polygons = self
            .polygons
            .iter()
            .map(|p| MapPolygon {
                layer: p.layer,
                rings: p.rings.iter().map(|r| r.iter().map(|&q| f(q)).collect()).collect(),
            })
            .collect();
        let lines = self
            .lines
            .iter()
            .map(|l| MapLine { layer: l.layer, points: l.points.iter().map(|&q| f(q)).collect() })
            .collect();
        MapGeometry::new(&self.location, polygons, lines)
    }

    /// Number of polygons of all layers.
    pub fn polygon_count(&self) -> usize {
        self.polygons.len()
    }
}

/// Loads each location's map once and shares it between threads; a map that failed to load is
/// remembered as failed, so its location's frames fail fast with the same error.
#[derive(Debug)]
pub struct MapStore {
    dataroot: PathBuf,
    maps: Mutex<HashMap<String, LoadedMap>>,
}

/// A location's map as its first load left it: loaded, or the error every later frame repeats.
type LoadedMap = Result<Arc<MapGeometry>, Arc<MapError>>;

impl MapStore {
    /// A store reading from `<dataroot>/maps/expansion/`.
    pub fn new(dataroot: &Path) -> Self {
        MapStore { dataroot: dataroot.to_path_buf(), maps: Mutex::new(HashMap::new()) }
    }

    /// The map of `location`, loaded on first use.
    pub fn get(&self, location: &str) -> Result<Arc<MapGeometry>, Arc<MapError>> {
        // The map is only ever inserted whole, so a thread that panicked holding the lock left
        // the store consistent.
        let mut maps = self.maps.lock().unwrap_or_else(PoisonError::into_inner);
        maps.entry(location.to_owned())
            .or_insert_with(|| MapGeometry::load(&self.dataroot, location).map(Arc::new).map_err(Arc::new))
            .clone()
    }
}
