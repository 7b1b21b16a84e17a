//! Gain scheduling on the bank (thesis §6.7–6.8, Appendix A): each candidate's
//! output-weighted LQR designed on its own model and checked against |λ| ≤ 1 − 2ε
//! (eq. 306), the slow-variation bound δ between neighbouring candidates' closed loops
//! (eq. 307), and the scheduled command u = r − K_sel·(ẑ_sel − z_ref,sel) (Figures 43/64),
//! blended over the weights when averaging.
//!
//! Not here: the stability proof (Appendix A's conditions are reported, not enforced beyond
//! the margin) or any design that is not per candidate.

use nalgebra::{DMatrix, DVector};

use super::spec::{Scheduling, Selection};
use super::{Bank, BankError};
use crate::control::{Lqr, OutputPenalty};
use crate::model::{DiscreteModel, Measurement, ModalModel, OutputRow};

/// A candidate's scheduled LQR as built.
pub(super) struct BuiltLqr {
    pub closed: DMatrix<f64>,
    pub radius: f64,
    pub gain: DVector<f64>,
    pub z_unit: DVector<f64>,
}

/// The candidate's output-weighted LQR (tip acceleration and drive position penalised,
/// §6.7) and its closed loop A − BK, refused unless |λ| ≤ 1 − 2ε (eq. 306).
pub(super) fn scheduled_lqr(
    sch: &Scheduling,
    modal: &ModalModel,
    dm: &DiscreteModel,
    values: &[f64],
) -> Result<BuiltLqr, BankError> {
    let l = modal.link_length_m();
    let (gain, closed, radius) = lqr_on_rows(
        sch,
        dm,
        modal.output_row(Measurement::Acceleration, l),
        modal.output_row(Measurement::Position, 0.0),
        values,
    )?;
    Ok(BuiltLqr {
        closed,
        radius,
        gain,
        z_unit: modal.equilibrium(1.0),
    })
}

/// The output-weighted LQR of `dm` penalising `tip_acceleration` and `drive_position`
/// (§6.7) with `sch`'s weights: its gain, closed loop Ad − Bd·K and spectral radius, refused
/// unless the radius is within 1 − 2ε (eq. 306).
pub(super) fn lqr_on_rows(
    sch: &Scheduling,
    dm: &DiscreteModel,
    tip_acceleration: OutputRow,
    drive_position: OutputRow,
    values: &[f64],
) -> Result<(DVector<f64>, DMatrix<f64>, f64), BankError> {
    let design = Lqr::output_weighted(
        dm,
        &[
            OutputPenalty {
                row: tip_acceleration,
                weight: sch.tip_acceleration_weight,
            },
            OutputPenalty {
                row: drive_position,
                weight: sch.drive_position_weight,
            },
        ],
        sch.input_weight,
    )
    .map_err(|source| BankError::Lqr {
        values: values.to_vec(),
        source,
    })?;
    let radius = design.closed_loop_radius();
    let bound = 1.0 - 2.0 * sch.margin;
    if radius > bound {
        return Err(BankError::Unstable {
            values: values.to_vec(),
            radius,
            bound,
        });
    }
    Ok((
        design.gain.row(0).transpose(),
        &dm.ad - &dm.bd * &design.gain,
        radius,
    ))
}

/// Appendix A: the scheduled loop is exponentially stable if the closed-loop matrices vary
/// slowly; the largest ‖Ã_i − Ã_j‖ between neighbouring candidates (flat index neighbours
/// along the first axis, and across axes).
pub(super) fn neighbour_variation(closed_loops: &[DMatrix<f64>], axis_len: &[usize]) -> f64 {
    let mut worst: f64 = 0.0;
    for i in 0..closed_loops.len() {
        let mut stride = 1;
        for &len in axis_len {
            let k = (i / stride) % len;
            if k + 1 < len {
                worst = worst.max((&closed_loops[i] - &closed_loops[i + stride]).norm());
            }
            stride *= len;
        }
    }
    worst
}

impl Bank {
    /// Scheduled command for reference r (Figures 43/64): u = r − K_sel·(ẑ_sel − z_ref,sel)
    /// when switching, or the weight-blended sum over candidates when averaging, from each
    /// candidate's prediction ẑ(k|k−1). `None` without scheduling. Allocation-free.
    pub fn command(&mut self, r: f64, weights: &DVector<f64>) -> Option<f64> {
        let mut u = r;
        let blend = matches!(self.spec.selection, Selection::WeightedAverage);
        for (i, c) in self.candidates.iter().enumerate() {
            let w = if blend {
                weights[i]
            } else {
                f64::from(u8::from(i == self.selected))
            };
            if w == 0.0 {
                continue;
            }
            let (k, z_unit) = c.lqr.as_ref()?;
            let mut kdz = 0.0;
            self.observers
                .predict_high(i, self.last_u, &mut self.pred, |j, z| {
                    kdz += k[j] * (z - z_unit[j] * r);
                });
            u -= w * kdz;
        }
        Some(u)
    }
}
