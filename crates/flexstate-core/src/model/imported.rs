//! Imported modal models: a robot described by its modes as a finite-element package (or
//! `flexstate model --export-modal`) gives them, at one or more values of a named parameter.
//!
//! Per set and mode: the undamped natural frequency, the damping (ratios ζ, giving
//! Ĉ = diag(2ζω), or the full modal damping matrix Ĉ when the damping is not modal, as a
//! cart damper makes it), the modal input gain ΦᵀQ, and the mode shape's value, slope and
//! curvature at stations along the link from the base (0) to the tip. From these the modal
//! state space is eq. 120 and every sensor row is eq. 121/134/143–144, exactly as for a
//! link built here (`ModalModel::from_stations`); the shapes must be mass-normalised
//! (ΦᵀMΦ = I), which is what makes Γ = ΦᵀQ and ω² the model's own coefficients.
//!
//! Between two stations a shape's value is the cubic Hermite interpolant of the values and
//! slopes at both ends and its curvature is interpolated linearly; at a station both are
//! exact. Sensors must sit at stations. Between two sets the model interpolates linearly in
//! the parameter: each mode's 1/f² (exact for a mass on a spring whose mass is the
//! parameter, as a payload is), the damping ratios or Ĉ, the gains and the shapes, after
//! each set's modes have been signed like the previous set's (a mode shape's sign is
//! arbitrary; a flip is a change of modal coordinate, so it changes no output).
//!
//! Not here: reading a vendor's file (the service's `config` converts text), mode tracking
//! across sets beyond sign (modes must be listed in the same order in every set).

use std::f64::consts::TAU;

use nalgebra::{DMatrix, DVector, RowDVector};

use super::amm::RigidCoordinate;
use super::error::{Bound, ModelError, Result, check_count, check_range};
use super::modal::{ModalModel, ModalParts, ModeLabel};
use super::robot::{MAX_SENSORS, SensorSpec, check_sensor};
use crate::linalg::{bracket, neighbours};

/// Largest number of modes of an imported model.
pub const MAX_IMPORTED_MODES: usize = 12;
/// Largest number of stations.
pub const MAX_STATIONS: usize = 256;
/// Largest number of sets.
pub const MAX_MODAL_SETS: usize = 64;
/// A sensor is at a station when within this distance of it, m.
pub const STATION_TOLERANCE_M: f64 = 1e-9;

/// What the input u is, which fixes its unit and the rigid coordinate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImportedInput {
    /// A belt (pulley) displacement driving a cart, m.
    BeltDisplacement,
    /// A motor angle driving a hub through a joint spring, rad.
    MotorAngle,
    /// A torque on a hub, N·m.
    HubTorque,
}

impl ImportedInput {
    /// The input's unit.
    pub fn unit(self) -> &'static str {
        match self {
            ImportedInput::BeltDisplacement => "m",
            ImportedInput::MotorAngle => "rad",
            ImportedInput::HubTorque => "N·m",
        }
    }

    fn rigid(self) -> RigidCoordinate {
        match self {
            ImportedInput::BeltDisplacement => RigidCoordinate::CartTranslation,
            ImportedInput::MotorAngle | ImportedInput::HubTorque => RigidCoordinate::HubRotation,
        }
    }
}

/// The modal damping of a set.
#[derive(Debug, Clone, PartialEq)]
pub enum ModalDamping {
    /// One ratio per mode: Ĉ = diag(2ζω).
    Ratios(Vec<f64>),
    /// The full Ĉ (modes × modes), 1/s.
    Matrix(DMatrix<f64>),
}

/// One station: every mode's shape there.
#[derive(Debug, Clone, PartialEq)]
pub struct Station {
    /// Distance from the base along the link, m.
    pub location_m: f64,
    /// Per mode: displacement per unit modal coordinate (m, or arc m on a hub).
    pub value: Vec<f64>,
    /// Per mode: slope, 1/1.
    pub slope: Vec<f64>,
    /// Per mode: curvature, 1/m.
    pub curvature: Vec<f64>,
}

/// The modes at one parameter value.
#[derive(Debug, Clone, PartialEq)]
pub struct ModalSet {
    /// The parameter's value.
    pub value: f64,
    /// Undamped natural frequencies, Hz (0 for a rigid-body mode).
    pub frequencies_hz: Vec<f64>,
    /// Modal damping.
    pub damping: ModalDamping,
    /// Modal input gains ΦᵀQ.
    pub input_gains: Vec<f64>,
    /// Stations, ascending from 0 to the tip; the same locations in every set.
    pub stations: Vec<Station>,
}

/// What a user says about an imported modal robot.
#[derive(Debug, Clone, PartialEq)]
pub struct ModalRobotSpec {
    /// Human-readable name.
    pub name: String,
    /// What the sets are indexed by, e.g. `tip_mass_kg`.
    pub parameter: String,
    /// The input.
    pub input: ImportedInput,
    /// Per mode, what dominates it (default: a 0 Hz mode is the rigid-body mode, the others
    /// beam modes in order).
    pub labels: Option<Vec<ModeLabel>>,
    /// Sensors, each at a station.
    pub sensors: Vec<SensorSpec>,
    /// The sets, in any order.
    pub sets: Vec<ModalSet>,
}

/// A validated imported modal robot; sets sorted by value and signed alike.
#[derive(Debug, Clone, PartialEq)]
pub struct ModalRobot {
    spec: ModalRobotSpec,
    labels: Vec<ModeLabel>,
}

/// Mode shapes tabulated at stations (the imported counterpart of β(y)·Φ).
#[derive(Debug, Clone, PartialEq)]
pub struct StationShapes {
    locations_m: Vec<f64>,
    /// stations × modes.
    value: DMatrix<f64>,
    slope: DMatrix<f64>,
    curvature: DMatrix<f64>,
}

impl StationShapes {
    /// The tip: the last station, m.
    pub fn tip_m(&self) -> f64 {
        self.locations_m[self.locations_m.len() - 1]
    }

    /// The station locations, m, ascending.
    pub fn locations_m(&self) -> &[f64] {
        &self.locations_m
    }

    /// Displacement per unit modal coordinate at y: the station's row, or the cubic
    /// Hermite interpolant of the neighbouring values and slopes.
    pub fn value_row(&self, y_m: f64) -> RowDVector<f64> {
        // Two or more stations (`ModalRobot::new` checks).
        let (i, t) = bracket(&self.locations_m, y_m);
        let h = self.locations_m[i + 1] - self.locations_m[i];
        let (t2, t3) = (t * t, t * t * t);
        let h00 = 2.0 * t3 - 3.0 * t2 + 1.0;
        let h10 = t3 - 2.0 * t2 + t;
        let h01 = -2.0 * t3 + 3.0 * t2;
        let h11 = t3 - t2;
        self.value.row(i) * h00
            + self.slope.row(i) * (h10 * h)
            + self.value.row(i + 1) * h01
            + self.slope.row(i + 1) * (h11 * h)
    }

    /// Slope per unit modal coordinate at y: the station's row, or the Hermite
    /// interpolant's derivative.
    pub fn slope_row(&self, y_m: f64) -> RowDVector<f64> {
        // Two or more stations (`ModalRobot::new` checks).
        let (i, t) = bracket(&self.locations_m, y_m);
        let h = self.locations_m[i + 1] - self.locations_m[i];
        let t2 = t * t;
        let d00 = (6.0 * t2 - 6.0 * t) / h;
        let d10 = 3.0 * t2 - 4.0 * t + 1.0;
        let d01 = (-6.0 * t2 + 6.0 * t) / h;
        let d11 = 3.0 * t2 - 2.0 * t;
        self.value.row(i) * d00
            + self.slope.row(i) * d10
            + self.value.row(i + 1) * d01
            + self.slope.row(i + 1) * d11
    }

    /// Curvature per unit modal coordinate at y: the station's row, or linear between.
    pub fn curvature_row(&self, y_m: f64) -> RowDVector<f64> {
        // Two or more stations (`ModalRobot::new` checks).
        let (i, t) = bracket(&self.locations_m, y_m);
        self.curvature.row(i) * (1.0 - t) + self.curvature.row(i + 1) * t
    }
}

fn finite_list(field: &str, v: &[f64], len: usize) -> Result<()> {
    check_count(&format!("{field} (count)"), v.len(), len, len)?;
    if let Some((i, &x)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
        return Err(ModelError::NotFinite {
            field: format!("{field}[{i}]"),
            value: x,
        });
    }
    Ok(())
}

/// Checks one set against the first set's mode count and stations.
fn check_set(i: usize, set: &ModalSet, modes: usize, stations: &[f64]) -> Result<()> {
    let field = |f: &str| format!("sets[{i}].{f}");
    if !set.value.is_finite() {
        return Err(ModelError::NotFinite {
            field: field("value"),
            value: set.value,
        });
    }
    finite_list(&field("frequencies_hz"), &set.frequencies_hz, modes)?;
    for (k, &f) in set.frequencies_hz.iter().enumerate() {
        check_range(
            &field(&format!("frequencies_hz[{k}]")),
            f,
            Bound::Closed(0.0),
            Bound::Closed(1e5),
            "Hz",
        )?;
    }
    match &set.damping {
        ModalDamping::Ratios(z) => {
            finite_list(&field("damping_ratios"), z, modes)?;
            for (k, &x) in z.iter().enumerate() {
                check_range(
                    &field(&format!("damping_ratios[{k}]")),
                    x,
                    Bound::Closed(0.0),
                    Bound::Closed(10.0),
                    "",
                )?;
            }
        }
        ModalDamping::Matrix(c) => {
            if c.shape() != (modes, modes) {
                return Err(ModelError::inconsistent(
                    &field("modal_damping"),
                    format!(
                        "expected {modes} × {modes} (modes × modes), got {:?}",
                        c.shape()
                    ),
                ));
            }
            if let Some(x) = c.iter().find(|x| !x.is_finite()) {
                return Err(ModelError::NotFinite {
                    field: field("modal_damping"),
                    value: *x,
                });
            }
        }
    }
    finite_list(&field("input_gains"), &set.input_gains, modes)?;
    check_count(
        &field("stations (count)"),
        set.stations.len(),
        stations.len(),
        stations.len(),
    )?;
    for (j, st) in set.stations.iter().enumerate() {
        let sf = |f: &str| field(&format!("stations[{j}].{f}"));
        if st.location_m != stations[j] {
            return Err(ModelError::inconsistent(
                &sf("location_m"),
                format!(
                    "{} m where sets[0] has {} m: every set gives its shapes at the same stations",
                    st.location_m, stations[j]
                ),
            ));
        }
        finite_list(&sf("value"), &st.value, modes)?;
        finite_list(&sf("slope"), &st.slope, modes)?;
        finite_list(&sf("curvature"), &st.curvature, modes)?;
    }
    Ok(())
}

/// Checks the first set's station locations: from 0, strictly ascending, finite.
fn check_stations(set: &ModalSet) -> Result<Vec<f64>> {
    check_count(
        "sets[0].stations (count)",
        set.stations.len(),
        2,
        MAX_STATIONS,
    )?;
    let locs: Vec<f64> = set.stations.iter().map(|s| s.location_m).collect();
    if locs[0] != 0.0 {
        return Err(ModelError::inconsistent(
            "sets[0].stations[0].location_m",
            format!("is {} m: the first station is the base, 0 m", locs[0]),
        ));
    }
    for (j, w) in locs.windows(2).enumerate() {
        check_range(
            &format!("sets[0].stations[{}].location_m", j + 1),
            w[1],
            Bound::Open(w[0]),
            Bound::Closed(1e3),
            "m (ascending)",
        )?;
    }
    Ok(locs)
}

/// Flips `set`'s modes whose shapes point against `reference`'s (by their dot product over
/// the stations' values).
fn sign_like(set: &mut ModalSet, reference: &ModalSet) {
    let modes = set.frequencies_hz.len();
    for k in 0..modes {
        let dot: f64 = set
            .stations
            .iter()
            .zip(&reference.stations)
            .map(|(a, b)| a.value[k] * b.value[k])
            .sum();
        if dot >= 0.0 {
            continue;
        }
        set.input_gains[k] = -set.input_gains[k];
        for st in &mut set.stations {
            st.value[k] = -st.value[k];
            st.slope[k] = -st.slope[k];
            st.curvature[k] = -st.curvature[k];
        }
        if let ModalDamping::Matrix(c) = &mut set.damping {
            // Ĉ → S·Ĉ·S with S = diag(±1): row and column k flip, the diagonal stays.
            c.row_mut(k).neg_mut();
            c.column_mut(k).neg_mut();
        }
    }
}

impl ModalRobot {
    /// Checks `spec` and sorts and signs its sets.
    pub fn new(mut spec: ModalRobotSpec) -> Result<Self> {
        check_count("sets (count)", spec.sets.len(), 1, MAX_MODAL_SETS)?;
        if spec.parameter.is_empty() || spec.parameter.chars().count() > 64 {
            return Err(ModelError::inconsistent(
                "parameter",
                "must be 1 to 64 characters",
            ));
        }
        let modes = spec.sets[0].frequencies_hz.len();
        check_count(
            "sets[0].frequencies_hz (count)",
            modes,
            1,
            MAX_IMPORTED_MODES,
        )?;
        let stations = check_stations(&spec.sets[0])?;
        let ratios = matches!(spec.sets[0].damping, ModalDamping::Ratios(_));
        for (i, set) in spec.sets.iter().enumerate() {
            check_set(i, set, modes, &stations)?;
            if matches!(set.damping, ModalDamping::Ratios(_)) != ratios {
                return Err(ModelError::inconsistent(
                    &format!("sets[{i}]"),
                    "give damping the same way in every set (damping_ratios or modal_damping)",
                ));
            }
        }
        let tip = stations[stations.len() - 1];
        check_count("sensors (count)", spec.sensors.len(), 0, MAX_SENSORS)?;
        for (i, s) in spec.sensors.iter().enumerate() {
            check_sensor(i, s, &spec.sensors[..i], tip)?;
            if !stations
                .iter()
                .any(|&x| (x - s.location_m).abs() <= STATION_TOLERANCE_M)
            {
                return Err(ModelError::inconsistent(
                    &format!("sensors[{i}].location_m"),
                    format!(
                        "{} m is not a station; shapes are given at {stations:?} m",
                        s.location_m
                    ),
                ));
            }
        }
        let labels = match spec.labels.take() {
            Some(l) => {
                check_count("labels (count)", l.len(), modes, modes)?;
                l
            }
            None => default_labels(&spec.sets[0].frequencies_hz),
        };
        spec.sets.sort_by(|a, b| a.value.total_cmp(&b.value));
        for k in 1..spec.sets.len() {
            if spec.sets[k].value == spec.sets[k - 1].value {
                return Err(ModelError::inconsistent(
                    "sets",
                    format!("{} = {} is given twice", spec.parameter, spec.sets[k].value),
                ));
            }
            let (done, rest) = spec.sets.split_at_mut(k);
            sign_like(&mut rest[0], &done[k - 1]);
        }
        Ok(Self { spec, labels })
    }

    /// The validated description (sets ascending by value, signed alike).
    pub fn spec(&self) -> &ModalRobotSpec {
        &self.spec
    }

    /// The sensors.
    pub fn sensors(&self) -> &[SensorSpec] {
        &self.spec.sensors
    }

    /// The listed parameter values, ascending.
    pub fn values(&self) -> Vec<f64> {
        self.spec.sets.iter().map(|s| s.value).collect()
    }

    /// Per mode, what dominates it.
    pub fn labels(&self) -> &[ModeLabel] {
        &self.labels
    }

    /// The modal model at `value`: a listed set exactly, or the linear interpolation of its
    /// two neighbours' coefficients. Outside the listed range it is refused.
    pub fn model_at(&self, value: f64) -> Result<ModalModel> {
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
        self.build(&sets[below], &sets[above], t)
    }

    /// The model of (1 − t)·below + t·above.
    fn build(&self, below: &ModalSet, above: &ModalSet, t: f64) -> Result<ModalModel> {
        let mix = |a: f64, b: f64| a * (1.0 - t) + b * t;
        let mixed = |a: &[f64], b: &[f64]| -> Vec<f64> {
            a.iter().zip(b).map(|(x, y)| mix(*x, *y)).collect()
        };
        let modes = below.frequencies_hz.len();
        // 1/f² is linear in the parameter for a mass on a spring with the parameter as
        // its mass (a payload); a rigid-body mode stays at 0 Hz.
        let f_hz: Vec<f64> = below
            .frequencies_hz
            .iter()
            .zip(&above.frequencies_hz)
            .map(|(&a, &b)| {
                if a == b || a == 0.0 || b == 0.0 {
                    mix(a, b)
                } else {
                    mix(a.powi(-2), b.powi(-2)).powf(-0.5)
                }
            })
            .collect();
        let omega_sq = DVector::from_iterator(modes, f_hz.iter().map(|f| (TAU * f).powi(2)));
        let modal_damping = match (&below.damping, &above.damping) {
            (ModalDamping::Matrix(a), ModalDamping::Matrix(b)) => a * (1.0 - t) + b * t,
            (ModalDamping::Ratios(a), ModalDamping::Ratios(b)) => {
                DMatrix::from_diagonal(&DVector::from_iterator(
                    modes,
                    mixed(a, b)
                        .iter()
                        .zip(&f_hz)
                        .map(|(z, f)| 2.0 * z * TAU * f),
                ))
            }
            _ => unreachable!("ModalRobot::new checks every set damps the same way"),
        };
        let stations = below.stations.len();
        let table = |get: fn(&Station) -> &Vec<f64>| {
            DMatrix::from_fn(stations, modes, |j, k| {
                mix(get(&below.stations[j])[k], get(&above.stations[j])[k])
            })
        };
        let shapes = StationShapes {
            locations_m: below.stations.iter().map(|s| s.location_m).collect(),
            value: table(|s| &s.value),
            slope: table(|s| &s.slope),
            curvature: table(|s| &s.curvature),
        };
        ModalModel::from_stations(
            ModalParts {
                rigid: self.spec.input.rigid(),
                omega_sq,
                modal_damping,
                modal_input: DVector::from_vec(mixed(&below.input_gains, &above.input_gains)),
                labels: self.labels.clone(),
                clamped_rad_s: Vec::new(),
                input_unit: self.spec.input.unit(),
            },
            shapes,
        )
    }
}

/// A 0 Hz mode is the rigid-body mode; the others are beam modes in order.
fn default_labels(frequencies_hz: &[f64]) -> Vec<ModeLabel> {
    let mut k = 0;
    frequencies_hz
        .iter()
        .map(|&f| {
            if f == 0.0 {
                ModeLabel::RigidBody
            } else {
                k += 1;
                ModeLabel::Beam(k)
            }
        })
        .collect()
}

/// A link robot exported as an imported one: its models at `payloads_kg` (its tip mass),
/// shapes at `stations_m` (ascending from 0 to the tip; [`link_stations`] gives the usual
/// ones), its sensors and mode labels. Read back, it gives the same models (the round trip
/// `flexstate model --export-modal` makes).
pub fn export_link(
    robot: &super::Robot,
    payloads_kg: &[f64],
    stations_m: &[f64],
) -> Result<ModalRobotSpec> {
    let mut sets = Vec::with_capacity(payloads_kg.len());
    let mut labels = None;
    for &p in payloads_kg {
        let m = ModalModel::new(&robot.with_tip_mass(p)?)?;
        if labels.is_none() {
            labels = Some(m.labels().to_vec());
        }
        sets.push(export_set(&m, p, stations_m));
    }
    let input = match robot.drive() {
        super::DriveSpec::Gantry { .. } => ImportedInput::BeltDisplacement,
        super::DriveSpec::Rotary {
            input: super::RotaryInput::Torque,
            ..
        } => ImportedInput::HubTorque,
        super::DriveSpec::Rotary { .. } => ImportedInput::MotorAngle,
    };
    Ok(ModalRobotSpec {
        name: robot.spec().name.clone(),
        parameter: "tip_mass_kg".into(),
        input,
        labels,
        sensors: robot.sensors().to_vec(),
        sets,
    })
}

/// Stations for exporting a link: the base, every sensor, the tip and `between` more
/// evenly spaced, ascending without repeats.
pub fn link_stations(robot: &super::Robot, between: usize) -> Vec<f64> {
    let l = robot.link().length_m;
    let mut s: Vec<f64> = (0..=between + 1)
        .map(|i| l * i as f64 / (between + 1) as f64)
        .collect();
    s.extend(robot.sensors().iter().map(|x| x.location_m));
    s.sort_by(f64::total_cmp);
    s.dedup_by(|a, b| (*a - *b).abs() <= STATION_TOLERANCE_M);
    // The tip exactly (l·i/(n+1) may round past it).
    if let Some(last) = s.last_mut() {
        *last = l;
    }
    s
}

/// One set of a link's model for export: its coefficients and its shapes at `stations_m`.
fn export_set(model: &ModalModel, value: f64, stations_m: &[f64]) -> ModalSet {
    let n = model.modes();
    let stations = stations_m
        .iter()
        .map(|&y| {
            let v = model.displacement_row(y);
            Station {
                location_m: y,
                value: v.iter().copied().collect(),
                slope: model.slope_row(y).iter().copied().collect(),
                curvature: model.curvature_row(y).iter().copied().collect(),
            }
        })
        .collect();
    ModalSet {
        value,
        frequencies_hz: (0..n)
            .map(|i| model.omega_sq()[i].max(0.0).sqrt() / TAU)
            .collect(),
        damping: ModalDamping::Matrix(model.modal_damping().clone()),
        input_gains: model.modal_input().iter().copied().collect(),
        stations,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Robot;
    use crate::model::SensorKind;
    use crate::model::presets::{flashman_table10, with_accelerometers};

    /// FLASHMan (Table 10, cart/middle/tip accelerometers and a strain gauge) and its
    /// export at `payloads`, stations at the sensors and every 6 cm.
    fn flashman(payloads: &[f64]) -> (Robot, ModalRobotSpec) {
        let mut spec = with_accelerometers(
            flashman_table10(),
            &[("cart", 0.0), ("mid", 0.239), ("tip", 0.42)],
        );
        spec.sensors.push(SensorSpec {
            id: "gauge".into(),
            kind: SensorKind::Strain {
                distance_from_neutral_axis_m: 0.001585,
            },
            location_m: 0.06,
            noise_density: 1e-7,
            range: None,
        });
        let robot = Robot::new(spec).unwrap();
        let imported = export_link(&robot, payloads, &link_stations(&robot, 6)).unwrap();
        (robot, imported)
    }

    fn rel(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
        (a - b).amax() / b.amax()
    }

    #[test]
    fn flashman_exported_and_read_back_is_the_same_model() {
        let payloads = [0.1, 0.281, 0.5];
        let (robot, spec) = flashman(&payloads);
        let imported = ModalRobot::new(spec).unwrap();
        for p in payloads {
            let link = ModalModel::new(&robot.with_tip_mass(p).unwrap()).unwrap();
            let back = imported.model_at(p).unwrap();
            for (a, b) in link.frequencies().iter().zip(back.frequencies()) {
                assert!(
                    (a.undamped_hz / b.undamped_hz - 1.0).abs() < 1e-12,
                    "{a:?} {b:?}"
                );
                assert!(
                    (a.damped_hz / b.damped_hz - 1.0).abs() < 1e-9,
                    "{a:?} {b:?}"
                );
                assert_eq!(a.label, b.label);
            }
            assert!(rel(back.a(), link.a()) < 1e-12);
            assert!(rel(back.b(), link.b()) < 1e-12);
            let (lo, bo) = (
                link.outputs(robot.sensors()),
                back.outputs(imported.sensors()),
            );
            assert!(rel(&bo.c, &lo.c) < 1e-12, "C\n{}\n{}", bo.c, lo.c);
            assert!(rel(&bo.d, &lo.d) < 1e-12);
            assert_eq!(back.link_length_m(), 0.42);
        }
    }

    #[test]
    fn between_sets_the_model_is_near_the_link_model_there() {
        // Linear interpolation of coefficients between 0.25 and 0.31 kg against the link
        // built at 0.281 kg: frequencies within 0.1 %, tip rows within 1 %.
        let (robot, spec) = flashman(&[0.25, 0.31]);
        let imported = ModalRobot::new(spec).unwrap();
        let link = ModalModel::new(&robot).unwrap();
        let mid = imported.model_at(0.281).unwrap();
        for (a, b) in link.frequencies().iter().zip(mid.frequencies()) {
            assert!(
                (a.undamped_hz / b.undamped_hz - 1.0).abs() < 1e-3,
                "{a:?} {b:?}"
            );
        }
        let (lt, mt) = (link.tip_position().c, mid.tip_position().c);
        assert!((&lt - &mt).amax() < 1e-2 * lt.amax(), "{lt} {mt}");
        let e = imported.model_at(0.4).unwrap_err().to_string();
        assert!(
            e.contains("tip_mass_kg") && e.contains("[0.25, 0.31]"),
            "{e}"
        );
    }

    #[test]
    fn between_stations_shapes_follow_the_hermite_cubic() {
        // One mode with the shape y³ − y: exact value and slope from a cubic Hermite
        // interpolant; the curvature 6y is linear, so exact as well.
        let st = |y: f64| Station {
            location_m: y,
            value: vec![y.powi(3) - y],
            slope: vec![3.0 * y * y - 1.0],
            curvature: vec![6.0 * y],
        };
        let spec = ModalRobotSpec {
            name: "cubic".into(),
            parameter: "p".into(),
            input: ImportedInput::HubTorque,
            labels: None,
            sensors: vec![],
            sets: vec![ModalSet {
                value: 0.0,
                frequencies_hz: vec![3.0],
                damping: ModalDamping::Ratios(vec![0.01]),
                input_gains: vec![1.0],
                stations: vec![st(0.0), st(0.5), st(1.0)],
            }],
        };
        let m = ModalRobot::new(spec).unwrap().model_at(0.0).unwrap();
        for y in [0.1, 0.3, 0.77, 0.99] {
            let v = m.displacement_row(y)[0];
            assert!((v - (y.powi(3) - y)).abs() < 1e-14, "{y}: {v}");
            assert!((m.slope_row(y)[0] - (3.0 * y * y - 1.0)).abs() < 1e-13);
            assert!((m.curvature_row(y)[0] - 6.0 * y).abs() < 1e-13);
        }
        // Ratios: Ĉ = 2ζω; a 3 Hz mode with ζ = 0.01 keeps them.
        let f = m.frequencies()[0];
        assert!((f.undamped_hz - 3.0).abs() < 1e-12);
        assert!((f.damping_ratio.unwrap() - 0.01).abs() < 1e-12);
        assert_eq!(m.labels(), &[ModeLabel::Beam(1)]);
    }

    #[test]
    fn a_flipped_mode_is_signed_like_its_neighbour_and_changes_no_output() {
        let (robot, mut spec) = flashman(&[0.25, 0.31]);
        let want = ModalRobot::new(spec.clone())
            .unwrap()
            .model_at(0.281)
            .unwrap();
        // Flip mode 2 of the upper set in the file.
        let up = &mut spec.sets[1];
        up.input_gains[2] = -up.input_gains[2];
        for s in &mut up.stations {
            s.value[2] = -s.value[2];
            s.slope[2] = -s.slope[2];
            s.curvature[2] = -s.curvature[2];
        }
        if let ModalDamping::Matrix(c) = &mut up.damping {
            c.row_mut(2).neg_mut();
            c.column_mut(2).neg_mut();
        }
        let got = ModalRobot::new(spec).unwrap().model_at(0.281).unwrap();
        let (w, g) = (want.outputs(robot.sensors()), got.outputs(robot.sensors()));
        assert!(rel(&g.c, &w.c) < 1e-12);
        assert!(rel(got.a(), want.a()) < 1e-12);
    }

    #[test]
    fn bad_imports_name_their_key() {
        let (_, spec) = flashman(&[0.281]);
        let mut s = spec.clone();
        s.sensors[1].location_m = 0.2;
        let e = ModalRobot::new(s).unwrap_err().to_string();
        assert!(
            e.contains("sensors[1].location_m") && e.contains("not a station"),
            "{e}"
        );
        let mut s = spec.clone();
        s.sets[0].stations[0].location_m = 0.01;
        let e = ModalRobot::new(s).unwrap_err().to_string();
        assert!(
            e.contains("stations[0].location_m") && e.contains("base"),
            "{e}"
        );
        let mut s = spec.clone();
        s.sets[0].stations[3].curvature.pop();
        let e = ModalRobot::new(s).unwrap_err().to_string();
        assert!(e.contains("sets[0].stations[3].curvature"), "{e}");
        let mut s = spec.clone();
        s.sets[0].frequencies_hz[1] = f64::NAN;
        let e = ModalRobot::new(s).unwrap_err();
        assert_eq!(e.field(), Some("sets[0].frequencies_hz[1]"));
        let mut s = spec.clone();
        let mut other = s.sets[0].clone();
        other.value = 0.3;
        other.damping = ModalDamping::Ratios(vec![0.01; 3]);
        s.sets.push(other);
        let e = ModalRobot::new(s).unwrap_err().to_string();
        assert!(e.contains("sets[1]") && e.contains("same way"), "{e}");
        let mut s = spec;
        s.sets.push(s.sets[0].clone());
        let e = ModalRobot::new(s).unwrap_err().to_string();
        assert!(e.contains("twice"), "{e}");
    }
}
