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

/// The share of frames per R bin (`counts` over equal bins of [0, 1]), with the threshold
/// marked. `y_max` is shared by the worlds of a report, so their histograms compare by eye.
pub fn histogram(title: &str, counts: &[usize], threshold: f64, y_max: f64) -> Result<String, PlotError> {
    let total = counts.iter().sum::<usize>().max(1) as f64;
    let width = 1.0 / counts.len() as f64;
    svg("R histogram", |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(36)
            .y_label_area_size(48)
            .build_cartesian_2d(0f64..1f64, 0f64..y_max)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_desc("R")
            .y_desc("share of frames")
            .y_label_formatter(&|v| format!("{:.0}%", 100.0 * v))
            .draw()?;
        chart.draw_series(counts.iter().enumerate().map(|(i, &c)| {
            let x = i as f64 * width;
            Rectangle::new([(x + 0.1 * width, 0.0), (x + 0.9 * width, c as f64 / total)], BAR.filled())
        }))?;
        chart.draw_series(std::iter::once(PathElement::new(
            vec![(threshold, 0.0), (threshold, y_max)],
            THRESHOLD.stroke_width(2),
        )))?;
        Ok(())
    })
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
        let h = histogram("perldiff", &[0, 1, 3], 0.6, 1.0).unwrap();
        assert!(h.starts_with("<svg") && h.trim_end().ends_with("</svg>"), "{h}");
        assert_eq!(h.matches("<rect").count() - 1, 3, "a white background and one bar per bin (empty bins too)");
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
