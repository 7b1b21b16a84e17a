//! Linear models a user already has: ż = A·z + B·u, y = C·z + D·u with one input, at one
//! or more values of a named parameter (a payload, a stiffness), as python-control or
//! MATLAB export them. Thesis §5.1.3's mass–spring example (eq. 223–229) is one.
//!
//! [`StateSpaceRobot::new`] checks every set once (finite entries, shapes, sensor ids,
//! distinct parameter values) and sorts the sets by their value. [`StateSpaceRobot::at`]
//! gives the model at a listed value exactly, and between two listed values interpolates
//! every matrix entry linearly between the neighbouring sets. That is only meaningful when
//! all sets share their state coordinates (a physical realisation such as [position,
//! velocity]; not each set's own modal or balanced form): nothing here can check it, so the
//! rule is stated to the user (README, "State-space robots") instead.
//!
//! Deliberately not here: discrete-time imports (the service samples at its own rate, so it
//! needs the continuous model), several inputs (every flexstate controller and bank has one),
//! and any notion of where a sensor is: a state-space robot has no link to place sensors on.

use nalgebra::{Complex, DMatrix, DVector};

use super::discrete::DiscreteModel;
use super::error::{Bound, ModelError, Result, check_count, check_range};
use super::output::OutputModel;
use super::robot::{MAX_SENSORS, check_noise_density, check_sensor_id};
use crate::linalg::neighbours;

/// Largest state dimension of an imported linear model.
pub const MAX_STATES: usize = 32;
/// Largest number of parameter sets in one file.
pub const MAX_SETS: usize = 64;

/// One output of a state-space robot.
#[derive(Debug, Clone, PartialEq)]
pub struct StateSpaceSensor {
    /// Sensor id (the name samples carry).
    pub id: String,
    /// Measurement unit, for people.
    pub unit: String,
    /// White-noise density, unit/√Hz (the Kalman design's R).
    pub noise_density: f64,
}

/// The matrices at one parameter value.
#[derive(Debug, Clone, PartialEq)]
pub struct StateSpaceSet {
    /// The parameter's value.
    pub value: f64,
    /// A (n × n).
    pub a: DMatrix<f64>,
    /// B (n × 1).
    pub b: DMatrix<f64>,
    /// C (sensors × n), rows in sensor order.
    pub c: DMatrix<f64>,
    /// D (sensors × 1).
    pub d: DMatrix<f64>,
}

/// What a user says about a linear robot.
#[derive(Debug, Clone, PartialEq)]
pub struct StateSpaceSpec {
    /// Human-readable name.
    pub name: String,
    /// What the sets are indexed by, e.g. `mass_kg`.
    pub parameter: String,
    /// The input's unit.
    pub input_unit: String,
    /// State names in order (n of them).
    pub states: Vec<String>,
    /// The outputs, in C's row order.
    pub sensors: Vec<StateSpaceSensor>,
    /// The matrix sets, in any order.
    pub sets: Vec<StateSpaceSet>,
    /// The tip's position as a row over the states (what a simulation compares estimates
    /// with); `None`: the robot names no tip.
    pub tip_position: Option<Vec<f64>>,
}

/// A validated state-space robot; its sets are sorted by parameter value.
#[derive(Debug, Clone, PartialEq)]
pub struct StateSpaceRobot {
    spec: StateSpaceSpec,
}

/// One continuous linear model with its outputs.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearModel {
    /// The parameter value it is at.
    pub parameter_value: f64,
    /// A (n × n).
    pub a: DMatrix<f64>,
    /// B (n × 1).
    pub b: DMatrix<f64>,
    /// Every sensor's row, in the robot's order.
    pub outputs: OutputModel,
}

fn check_shape(field: &str, m: &DMatrix<f64>, rows: usize, cols: usize, what: &str) -> Result<()> {
    if m.nrows() != rows || m.ncols() != cols {
        return Err(ModelError::inconsistent(
            field,
            format!(
                "expected {rows} × {cols} ({what}), got {} × {}",
                m.nrows(),
                m.ncols()
            ),
        ));
    }
    if let Some((k, &v)) = m.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        // nalgebra stores column-major.
        let (r, c) = (k % rows, k / rows);
        return Err(ModelError::NotFinite {
            field: format!("{field}[{r}][{c}]"),
            value: v,
        });
    }
    Ok(())
}

impl StateSpaceRobot {
    /// Checks `spec` (shapes, finite entries, ids, distinct values) and sorts its sets.
    pub fn new(mut spec: StateSpaceSpec) -> Result<Self> {
        let n = spec.states.len();
        check_count("states (count)", n, 1, MAX_STATES)?;
        let p = spec.sensors.len();
        check_count("sensors (count)", p, 1, MAX_SENSORS)?;
        check_count("sets (count)", spec.sets.len(), 1, MAX_SETS)?;
        if spec.parameter.is_empty() || spec.parameter.chars().count() > 64 {
            return Err(ModelError::inconsistent(
                "parameter",
                "must be 1 to 64 characters",
            ));
        }
        for (i, s) in spec.sensors.iter().enumerate() {
            let field = |f: &str| format!("sensors[{i}].{f}");
            check_sensor_id(&field("id"), &s.id, spec.sensors[..i].iter().map(|o| &o.id))?;
            check_noise_density(&field("noise_density"), s.noise_density)?;
        }
        if let Some(row) = &spec.tip_position {
            if row.len() != n {
                return Err(ModelError::inconsistent(
                    "tip_position",
                    format!("{} entries: one per state ({n})", row.len()),
                ));
            }
            if let Some(k) = row.iter().position(|v| !v.is_finite()) {
                return Err(ModelError::NotFinite {
                    field: format!("tip_position[{k}]"),
                    value: row[k],
                });
            }
        }
        for (i, set) in spec.sets.iter().enumerate() {
            let field = |f: &str| format!("sets[{i}].{f}");
            if !set.value.is_finite() {
                return Err(ModelError::NotFinite {
                    field: field("value"),
                    value: set.value,
                });
            }
            check_shape(&field("a"), &set.a, n, n, "states × states")?;
            check_shape(&field("b"), &set.b, n, 1, "states × one input")?;
            check_shape(&field("c"), &set.c, p, n, "sensors × states")?;
            check_shape(&field("d"), &set.d, p, 1, "sensors × one input")?;
        }
        // Sorted by value; `sets[i]` in messages is then the position in the file.
        let mut order: Vec<usize> = (0..spec.sets.len()).collect();
        order.sort_by(|&i, &j| spec.sets[i].value.total_cmp(&spec.sets[j].value));
        for w in order.windows(2) {
            if spec.sets[w[0]].value == spec.sets[w[1]].value {
                return Err(ModelError::inconsistent(
                    &format!("sets[{}].value", w[0].max(w[1])),
                    format!(
                        "{} = {} is already given by sets[{}]",
                        spec.parameter,
                        spec.sets[w[0]].value,
                        w[0].min(w[1])
                    ),
                ));
            }
        }
        let sets = std::mem::take(&mut spec.sets);
        let mut sets: Vec<Option<StateSpaceSet>> = sets.into_iter().map(Some).collect();
        spec.sets = order.iter().filter_map(|&i| sets[i].take()).collect();
        Ok(Self { spec })
    }

    /// The robot observed through the outputs `ids` only, in that order (C's and D's rows
    /// picked from every set); an unknown id is refused, naming it.
    pub fn with_outputs(&self, ids: &[String]) -> Result<Self> {
        let sensors = &self.spec.sensors;
        let rows = ids
            .iter()
            .map(|id| {
                sensors.iter().position(|s| &s.id == id).ok_or_else(|| {
                    let known: Vec<&str> = sensors.iter().map(|s| s.id.as_str()).collect();
                    ModelError::inconsistent(
                        "sensors",
                        format!("no output '{id}' (known: {})", known.join(", ")),
                    )
                })
            })
            .collect::<Result<Vec<usize>>>()?;
        let mut spec = self.spec.clone();
        spec.sensors = rows.iter().map(|&k| sensors[k].clone()).collect();
        for set in &mut spec.sets {
            set.c = set.c.select_rows(rows.iter());
            set.d = set.d.select_rows(rows.iter());
        }
        Self::new(spec)
    }

    /// The validated description (sets ascending by value).
    pub fn spec(&self) -> &StateSpaceSpec {
        &self.spec
    }

    /// The listed parameter values, ascending.
    pub fn values(&self) -> Vec<f64> {
        self.spec.sets.iter().map(|s| s.value).collect()
    }

    /// The model at `value`: a listed set exactly, or the entrywise linear interpolation of
    /// its two neighbours. Outside the listed range it is refused, naming the range.
    pub fn at(&self, value: f64) -> Result<LinearModel> {
        let sets = &self.spec.sets;
        let (lo, hi) = (sets[0].value, sets[sets.len() - 1].value);
        check_range(
            &self.spec.parameter,
            value,
            Bound::Closed(lo),
            Bound::Closed(hi),
            "(the listed sets)",
        )?;
        let (below, above, t) = neighbours(&self.values(), value);
        let (below, set) = (&sets[below], &sets[above]);
        let (a, b, c, d) = if t == 0.0 {
            (set.a.clone(), set.b.clone(), set.c.clone(), set.d.clone())
        } else {
            let mix = |x: &DMatrix<f64>, y: &DMatrix<f64>| x * (1.0 - t) + y * t;
            (
                mix(&below.a, &set.a),
                mix(&below.b, &set.b),
                mix(&below.c, &set.c),
                mix(&below.d, &set.d),
            )
        };
        Ok(LinearModel {
            parameter_value: value,
            a,
            b,
            outputs: OutputModel {
                ids: self.spec.sensors.iter().map(|s| s.id.clone()).collect(),
                c,
                d,
                noise_density: self.spec.sensors.iter().map(|s| s.noise_density).collect(),
            },
        })
    }
}

impl LinearModel {
    /// Number of states.
    pub fn states(&self) -> usize {
        self.a.nrows()
    }

    /// Eigenvalues of A (the open-loop poles), ascending by magnitude.
    pub fn poles(&self) -> Vec<Complex<f64>> {
        let mut p: Vec<Complex<f64>> = self.a.complex_eigenvalues().iter().copied().collect();
        p.sort_by(|x, y| x.norm().total_cmp(&y.norm()).then(x.im.total_cmp(&y.im)));
        p
    }

    /// The static state under a held input `u`: z = −A⁻¹·B·u (`None` when A is singular:
    /// a rigid-body or integrating state has no equilibrium).
    pub fn equilibrium(&self, u: f64) -> Option<DVector<f64>> {
        self.a
            .clone()
            .lu()
            .solve(&(-&self.b * u))
            .map(|z| z.column(0).into_owned())
            .filter(|z| z.iter().all(|v| v.is_finite()))
    }

    /// The zero-order-hold model at `sample_rate_hz`, observed through every sensor.
    pub fn discretise(&self, sample_rate_hz: f64) -> Result<DiscreteModel> {
        DiscreteModel::from_continuous(&self.a, &self.b, sample_rate_hz, self.outputs.clone())
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Two masses (a cart on a belt and a payload on a spring) with three outputs: the
    /// cart's acceleration, the payload's, and a position encoder on the cart.
    pub(crate) fn two_mass(payloads: &[f64]) -> StateSpaceRobot {
        let (m1, k1, c1, k2, c2) = (10.0, 2.0e5, 100.0, 300.0, 0.2);
        let set = |m2: f64| {
            let a = DMatrix::from_row_slice(
                4,
                4,
                &[
                    0.0,
                    0.0,
                    1.0,
                    0.0, //
                    0.0,
                    0.0,
                    0.0,
                    1.0, //
                    -(k1 + k2) / m1,
                    k2 / m1,
                    -(c1 + c2) / m1,
                    c2 / m1, //
                    k2 / m2,
                    -k2 / m2,
                    c2 / m2,
                    -c2 / m2,
                ],
            );
            let b = DMatrix::from_row_slice(4, 1, &[0.0, 0.0, k1 / m1, 0.0]);
            let mut c = DMatrix::zeros(3, 4);
            c.set_row(0, &a.row(2));
            c.set_row(1, &a.row(3));
            c[(2, 0)] = 1.0;
            let d = DMatrix::from_row_slice(3, 1, &[k1 / m1, 0.0, 0.0]);
            StateSpaceSet {
                value: m2,
                a,
                b,
                c,
                d,
            }
        };
        let sensor = |id: &str, noise_density: f64| StateSpaceSensor {
            id: id.into(),
            unit: String::new(),
            noise_density,
        };
        StateSpaceRobot::new(StateSpaceSpec {
            name: "two masses".into(),
            parameter: "payload_kg".into(),
            input_unit: "m".into(),
            states: vec!["x1".into(), "x2".into(), "v1".into(), "v2".into()],
            sensors: vec![
                sensor("cart_acc", 2.5e-3),
                sensor("tip_acc", 2.5e-3),
                sensor("cart_pos", 1e-6),
            ],
            sets: payloads.iter().map(|&m| set(m)).collect(),
            tip_position: Some(vec![0.0, 1.0, 0.0, 0.0]),
        })
        .unwrap()
    }

    /// Thesis §5.1.3 (eq. 223–228) as the matrices that reproduce its printed A_full:
    /// m = 1 (the design model) and m = 0.8 (the truth). Eq. 223–224 as printed
    /// (A₂₁ = +1, C = [1 0]) give neither eq. 225 nor eq. 228; see the README's note.
    pub(crate) fn thesis_mass_spring() -> StateSpaceSpec {
        let set = |value: f64, a21: f64, b2: f64, c: [f64; 2], d: f64| StateSpaceSet {
            value,
            a: DMatrix::from_row_slice(2, 2, &[0.0, 1.0, a21, 0.0]),
            b: DMatrix::from_row_slice(2, 1, &[0.0, b2]),
            c: DMatrix::from_row_slice(1, 2, &c),
            d: DMatrix::from_row_slice(1, 1, &[d]),
        };
        StateSpaceSpec {
            name: "thesis §5.1.3 mass-spring".into(),
            parameter: "mass_kg".into(),
            input_unit: "N".into(),
            states: vec!["position".into(), "velocity".into()],
            sensors: vec![StateSpaceSensor {
                id: "accel".into(),
                unit: "m/s²".into(),
                noise_density: 1e-3,
            }],
            sets: vec![
                set(1.0, -1.0, 1.0, [1.0, 1.0], 1.0),
                set(0.8, -1.25, 1.25, [1.25, 1.0], 0.75),
            ],
            tip_position: Some(vec![1.0, 0.0]),
        }
    }

    #[test]
    fn sets_are_sorted_and_listed_values_are_exact() {
        let r = StateSpaceRobot::new(thesis_mass_spring()).unwrap();
        assert_eq!(r.values(), vec![0.8, 1.0]);
        let m = r.at(0.8).unwrap();
        assert_eq!(m.a[(1, 0)], -1.25);
        assert_eq!(m.outputs.d[(0, 0)], 0.75);
        assert_eq!(m.outputs.ids, vec!["accel".to_string()]);
        // Undamped: poles ±i·√(k/m).
        for p in r.at(1.0).unwrap().poles() {
            assert!(
                p.re.abs() < 1e-12 && (p.im.abs() - 1.0).abs() < 1e-12,
                "{p}"
            );
        }
    }

    #[test]
    fn between_sets_every_entry_is_interpolated_linearly() {
        let r = StateSpaceRobot::new(thesis_mass_spring()).unwrap();
        let m = r.at(0.9).unwrap();
        assert!((m.a[(1, 0)] + 1.125).abs() < 1e-12);
        assert!((m.b[(1, 0)] - 1.125).abs() < 1e-12);
        assert!((m.outputs.c[(0, 0)] - 1.125).abs() < 1e-12);
        assert!((m.outputs.d[(0, 0)] - 0.875).abs() < 1e-12);
        let e = r.at(1.2).unwrap_err().to_string();
        assert!(e.contains("mass_kg") && e.contains("[0.8, 1]"), "{e}");
    }

    #[test]
    fn bad_shapes_values_and_ids_name_their_key() {
        let mut s = thesis_mass_spring();
        s.sets[1].b = DMatrix::zeros(3, 1);
        let e = StateSpaceRobot::new(s).unwrap_err().to_string();
        assert!(
            e.contains("sets[1].b") && e.contains("expected 2 × 1"),
            "{e}"
        );

        let mut s = thesis_mass_spring();
        s.sets[0].a[(1, 1)] = f64::NAN;
        let e = StateSpaceRobot::new(s).unwrap_err();
        assert_eq!(e.field(), Some("sets[0].a[1][1]"));

        let mut s = thesis_mass_spring();
        s.sets[1].value = 1.0;
        let e = StateSpaceRobot::new(s).unwrap_err().to_string();
        assert!(e.contains("sets[1].value") && e.contains("sets[0]"), "{e}");

        let mut s = thesis_mass_spring();
        s.sensors.push(s.sensors[0].clone());
        for set in &mut s.sets {
            set.c = DMatrix::zeros(2, 2);
            set.d = DMatrix::zeros(2, 1);
        }
        let e = StateSpaceRobot::new(s).unwrap_err().to_string();
        assert!(
            e.contains("sensors[1].id") && e.contains("already used"),
            "{e}"
        );

        let mut s = thesis_mass_spring();
        s.sets.clear();
        assert!(StateSpaceRobot::new(s).is_err());
    }
}
