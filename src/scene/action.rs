//! The discrete actions that move the microscope's field of view (paper 3.3: four moves, +x,
//! -x, +y, -y; fovea optionally adds `stay`).

use crate::pipeline::config::MicroscopeConfig;

/// One action: a name and the field-of-view displacement it commands in the retina plane, mm.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Action {
    pub name: &'static str,
    pub delta_mm: [f64; 2],
}

/// The ordered action set. Indices are what datasets store (`action`, `oracle_action`).
#[derive(Debug, Clone, PartialEq)]
pub struct ActionSet {
    actions: Vec<Action>,
}

impl ActionSet {
    /// The paper's four moves of `step_mm`, in this order: +x, -x, +y, -y; then `stay` if asked.
    pub(crate) fn new(step_mm: f64, stay: bool) -> Self {
        let mut actions = vec![
            Action {
                name: "fov_plus_x",
                delta_mm: [step_mm, 0.0],
            },
            Action {
                name: "fov_minus_x",
                delta_mm: [-step_mm, 0.0],
            },
            Action {
                name: "fov_plus_y",
                delta_mm: [0.0, step_mm],
            },
            Action {
                name: "fov_minus_y",
                delta_mm: [0.0, -step_mm],
            },
        ];
        if stay {
            actions.push(Action {
                name: "stay",
                delta_mm: [0.0, 0.0],
            });
        }
        ActionSet { actions }
    }

    pub(crate) fn from_config(m: &MicroscopeConfig) -> Self {
        Self::new(m.action_step_mm, m.stay_action)
    }

    pub(crate) fn len(&self) -> usize {
        self.actions.len()
    }

    pub(crate) fn get(&self, index: usize) -> Option<&Action> {
        self.actions.get(index)
    }

    pub(crate) fn iter(&self) -> impl Iterator<Item = &Action> {
        self.actions.iter()
    }

    /// Action names in index order (written to dataset metadata).
    pub(crate) fn names(&self) -> Vec<String> {
        self.actions.iter().map(|a| a.name.to_string()).collect()
    }
}
