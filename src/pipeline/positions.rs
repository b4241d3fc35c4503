//! Where each node of a pipeline file sits: a map from field path to line and column.
//!
//! serde_yaml reports a position only for the error it stops at, and loses even that inside the
//! internally tagged `StageConfig` (the tag forces serde to buffer the stage's content). The
//! value checks run after parsing need positions too. So the text is walked once more with
//! yaml-rust2's marked events, which give every node's position, and the walk records
//! `path -> (key position, value position)`. The same walk finds what serde_yaml reports without
//! a position: duplicate keys, non-scalar keys and extra documents.

use super::path::FieldPath;
use std::collections::{BTreeMap, BTreeSet};
use yaml_rust2::parser::{MarkedEventReceiver, Parser};
use yaml_rust2::scanner::{Marker, TScalarStyle};
use yaml_rust2::Event;

/// A 1-based line and column (columns in characters).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) struct Pos {
    pub line: usize,
    pub column: usize,
}

impl Pos {
    /// The start of the file: where an error with no better place points.
    pub(crate) const START: Pos = Pos { line: 1, column: 1 };

    fn from_marker(m: &Marker) -> Pos {
        // yaml-rust2 counts lines from 1 but columns from 0.
        Pos {
            line: m.line().max(1),
            column: m.col() + 1,
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Node {
    /// Where the key naming this node starts (None for sequence items and the root).
    key: Option<Pos>,
    /// Where the value starts: the scalar, the `[`/`{`, the first `-`, or a block mapping's
    /// first key.
    value: Pos,
}

/// Positions of the nodes of one YAML document.
#[derive(Debug, Clone, Default)]
pub(crate) struct PositionMap {
    nodes: BTreeMap<FieldPath, Node>,
    /// Nodes written as an alias (`*name`): what lies below them has no positions of its own.
    aliases: BTreeSet<FieldPath>,
}

impl PositionMap {
    /// Whether the value at `path` was written in the file, directly or inside an alias; false
    /// for a value that serde filled in by default.
    pub(crate) fn is_written(&self, path: &FieldPath) -> bool {
        self.nodes.contains_key(path) || self.aliases.iter().any(|a| path.starts_with(a))
    }

    /// Where the value at `path` starts, or, when the file has no such node (a default, or a
    /// node inside an alias), where its nearest written ancestor starts.
    pub(crate) fn value_pos(&self, path: &FieldPath) -> Pos {
        let mut p = path.clone();
        loop {
            if let Some(n) = self.nodes.get(&p) {
                return n.value;
            }
            if p.is_root() {
                return Pos::START;
            }
            p = p.parent();
        }
    }

    /// Where the key naming `path` starts; falls back like [`PositionMap::value_pos`].
    pub(crate) fn key_pos(&self, path: &FieldPath) -> Pos {
        match self.nodes.get(path) {
            Some(Node { key: Some(k), .. }) => *k,
            _ => self.value_pos(path),
        }
    }
}

/// A structural problem serde_yaml reports without a position, or not at all.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum StructureIssue {
    DuplicateKey {
        path: FieldPath,
        at: Pos,
        first: Pos,
    },
    NonScalarKey {
        path: FieldPath,
        at: Pos,
    },
    ExtraDocument {
        at: Pos,
    },
}

/// A YAML syntax error as yaml-rust2 saw it, with the path it was inside.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ScanFailure {
    pub at: Pos,
    pub path: FieldPath,
    pub message: String,
}

/// What walking the text found.
#[derive(Debug, Clone, Default)]
pub(crate) struct Walk {
    pub map: PositionMap,
    /// The first structural issue, in document order.
    pub issue: Option<StructureIssue>,
    pub scan_failure: Option<ScanFailure>,
}

enum Frame {
    Map {
        path: FieldPath,
        /// The key just read, waiting for its value.
        pending_key: Option<(String, Pos)>,
        seen: BTreeMap<String, Pos>,
        /// A block mapping's start mark is unreliable (yaml-rust2 puts it after the first key),
        /// so its value position is taken from its first key instead.
        fix_value_from_first_key: bool,
    },
    Seq {
        path: FieldPath,
        next: usize,
    },
}

struct Recorder<'a> {
    chars: &'a [char],
    walk: Walk,
    stack: Vec<Frame>,
    documents: usize,
    /// Set once the walk cannot assign paths any more (second document, non-scalar key).
    stopped: bool,
}

impl Recorder<'_> {
    fn note_issue(&mut self, issue: StructureIssue) {
        if self.walk.issue.is_none() {
            self.walk.issue = Some(issue);
        }
    }

    /// The path the parser is inside right now (for syntax errors).
    fn current_path(&self) -> FieldPath {
        match self.stack.last() {
            None => FieldPath::root(),
            Some(Frame::Map {
                path,
                pending_key: Some((k, _)),
                ..
            }) => path.key(k),
            Some(Frame::Map { path, .. }) => path.clone(),
            Some(Frame::Seq { path, .. }) => path.clone(),
        }
    }

    fn on_node(&mut self, ev: &Event, mark: &Marker) {
        let at = Pos::from_marker(mark);
        // Is this node a key, or a value (and at which path)?
        let (path, key_pos) = match self.stack.last_mut() {
            None => (FieldPath::root(), None),
            Some(Frame::Seq { path, next }) => {
                let p = path.index(*next);
                *next += 1;
                (p, None)
            }
            Some(Frame::Map {
                path,
                seen,
                fix_value_from_first_key,
                pending_key,
            }) => match pending_key.take() {
                Some((k, kpos)) => (path.key(&k), Some(kpos)),
                None => {
                    let map_path = path.clone();
                    let Event::Scalar(k, ..) = ev else {
                        self.note_issue(StructureIssue::NonScalarKey { path: map_path, at });
                        self.stopped = true;
                        return;
                    };
                    let first_key = seen.is_empty();
                    let duplicate = seen.insert(k.clone(), at);
                    *pending_key = Some((k.clone(), at));
                    if first_key && *fix_value_from_first_key {
                        if let Some(n) = self.walk.map.nodes.get_mut(&map_path) {
                            n.value = at;
                        }
                    }
                    if let Some(first) = duplicate {
                        self.note_issue(StructureIssue::DuplicateKey {
                            path: map_path.key(k),
                            at,
                            first,
                        });
                    }
                    return;
                }
            },
        };
        let value = match ev {
            // A value left empty (`key:`) is marked at the next token, often on a later line;
            // the key is where the user will look.
            Event::Scalar(s, TScalarStyle::Plain, ..) if s.is_empty() => key_pos.unwrap_or(at),
            _ => at,
        };
        self.walk.map.nodes.insert(
            path.clone(),
            Node {
                key: key_pos,
                value,
            },
        );
        if matches!(ev, Event::Alias(..)) {
            self.walk.map.aliases.insert(path.clone());
        }
        match ev {
            Event::MappingStart(..) => self.stack.push(Frame::Map {
                path,
                pending_key: None,
                seen: BTreeMap::new(),
                fix_value_from_first_key: self.chars.get(mark.index()) != Some(&'{'),
            }),
            Event::SequenceStart(..) => self.stack.push(Frame::Seq { path, next: 0 }),
            _ => {}
        }
    }
}

impl MarkedEventReceiver for Recorder<'_> {
    fn on_event(&mut self, ev: Event, mark: Marker) {
        if self.stopped {
            return;
        }
        match ev {
            Event::DocumentStart => {
                self.documents += 1;
                if self.documents > 1 {
                    self.note_issue(StructureIssue::ExtraDocument {
                        at: Pos::from_marker(&mark),
                    });
                    self.stopped = true;
                }
            }
            Event::Scalar(..)
            | Event::Alias(..)
            | Event::MappingStart(..)
            | Event::SequenceStart(..) => self.on_node(&ev, &mark),
            Event::MappingEnd | Event::SequenceEnd => {
                self.stack.pop();
            }
            Event::Nothing | Event::StreamStart | Event::StreamEnd | Event::DocumentEnd => {}
        }
    }
}

/// Walks `text` and records every node's position. Never fails: a syntax error ends the walk
/// and is reported in [`Walk::scan_failure`], with the positions recorded up to it.
pub(crate) fn walk(text: &str) -> Walk {
    let chars: Vec<char> = text.chars().collect();
    let mut rec = Recorder {
        chars: &chars,
        walk: Walk::default(),
        stack: Vec::new(),
        documents: 0,
        stopped: false,
    };
    let mut parser = Parser::new_from_str(text);
    if let Err(e) = parser.load(&mut rec, true) {
        let failure = ScanFailure {
            at: Pos::from_marker(e.marker()),
            path: rec.current_path(),
            message: e.info().to_string(),
        };
        rec.walk.scan_failure = Some(failure);
    }
    rec.walk
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(s: &str) -> FieldPath {
        FieldPath::from_dotted(s)
    }

    const DOC: &str = "name: quick\nstages:\n  render:\n    kind: render\n    inputs: [simulate]\n    lighting:\n      ambient:\n        - 0.1\n        - 0.3\n    empty:\n    flow: {a: 1}\n";

    #[test]
    fn records_keys_and_values() {
        let w = walk(DOC);
        assert!(w.issue.is_none() && w.scan_failure.is_none());
        let m = &w.map;
        assert_eq!(m.key_pos(&p("name")), Pos { line: 1, column: 1 });
        assert_eq!(m.value_pos(&p("name")), Pos { line: 1, column: 7 });
        // A block mapping's value starts at its first key.
        assert_eq!(m.value_pos(&p("stages")), Pos { line: 3, column: 3 });
        assert_eq!(m.value_pos(&p("stages.render")), Pos { line: 4, column: 5 });
        assert_eq!(
            m.key_pos(&p("stages.render.kind")),
            Pos { line: 4, column: 5 }
        );
        assert_eq!(
            m.value_pos(&p("stages.render.kind")),
            Pos {
                line: 4,
                column: 11
            }
        );
        assert_eq!(
            m.value_pos(&p("stages.render.inputs")),
            Pos {
                line: 5,
                column: 13
            }
        );
        assert_eq!(
            m.value_pos(&p("stages.render.inputs").index(0)),
            Pos {
                line: 5,
                column: 14
            }
        );
        assert_eq!(
            m.value_pos(&p("stages.render.lighting.ambient")),
            Pos { line: 8, column: 9 }
        );
        assert_eq!(
            m.value_pos(&p("stages.render.lighting.ambient").index(1)),
            Pos {
                line: 9,
                column: 11
            }
        );
        // An empty value points at its key, not at the next line.
        assert_eq!(
            m.value_pos(&p("stages.render.empty")),
            Pos {
                line: 10,
                column: 5
            }
        );
        // A flow mapping starts at its brace.
        assert_eq!(
            m.value_pos(&p("stages.render.flow")),
            Pos {
                line: 11,
                column: 11
            }
        );
        assert_eq!(
            m.value_pos(&p("stages.render.flow.a")),
            Pos {
                line: 11,
                column: 15
            }
        );
    }

    #[test]
    fn missing_nodes_fall_back_to_their_nearest_ancestor() {
        let m = walk(DOC).map;
        assert!(!m.is_written(&p("stages.render.optics.noise_sigma")));
        assert!(m.is_written(&p("stages.render.lighting.ambient").index(0)));
        assert_eq!(
            m.value_pos(&p("stages.render.optics.noise_sigma")),
            m.value_pos(&p("stages.render"))
        );
        assert_eq!(
            m.key_pos(&p("stages.render.optics")),
            m.value_pos(&p("stages.render"))
        );
    }

    #[test]
    fn finds_duplicate_keys_extra_documents_and_syntax_errors() {
        let w = walk("a: 1\nb:\n  c: 1\n  c: 2\n");
        assert_eq!(
            w.issue,
            Some(StructureIssue::DuplicateKey {
                path: p("b.c"),
                at: Pos { line: 4, column: 3 },
                first: Pos { line: 3, column: 3 }
            })
        );
        let w = walk("a: 1\n---\nb: 2\n");
        assert!(matches!(w.issue, Some(StructureIssue::ExtraDocument { at }) if at.line == 2));
        let w = walk("a:\n  b: [1, 2\n");
        let f = w.scan_failure.unwrap();
        assert_eq!(f.path, p("a.b"));
        assert!(f.at.line >= 2);
    }

    #[test]
    fn values_inside_aliases_count_as_written() {
        let m = walk("base: &L {ambient: [0.1, 0.2]}\nother: *L\n").map;
        assert!(m.is_written(&p("other.ambient")));
        assert_eq!(m.value_pos(&p("other.ambient")), Pos { line: 2, column: 8 });
    }

    #[test]
    fn counts_columns_in_characters() {
        let m = walk("é: 1\nx: 2\n").map;
        assert_eq!(m.value_pos(&p("é")), Pos { line: 1, column: 4 });
    }
}
