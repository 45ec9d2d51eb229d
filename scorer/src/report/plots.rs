//! The report's plots as SVG, drawn with `plotters` in Rust: no script and no font file is needed
//! to view them (the browser lays out the SVG text with its own sans-serif font).

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::summary::SceneSeries;

/// Plot size, pixels.
const SIZE: (u32, u32) = (520, 300);
/// Bar and line colour of single-series plots.
const BAR: RGBColor = RGBColor(70, 110, 190);
/// Colour of the threshold marker.
const THRESHOLD: RGBColor = RGBColor(200, 40, 40);
/// Scenes beyond this many are drawn without a legend (it would cover the plot).
const MAX_LEGEND: usize = 10;

/// An SVG drawing failed.
#[derive(Debug, thiserror::Error)]
#[error("cannot draw the {plot} plot: {reason}")]
pub struct PlotError {
    /// Which plot.
    pub plot: &'static str,
    /// The drawing library's message.
    pub reason: String,
}

type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;
type Drawn = Result<(), Box<dyn std::error::Error>>;

fn svg(plot: &'static str, draw: impl FnOnce(&Area<'_>) -> Drawn) -> Result<String, PlotError> {
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, SIZE).into_drawing_area();
        root.fill(&WHITE)
            .map_err(|e| e.to_string())
            .and_then(|()| draw(&root).map_err(|e| e.to_string()))
            .and_then(|()| root.present().map_err(|e| e.to_string()))
            .map_err(|reason| PlotError { plot, reason })?;
    }
    Ok(out)
}

/// What a histogram plot shows: `counts` over equal bins of `range` (as
/// [`crate::summary::bin_counts`] counts them), drawn as the share of the counted frames.
#[derive(Debug, Clone, Copy)]
pub struct Histogram<'a> {
    /// Frames per bin.
    pub counts: &'a [usize],
    /// (lo, hi) of the binned axis.
    pub range: (f64, f64),
    /// Label of the binned axis.
    pub x_desc: &'a str,
    /// Where a red line marks a threshold on it, if anywhere.
    pub marker: Option<f64>,
    /// Top of the share axis: shared by the worlds of a report, so their histograms compare by eye.
    pub y_max: f64,
}

/// The share of frames per bin, with the marker drawn as a red line: the R histogram (bins of
/// [0, 1], the threshold marked) and the drift's translation and rotation histograms.
pub fn histogram(title: &str, h: &Histogram<'_>) -> Result<String, PlotError> {
    let total = h.counts.iter().sum::<usize>().max(1) as f64;
    let (lo, hi) = h.range;
    let width = (hi - lo) / h.counts.len().max(1) as f64;
    svg("histogram", |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(36)
            .y_label_area_size(48)
            .build_cartesian_2d(lo..hi, 0f64..h.y_max)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_desc(h.x_desc)
            .y_desc("share of frames")
            .y_label_formatter(&|v| format!("{:.0}%", 100.0 * v))
            .draw()?;
        chart.draw_series(h.counts.iter().enumerate().map(|(i, &c)| {
            let x = lo + i as f64 * width;
            Rectangle::new([(x + 0.1 * width, 0.0), (x + 0.9 * width, c as f64 / total)], BAR.filled())
        }))?;
        if let Some(m) = h.marker {
            chart.draw_series(std::iter::once(PathElement::new(
                vec![(m, 0.0), (m, h.y_max)],
                THRESHOLD.stroke_width(2),
            )))?;
        }
        Ok(())
    })
}

/// The top of the share axis for histograms drawn side by side: 10 % above the largest share
/// of any of them, rounded up to 5 %, within [5 %, 100 %].
///
/// ```
/// let y = pgcm::report::plots::shared_y_max([&[1usize, 3][..], &[2, 2][..]].into_iter());
/// assert_eq!(y, 0.85); // 3 of 4 is 75 %; 82.5 % rounds up to 85 %
/// ```
pub fn shared_y_max<'a>(histograms: impl Iterator<Item = &'a [usize]>) -> f64 {
    let top = histograms
        .flat_map(|counts| {
            let total = counts.iter().sum::<usize>().max(1) as f64;
            counts.iter().map(move |&c| c as f64 / total)
        })
        .fold(0.0, f64::max);
    ((top * 1.1 * 20.0).ceil() / 20.0).clamp(0.05, 1.0)
}

/// Mean IoU per camera (`None`: no camera of that channel was scored).
pub fn camera_bars(title: &str, channels: &[&str], iou: &[Option<f64>]) -> Result<String, PlotError> {
    let short: Vec<String> =
        channels.iter().map(|c| c.trim_start_matches("CAM_").replace("RIGHT", "R").replace("LEFT", "L")).collect();
    svg("camera IoU", |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(36)
            .y_label_area_size(48)
            .build_cartesian_2d((0..channels.len() - 1).into_segmented(), 0f64..1f64)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .y_desc("mean IoU")
            .x_label_formatter(&|v| match v {
                SegmentValue::CenterOf(i) | SegmentValue::Exact(i) => short.get(*i).cloned().unwrap_or_default(),
                SegmentValue::Last => String::new(),
            })
            .draw()?;
        chart.draw_series(iou.iter().enumerate().filter_map(|(i, v)| {
            let mut bar =
                Rectangle::new([(SegmentValue::Exact(i), 0.0), (SegmentValue::Exact(i + 1), (*v)?)], BAR.filled());
            bar.set_margin(0, 0, 8, 8);
            Some(bar)
        }))?;
        Ok(())
    })
}

/// R over time, one line per scene (seconds since the scene's first frame).
pub fn scenes(title: &str, scenes: &[SceneSeries]) -> Result<String, PlotError> {
    let t_max = scenes.iter().flat_map(|s| s.points.iter().map(|p| p.0)).fold(0.0, f64::max).max(1.0);
    svg("scene", |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(36)
            .y_label_area_size(48)
            .build_cartesian_2d(0f64..t_max, 0f64..1f64)?;
        chart.configure_mesh().x_desc("seconds into the scene").y_desc("R").draw()?;
        for (i, s) in scenes.iter().enumerate() {
            let colour = Palette99::pick(i).to_rgba();
            let series = chart.draw_series(LineSeries::new(s.points.iter().copied(), colour.stroke_width(2)))?;
            if scenes.len() <= MAX_LEGEND {
                series
                    .label(s.scene_name.as_str())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 14, y)], colour.stroke_width(2)));
            }
            chart.draw_series(s.points.iter().map(|&p| Circle::new(p, 2, colour.filled())))?;
        }
        if scenes.len() <= MAX_LEGEND {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::LowerRight)
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK.mix(0.3))
                .draw()?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plots_are_svg_documents() {
        let spec = Histogram { counts: &[0, 1, 3], range: (0.0, 1.0), x_desc: "R", marker: Some(0.6), y_max: 1.0 };
        let h = histogram("perldiff", &spec).unwrap();
        assert!(h.starts_with("<svg") && h.trim_end().ends_with("</svg>"), "{h}");
        assert_eq!(h.matches("<rect").count() - 1, 3, "a white background and one bar per bin (empty bins too)");
        let red = format!("#{:02X}{:02X}{:02X}", THRESHOLD.0, THRESHOLD.1, THRESHOLD.2);
        let marked = |svg: &str| svg.contains(&red);
        assert!(marked(&h), "the threshold is drawn red");
        let drift = Histogram { counts: &[2, 0, 0, 1], range: (0.0, 4.5), x_desc: "metres", marker: None, y_max: 0.7 };
        let d = histogram("perldiff", &drift).unwrap();
        assert_eq!(d.matches("<rect").count() - 1, 4);
        assert!(d.contains("metres") && !marked(&d), "its own axis, no threshold line");
        let c = camera_bars("perldiff", &["CAM_FRONT", "CAM_BACK"], &[Some(0.5), None]).unwrap();
        assert!(c.contains("FRONT") && c.contains("BACK"));
        let s = SceneSeries {
            scene_name: "scene-1".into(),
            frames: 2,
            mean_r: Some(0.5),
            min_r: Some(0.4),
            points: vec![(0.0, 0.4), (0.5, 0.6)],
        };
        assert!(scenes("perldiff", &[s]).unwrap().contains("scene-1"));
    }
}
