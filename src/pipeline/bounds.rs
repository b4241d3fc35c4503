//! The size and nesting depth of a pipeline file, checked before any YAML parser sees it.
//!
//! Both parsers behind [`super::load`] (serde_yaml for the values, yaml-rust2 for positions)
//! take time quadratic in the nesting depth: 200 KB of `[` kept serde_yaml busy for 51 s
//! before its recursion limit fired. A real pipeline file is a few KB and nests fewer than ten
//! levels, so a file over [`MAX_BYTES`] or nested deeper than [`MAX_DEPTH`] is refused at once
//! by a linear scan of the text, with the line and column where the limit was passed.
//!
//! The scan counts flow collections (`[`, `{`) and block levels (indentation and `- ` item
//! indicators); it skips comments, quoted scalars and block scalars (`|`, `>`), so a bracket
//! in a string never counts. It can only over-count a level here and there (a scalar after
//! `- `), which a limit this far above real files absorbs.

use super::error::{ConfigError, ErrorKind};
use std::io::Read;
use std::path::Path;

/// The largest pipeline file read, in bytes (1 MiB).
pub(crate) const MAX_BYTES: usize = 1 << 20;

/// The deepest nesting of collections a pipeline file may hold.
pub(crate) const MAX_DEPTH: usize = 128;

/// Reads the pipeline file at `path`, refusing one larger than [`MAX_BYTES`] without reading
/// more than that.
pub(super) fn read(path: &Path) -> Result<String, ConfigError> {
    let file = std::fs::File::open(path).map_err(|e| ConfigError::io(path, &e))?;
    let mut text = String::new();
    file.take(MAX_BYTES as u64 + 1)
        .read_to_string(&mut text)
        .map_err(|e| ConfigError::io(path, &e))?;
    if text.len() > MAX_BYTES {
        return Err(too_large(&path.display().to_string()));
    }
    Ok(text)
}

/// Checks that `text` (named `file` in errors) is within [`MAX_BYTES`] and [`MAX_DEPTH`].
pub(super) fn check(text: &str, file: &str) -> Result<(), ConfigError> {
    if text.len() > MAX_BYTES {
        return Err(too_large(file));
    }
    let mut scan = Scan::default();
    for (i, line) in text.split('\n').enumerate() {
        if let Some(column) = scan.line(line.as_bytes()) {
            let column = String::from_utf8_lossy(&line.as_bytes()[..column])
                .chars()
                .count();
            return Err(too_deep(file, i + 1, column + 1));
        }
    }
    Ok(())
}

fn too_large(file: &str) -> ConfigError {
    ConfigError {
        file: file.to_string(),
        line: 1,
        column: 1,
        path: "<document>".to_string(),
        message: format!(
            "the file is larger than the {MAX_BYTES} bytes (1 MiB) a pipeline file may hold"
        ),
        kind: ErrorKind::Limit,
    }
}

fn too_deep(file: &str, line: usize, column: usize) -> ConfigError {
    ConfigError {
        file: file.to_string(),
        line,
        column,
        path: "<document>".to_string(),
        message: format!(
            "collections are nested more than {MAX_DEPTH} levels deep here; a pipeline file \
             needs fewer than ten"
        ),
        kind: ErrorKind::Limit,
    }
}

/// The scan's state between lines.
#[derive(Default)]
struct Scan {
    /// Open flow collections (`[`, `{`).
    flow: usize,
    /// The columns of the open block levels, innermost last.
    block: Vec<usize>,
    /// Inside a quoted scalar that goes on past the line (its quote character).
    quote: Option<u8>,
    /// Inside a block scalar: lines indented deeper than this column belong to it.
    literal: Option<usize>,
}

fn blank(b: u8) -> bool {
    matches!(b, b' ' | b'\t' | b'\r')
}

impl Scan {
    fn depth(&self) -> usize {
        self.flow + self.block.len()
    }

    /// Scans one line; returns the byte column where the depth passed [`MAX_DEPTH`], if it did.
    fn line(&mut self, bytes: &[u8]) -> Option<usize> {
        let indent = bytes.iter().take_while(|&&b| b == b' ').count();
        let rest_blank = bytes[indent..].iter().all(|&b| blank(b));
        if let Some(parent) = self.literal {
            if rest_blank || indent > parent {
                return None;
            }
            self.literal = None;
        }
        let mut j = 0;
        if self.flow == 0 && self.quote.is_none() {
            if rest_blank || bytes[indent] == b'#' {
                return None;
            }
            while self.block.last().is_some_and(|&c| c >= indent) {
                self.block.pop();
            }
            j = indent;
            loop {
                self.block.push(j);
                if self.depth() > MAX_DEPTH {
                    return Some(j);
                }
                let item = bytes[j] == b'-' && bytes.get(j + 1).is_none_or(|&b| blank(b));
                if !item {
                    break;
                }
                j += 1;
                while j < bytes.len() && blank(bytes[j]) {
                    j += 1;
                }
                if j == bytes.len() {
                    return None;
                }
            }
        }
        // Where a collection or quoted scalar may start: after a blank, or inside a flow
        // collection after an indicator (in block context, `a[b` is a plain scalar).
        let at_token = |j: usize, flow: usize| {
            j == 0
                || blank(bytes[j - 1])
                || (flow > 0 && matches!(bytes[j - 1], b'[' | b'{' | b',' | b':'))
        };
        let mut content_end = bytes.len();
        while j < bytes.len() {
            let b = bytes[j];
            match self.quote {
                Some(b'\'') if b == b'\'' => {
                    if bytes.get(j + 1) == Some(&b'\'') {
                        j += 1; // '' is a quote inside the scalar
                    } else {
                        self.quote = None;
                    }
                }
                Some(b'"') if b == b'\\' => j += 1,
                Some(q) if b == q => self.quote = None,
                Some(_) => {}
                None => match b {
                    b'#' if j == 0 || blank(bytes[j - 1]) => {
                        content_end = j;
                        break;
                    }
                    b'\'' | b'"' if at_token(j, self.flow) => self.quote = Some(b),
                    b'[' | b'{' if self.flow > 0 || at_token(j, 0) => {
                        self.flow += 1;
                        if self.depth() > MAX_DEPTH {
                            return Some(j);
                        }
                    }
                    b']' | b'}' if self.flow > 0 => self.flow -= 1,
                    _ => {}
                },
            }
            j += 1;
        }
        if self.flow == 0 && self.quote.is_none() && starts_block_scalar(&bytes[..content_end]) {
            self.literal = Some(indent);
        }
        None
    }
}

/// Whether a line's content ends with a block scalar header (`|`, `>-`, `|2+`, ...).
fn starts_block_scalar(content: &[u8]) -> bool {
    let end = content.len() - content.iter().rev().take_while(|&&b| blank(b)).count();
    let content = &content[..end];
    let start = content.iter().rposition(|&b| blank(b)).map_or(0, |p| p + 1);
    let token = &content[start..];
    matches!(token.first(), Some(b'|' | b'>'))
        && token[1..]
            .iter()
            .all(|&b| b == b'-' || b == b'+' || b.is_ascii_digit())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::ErrorKind;
    use std::time::{Duration, Instant};

    #[test]
    fn two_hundred_kb_of_open_brackets_are_refused_at_once() {
        let text = format!("name: x\nstages: {}", "[".repeat(200_000));
        let start = Instant::now();
        let e = crate::pipeline::parse(&text, "deep.yaml").unwrap_err();
        assert!(
            start.elapsed() < Duration::from_secs(2),
            "{:?}",
            start.elapsed()
        );
        assert_eq!(e.kind, ErrorKind::Limit, "{e}");
        assert_eq!((e.file.as_str(), e.line), ("deep.yaml", 2), "{e}");
        assert!(e.to_string().contains("nested more than 128 levels"), "{e}");
    }

    #[test]
    fn deep_block_nesting_is_refused_and_real_nesting_is_not() {
        let mut deep = String::new();
        for i in 0..200 {
            deep.push_str(&format!("{}a:\n", "  ".repeat(i)));
        }
        let e = check(&deep, "d.yaml").unwrap_err();
        assert_eq!(
            (e.kind, e.line, e.column),
            (ErrorKind::Limit, 129, 257),
            "{e}"
        );
        let items = format!("{}1\n", "- ".repeat(200));
        assert!(check(&items, "d.yaml").is_err());

        // Brackets in quotes, comments and block scalars are text, not collections.
        let many = "[".repeat(300);
        let fine = format!(
            "a: '{many}'\nb: \"{many}\\\"\"\nc: x # {many}\nd: |\n  {many}\n   {many}\ne: it's{many}\n  f: [[1], {{g: [2]}}]\n"
        );
        check(&fine, "f.yaml").unwrap();
    }

    #[test]
    fn a_file_over_one_mib_is_refused_naming_it() {
        let dir = std::env::temp_dir().join(format!("fovea-bounds-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("big.yaml");
        let mut text = "name: big\n".to_string();
        while text.len() <= MAX_BYTES {
            text.push_str("# padding padding padding padding padding padding padding padding\n");
        }
        std::fs::write(&path, &text).unwrap();
        let e = crate::pipeline::load(&path).unwrap_err();
        assert_eq!(e.kind, ErrorKind::Limit, "{e}");
        assert!(
            e.to_string()
                .starts_with(&format!("{}:1:1:", path.display())),
            "{e}"
        );
        assert!(e.message.contains("1 MiB"), "{e}");
        let e = crate::pipeline::parse(&text, "big.yaml").unwrap_err();
        assert_eq!(e.kind, ErrorKind::Limit, "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
