//! The report as one self-contained HTML page (`report.html`): styles inline, every figure
//! embedded as a base64 `data:` URI, no script or font from elsewhere, so the page opens
//! offline and asks for nothing over the network.
//!
//! A small inline script checks the page itself once loaded: it draws every image (which
//! decodes it; a broken one has no size or fails to draw) and counts resources fetched over
//! http(s), and writes the results to `<body>` attributes
//! (`data-images`, `data-images-decoded`, `data-network-requests`, `data-check="done"`), which
//! the browser test reads from the DOM.

use super::doc::{Block, Document, TIMING_END, TIMING_START};

/// Standard base64 (RFC 4648, with padding).
pub(crate) fn base64(bytes: &[u8]) -> String {
    const T: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [
            chunk[0],
            chunk.get(1).copied().unwrap_or(0),
            chunk.get(2).copied().unwrap_or(0),
        ];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for i in 0..4 {
            if i <= chunk.len() {
                out.push(T[((n >> (18 - 6 * i)) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

/// Escapes text for HTML content and attribute values.
pub(crate) fn escape(s: &str) -> String {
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

const STYLE: &str = "body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222;line-height:1.45}\
table{border-collapse:collapse;margin:1em 0;font-size:0.9em}th,td{border:1px solid #ccc;padding:0.25em 0.6em;text-align:left;vertical-align:top}\
th{background:#f2f2f2}figure{margin:1.5em 0}img{max-width:100%;border:1px solid #ddd}figcaption{font-size:0.9em;color:#444}\
pre{background:#f7f7f7;padding:1em;overflow:auto;font-size:0.85em}.missing{border-left:4px solid #d55e00;padding:0.3em 1em;background:#fff6f0}";

const CHECK_SCRIPT: &str = "window.addEventListener('load',function(){\
var imgs=Array.prototype.slice.call(document.images),ok=0;\
var c=document.createElement('canvas');c.width=1;c.height=1;var g=c.getContext('2d');\
imgs.forEach(function(i){if(i.complete&&i.naturalWidth>0&&i.naturalHeight>0){\
try{g.clearRect(0,0,1,1);g.drawImage(i,0,0,1,1);g.getImageData(0,0,1,1);ok++;}catch(e){}}});\
var net=performance.getEntriesByType('resource').filter(function(e){return /^https?:/.test(e.name);}).length;\
var b=document.body;b.setAttribute('data-images',String(imgs.length));\
b.setAttribute('data-images-decoded',String(ok));\
b.setAttribute('data-network-requests',String(net));b.setAttribute('data-check','done');});";

fn block(b: &Block, out: &mut String) {
    match b {
        Block::Heading(level, text) => {
            let l = (*level).clamp(2, 6); // the page title is the only <h1>
            out.push_str(&format!("<h{l}>{}</h{l}>\n", escape(text)));
        }
        Block::Para(text) => out.push_str(&format!("<p>{}</p>\n", escape(text))),
        Block::List(items) => {
            out.push_str("<ul>\n");
            for i in items {
                out.push_str(&format!("<li>{}</li>\n", escape(i)));
            }
            out.push_str("</ul>\n");
        }
        Block::Table { header, rows } => {
            out.push_str("<table>\n<thead><tr>");
            for h in header {
                out.push_str(&format!("<th>{}</th>", escape(h)));
            }
            out.push_str("</tr></thead>\n<tbody>\n");
            for r in rows {
                out.push_str("<tr>");
                for c in r {
                    out.push_str(&format!("<td>{}</td>", escape(c)));
                }
                out.push_str("</tr>\n");
            }
            out.push_str("</tbody>\n</table>\n");
        }
        Block::Figure(f) => {
            out.push_str(&format!(
                "<figure><img alt=\"{}\" src=\"data:image/png;base64,{}\"><figcaption><b>{}.</b> {}</figcaption></figure>\n",
                escape(&f.title),
                base64(&f.png),
                escape(&f.title),
                escape(&f.caption)
            ));
        }
        Block::Missing { title, reason } => {
            out.push_str(&format!(
                "<p class=\"missing\"><b>{}</b>: not drawn: {}.</p>\n",
                escape(title),
                escape(reason)
            ));
        }
        Block::Code(text) => out.push_str(&format!("<pre>{}</pre>\n", escape(text))),
        Block::Timing(inner) => {
            out.push_str(TIMING_START);
            out.push('\n');
            for b in inner {
                block(b, out);
            }
            out.push_str(TIMING_END);
            out.push('\n');
        }
    }
}

/// Renders the document as a self-contained HTML page.
pub(crate) fn render(doc: &Document) -> String {
    let mut out = String::new();
    out.push_str("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n");
    out.push_str(&format!("<title>{}</title>\n", escape(&doc.title)));
    out.push_str(&format!("<style>{STYLE}</style>\n</head>\n<body>\n"));
    out.push_str(&format!("<h1>{}</h1>\n", escape(&doc.title)));
    for b in &doc.blocks {
        block(b, &mut out);
    }
    out.push_str(&format!(
        "<script>{CHECK_SCRIPT}</script>\n</body>\n</html>\n"
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::super::doc::Figure;
    use super::*;

    #[test]
    fn base64_matches_rfc4648_vectors() {
        for (input, want) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(base64(input.as_bytes()), want);
        }
        assert_eq!(base64(&[0xff, 0xfe]), "//4=");
    }

    #[test]
    fn page_embeds_figures_and_escapes_text() {
        let doc = Document {
            title: "R <1>".into(),
            blocks: vec![Block::Figure(Figure {
                file: "figures/a.png".into(),
                title: "Fig \"8\"".into(),
                caption: "a & b".into(),
                png: b"foo".to_vec(),
            })],
        };
        let html = render(&doc);
        assert!(html.contains("<title>R &lt;1&gt;</title>"));
        assert!(html.contains("src=\"data:image/png;base64,Zm9v\""));
        assert!(html.contains("a &amp; b"));
        assert!(!html.contains("http://") && !html.contains("https://"));
    }
}
