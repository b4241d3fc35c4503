//! The report as a small document model, rendered twice: as Markdown ([`super::markdown`])
//! and as one self-contained HTML page ([`super::html`]). Building the content once keeps the
//! two in step.

/// One block of the report.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Block {
    /// A heading of level 1-3.
    Heading(u8, String),
    /// A paragraph of plain text.
    Para(String),
    /// A bulleted list of plain-text items.
    List(Vec<String>),
    /// A table; every row has the header's length.
    Table {
        header: Vec<String>,
        rows: Vec<Vec<String>>,
    },
    /// A figure file (relative to the report folder) with its title and one-sentence caption.
    Figure(Figure),
    /// A figure that could not be drawn from this run's outputs, and why.
    Missing { title: String, reason: String },
    /// Preformatted text (the pipeline YAML).
    Code(String),
    /// Blocks that measure time or memory, so they differ between otherwise identical runs
    /// (marked in both renderings so that a comparison can leave them out).
    Timing(Vec<Block>),
}

/// A drawn figure.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Figure {
    /// Path relative to the report folder, `figures/<name>.png`.
    pub file: String,
    pub title: String,
    pub caption: String,
    pub png: Vec<u8>,
}

/// The whole report.
#[derive(Debug, Clone, PartialEq, Default)]
pub(crate) struct Document {
    pub title: String,
    pub blocks: Vec<Block>,
}

impl Document {
    /// Every drawn figure, in document order.
    pub(crate) fn figures(&self) -> Vec<&Figure> {
        fn walk<'a>(blocks: &'a [Block], out: &mut Vec<&'a Figure>) {
            for b in blocks {
                match b {
                    Block::Figure(f) => out.push(f),
                    Block::Timing(inner) => walk(inner, out),
                    _ => {}
                }
            }
        }
        let mut out = Vec::new();
        walk(&self.blocks, &mut out);
        out
    }
}

/// The markers around timing blocks in both renderings.
pub(crate) const TIMING_START: &str = "<!-- fovea:timing -->";
pub(crate) const TIMING_END: &str = "<!-- /fovea:timing -->";

/// `text` with the timing blocks (between [`TIMING_START`] and [`TIMING_END`]) removed: what
/// must be identical between two runs of the same pipeline.
pub fn without_timing(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(start) = rest.find(TIMING_START) {
        out.push_str(&rest[..start]);
        match rest[start..].find(TIMING_END) {
            Some(end) => rest = &rest[start + end + TIMING_END.len()..],
            None => {
                rest = "";
                break;
            }
        }
    }
    out.push_str(rest);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timing_blocks_are_cut_out() {
        let t = format!("a\n{TIMING_START}\n3.2 s\n{TIMING_END}\nb\n{TIMING_START}x{TIMING_END}c");
        assert_eq!(without_timing(&t), "a\n\nb\nc");
        let fig = Figure {
            file: "figures/a.png".into(),
            title: "A".into(),
            caption: "a".into(),
            png: vec![1],
        };
        let doc = Document {
            title: "r".into(),
            blocks: vec![
                Block::Figure(fig.clone()),
                Block::Timing(vec![Block::Figure(fig)]),
            ],
        };
        assert_eq!(doc.figures().len(), 2);
    }
}
