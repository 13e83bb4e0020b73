//! Counters and latency histograms, written in Prometheus' text format for `GET /metrics`.
//! Hand-written: a few counters do not warrant a metrics framework's build.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Mutex;
use std::time::Duration;

/// Latency bucket bounds, seconds.
const BUCKETS: [f64; 12] = [
    0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0,
];
/// Batch size bucket bounds.
const BATCH_BUCKETS: [f64; 7] = [1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0];

#[derive(Default, Clone)]
struct Histogram {
    counts: Vec<u64>,
    sum: f64,
    count: u64,
}

impl Histogram {
    fn observe(&mut self, bounds: &[f64], v: f64) {
        if self.counts.is_empty() {
            self.counts = vec![0; bounds.len()];
        }
        for (c, b) in self.counts.iter_mut().zip(bounds) {
            if v <= *b {
                *c += 1;
            }
        }
        self.sum += v;
        self.count += 1;
    }

    fn write(&self, out: &mut String, name: &str, labels: &str, bounds: &[f64]) {
        let sep = if labels.is_empty() { "" } else { "," };
        for (i, b) in bounds.iter().enumerate() {
            let c = self.counts.get(i).copied().unwrap_or(0);
            let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"{b}\"}} {c}");
        }
        let _ = writeln!(
            out,
            "{name}_bucket{{{labels}{sep}le=\"+Inf\"}} {}",
            self.count
        );
        let braces = if labels.is_empty() {
            String::new()
        } else {
            format!("{{{labels}}}")
        };
        let _ = writeln!(out, "{name}_sum{braces} {}", self.sum);
        let _ = writeln!(out, "{name}_count{braces} {}", self.count);
    }
}

#[derive(Default)]
struct Inner {
    /// (route, status) -> requests.
    requests: BTreeMap<(String, u16), u64>,
    latency: BTreeMap<String, Histogram>,
    batches: Histogram,
}

/// The service's metrics.
#[derive(Default)]
pub struct Metrics {
    inner: Mutex<Inner>,
}

impl Metrics {
    fn with<T>(&self, f: impl FnOnce(&mut Inner) -> T) -> T {
        let mut g = match self.inner.lock() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        };
        f(&mut g)
    }

    /// A request to `route` answered with `status` after `took`.
    pub fn request(&self, route: &str, status: u16, took: Duration) {
        self.with(|m| {
            *m.requests.entry((route.to_string(), status)).or_default() += 1;
            m.latency
                .entry(route.to_string())
                .or_default()
                .observe(&BUCKETS, took.as_secs_f64());
        });
    }

    /// A batch of `n` queries answered.
    pub fn batch(&self, n: usize) {
        self.with(|m| m.batches.observe(&BATCH_BUCKETS, n as f64));
    }

    /// Requests answered with `status` so far, over every route.
    pub fn count(&self, status: u16) -> u64 {
        self.with(|m| {
            m.requests
                .iter()
                .filter(|((_, s), _)| *s == status)
                .map(|(_, n)| n)
                .sum()
        })
    }

    /// Prometheus text, with the queue depth and rooms held now.
    pub fn render(&self, queue_depth: usize, rooms: usize) -> String {
        self.with(|m| {
            let mut out = String::new();
            out.push_str("# HELP airloc_requests_total Requests answered, by route and status.\n");
            out.push_str("# TYPE airloc_requests_total counter\n");
            for ((route, status), n) in &m.requests {
                let _ = writeln!(
                    out,
                    "airloc_requests_total{{route=\"{route}\",status=\"{status}\"}} {n}"
                );
            }
            out.push_str(
                "# HELP airloc_errors_total Requests answered with a 4xx or 5xx status.\n",
            );
            out.push_str("# TYPE airloc_errors_total counter\n");
            let errors: u64 = m
                .requests
                .iter()
                .filter(|((_, s), _)| *s >= 400)
                .map(|(_, n)| n)
                .sum();
            let _ = writeln!(out, "airloc_errors_total {errors}");
            out.push_str(
                "# HELP airloc_request_seconds Time from a request's arrival to its answer.\n",
            );
            out.push_str("# TYPE airloc_request_seconds histogram\n");
            for (route, h) in &m.latency {
                h.write(
                    &mut out,
                    "airloc_request_seconds",
                    &format!("route=\"{route}\""),
                    &BUCKETS,
                );
            }
            out.push_str("# HELP airloc_batch_queries Queries relocalized together.\n");
            out.push_str("# TYPE airloc_batch_queries histogram\n");
            m.batches
                .write(&mut out, "airloc_batch_queries", "", &BATCH_BUCKETS);
            out.push_str("# HELP airloc_queue_depth Queries waiting or being answered.\n");
            out.push_str("# TYPE airloc_queue_depth gauge\n");
            let _ = writeln!(out, "airloc_queue_depth {queue_depth}");
            out.push_str("# HELP airloc_rooms Rooms held.\n");
            out.push_str("# TYPE airloc_rooms gauge\n");
            let _ = writeln!(out, "airloc_rooms {rooms}");
            out
        })
    }
}
