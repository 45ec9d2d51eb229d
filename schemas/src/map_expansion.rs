//! The nuScenes map expansion (`<dataroot>/maps/expansion/<location>.json`, version 1.3).
//!
//! Geometry lives in three tables (`node`, `line`, `polygon`) that the semantic layers point at
//! by token. Map tokens are free-form strings in the real files, so they stay `String` here; the
//! BEV rasterizer resolves them once into compact geometry. Reference fields that the real files
//! sometimes leave empty or `null` are optional so the real maps load; the fixture generator
//! fills every one of them so the devkit opens its maps too.

use serde::{Deserialize, Serialize};
use serde_json::Value;

/// A map point in the location's global frame, metres.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Node {
    /// Record token.
    pub token: String,
    /// East, metres.
    pub x: f64,
    /// North, metres.
    pub y: f64,
}

/// A polyline through nodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Line {
    /// Record token.
    pub token: String,
    /// The vertices in order.
    pub node_tokens: Vec<String>,
}

/// A hole of a [`Polygon`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hole {
    /// The hole's ring.
    pub node_tokens: Vec<String>,
}

/// A polygon with holes; rings are implicitly closed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Polygon {
    /// Record token.
    pub token: String,
    /// The outer ring.
    pub exterior_node_tokens: Vec<String>,
    /// Inner rings cut out of the polygon.
    #[serde(default)]
    pub holes: Vec<Hole>,
}

/// `drivable_area`: one record may hold several polygons.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DrivableArea {
    /// Record token.
    pub token: String,
    /// The polygons of this area.
    pub polygon_tokens: Vec<String>,
}

/// `road_segment`: a stretch of road or an intersection.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoadSegment {
    /// Record token.
    pub token: String,
    /// Outline.
    pub polygon_token: String,
    /// Whether this segment is a junction.
    #[serde(default)]
    pub is_intersection: bool,
    /// The drivable area containing it.
    #[serde(default)]
    pub drivable_area_token: Option<String>,
}

/// `road_block`: a part of a road segment between two edge lines.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoadBlock {
    /// Record token.
    pub token: String,
    /// Outline.
    pub polygon_token: String,
    /// Entry edge.
    #[serde(default)]
    pub from_edge_line_token: Option<String>,
    /// Exit edge.
    #[serde(default)]
    pub to_edge_line_token: Option<String>,
    /// Parent segment.
    #[serde(default)]
    pub road_segment_token: Option<String>,
}

/// A node of a lane's divider and what kind of marking it starts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DividerSegment {
    /// The node.
    pub node_token: String,
    /// e.g. `DOUBLE_DASHED_WHITE`, `SINGLE_SOLID_YELLOW`, `NIL`.
    pub segment_type: String,
}

/// `lane`: a single driving lane.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Lane {
    /// Record token.
    pub token: String,
    /// Outline.
    pub polygon_token: String,
    /// `CAR` or `BIKE`.
    #[serde(default)]
    pub lane_type: String,
    /// Entry edge.
    #[serde(default)]
    pub from_edge_line_token: Option<String>,
    /// Exit edge.
    #[serde(default)]
    pub to_edge_line_token: Option<String>,
    /// Marking on the left side.
    #[serde(default)]
    pub left_lane_divider_segments: Vec<DividerSegment>,
    /// Marking on the right side.
    #[serde(default)]
    pub right_lane_divider_segments: Vec<DividerSegment>,
}

/// `ped_crossing`: a zebra crossing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PedCrossing {
    /// Record token.
    pub token: String,
    /// Outline.
    pub polygon_token: String,
    /// The road it crosses.
    #[serde(default)]
    pub road_segment_token: Option<String>,
}

/// `walkway`: a sidewalk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Walkway {
    /// Record token.
    pub token: String,
    /// Outline.
    pub polygon_token: String,
}

/// `stop_line`: the area in front of a stop or yield point.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StopLine {
    /// Record token.
    pub token: String,
    /// Outline.
    pub polygon_token: String,
    /// `PED_CROSSING`, `TURN_STOP`, `STOP_SIGN`, `YIELD` or `TRAFFIC_LIGHT`.
    #[serde(default)]
    pub stop_line_type: String,
    /// Crossings this line guards.
    #[serde(default)]
    pub ped_crossing_tokens: Vec<String>,
    /// Lights this line belongs to.
    #[serde(default)]
    pub traffic_light_tokens: Vec<String>,
    /// The road block it closes.
    #[serde(default)]
    pub road_block_token: Option<String>,
}

/// `carpark_area`: a parking lot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CarparkArea {
    /// Record token.
    pub token: String,
    /// Outline.
    pub polygon_token: String,
    /// Main parking direction, radians (may be absent).
    #[serde(default)]
    pub orientation: Option<f64>,
    /// Access road block.
    #[serde(default)]
    pub road_block_token: Option<String>,
}

/// `road_divider`: the line between opposite driving directions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoadDivider {
    /// Record token.
    pub token: String,
    /// The polyline.
    pub line_token: String,
    /// The segment it divides.
    #[serde(default)]
    pub road_segment_token: Option<String>,
}

/// `lane_divider`: the line between lanes of one direction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LaneDivider {
    /// Record token.
    pub token: String,
    /// The polyline.
    pub line_token: String,
    /// Marking type per node.
    #[serde(default)]
    pub lane_divider_segments: Vec<DividerSegment>,
}

/// `traffic_light`: kept opaque except for its geometry reference.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrafficLight {
    /// Record token.
    pub token: String,
    /// The stop line geometry.
    pub line_token: String,
    /// `VERTICAL` or `HORIZONTAL`.
    #[serde(default)]
    pub traffic_light_type: String,
    /// The road block it controls.
    #[serde(default)]
    pub from_road_block_token: Option<String>,
    /// Bulbs, opaque.
    #[serde(default)]
    pub items: Vec<Value>,
    /// Pose, opaque.
    #[serde(default)]
    pub pose: Value,
}

/// `lane_connector`: a virtual lane through a junction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LaneConnector {
    /// Record token.
    pub token: String,
    /// Outline.
    #[serde(default)]
    pub polygon_token: Option<String>,
}

/// A whole map-expansion file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapExpansion {
    /// `1.3` for the current expansion.
    pub version: String,
    /// Map extent `[width, height]`, metres.
    pub canvas_edge: [f64; 2],
    /// Points.
    pub node: Vec<Node>,
    /// Polylines.
    pub line: Vec<Line>,
    /// Polygons.
    pub polygon: Vec<Polygon>,
    /// Drivable area layer.
    #[serde(default)]
    pub drivable_area: Vec<DrivableArea>,
    /// Road segments.
    #[serde(default)]
    pub road_segment: Vec<RoadSegment>,
    /// Road blocks.
    #[serde(default)]
    pub road_block: Vec<RoadBlock>,
    /// Lanes.
    #[serde(default)]
    pub lane: Vec<Lane>,
    /// Crossings.
    #[serde(default)]
    pub ped_crossing: Vec<PedCrossing>,
    /// Sidewalks.
    #[serde(default)]
    pub walkway: Vec<Walkway>,
    /// Stop lines.
    #[serde(default)]
    pub stop_line: Vec<StopLine>,
    /// Car parks.
    #[serde(default)]
    pub carpark_area: Vec<CarparkArea>,
    /// Road dividers.
    #[serde(default)]
    pub road_divider: Vec<RoadDivider>,
    /// Lane dividers.
    #[serde(default)]
    pub lane_divider: Vec<LaneDivider>,
    /// Traffic lights.
    #[serde(default)]
    pub traffic_light: Vec<TrafficLight>,
    /// Lane connectors.
    #[serde(default)]
    pub lane_connector: Vec<LaneConnector>,
    /// Arc-line paths per lane, opaque (a dict in the real files).
    #[serde(default)]
    pub arcline_path_3: Value,
    /// Lane connectivity, opaque (a dict in the real files).
    #[serde(default)]
    pub connectivity: Value,
}

/// Largest `canvas_edge` accepted, metres. The real maps are at most 3.7 km across (FACTS.md
/// section 1); the bound keeps a corrupted extent from sizing the scorer's spatial index.
pub const MAX_CANVAS_M: f64 = 20_000.0;

/// How far outside `[0, w] x [0, h]` a node may lie, metres. The real maps lie inside their
/// canvas; the margin keeps a hand-edited map with a node just past the edge loadable.
pub const CANVAS_MARGIN_M: f64 = 500.0;

/// Geometry a map expansion must not hold: every node finite and on the canvas, every node, line
/// and polygon token naming one record.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MapCheckError {
    /// `canvas_edge` is not an extent.
    #[error("canvas_edge {0:?} is not a map extent (two finite sizes, 0 to {MAX_CANVAS_M} m)")]
    Canvas([f64; 2]),
    /// A node lies off the map (or is not a number).
    #[error(
        "node {token} at ({x}, {y}) lies outside the map canvas [0, {w}] x [0, {h}] m (by more than {CANVAS_MARGIN_M} m)"
    )]
    OffCanvas {
        /// The node token.
        token: String,
        /// Its x.
        x: f64,
        /// Its y.
        y: f64,
        /// Canvas width.
        w: f64,
        /// Canvas height.
        h: f64,
    },
    /// Two different records of a geometry table share a token.
    #[error("{table} holds token {token} twice with different records (a reference to it is ambiguous)")]
    DuplicateToken {
        /// `node`, `line` or `polygon`.
        table: &'static str,
        /// The token.
        token: String,
    },
}

/// Refuses a token held by two different records of `records`.
fn unique_tokens<'a, T: PartialEq + 'a>(
    records: &'a [T],
    table: &'static str,
    token: impl Fn(&'a T) -> &'a str,
) -> Result<(), MapCheckError> {
    let mut seen: std::collections::HashMap<&str, &T> = std::collections::HashMap::with_capacity(records.len());
    for r in records {
        if let Some(first) = seen.insert(token(r), r)
            && first != r
        {
            return Err(MapCheckError::DuplicateToken { table, token: token(r).to_owned() });
        }
    }
    Ok(())
}

impl MapExpansion {
    /// Checks what the rasterizer relies on: a finite canvas of at most [`MAX_CANVAS_M`], every
    /// node finite and within [`CANVAS_MARGIN_M`] of the canvas, and no token of `node`, `line`
    /// or `polygon` held by two different records. Identical repeated records are accepted.
    ///
    /// ```
    /// use nrseg_schemas::map_expansion::{MapExpansion, Node};
    /// let mut m: MapExpansion = serde_json::from_str(
    ///     r#"{"version": "1.3", "canvas_edge": [100, 100], "node": [], "line": [], "polygon": []}"#).unwrap();
    /// m.node.push(Node { token: "n".into(), x: 50.0, y: 50.0 });
    /// assert!(m.check().is_ok());
    /// m.node.push(Node { token: "far".into(), x: 1e10, y: 50.0 });
    /// assert!(m.check().unwrap_err().to_string().contains("far"));
    /// ```
    pub fn check(&self) -> Result<(), MapCheckError> {
        let [w, h] = self.canvas_edge;
        if !(0.0..=MAX_CANVAS_M).contains(&w) || !(0.0..=MAX_CANVAS_M).contains(&h) {
            return Err(MapCheckError::Canvas(self.canvas_edge));
        }
        let on_canvas = |v: f64, edge: f64| (-CANVAS_MARGIN_M..=edge + CANVAS_MARGIN_M).contains(&v);
        if let Some(n) = self.node.iter().find(|n| !on_canvas(n.x, w) || !on_canvas(n.y, h)) {
            return Err(MapCheckError::OffCanvas { token: n.token.clone(), x: n.x, y: n.y, w, h });
        }
        unique_tokens(&self.node, "node", |n| &n.token)?;
        unique_tokens(&self.line, "line", |l| &l.token)?;
        unique_tokens(&self.polygon, "polygon", |p| &p.token)
    }
}
