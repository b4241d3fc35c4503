//! fovea's one CSV path, through `csv-core` (the parser and writer under the `csv` crate): the
//! train stage's logs (`episodes.csv`, `eval.csv`, `steps.csv`, see `agent::log`), the report's
//! reading of `steps.csv` (`report::tables`) and the sweep's `matrix.csv` and its reading of
//! stages' summary CSVs (`engine::table`) all write and read here.
//!
//! The library does the framing (delimiters, quoting and unquoting, line ends); this module
//! adds what the `csv` crate would (records as strings, their widths, line numbers), and the
//! callers keep their values' text: every field is a value's `Display` text (Rust's
//! shortest round-trip text for floats, so `1` and `-0.0000003`, not `1.0` or `-3e-7`;
//! `true`/`false`; an empty field for a null) and is read back with `FromStr`. We do not
//! serialise rows with serde: the `csv` crate's serde path writes floats with `ryu` (`1.0`,
//! `3e-7`), which would change the bytes of every log already written.
//!
//! Written text: a header line, then one line per row, each ended by `\n`; a field is quoted
//! only when it holds a comma, a quote or a line end. Read text: blank lines are skipped,
//! fields are trimmed, `\r\n` is accepted, and every record must have the header's width.
//! Errors name the file, the line and, for a value, the column.

use std::path::{Path, PathBuf};
use std::str::FromStr;

/// Why a CSV text could not be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub(crate) enum CsvError {
    #[error("{path}: header is `{found}`, expected `{expected}`")]
    Header {
        path: PathBuf,
        found: String,
        expected: String,
    },
    #[error("{path} line {line}: {message}")]
    Line {
        path: PathBuf,
        line: usize,
        message: String,
    },
}

/// Builds the text of one CSV file: the header, then rows (of the header's width: the caller
/// keeps it).
pub(crate) struct CsvWriter {
    core: csv_core::Writer,
    text: Vec<u8>,
}

impl CsvWriter {
    /// A file whose header is `header`'s comma-separated names.
    pub(crate) fn new(header: &str) -> Self {
        Self::with_header(header.split(','))
    }

    /// A file whose header is the given names.
    pub(crate) fn with_header<I, F>(names: I) -> Self
    where
        I: IntoIterator<Item = F>,
        F: AsRef<[u8]>,
    {
        let core = csv_core::WriterBuilder::new()
            .terminator(csv_core::Terminator::Any(b'\n'))
            .quote_style(csv_core::QuoteStyle::Necessary)
            .build();
        let mut w = CsvWriter {
            core,
            text: Vec::new(),
        };
        w.row(names);
        w
    }

    /// Runs one step of the core writer until it has written all it has to.
    fn emit(&mut self, mut step: impl FnMut(&mut csv_core::Writer, &mut [u8]) -> (bool, usize)) {
        let mut buf = [0u8; 1024];
        loop {
            let (done, n) = step(&mut self.core, &mut buf);
            self.text.extend_from_slice(&buf[..n]);
            if done {
                return;
            }
        }
    }

    /// Appends one row; each field is written as given (format values with [`field`] and
    /// [`opt`]).
    pub(crate) fn row<I, F>(&mut self, fields: I)
    where
        I: IntoIterator<Item = F>,
        F: AsRef<[u8]>,
    {
        use csv_core::WriteResult::InputEmpty;
        for (i, f) in fields.into_iter().enumerate() {
            if i > 0 {
                self.emit(|w, out| {
                    let (r, n) = w.delimiter(out);
                    (r == InputEmpty, n)
                });
            }
            // The whole field in one call, so that `Necessary` sees all of it.
            let mut input = f.as_ref();
            self.emit(|w, out| {
                let (r, nin, nout) = w.field(input, out);
                input = &input[nin..];
                (r == InputEmpty, nout)
            });
        }
        self.emit(|w, out| {
            let (r, n) = w.terminator(out);
            (r == InputEmpty, n)
        });
    }

    /// The file's text.
    pub(crate) fn finish(mut self) -> String {
        self.emit(|w, out| {
            let (r, n) = w.finish(out);
            (r == csv_core::WriteResult::InputEmpty, n)
        });
        // Fields are `&str`s or `Display` text, and the writer adds only ASCII.
        String::from_utf8(self.text).expect("CSV fields are UTF-8 text")
    }
}

/// A value's field text: its `Display` text.
pub(crate) fn field<T: std::fmt::Display>(value: T) -> String {
    value.to_string()
}

/// An optional value's field text: empty for `None`.
pub(crate) fn opt<T: std::fmt::Display>(value: Option<T>) -> String {
    value.map_or_else(String::new, |v| v.to_string())
}

/// A parsed CSV text: its header and its records, each with the line it starts on.
#[derive(Debug, Clone)]
pub(crate) struct CsvTable {
    path: PathBuf,
    header: Vec<String>,
    rows: Vec<(usize, Vec<String>)>,
}

/// One record of a [`CsvTable`], reading fields by position and naming the column in errors.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Row<'a> {
    table: &'a CsvTable,
    line: usize,
    fields: &'a [String],
}

/// The records of `text`, each with the line it starts on (from 1) and its trimmed fields;
/// blank lines are skipped.
fn records(text: &str) -> Vec<(usize, Vec<String>)> {
    use csv_core::ReadRecordResult as R;
    let bytes = text.as_bytes();
    let mut core = csv_core::Reader::new();
    let mut input = bytes;
    let (mut out, mut ends) = (vec![0u8; bytes.len().max(64)], vec![0usize; 64]);
    let (mut nout, mut nends) = (0, 0);
    // Where the record being read starts, and the line count up to there.
    let (mut start, mut line, mut counted) = (0, 1, 0);
    let mut records = Vec::new();
    loop {
        let (res, nin, o, e) = core.read_record(input, &mut out[nout..], &mut ends[nends..]);
        input = &input[nin..];
        nout += o;
        nends += e;
        match res {
            // An empty input next finishes the last record, or ends.
            R::InputEmpty => {}
            R::OutputFull => out.resize(out.len() * 2, 0),
            R::OutputEndsFull => ends.resize(ends.len() * 2, 0),
            R::Record => {
                // Skip the blank lines before the record to find its own first line.
                let begin = start
                    + bytes[start..]
                        .iter()
                        .take_while(|b| matches!(b, b'\r' | b'\n'))
                        .count();
                line += bytes[counted..begin]
                    .iter()
                    .filter(|&&b| b == b'\n')
                    .count();
                counted = begin;
                let mut from = 0;
                let fields = ends[..nends]
                    .iter()
                    .map(|&to| {
                        let f = String::from_utf8_lossy(&out[from..to]).trim().to_string();
                        from = to;
                        f
                    })
                    .collect();
                records.push((line, fields));
                start = bytes.len() - input.len();
                (nout, nends) = (0, 0);
            }
            R::End => return records,
        }
    }
}

impl CsvTable {
    /// Parses `text`; `path` only labels errors. Every record must have the header's width
    /// (the first record of another width is an error naming its line).
    pub(crate) fn parse(text: &str, path: &Path) -> Result<Self, CsvError> {
        Self::read(text, path, None, false)
    }

    /// [`CsvTable::parse`] for a file whose header must be exactly `header` (comma-separated
    /// names); a wrong header is reported before any record.
    pub(crate) fn parse_with_header(
        text: &str,
        header: &str,
        path: &Path,
    ) -> Result<Self, CsvError> {
        Self::read(text, path, Some(header), false)
    }

    /// Parses `text` keeping only the records of the header's width (for summary files of
    /// any origin, where a stray line should cost its figures, not the whole table).
    pub(crate) fn parse_lenient(text: &str, path: &Path) -> Result<Self, CsvError> {
        Self::read(text, path, None, true)
    }

    fn read(
        text: &str,
        path: &Path,
        expected: Option<&str>,
        lenient: bool,
    ) -> Result<Self, CsvError> {
        let mut records = records(text).into_iter();
        let header = records.next().map(|(_, h)| h).unwrap_or_default();
        if let Some(expected) = expected {
            if !header.iter().map(String::as_str).eq(expected.split(',')) {
                return Err(CsvError::Header {
                    path: path.to_path_buf(),
                    found: header.join(","),
                    expected: expected.to_string(),
                });
            }
        }
        let mut rows = Vec::new();
        for (line, fields) in records {
            if fields.len() == header.len() {
                rows.push((line, fields));
            } else if !lenient {
                return Err(CsvError::Line {
                    path: path.to_path_buf(),
                    line,
                    message: format!("{} fields, expected {}", fields.len(), header.len()),
                });
            }
        }
        Ok(CsvTable {
            path: path.to_path_buf(),
            header,
            rows,
        })
    }

    /// The header's names.
    pub(crate) fn header(&self) -> &[String] {
        &self.header
    }

    /// The position of column `name` in the header.
    pub(crate) fn column(&self, name: &str) -> Result<usize, CsvError> {
        self.header
            .iter()
            .position(|h| h == name)
            .ok_or_else(|| CsvError::Line {
                path: self.path.clone(),
                line: 1,
                message: format!("no column `{name}` in the header"),
            })
    }

    /// The records, in file order.
    pub(crate) fn rows(&self) -> impl Iterator<Item = Row<'_>> {
        self.rows.iter().map(move |(line, fields)| Row {
            table: self,
            line: *line,
            fields,
        })
    }
}

impl<'a> Row<'a> {
    /// The field at `at` as text (the row has the header's width).
    pub(crate) fn text(&self, at: usize) -> &'a str {
        self.fields.get(at).map_or("", String::as_str)
    }

    /// An error naming this row's line and the column at `at`.
    pub(crate) fn error(&self, at: usize) -> CsvError {
        let column = self.table.header.get(at).map_or("?", String::as_str);
        CsvError::Line {
            path: self.table.path.clone(),
            line: self.line,
            message: format!("column {column}: cannot parse `{}`", self.text(at)),
        }
    }

    /// The field at `at`, parsed.
    pub(crate) fn get<T: FromStr>(&self, at: usize) -> Result<T, CsvError> {
        self.text(at).parse().map_err(|_| self.error(at))
    }

    /// The field at `at`, parsed; `None` when empty.
    pub(crate) fn opt<T: FromStr>(&self, at: usize) -> Result<Option<T>, CsvError> {
        match self.text(at) {
            "" => Ok(None),
            _ => self.get(at).map(Some),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    impl Row<'_> {
        /// The line the record starts on, from 1 (the header's).
        fn line(&self) -> usize {
            self.line
        }
    }

    #[test]
    fn writes_display_text_with_quotes_only_where_needed() {
        let mut w = CsvWriter::new("a,b,c");
        w.row([field(1.0), field(-3.0e-7), opt::<f64>(None)]);
        w.row([field(true), "x,y".to_string(), "say \"hi\"".to_string()]);
        assert_eq!(
            w.finish(),
            "a,b,c\n1,-0.0000003,\ntrue,\"x,y\",\"say \"\"hi\"\"\"\n"
        );
    }

    #[test]
    fn reads_by_column_with_lines_in_errors() {
        let p = Path::new("t.csv");
        let text = "a,b\n1,\n\n\"2,5\",x\r\n3,4\n";
        let t = CsvTable::parse(text, p).unwrap();
        assert_eq!(t.header(), ["a", "b"]);
        let rows: Vec<Row> = t.rows().collect();
        assert_eq!(rows.len(), 3);
        assert_eq!(rows[0].get::<u32>(0), Ok(1));
        assert_eq!(rows[0].opt::<f64>(1), Ok(None));
        assert_eq!(rows[1].text(0), "2,5");
        assert_eq!(rows[1].line(), 4);
        let e = rows[1].get::<f64>(1).unwrap_err();
        assert_eq!(e.to_string(), "t.csv line 4: column b: cannot parse `x`");
        assert_eq!(rows[2].opt::<f64>(1), Ok(Some(4.0)));
        assert!(CsvTable::parse_with_header(text, "a,b", p).is_ok());
        assert_eq!(
            CsvTable::parse_with_header("a,b\n1\n", "a,c", p)
                .unwrap_err()
                .to_string(),
            "t.csv: header is `a,b`, expected `a,c`"
        );
        assert_eq!(
            t.column("z").unwrap_err().to_string(),
            "t.csv line 1: no column `z` in the header"
        );
        let short = "a,b\n1,2\n3\n";
        assert_eq!(
            CsvTable::parse(short, p).unwrap_err().to_string(),
            "t.csv line 3: 1 fields, expected 2"
        );
        assert_eq!(CsvTable::parse_lenient(short, p).unwrap().rows().count(), 1);
        let empty = CsvTable::parse("", p).unwrap();
        assert!(empty.header().is_empty() && empty.rows().next().is_none());
    }
}
