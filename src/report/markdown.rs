//! The report as Markdown (`report.md`), figures referenced as `figures/*.png`.

use super::doc::{Block, Document, TIMING_END, TIMING_START};

/// Escapes the characters that would break a table cell or start markup.
fn cell(s: &str) -> String {
    s.replace('|', "\\|").replace('\n', " ")
}

fn block(b: &Block, out: &mut String) {
    match b {
        Block::Heading(level, text) => {
            out.push_str(&"#".repeat((*level).clamp(1, 6) as usize));
            out.push(' ');
            out.push_str(text);
            out.push_str("\n\n");
        }
        Block::Para(text) => {
            out.push_str(text);
            out.push_str("\n\n");
        }
        Block::List(items) => {
            for i in items {
                out.push_str("- ");
                out.push_str(i);
                out.push('\n');
            }
            out.push('\n');
        }
        Block::Table { header, rows } => {
            let line = |cells: &[String]| {
                format!(
                    "| {} |\n",
                    cells
                        .iter()
                        .map(|c| cell(c))
                        .collect::<Vec<_>>()
                        .join(" | ")
                )
            };
            out.push_str(&line(header));
            out.push_str(&format!("|{}\n", "---|".repeat(header.len())));
            for r in rows {
                out.push_str(&line(r));
            }
            out.push('\n');
        }
        Block::Figure(f) => {
            out.push_str(&format!("![{}]({})\n\n", f.title, f.file));
            out.push_str(&format!("*{}.* {}\n\n", f.title, f.caption));
        }
        Block::Missing { title, reason } => {
            out.push_str(&format!("> **{title}**: not drawn: {reason}.\n\n"));
        }
        Block::Code(text) => {
            out.push_str("```yaml\n");
            out.push_str(text);
            if !text.ends_with('\n') {
                out.push('\n');
            }
            out.push_str("```\n\n");
        }
        Block::Timing(inner) => {
            out.push_str(TIMING_START);
            out.push_str("\n\n");
            for b in inner {
                block(b, out);
            }
            out.push_str(TIMING_END);
            out.push_str("\n\n");
        }
    }
}

/// Renders the document as Markdown.
pub(crate) fn render(doc: &Document) -> String {
    let mut out = format!("# {}\n\n", doc.title);
    for b in &doc.blocks {
        block(b, &mut out);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_tables_figures_and_timing() {
        let doc = Document {
            title: "Report".into(),
            blocks: vec![
                Block::Table {
                    header: vec!["a".into(), "b|c".into()],
                    rows: vec![vec!["1".into(), "2".into()]],
                },
                Block::Timing(vec![Block::Para("3 s".into())]),
                Block::Missing {
                    title: "Fig 19".into(),
                    reason: "no steps.csv".into(),
                },
            ],
        };
        let md = render(&doc);
        assert!(md.contains("| a | b\\|c |\n|---|---|\n| 1 | 2 |\n"), "{md}");
        assert!(md.contains(&format!("{TIMING_START}\n\n3 s\n\n{TIMING_END}")));
        assert!(md.contains("> **Fig 19**: not drawn: no steps.csv."));
    }
}
