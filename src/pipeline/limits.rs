//! The limits of a value, and the named limits that the rules table shares with constructors
//! in other modules (`agent::tabular::StateBins`, `agent::tabular::TabularQ`,
//! `agent::net::NetConfig`, the discount `GAMMA`), so that a pipeline file and a programmatic caller meet one bound
//! and one wording of it.
//!
//! A limit used only by the pipeline's checks is written inline in the rules table
//! (`validate/rules.rs`); one that code elsewhere checks too is a constant here, named by both.

use serde_json::Value as Json;
use Bound::{Excl, Incl};

/// One end of an allowed interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Bound {
    Free,
    Incl(f64),
    Excl(f64),
}

/// The allowed values of one field.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Rule {
    /// A whole number in `min..=max`.
    Int { min: u64, max: Option<u64> },
    /// A finite number within the bounds.
    Num { low: Bound, high: Bound },
    /// A `[low, high]` pair of finite numbers with `low <= high`, both within the bounds.
    Range { low: Bound, high: Bound },
    /// A finite number within the bounds, or the string `"auto"`.
    NumOrAuto { low: Bound, high: Bound },
}

/// Side of a render stage's square frames, px. (The Q-network's own minimum, three 2x2
/// poolings, is lower; `agent::net` asserts at compile time that this one is at least it.)
pub(crate) const RESOLUTION_PX: Rule = Rule::Int {
    min: 16,
    max: Some(1024),
};

/// Dropout probability after each dense layer of the Q-network: 1 would drop every unit.
pub(crate) const NETWORK_DROPOUT: Rule = Rule::Num {
    low: Incl(0.0),
    high: Excl(1.0),
};

/// The discount of a train stage's returns (Eq. 10, the DQN's TD targets): 1 would make an
/// episode that never ends worth an infinite sum.
pub(crate) const GAMMA: Rule = Rule::Num {
    low: Incl(0.0),
    high: Excl(1.0),
};

/// Bins per image axis of the tabular agent's state (at most 101^2 + 1 = 10,202 states).
pub(crate) const TABULAR_BINS_PER_AXIS: Rule = Rule::Int {
    min: 1,
    max: Some(101),
};

/// Step size alpha of the tabular agent's update (Eq. 10).
pub(crate) const TABULAR_LEARNING_RATE: Rule = Rule::Num {
    low: Excl(0.0),
    high: Incl(1.0),
};

fn lower_text(b: Bound) -> Option<String> {
    match b {
        Bound::Free => None,
        Incl(x) => Some(format!(">= {x}")),
        Excl(x) => Some(format!("> {x}")),
    }
}

fn upper_text(b: Bound) -> Option<String> {
    match b {
        Bound::Free => None,
        Incl(x) => Some(format!("<= {x}")),
        Excl(x) => Some(format!("< {x}")),
    }
}

fn above(x: f64, b: Bound) -> bool {
    match b {
        Bound::Free => true,
        Incl(l) => x >= l,
        Excl(l) => x > l,
    }
}

fn below(x: f64, b: Bound) -> bool {
    match b {
        Bound::Free => true,
        Incl(h) => x <= h,
        Excl(h) => x < h,
    }
}

impl Rule {
    /// Whether the whole number `x` satisfies the rule (as it would in a pipeline file).
    pub(crate) fn allows_int(&self, x: u64) -> bool {
        self.accepts(&Json::from(x))
    }

    /// Whether the number `x` satisfies the rule; a non-finite `x` never does.
    pub(crate) fn allows_num(&self, x: f64) -> bool {
        self.accepts(&Json::from(x))
    }

    /// What the field must be, worded to follow "expected ".
    pub(crate) fn describe(&self) -> String {
        match *self {
            Rule::Int { min, max: None } => format!("an integer >= {min}"),
            Rule::Int {
                min,
                max: Some(max),
            } => format!("an integer >= {min} and <= {max}"),
            Rule::Num { low, high } => {
                let parts: Vec<String> = [lower_text(low), upper_text(high)]
                    .into_iter()
                    .flatten()
                    .collect();
                if parts.is_empty() {
                    "a finite number".to_string()
                } else {
                    format!("a number {}", parts.join(" and "))
                }
            }
            Rule::NumOrAuto { low, high } => {
                format!("{}, or \"auto\"", Rule::Num { low, high }.describe())
            }
            Rule::Range { low, high } => {
                let lo = match low {
                    Bound::Free => String::new(),
                    Incl(x) => format!("{x} <= "),
                    Excl(x) => format!("{x} < "),
                };
                let hi = match high {
                    Bound::Free => String::new(),
                    Incl(x) => format!(" <= {x}"),
                    Excl(x) => format!(" < {x}"),
                };
                format!("a range [low, high] with {lo}low <= high{hi}")
            }
        }
    }

    /// Whether a resolved (JSON) value satisfies the rule. Non-finite floats serialise to
    /// JSON null, so they fail every numeric rule, as they should.
    pub(crate) fn accepts(&self, v: &Json) -> bool {
        let finite = |v: &Json| v.as_f64().filter(|x| x.is_finite());
        match *self {
            Rule::Int { min, max } => v
                .as_u64()
                .is_some_and(|x| x >= min && max.is_none_or(|m| x <= m)),
            Rule::Num { low, high } => finite(v).is_some_and(|x| above(x, low) && below(x, high)),
            Rule::NumOrAuto { low, high } => {
                v.as_str() == Some("auto") || Rule::Num { low, high }.accepts(v)
            }
            Rule::Range { low, high } => match v.as_array().map(Vec::as_slice) {
                Some([a, b]) => match (finite(a), finite(b)) {
                    (Some(a), Some(b)) => a <= b && above(a, low) && below(b, high),
                    _ => false,
                },
                _ => false,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use Bound::Free;

    #[test]
    fn describes_rules() {
        assert_eq!(
            Rule::Int {
                min: 16,
                max: Some(1024)
            }
            .describe(),
            "an integer >= 16 and <= 1024"
        );
        assert_eq!(
            Rule::Num {
                low: Excl(0.0),
                high: Incl(1.0)
            }
            .describe(),
            "a number > 0 and <= 1"
        );
        assert_eq!(
            Rule::Range {
                low: Incl(1000.0),
                high: Incl(20000.0)
            }
            .describe(),
            "a range [low, high] with 1000 <= low <= high <= 20000"
        );
        assert_eq!(
            Rule::Range {
                low: Free,
                high: Free
            }
            .describe(),
            "a range [low, high] with low <= high"
        );
    }

    #[test]
    fn rules_accept_and_reject() {
        let r = Rule::Range {
            low: Excl(0.0),
            high: Free,
        };
        assert!(r.accepts(&serde_json::json!([1.0, 2.0])));
        assert!(r.accepts(&serde_json::json!([1.0, 1.0])));
        assert!(!r.accepts(&serde_json::json!([2.0, 1.0])));
        assert!(!r.accepts(&serde_json::json!([0.0, 1.0])));
        assert!(!r.accepts(&serde_json::json!([null, 1.0])));
        let n = Rule::Num {
            low: Excl(5.0),
            high: Excl(20.0),
        };
        assert!(n.accepts(&serde_json::json!(12)));
        assert!(!n.accepts(&serde_json::json!(20.0)));
        assert!(!n.accepts(&Json::Null));
        let i = Rule::Int {
            min: 1,
            max: Some(256),
        };
        assert!(i.accepts(&serde_json::json!(256)) && !i.accepts(&serde_json::json!(0)));
    }

    #[test]
    fn allows_plain_values() {
        assert!(TABULAR_BINS_PER_AXIS.allows_int(101) && !TABULAR_BINS_PER_AXIS.allows_int(102));
        assert!(!TABULAR_BINS_PER_AXIS.allows_int(0));
        assert!(NETWORK_DROPOUT.allows_num(0.0) && !NETWORK_DROPOUT.allows_num(1.0));
        assert!(!TABULAR_LEARNING_RATE.allows_num(f64::NAN));
        assert!(GAMMA.allows_num(0.0) && GAMMA.allows_num(0.99) && !GAMMA.allows_num(1.0));
    }
}
