//! report.html in a real browser: headless Chromium (Debian's `chromium`, which `scripts/test-deps`
//! installs) loads the page from disk; the page's own check script decodes every image and
//! counts http(s) resource requests, and the test reads the result from the dumped DOM. Without
//! Chromium the test fails, unless FOVEA_SKIP_BROWSER=1 says to skip it.

use crate::common;
use crate::report_fixture;

use std::path::PathBuf;
use std::process::Command;

fn chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("FOVEA_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    [
        "/usr/bin/chromium",
        "/usr/bin/chromium-browser",
        "/usr/bin/google-chrome",
    ]
    .iter()
    .map(PathBuf::from)
    .find(|p| p.exists())
}

fn attr(dom: &str, name: &str) -> Option<String> {
    let start = dom.find(&format!("{name}=\""))? + name.len() + 2;
    let end = dom[start..].find('"')? + start;
    Some(dom[start..end].to_string())
}

#[test]
fn every_figure_decodes_and_nothing_is_fetched() {
    let Some(browser) = chromium() else {
        if std::env::var("FOVEA_SKIP_BROWSER").as_deref() == Ok("1") {
            eprintln!("FOVEA_SKIP_BROWSER=1: skipping the browser check");
            return;
        }
        panic!("headless Chromium not found at /usr/bin/chromium: install it (`apt-get install -y chromium`, as scripts/test-deps does for root), point FOVEA_CHROMIUM at it, or set FOVEA_SKIP_BROWSER=1 to skip this test");
    };
    let root = common::scratch("report-browser");
    let p = report_fixture::pipeline();
    report_fixture::make_report(&root, &p).unwrap();
    let html_path = root.join("reports/rtiny/report.html");
    let html = std::fs::read_to_string(&html_path).unwrap();

    // Statically: nothing points off the page.
    for bad in [
        "src=\"http",
        "href=\"http",
        "src='http",
        "href='http",
        "url(http",
        "@import",
    ] {
        assert!(!html.contains(bad), "report.html contains {bad}");
    }
    let figures = std::fs::read_dir(root.join("reports/rtiny/figures"))
        .unwrap()
        .count();
    assert_eq!(
        html.matches("<img ").count(),
        figures,
        "every figure is embedded once"
    );

    let profile = root.join("chromium-profile");
    let out = Command::new(&browser)
        .args([
            "--headless",
            "--disable-gpu",
            "--no-sandbox",
            "--no-first-run",
            "--disable-extensions",
            "--disable-background-networking",
            "--disable-sync",
            "--disable-component-update",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(["--virtual-time-budget=10000", "--dump-dom"])
        .arg(format!("file://{}", html_path.display()))
        .output()
        .unwrap_or_else(|e| panic!("cannot start {}: {e}", browser.display()));
    let dom = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && !dom.is_empty(),
        "chromium failed ({}): {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(
        attr(&dom, "data-check").as_deref(),
        Some("done"),
        "the page's check script did not finish:\n{}",
        &dom[..dom.len().min(2000)]
    );
    let images = attr(&dom, "data-images").unwrap();
    assert_eq!(images, figures.to_string(), "images on the page");
    assert_eq!(
        attr(&dom, "data-images-decoded").unwrap(),
        images,
        "every image decodes"
    );
    assert_eq!(
        attr(&dom, "data-network-requests").as_deref(),
        Some("0"),
        "the page fetched nothing over http(s)"
    );
}
