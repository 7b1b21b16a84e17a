//! Closed-loop analysis with model error (thesis §5.1.3, eq. 216–221; §6.8.1).
//!
//! The controller u = −K·z̄ acts on the prediction z̄(k) of a current-form observer with gain
//! L, both designed on a model (A, B, C, D), while the true plant is (A_t, B_t, C_t, D_t) —
//! possibly with another payload and so other modal coordinates. With the state [x, z̄]:
//!
//! ```text
//! x(k+1) = A_t·x − B_t·K·z̄
//! z̄(k+1) = A·L·C_t·x + (A − B·K − A·L·C − A·L·(D_t − D)·K)·z̄
//! ```
//!
//! (the discrete counterpart of eq. 221, for the loop `sim::scenario` runs). Without model
//! error its eigenvalues are those of A − BK together with A − A·L·C (the separation
//! principle, eq. 222); with error they couple and move. [`stability_map`] evaluates the
//! spectral radius over a grid of designed and true payloads.
//!
//! [`continuous_loop`] is eq. 221 itself, on [z, e] with e = z − ẑ, for a continuous
//! observer ż̂ = Aẑ + Bu + L(y − Cẑ − Du) and u = −K·ẑ: the form of thesis §5.1.3's
//! example (eq. 225–229), which the tests reproduce entry by entry.

use nalgebra::{Complex, DMatrix};

use super::ControlError;
use crate::model::{DiscreteModel, LinearModel};

/// The coupled plant-plus-observer loop.
#[derive(Debug, Clone, PartialEq)]
pub struct CoupledLoop {
    /// The loop matrix on [x, z̄].
    pub matrix: DMatrix<f64>,
    /// Its eigenvalues.
    pub eigenvalues: Vec<Complex<f64>>,
    /// Largest |λ|.
    pub spectral_radius: f64,
}

/// Builds the coupled loop for a true plant and a design (K: 1 × n, L: n × p, current form).
/// The plant and the design must share inputs and sensor rows (same sensors).
pub fn coupled_loop(
    truth: &DiscreteModel,
    design: &DiscreteModel,
    k: &DMatrix<f64>,
    l: &DMatrix<f64>,
) -> CoupledLoop {
    let nt = truth.ad.nrows();
    let n = design.ad.nrows();
    let (a, b, c, d) = (&design.ad, &design.bd, &design.outputs.c, &design.outputs.d);
    let (at, bt, ct, dt) = (&truth.ad, &truth.bd, &truth.outputs.c, &truth.outputs.d);
    let al = a * l;
    let mut m = DMatrix::zeros(nt + n, nt + n);
    m.view_mut((0, 0), (nt, nt)).copy_from(at);
    m.view_mut((0, nt), (nt, n)).copy_from(&(-(bt * k)));
    m.view_mut((nt, 0), (n, nt)).copy_from(&(&al * ct));
    let lower = a - b * k - &al * c - &al * (dt - d) * k;
    m.view_mut((nt, nt), (n, n)).copy_from(&lower);
    let eigenvalues: Vec<Complex<f64>> = m.complex_eigenvalues().iter().copied().collect();
    let spectral_radius = eigenvalues.iter().map(|l| l.norm()).fold(0.0, f64::max);
    CoupledLoop {
        matrix: m,
        eigenvalues,
        spectral_radius,
    }
}

/// The continuous coupled loop of eq. 221 on [z, e].
#[derive(Debug, Clone, PartialEq)]
pub struct ContinuousLoop {
    /// A_full of eq. 221.
    pub matrix: DMatrix<f64>,
    /// Its eigenvalues.
    pub eigenvalues: Vec<Complex<f64>>,
    /// Largest real part (≥ 0: not asymptotically stable).
    pub spectral_abscissa: f64,
}

/// Eq. 221 for a true plant and a design model in the same state coordinates (K: 1 × n on
/// the estimate, L: n × p), with ΔA = A_t − A and likewise ΔB, ΔC, ΔD:
///
/// ```text
/// [ A + ΔA − BK − ΔBK                 BK + ΔBK             ]
/// [ ΔA − ΔBK − LΔC + LΔDK             A − LC − LΔDK + ΔBK ]
/// ```
pub fn continuous_loop(
    truth: &LinearModel,
    design: &LinearModel,
    k: &DMatrix<f64>,
    l: &DMatrix<f64>,
) -> Result<ContinuousLoop, ControlError> {
    let n = design.states();
    let p = design.outputs.c.nrows();
    if truth.states() != n || truth.outputs.c.nrows() != p {
        return Err(ControlError::Invalid {
            field: "truth".into(),
            reason: format!(
                "eq. 221 needs the truth in the design's coordinates: {} states and {} outputs against {n} and {p}",
                truth.states(),
                truth.outputs.c.nrows()
            ),
        });
    }
    if k.shape() != (1, n) || l.shape() != (n, p) {
        return Err(ControlError::Invalid {
            field: "gains".into(),
            reason: format!(
                "K is {:?} and L is {:?}, expected (1, {n}) and ({n}, {p})",
                k.shape(),
                l.shape()
            ),
        });
    }
    let (a, b, c, d) = (&design.a, &design.b, &design.outputs.c, &design.outputs.d);
    let da = &truth.a - a;
    let db = &truth.b - b;
    let dc = &truth.outputs.c - c;
    let dd = &truth.outputs.d - d;
    let btk = &truth.b * k;
    let ldk = l * &dd * k;
    let dbk = &db * k;
    let mut m = DMatrix::zeros(2 * n, 2 * n);
    m.view_mut((0, 0), (n, n)).copy_from(&(&truth.a - &btk));
    m.view_mut((0, n), (n, n)).copy_from(&btk);
    m.view_mut((n, 0), (n, n))
        .copy_from(&(&da - &dbk - l * &dc + &ldk));
    m.view_mut((n, n), (n, n))
        .copy_from(&(a - l * c - &ldk + &dbk));
    let eigenvalues: Vec<Complex<f64>> = m.complex_eigenvalues().iter().copied().collect();
    let spectral_abscissa = eigenvalues
        .iter()
        .map(|l| l.re)
        .fold(f64::NEG_INFINITY, f64::max);
    Ok(ContinuousLoop {
        matrix: m,
        eigenvalues,
        spectral_abscissa,
    })
}

/// A design to evaluate: its model and gains (K: 1 × n, L: n × p, current form).
#[derive(Debug, Clone, PartialEq)]
pub struct Design {
    /// The model the gains were designed on.
    pub model: DiscreteModel,
    /// State-feedback gain.
    pub k: DMatrix<f64>,
    /// Observer gain.
    pub l: DMatrix<f64>,
}

/// Spectral radius of the coupled loop for every (designed, true) payload pair:
/// `result[i][j]` for `designed[i]` and `truth[j]`. `design(payload)` designs on the model
/// with that payload, `plant(payload)` builds the true plant; a failure gives `f64::NAN`.
pub fn stability_map<E>(
    designed: &[f64],
    truth: &[f64],
    design: impl Fn(f64) -> Result<Design, E>,
    plant: impl Fn(f64) -> Result<DiscreteModel, E>,
) -> Vec<Vec<f64>> {
    let plants: Vec<Option<DiscreteModel>> = truth.iter().map(|&m| plant(m).ok()).collect();
    designed
        .iter()
        .map(|&md| match design(md) {
            Ok(d) => plants
                .iter()
                .map(|t| {
                    t.as_ref().map_or(f64::NAN, |t| {
                        coupled_loop(t, &d.model, &d.k, &d.l).spectral_radius
                    })
                })
                .collect(),
            Err(_) => vec![f64::NAN; truth.len()],
        })
        .collect()
}

#[cfg(test)]
mod thesis_example {
    //! Thesis §5.1.3, eq. 223–229, from the matrices of `model::state_space`'s fixture.
    use super::*;
    use crate::control::placement::{place_observer, place_state_feedback};
    use crate::model::StateSpaceRobot;
    use crate::model::state_space::tests::thesis_mass_spring;

    fn c(re: f64, im: f64) -> Complex<f64> {
        Complex::new(re, im)
    }

    fn gains(model: &LinearModel, observer_on: &LinearModel) -> (DMatrix<f64>, DMatrix<f64>) {
        let k = place_state_feedback(&model.a, &model.b, &[c(-1.0, 1.0), c(-1.0, -1.0)])
            .unwrap()
            .gain;
        let l = place_observer(
            &observer_on.a,
            &observer_on.outputs.c,
            &[c(-5.0, 1.0), c(-5.0, -1.0)],
        )
        .unwrap()
        .gain;
        (k, l)
    }

    fn assert_matrix(got: &DMatrix<f64>, printed: &[f64], tol: f64) {
        let want = DMatrix::from_row_slice(4, 4, printed);
        assert!((got - &want).amax() < tol, "A_full\n{got}\nprinted\n{want}");
    }

    fn assert_poles(got: &[Complex<f64>], printed: &[Complex<f64>], tol: f64) {
        for p in printed {
            let near = got
                .iter()
                .map(|g| (g - p).norm())
                .fold(f64::INFINITY, f64::min);
            assert!(near < tol, "{p} is {near} from the nearest of {got:?}");
        }
    }

    #[test]
    fn nominal_loop_is_eq_225_with_the_poles_of_eq_226() {
        let r = StateSpaceRobot::new(thesis_mass_spring()).unwrap();
        let nominal = r.at(1.0).unwrap();
        let (k, l) = gains(&nominal, &nominal);
        assert!(
            (&k - DMatrix::from_row_slice(1, 2, &[1.0, 2.0])).amax() < 1e-9,
            "{k}"
        );
        assert!(
            (&l - DMatrix::from_row_slice(2, 1, &[-7.5, 17.5])).amax() < 1e-9,
            "{l}"
        );
        let cl = continuous_loop(&nominal, &nominal, &k, &l).unwrap();
        #[rustfmt::skip]
        assert_matrix(&cl.matrix, &[
            0.0, 1.0, 0.0, 0.0,
            -2.0, -2.0, 1.0, 2.0,
            0.0, 0.0, 7.5, 8.5,
            0.0, 0.0, -18.5, -17.5,
        ], 1e-9);
        assert_poles(
            &cl.eigenvalues,
            &[c(-1.0, 1.0), c(-1.0, -1.0), c(-5.0, 1.0), c(-5.0, -1.0)],
            1e-7,
        );
        assert!((cl.spectral_abscissa + 1.0).abs() < 1e-7);
    }

    #[test]
    fn a_twenty_percent_mass_error_gives_eq_228_and_the_poles_of_eq_229() {
        // §5.1.3: "the system poles can be tuned to the desired locations": K is placed on
        // the true plant (m = 0.8), L on the model (m = 1).
        let r = StateSpaceRobot::new(thesis_mass_spring()).unwrap();
        let (nominal, truth) = (r.at(1.0).unwrap(), r.at(0.8).unwrap());
        let (k, l) = gains(&truth, &nominal);
        let cl = continuous_loop(&truth, &nominal, &k, &l).unwrap();
        // Printed to two or three decimals, which are exact here.
        #[rustfmt::skip]
        assert_matrix(&cl.matrix, &[
            0.0, 1.0, 0.0, 0.0,
            -2.0, -2.0, 0.75, 2.0,
            3.0, 3.0, 6.375, 5.5,
            -7.4, -7.4, -15.725, -10.1,
        ], 1e-9);
        // Printed to four decimals.
        assert_poles(
            &cl.eigenvalues,
            &[
                c(-1.9259, 5.6309),
                c(-1.9259, -5.6309),
                c(-0.9366, 0.7687),
                c(-0.9366, -0.7687),
            ],
            1e-4,
        );
    }

    #[test]
    fn eq_221_has_the_eigenvalues_of_the_loop_on_plant_and_estimate() {
        // [z, e] and [z, ẑ] are similar: ẑ' = L·C_t·z + (A − BK − LC − L(D_t − D)K)·ẑ.
        let r = StateSpaceRobot::new(thesis_mass_spring()).unwrap();
        let (nominal, truth) = (r.at(1.0).unwrap(), r.at(0.85).unwrap());
        let (k, l) = gains(&nominal, &nominal);
        let cl = continuous_loop(&truth, &nominal, &k, &l).unwrap();
        let n = 2;
        let mut m = DMatrix::zeros(2 * n, 2 * n);
        m.view_mut((0, 0), (n, n)).copy_from(&truth.a);
        m.view_mut((0, n), (n, n)).copy_from(&(-(&truth.b * &k)));
        m.view_mut((n, 0), (n, n))
            .copy_from(&(&l * &truth.outputs.c));
        let dd = &truth.outputs.d - &nominal.outputs.d;
        m.view_mut((n, n), (n, n))
            .copy_from(&(&nominal.a - &nominal.b * &k - &l * &nominal.outputs.c - &l * dd * &k));
        let direct: Vec<Complex<f64>> = m.complex_eigenvalues().iter().copied().collect();
        assert_poles(&cl.eigenvalues, &direct, 1e-9);
        assert_poles(&direct, &cl.eigenvalues, 1e-9);
    }

    #[test]
    fn a_truth_in_other_coordinates_is_refused() {
        let r = StateSpaceRobot::new(thesis_mass_spring()).unwrap();
        let nominal = r.at(1.0).unwrap();
        let mut other = nominal.clone();
        other.a = DMatrix::zeros(3, 3);
        let (k, l) = gains(&nominal, &nominal);
        let e = continuous_loop(&other, &nominal, &k, &l).unwrap_err();
        assert!(e.to_string().contains("coordinates"), "{e}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::{Lqr, OutputPenalty};
    use crate::estimate::{KalmanDesign, NoiseModel};
    use crate::model::presets::flashman_table10;
    use crate::model::{Measurement, ModalModel, ModelError, Robot};

    fn model(payload: f64) -> Result<DiscreteModel, ModelError> {
        let mut s = flashman_table10();
        s.tip.mass_kg = payload;
        let r = Robot::new(s)?;
        let m = ModalModel::new(&r)?;
        DiscreteModel::new(&m, 1000.0, m.outputs(r.sensors()))
    }

    fn design(d: &DiscreteModel, modal: &ModalModel) -> (DMatrix<f64>, DMatrix<f64>) {
        let l = KalmanDesign {
            noise: NoiseModel {
                input_std: 1e-4,
                state_variance: 1e-12,
            },
        }
        .gains(d)
        .unwrap()
        .current;
        let lqr = Lqr::output_weighted(
            d,
            &[
                OutputPenalty {
                    row: modal.output_row(Measurement::Acceleration, 0.42),
                    weight: 1.0,
                },
                OutputPenalty {
                    row: modal.output_row(Measurement::Position, 0.0),
                    weight: 1e4,
                },
            ],
            1e2,
        )
        .unwrap();
        (lqr.gain, l)
    }

    fn modal(payload: f64) -> ModalModel {
        let mut s = flashman_table10();
        s.tip.mass_kg = payload;
        ModalModel::new(&Robot::new(s).unwrap()).unwrap()
    }

    #[test]
    fn without_model_error_the_loop_separates_into_controller_and_observer_poles() {
        let d = model(0.281).unwrap();
        let (k, l) = design(&d, &modal(0.281));
        let cl = coupled_loop(&d, &d, &k, &l);
        let mut got: Vec<Complex<f64>> = cl.eigenvalues.clone();
        let mut want: Vec<Complex<f64>> = (&d.ad - &d.bd * &k)
            .complex_eigenvalues()
            .iter()
            .copied()
            .collect();
        want.extend(
            (&d.ad - &d.ad * &l * &d.outputs.c)
                .complex_eigenvalues()
                .iter()
                .copied(),
        );
        let key = |z: &Complex<f64>| {
            (z.re * 1e9).round() as i64 * 1_000_000_007 + (z.im * 1e9).round() as i64
        };
        got.sort_by_key(key);
        want.sort_by_key(key);
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).norm() < 1e-6, "{g} vs {w}");
        }
    }

    #[test]
    fn a_twenty_percent_payload_error_moves_the_coupled_poles() {
        // §5.1.3: the separation principle fails under parameter error.
        let design_model = model(0.281).unwrap();
        let (k, l) = design(&design_model, &modal(0.281));
        let truth = model(0.281 * 1.2).unwrap();
        let coupled = coupled_loop(&truth, &design_model, &k, &l);
        let mut designed: Vec<Complex<f64>> = (&design_model.ad - &design_model.bd * &k)
            .complex_eigenvalues()
            .iter()
            .copied()
            .collect();
        designed.extend(
            (&design_model.ad - &design_model.ad * &l * &design_model.outputs.c)
                .complex_eigenvalues()
                .iter()
                .copied(),
        );
        let moved = coupled
            .eigenvalues
            .iter()
            .map(|e| {
                designed
                    .iter()
                    .map(|d| (e - d).norm())
                    .fold(f64::INFINITY, f64::min)
            })
            .fold(0.0, f64::max);
        assert!(moved > 1e-4, "largest distance to a designed pole {moved}");
    }

    #[test]
    fn stability_map_has_the_grid_shape_and_is_stable_on_its_diagonal() {
        let payloads = [0.2, 0.281, 0.4];
        let map = stability_map(
            &payloads,
            &payloads,
            |p| {
                let d = model(p)?;
                let (k, l) = design(&d, &modal(p));
                Ok::<_, ModelError>(Design { model: d, k, l })
            },
            model,
        );
        assert_eq!(map.len(), 3);
        for (i, row) in map.iter().enumerate() {
            assert_eq!(row.len(), 3);
            assert!(row[i] < 1.0, "design {} on itself: {}", payloads[i], row[i]);
        }
    }
}
