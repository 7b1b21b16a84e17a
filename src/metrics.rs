//! Prometheus metrics of the service (`GET /metrics`): active runs, samples, rejected
//! samples by reason, bank step latency, store commit latency, coalesced estimates.
//! One registry per server instance (tests run several servers in one process).

use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

/// The service's metrics.
pub struct Metrics {
    registry: Registry,
    /// Open run streams.
    pub active_runs: Gauge,
    /// Samples accepted and stepped.
    pub samples: Counter,
    /// Samples or frames refused, by reason.
    pub rejected: Family<[(&'static str, &'static str); 1], Counter>,
    /// Resent samples ignored as duplicates.
    pub duplicates: Counter,
    /// Readings the banks could not use (non-finite or saturated), one per sensor and sample.
    pub unusable_readings: Counter,
    /// One bank step (sample in, estimate out), s.
    pub step_seconds: Histogram,
    /// From the stream receiving a frame to its session taking it, s.
    pub handoff_seconds: Histogram,
    /// One group commit of the store writer, s.
    pub commit_seconds: Histogram,
    /// Chunks per group commit.
    pub commit_chunks: Histogram,
    /// Estimates not sent because the client read too slowly (coalesced away).
    pub estimates_coalesced: Counter,
    /// Store commits that failed (each retry counts).
    pub commit_failures: Counter,
    /// Connections closed at once because their listener was at its limit.
    pub connections_refused: Counter,
}

impl std::fmt::Debug for Metrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Metrics")
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    /// A fresh registry with every metric registered.
    pub fn new() -> Self {
        let mut m = Self {
            active_runs: Gauge::default(),
            samples: Counter::default(),
            rejected: Family::default(),
            duplicates: Counter::default(),
            unusable_readings: Counter::default(),
            // 1 µs … 0.5 s.
            step_seconds: Histogram::new(exponential_buckets(1e-6, 2.0, 20)),
            handoff_seconds: Histogram::new(exponential_buckets(1e-6, 2.0, 20)),
            // 100 µs … 3 s.
            commit_seconds: Histogram::new(exponential_buckets(1e-4, 2.0, 15)),
            commit_chunks: Histogram::new(exponential_buckets(1.0, 2.0, 12)),
            estimates_coalesced: Counter::default(),
            commit_failures: Counter::default(),
            connections_refused: Counter::default(),
            registry: Registry::with_prefix("flexstate"),
        };
        let registry = &mut m.registry;
        registry.register("active_runs", "Open run streams", m.active_runs.clone());
        registry.register("samples", "Samples accepted and stepped", m.samples.clone());
        registry.register(
            "rejected",
            "Samples or frames refused, by reason",
            m.rejected.clone(),
        );
        registry.register(
            "duplicate_samples",
            "Resent samples ignored as duplicates",
            m.duplicates.clone(),
        );
        registry.register(
            "unusable_readings",
            "Readings stepped without: not finite, or at or past the sensor's range",
            m.unusable_readings.clone(),
        );
        registry.register(
            "step_seconds",
            "Bank step latency per sample",
            m.step_seconds.clone(),
        );
        registry.register(
            "handoff_seconds",
            "From the stream receiving a frame to its session taking it",
            m.handoff_seconds.clone(),
        );
        registry.register(
            "commit_seconds",
            "Store group-commit latency",
            m.commit_seconds.clone(),
        );
        registry.register(
            "commit_chunks",
            "Chunks per group commit",
            m.commit_chunks.clone(),
        );
        registry.register(
            "estimates_coalesced",
            "Estimates dropped because the client read too slowly",
            m.estimates_coalesced.clone(),
        );
        registry.register(
            "commit_failures",
            "Store commits that failed (each retry counts)",
            m.commit_failures.clone(),
        );
        registry.register(
            "connections_refused",
            "Connections closed at once because their listener was at its limit",
            m.connections_refused.clone(),
        );
        m
    }

    /// Counts a refusal.
    pub fn reject(&self, reason: &'static str) {
        self.rejected.get_or_create(&[("reason", reason)]).inc();
    }

    /// The Prometheus text exposition.
    pub fn render(&self) -> String {
        let mut s = String::new();
        // Writing into a String cannot fail.
        let _ = encode(&mut s, &self.registry);
        s
    }
}
