//! Building a bank: every candidate of the grid ([`super::candidate`]), in chunks (in
//! parallel on a caller's pool, stored in candidate order so the bank is the same bit for
//! bit), packed into one engine, with the fault monitor over the candidates and the
//! scheduled loop's slow-variation bound δ between neighbouring candidates (Appendix A,
//! eq. 307).
//!
//! Not here: any design of one candidate, or stepping.

use std::sync::Arc;

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

use super::candidate::{Built, Recipe};
use super::engines::Observers;
use super::scheduling;
use super::spec::BankSpec;
use super::{Bank, BankError, Candidate};
use crate::estimate::fault::FaultMonitor;
use crate::model::ModelSource;

/// Candidates built per chunk (bounds the memory held between building and packing).
const BUILD_CHUNK: usize = 1024;

/// The candidates as packed, with what the bank keeps beside the observers.
struct Packed {
    observers: Observers,
    candidates: Vec<Candidate>,
    grid: Vec<Vec<f64>>,
    grid_index: Vec<Vec<usize>>,
    /// Each candidate's closed loop A − BK (scheduling only).
    closed_loops: Vec<DMatrix<f64>>,
    /// Each candidate's closed-loop spectral radius (scheduling only).
    radii: Vec<f64>,
    monitor_candidates: Vec<crate::estimate::fault::SubsetObservers>,
}

impl Packed {
    /// Adds the next candidate in order.
    fn push(&mut self, b: Built, spec: &BankSpec, u0: f64) -> Result<(), BankError> {
        let flat = self.candidates.len();
        self.observers.push(flat, &b, &spec.scoring, u0)?;
        let lqr = b.lqr.map(|l| {
            self.closed_loops.push(l.closed);
            self.radii.push(l.radius);
            (l.gain, l.z_unit)
        });
        let without_sensor = match b.fault {
            Some((subsets, without)) => {
                self.monitor_candidates.push(subsets);
                without
            }
            None => Vec::new(),
        };
        self.candidates.push(Candidate {
            tip_row: b.tip_row,
            tip_velocity_row: b.tip_velocity_row,
            lqr,
            without_sensor,
        });
        self.grid.push(b.values);
        self.grid_index.push(b.index);
        Ok(())
    }
}

impl Bank {
    pub(super) fn build(
        source: &ModelSource,
        spec: BankSpec,
        sample_rate_hz: f64,
        u0: f64,
        pool: Option<Arc<rayon::ThreadPool>>,
    ) -> Result<Self, BankError> {
        spec.check(source.sensors().len())?;
        if matches!(source, ModelSource::Imported(_)) && spec.moving_dwell_s.is_some() {
            return Err(BankError::Unsupported {
                key: "bank.moving",
                reason: "an imported robot has models only between its listed sets, so its bank cannot move",
            });
        }
        if source.sensors().is_empty() {
            return Err(BankError::Unsupported {
                key: "sensors",
                reason: "a bank needs at least one sensor",
            });
        }
        let recipe = Recipe {
            source,
            spec: &spec,
            sample_rate_hz,
            u0,
        };
        let build = |i| recipe.build(i);
        let noise: Vec<f64> = source.sensors().iter().map(|s| s.noise_density).collect();
        Self::from_candidates(Some(source), &noise, &spec, sample_rate_hz, u0, pool, build)
    }

    /// The bank of the candidates `build` makes (flat index, first axis fastest), packed in
    /// order, for outputs of white-noise densities `noise_density`; `source` (a modal
    /// robot's) is kept for a moving bank's rebuild and the fault monitor's sensors.
    pub(super) fn from_candidates(
        source: Option<&ModelSource>,
        noise_density: &[f64],
        spec: &BankSpec,
        sample_rate_hz: f64,
        u0: f64,
        pool: Option<Arc<rayon::ThreadPool>>,
        build: impl Fn(usize) -> Result<Built, BankError> + Sync,
    ) -> Result<Self, BankError> {
        let spec = spec.clone();
        let axis_len: Vec<usize> = spec.axes.iter().map(|a| a.values.len()).collect();
        let total: usize = axis_len.iter().product();
        // The first candidate fixes the dimensions, checked against the caps before the
        // rest is built.
        let first = build(0)?;
        let mut packed = Packed {
            observers: Observers::allocate(spec.engine, &spec.scoring, total, &first.dm, u0)?,
            candidates: Vec::with_capacity(total),
            grid: Vec::with_capacity(total),
            grid_index: Vec::with_capacity(total),
            closed_loops: Vec::new(),
            radii: Vec::new(),
            monitor_candidates: Vec::new(),
        };
        packed.push(first, &spec, u0)?;
        let mut next = 1;
        while next < total {
            let range = next..(next + BUILD_CHUNK).min(total);
            next = range.end;
            let chunk: Vec<Result<Built, BankError>> = match pool.as_deref() {
                Some(p) => p.install(|| range.into_par_iter().map(&build).collect()),
                None => range.map(&build).collect(),
            };
            for built in chunk {
                packed.push(built?, &spec, u0)?;
            }
        }
        let inv_noise_var = noise_density
            .iter()
            .map(|d| 2.0 / (d * d * sample_rate_hz))
            .collect();
        let alpha = 1.0 - (-1.0 / (spec.weight_time_constant_s * sample_rate_hz)).exp();
        let held_parameters = (0..spec.axes.len()).map(|a| packed.grid[0][a]).collect();
        let closed_loop_variation = (!packed.closed_loops.is_empty())
            .then(|| scheduling::neighbour_variation(&packed.closed_loops, &axis_len));
        let n_states = packed.candidates[0].tip_row.len();
        let monitor = match (spec.fault_detection, source) {
            (Some(fd), Some(source)) => Some(FaultMonitor::new(
                packed.monitor_candidates,
                source.sensors(),
                fd,
                sample_rate_hz,
            )?),
            (Some(_), None) => {
                return Err(BankError::Unsupported {
                    key: "bank.fault_detection",
                    reason: "fault detection needs a modal robot's sensors",
                });
            }
            (None, _) => None,
        };
        Ok(Self {
            monitor,
            candidates: packed.candidates,
            observers: packed.observers,
            scores: vec![0.0; total],
            n_states,
            last_u: u0,
            pool,
            arch: pulp::Arch::new(),
            zbuf: DVector::zeros(n_states),
            grid: packed.grid,
            grid_index: packed.grid_index,
            axis_len,
            inv_noise_var,
            alpha,
            spec,
            selected: 0,
            held_parameters,
            samples: 0,
            closed_loop_radii: packed.radii,
            closed_loop_variation,
            pred: DVector::zeros(n_states),
            source: source.cloned(),
            sample_rate_hz,
            edge_samples: 0,
            schedule: None,
        })
    }
}
