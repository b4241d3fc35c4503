//! The layering of `src/`: which top-level module may import which (ARCHITECTURE.md,
//! "Layers"). Read from the source text: every `crate::<module>` in code (comments left out)
//! is an edge, and each edge must be one the table allows. The table itself must be acyclic,
//! so no import cycle between top-level modules can pass.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// Each top-level module and the modules it may import. Lower layers first.
const ALLOWED: &[(&str, &[&str])] = &[
    // Leaves: no imports of our own.
    ("rng", &[]),
    ("geometry", &[]),
    ("progress", &[]),
    ("memory", &[]),
    ("dataset", &[]),
    // The neural-network layer knows tensors and seeds, nothing of agents or scenes.
    ("nn", &["rng"]),
    // The pipeline file: schema, loading, checks.
    ("pipeline", &["dataset", "memory"]),
    // The output store: paths, stage folders, manifests. It runs nothing.
    ("store", &["dataset", "nn", "pipeline"]),
    // The world: the scene, its image, the two joined for an online agent.
    ("scene", &["dataset", "geometry", "pipeline", "rng"]),
    (
        "render",
        &["dataset", "geometry", "pipeline", "rng", "scene"],
    ),
    ("env", &["dataset", "pipeline", "render", "rng", "scene"]),
    // Learning and measuring.
    (
        "agent",
        &[
            "dataset", "env", "memory", "nn", "pipeline", "render", "rng", "scene",
        ],
    ),
    (
        "evaluation",
        &[
            "agent", "dataset", "env", "geometry", "pipeline", "render", "rng", "scene",
        ],
    ),
    (
        "report",
        &["agent", "dataset", "pipeline", "render", "store"],
    ),
    // The stages use everything above; the engine runs the stages (and publishes a run's report);
    // benchmarks time pieces.
    (
        "stage",
        &[
            "agent",
            "dataset",
            "env",
            "evaluation",
            "memory",
            "nn",
            "pipeline",
            "progress",
            "render",
            "report",
            "rng",
            "scene",
            "store",
        ],
    ),
    (
        "engine",
        &["dataset", "memory", "pipeline", "report", "stage", "store"],
    ),
    // The API for agents outside fovea (the Python package): the scene and the evaluate stage.
    (
        "gym",
        &[
            "agent",
            "dataset",
            "env",
            "evaluation",
            "memory",
            "pipeline",
            "progress",
            "rng",
            "scene",
            "store",
        ],
    ),
    ("bench", &["dataset", "pipeline", "render", "scene"]),
];

/// Every `.rs` file under `dir`.
fn sources(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).expect("read src/").flatten() {
        let p = e.path();
        if p.is_dir() {
            sources(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// `line` without its `//` comment (a `//` right after `:` is a URL in a string, kept).
fn code(line: &str) -> &str {
    let mut from = 0;
    while let Some(i) = line[from..].find("//") {
        let at = from + i;
        if at == 0 || line.as_bytes()[at - 1] != b':' {
            return &line[..at];
        }
        from = at + 2;
    }
    line
}

/// The top-level modules that `text` names as `crate::<module>`.
fn imports(text: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    for line in text.lines() {
        let mut rest = code(line);
        while let Some(i) = rest.find("crate::") {
            let after = &rest[i + "crate::".len()..];
            let name: String = after
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            let before = rest[..i].chars().last();
            // `$crate::` in a macro and `foo_crate::` are not ours.
            if !name.is_empty()
                && !matches!(before, Some(c) if c == '$' || c.is_alphanumeric() || c == '_')
            {
                out.insert(name);
            }
            rest = after;
        }
    }
    out
}

/// The import graph of `src/`: top-level module -> the other top-level modules it names.
fn graph(src: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let mut files = Vec::new();
    sources(src, &mut files);
    let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for f in files {
        let rel = f.strip_prefix(src).expect("under src/");
        let first = rel.components().next().expect("a path");
        let module = first
            .as_os_str()
            .to_string_lossy()
            .trim_end_matches(".rs")
            .to_string();
        if module == "lib" || module == "main" {
            continue;
        }
        let text = std::fs::read_to_string(&f).expect("read a source file");
        let edges = g.entry(module.clone()).or_default();
        edges.extend(imports(&text).into_iter().filter(|m| *m != module));
    }
    g
}

/// A cycle in `g`, if there is one (as the modules along it).
fn cycle(g: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        n: &str,
        g: &BTreeMap<String, BTreeSet<String>>,
        state: &mut BTreeMap<String, u8>,
        path: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        match state.get(n) {
            Some(2) => return None,
            Some(1) => {
                let start = path.iter().position(|p| p == n).unwrap_or(0);
                let mut c = path[start..].to_vec();
                c.push(n.to_string());
                return Some(c);
            }
            _ => {}
        }
        state.insert(n.to_string(), 1);
        path.push(n.to_string());
        for m in g.get(n).into_iter().flatten() {
            if let Some(c) = visit(m, g, state, path) {
                return Some(c);
            }
        }
        path.pop();
        state.insert(n.to_string(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for n in g.keys() {
        if let Some(c) = visit(n, g, &mut state, &mut Vec::new()) {
            return Some(c);
        }
    }
    None
}

fn allowed() -> BTreeMap<String, BTreeSet<String>> {
    ALLOWED
        .iter()
        .map(|(m, deps)| (m.to_string(), deps.iter().map(|d| d.to_string()).collect()))
        .collect()
}

#[test]
fn the_allowed_layering_is_acyclic() {
    assert_eq!(cycle(&allowed()), None);
}

#[test]
fn every_import_between_top_level_modules_is_allowed() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let actual = graph(&src);
    let allowed = allowed();
    let mut bad = Vec::new();
    for (module, deps) in &actual {
        let Some(ok) = allowed.get(module) else {
            bad.push(format!(
                "{module}: a new top-level module; add it to ALLOWED"
            ));
            continue;
        };
        for d in deps.difference(ok) {
            bad.push(format!("{module} imports {d}"));
        }
    }
    assert!(bad.is_empty(), "forbidden imports:\n  {}", bad.join("\n  "));
    assert_eq!(
        cycle(&actual),
        None,
        "import cycle between top-level modules"
    );
}

#[test]
fn the_checker_sees_edges_and_cycles() {
    let text = "use crate::store::Outputs; // crate::engine in a comment\n\
                let x = crate::rng::unit(r); // see https://x/crate::no\n\
                macro_rules! m { () => { $crate::nope } }";
    let found: Vec<String> = imports(text).into_iter().collect();
    assert_eq!(found, ["rng", "store"]);
    let mut g = allowed();
    g.get_mut("store").unwrap().insert("engine".into());
    let c = cycle(&g).expect("store -> engine -> store is a cycle");
    assert!(
        c.contains(&"engine".to_string()) && c.contains(&"store".to_string()),
        "{c:?}"
    );
}
