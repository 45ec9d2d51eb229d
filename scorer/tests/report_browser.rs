//! The report in a real browser: Debian's headless Chromium opens it from disk, every page the
//! front page links to loads, every image on them loads, and no page writes to the console. A
//! screenshot of the front page is kept at `<target>/test-artefacts/report.png` (the report
//! itself beside it) for a person to look at.
//!
//! Chromium is installed by `scripts/setup.sh` (`just setup`); without it this test fails and
//! says so instead of passing silently.

mod report_common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use report_common::{report_ok, score};

const CHROMIUM: &str = "/usr/bin/chromium";

/// Loads `report/index.html` and then every page it links to in an iframe, and writes what each
/// page holds (title, each image's load state) into `#result`, URI-encoded JSON.
const HARNESS: &str = r##"<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>harness</title></head><body>
<pre id="result">pending</pre>
<iframe id="frame" width="1400" height="1000"></iframe>
<script>
const frame = document.getElementById("frame");
const queue = ["report/index.html"];
const seen = new Set(queue);
const results = [];
frame.onload = () => {
  const r = { page: queue[0] };
  try {
    const doc = frame.contentDocument;
    r.title = doc.title;
    r.images = Array.from(doc.images).map(i => ({ src: i.getAttribute("src"), ok: i.complete && i.naturalWidth > 0 }));
    if (queue[0] === "report/index.html") {
      for (const a of doc.querySelectorAll("a[href]")) {
        const href = a.getAttribute("href").split("#")[0];
        if (href && !seen.has("report/" + href)) { seen.add("report/" + href); queue.push("report/" + href); }
      }
    }
  } catch (e) { r.error = String(e); }
  results.push(r);
  queue.shift();
  if (queue.length > 0) { frame.src = queue[0]; }
  else { document.getElementById("result").textContent = encodeURIComponent(JSON.stringify(results)); }
};
frame.src = queue[0];
</script></body></html>
"##;

fn chromium(user_data: &Path) -> Command {
    assert!(
        Path::new(CHROMIUM).is_file(),
        "chromium is missing ({CHROMIUM}): run `just setup` (scripts/setup.sh installs Debian's chromium) \
         or `apt-get install chromium`"
    );
    let mut c = Command::new(CHROMIUM);
    c.args([
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--hide-scrollbars",
    ])
    .arg(format!("--user-data-dir={}", user_data.display()));
    c
}

/// Runs a command to its end, killing it after `limit`; returns (stdout, stderr).
fn run_for(mut c: Command, limit: Duration) -> (String, String) {
    let mut child = c.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let (mut out, mut err) = (child.stdout.take().unwrap(), child.stderr.take().unwrap());
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        std::io::Read::read_to_string(&mut out, &mut s).unwrap();
        s
    });
    let err_reader = std::thread::spawn(move || {
        let mut s = String::new();
        std::io::Read::read_to_string(&mut err, &mut s).unwrap();
        s
    });
    let start = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > limit {
            child.kill().unwrap();
            child.wait().unwrap();
            panic!("chromium did not finish in {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    (reader.join().unwrap(), err_reader.join().unwrap())
}

fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%' && i + 2 < b.len() {
            out.push(u8::from_str_radix(&s[i + 1..i + 3], 16).unwrap());
            i += 3;
        } else {
            out.push(b[i]);
            i += 1;
        }
    }
    String::from_utf8(out).unwrap()
}

fn files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() { out.extend(files(&p)) } else { out.push(p) }
    }
    out
}

/// The values of `attr="..."` in `html`.
fn attributes<'a>(html: &'a str, attr: &str) -> Vec<&'a str> {
    let key = format!(" {attr}=\"");
    html.match_indices(&key)
        .map(|(i, _)| {
            let rest = &html[i + key.len()..];
            &rest[..rest.find('"').unwrap()]
        })
        .collect()
}

/// Outside the browser: no page has a script or refers to anything outside the report folder,
/// and every relative reference exists.
fn check_self_contained(report: &Path) {
    let pages: Vec<PathBuf> =
        files(report).into_iter().filter(|p| p.extension().is_some_and(|e| e == "html")).collect();
    assert!(pages.len() > 1, "front page and detail pages");
    for page in &pages {
        let html = std::fs::read_to_string(page).unwrap();
        assert!(
            !html.contains("<script") && !html.contains("<link") && !html.contains("@import") && !html.contains("url("),
            "{}",
            page.display()
        );
        for target in attributes(&html, "src").into_iter().chain(attributes(&html, "href")) {
            assert!(
                !target.contains("//") && !target.starts_with('/'),
                "{}: {target} leaves the report",
                page.display()
            );
            let file = target.split('#').next().unwrap();
            if !file.is_empty() {
                let resolved = page.parent().unwrap().join(file).canonicalize().unwrap();
                assert!(
                    resolved.starts_with(report.canonicalize().unwrap()) && resolved.is_file(),
                    "{}: {target}",
                    page.display()
                );
            }
        }
    }
    for svg in files(report).into_iter().filter(|p| p.extension().is_some_and(|e| e == "svg")) {
        let text = std::fs::read_to_string(&svg).unwrap();
        assert!(!text.contains("<image") && !text.contains("<script") && !text.contains("href"), "{}", svg.display());
    }
}

#[test]
fn the_report_loads_in_chromium_without_errors() {
    let dir = tempfile::tempdir().unwrap();
    let manifests = [score("perldiff", dir.path()), score("bevcontrol", dir.path())];
    let report = dir.path().join("report");
    report_ok(&manifests, &report, &["--worst", "6", "--random", "3"]);
    check_self_contained(&report);

    let harness = dir.path().join("harness.html");
    std::fs::write(&harness, HARNESS).unwrap();
    let mut c = chromium(&dir.path().join("profile-1"));
    c.args([
        "--allow-file-access-from-files",
        "--enable-logging=stderr",
        "--v=0",
        "--virtual-time-budget=60000",
        "--dump-dom",
    ])
    .arg(format!("file://{}", harness.display()));
    let (dom, log) = run_for(c, Duration::from_mins(4));
    let start = dom.find("<pre id=\"result\">").unwrap_or_else(|| panic!("no harness output: {dom}\n{log}")) + 17;
    let encoded = &dom[start..start + dom[start..].find("</pre>").unwrap()];
    assert_ne!(encoded, "pending", "the harness did not finish: {log}");
    let pages: serde_json::Value = serde_json::from_str(&percent_decode(encoded)).unwrap();
    let pages = pages.as_array().unwrap();
    let details = pages.iter().filter(|p| p["page"].as_str().unwrap().contains("/frames/")).count();
    assert_eq!(details, 2 * (6 + 3), "every gallery frame's detail page was visited");
    for p in pages {
        assert!(p["error"].is_null(), "{}: {}", p["page"], p["error"]);
        assert!(!p["title"].as_str().unwrap().is_empty(), "{} has no title (did it load?)", p["page"]);
        let images = p["images"].as_array().unwrap();
        assert!(!images.is_empty(), "{} shows no image", p["page"]);
        let broken: Vec<&serde_json::Value> = images.iter().filter(|i| i["ok"] != true).collect();
        assert!(broken.is_empty(), "{}: images that did not load: {broken:?}", p["page"]);
    }
    let report_url = format!("file://{}", report.display());
    let console: Vec<&str> = log.lines().filter(|l| l.contains(":CONSOLE") && l.contains(&report_url)).collect();
    assert!(console.is_empty(), "console messages from the report: {console:#?}");

    let artefacts = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).parent().unwrap().join("test-artefacts");
    std::fs::create_dir_all(&artefacts).unwrap();
    let shot = artefacts.join("report.png");
    let _ = std::fs::remove_file(&shot);
    let mut c = chromium(&dir.path().join("profile-2"));
    c.args(["--window-size=1400,2000", "--virtual-time-budget=10000"])
        .arg(format!("--screenshot={}", shot.display()))
        .arg(format!("file://{}/index.html", report.display()));
    let (_, log) = run_for(c, Duration::from_mins(2));
    let png = std::fs::read(&shot).unwrap_or_else(|e| panic!("no screenshot {}: {e}\n{log}", shot.display()));
    assert!(png.starts_with(b"\x89PNG") && png.len() > 10_000, "{} is no screenshot", shot.display());
    let kept = artefacts.join("report");
    let _ = std::fs::remove_dir_all(&kept);
    for f in files(&report) {
        let to = kept.join(f.strip_prefix(&report).unwrap());
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        std::fs::copy(&f, &to).unwrap();
    }
    eprintln!("screenshot: {}; report: {}", shot.display(), kept.join("index.html").display());
}
