//! Gramian quantities along the link (thesis §4.3.1 Figures 23–31, §4.4 eq. 162–164).
//!
//! An [`ObservationSetup`] is one model with its gramian solver, a set of fixed sensors
//! (e.g. the cart encoder) and the kind of sensor being placed (the probe). Evaluating it at
//! probe positions stacks the fixed rows and the probe rows (eq. 162) and solves the gramian.
//! [`sweep`] does that over a grid and reports per-state singular values by both rules,
//! the observation quality and, for a single output, the Ackermann gains (Figure 39).
//! [`nodal_points`] finds where each mode's shape (displacement, or curvature for strain)
//! crosses zero: there the probe is blind to that mode.

use nalgebra::{Complex, DMatrix, DVector};

use super::error::{AnalysisError, Result};
use super::gramian::{Gramian, GramianKind, GramianSolver};
use super::quality::{
    StateRule, ackermann_observer_gain, observation_quality, state_singular_values,
};
use crate::linalg::{brent, sign_change_brackets};
use crate::model::{Measurement, ModalModel, ModeLabel, SensorSpec};

/// The kind of sensor being placed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Probe {
    /// What it measures.
    pub measurement: Measurement,
    /// Its noise density (per √Hz, in its unit), used when gramians are noise-weighted.
    pub noise_density: f64,
}

/// One model prepared for evaluating sensor positions.
#[derive(Debug, Clone)]
pub struct ObservationSetup {
    model: ModalModel,
    solver: GramianSolver,
    fixed_c: DMatrix<f64>,
    fixed_noise: Vec<f64>,
    probe: Probe,
    noise_weighted: bool,
}

impl ObservationSetup {
    /// Prepares `model` with gramian `kind`, fixed sensors and the probe kind. With
    /// `noise_weighted`, outputs are weighted by the inverse noise spectral density.
    pub fn new(
        model: ModalModel,
        kind: GramianKind,
        fixed: &[SensorSpec],
        probe: Probe,
        noise_weighted: bool,
    ) -> Result<Self> {
        if !(probe.noise_density.is_finite() && probe.noise_density > 0.0) {
            return Err(AnalysisError::invalid(
                "probe.noise_density",
                "must be a positive number",
            ));
        }
        let solver = GramianSolver::new(&model, kind)?;
        let out = model.outputs(fixed);
        Ok(Self {
            fixed_c: out.c,
            fixed_noise: out.noise_density,
            model,
            solver,
            probe,
            noise_weighted,
        })
    }

    /// The model.
    pub fn model(&self) -> &ModalModel {
        &self.model
    }

    /// The probe kind.
    pub fn probe(&self) -> Probe {
        self.probe
    }

    /// Stacked C of the fixed sensors and probes at `positions_m`, with R⁻¹ if weighted.
    pub fn outputs(&self, positions_m: &[f64]) -> (DMatrix<f64>, Option<DVector<f64>>) {
        let nf = self.fixed_c.nrows();
        let n = self.model.state_dim();
        let mut c = DMatrix::zeros(nf + positions_m.len(), n);
        c.view_mut((0, 0), (nf, n)).copy_from(&self.fixed_c);
        for (k, &y) in positions_m.iter().enumerate() {
            c.set_row(nf + k, &self.model.output_row(self.probe.measurement, y).c);
        }
        let weights = self.noise_weighted.then(|| {
            DVector::from_iterator(
                nf + positions_m.len(),
                self.fixed_noise
                    .iter()
                    .copied()
                    .chain(std::iter::repeat_n(
                        self.probe.noise_density,
                        positions_m.len(),
                    ))
                    .map(|d| 1.0 / (d * d)),
            )
        });
        (c, weights)
    }

    /// The gramian with probes at `positions_m`.
    pub fn gramian(&self, positions_m: &[f64]) -> Result<Gramian> {
        let (c, w) = self.outputs(positions_m);
        self.solver.gramian(&c, w.as_ref())
    }
}

/// Gramian quantities at each point of a sweep of one probe.
#[derive(Debug, Clone, PartialEq)]
pub struct Sweep {
    /// Probe positions, m.
    pub positions_m: Vec<f64>,
    /// `[state][point]` singular values by the physical rule.
    pub per_state_physical: Vec<Vec<f64>>,
    /// `[state][point]` singular values by the thesis rule.
    pub per_state_thesis: Vec<Vec<f64>>,
    /// Observation quality Q at each point.
    pub quality: Vec<f64>,
    /// `[state][point]` |L_i| of the Ackermann observer gain, when asked for and the group
    /// has a single output.
    pub observer_gain_abs: Option<Vec<Vec<f64>>>,
    /// Largest relative residual of the gramian equations over the sweep.
    pub max_residual: f64,
}

/// Sweeps one probe over `positions_m` (fixed sensors included), optionally computing the
/// Ackermann gain for `observer_poles` (continuous-time poles, 1/s).
pub fn sweep(
    setup: &ObservationSetup,
    positions_m: &[f64],
    observer_poles: Option<&[Complex<f64>]>,
) -> Result<Sweep> {
    let n = setup.model.state_dim();
    let single_output = setup.fixed_c.nrows() == 0;
    let mut out = Sweep {
        positions_m: positions_m.to_vec(),
        per_state_physical: vec![Vec::with_capacity(positions_m.len()); n],
        per_state_thesis: vec![Vec::with_capacity(positions_m.len()); n],
        quality: Vec::with_capacity(positions_m.len()),
        observer_gain_abs: (observer_poles.is_some() && single_output)
            .then(|| vec![Vec::with_capacity(positions_m.len()); n]),
        max_residual: 0.0,
    };
    for &y in positions_m {
        let g = setup.gramian(&[y])?;
        out.max_residual = out.max_residual.max(g.residual);
        for (i, s) in state_singular_values(&g.w, StateRule::Physical)
            .into_iter()
            .enumerate()
        {
            out.per_state_physical[i].push(s);
        }
        for (i, s) in state_singular_values(&g.w, StateRule::Thesis)
            .into_iter()
            .enumerate()
        {
            out.per_state_thesis[i].push(s);
        }
        out.quality.push(observation_quality(&g.w));
        if let (Some(gains), Some(poles)) = (out.observer_gain_abs.as_mut(), observer_poles) {
            let (c, _) = setup.outputs(&[y]);
            let l = ackermann_observer_gain(setup.model.a(), &c, poles)
                .unwrap_or_else(|_| DVector::from_element(n, f64::INFINITY));
            for (i, v) in l.iter().enumerate() {
                gains[i].push(v.abs());
            }
        }
    }
    Ok(out)
}

/// `count` evenly spaced points on [0, L].
pub fn grid(length_m: f64, count: usize) -> Vec<f64> {
    let count = count.max(2);
    (0..count)
        .map(|k| length_m * k as f64 / (count - 1) as f64)
        .collect()
}

/// Where a sensor of `measurement` kind is blind to each mode.
#[derive(Debug, Clone, PartialEq)]
pub struct ModeNodes {
    /// The mode.
    pub label: ModeLabel,
    /// Zero crossings of its shape along the link, m, ascending.
    pub nodes_m: Vec<f64>,
}

/// Nodal points of each mode for a sensor of `measurement` kind: zeros of the mode's
/// physical displacement β(y)Φ_i (position, velocity, acceleration) or curvature β″(y)Φ_i
/// (strain), bracketed on a 2000-interval grid and refined by Brent to 1e-12 relative.
pub fn nodal_points(model: &ModalModel, measurement: Measurement) -> Vec<ModeNodes> {
    let l = model.link_length_m();
    let shape = |i: usize, y: f64| match measurement {
        Measurement::Strain { .. } => model.curvature_row(y)[i],
        _ => model.displacement_row(y)[i],
    };
    (0..model.modes())
        .map(|i| {
            let brackets = sign_change_brackets(|y| shape(i, y), grid(l, 2001), usize::MAX)
                .unwrap_or_default();
            let nodes_m = brackets
                .into_iter()
                .filter_map(|(a, b)| brent(|y| shape(i, y), a, b, 1e-12, 1e-15).ok())
                .collect();
            ModeNodes {
                label: model.labels()[i],
                nodes_m,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::robot::tests::flashman_spec;
    use crate::model::{Robot, SensorKind};

    fn table3(payload: f64) -> ModalModel {
        let mut s = flashman_spec();
        s.tip.mass_kg = payload;
        s.link.structural_damping_s = 0.0005;
        ModalModel::new(&Robot::new(s).unwrap()).unwrap()
    }

    const ACCEL: Probe = Probe {
        measurement: Measurement::Acceleration,
        noise_density: crate::model::ADXL325_NOISE_DENSITY,
    };

    #[test]
    fn second_beam_mode_node_moves_outboard_with_a_heavier_payload() {
        // §4.6: with 0.425 kg the node of the second beam mode reaches ≈ 0.412 m.
        let node = |payload: f64| {
            let nodes = nodal_points(&table3(payload), Measurement::Acceleration);
            let beam2 = nodes
                .iter()
                .find(|n| n.label == ModeLabel::Beam(2))
                .unwrap();
            *beam2.nodes_m.last().unwrap()
        };
        let nominal = node(0.291);
        let heavy = node(0.425);
        assert!(heavy > nominal, "{nominal} → {heavy}");
        assert!((heavy - 0.412).abs() < 3e-3, "{heavy}");
    }

    #[test]
    fn cart_position_restores_the_belt_states_for_a_strain_gauge() {
        // §4.4 Figures 28–31: a root strain gauge barely sees the belt/cart mode; adding the
        // cart position lifts its singular value by orders of magnitude.
        let m = table3(0.291);
        let strain = Probe {
            measurement: Measurement::Strain {
                distance_from_neutral_axis_m: 0.001585,
            },
            noise_density: 1e-7,
        };
        let alone =
            ObservationSetup::new(m.clone(), GramianKind::Continuous, &[], strain, false).unwrap();
        let cart = SensorSpec {
            id: "cart".into(),
            kind: SensorKind::Position,
            location_m: 0.0,
            noise_density: 1e-6,
            range: None,
        };
        let with_cart =
            ObservationSetup::new(m, GramianKind::Continuous, &[cart], strain, false).unwrap();
        let a = sweep(&alone, &[0.02], None).unwrap();
        let b = sweep(&with_cart, &[0.02], None).unwrap();
        assert!(b.per_state_physical[1][0] > 1e3 * a.per_state_physical[1][0]);
        assert!(b.quality[0] > a.quality[0]);
    }

    #[test]
    fn observer_gains_are_large_where_singular_values_are_small() {
        // Figure 39 vs Figure 25: the gain on the first beam mode grows toward the cart.
        let m = table3(0.291);
        let setup = ObservationSetup::new(m, GramianKind::Continuous, &[], ACCEL, false).unwrap();
        let poles: Vec<Complex<f64>> = (0..6)
            .map(|k| Complex::new(-100.0 - 10.0 * k as f64, 0.0))
            .collect();
        let s = sweep(&setup, &[0.05, 0.42], Some(&poles)).unwrap();
        let gains = s.observer_gain_abs.unwrap();
        assert!(gains[0][0] > gains[0][1], "{:?}", gains[0]);
        assert!(s.per_state_physical[0][0] < s.per_state_physical[0][1]);
    }
}
