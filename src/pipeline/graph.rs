//! The stage graph: which stage reads which. Pure functions over stage names, so the rules
//! (no dangling input, no cycle, a deterministic run order) are testable without YAML.
//!
//! `deps` maps each stage to the names of the stages it reads, in the order written. An edge
//! `a -> b` means "a reads b", so b runs first.

use std::collections::{BTreeMap, BTreeSet};

/// An input that names no stage: `stage`'s `inputs[index]` is `input`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct UnknownInput {
    pub stage: String,
    pub index: usize,
    pub input: String,
}

/// Every input naming a stage that does not exist, in stage-name then input order.
pub(crate) fn unknown_inputs(deps: &BTreeMap<String, Vec<String>>) -> Vec<UnknownInput> {
    deps.iter()
        .flat_map(|(stage, inputs)| {
            inputs
                .iter()
                .enumerate()
                .filter(|(_, input)| !deps.contains_key(*input))
                .map(|(index, input)| UnknownInput {
                    stage: stage.clone(),
                    index,
                    input: input.clone(),
                })
        })
        .collect()
}

/// A cycle among the stages, as the walk `[a, b, ..., a]` (each stage reads the next), rotated
/// to start at its alphabetically first stage; None when the graph is acyclic. Inputs naming
/// no stage are ignored (they are reported by [`unknown_inputs`]). Deterministic: stages are
/// explored in name order and inputs in written order.
pub(crate) fn find_cycle(deps: &BTreeMap<String, Vec<String>>) -> Option<Vec<String>> {
    #[derive(Clone, Copy, PartialEq)]
    enum Mark {
        New,
        OnStack,
        Done,
    }
    let mut mark: BTreeMap<&str, Mark> = deps.keys().map(|k| (k.as_str(), Mark::New)).collect();
    for start in deps.keys() {
        if mark[start.as_str()] != Mark::New {
            continue;
        }
        // Iterative depth-first search: (stage, index of the next input to follow).
        let mut stack: Vec<(&str, usize)> = vec![(start.as_str(), 0)];
        mark.insert(start.as_str(), Mark::OnStack);
        while let Some(&mut (node, ref mut next)) = stack.last_mut() {
            let inputs = &deps[node];
            if *next >= inputs.len() {
                mark.insert(node, Mark::Done);
                stack.pop();
                continue;
            }
            let input = inputs[*next].as_str();
            *next += 1;
            match mark.get(input).copied() {
                None | Some(Mark::Done) => {}
                Some(Mark::New) => {
                    mark.insert(input, Mark::OnStack);
                    stack.push((input, 0));
                }
                Some(Mark::OnStack) => {
                    let from = stack.iter().position(|(n, _)| *n == input).unwrap_or(0);
                    let mut cycle: Vec<String> =
                        stack[from..].iter().map(|(n, _)| n.to_string()).collect();
                    let first = (0..cycle.len()).min_by_key(|&i| &cycle[i]).unwrap_or(0);
                    cycle.rotate_left(first);
                    cycle.push(cycle[0].clone());
                    return Some(cycle);
                }
            }
        }
    }
    None
}

/// The stages in an order where every stage comes after all the stages it reads; among the
/// stages ready at the same time, the alphabetically first runs first (so the order depends
/// only on the graph, never on hashing or file order). Returns the cycle (as from
/// [`find_cycle`]) when there is no such order. Inputs naming no stage are ignored.
pub(crate) fn topological_order(
    deps: &BTreeMap<String, Vec<String>>,
) -> Result<Vec<String>, Vec<String>> {
    // For each stage, the distinct existing stages it still waits for.
    let mut waiting: BTreeMap<&str, BTreeSet<&str>> = deps
        .iter()
        .map(|(k, v)| {
            (
                k.as_str(),
                v.iter()
                    .map(String::as_str)
                    .filter(|i| deps.contains_key(*i))
                    .collect(),
            )
        })
        .collect();
    let mut ready: BTreeSet<&str> = waiting
        .iter()
        .filter(|(_, w)| w.is_empty())
        .map(|(k, _)| *k)
        .collect();
    let mut order = Vec::with_capacity(deps.len());
    while let Some(next) = ready.pop_first() {
        waiting.remove(next);
        order.push(next.to_string());
        for (stage, w) in waiting.iter_mut() {
            if w.remove(next) && w.is_empty() {
                ready.insert(*stage);
            }
        }
    }
    if order.len() == deps.len() {
        Ok(order)
    } else {
        Err(find_cycle(deps).unwrap_or_default())
    }
}

/// Formats a cycle as `a -> b -> a`.
pub(crate) fn format_cycle(cycle: &[String]) -> String {
    cycle.join(" -> ")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn g(edges: &[(&str, &[&str])]) -> BTreeMap<String, Vec<String>> {
        edges
            .iter()
            .map(|(k, v)| (k.to_string(), v.iter().map(|s| s.to_string()).collect()))
            .collect()
    }

    #[test]
    fn orders_dependencies_first_with_ties_by_name() {
        let deps = g(&[
            ("render_b", &["sim"]),
            ("render_a", &["sim"]),
            ("sim", &[]),
            ("other", &[]),
        ]);
        assert_eq!(
            topological_order(&deps).unwrap(),
            ["other", "sim", "render_a", "render_b"]
        );
        let chain = g(&[("a", &["b"]), ("b", &["c"]), ("c", &[])]);
        assert_eq!(topological_order(&chain).unwrap(), ["c", "b", "a"]);
    }

    #[test]
    fn finds_cycles_from_their_first_name() {
        let deps = g(&[("x", &[]), ("b", &["a"]), ("a", &["c"]), ("c", &["b", "x"])]);
        let cycle = find_cycle(&deps).unwrap();
        assert_eq!(format_cycle(&cycle), "a -> c -> b -> a");
        assert_eq!(topological_order(&deps), Err(cycle));
        let selfloop = g(&[("r", &["r"])]);
        assert_eq!(format_cycle(&find_cycle(&selfloop).unwrap()), "r -> r");
        assert_eq!(find_cycle(&g(&[("a", &["b"]), ("b", &[])])), None);
    }

    #[test]
    fn reports_unknown_inputs_and_ignores_them_for_ordering() {
        let deps = g(&[("render", &["simulat", "sim"]), ("sim", &[])]);
        assert_eq!(
            unknown_inputs(&deps),
            vec![UnknownInput {
                stage: "render".into(),
                index: 0,
                input: "simulat".into()
            }]
        );
        assert_eq!(topological_order(&deps).unwrap(), ["sim", "render"]);
    }
}
