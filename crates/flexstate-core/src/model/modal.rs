//! Modal state-space model of a robot (thesis §3.7, eq. 114–121).
//!
//! The generalised symmetric eigenproblem (K − ω²M)v = 0 is solved through the Cholesky
//! factor of M, giving mass-normalised modes Φ (eq. 116: ΦᵀMΦ = I, ΦᵀKΦ = diag ω²), sorted
//! ascending and signed so the rigid (cart or hub) component is positive. With
//! η = Φ⁻¹q the model is η̈ + Ĉη̇ + ω²η = ΦᵀQ·u (eq. 118) and, with z = [η, η̇],
//!
//! ```text
//! ż = [[0, I], [−ω², −Ĉ]]·z + [[0], [ΦᵀQ]]·u        (eq. 120)
//! ```
//!
//! The full modal damping Ĉ = ΦᵀCΦ is kept: the cart damper makes it non-diagonal. Each
//! mode is labelled by what dominates it. A polynomial basis longer than the mode count is
//! truncated to the lowest `beam_modes + 1` modes. Output rows (sensors) live in
//! `model::output`; discretisation in `model::discrete`.
//!
//! The same model can come from imported modal data (`model::imported`): frequencies,
//! modal damping and input gains as given, and the mode shapes tabulated at stations along
//! the link instead of β(y)·Φ on a basis. Everything downstream reads the shapes only
//! through [`ModalModel::displacement_row`] and [`ModalModel::curvature_row`].

use std::f64::consts::TAU;

use nalgebra::{Complex, DMatrix, DVector, Schur, SymmetricEigen};

use super::amm::{MechanicalModel, RigidCoordinate};
use super::basis::ShapeFunctions;
use super::error::{ModelError, Result};
use super::imported::StationShapes;
use super::robot::Robot;

/// What dominates a mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModeLabel {
    /// Free rigid-body motion (torque-driven hub): ω = 0.
    RigidBody,
    /// The drive mode: cart bouncing on the belt, or hub on its joint spring.
    Drive,
    /// The k-th link bending mode (1-based).
    Beam(usize),
}

impl ModeLabel {
    /// Stable machine name: `rigid_body`, `drive`, `beam_1`, `beam_2`, …
    pub fn key(&self) -> String {
        match self {
            ModeLabel::RigidBody => "rigid_body".into(),
            ModeLabel::Drive => "drive".into(),
            ModeLabel::Beam(k) => format!("beam_{k}"),
        }
    }

    /// The label a [`ModeLabel::key`] names.
    pub fn from_key(key: &str) -> Option<Self> {
        match key {
            "rigid_body" => Some(ModeLabel::RigidBody),
            "drive" => Some(ModeLabel::Drive),
            _ => key
                .strip_prefix("beam_")
                .and_then(|k| k.parse().ok())
                .filter(|&k| k >= 1)
                .map(ModeLabel::Beam),
        }
    }

    /// Words for people.
    pub fn describe(&self, rigid: RigidCoordinate) -> String {
        match (self, rigid) {
            (ModeLabel::RigidBody, _) => "rigid-body mode".into(),
            (ModeLabel::Drive, RigidCoordinate::CartTranslation) => {
                "drive mode (cart on belt)".into()
            }
            (ModeLabel::Drive, RigidCoordinate::HubRotation) => "drive mode (hub on joint)".into(),
            (ModeLabel::Beam(k), _) => format!("{} beam mode", ordinal(*k)),
        }
    }
}

fn ordinal(k: usize) -> String {
    match k {
        1 => "first".into(),
        2 => "second".into(),
        3 => "third".into(),
        4 => "fourth".into(),
        5 => "fifth".into(),
        _ => format!("{k}th"),
    }
}

/// Frequencies of one mode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModeFrequency {
    /// What dominates the mode.
    pub label: ModeLabel,
    /// Undamped natural frequency √(ω²)/2π, Hz.
    pub undamped_hz: f64,
    /// Damped frequency |Im λ|/2π from the eigenvalues of A, Hz (0 if overdamped).
    pub damped_hz: f64,
    /// Damping ratio −Re λ/|λ| (from the pair's product and sum when overdamped);
    /// `None` for a rigid-body mode.
    pub damping_ratio: Option<f64>,
}

/// Where a model's mode shapes come from.
#[derive(Debug, Clone, PartialEq)]
enum Shapes {
    /// The assumed-modes model of a link: β(y)·Φ anywhere on it.
    Link {
        basis: ShapeFunctions,
        mechanical: MechanicalModel,
        phi: DMatrix<f64>,
    },
    /// Imported shapes tabulated at stations.
    Stations(StationShapes),
    /// A chain's clamped modes in assumed coordinates [drive, η₁…], times Φ.
    Chain {
        shapes: super::chain_amm::ChainShapes,
        phi: DMatrix<f64>,
    },
}

/// A modal model's coefficients, whatever their source (eq. 118–120).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ModalParts {
    pub rigid: RigidCoordinate,
    pub omega_sq: DVector<f64>,
    pub modal_damping: DMatrix<f64>,
    pub modal_input: DVector<f64>,
    pub labels: Vec<ModeLabel>,
    pub clamped_rad_s: Vec<f64>,
    pub input_unit: &'static str,
}

/// The modal model of a robot.
#[derive(Debug, Clone, PartialEq)]
pub struct ModalModel {
    rigid: RigidCoordinate,
    shapes: Shapes,
    omega_sq: DVector<f64>,
    modal_damping: DMatrix<f64>,
    modal_input: DVector<f64>,
    labels: Vec<ModeLabel>,
    a: DMatrix<f64>,
    b: DMatrix<f64>,
    clamped_rad_s: Vec<f64>,
    input_unit: &'static str,
    eigenvalues: Vec<Complex<f64>>,
    frequencies: Vec<ModeFrequency>,
}

/// Iteration cap for the eigen solvers (nalgebra's defaults iterate without bound).
const MAX_EIGEN_ITERATIONS: usize = 10_000;

/// Mass-normalised solution of (K − ω²M)v = 0, ascending (eq. 116–117).
pub(crate) fn generalized_eigen(
    m: &DMatrix<f64>,
    k: &DMatrix<f64>,
) -> Result<(DVector<f64>, DMatrix<f64>)> {
    let chol = m
        .clone()
        .cholesky()
        .ok_or_else(|| ModelError::Numerical("mass matrix is not positive definite".into()))?;
    let l = chol.l();
    let linv = l
        .clone()
        .try_inverse()
        .ok_or_else(|| ModelError::Numerical("mass matrix factor is singular".into()))?;
    let mut kt = &linv * k * linv.transpose();
    kt = (&kt + kt.transpose()) * 0.5;
    let eig = SymmetricEigen::try_new(kt, f64::EPSILON, MAX_EIGEN_ITERATIONS)
        .ok_or_else(|| ModelError::Numerical("symmetric eigenproblem did not converge".into()))?;
    let mut order: Vec<usize> = (0..eig.eigenvalues.len()).collect();
    order.sort_by(|&i, &j| eig.eigenvalues[i].total_cmp(&eig.eigenvalues[j]));
    let n = m.nrows();
    let mut w2 = DVector::zeros(n);
    let mut phi = DMatrix::zeros(n, n);
    let lt_inv = linv.transpose();
    for (col, &i) in order.iter().enumerate() {
        w2[col] = eig.eigenvalues[i];
        phi.set_column(col, &(&lt_inv * eig.eigenvectors.column(i)));
    }
    Ok((w2, phi))
}

/// Per mode: label, undamped and damped frequency, damping ratio. Each mode is matched to
/// the pair of eigenvalues of A nearest the roots of its own decoupled
/// s² + Ĉ_ii·s + ω_i² (the off-diagonal damping only nudges them), greedily over all pairs.
fn match_mode_frequencies(
    omega_sq: &DVector<f64>,
    modal_damping: &DMatrix<f64>,
    labels: &[ModeLabel],
    eig: &[Complex<f64>],
) -> Vec<ModeFrequency> {
    let n = omega_sq.len();
    let mut guesses = Vec::with_capacity(2 * n);
    for i in 0..n {
        let c = modal_damping[(i, i)];
        let disc = Complex::new(c * c / 4.0 - omega_sq[i], 0.0).sqrt();
        guesses.push((i, Complex::new(-c / 2.0, 0.0) + disc));
        guesses.push((i, Complex::new(-c / 2.0, 0.0) - disc));
    }
    let mut pairs: Vec<(f64, usize, usize)> = Vec::with_capacity(guesses.len() * eig.len());
    for (gi, (_, g)) in guesses.iter().enumerate() {
        for (ei, e) in eig.iter().enumerate() {
            pairs.push(((g - e).norm(), gi, ei));
        }
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut guess_taken = vec![false; guesses.len()];
    let mut eig_taken = vec![false; eig.len()];
    let mut assigned: Vec<Vec<Complex<f64>>> = vec![Vec::with_capacity(2); n];
    for (_, gi, ei) in pairs {
        if !guess_taken[gi] && !eig_taken[ei] {
            guess_taken[gi] = true;
            eig_taken[ei] = true;
            assigned[guesses[gi].0].push(eig[ei]);
        }
    }
    (0..n)
        .map(|i| {
            // A is 2n × 2n, so every mode receives exactly two eigenvalues.
            let (l1, l2) = (assigned[i][0], assigned[i][1]);
            let damped_hz = l1.im.abs().max(l2.im.abs()) / TAU;
            let wn = (l1 * l2).norm().sqrt();
            let damping_ratio = if labels[i] == ModeLabel::RigidBody || wn == 0.0 {
                None
            } else {
                Some(-(l1.re + l2.re) / (2.0 * wn))
            };
            ModeFrequency {
                label: labels[i],
                undamped_hz: omega_sq[i].sqrt() / TAU,
                damped_hz,
                damping_ratio,
            }
        })
        .collect()
}

/// Eq. 114–119 on an assembled second-order model: the lowest `keep` mass-normalised modes,
/// signed with the rigid (drive) component positive and labelled, and the modal damping and
/// input. `drive_stiffness` is the spring between the drive and its input (`None`: a free
/// rigid-body mode).
fn modalize(
    mechanical: &MechanicalModel,
    keep: usize,
    drive_stiffness: Option<f64>,
    clamped_rad_s: Vec<f64>,
    input_unit: &'static str,
) -> Result<(ModalParts, DMatrix<f64>)> {
    let finite = |m: &DMatrix<f64>| m.iter().all(|x| x.is_finite());
    if !(finite(&mechanical.mass)
        && finite(&mechanical.stiffness)
        && finite(&mechanical.damping)
        && mechanical.input.iter().all(|x| x.is_finite()))
    {
        return Err(ModelError::Numerical(
            "the assumed-modes matrices are not finite (parameters out of double-precision range)"
                .into(),
        ));
    }
    let rigid = mechanical.rigid.unwrap_or(RigidCoordinate::CartTranslation);
    let (w2_all, phi_all) = generalized_eigen(&mechanical.mass, &mechanical.stiffness)?;
    let mut omega_sq = w2_all.rows(0, keep).into_owned();
    let mut phi = phi_all.columns(0, keep).into_owned();
    let has_rigid_body_mode = drive_stiffness.is_none();
    if has_rigid_body_mode {
        omega_sq[0] = 0.0; // exact: K has a null vector (eq. 50 note)
    }
    for w2 in omega_sq.iter_mut() {
        if *w2 < 0.0 {
            // round-off of a PSD problem
            *w2 = 0.0;
        }
    }
    // Sign: rigid component positive (largest component if the rigid one vanishes).
    for mut col in phi.column_iter_mut() {
        let max = col.amax();
        let pivot = if col[0].abs() > 1e-9 * max {
            col[0]
        } else {
            col.iter()
                .copied()
                .fold(0.0, |a: f64, x| if x.abs() > a.abs() { x } else { a })
        };
        if pivot < 0.0 {
            col.neg_mut();
        }
    }
    // Labels: the rigid-body mode (torque-driven hub); otherwise the mode whose strain
    // energy sits most in the drive spring (k₀φ₀²/ω², a fraction since φᵀKφ = ω²) is the
    // drive mode; the rest are beam modes in order.
    let mut labels = vec![ModeLabel::Beam(0); keep];
    let first_free = usize::from(has_rigid_body_mode);
    if has_rigid_body_mode {
        labels[0] = ModeLabel::RigidBody;
    } else {
        let k0 = drive_stiffness.unwrap_or(0.0);
        let share = |i: usize| k0 * phi[(0, i)].powi(2) / omega_sq[i].max(f64::MIN_POSITIVE);
        let drive = (0..keep)
            .max_by(|&i, &j| share(i).total_cmp(&share(j)))
            .unwrap_or(0);
        labels[drive] = ModeLabel::Drive;
    }
    let mut k = 0;
    for label in labels.iter_mut().skip(first_free) {
        if let ModeLabel::Beam(_) = label {
            k += 1;
            *label = ModeLabel::Beam(k);
        }
    }
    let modal_damping = phi.transpose() * &mechanical.damping * &phi;
    let modal_input = phi.transpose() * &mechanical.input;
    Ok((
        ModalParts {
            rigid,
            omega_sq,
            modal_damping,
            modal_input,
            labels,
            clamped_rad_s,
            input_unit,
        },
        phi,
    ))
}

impl ModalModel {
    /// Builds the model of a validated robot: basis (TMM or polynomial), AMM assembly,
    /// modal transformation, state space and labels.
    pub fn new(robot: &Robot) -> Result<Self> {
        let (basis, clamped_rad_s) = ShapeFunctions::for_robot(robot)?;
        Self::with_basis(robot, basis, clamped_rad_s)
    }

    /// The model of `robot` on a basis already built for it (`ShapeFunctions::for_robot`,
    /// with the clamped link's frequencies, rad/s): the shapes depend on the link and its
    /// payload only, so a robot that differs in its drive (belt stiffness, cart damping)
    /// reuses them and skips the TMM root search.
    pub fn with_basis(
        robot: &Robot,
        basis: ShapeFunctions,
        clamped_rad_s: Vec<f64>,
    ) -> Result<Self> {
        let spec = robot.spec();
        let mechanical = MechanicalModel::assemble(robot, &basis);
        let (parts, phi) = modalize(
            &mechanical,
            spec.beam_modes + 1,
            robot.drive().drive_stiffness(),
            clamped_rad_s,
            robot.drive().input_unit(),
        )?;
        Self::assemble(
            parts,
            Shapes::Link {
                basis,
                mechanical,
                phi,
            },
        )
    }

    /// The model of a second-order system in assumed coordinates whose shapes another
    /// module evaluates (a chain at a pose: `model::chain_amm`), the lowest `keep` modes.
    pub(crate) fn from_chain(
        mechanical: &MechanicalModel,
        keep: usize,
        drive_stiffness: Option<f64>,
        input_unit: &'static str,
        shapes: super::chain_amm::ChainShapes,
    ) -> Result<Self> {
        let (parts, phi) = modalize(mechanical, keep, drive_stiffness, Vec::new(), input_unit)?;
        Self::assemble(parts, Shapes::Chain { shapes, phi })
    }

    /// The model of imported modal coefficients with shapes tabulated at stations
    /// (`model::imported` checks both).
    pub(crate) fn from_stations(parts: ModalParts, shapes: StationShapes) -> Result<Self> {
        Self::assemble(parts, Shapes::Stations(shapes))
    }

    /// A and B of eq. 120, the eigenvalues of A and the per-mode frequencies.
    fn assemble(parts: ModalParts, shapes: Shapes) -> Result<Self> {
        let ModalParts {
            rigid,
            omega_sq,
            modal_damping,
            modal_input,
            labels,
            clamped_rad_s,
            input_unit,
        } = parts;
        let n = omega_sq.len();
        let mut a = DMatrix::zeros(2 * n, 2 * n);
        a.view_mut((0, n), (n, n)).fill_with_identity();
        a.view_mut((n, 0), (n, n))
            .copy_from(&DMatrix::from_diagonal(&(-&omega_sq)));
        a.view_mut((n, n), (n, n)).copy_from(&(-&modal_damping));
        let mut b = DMatrix::zeros(2 * n, 1);
        b.view_mut((n, 0), (n, 1)).copy_from(&modal_input);
        let eigenvalues: Vec<Complex<f64>> =
            Schur::try_new(a.clone(), f64::EPSILON, MAX_EIGEN_ITERATIONS)
                .ok_or_else(|| {
                    ModelError::Numerical("Schur decomposition of A did not converge".into())
                })?
                .complex_eigenvalues()
                .iter()
                .copied()
                .collect();
        let frequencies = match_mode_frequencies(&omega_sq, &modal_damping, &labels, &eigenvalues);
        Ok(Self {
            rigid,
            shapes,
            omega_sq,
            modal_damping,
            modal_input,
            labels,
            a,
            b,
            clamped_rad_s,
            input_unit,
            eigenvalues,
            frequencies,
        })
    }

    /// Number of modes kept (state dimension is twice this).
    pub fn modes(&self) -> usize {
        self.omega_sq.len()
    }

    /// State dimension 2·modes.
    pub fn state_dim(&self) -> usize {
        2 * self.modes()
    }

    /// ω² per mode, rad²/s² (eq. 118).
    pub fn omega_sq(&self) -> &DVector<f64> {
        &self.omega_sq
    }

    /// Mass-normalised mode matrix Φ (dof × modes), eq. (116)–(117); `None` for imported
    /// shapes.
    pub fn phi(&self) -> Option<&DMatrix<f64>> {
        match &self.shapes {
            Shapes::Link { phi, .. } | Shapes::Chain { phi, .. } => Some(phi),
            Shapes::Stations(_) => None,
        }
    }

    /// Full modal damping Ĉ = ΦᵀCΦ (eq. 118).
    pub fn modal_damping(&self) -> &DMatrix<f64> {
        &self.modal_damping
    }

    /// ΦᵀQ (eq. 118).
    pub fn modal_input(&self) -> &DVector<f64> {
        &self.modal_input
    }

    /// Mode labels, ascending frequency.
    pub fn labels(&self) -> &[ModeLabel] {
        &self.labels
    }

    /// State matrix A (eq. 120).
    pub fn a(&self) -> &DMatrix<f64> {
        &self.a
    }

    /// Input matrix B (eq. 120), one column.
    pub fn b(&self) -> &DMatrix<f64> {
        &self.b
    }

    /// The rigid coordinate.
    pub fn rigid(&self) -> RigidCoordinate {
        self.rigid
    }

    /// The shape functions used.
    pub fn basis(&self) -> Option<&ShapeFunctions> {
        match &self.shapes {
            Shapes::Link { basis, .. } => Some(basis),
            Shapes::Stations(_) | Shapes::Chain { .. } => None,
        }
    }

    /// The second-order model before the modal transformation (`None` for imported shapes).
    pub fn mechanical(&self) -> Option<&MechanicalModel> {
        match &self.shapes {
            Shapes::Link { mechanical, .. } => Some(mechanical),
            Shapes::Stations(_) | Shapes::Chain { .. } => None,
        }
    }

    /// The imported shapes' stations (`None` for a link model).
    pub fn stations(&self) -> Option<&StationShapes> {
        match &self.shapes {
            Shapes::Stations(s) => Some(s),
            Shapes::Link { .. } | Shapes::Chain { .. } => None,
        }
    }

    /// Unit of the input u (m, rad or N·m).
    pub fn input_unit(&self) -> &'static str {
        self.input_unit
    }

    /// TMM natural frequencies of the link clamped at its base with its tip body, Hz.
    pub fn clamped_frequencies_hz(&self) -> Vec<f64> {
        self.clamped_rad_s.iter().map(|w| w / TAU).collect()
    }

    /// Undamped natural frequencies, Hz.
    pub fn natural_frequencies_hz(&self) -> Vec<f64> {
        self.omega_sq.iter().map(|w2| w2.sqrt() / TAU).collect()
    }

    /// Eigenvalues of A, 1/s.
    pub fn eigenvalues(&self) -> &[Complex<f64>] {
        &self.eigenvalues
    }

    /// Per mode: label, undamped and damped frequency, damping ratio.
    pub fn frequencies(&self) -> &[ModeFrequency] {
        &self.frequencies
    }

    /// β(y)·Φ: physical displacement of link point y per unit modal coordinate (eq. 121,
    /// 141), for the rigid coordinate's meaning of displacement (m, or arc m for a hub).
    /// Imported shapes: exact at a station, interpolated between (`StationShapes`).
    pub fn displacement_row(&self, y_m: f64) -> nalgebra::RowDVector<f64> {
        match &self.shapes {
            Shapes::Link { basis, phi, .. } => {
                let (v, _, _) = super::amm::influence(Some(self.rigid), basis, y_m);
                v.transpose() * phi
            }
            Shapes::Stations(s) => s.value_row(y_m),
            Shapes::Chain { shapes, phi } => shapes.rows(y_m).0.transpose() * phi,
        }
    }

    /// β′(y)·Φ: slope of the link at y per unit modal coordinate.
    pub fn slope_row(&self, y_m: f64) -> nalgebra::RowDVector<f64> {
        match &self.shapes {
            Shapes::Link { basis, phi, .. } => {
                let (_, s, _) = super::amm::influence(Some(self.rigid), basis, y_m);
                s.transpose() * phi
            }
            Shapes::Stations(s) => s.slope_row(y_m),
            Shapes::Chain { shapes, phi } => shapes.rows(y_m).1.transpose() * phi,
        }
    }

    /// β″(y)·Φ: curvature of the link at y per unit modal coordinate (eq. 133).
    pub fn curvature_row(&self, y_m: f64) -> nalgebra::RowDVector<f64> {
        match &self.shapes {
            Shapes::Link { basis, phi, .. } => {
                let (_, _, c) = super::amm::influence(Some(self.rigid), basis, y_m);
                c.transpose() * phi
            }
            Shapes::Stations(s) => s.curvature_row(y_m),
            Shapes::Chain { shapes, phi } => shapes.rows(y_m).2.transpose() * phi,
        }
    }

    /// Modal equilibrium for a constant input u: η = Ω⁻²ΦᵀQ·u, η̇ = 0 (η = 0 for a
    /// rigid-body mode, which has no equilibrium).
    pub fn equilibrium(&self, u: f64) -> DVector<f64> {
        let n = self.modes();
        let mut z = DVector::zeros(2 * n);
        for i in 0..n {
            let w2 = self.omega_sq[i];
            if w2 > 0.0 {
                z[i] = self.modal_input[i] * u / w2;
            }
        }
        z
    }

    /// Length of the link, m.
    pub fn link_length_m(&self) -> f64 {
        match &self.shapes {
            Shapes::Link { basis, .. } => basis.length_m(),
            Shapes::Stations(s) => s.tip_m(),
            Shapes::Chain { shapes, .. } => shapes.length_m(),
        }
    }

    /// Undamped frequencies (Hz) of the AMM model of the link clamped at its base, with the
    /// same shape functions: the AMM side of the Table 2 comparison.
    pub fn clamped_amm_frequencies_hz(robot: &Robot, basis: &ShapeFunctions) -> Result<Vec<f64>> {
        let mm = MechanicalModel::clamped_link(robot.link(), robot.tip(), basis);
        let (w2, _) = generalized_eigen(&mm.mass, &mm.stiffness)?;
        Ok(w2.iter().map(|w2| w2.max(0.0).sqrt() / TAU).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::robot::tests::flashman_spec;

    #[test]
    fn modes_are_mass_normalised_and_diagonalise_stiffness() {
        let m = ModalModel::new(&Robot::new(flashman_spec()).unwrap()).unwrap();
        let (mm, phi) = (m.mechanical().unwrap(), m.phi().unwrap());
        let id = phi.transpose() * &mm.mass * phi;
        assert!((id - DMatrix::identity(3, 3)).norm() < 1e-12);
        let k = phi.transpose() * &mm.stiffness * phi;
        assert!((k - DMatrix::from_diagonal(m.omega_sq())).norm() < 1e-9 * m.omega_sq().max());
        assert_eq!(
            m.labels(),
            &[ModeLabel::Beam(1), ModeLabel::Drive, ModeLabel::Beam(2)]
        );
        // The cart damper couples the modes: Ĉ is not diagonal.
        assert!(m.modal_damping()[(0, 1)].abs() > 1e-4);
    }

    #[test]
    fn eigenvalues_of_a_are_the_matched_mode_pairs() {
        let m = ModalModel::new(&Robot::new(flashman_spec()).unwrap()).unwrap();
        let f = m.frequencies();
        for mf in f {
            let z = mf.damping_ratio.unwrap();
            assert!(z > 0.0 && z < 1.0);
            // ω_d = ω_n·√(1−ζ²) up to the small off-diagonal coupling (0.5 %).
            let wn = mf.undamped_hz;
            assert!((mf.damped_hz / (wn * (1.0 - z * z).sqrt()) - 1.0).abs() < 5e-3);
        }
    }
}
