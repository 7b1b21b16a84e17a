//! Reports for people: SVG plots (and, later, CSV exports and dashboard assets).
//!
//! Plots are drawn from the numbers the core returns; nothing here computes physics.

pub mod plot;
