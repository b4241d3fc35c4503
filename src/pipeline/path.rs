//! Field paths into a pipeline file (`stages.render.lighting.ambient[0]`).
//!
//! One type names a place in the file for every part of the loader: the position map built
//! from the YAML events, the serde errors, and the value checks all speak it, so that an error
//! found anywhere can be pointed at a line and column.

use std::fmt;

/// One step of a [`FieldPath`]: a mapping key or a sequence index.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub(crate) enum Seg {
    Key(String),
    Index(usize),
}

/// A path from the document root to one node; the empty path is the root itself.
#[derive(Debug, Clone, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub(crate) struct FieldPath(Vec<Seg>);

impl FieldPath {
    /// The document root.
    pub(crate) fn root() -> Self {
        FieldPath(Vec::new())
    }

    /// Parses a dotted path of keys (`eye.radius_mm`); indices are not needed by the callers.
    pub(crate) fn from_dotted(dotted: &str) -> Self {
        FieldPath(
            dotted
                .split('.')
                .filter(|s| !s.is_empty())
                .map(|s| match s.parse::<usize>() {
                    // No key of the schema is a number: a numeric segment indexes a list.
                    Ok(i) => Seg::Index(i),
                    Err(_) => Seg::Key(s.to_string()),
                })
                .collect(),
        )
    }

    /// This path extended by a mapping key.
    pub(crate) fn key(&self, key: &str) -> Self {
        let mut segs = self.0.clone();
        segs.push(Seg::Key(key.to_string()));
        FieldPath(segs)
    }

    /// This path extended by a sequence index.
    pub(crate) fn index(&self, index: usize) -> Self {
        let mut segs = self.0.clone();
        segs.push(Seg::Index(index));
        FieldPath(segs)
    }

    /// This path followed by all of `other`.
    pub(crate) fn join(&self, other: &FieldPath) -> Self {
        let mut segs = self.0.clone();
        segs.extend(other.0.iter().cloned());
        FieldPath(segs)
    }

    /// The enclosing node's path; the root's parent is the root.
    pub(crate) fn parent(&self) -> Self {
        let mut segs = self.0.clone();
        segs.pop();
        FieldPath(segs)
    }

    pub(crate) fn segments(&self) -> &[Seg] {
        &self.0
    }

    pub(crate) fn is_root(&self) -> bool {
        self.0.is_empty()
    }

    /// Whether `prefix` is this path or one of its ancestors.
    pub(crate) fn starts_with(&self, prefix: &FieldPath) -> bool {
        self.0.starts_with(&prefix.0)
    }

    /// Builds a path from what serde_path_to_error recorded. An `Unknown` segment (a value
    /// serde could not name) ends the path there, so the path still points at a real ancestor.
    pub(crate) fn from_serde(path: &serde_path_to_error::Path) -> Self {
        use serde_path_to_error::Segment;
        let mut segs = Vec::new();
        for seg in path.iter() {
            match seg {
                Segment::Seq { index } => segs.push(Seg::Index(*index)),
                Segment::Map { key } => segs.push(Seg::Key(key.clone())),
                Segment::Enum { variant } => segs.push(Seg::Key(variant.clone())),
                Segment::Unknown => break,
            }
        }
        FieldPath(segs)
    }
}

impl fmt::Display for FieldPath {
    /// Keys joined by `.`, indices as `[i]`; the root prints as `<document>` so that an error
    /// line always has a path field.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.0.is_empty() {
            return f.write_str("<document>");
        }
        for (i, seg) in self.0.iter().enumerate() {
            match seg {
                Seg::Key(k) if i == 0 => write!(f, "{k}")?,
                Seg::Key(k) => write!(f, ".{k}")?,
                Seg::Index(n) => write!(f, "[{n}]")?,
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn displays_keys_and_indices() {
        let p = FieldPath::from_dotted("stages.render.lighting")
            .key("ambient")
            .index(1);
        assert_eq!(p.to_string(), "stages.render.lighting.ambient[1]");
        assert_eq!(FieldPath::root().to_string(), "<document>");
        assert_eq!(p.parent().to_string(), "stages.render.lighting.ambient");
        assert!(p.starts_with(&FieldPath::from_dotted("stages.render")));
        assert!(!p.starts_with(&FieldPath::from_dotted("stages.simulate")));
    }
}
