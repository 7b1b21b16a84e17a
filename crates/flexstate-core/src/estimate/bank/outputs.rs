//! The sensor outputs a stored estimate predicts, ŷ = C z + D u (eq. 143: C = C_pos·A²,
//! D = C_pos·A·B for an accelerometer), with C and D of the candidate the bank selected at
//! that sample, rebuilt from the bank's spec (`BankSpec::candidate_model`). The service draws
//! them beside the measured outputs of a stored run (issue 35 moved this here from the
//! service's series code; the arithmetic is unchanged, row by row in state order).
//!
//! What it does not do: predict for a moving grid (its candidate indices name different grid
//! points as it moves) or for a pose-scheduled bank (no fixed candidate predicts its
//! pose-independent state); the caller does not ask it to.

use std::collections::HashMap;

use super::BankSpec;
use crate::model::{ModelSource, OutputModel};

/// Most candidates whose output rows one predictor keeps.
const MAX_MODELS: usize = 64;

/// ŷ = C z + D u of the selected candidate, its rows in a run's sensor layout: each
/// candidate's rows built once (its modal model at its grid point) and kept.
pub struct OutputPredictor {
    source: ModelSource,
    spec: BankSpec,
    /// For each layout position, the row of the robot's output model.
    rows: Vec<Option<usize>>,
    models: HashMap<u32, Option<OutputModel>>,
    y: Vec<f64>,
}

impl OutputPredictor {
    /// A predictor for a run of `source` under `spec` whose samples hold the sensors
    /// `layout`, in order; `None` for a moving grid.
    pub fn new(source: ModelSource, spec: BankSpec, layout: &[String]) -> Option<Self> {
        if spec.moving_dwell_s.is_some() {
            return None;
        }
        let rows = layout
            .iter()
            .map(|id| source.sensors().iter().position(|s| &s.id == id))
            .collect();
        Some(Self {
            source,
            spec,
            rows,
            models: HashMap::new(),
            y: vec![f64::NAN; layout.len()],
        })
    }

    /// The outputs that state `z` of candidate `selected` predicts for the drive position
    /// `u`, in layout order (NaN for a sensor the robot does not describe, a candidate that
    /// cannot be built, a state of another length, or past 64 candidates kept).
    pub fn predict(&mut self, selected: u32, z: &[f64], u: f64) -> &[f64] {
        self.y.fill(f64::NAN);
        if !self.models.contains_key(&selected) {
            if self.models.len() >= MAX_MODELS {
                return &self.y;
            }
            let built = self
                .spec
                .candidate_model(&self.source, selected as usize)
                .ok()
                .map(|(_, _, m)| m.outputs(self.source.sensors()));
            self.models.insert(selected, built);
        }
        let Some(Some(out)) = self.models.get(&selected) else {
            return &self.y;
        };
        if out.c.ncols() != z.len() {
            return &self.y;
        }
        for (y, row) in self.y.iter_mut().zip(&self.rows) {
            if let Some(r) = *row {
                let cz: f64 = (0..z.len()).map(|j| out.c[(r, j)] * z[j]).sum();
                *y = cz + out.d[(r, 0)] * u;
            }
        }
        &self.y
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimate::bank::Selection;
    use crate::estimate::fixtures::{robot_with_three_accelerometers, table11_bank};
    use nalgebra::DVector;

    #[test]
    fn the_prediction_is_the_selected_candidates_c_z_plus_d_u_in_layout_order() {
        let source = ModelSource::Link(robot_with_three_accelerometers(0.2));
        let spec = table11_bank(Selection::Switching { hysteresis: 0.05 });
        let ids: Vec<String> = source.sensors().iter().map(|s| s.id.clone()).collect();
        // The layout reversed, with a sensor the robot does not have.
        let mut layout: Vec<String> = ids.iter().rev().cloned().collect();
        layout.push("gyro".into());
        let mut p = OutputPredictor::new(source.clone(), spec.clone(), &layout).unwrap();
        for selected in [0u32, 3, 7] {
            let (_, _, m) = spec.candidate_model(&source, selected as usize).unwrap();
            let out = m.outputs(source.sensors());
            let n = out.c.ncols();
            let z = DVector::from_fn(n, |i, _| 1e-3 * (i as f64 + 1.0) * (-1f64).powi(i as i32));
            let u = 0.123;
            // nalgebra's own product: the same numbers to 1e-15 relative (its sum order
            // may differ from the row loop's).
            let want = &out.c * &z + &out.d * u;
            let got = p.predict(selected, z.as_slice(), u).to_vec();
            for (k, id) in layout.iter().enumerate() {
                match ids.iter().position(|x| x == id) {
                    Some(r) => {
                        let tol = 1e-15 * want[r].abs().max(1.0);
                        assert!(
                            (got[k] - want[r]).abs() <= tol,
                            "{id}: {} vs {}",
                            got[k],
                            want[r]
                        );
                    }
                    None => assert!(got[k].is_nan(), "{id} is no sensor of the robot"),
                }
            }
            // A state of another length predicts nothing.
            assert!(p.predict(selected, &[0.0; 3], u).iter().all(|y| y.is_nan()));
        }
    }

    #[test]
    fn a_moving_grid_gets_no_predictor() {
        let source = ModelSource::Link(robot_with_three_accelerometers(0.2));
        let spec = BankSpec {
            moving_dwell_s: Some(1.0),
            ..table11_bank(Selection::Switching { hysteresis: 0.05 })
        };
        assert!(OutputPredictor::new(source, spec, &[]).is_none());
    }
}
