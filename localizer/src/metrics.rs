//! `GET /metrics` of `localizer serve`: requests by status, failures, the latency of
//! `POST /localize` as a histogram (so that a dashboard can take any quantile over any
//! window, a p95 over the last five minutes for example) and the uptime, encoded by
//! `prometheus-client` in the OpenMetrics text format that Prometheus scrapes.

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::registry::Registry;
use std::sync::atomic::AtomicU64;

/// What `GET /metrics` answers with.
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// The latency buckets' upper bounds, seconds: 0.1 s doubling to 204.8 s. A cached query
/// answers in about 0.1 s, a field photo with the standard profile in about a second,
/// one with the accurate profile in 20-30 s, and a request waiting behind a full queue
/// of those for minutes.
const LATENCY_BUCKETS: (f64, f64, u16) = (0.1, 2.0, 12);

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct StatusLabel {
    status: u16,
}

/// The server's counters; every field is atomic, so requests record without a lock.
pub struct ServeMetrics {
    registry: Registry,
    requests: Family<StatusLabel, Counter>,
    failures: Counter,
    latency: Histogram,
    uptime: Gauge<f64, AtomicU64>,
}

impl ServeMetrics {
    pub fn new() -> Self {
        let (start, factor, count) = LATENCY_BUCKETS;
        let requests = Family::<StatusLabel, Counter>::default();
        let failures = Counter::default();
        let latency = Histogram::new(exponential_buckets(start, factor, count));
        let uptime = Gauge::<f64, AtomicU64>::default();
        let mut registry = Registry::default();
        registry.register("semloc_requests", "Requests to POST /localize, by HTTP status", requests.clone());
        registry.register("semloc_failures", "Requests to POST /localize answered neither 200 nor 202 (queued without waiting)", failures.clone());
        registry.register(
            "semloc_request_duration_seconds",
            "Latency of POST /localize, from the request's arrival to its answer (requests queued without waiting are not counted)",
            latency.clone(),
        );
        registry.register("semloc_uptime_seconds", "Seconds since the server started", uptime.clone());
        Self { registry, requests, failures, latency, uptime }
    }

    /// Records one answered `POST /localize`. A request queued without waiting (202)
    /// took no time to answer: its latency would only pull the quantiles down.
    pub fn record(&self, status: u16, seconds: f64) {
        self.requests.get_or_create(&StatusLabel { status }).inc();
        if status != 200 && status != 202 {
            self.failures.inc();
        }
        if status != 202 {
            self.latency.observe(seconds);
        }
    }

    /// The exposition, with the uptime as of now.
    pub fn encode(&self, uptime_seconds: f64) -> Result<String, std::fmt::Error> {
        self.uptime.set(uptime_seconds);
        let mut out = String::new();
        prometheus_client::encoding::text::encode(&mut out, &self.registry)?;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_latency_lands_in_its_bucket_and_a_queued_request_only_in_the_counts() {
        let metrics = ServeMetrics::new();
        metrics.record(200, 0.15);
        metrics.record(202, 0.0);
        metrics.record(503, 0.05);
        let text = metrics.encode(3.0).unwrap();
        assert!(text.contains("semloc_requests_total{status=\"200\"} 1"), "{text}");
        assert!(text.contains("semloc_requests_total{status=\"202\"} 1"), "{text}");
        assert!(text.contains("semloc_failures_total 1"), "{text}");
        assert!(text.contains("semloc_request_duration_seconds_count 2"), "{text}");
        assert!(text.contains("semloc_request_duration_seconds_bucket{le=\"0.1\"} 1"), "{text}");
        assert!(text.contains("semloc_request_duration_seconds_bucket{le=\"0.2\"} 2"), "{text}");
        assert!(text.contains("semloc_request_duration_seconds_bucket{le=\"204.8\"} 2"), "{text}");
        assert!(text.contains("semloc_uptime_seconds 3.0"), "{text}");
    }
}
