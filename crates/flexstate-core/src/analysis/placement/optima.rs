//! Table 5: each state's best single probe position by both rules, and §4.4's one sensor
//! per mode.

use super::*;

/// Per-state optima of a single probe on the nominal model (Table 5), by both rules.
#[derive(Debug, Clone, PartialEq)]
pub struct PerStateOptima {
    /// Position of the maximum of each state's singular value, physical rule, m.
    pub physical_m: Vec<f64>,
    /// The same, thesis rule, m.
    pub thesis_m: Vec<f64>,
}

/// Per-state optima on a `points` grid (physical rule refined by Brent; the thesis rule is
/// discontinuous and reported at grid resolution).
pub fn per_state_optima(setup: &ObservationSetup, points: usize) -> Result<PerStateOptima> {
    let l = setup.model().link_length_m();
    let stations = setup.model().stations().map(|s| s.locations_m().to_vec());
    let on_stations = stations.is_some();
    let ys = stations.unwrap_or_else(|| grid(l, points.max(3)));
    let s = crate::analysis::sweep::sweep(setup, &ys, None)?;
    let argmax = |v: &[f64]| {
        v.iter()
            .enumerate()
            .fold(
                (0, f64::NEG_INFINITY),
                |a, (i, &x)| if x > a.1 { (i, x) } else { a },
            )
            .0
    };
    let physical_m = s
        .per_state_physical
        .iter()
        .enumerate()
        .map(|(state, v)| {
            let i = argmax(v);
            if on_stations {
                return ys[i];
            }
            let (lo, hi) = (ys[i.saturating_sub(1)], ys[(i + 1).min(ys.len() - 1)]);
            let f = |y: f64| {
                setup
                    .gramian(&[y])
                    .map(|g| state_singular_values(&g.w, StateRule::Physical)[state])
                    .unwrap_or(0.0)
            };
            let (y, neg) = brent_minimize(|y| -f(y), lo, hi, 1e-10);
            if -neg >= v[i] { y } else { ys[i] }
        })
        .collect();
    let thesis_m = s.per_state_thesis.iter().map(|v| ys[argmax(v)]).collect();
    Ok(PerStateOptima {
        physical_m,
        thesis_m,
    })
}

/// §4.4: one probe per mode, each at the maximum of its modal (position) state's singular
/// value by the physical rule — positions in mode order.
pub fn per_mode_placement(optima: &PerStateOptima, modes: usize) -> Vec<f64> {
    optima.physical_m.iter().take(modes).copied().collect()
}
