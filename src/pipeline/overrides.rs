//! Changing a checked pipeline from outside its file: `-S stages.train.learning_rate=3e-4` on
//! the command line, and the variants a `matrix:` block expands into.
//!
//! An override is applied to the *resolved* configuration (defaults filled in), so every field
//! the schema has can be set, written in the file or not. The result is written back to YAML
//! text and loaded again by the same loader as a file (`super::load`), so an
//! override is type-checked and value-checked exactly like the file, with the same messages,
//! and no stage kind needs code here.

use super::config::PipelineConfig;
use super::error::{ConfigError, ErrorKind};
use super::load::{at_pos, parse_document};
use super::path::{FieldPath, Seg};
use super::positions::PositionMap;
use super::Pipeline;
use serde_yaml::Value;

/// One `PATH=VALUE` setting: a dotted field path and a YAML value.
#[derive(Debug, Clone, PartialEq)]
pub struct Setting {
    /// As written (`stages.train.learning_rate`).
    pub path: String,
    pub value: Value,
}

/// A setting that cannot be applied.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OverrideError {
    #[error("-S {arg}: expected PATH=VALUE, such as stages.train.learning_rate=3e-4")]
    Syntax { arg: String },
    #[error("-S {arg}: the value is not YAML: {message}")]
    Value { arg: String, message: String },
    #[error("-S {arg}: {path}: no such field{known}")]
    NoField {
        arg: String,
        path: String,
        known: String,
    },
    #[error("-S {arg}: {path}: {message}")]
    Invalid {
        arg: String,
        path: String,
        message: String,
    },
    #[error("matrix: {count} variants, more than the {MAX_VARIANTS} a sweep may have")]
    TooManyVariants { count: String },
}

/// The most variants a `matrix:` block may expand into: each variant is a whole pipeline held
/// in memory and run, so a sweep beyond this is a typo (20 axes of 10 values overflowed the
/// count; 9 axes tried to allocate 184 GB), refused before any variant is built.
pub const MAX_VARIANTS: usize = 10_000;

impl Setting {
    /// Parses `PATH=VALUE`; VALUE is YAML (`3e-4`, `[0.1, 0.3]`, `dqn`, `"7"`).
    pub fn parse(arg: &str) -> Result<Setting, OverrideError> {
        let Some((path, value)) = arg.split_once('=') else {
            return Err(OverrideError::Syntax { arg: arg.into() });
        };
        let path = path.trim();
        if path.is_empty() || path.split('.').any(str::is_empty) {
            return Err(OverrideError::Syntax { arg: arg.into() });
        }
        let value: Value = serde_yaml::from_str(value).map_err(|e| OverrideError::Value {
            arg: arg.into(),
            message: e.to_string(),
        })?;
        Ok(Setting {
            path: path.to_string(),
            value,
        })
    }

    /// `PATH=VALUE` as the user would write it (the value in YAML flow style).
    pub(crate) fn display(&self) -> String {
        format!("{}={}", self.path, flow(&self.value))
    }
}

/// A YAML value on one line (`[0.1, 0.3]`, `0.0003`, `dqn`).
pub(crate) fn flow(v: &Value) -> String {
    match v {
        Value::Sequence(items) => {
            format!(
                "[{}]",
                items.iter().map(flow).collect::<Vec<_>>().join(", ")
            )
        }
        Value::Mapping(m) => format!(
            "{{{}}}",
            m.iter()
                .map(|(k, v)| format!("{}: {}", flow(k), flow(v)))
                .collect::<Vec<_>>()
                .join(", ")
        ),
        other => serde_yaml::to_string(other)
            .map(|s| s.trim_end().to_string())
            .unwrap_or_default(),
    }
}

/// The pipeline with `settings` applied in order, checked like a file. The source file name is
/// kept; errors name the setting.
pub fn apply(pipeline: &Pipeline, settings: &[Setting]) -> Result<Pipeline, OverrideError> {
    apply_config(&pipeline.config, settings, pipeline)
}

pub(super) fn apply_config(
    config: &PipelineConfig,
    settings: &[Setting],
    pipeline: &Pipeline,
) -> Result<Pipeline, OverrideError> {
    let mut value = to_value(config);
    let mut created = Vec::new();
    for s in settings {
        created.extend(set(&mut value, s)?);
    }
    // serde_yaml writes every value it read back exactly (floats shortest round-trip).
    let text = serde_yaml::to_string(&value).map_err(|e| OverrideError::Invalid {
        arg: settings.first().map(Setting::display).unwrap_or_default(),
        path: "<document>".into(),
        message: e.to_string(),
    })?;
    let name = pipeline.source.display().to_string();
    let checked = parse_document(&text, &name).and_then(|(p, positions)| {
        let mut errors = check_matrix(&p, &positions, &name);
        errors.extend(super::conditions::check_conditions(&p, &positions, &name));
        match errors {
            errors if errors.is_empty() => Ok(p),
            errors => Err(errors),
        }
    });
    match checked {
        Ok(mut p) => {
            p.source = pipeline.source.clone();
            Ok(p)
        }
        Err(errors) => {
            // A field the setting created that the schema does not have: the setting's typo.
            let refused = |c: &OverrideError| match c {
                OverrideError::NoField { path, .. } => errors.iter().any(|e| {
                    let parent = path.rsplit_once('.').map_or("", |(p, _)| p);
                    e.kind == ErrorKind::Schema && e.path.starts_with(parent)
                }),
                _ => false,
            };
            if let Some(no_field) = created.into_iter().find(|c| refused(c)) {
                return Err(no_field);
            }
            let e = errors.into_iter().next().unwrap_or_else(|| ConfigError {
                file: String::new(),
                line: 1,
                column: 1,
                path: "<document>".into(),
                message: "invalid pipeline".into(),
                kind: ErrorKind::Schema,
            });
            // Blame the setting whose path the error lies under, else the last one.
            let blamed = settings
                .iter()
                .rev()
                .find(|s| e.path.starts_with(&s.path))
                .or(settings.last());
            Err(OverrideError::Invalid {
                arg: blamed.map(Setting::display).unwrap_or_default(),
                path: e.path,
                message: e.message,
            })
        }
    }
}

fn to_value(config: &PipelineConfig) -> Value {
    // The config types always serialise (string keys, plain data).
    serde_yaml::to_value(config).unwrap_or(Value::Null)
}

/// Sets the value at the setting's path. A key the resolved config lacks is created: an
/// optional block that is off serialises as nothing (`render.conditions`, a policy's `model`),
/// so setting it means adding it. Returns, for each key created, the error to report if the
/// reloaded file's schema refuses it (then it was no field at all, a typo).
fn set(root: &mut Value, s: &Setting) -> Result<Option<OverrideError>, OverrideError> {
    let path = FieldPath::from_dotted(&s.path);
    let mut node = root;
    let mut walked = FieldPath::root();
    let mut created = None;
    for seg in path.segments() {
        let next = match (seg, &mut *node) {
            (Seg::Key(k), Value::Mapping(m)) => {
                if !m.contains_key(k.as_str()) {
                    let known: Vec<String> = m
                        .keys()
                        .filter_map(|k| k.as_str().map(str::to_string))
                        .collect();
                    created.get_or_insert(OverrideError::NoField {
                        arg: s.display(),
                        path: walked.key(k).to_string(),
                        known: if known.is_empty() {
                            String::new()
                        } else {
                            format!(" (fields here: {})", known.join(", "))
                        },
                    });
                    m.insert(Value::from(k.as_str()), Value::Mapping(Default::default()));
                }
                m.get_mut(k.as_str())
            }
            (Seg::Index(i), Value::Sequence(items)) => items.get_mut(*i),
            _ => None,
        };
        walked = match seg {
            Seg::Key(k) => walked.key(k),
            Seg::Index(i) => walked.index(*i),
        };
        node = match next {
            Some(n) => n,
            None => {
                return Err(OverrideError::NoField {
                    arg: s.display(),
                    path: walked.to_string(),
                    known: String::new(),
                })
            }
        };
    }
    *node = s.value.clone();
    Ok(created)
}

/// One variant of a `matrix:` block: its name (the pipeline name plus its values), the
/// settings that make it, and the checked pipeline.
#[derive(Debug, Clone, PartialEq)]
pub struct Variant {
    pub name: String,
    pub settings: Vec<Setting>,
    pub pipeline: Pipeline,
}

/// Expands a pipeline's `matrix:` block into its variants: every combination of the listed
/// values (the cartesian product, axes in key order, the last axis varying fastest). Each
/// variant is the pipeline without its matrix, with the combination's settings applied and
/// its `name` set to `<name>-<leaf>_<value>-...` (so each writes its own outputs). A pipeline
/// without a matrix is its own single variant.
pub fn variants(pipeline: &Pipeline) -> Result<Vec<Variant>, OverrideError> {
    let axes: Vec<(&String, &Vec<Value>)> = pipeline.config.matrix.iter().collect();
    if axes.is_empty() {
        return Ok(vec![Variant {
            name: pipeline.config.name.clone(),
            settings: vec![],
            pipeline: pipeline.clone(),
        }]);
    }
    let mut base = pipeline.config.clone();
    base.matrix.clear();
    // Checked: 20 axes of 10 values overflow a usize.
    let exact = axes
        .iter()
        .try_fold(1usize, |n, (_, v)| n.checked_mul(v.len()));
    let total = match exact {
        Some(n) if n <= MAX_VARIANTS => n,
        Some(n) => {
            return Err(OverrideError::TooManyVariants {
                count: n.to_string(),
            })
        }
        None => {
            let digits: f64 = axes.iter().map(|(_, v)| (v.len() as f64).log10()).sum();
            return Err(OverrideError::TooManyVariants {
                count: format!("about 1e{}", digits.floor()),
            });
        }
    };
    let mut out: Vec<Variant> = Vec::with_capacity(total);
    for combo in 0..total {
        let mut rest = combo;
        let mut picks = vec![0usize; axes.len()];
        for (i, (_, values)) in axes.iter().enumerate().rev() {
            picks[i] = rest % values.len().max(1);
            rest /= values.len().max(1);
        }
        let mut settings: Vec<Setting> = axes
            .iter()
            .zip(&picks)
            .map(|((path, values), &i)| Setting {
                path: (*path).clone(),
                value: values[i].clone(),
            })
            .collect();
        let label: Vec<String> = settings.iter().map(label_of).collect();
        let mut name = format!("{}-{}", pipeline.config.name, label.join("-"));
        if out.iter().any(|v| v.name == name) {
            name = format!("{name}-{combo}");
        }
        let apply_name = Setting {
            path: "name".into(),
            value: Value::String(name.clone()),
        };
        let mut all = settings.clone();
        all.push(apply_name);
        let p = apply_config(&base, &all, pipeline)?;
        settings.retain(|s| s.path != "name");
        out.push(Variant {
            name,
            settings,
            pipeline: p,
        });
    }
    Ok(out)
}

/// `learning_rate_0p0003` for `stages.train.learning_rate=3e-4`: the last key and the value,
/// a decimal point as `p` and everything else but letters, digits and `-` as `_` (pipeline
/// names are plain folder names).
fn label_of(s: &Setting) -> String {
    let leaf = s.path.rsplit('.').next().unwrap_or(&s.path);
    let raw = format!("{leaf}_{}", flow(&s.value));
    let mut out = String::new();
    for c in raw.chars() {
        let c = match c {
            '.' => 'p',
            c if c.is_ascii_alphanumeric() || c == '-' => c,
            _ => '_',
        };
        if !(c == '_' && out.ends_with('_')) {
            out.push(c);
        }
    }
    out.trim_end_matches('_').to_string()
}

/// Checks a file's `matrix:` block while its positions are known: every axis must be a field
/// path with at least one value, and every variant must be a valid pipeline. Errors point at
/// the axis (or the value) in the file.
pub(super) fn check_matrix(pipeline: &Pipeline, map: &PositionMap, file: &str) -> Vec<ConfigError> {
    if pipeline.config.matrix.is_empty() {
        return Vec::new();
    }
    let matrix_path = FieldPath::root().key("matrix");
    let mut errors = Vec::new();
    let at = |path: &FieldPath, message: String, kind: ErrorKind| {
        at_pos(file, map.value_pos(path), path, kind, message)
    };
    for (axis, values) in &pipeline.config.matrix {
        let axis_path = matrix_path.key(axis);
        if values.is_empty() {
            errors.push(at(
                &axis_path,
                "expected a list of at least one value".into(),
                ErrorKind::Value,
            ));
            continue;
        }
        if axis == "name" || axis == "matrix" || axis.starts_with("matrix.") {
            errors.push(at(
                &axis_path,
                format!("{axis} cannot vary in a matrix"),
                ErrorKind::Value,
            ));
            continue;
        }
        let mut base = pipeline.config.clone();
        base.matrix.clear();
        // Each value alone on the base pipeline: locates a bad value exactly.
        for (i, v) in values.iter().enumerate() {
            let s = Setting {
                path: axis.clone(),
                value: v.clone(),
            };
            if let Err(e) = apply_config(&base, &[s], pipeline) {
                let (path, message, kind) = match e {
                    OverrideError::NoField { path, known, .. } => (
                        axis_path.clone(),
                        format!("{path}: no such field{known}"),
                        ErrorKind::Schema,
                    ),
                    OverrideError::Invalid { path, message, .. } => (
                        axis_path.index(i),
                        format!("{path}: {message}"),
                        ErrorKind::Value,
                    ),
                    other => (axis_path.index(i), other.to_string(), ErrorKind::Value),
                };
                errors.push(at(&path, message, kind));
                break;
            }
        }
    }
    if errors.is_empty() {
        // Combinations can clash even when each value is fine alone (split fractions, say).
        if let Err(e) = variants(pipeline) {
            errors.push(at(&matrix_path, e.to_string(), ErrorKind::Value));
        }
    }
    errors
}

#[cfg(test)]
mod tests {
    use super::*;

    const BASE: &str = "name: t
seed: 1
stages:
  simulate:
    kind: simulate
    episodes: 3
    steps_per_episode: 5
    splits: {train: 0.34, val: 0.33, test: 0.33}
  render:
    kind: render
    inputs: [simulate]
    resolution: 24
";

    fn base() -> Pipeline {
        crate::pipeline::parse(BASE, "t.yaml").unwrap()
    }

    #[test]
    fn resolved_config_round_trips_through_yaml() {
        for file in ["pipelines/quick.yaml", "pipelines/paper.yaml"] {
            let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(file);
            let p = crate::pipeline::load(&path).unwrap();
            let again = apply(&p, &[]).unwrap();
            assert_eq!(again.config, p.config, "{file}");
            assert_eq!(again.config_hash(), p.config_hash());
        }
    }

    #[test]
    fn a_setting_changes_one_value_and_is_type_checked() {
        let p = apply(
            &base(),
            &[Setting::parse("stages.render.resolution=32").unwrap()],
        )
        .unwrap();
        match p.stage("render") {
            Some(crate::pipeline::config::StageConfig::Render(r)) => assert_eq!(r.resolution, 32),
            other => panic!("{other:?}"),
        }
        let default_field = Setting::parse("stages.simulate.eye.motion_mm=0.1").unwrap();
        assert!(
            apply(&base(), &[default_field]).is_ok(),
            "defaults can be set"
        );

        let bad = apply(
            &base(),
            &[Setting::parse("stages.render.resolution=big").unwrap()],
        );
        let msg = bad.unwrap_err().to_string();
        assert!(
            msg.starts_with("-S stages.render.resolution=big: stages.render.resolution: expected"),
            "{msg}"
        );
        let out_of_range = apply(
            &base(),
            &[Setting::parse("stages.render.resolution=2").unwrap()],
        );
        assert!(out_of_range.unwrap_err().to_string().contains("got 2"));
        let typo = apply(
            &base(),
            &[Setting::parse("stages.render.resolutoin=32").unwrap()],
        );
        let msg = typo.unwrap_err().to_string();
        assert!(
            msg.contains("stages.render.resolutoin: no such field"),
            "{msg}"
        );
        assert!(msg.contains("resolution"), "lists the fields: {msg}");
        assert!(Setting::parse("stages.render.resolution").is_err());
        assert!(Setting::parse("=3").is_err());
    }

    #[test]
    fn a_matrix_of_more_than_ten_thousand_variants_is_refused_without_overflow() {
        let p = crate::pipeline::parse(BASE, "t.yaml").unwrap();
        for (axes, count) in [(20, "about 1e20"), (9, "1000000000"), (5, "100000")] {
            let mut big = p.clone();
            for a in 0..axes {
                let values = (0..10).map(|v| Value::from(v as u64)).collect();
                big.config.matrix.insert(format!("stages.axis{a}"), values);
            }
            let Err(err) = variants(&big) else {
                panic!("{axes} axes of 10 values must be refused")
            };
            let err = err.to_string();
            assert!(err.contains(count) && err.contains("10000"), "{err}");
        }
    }

    #[test]
    fn matrix_expands_to_named_variants_in_order() {
        let text = format!("{BASE}matrix:\n  seed: [1, 2]\n  stages.render.resolution: [16, 24]\n");
        let p = crate::pipeline::parse(&text, "t.yaml").unwrap();
        let v = variants(&p).unwrap();
        let names: Vec<&str> = v.iter().map(|v| v.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "t-seed_1-resolution_16",
                "t-seed_1-resolution_24",
                "t-seed_2-resolution_16",
                "t-seed_2-resolution_24"
            ]
        );
        assert_eq!(v[2].pipeline.config.seed, 2);
        assert!(v.iter().all(|v| v.pipeline.config.matrix.is_empty()));
        assert_eq!(v[3].pipeline.config.name, "t-seed_2-resolution_24");
    }

    #[test]
    fn a_bad_matrix_value_is_located_in_the_file() {
        let text = format!("{BASE}matrix:\n  stages.render.resolution: [16, huge]\n");
        let e = crate::pipeline::parse(&text, "t.yaml").unwrap_err();
        assert_eq!((e.line, e.column), (14, 34), "{e}");
        assert_eq!(e.path, "matrix.stages.render.resolution[1]");
        assert!(
            e.message.contains("stages.render.resolution: expected"),
            "{e}"
        );
        let text = format!("{BASE}matrix:\n  stages.render.nope: [1]\n");
        let e = crate::pipeline::parse(&text, "t.yaml").unwrap_err();
        assert!(e.message.contains("no such field"), "{e}");
    }
}
