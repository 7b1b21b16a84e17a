//! The searches over probe positions: the seeded genetic algorithm of Figure 32 with
//! Table 4's settings ([`genetic_search`]), the bounded Brent refinement of its best
//! individual (or a coordinate search over an imported robot's stations), and the dense
//! single-probe sweep it is compared with.

use super::*;

/// Outcome of a genetic search.
#[derive(Debug, Clone, PartialEq)]
pub struct GaResult {
    /// Best individual (positions ascending), m.
    pub best_positions_m: Vec<f64>,
    /// Its fitness.
    pub best_fitness: f64,
    /// Generations evaluated.
    pub generations_run: usize,
    /// Best fitness after each generation.
    pub best_per_generation: Vec<f64>,
    /// True if the stall rule ended the search before the generation limit.
    pub stopped_by_stall: bool,
}

/// The genetic algorithm of §4.5 (see the module docs).
pub fn genetic_search(problem: &PlacementProblem, settings: &GaSettings) -> Result<GaResult> {
    genetic_search_cancellable(problem, settings, &AtomicBool::new(false))
}

/// [`genetic_search`], looking at `cancel` before every generation.
pub fn genetic_search_cancellable(
    problem: &PlacementProblem,
    settings: &GaSettings,
    cancel: &AtomicBool,
) -> Result<GaResult> {
    settings.validate()?;
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
    let l = problem.length_m();
    let k = problem.sensors();
    let np = settings.population;
    let canonical = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v
    };
    let mut pop: Vec<Vec<f64>> = (0..np)
        .map(|_| canonical((0..k).map(|_| rng.random::<f64>() * l).collect()))
        .collect();
    // Rank weights: N, N−1, …, 1 (Appendix C's linear weighting).
    let weights: Vec<f64> = (0..np).map(|r| (np - r) as f64).collect();
    let total: f64 = weights.iter().sum();
    let pick = |rng: &mut ChaCha8Rng| {
        let mut u = rng.random::<f64>() * total;
        for (i, w) in weights.iter().enumerate() {
            if u < *w {
                return i;
            }
            u -= w;
        }
        np - 1
    };
    let mut best_per_generation = Vec::with_capacity(settings.generations);
    let mut best: (Vec<f64>, f64) = (pop[0].clone(), f64::NEG_INFINITY);
    let mut stall = 0;
    let mut stopped_by_stall = false;
    for _ in 0..settings.generations {
        if cancel.load(Ordering::Relaxed) {
            return Err(AnalysisError::Cancelled);
        }
        let mut scored: Vec<(f64, Vec<f64>)> = pop
            .drain(..)
            .map(|ind| (problem.fitness(&ind), ind))
            .collect();
        scored.sort_by(|a, b| b.0.total_cmp(&a.0));
        let (top_fit, top) = (scored[0].0, scored[0].1.clone());
        let improved = if best.1 == f64::NEG_INFINITY {
            top_fit > f64::NEG_INFINITY
        } else {
            top_fit > best.1 + 1e-12 * best.1.abs()
        };
        if improved {
            best = (top, top_fit);
            stall = 0;
        } else {
            stall += 1;
        }
        best_per_generation.push(best.1);
        if settings.stall_generations.is_some_and(|s| stall >= s) {
            stopped_by_stall = true;
            break;
        }
        let sorted: Vec<Vec<f64>> = scored.into_iter().map(|(_, ind)| ind).collect();
        pop.extend(sorted.iter().take(settings.elites).cloned());
        while pop.len() < np {
            let (p1, p2) = (pick(&mut rng), pick(&mut rng));
            if p1 == p2 {
                continue; // no asexual reproduction
            }
            let dominant = &sorted[p1.min(p2)];
            let recessive = &sorted[p1.max(p2)];
            let child = if rng.random_bool(settings.crossover_probability) {
                // Blend, with most of each gene from the dominant parent.
                dominant
                    .iter()
                    .zip(recessive)
                    .map(|(d, r)| d + rng.random::<f64>() * 0.5 * (r - d))
                    .collect()
            } else if rng.random_bool(settings.mutation_probability) {
                // Change one gene (at least) by a log-uniform step from L down to 1e-6·L.
                let gene = rng.random_range(0..k);
                dominant
                    .iter()
                    .enumerate()
                    .map(|(g, &x)| {
                        if g == gene || rng.random_bool(1.0 / (k as f64 + 1.0)) {
                            let step = l * 10f64.powf(-6.0 * rng.random::<f64>());
                            let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                            reflect(x + sign * step, l)
                        } else {
                            x
                        }
                    })
                    .collect()
            } else {
                dominant.clone()
            };
            pop.push(canonical(child));
        }
    }
    Ok(GaResult {
        best_positions_m: best.0,
        best_fitness: best.1,
        generations_run: best_per_generation.len(),
        best_per_generation,
        stopped_by_stall,
    })
}

/// Folds x back into [0, L].
fn reflect(x: f64, l: f64) -> f64 {
    let mut x = x;
    for _ in 0..4 {
        if x < 0.0 {
            x = -x;
        } else if x > l {
            x = 2.0 * l - x;
        } else {
            return x;
        }
    }
    x.clamp(0.0, l)
}

/// Coordinate-wise bounded Brent refinement of `positions_m` within ±`radius_m`
/// (two passes). Never returns something worse than it was given.
pub fn refine(problem: &PlacementProblem, positions_m: &[f64], radius_m: f64) -> (Vec<f64>, f64) {
    let l = problem.length_m();
    let mut x = positions_m.to_vec();
    let mut fx = problem.fitness(&x);
    for _ in 0..2 {
        for g in 0..x.len() {
            let (lo, hi) = ((x[g] - radius_m).max(0.0), (x[g] + radius_m).min(l));
            let mut trial = x.clone();
            let (xg, neg) = brent_minimize(
                |y| {
                    trial[g] = y;
                    -problem.fitness(&trial)
                },
                lo,
                hi,
                1e-10,
            );
            if -neg > fx {
                x[g] = xg;
                fx = -neg;
            }
        }
    }
    x.sort_by(f64::total_cmp);
    (x, fx)
}

/// Coordinate search over `stations`: each probe in turn moves to the station that
/// improves the fitness most, from `positions_m` snapped to the nearest stations, until no
/// move improves it (at most 20 passes).
pub fn refine_on_stations(
    problem: &PlacementProblem,
    positions_m: &[f64],
    stations: &[f64],
) -> (Vec<f64>, f64) {
    let nearest = |y: f64| {
        stations
            .iter()
            .copied()
            .min_by(|a, b| (a - y).abs().total_cmp(&(b - y).abs()))
            .unwrap_or(y)
    };
    let mut x: Vec<f64> = positions_m.iter().map(|&y| nearest(y)).collect();
    let mut fx = problem.fitness(&x);
    for _ in 0..20 {
        let mut moved = false;
        for g in 0..x.len() {
            let mut trial = x.clone();
            for &st in stations {
                trial[g] = st;
                let f = problem.fitness(&trial);
                if f > fx {
                    fx = f;
                    x[g] = st;
                    moved = true;
                }
            }
        }
        if !moved {
            break;
        }
    }
    x.sort_by(f64::total_cmp);
    (x, fx)
}

/// The best of `points` evenly spaced single-probe positions, refined by Brent between its
/// grid neighbours (an imported robot: the best station). `None` for more than one probe
/// (a dense grid is combinatorial there).
pub fn dense_search(problem: &PlacementProblem, points: usize) -> Option<(f64, f64)> {
    if problem.sensors() != 1 {
        return None;
    }
    if let Some(stations) = problem.stations() {
        return stations.iter().map(|&y| (y, problem.fitness(&[y]))).fold(
            None,
            |best: Option<(f64, f64)>, c| match best {
                Some(b) if b.1 >= c.1 => Some(b),
                _ => Some(c),
            },
        );
    }
    let ys = grid(problem.length_m(), points.max(3));
    let (ibest, _) = ys
        .iter()
        .enumerate()
        .map(|(i, &y)| (i, problem.fitness(&[y])))
        .fold((0, f64::NEG_INFINITY), |a, b| if b.1 > a.1 { b } else { a });
    let lo = ys[ibest.saturating_sub(1)];
    let hi = ys[(ibest + 1).min(ys.len() - 1)];
    let (y, neg) = brent_minimize(|y| -problem.fitness(&[y]), lo, hi, 1e-10);
    let grid_best = problem.fitness(&[ys[ibest]]);
    Some(if -neg >= grid_best {
        (y, -neg)
    } else {
        (ys[ibest], grid_best)
    })
}
