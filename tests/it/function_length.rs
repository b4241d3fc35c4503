//! Stage files, the engine and the CLI stay thin shells (ARCHITECTURE.md, "Code Map"): no
//! function in `src/stage/`, `src/engine/` or `src/main.rs` is longer than
//! [`MAX_LINES`] lines, from its `fn` line to its closing brace. A loop that grows past that
//! belongs in `agent/` or `evaluation/`, a long match in functions of its own.

use std::path::{Path, PathBuf};

/// The longest function allowed in the shell layers, in lines.
const MAX_LINES: usize = 80;

/// The code of `src` with comments, string literals and character literals blanked out (each
/// replaced by spaces, newlines kept), so braces and `fn` in them are not counted.
fn code_only(src: &str) -> String {
    let b = src.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    let blank = |out: &mut Vec<u8>, s: &[u8]| {
        out.extend(s.iter().map(|&c| if c == b'\n' { b'\n' } else { b' ' }))
    };
    while i < b.len() {
        let rest = &b[i..];
        let end = if rest.starts_with(b"//") {
            rest.iter().position(|&c| c == b'\n').unwrap_or(rest.len())
        } else if rest.starts_with(b"/*") {
            block_comment_len(rest)
        } else if rest[0] == b'"' {
            string_len(rest)
        } else if rest[0] == b'\'' {
            char_literal_len(rest).unwrap_or(0)
        } else if i > 0 && is_ident(b[i - 1]) {
            0 // a `b` or `r` inside an identifier is no literal prefix
        } else if rest.starts_with(b"b\"") {
            1 + string_len(&rest[1..])
        } else if rest.starts_with(b"b'") {
            char_literal_len(&rest[1..]).map_or(0, |n| n + 1)
        } else {
            raw_string_len(rest).unwrap_or(0)
        };
        if end == 0 {
            out.push(b[i]);
            i += 1;
        } else {
            blank(&mut out, &rest[..end]);
            i += end;
        }
    }
    String::from_utf8(out).expect("blanking keeps UTF-8 (only ASCII is replaced)")
}

fn is_ident(c: u8) -> bool {
    c.is_ascii_alphanumeric() || c == b'_'
}

/// Length of a (nested) block comment at the start of `s`.
fn block_comment_len(s: &[u8]) -> usize {
    let (mut depth, mut i) = (0, 0);
    while i < s.len() {
        if s[i..].starts_with(b"/*") {
            depth += 1;
            i += 2;
        } else if s[i..].starts_with(b"*/") {
            depth -= 1;
            i += 2;
            if depth == 0 {
                return i;
            }
        } else {
            i += 1;
        }
    }
    s.len()
}

/// Length of a `"..."` literal at the start of `s`, escapes included.
fn string_len(s: &[u8]) -> usize {
    let mut i = 1;
    while i < s.len() {
        match s[i] {
            b'\\' => i += 2,
            b'"' => return i + 1,
            _ => i += 1,
        }
    }
    s.len()
}

/// Length of a raw string `r"..."`, `r#"..."#` (or `br...`) at the start of `s`, if one is.
fn raw_string_len(s: &[u8]) -> Option<usize> {
    let start = if s.starts_with(b"br") {
        2
    } else if s.starts_with(b"r") {
        1
    } else {
        return None;
    };
    let hashes = s[start..].iter().take_while(|&&c| c == b'#').count();
    if s.get(start + hashes) != Some(&b'"') {
        return None;
    }
    let close: Vec<u8> = std::iter::once(b'"')
        .chain(std::iter::repeat_n(b'#', hashes))
        .collect();
    let body = start + hashes + 1;
    let at = s[body..]
        .windows(close.len())
        .position(|w| w == close.as_slice())?;
    Some(body + at + close.len())
}

/// Length of a character literal (`'x'`, `'\n'`, `'\u{1F600}'`) at the start of `s`; None for
/// a lifetime (`'a`).
fn char_literal_len(s: &[u8]) -> Option<usize> {
    if s.get(1) == Some(&b'\\') {
        let close = s[2..].iter().position(|&c| c == b'\'')?;
        return Some(close + 3);
    }
    let len = std::str::from_utf8(&s[1..s.len().min(5)])
        .or_else(|e| std::str::from_utf8(&s[1..1 + e.valid_up_to()]))
        .ok()?
        .chars()
        .next()?
        .len_utf8();
    (s.get(1 + len) == Some(&b'\'')).then_some(len + 2)
}

/// Every function with a body in `code` (as [`code_only`] leaves it): its name, first line
/// (1-based) and length in lines.
fn functions(code: &str) -> Vec<(String, usize, usize)> {
    let b = code.as_bytes();
    let line_of = |at: usize| code[..at].matches('\n').count() + 1;
    let mut out = Vec::new();
    let mut search = 0;
    while let Some(at) = code[search..].find("fn ").map(|k| k + search) {
        search = at + 3;
        if at > 0 && is_ident(b[at - 1]) {
            continue;
        }
        let name: String = code[at + 3..]
            .chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_')
            .collect();
        if name.is_empty() {
            continue; // `fn(` in a type
        }
        // The body starts at the first `{` before any `;` (a declaration has none).
        let Some(open) = code[at..].find(['{', ';']).map(|k| k + at) else {
            continue;
        };
        if b[open] == b';' {
            continue;
        }
        let mut depth = 0usize;
        let close = (open..b.len()).find(|&k| {
            match b[k] {
                b'{' => depth += 1,
                b'}' => depth -= 1,
                _ => {}
            }
            depth == 0
        });
        if let Some(close) = close {
            out.push((name, line_of(at), line_of(close) - line_of(at) + 1));
        }
    }
    out
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("read src folder") {
        let path = entry.expect("folder entry").path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

#[test]
fn no_function_in_the_shell_layers_is_over_80_lines() {
    let src = crate::common::repo_root().join("src");
    let mut files = vec![src.join("main.rs")];
    rust_files(&src.join("stage"), &mut files);
    rust_files(&src.join("engine"), &mut files);
    let mut long = Vec::new();
    let mut counted = 0;
    for file in &files {
        let text = std::fs::read_to_string(file).expect("read source file");
        for (name, line, len) in functions(&code_only(&text)) {
            counted += 1;
            if len > MAX_LINES {
                let rel = file
                    .strip_prefix(crate::common::repo_root())
                    .unwrap_or(file);
                long.push(format!("{}:{line} {name}: {len} lines", rel.display()));
            }
        }
    }
    assert!(
        counted > 50,
        "only {counted} functions found: the scanner is broken"
    );
    assert!(
        long.is_empty(),
        "functions over {MAX_LINES} lines in src/stage, src/engine or src/main.rs (split them \
         by concept, or move the loop into agent/ or evaluation/):\n{}",
        long.join("\n")
    );
}

#[test]
fn the_scanner_measures_bodies_and_skips_literals_and_comments() {
    let src = r##"
fn short() { let s = "}"; let c = '}'; } // fn fake() {
/* fn hidden() { */
pub(crate) fn long<'a>(x: &'a str) -> &'a str {
    let r = r#"{"#;
    let b = b'{';
    x
}
fn declared();
"##;
    let found = functions(&code_only(src));
    let names: Vec<(&str, usize)> = found.iter().map(|(n, _, l)| (n.as_str(), *l)).collect();
    assert_eq!(names, [("short", 1), ("long", 5)]);
}
