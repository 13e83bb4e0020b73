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
    /// (method, route, code) -> requests.
    requests: BTreeMap<(String, String, u16), u64>,
    /// (route, code) -> latency.
    latency: BTreeMap<(String, u16), Histogram>,
    batches: Histogram,
}

/// The service's metrics.
pub struct Metrics {
    inner: Mutex<Inner>,
    /// When the process started, seconds since the Unix epoch (`process_start_time_seconds`).
    started: f64,
}

impl Default for Metrics {
    fn default() -> Self {
        let started = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs_f64())
            .unwrap_or(0.0);
        Metrics {
            inner: Mutex::default(),
            started,
        }
    }
}

impl Metrics {
    fn with<T>(&self, f: impl FnOnce(&mut Inner) -> T) -> T {
        let mut g = match self.inner.lock() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        };
        f(&mut g)
    }

    /// A `method` request to `route` answered with `status` after `took`.
    pub(crate) fn request(&self, method: &str, route: &str, status: u16, took: Duration) {
        self.with(|m| {
            *m.requests
                .entry((method.to_string(), route.to_string(), status))
                .or_default() += 1;
            m.latency
                .entry((route.to_string(), status))
                .or_default()
                .observe(&BUCKETS, took.as_secs_f64());
        });
    }

    /// A batch of `n` queries answered.
    pub(crate) fn batch(&self, n: usize) {
        self.with(|m| m.batches.observe(&BATCH_BUCKETS, n as f64));
    }

    /// Requests answered with `status` so far, over every route.
    pub fn count(&self, status: u16) -> u64 {
        self.with(|m| {
            m.requests
                .iter()
                .filter(|((_, _, s), _)| *s == status)
                .map(|(_, n)| n)
                .sum()
        })
    }

    /// Prometheus text (its naming conventions: `http_*` for the HTTP layer with a `code`
    /// label, `airloc_*` for the service's own, `process_*` from /proc), with the queue depth
    /// and rooms held now.
    pub(crate) fn render(&self, queue_depth: usize, rooms: usize) -> String {
        self.with(|m| {
            let mut out = String::new();
            let help = |out: &mut String, name: &str, kind: &str, text: &str| {
                let _ = writeln!(out, "# HELP {name} {text}");
                let _ = writeln!(out, "# TYPE {name} {kind}");
            };
            help(&mut out, "http_requests_total", "counter", "Requests answered, by method, route and status code.");
            for ((method, route, code), n) in &m.requests {
                let _ = writeln!(
                    out,
                    "http_requests_total{{method=\"{method}\",route=\"{route}\",code=\"{code}\"}} {n}"
                );
            }
            help(&mut out, "http_request_duration_seconds", "histogram", "Time from a request's arrival to its answer, by route and status code.");
            for ((route, code), h) in &m.latency {
                h.write(
                    &mut out,
                    "http_request_duration_seconds",
                    &format!("route=\"{route}\",code=\"{code}\""),
                    &BUCKETS,
                );
            }
            help(&mut out, "airloc_batch_queries", "histogram", "Queries relocalized together.");
            m.batches
                .write(&mut out, "airloc_batch_queries", "", &BATCH_BUCKETS);
            help(&mut out, "airloc_queue_depth", "gauge", "Queries waiting or being answered.");
            let _ = writeln!(out, "airloc_queue_depth {queue_depth}");
            help(&mut out, "airloc_rooms", "gauge", "Rooms held.");
            let _ = writeln!(out, "airloc_rooms {rooms}");
            help(&mut out, "airloc_build_info", "gauge", "The build: its version (always 1).");
            let _ = writeln!(
                out,
                "airloc_build_info{{version=\"{}\"}} 1",
                env!("CARGO_PKG_VERSION")
            );
            process_metrics(&mut out, self.started);
            out
        })
    }
}

/// The standard `process_*` metrics of this process, where /proc has them (Linux).
fn process_metrics(out: &mut String, started: f64) {
    let pid = std::process::id();
    let mut put = |name: &str, kind: &str, text: &str, v: f64| {
        let _ = writeln!(out, "# HELP {name} {text}");
        let _ = writeln!(out, "# TYPE {name} {kind}");
        let _ = writeln!(out, "{name} {v}");
    };
    if let Some(cpu) = crate::load::cpu_seconds(pid) {
        put(
            "process_cpu_seconds_total",
            "counter",
            "User and system CPU time, seconds.",
            cpu,
        );
    }
    if let Some(rss) = crate::load::rss_mib(pid) {
        put(
            "process_resident_memory_bytes",
            "gauge",
            "Resident memory, bytes.",
            rss * 1024.0 * 1024.0,
        );
    }
    if let Ok(fds) = std::fs::read_dir("/proc/self/fd") {
        put(
            "process_open_fds",
            "gauge",
            "Open file descriptors.",
            fds.count() as f64,
        );
    }
    put(
        "process_start_time_seconds",
        "gauge",
        "Start time of the process, seconds since the Unix epoch.",
        started,
    );
}
