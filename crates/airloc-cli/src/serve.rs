//! `airloc serve` (the relocalization service) and `airloc bench serve` (its load table). Both
//! need a build with `--features serve`; without it they say how to get one.

use std::net::SocketAddr;
use std::path::PathBuf;

#[cfg(not(feature = "serve"))]
use anyhow::Result;
use clap::Args;

use crate::reloc::Weights;

#[derive(Args)]
pub(crate) struct ServeArgs {
    /// A room database (`airloc db build`); repeat for several files. New buildings go to the
    /// first.
    #[arg(long, required = true)]
    pub(crate) db: Vec<PathBuf>,
    #[command(flatten)]
    pub(crate) weights: Weights,
    /// SuperPoint weights: photos and masks are then accepted as multipart uploads.
    #[arg(long)]
    pub(crate) superpoint: Option<PathBuf>,
    #[command(flatten)]
    pub(crate) superpoint_settings: crate::extract::SuperPointArgs,
    /// Address to listen on (port 0: any free port, printed).
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub(crate) listen: SocketAddr,
    /// A file holding the bearer token that writes need (without it, writes are refused).
    #[arg(long)]
    pub(crate) token_file: Option<PathBuf>,
    /// Reads (locate, buildings, metrics) need the token too.
    #[arg(long, requires = "token_file")]
    pub(crate) protect_reads: bool,
    /// Largest request body, MiB.
    #[arg(long, default_value_t = 16)]
    pub(crate) max_body_mib: usize,
    /// Milliseconds a client has to send its whole request; past it: 408.
    #[arg(long, default_value_t = 10_000)]
    pub(crate) read_timeout_ms: u64,
    /// Milliseconds the service has to answer a request once read; past it: 503 with
    /// Retry-After.
    #[arg(long, default_value_t = 10_000)]
    pub(crate) answer_timeout_ms: u64,
    /// Queries waiting at most; past it the service answers 503.
    #[arg(long, default_value_t = 256)]
    pub(crate) queue: usize,
    /// Queries relocalized together at most.
    #[arg(long, default_value_t = 32)]
    pub(crate) max_batch: usize,
    /// How long a batch waits for more queries after its first, milliseconds (0: it takes
    /// what is queued and goes; under load, queries queue while a batch is answered).
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true, value_parser = crate::values::number::<f64>(crate::values::NON_NEGATIVE))]
    pub(crate) batch_wait_ms: f64,
    /// Threads answering batches (default: the cores on CPU devices, one on wgpu).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub(crate) workers: Option<u64>,
    /// Rooms answered when a query does not say.
    #[arg(long, default_value_t = 5, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub(crate) top: usize,
    #[command(flatten)]
    pub(crate) judging: crate::reloc::Judging,
}

/// `airloc request`: the JSON body of `POST /v1/locate` from the release's files.
#[derive(Args)]
pub(crate) struct RequestArgs {
    /// The query's keypoints file (`points/<id>.pkl`); twice for a pair.
    #[arg(long, required = true)]
    pub(crate) points: Vec<PathBuf>,
    /// Its instance mask (`raw_data/<id>_instance-seg.png`), one per --points, in their order.
    #[arg(long, required = true)]
    pub(crate) mask: Vec<PathBuf>,
    /// Only rooms of this building (default: every room the service holds).
    #[arg(long, value_name = "NAME")]
    pub(crate) building: Option<String>,
    /// How rooms are scored: airloc (the service's default), appearance, or a baseline the
    /// database was built for.
    #[arg(long)]
    pub(crate) method: Option<String>,
    /// Rooms to answer (the service's default: its --top).
    #[arg(long, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub(crate) top: Option<usize>,
    /// T_diff (`airloc` only; the paper's Table V; default: the service's).
    #[arg(long, allow_hyphen_values = true, value_parser = crate::values::number::<f32>(crate::values::NON_NEGATIVE))]
    pub(crate) t_diff: Option<f32>,
    /// w (`airloc` only; Table VI; default: the service's).
    #[arg(long, allow_hyphen_values = true, value_parser = crate::values::number::<f32>(crate::values::NON_NEGATIVE))]
    pub(crate) w: Option<f32>,
    /// Ask for each query object's best match in the answered room (`matches`).
    #[arg(long)]
    pub(crate) explain: bool,
    /// Descriptors as the release's nested lists of floats, not base64 (`descs_b64`): larger
    /// and slower to parse, readable by any JSON tool.
    #[arg(long)]
    pub(crate) lists: bool,
    /// Where to write the body (written whole or not at all); `-` or absent: stdout.
    #[arg(long, value_name = "FILE", value_parser = crate::values::output(&["json"], true))]
    pub(crate) out: Option<PathBuf>,
}

#[derive(Args)]
pub(crate) struct BenchServeArgs {
    /// Database sizes, rooms (10 objects of 60 keypoints each, release widths).
    #[arg(long, value_delimiter = ',', default_value = "20,100,1000")]
    pub(crate) rooms: Vec<usize>,
    /// Seconds per measurement.
    #[arg(long, default_value_t = 3.0, allow_hyphen_values = true, value_parser = crate::values::number::<f64>(crate::values::NON_NEGATIVE))]
    pub(crate) seconds: f64,
    /// Concurrent clients at saturation and at 80 % of it.
    #[arg(long, default_value_t = 16)]
    pub(crate) clients: usize,
    /// Requests per measurement at most.
    #[arg(long, default_value_t = 20_000)]
    pub(crate) max_requests: usize,
    /// How long a batch waits for more queries, milliseconds (passed to `airloc serve`).
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true, value_parser = crate::values::number::<f64>(crate::values::NON_NEGATIVE))]
    pub(crate) batch_wait_ms: f64,
    /// Batch workers (passed to `airloc serve`; default: its default).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub(crate) workers: Option<u64>,
    #[command(flatten)]
    pub(crate) json: crate::json::JsonArg,
}

#[cfg(not(feature = "serve"))]
pub(crate) fn missing() -> anyhow::Error {
    anyhow::anyhow!(
        "this build has no service; rebuild with `--features serve` \
         (e.g. `cargo build --release -p airloc-cli --features serve`)"
    )
}

#[cfg(not(feature = "serve"))]
pub(crate) fn run(_: ServeArgs, _: &airloc_model::Device) -> Result<()> {
    Err(missing())
}

#[cfg(not(feature = "serve"))]
pub(crate) fn request(_: RequestArgs) -> Result<()> {
    Err(missing())
}

#[cfg(not(feature = "serve"))]
pub(crate) fn bench(_: BenchServeArgs, _: &str, _: &airloc_model::Device) -> Result<()> {
    Err(missing())
}

#[cfg(feature = "serve")]
pub(crate) use with_service::{Cleanup, spawn};
#[cfg(feature = "serve")]
pub(crate) use with_service::{bench, request, run};

#[cfg(feature = "serve")]
mod with_service {
    use std::io::{BufRead, BufReader};
    use std::process::{Command, Stdio};
    use std::sync::Arc;
    use std::time::Duration;

    use airloc_infer::workload;
    use airloc_model::workload::Lcg;
    use airloc_model::{Checkpoint, Device};
    use airloc_serve::api::{ImageJson, LocateRequest};
    use airloc_serve::load::{LoadResult, drive};
    use airloc_serve::{BatchOptions, ServeOptions, Service};
    use anyhow::{Context, Result, bail};

    use super::{BenchServeArgs, RequestArgs, ServeArgs};

    pub(crate) fn request(a: RequestArgs) -> Result<()> {
        crate::reloc::check_pairs("--points", a.points.len(), a.mask.len())?;
        let mut images = Vec::new();
        for (points, mask) in a.points.iter().zip(&a.mask) {
            let image = airloc_data::reloc::read_image(points, mask, points.display().to_string())?;
            images.push(if a.lists {
                ImageJson::of(&image)
            } else {
                ImageJson::compact(&image)
            });
        }
        let body = LocateRequest {
            images,
            building: a.building,
            method: a.method,
            top: a.top,
            t_diff: a.t_diff,
            w: a.w,
            explain: a.explain,
        };
        let text = serde_json::to_string(&body)?;
        match &a.out {
            Some(path) if path.as_os_str() != "-" => {
                airloc_data::atomic::write_atomic(path, text.as_bytes())?
            }
            _ => println!("{text}"),
        }
        Ok(())
    }

    pub(crate) fn run(a: ServeArgs, device: &Device) -> Result<()> {
        let enc = a.weights.load(device)?;
        let extractor = a
            .superpoint
            .as_ref()
            .map(|w| a.superpoint_settings.extractor(w, device))
            .transpose()?;
        let token = match &a.token_file {
            Some(p) => {
                let t = std::fs::read_to_string(p)
                    .with_context(|| format!("reading the token file {}", p.display()))?;
                let t = t.trim().to_string();
                if t.len() < 16 {
                    bail!(
                        "{}: the token has {} characters; use 16 or more",
                        p.display(),
                        t.len()
                    );
                }
                Some(t)
            }
            None => None,
        };
        if !(a.batch_wait_ms.is_finite() && a.batch_wait_ms >= 0.0) {
            bail!(
                "--batch-wait-ms must be 0 or more, found {}",
                a.batch_wait_ms
            );
        }
        let writes = token.is_some();
        let options = ServeOptions {
            token,
            protect_reads: a.protect_reads,
            max_body_bytes: a.max_body_mib << 20,
            read_timeout: Duration::from_millis(a.read_timeout_ms),
            answer_timeout: Duration::from_millis(a.answer_timeout_ms),
            batch: BatchOptions {
                queue: a.queue,
                max_batch: a.max_batch,
                wait: Duration::from_secs_f64(a.batch_wait_ms / 1e3),
                workers: a
                    .workers
                    .map(|w| w as usize)
                    .unwrap_or_else(|| airloc_infer::threads::for_device(device)),
            },
            top: a.top,
            calibration: None,
        };
        // A calibration given replaces the files'; a precision alone re-thresholds theirs.
        let mut options = options;
        if a.judging.calibration.is_some() {
            options.calibration = a.judging.resolve(None)?;
        }
        let service = Service::new(a.db.clone(), enc, extractor, options)?;
        if a.judging.calibration.is_none() && a.judging.precision.is_some() {
            let held = service.store.current().db.calibration.clone();
            if let Some(c) = a.judging.resolve(held)? {
                service.store.judge_by(c)?;
            }
        }
        let snap = service.store.current();
        let (buildings, rooms) = (snap.db.scenes.len(), snap.db.room_count());
        airloc_serve::run(service, a.listen, |addr| {
            println!(
                "airloc serve: listening on http://{addr} ({buildings} buildings, {rooms} rooms; writes {})",
                if writes { "need the token" } else { "disabled (no --token-file)" }
            );
            use std::io::Write;
            let _ = std::io::stdout().flush();
        })
        .context("serving")?;
        Ok(())
    }

    /// `airloc serve` in a child process on a free port, and its address; dropped, it is
    /// killed (SIGKILL) and waited for.
    pub(crate) struct Child {
        pub(crate) process: std::process::Child,
        pub(crate) addr: std::net::SocketAddr,
    }

    impl Drop for Child {
        fn drop(&mut self) {
            let _ = self.process.kill();
            let _ = self.process.wait();
        }
    }

    pub(crate) fn spawn(args: &[String]) -> Result<Child> {
        let exe = std::env::current_exe().context("finding this binary")?;
        let mut process = Command::new(exe)
            .arg("serve")
            // Its access log would interleave with the bench's own lines.
            .arg("--quiet")
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .context("starting `airloc serve`")?;
        let out = process.stdout.take().context("the service's stdout")?;
        let mut line = String::new();
        BufReader::new(out).read_line(&mut line)?;
        let addr = line
            .split("http://")
            .nth(1)
            .and_then(|s| s.split_whitespace().next())
            .and_then(|s| s.parse().ok());
        match addr {
            Some(addr) => Ok(Child { process, addr }),
            None => {
                let _ = process.kill();
                bail!("`airloc serve` did not say where it listens: {line:?}")
            }
        }
    }

    /// The service on `backend` (`device`, which also builds the workload's databases).
    pub(crate) fn bench(a: BenchServeArgs, backend: &str, device: &Device) -> Result<()> {
        let dir = std::env::temp_dir().join(format!("airloc-bench-serve-{}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        let _cleanup = Cleanup(dir.clone());
        let enc = workload::encoders(device.clone())?;
        let (nv, geo) = (dir.join("netvlad.bpk"), dir.join("geometry.bpk"));
        enc.netvlad().save(&nv)?;
        if let Some(g) = enc.geometry() {
            g.save(&geo)?;
        }
        let z = 10;
        let query = workload::image(&mut Lcg(7), z, "query".into());
        let mut rows: Vec<(usize, &str, &str, LoadResult)> = Vec::new();
        let mut memory: Vec<(usize, Option<f64>)> = Vec::new();
        let seconds = Duration::from_secs_f64(a.seconds.max(0.1));
        for &rooms in &a.rooms {
            let db = workload::database(&enc, rooms, z)?;
            let path = dir.join(format!("rooms{rooms}.safetensors"));
            db.save(&path)?;
            drop(db);
            let mut args: Vec<String> = Vec::new();
            if let Some(w) = a.workers {
                args.extend(["--workers".into(), w.to_string()]);
            }
            args.extend([
                "--device".into(),
                backend.into(),
                "--db".into(),
                path.display().to_string(),
                "--netvlad".into(),
                nv.display().to_string(),
                "--geometry".into(),
                geo.display().to_string(),
                "--listen".into(),
                "127.0.0.1:0".into(),
                "--batch-wait-ms".into(),
                a.batch_wait_ms.to_string(),
            ]);
            let child = spawn(&args)?;
            let pid = Some(child.process.id());
            for (mode, t_diff) in [("gap clear", -1.0f32), ("geometry needed", 1e30)] {
                let body = Arc::new(serde_json::to_vec(&LocateRequest {
                    images: vec![ImageJson::compact(&query)],
                    building: None,
                    method: None,
                    top: Some(5),
                    t_diff: Some(t_diff),
                    w: None,
                    explain: false,
                })?);
                // Warm up: every thread and buffer the service uses once.
                drive(
                    child.addr,
                    body.clone(),
                    4,
                    None,
                    Duration::from_millis(300),
                    200,
                    None,
                )?;
                // One client back to back, then all of them, then all at 80 % of that rate.
                let run = |label: &str, clients: usize, rate: Option<f64>| {
                    let r = drive(
                        child.addr,
                        body.clone(),
                        clients,
                        rate,
                        seconds,
                        a.max_requests,
                        pid,
                    )?;
                    tracing::info!(
                        "{rooms} rooms, {mode}, {label}: {:.0} q/s, p99 {:.2} ms",
                        r.qps,
                        r.p99_ms
                    );
                    anyhow::Ok(r)
                };
                let one = run("1 client", 1, None)?;
                let sat = run("saturation", a.clients, None)?;
                let at80 = run("80 %", a.clients, Some(0.8 * sat.qps))?;
                rows.push((rooms, mode, "1 client", one));
                rows.push((rooms, mode, "saturation", sat));
                rows.push((rooms, mode, "80 % of saturation", at80));
            }
            let peak = airloc_serve::load::peak_rss_mib(child.process.id());
            if let Some(mib) = peak {
                tracing::info!("{rooms} rooms: the service's peak memory {mib:.0} MiB");
            }
            memory.push((rooms, peak));
        }
        let json = &a.json;
        crate::json::say!(json, "{}\n", crate::machine::heading(backend));
        crate::json::say!(
            json,
            "| rooms | query | load | clients | queries/s | p50 | p99 | CPU (cores) | mean batch | errors |"
        );
        crate::json::say!(json, "|---|---|---|---|---|---|---|---|---|---|");
        let or_dash = |v: Option<f64>, digits: usize| {
            v.map(|c| format!("{c:.digits$}"))
                .unwrap_or_else(|| "-".into())
        };
        for (rooms, mode, load, r) in &rows {
            crate::json::say!(
                json,
                "| {rooms} | {mode} | {load} | {} | {:.0} | {:.2} ms | {:.2} ms | {} | {} | {} |",
                r.clients,
                r.qps,
                r.p50_ms,
                r.p99_ms,
                or_dash(r.cpu_cores, 2),
                or_dash(r.mean_batch, 1),
                r.errors
            );
        }
        for (rooms, peak) in &memory {
            if let Some(mib) = peak {
                crate::json::say!(
                    json,
                    "the service's peak memory at {rooms} rooms: {mib:.0} MiB"
                );
            }
        }
        json.write(&serde_json::json!({
            "peak_memory_mib": memory.iter().map(|(r, m)| serde_json::json!({"rooms": r, "mib": m})).collect::<Vec<_>>(),
            "device": airloc_model::device_name(device),
            "batch_wait_ms": a.batch_wait_ms,
            "workers": a.workers,
            "cores": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
            "rows": rows.iter().map(|(rooms, mode, load, r)| serde_json::json!({
                "rooms": rooms, "query": mode, "load": load, "result": r
            })).collect::<Vec<_>>(),
        }))?;
        Ok(())
    }

    pub(crate) struct Cleanup(pub(crate) std::path::PathBuf);
    impl Drop for Cleanup {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}
