//! A load generator: N clients, each on its own connection and thread, sending one query body
//! to `POST /v1/locate`, either back to back (closed loop: saturation) or on a fixed schedule
//! (open loop at a given rate; latency counted from when a query was due, so a stalled
//! service is not hidden). Bounded in requests and in time.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::Serialize;

use crate::client::Client;

/// What a run measured.
#[derive(Debug, Clone, Serialize)]
pub struct LoadResult {
    /// Clients asking at once.
    pub clients: usize,
    /// Queries per second asked (open loop), or `None` (closed loop).
    pub(crate) rate: Option<f64>,
    pub(crate) answered: usize,
    /// Requests answered with an error, or not at all.
    pub errors: usize,
    pub(crate) seconds: f64,
    /// Answers per second.
    pub qps: f64,
    /// The median latency, in milliseconds.
    pub p50_ms: f64,
    /// The 99th percentile latency, in milliseconds.
    pub p99_ms: f64,
    /// Cores of CPU the service used over the run (`/proc/<pid>/stat`), when its pid is known.
    pub cpu_cores: Option<f64>,
    /// Queries per batch the service answered over the run, on average (its `/metrics`).
    pub mean_batch: Option<f64>,
}

/// The service's `airloc_batch_queries` sum and count so far, from its `/metrics`.
pub(crate) fn batch_totals(addr: SocketAddr) -> Option<(f64, f64)> {
    let reply = Client::connect(addr)
        .ok()?
        .request("GET", "/metrics", &[], &[])
        .ok()?;
    let text = String::from_utf8(reply.body).ok()?;
    let value = |name: &str| {
        text.lines().find_map(|l| {
            l.strip_prefix(name)?
                .strip_prefix(' ')?
                .trim()
                .parse::<f64>()
                .ok()
        })
    };
    Some((
        value("airloc_batch_queries_sum")?,
        value("airloc_batch_queries_count")?,
    ))
}

/// CPU seconds (user + system) of process `pid`, from `/proc` (Linux; clock ticks of 1/100 s).
pub(crate) fn cpu_seconds(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The fields after the command name, which is in parentheses and may hold spaces.
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// A field of `/proc/<pid>/status` given in kB, as MiB.
fn status_mib(pid: u32, field: &str) -> Option<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with(field))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Peak resident memory of process `pid` so far, MiB (`VmHWM` in `/proc/<pid>/status`).
pub fn peak_rss_mib(pid: u32) -> Option<f64> {
    status_mib(pid, "VmHWM:")
}

/// Resident memory of process `pid` now, MiB (`VmRSS`).
pub fn rss_mib(pid: u32) -> Option<f64> {
    status_mib(pid, "VmRSS:")
}

/// The `p` quantile of `sorted` (the nearest rank; NaN when empty).
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((p * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1;
    sorted[i]
}

/// Drive `addr` with `clients` clients for `duration` (or until `max_requests` in all),
/// closed loop, or open loop at `rate` queries per second in all. `pid`: the service's, for
/// its CPU use.
pub fn drive(
    addr: SocketAddr,
    body: Arc<Vec<u8>>,
    clients: usize,
    rate: Option<f64>,
    duration: Duration,
    max_requests: usize,
    pid: Option<u32>,
) -> std::io::Result<LoadResult> {
    let clients = clients.max(1);
    let per_client = max_requests.div_ceil(clients).max(1);
    let cpu0 = pid.and_then(cpu_seconds);
    let batches0 = batch_totals(addr);
    let start = Instant::now();
    let deadline = start + duration;
    let threads: Vec<_> = (0..clients)
        .map(|c| {
            let body = body.clone();
            std::thread::spawn(move || -> std::io::Result<(Vec<f64>, usize)> {
                let mut client = Client::connect(addr)?;
                let (mut lat, mut errors) = (Vec::new(), 0);
                // Open loop: this client's queries are due every `gap`, staggered.
                let gap = rate.map(|r| Duration::from_secs_f64(clients as f64 / r.max(1e-9)));
                let offset = gap.map(|g| g.mul_f64(c as f64 / clients as f64));
                for i in 0..per_client {
                    let due = match (gap, offset) {
                        (Some(g), Some(o)) => start + o + g * i as u32,
                        _ => Instant::now(),
                    };
                    if due >= deadline {
                        break;
                    }
                    if let Some(wait) = due.checked_duration_since(Instant::now()) {
                        std::thread::sleep(wait);
                    }
                    let r = client.request(
                        "POST",
                        "/v1/locate",
                        &[("Content-Type", "application/json")],
                        &body,
                    )?;
                    if r.status == 200 {
                        lat.push(due.elapsed().as_secs_f64() * 1e3);
                    } else {
                        errors += 1;
                    }
                }
                Ok((lat, errors))
            })
        })
        .collect();
    let mut lat = Vec::new();
    let mut errors = 0;
    for t in threads {
        let (l, e) = t
            .join()
            .map_err(|_| std::io::Error::other("a load client panicked"))??;
        lat.extend(l);
        errors += e;
    }
    let seconds = start.elapsed().as_secs_f64();
    let cpu = match (cpu0, pid.and_then(cpu_seconds)) {
        (Some(a), Some(b)) => Some((b - a) / seconds),
        _ => None,
    };
    let mean_batch = match (batches0, batch_totals(addr)) {
        (Some((s0, n0)), Some((s1, n1))) if n1 > n0 => Some((s1 - s0) / (n1 - n0)),
        _ => None,
    };
    lat.sort_by(f64::total_cmp);
    Ok(LoadResult {
        clients,
        rate,
        answered: lat.len(),
        errors,
        seconds,
        qps: lat.len() as f64 / seconds,
        p50_ms: percentile(&lat, 0.50),
        p99_ms: percentile(&lat, 0.99),
        cpu_cores: cpu,
        mean_batch,
    })
}
