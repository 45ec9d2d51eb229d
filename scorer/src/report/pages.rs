//! The report's pages: `index.html` (every world side by side, then each world's scenes, failed
//! frames, galleries and, for manifests scored with `--drift`, its drift estimates) and one
//! detail page per gallery frame.

use std::fmt::Write;

use nrseg_schemas::manifest::{Drift, ManifestRow};
use nrseg_schemas::nuscenes::CAMERAS;

use super::drift::{DriftSection, RangeFrom, translation_m};
use super::html::{OVERLAY_LEGEND, escape, num, page, pct};
use super::{GalleryEntry, ReportData, WorldSection, section_title};
use crate::bev::BevClass;

/// Cameras as a 3 x 2 grid the way they sit on the car: front row left to right, then the back.
const GRID_ORDER: [usize; 6] = [2, 0, 1, 4, 3, 5];
/// Failed frames listed per world; the rest are counted.
const MAX_FAILED: usize = 200;

/// R as text, marked when below the threshold.
fn r_cell(r: Option<f64>, threshold: f64) -> String {
    match r {
        Some(v) if v < threshold => format!("<span class=\"low\">{v:.3}</span>"),
        v => num(v),
    }
}

fn anchor(w: &WorldSection) -> String {
    format!("w-{}", w.key)
}

/// The front page.
pub fn index(data: &ReportData) -> String {
    let mut b = String::new();
    let t = data.threshold;
    let _ = write!(
        b,
        "<h1>PGCM audit report</h1>\n<p>{} frames of {} world(s) from {} manifest(s); R &lt; {t} counts as low. \
         pgcm-score {}.</p>\n<nav>",
        data.worlds.iter().map(|w| w.stats.frames).sum::<usize>(),
        data.worlds.len(),
        data.inputs.len(),
        escape(data.tool_version)
    );
    for w in &data.worlds {
        let _ = write!(b, "<a href=\"#{}\">{}</a> · ", anchor(w), escape(&section_title(&w.stats)));
    }
    b.push_str("<a href=\"#inputs\">inputs</a></nav>\n");
    overview(&mut b, data);
    for w in &data.worlds {
        world(&mut b, data, w);
    }
    inputs(&mut b, data);
    page("PGCM audit report", &b)
}

fn overview(b: &mut String, data: &ReportData) {
    b.push_str("<h2 id=\"overview\">Worlds side by side</h2>\n<table>\n<tr><th></th>");
    for w in &data.worlds {
        let _ = write!(b, "<th><a href=\"#{}\">{}</a></th>", anchor(w), escape(&section_title(&w.stats)));
    }
    b.push_str("</tr>\n");
    let mut line = |label: &str, cell: &dyn Fn(&WorldSection) -> String| {
        let _ = write!(b, "<tr><th class=\"l\">{label}</th>");
        for w in &data.worlds {
            let _ = write!(b, "<td>{}</td>", cell(w));
        }
        b.push_str("</tr>\n");
    };
    line("frames", &|w| w.stats.frames.to_string());
    line("failed frames", &|w| w.stats.failed.to_string());
    line("mean R", &|w| num(w.stats.mean_r));
    if data.worlds.iter().any(|w| w.stats.mean_r_real.is_some()) {
        // R's level depends on the segmenter: beside it, the same reference on the real frames.
        line("mean r_real (R of the real frames)", &|w| num(w.stats.mean_r_real));
        line("mean r_rel (R / r_real)", &|w| num(w.stats.mean_r_rel));
    }
    line("median R", &|w| num(w.stats.median_r));
    line("10th percentile R", &|w| num(w.stats.p10_r));
    line(&format!("share R &lt; {}", data.threshold), &|w| pct(w.stats.below_threshold));
    for (c, cam) in CAMERAS.iter().enumerate() {
        line(&format!("mean IoU {cam}"), &|w| num(w.stats.camera_mean_iou[c]));
    }
    if data.worlds.iter().any(|w| w.drift.is_some()) {
        let drift =
            |w: &WorldSection, cell: &dyn Fn(&DriftSection) -> String| w.drift.as_ref().map_or("–".into(), cell);
        line("frames with a drift estimate", &|w| drift(w, &|d| d.frames.to_string()));
        line("mean R of those frames", &|w| drift(w, &|d| num(d.mean_r)));
        line("mean r_aligned of those frames", &|w| drift(w, &|d| num(d.mean_r_aligned)));
        line("mean r_aligned_cv (leave one camera out)", &|w| num(w.stats.mean_r_aligned_cv));
    }
    if data.worlds.iter().any(|w| w.stats.objects_missing.is_some()) {
        let count = |v: Option<u64>| v.map_or_else(|| "–".to_owned(), |v| v.to_string());
        line("objects missing (boxes not drawn)", &|w| count(w.stats.objects_missing));
        line("objects extra (drawn, no box)", &|w| count(w.stats.objects_extra));
    }
    b.push_str("</table>\n");
    let n = data.worlds.len().max(1);
    for (label, file) in [
        ("R histogram (same scale for every world; the red line is the threshold)", 0),
        ("Mean IoU per camera", 1),
        ("R along each scene", 2),
    ] {
        let _ = write!(b, "<h3>{label}</h3>\n<div class=\"plots\" style=\"grid-template-columns:repeat({n},1fr)\">");
        for w in &data.worlds {
            let src = [&w.plots.histogram, &w.plots.cameras, &w.plots.scenes][file];
            let _ = write!(b, "<img src=\"{}\" alt=\"{} of {}\">", escape(src), escape(label), escape(&w.key));
        }
        b.push_str("</div>\n");
    }
}

fn world(b: &mut String, data: &ReportData, w: &WorldSection) {
    let t = data.threshold;
    let _ = writeln!(b, "<h2 id=\"{}\">{}</h2>", anchor(w), escape(&section_title(&w.stats)));
    b.push_str(
        "<h3>Scenes</h3>\n<table><tr><th class=\"l\">scene</th><th>frames</th><th>mean R</th><th>lowest R</th></tr>\n",
    );
    let mut scenes: Vec<_> = w.scenes.iter().collect();
    scenes.sort_by(|a, b| a.mean_r.unwrap_or(f64::INFINITY).total_cmp(&b.mean_r.unwrap_or(f64::INFINITY)));
    for s in scenes {
        let _ = writeln!(
            b,
            "<tr><td class=\"l\">{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            escape(&s.scene_name),
            s.frames,
            r_cell(s.mean_r, t),
            r_cell(s.min_r, t)
        );
    }
    b.push_str("</table>\n");
    if !w.failed.is_empty() {
        let _ = writeln!(
            b,
            "<h3>Failed frames ({})</h3>\n<table><tr><th class=\"l\">scene</th><th class=\"l\">sample</th><th class=\"l\">error</th></tr>",
            w.failed.len()
        );
        for f in w.failed.iter().take(MAX_FAILED) {
            let _ = writeln!(
                b,
                "<tr><td class=\"l\">{}</td><td class=\"l\"><code>{}</code></td><td class=\"l error\">{}</td></tr>",
                escape(&f.scene_name),
                escape(&f.sample_token),
                escape(f.error.as_deref().unwrap_or(""))
            );
        }
        b.push_str("</table>\n");
        if w.failed.len() > MAX_FAILED {
            let _ = writeln!(b, "<p>… and {} more (all are in report.json).</p>", w.failed.len() - MAX_FAILED);
        }
    }
    b.push_str(OVERLAY_LEGEND);
    let [worst, random, _] = w.galleries();
    gallery(b, t, w, "Lowest R", worst, "worst", false);
    gallery(b, t, w, "Random sample for comparison", random, "random", false);
    if let Some(d) = &w.drift {
        drift_section(b, w, d);
        let title = "Largest drift: translation √(dx² + dy²), ties by larger |dyaw|";
        gallery(b, t, w, title, &d.gallery, "drift", true);
    }
}

fn gallery(b: &mut String, t: f64, w: &WorldSection, title: &str, entries: &[GalleryEntry], id: &str, drift: bool) {
    let _ =
        writeln!(b, "<h3>{title} ({} frames)</h3>\n<div class=\"gallery\" id=\"{}-{id}\">", entries.len(), anchor(w));
    for (rank, e) in entries.iter().enumerate() {
        gallery_entry(b, t, rank + 1, e, drift);
    }
    b.push_str("</div>\n");
}

/// A drift histogram's range in words.
fn range_text(h: &super::drift::DriftHistogram, unit: &str) -> String {
    let from = match h.range_from {
        RangeFrom::Settings => "the searched range",
        RangeFrom::Observed => "the largest value seen (no search range recorded)",
    };
    format!("{} bins over [0, {:.2}] {unit}, {from}", h.counts.len(), h.range.1)
}

fn drift_section(b: &mut String, w: &WorldSection, d: &DriftSection) {
    let _ = writeln!(
        b,
        "<h3 id=\"{}-drift-estimate\">Drift estimate (<code>--drift</code>)</h3>\n\
         <p>{} of {} frames have an estimate of the map's offset. Over the {} of them with both R and \
         r<sub>aligned</sub>: mean R {}, mean r<sub>aligned</sub> {} (R with the map moved by the offset).</p>",
        anchor(w),
        d.frames,
        w.stats.frames,
        d.compared,
        num(d.mean_r),
        num(d.mean_r_aligned)
    );
    if let Some(s) = d.searched {
        let _ = writeln!(b, "<p>Searched: ±{} m on each axis, ±{}°.</p>", s.metres, s.degrees);
    }
    let _ = writeln!(
        b,
        "<div class=\"plots\" style=\"grid-template-columns:repeat(2,1fr)\">\
         <figure><img src=\"{}\" alt=\"drift translation histogram of {key}\"><figcaption>translation √(dx² + dy²): {}</figcaption></figure>\
         <figure><img src=\"{}\" alt=\"drift rotation histogram of {key}\"><figcaption>rotation |dyaw|: {}</figcaption></figure></div>",
        escape(&d.plots.translation),
        range_text(&d.translation, "m"),
        escape(&d.plots.yaw),
        range_text(&d.yaw, "degrees"),
        key = escape(&w.key),
    );
}

/// A row's drift estimate in words (signed offsets, then along / across the road with their
/// intervals; R next to R at the offset and its leave-one-camera-out value).
fn drift_text(row: &ManifestRow, d: &Drift) -> String {
    let axes = match (d.along_m, d.across_m, d.sigma_along_m, d.sigma_across_m, d.sigma_yaw_deg) {
        (Some(a), Some(c), Some(sa), Some(sc), Some(sy)) => {
            format!(" · along {a:+.2} ± {sa:.2} m · across {c:+.2} ± {sc:.2} m · yaw ± {sy:.2}°")
        }
        _ => String::new(),
    };
    format!(
        "dx {:+.2} m · dy {:+.2} m · dyaw {:+.2}° (|t| {:.2} m){axes} · R {} · r<sub>aligned</sub> {} · \
         r<sub>aligned,cv</sub> {} · confidence {:.2}",
        d.x_m,
        d.y_m,
        d.yaw_deg,
        translation_m(d),
        num(row.r),
        num(d.r_aligned),
        num(d.r_aligned_cv),
        d.confidence
    )
}

fn gallery_entry(b: &mut String, threshold: f64, rank: usize, e: &GalleryEntry, drift: bool) {
    let row = &e.row;
    let _ = write!(
        b,
        "<article class=\"frame\" data-sample=\"{}\">\n<h4>#{rank} · R {}{} · {} · <code>{}</code>",
        escape(&row.sample_token),
        r_cell(row.r, threshold),
        row.r_rel.map_or_else(String::new, |v| format!(" · r<sub>rel</sub> {v:.3}")),
        escape(&row.scene_name),
        escape(&row.sample_token)
    );
    if let Some(p) = &e.page {
        let _ = write!(b, " · <a href=\"{}\">detail page</a>", escape(p));
    }
    b.push_str("</h4>\n");
    if let (true, Some(d)) = (drift, &row.drift) {
        let _ = writeln!(b, "<p class=\"drift\">{}</p>", drift_text(row, d));
    }
    cameras(b, e, "", false);
    b.push_str("</article>\n");
}

/// The six cameras of an entry: overlay and real image side by side, with the IoU. `prefix`
/// leads from the page to the report root.
fn cameras(b: &mut String, e: &GalleryEntry, prefix: &str, large: bool) {
    if let Some(err) = &e.draw_error {
        let _ = writeln!(b, "<p class=\"error\">could not be drawn: {}</p>", escape(err));
    }
    let Some(drawn) = &e.drawn else { return };
    let _ = writeln!(b, "<div class=\"cams{}\">", if large { " large" } else { "" });
    for i in GRID_ORDER {
        let (cam, score) = (&drawn.cameras[i], &e.row.cameras[i]);
        b.push_str("<figure><div class=\"pair\">");
        for (src, what) in [(&cam.overlay, "masks on the synthetic image"), (&cam.real, "real image")] {
            if let Some(src) = src {
                let _ = write!(b, "<img src=\"{}{}\" alt=\"{} {what}\">", prefix, escape(src), cam.channel);
            }
        }
        let _ = write!(b, "</div><figcaption>{} · IoU {}", cam.channel, num(score.iou));
        if let Some(err) = &cam.error {
            let _ = write!(b, " <span class=\"error\">{}</span>", escape(err));
        }
        b.push_str("</figcaption></figure>\n");
    }
    b.push_str("</div>\n");
}

fn inputs(b: &mut String, data: &ReportData) {
    b.push_str("<h2 id=\"inputs\">Inputs</h2>\n<table><tr><th class=\"l\">manifest</th><th>rows</th><th class=\"l\">model</th><th class=\"l\">command line</th></tr>\n");
    for i in &data.inputs {
        let meta = |k: &str| escape(i.metadata.get(k).map_or("", String::as_str));
        let _ = writeln!(
            b,
            "<tr><td class=\"l\"><code>{}</code></td><td>{}</td><td class=\"l\"><code>{}</code></td><td class=\"l\"><code>{}</code></td></tr>",
            escape(&i.path.display().to_string()),
            i.rows,
            meta("pgcm.model"),
            meta("pgcm.command_line")
        );
    }
    b.push_str("</table>\n");
}

/// The detail page of one gallery frame.
pub fn detail(data: &ReportData, w: &WorldSection, e: &GalleryEntry) -> String {
    const UP: &str = "../../";
    let row = &e.row;
    let title = format!("{} · {} · {}", section_title(&w.stats), row.scene_name, row.sample_token);
    let mut b = String::new();
    let _ = writeln!(
        b,
        "<p><a href=\"{UP}index.html#{}\">← back to the report</a></p>\n<h1>{}</h1>\n\
         <p>R {} · status {} · {} camera(s) scored · manifest <code>{}</code></p>",
        anchor(w),
        escape(&title),
        r_cell(row.r, data.threshold),
        escape(&row.status),
        row.cameras_scored,
        escape(&e.manifest.display().to_string())
    );
    if let Some(err) = &row.error {
        let _ = writeln!(b, "<p class=\"error\">{}</p>", escape(err));
    }
    if let Some(d) = &row.drift {
        let _ = writeln!(b, "<p class=\"drift\">Drift estimate: {}</p>", drift_text(row, d));
    }
    let aligned_head = if row.drift.is_some() { "<th>IoU aligned</th>" } else { "" };
    let _ = writeln!(
        b,
        "<h2>Per camera</h2>\n<table><tr><th class=\"l\">camera</th><th>IoU</th><th>IoU redrawn</th>{aligned_head}\
         <th>|M_r|</th><th>|M_s|</th><th>|M_r ∩ M_s|</th><th>|M_r ∪ M_s|</th><th class=\"l\">image</th></tr>",
    );
    for (i, c) in row.cameras.iter().enumerate() {
        let redrawn = e.drawn.as_ref().and_then(|d| d.cameras[i].iou);
        let aligned = if row.drift.is_some() { format!("<td>{}</td>", num(c.iou_aligned)) } else { String::new() };
        let _ = writeln!(
            b,
            "<tr><td class=\"l\">{}</td><td>{}</td><td>{}</td>{aligned}<td>{}</td><td>{}</td><td>{}</td><td>{}</td><td class=\"l\"><code>{}</code></td></tr>",
            CAMERAS[i],
            num(c.iou),
            num(redrawn),
            c.reference_pixels,
            c.segmented_pixels,
            c.intersection,
            c.union,
            escape(&c.image)
        );
    }
    b.push_str(
        "</table>\n<p>IoU is the manifest's; “redrawn” is recomputed from the masks shown here \
                (it differs only if the model or the data changed since scoring).</p>\n",
    );
    b.push_str("<h2>BEV labels</h2>\n");
    match e.drawn.as_ref().map(|d| (&d.bev, &d.bev_error)) {
        Some((Some(bev), _)) => {
            let _ = write!(
                b,
                "<img class=\"bev\" src=\"{UP}{}\" alt=\"BEV labels\">\n<p class=\"legend\">front up, ego white:",
                escape(bev)
            );
            for (c, rgb) in BevClass::ALL.iter().zip(super::gallery::BEV_COLOURS) {
                let _ =
                    write!(b, "<span style=\"background:rgb({},{},{})\"></span>{}", rgb[0], rgb[1], rgb[2], c.name());
            }
            b.push_str("</p>\n");
        }
        Some((None, Some(err))) => {
            let _ = writeln!(b, "<p class=\"error\">{}</p>", escape(err));
        }
        _ => {}
    }
    b.push_str("<h2>Cameras</h2>\n");
    b.push_str(OVERLAY_LEGEND);
    cameras(&mut b, e, UP, true);
    page(&title, &b)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::{InputInfo, PlotFiles};
    use nrseg_schemas::manifest::{CameraScore, ManifestRow};

    #[test]
    fn every_string_from_the_data_is_escaped() {
        let evil = "<img src=x onerror=alert(1)>&";
        let rows = [ManifestRow {
            world: evil.into(),
            scene_name: evil.into(),
            sample_token: evil.into(),
            r: Some(0.1),
            status: "ok".into(),
            cameras: vec![CameraScore { image: evil.into(), ..CameraScore::default() }; 6],
            ..ManifestRow::default()
        }];
        let refs: Vec<&ManifestRow> = rows.iter().collect();
        let entry = GalleryEntry {
            row: rows[0].clone(),
            manifest: evil.into(),
            page: Some(format!("frames/x/{evil}.html")),
            drawn: None,
            draw_error: Some(evil.into()),
        };
        let world = WorldSection {
            key: "x".into(),
            stats: crate::summary::group_stats(evil, evil, &refs, 0.6),
            histogram: crate::summary::histogram(&refs, 4),
            scenes: crate::summary::scene_series(&refs),
            failed: Vec::new(),
            worst: vec![entry.clone()],
            random: Vec::new(),
            plots: PlotFiles { histogram: "h.svg".into(), cameras: "c.svg".into(), scenes: "s.svg".into() },
            drift: None,
        };
        let data = ReportData {
            tool_version: "0",
            threshold: 0.6,
            inputs: vec![InputInfo {
                path: evil.into(),
                rows: 1,
                metadata: [("pgcm.command_line".to_owned(), evil.to_owned())].into(),
            }],
            worlds: vec![world],
        };
        for html in [index(&data), detail(&data, &data.worlds[0], &entry)] {
            assert!(!html.contains("<img src=x"), "{html}");
            assert!(html.contains("&lt;img src=x onerror=alert(1)&gt;&amp;"));
        }
    }
}
