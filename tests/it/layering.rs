//! The layering of `src/`: which top-level module may import which (ARCHITECTURE.md,
//! "Layers"). Read from the source text: every `crate::<module>` in code (comments left out)
//! is an edge, and each edge must be one the table allows. The table itself must be acyclic,
//! so no import cycle between top-level modules can pass; it allows no edge that no file uses,
//! so it says what the code does, not what it once did; and ARCHITECTURE.md's layer table must
//! list exactly its modules and edges, so the document cannot drift from it.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// A layering: each top-level module and the top-level modules it imports (or may import).
type Graph = BTreeMap<String, BTreeSet<String>>;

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
    // The stages join the domain modules to the store; the engine runs the stages (and
    // publishes a run's report); benchmarks time pieces.
    (
        "stage",
        &[
            "agent",
            "dataset",
            "evaluation",
            "memory",
            "nn",
            "pipeline",
            "progress",
            "render",
            "report",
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
fn graph(src: &Path) -> Graph {
    let mut files = Vec::new();
    sources(src, &mut files);
    let mut g = Graph::new();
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
fn cycle(g: &Graph) -> Option<Vec<String>> {
    fn visit(
        n: &str,
        g: &Graph,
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

fn allowed() -> Graph {
    ALLOWED
        .iter()
        .map(|(m, deps)| (m.to_string(), deps.iter().map(|d| d.to_string()).collect()))
        .collect()
}

/// What `allowed` permits that `used` does not need: each edge no file uses, as
/// `module -> dep`, and each module that `src/` does not have.
fn unused(allowed: &Graph, used: &Graph) -> Vec<String> {
    let mut out = Vec::new();
    for (module, deps) in allowed {
        let Some(have) = used.get(module) else {
            out.push(format!("{module}: no such top-level module in src/"));
            continue;
        };
        out.extend(deps.difference(have).map(|d| format!("{module} -> {d}")));
    }
    out
}

/// The lines of the first fenced code block under the `## Layers` heading of `doc`.
fn layers_block(doc: &str) -> Result<Vec<&str>, String> {
    let mut lines = doc.lines();
    lines
        .by_ref()
        .find(|l| l.trim_end() == "## Layers")
        .ok_or("no `## Layers` heading")?;
    let fence = lines
        .by_ref()
        .find(|l| l.starts_with("```") || l.starts_with("## "));
    if !fence.is_some_and(|l| l.starts_with("```")) {
        return Err("no code block under `## Layers`".into());
    }
    let mut block = Vec::new();
    for l in lines {
        if l.starts_with("```") {
            return Ok(block);
        }
        block.push(l);
    }
    Err("the `## Layers` code block is not closed".into())
}

/// A top-level module's name as the layer table writes it: a Rust identifier.
fn is_name(n: &str) -> bool {
    !n.is_empty() && n.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
}

/// One line of the layer table: `<module> -> a, b, c   note` (a module and the modules it may
/// import) or `a  b  c   note` (modules that import nothing of ours). A note starts after a run
/// of three or more spaces; anything else that is not a module name is an error naming the line.
fn layer_line(line: &str) -> Result<Vec<(String, BTreeSet<String>)>, String> {
    let (module, rest) = match line.split_once("->") {
        Some((m, rest)) => (Some(m.trim()), rest.trim_start()),
        None => (None, line.trim_start()),
    };
    let list = rest.split("   ").next().unwrap_or("");
    let names: Vec<&str> = match module {
        Some(_) => list.split(',').map(str::trim).collect(),
        None => list.split_whitespace().collect(),
    };
    if let Some(n) = module.iter().chain(&names).find(|n| !is_name(n)) {
        return Err(format!("{line:?}: {n:?} is not a module name"));
    }
    Ok(match module {
        Some(m) => vec![(m.to_string(), names.iter().map(|n| n.to_string()).collect())],
        None => names
            .iter()
            .map(|n| (n.to_string(), BTreeSet::new()))
            .collect(),
    })
}

/// The layering ARCHITECTURE.md's `## Layers` code block states (blank lines skipped).
fn parse_layers(doc: &str) -> Result<Graph, String> {
    let mut g = Graph::new();
    for line in layers_block(doc)? {
        if line.trim().is_empty() {
            continue;
        }
        for (module, deps) in layer_line(line)? {
            if g.insert(module.clone(), deps).is_some() {
                return Err(format!("{module}: listed twice"));
            }
        }
    }
    Ok(g)
}

/// How the document's layering `doc` differs from `allowed`: the modules only one of them
/// lists, and for the others the edges only one of them has.
fn differences(doc: &Graph, allowed: &Graph) -> Vec<String> {
    let (here, there) = (
        "in ARCHITECTURE.md, not in ALLOWED",
        "in ALLOWED, not in ARCHITECTURE.md",
    );
    let mut out: Vec<String> = doc
        .keys()
        .filter(|m| !allowed.contains_key(*m))
        .map(|m| format!("{m}: {here}"))
        .collect();
    for (m, deps) in allowed {
        let Some(listed) = doc.get(m) else {
            out.push(format!("{m}: {there}"));
            continue;
        };
        out.extend(
            deps.difference(listed)
                .map(|d| format!("{m} -> {d}: {there}")),
        );
        out.extend(
            listed
                .difference(deps)
                .map(|d| format!("{m} -> {d}: {here}")),
        );
    }
    out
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

#[test]
fn every_allowed_edge_is_used() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let spare = unused(&allowed(), &graph(&src));
    assert!(
        spare.is_empty(),
        "ALLOWED permits what no file of src/ uses (remove it there and from ARCHITECTURE.md):\n  {}",
        spare.join("\n  ")
    );
}

#[test]
fn the_architecture_layer_table_is_allowed() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("ARCHITECTURE.md");
    let doc = std::fs::read_to_string(&path).expect("read ARCHITECTURE.md");
    let table = parse_layers(&doc).unwrap_or_else(|e| panic!("ARCHITECTURE.md, Layers: {e}"));
    let diff = differences(&table, &allowed());
    assert!(
        diff.is_empty(),
        "ARCHITECTURE.md's layer table and ALLOWED differ:\n  {}",
        diff.join("\n  ")
    );
}

#[test]
fn the_layer_table_checks_see_differences() {
    let doc = "# A\n\n## Layers\n\nprose -> not in the block\n\n```\n\
               rng  geometry      leaves, a note\n\
               nn    -> rng       a note, with a comma\n\
               \n\
               store -> nn, rng\n\
               ```\n\n## Invariants\n";
    fn set(names: &[&str]) -> BTreeSet<String> {
        names.iter().map(|n| n.to_string()).collect()
    }
    let want: Graph = [
        ("geometry", set(&[])),
        ("nn", set(&["rng"])),
        ("rng", set(&[])),
        ("store", set(&["nn", "rng"])),
    ]
    .into_iter()
    .map(|(m, d)| (m.to_string(), d))
    .collect();
    assert_eq!(parse_layers(doc), Ok(want.clone()));

    let mut other = want.clone();
    other.get_mut("store").unwrap().remove("rng");
    other.insert("env".into(), set(&["rng"]));
    assert_eq!(
        differences(&want, &other),
        [
            "env: in ALLOWED, not in ARCHITECTURE.md",
            "store -> rng: in ARCHITECTURE.md, not in ALLOWED"
        ]
    );
    assert_eq!(
        unused(&other, &want),
        ["env: no such top-level module in src/"]
    );
    assert_eq!(unused(&want, &other), ["store -> rng"]);

    for bad in [
        "main.rs -> the library's public API",
        "nn -> rng  a note after only two spaces",
        "nn ->",
        "rng, geometry",
    ] {
        assert!(layer_line(bad).is_err(), "{bad:?} was read");
    }
    assert!(parse_layers("## Layers\nno block\n## Next\n```\nrng\n```\n").is_err());
    assert!(parse_layers("## Layers\n```\nrng\n").is_err());
    assert!(parse_layers("## Layers\n```\nrng\nnn -> rng\nrng\n```\n").is_err());
}
