//! Hand-written HTML: a page shell with inline CSS (no external scripts, styles or fonts, so the
//! report opens from disk anywhere) and escaping for every string taken from data.

use std::fmt::Write;

/// The report's style, inlined into every page.
const CSS: &str = "\
body{font-family:sans-serif;margin:1.2em;color:#222;max-width:1500px}\
h1{margin:.2em 0}h2{border-bottom:2px solid #ddd;padding-bottom:.2em;margin-top:1.6em}\
table{border-collapse:collapse;margin:.5em 0;font-size:14px}\
td,th{border:1px solid #ccc;padding:2px 8px;text-align:right}th{background:#f3f3f3}\
.l{text-align:left}code{font-size:12px}\
.plots{display:grid;gap:12px;margin:.5em 0}.plots img{width:100%;max-width:520px;display:block}\
.frame{border:1px solid #ddd;border-radius:4px;margin:10px 0;padding:6px 8px}\
.frame h4{margin:.2em 0 .4em;font-weight:normal}\
.cams{display:grid;grid-template-columns:repeat(3,1fr);gap:8px}\
.cams.large{grid-template-columns:repeat(2,1fr)}\
.pair{display:flex;gap:3px;align-items:flex-start}.pair img{width:50%;display:block}\
figure{margin:0}figcaption{font-size:13px;margin-top:2px}\
.error{color:#b00020}.low{color:#b00020;font-weight:bold}\
.legend{font-size:13px}.legend span{display:inline-block;width:12px;height:12px;margin:0 4px 0 14px;\
vertical-align:middle;border:1px solid #999}\
.bev{width:400px;height:400px;image-rendering:pixelated;display:block}\
";

/// Escapes text for HTML content and double-quoted attribute values.
///
/// ```
/// assert_eq!(pgcm::report::html::escape(r#"<a href="x">&'"#), "&lt;a href=&quot;x&quot;&gt;&amp;&#39;");
/// ```
pub fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// A complete page.
pub fn page(title: &str, body: &str) -> String {
    let mut out = String::with_capacity(body.len() + CSS.len() + 256);
    let _ = write!(
        out,
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n\
         <title>{}</title>\n<style>{CSS}</style>\n</head>\n<body>\n{body}\n</body>\n</html>\n",
        escape(title)
    );
    out
}

/// A number with three decimals, `–` when absent.
pub fn num(v: Option<f64>) -> String {
    v.map_or_else(|| "–".to_owned(), |v| format!("{v:.3}"))
}

/// A share as a percentage, `–` when absent.
pub fn pct(v: Option<f64>) -> String {
    v.map_or_else(|| "–".to_owned(), |v| format!("{:.1}%", 100.0 * v))
}

/// The colour legend of the mask overlays.
pub const OVERLAY_LEGEND: &str = "<p class=\"legend\">Overlays: \
<span style=\"background:rgb(40,230,60)\"></span>M<sub>r</sub> outline (reference: projected BEV road minus boxes) \
<span style=\"background:rgb(40,120,255)\"></span>M<sub>s</sub> outline (segmented road) \
<span style=\"background:rgb(255,0,200)\"></span>disagreement (in one mask only)</p>";
