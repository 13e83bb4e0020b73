//! `airloc bench soak`: `airloc serve` under queries from several clients and room writes (add
//! an image, delete the room, add again), SIGKILLed and restarted every few seconds. After
//! every kill the database file must hold each write answered 200, and nothing else: the
//! rooms' tensors are compared to the bit with the same writes made here, in order. The first
//! part of the run has no kills, and watches the service's resident memory and p99 latency.

use clap::Args;

#[derive(Args)]
pub(crate) struct SoakArgs {
    /// Minutes to run.
    #[arg(long, default_value_t = 1.0, allow_hyphen_values = true, value_parser = crate::values::number::<f64>(crate::values::POSITIVE))]
    pub(crate) minutes: f64,
    /// Seconds between kills, on average (each drawn from half to one and a half of it).
    #[arg(long, default_value_t = 3.0, allow_hyphen_values = true, value_parser = crate::values::number::<f64>(crate::values::POSITIVE))]
    pub(crate) kill_every: f64,
    /// The share of the run at its start without kills, in which memory and latency are watched.
    #[arg(long, default_value_t = 0.3, allow_hyphen_values = true, value_parser = crate::values::number::<f64>(crate::values::CHANCE))]
    pub(crate) steady_share: f64,
    /// Clients sending queries back to back.
    #[arg(long, default_value_t = 4)]
    pub(crate) clients: usize,
    /// Rooms in the database besides the one written to (10 objects of 60 keypoints each).
    #[arg(long, default_value_t = 20)]
    pub(crate) rooms: usize,
    #[command(flatten)]
    pub(crate) json: crate::json::JsonArg,
}

#[cfg(not(feature = "serve"))]
pub(crate) fn run(_: SoakArgs, _: &str, _: &airloc_model::Device) -> anyhow::Result<()> {
    Err(crate::serve::missing())
}

#[cfg(feature = "serve")]
pub(crate) use with_service::run;

#[cfg(feature = "serve")]
mod with_service {
    use std::collections::BTreeMap;
    use std::net::SocketAddr;
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    use std::sync::{Arc, Mutex};
    use std::time::{Duration, Instant};

    use airloc_data::reloc::ImageObjects;
    use airloc_infer::database::SceneDatabase;
    use airloc_infer::places::Wants;
    use airloc_infer::{RoomDatabase, workload};
    use airloc_model::workload::Lcg;
    use airloc_model::{Checkpoint, Device};
    use airloc_serve::api::{ImageJson, LocateRequest};
    use airloc_serve::client::Client;
    use airloc_serve::load::{percentile, rss_mib};
    use anyhow::{Context, Result, bail};

    use super::SoakArgs;
    use crate::serve::{Cleanup, spawn};

    const TOKEN: &str = "airloc-soak-token-0123456789";
    /// The written room holds 0 to this many images: adds until full, then a delete.
    const FULL: usize = 3;

    /// The writes answered and the one in flight, if any (its outcome is settled after a kill
    /// by reading the file).
    #[derive(Default)]
    struct Ledger {
        /// Images in the written room after the last write answered 200.
        images: usize,
        /// The room's images if the write in flight took effect.
        in_flight: Option<usize>,
        answered: u64,
        /// Writes in flight at a kill: found in the file, and not.
        landed_unanswered: u64,
        dropped_unanswered: u64,
    }

    struct Shared {
        addr: Mutex<Option<SocketAddr>>,
        stop: AtomicBool,
        /// The writer starts no write while set (a kill is being checked).
        paused: AtomicBool,
        /// The writer is between writes.
        writer_idle: AtomicBool,
        ledger: Mutex<Ledger>,
        /// (seconds since the start, milliseconds) of every query answered 200.
        latencies: Mutex<Vec<(f64, f64)>>,
        statuses: Mutex<BTreeMap<u16, u64>>,
        refused_writes: Mutex<Vec<String>>,
        connection_errors: AtomicU64,
        start: Instant,
    }

    fn current(shared: &Shared) -> Option<SocketAddr> {
        *shared.addr.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn p99(mut v: Vec<f64>) -> Option<f64> {
        v.sort_by(f64::total_cmp);
        (!v.is_empty()).then(|| percentile(&v, 0.99))
    }

    fn query_client(shared: &Shared, bodies: &[Vec<u8>], seed: u64) {
        let mut rng = Lcg(seed);
        let mut client: Option<(SocketAddr, Client)> = None;
        while !shared.stop.load(Ordering::SeqCst) {
            let Some(addr) = current(shared) else {
                std::thread::sleep(Duration::from_millis(5));
                continue;
            };
            if client.as_ref().is_none_or(|(a, _)| *a != addr) {
                match Client::connect(addr) {
                    Ok(c) => client = Some((addr, c)),
                    Err(_) => {
                        shared.connection_errors.fetch_add(1, Ordering::SeqCst);
                        client = None;
                        std::thread::sleep(Duration::from_millis(5));
                        continue;
                    }
                }
            }
            let Some((_, c)) = client.as_mut() else {
                continue;
            };
            let body = &bodies[(rng.next() * bodies.len() as f32) as usize % bodies.len()];
            let t = Instant::now();
            match c.request(
                "POST",
                "/v1/locate",
                &[("Content-Type", "application/json")],
                body,
            ) {
                Ok(r) => {
                    let ms = t.elapsed().as_secs_f64() * 1e3;
                    *shared
                        .statuses
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .entry(r.status)
                        .or_default() += 1;
                    if r.status == 200 {
                        let at = shared.start.elapsed().as_secs_f64();
                        shared
                            .latencies
                            .lock()
                            .unwrap_or_else(|e| e.into_inner())
                            .push((at, ms));
                    }
                }
                Err(_) => {
                    shared.connection_errors.fetch_add(1, Ordering::SeqCst);
                    client = None;
                }
            }
        }
    }

    fn writer(shared: &Shared, written: &[ImageObjects]) {
        let url = "/v1/buildings/b/rooms/soak";
        let mut client: Option<(SocketAddr, Client)> = None;
        while !shared.stop.load(Ordering::SeqCst) {
            let addr = current(shared);
            let unsettled = shared
                .ledger
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .in_flight
                .is_some();
            if shared.paused.load(Ordering::SeqCst) || unsettled || addr.is_none() {
                shared.writer_idle.store(true, Ordering::SeqCst);
                std::thread::sleep(Duration::from_millis(2));
                continue;
            }
            shared.writer_idle.store(false, Ordering::SeqCst);
            if shared.paused.load(Ordering::SeqCst) {
                continue;
            }
            let Some(addr) = addr else { continue };
            if client.as_ref().is_none_or(|(a, _)| *a != addr) {
                client = Client::connect(addr).ok().map(|c| (addr, c));
            }
            let Some((_, c)) = client.as_mut() else {
                std::thread::sleep(Duration::from_millis(5));
                continue;
            };
            let images = {
                let mut l = shared.ledger.lock().unwrap_or_else(|e| e.into_inner());
                let next = if l.images < FULL { l.images + 1 } else { 0 };
                l.in_flight = Some(next);
                l.images
            };
            let reply = if images < FULL {
                let body = serde_json::json!(ImageJson::of(&written[images]));
                c.json("POST", &format!("{url}/images"), Some(TOKEN), &body)
            } else {
                c.json("DELETE", url, Some(TOKEN), &serde_json::Value::Null)
            };
            let mut l = shared.ledger.lock().unwrap_or_else(|e| e.into_inner());
            match reply {
                Ok(r) if r.status == 200 => {
                    l.images = l.in_flight.take().unwrap_or(l.images);
                    l.answered += 1;
                }
                Ok(r) => {
                    // A refused write changed nothing; it is a failure of the soak.
                    l.in_flight = None;
                    shared
                        .refused_writes
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .push(format!(
                            "{}: {}",
                            r.status,
                            String::from_utf8_lossy(&r.body)
                        ));
                }
                // Cut by a kill: left in flight, settled from the file.
                Err(_) => client = None,
            }
        }
        shared.writer_idle.store(true, Ordering::SeqCst);
    }

    /// What a soak runs against: the service's files, the database's states after each write
    /// of the written room, the query bodies and the service's arguments.
    struct Setup {
        _cleanup: Cleanup,
        path: std::path::PathBuf,
        /// The database with the written room at 0, 1, ... [`FULL`] images.
        states: Vec<RoomDatabase>,
        written: Vec<ImageObjects>,
        bodies: Vec<Vec<u8>>,
        args: Vec<String>,
        rng: Lcg,
    }

    /// What the kills found, and the memory and restarts seen along the way.
    #[derive(Default)]
    struct Lives {
        /// (seconds since the start, MiB) while nothing is killed.
        rss: Vec<(f64, f64)>,
        failures: Vec<String>,
        kills: u64,
        restart_ms: Vec<f64>,
        life_end_rss: Vec<f64>,
    }

    pub(crate) fn run(a: SoakArgs, backend: &str, device: &Device) -> Result<()> {
        if !(a.kill_every.is_finite() && a.kill_every >= 0.2) {
            bail!(
                "--kill-every must be 0.2 seconds or more, found {}",
                a.kill_every
            );
        }
        if a.clients == 0 || a.rooms == 0 {
            bail!("--clients and --rooms must be 1 or more");
        }
        let mut setup = prepare(&a, backend, device)?;
        let shared = Arc::new(Shared {
            addr: Mutex::new(None),
            stop: AtomicBool::new(false),
            paused: AtomicBool::new(false),
            writer_idle: AtomicBool::new(true),
            ledger: Mutex::new(Ledger::default()),
            latencies: Mutex::new(Vec::new()),
            statuses: Mutex::new(BTreeMap::new()),
            refused_writes: Mutex::new(Vec::new()),
            connection_errors: AtomicU64::new(0),
            start: Instant::now(),
        });
        let lives = drive(&a, &mut setup, &shared)?;
        report(&a, backend, device, &shared, lives)
    }

    /// The service's files in a temporary folder (removed at the end), a building of `rooms`
    /// rooms that keeps its images, so that rooms can be written, and what each write makes of
    /// it.
    fn prepare(a: &SoakArgs, backend: &str, device: &Device) -> Result<Setup> {
        let dir = std::env::temp_dir().join(format!("airloc-soak-{}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        let cleanup = Cleanup(dir.clone());
        let enc = workload::encoders(device.clone())?;
        let (nv, geo, token) = (
            dir.join("netvlad.bpk"),
            dir.join("geometry.bpk"),
            dir.join("token"),
        );
        enc.netvlad().save(&nv)?;
        enc.geometry()
            .context("the workload has a geometry module")?
            .save(&geo)?;
        std::fs::write(&token, TOKEN)?;
        let wants = Wants {
            geometry: true,
            ..Wants::default()
        };
        let z = 10;
        let mut rng = Lcg(2026);
        let mut scene = SceneDatabase::of_room(
            &enc,
            wants,
            "bench",
            "b",
            "bench_b_room0",
            vec![workload::image(&mut rng, z, "room0/0".into())],
        )?;
        for r in 1..a.rooms {
            let img = workload::image(&mut rng, z, format!("room{r}/0"));
            scene = scene.with_image(&enc, wants, &format!("bench_b_room{r}"), img)?;
        }
        let start_db = RoomDatabase {
            k: 1,
            fingerprints: enc.fingerprints().clone(),
            wants,
            scenes: vec![scene],
            calibration: None,
        };
        let path = dir.join("db.safetensors");
        start_db.save(&path)?;
        // The file the service must leave with the written room at each of its sizes.
        let written: Vec<ImageObjects> = (0..FULL)
            .map(|i| workload::image(&mut rng, z, format!("soak/{i}")))
            .collect();
        let mut states = vec![start_db];
        for img in &written {
            let mut next = states[states.len() - 1].clone();
            next.scenes[0] = next.scenes[0].with_image(&enc, wants, "bench_b_soak", img.clone())?;
            states.push(next);
        }
        let bodies = query_bodies(&mut rng, z)?;
        let file = |p: &std::path::Path| p.display().to_string();
        let args: Vec<String> = [
            "--device",
            backend,
            "--db",
            &file(&path),
            "--netvlad",
            &file(&nv),
            "--geometry",
            &file(&geo),
            "--listen",
            "127.0.0.1:0",
            "--token-file",
            &file(&token),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        Ok(Setup {
            _cleanup: cleanup,
            path,
            states,
            written,
            bodies,
            args,
            rng,
        })
    }

    /// Eight `POST /v1/locate` bodies of one query image of `z` objects each.
    fn query_bodies(rng: &mut Lcg, z: usize) -> Result<Vec<Vec<u8>>> {
        let body = |i: usize, rng: &mut Lcg| {
            serde_json::to_vec(&LocateRequest {
                images: vec![ImageJson::compact(&workload::image(
                    rng,
                    z,
                    format!("query{i}"),
                ))],
                building: None,
                method: None,
                top: Some(5),
                t_diff: None,
                w: None,
                explain: false,
            })
        };
        Ok((0..8)
            .map(|i| body(i, rng))
            .collect::<std::result::Result<_, _>>()?)
    }

    /// The service under the clients and the writer for `a.minutes`: memory watched in the
    /// steady part, then a SIGKILL and a restart every `a.kill_every` seconds or so, each kill
    /// checked against the file.
    fn drive(a: &SoakArgs, setup: &mut Setup, shared: &Arc<Shared>) -> Result<Lives> {
        let total = Duration::from_secs_f64(a.minutes * 60.0);
        let steady = total.mul_f64(a.steady_share);
        let bar = crate::log::bar(total.as_secs());
        bar.set_style(
            indicatif::ProgressStyle::with_template("soak {bar:30} {pos}/{len} s  {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        let first = spawn(&setup.args)?;
        *shared.addr.lock().unwrap_or_else(|e| e.into_inner()) = Some(first.addr);
        let mut child = Some(first);
        let threads = start_clients(a, setup, shared);
        let mut lives = Lives::default();
        let mut next_kill =
            steady + Duration::from_secs_f64(a.kill_every * (0.5 + setup.rng.next() as f64));
        while shared.start.elapsed() < total {
            std::thread::sleep(Duration::from_millis(100));
            let now = shared.start.elapsed();
            bar.set_position(now.as_secs());
            let pid = child.as_ref().map(|c| c.process.id());
            if now < steady
                && lives
                    .rss
                    .last()
                    .is_none_or(|(t, _)| now.as_secs_f64() - t >= 0.5)
                && let Some(m) = pid.and_then(rss_mib)
            {
                lives.rss.push((now.as_secs_f64(), m));
            }
            if now < next_kill {
                continue;
            }
            // A kill: no new write begins; SIGKILL; the write it cut settles from the file.
            shared.paused.store(true, Ordering::SeqCst);
            if let Some(m) = pid.and_then(rss_mib) {
                lives.life_end_rss.push(m);
            }
            *shared.addr.lock().unwrap_or_else(|e| e.into_inner()) = None;
            drop(child.take());
            lives.kills += 1;
            if let Some(failure) = settle_kill(setup, shared, lives.kills)? {
                lives.failures.push(failure);
                break;
            }
            let restarted = Instant::now();
            let next = spawn(&setup.args)?;
            lives
                .restart_ms
                .push(restarted.elapsed().as_secs_f64() * 1e3);
            *shared.addr.lock().unwrap_or_else(|e| e.into_inner()) = Some(next.addr);
            child = Some(next);
            shared.paused.store(false, Ordering::SeqCst);
            next_kill = shared.start.elapsed()
                + Duration::from_secs_f64(a.kill_every * (0.5 + setup.rng.next() as f64));
            let l = shared.ledger.lock().unwrap_or_else(|e| e.into_inner());
            bar.set_message(format!(
                "{} kills, {} writes answered, nothing lost",
                lives.kills, l.answered
            ));
        }
        shared.stop.store(true, Ordering::SeqCst);
        if let Some(m) = child.as_ref().and_then(|c| rss_mib(c.process.id())) {
            lives.life_end_rss.push(m);
        }
        drop(child.take());
        for t in threads {
            if t.join().is_err() {
                lives.failures.push("a client thread panicked".into());
            }
        }
        bar.finish_and_clear();
        check_last_file(setup, shared, &mut lives.failures)?;
        Ok(lives)
    }

    /// `a.clients` query clients and the writer, each on a thread of its own, given the
    /// setup's query bodies and written images.
    fn start_clients(
        a: &SoakArgs,
        setup: &mut Setup,
        shared: &Arc<Shared>,
    ) -> Vec<std::thread::JoinHandle<()>> {
        let bodies = Arc::new(std::mem::take(&mut setup.bodies));
        let written = Arc::new(std::mem::take(&mut setup.written));
        let mut threads = Vec::new();
        for c in 0..a.clients {
            let (shared, bodies) = (shared.clone(), bodies.clone());
            threads.push(std::thread::spawn(move || {
                query_client(&shared, &bodies, 17 + c as u64)
            }));
        }
        let shared = shared.clone();
        threads.push(std::thread::spawn(move || writer(&shared, &written)));
        threads
    }

    /// After kill `kill`, once the writer is idle: the file must be the writes answered, or
    /// those and the one in flight (which the ledger then settles); otherwise, the failure.
    fn settle_kill(setup: &Setup, shared: &Shared, kill: u64) -> Result<Option<String>> {
        let waited = Instant::now();
        while !shared.writer_idle.load(Ordering::SeqCst) {
            if waited.elapsed() > Duration::from_secs(60) {
                bail!("the writer did not return within 60 s of a kill");
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        let file = RoomDatabase::load(&setup.path, &Device::flex())
            .with_context(|| format!("kill {kill}: the file no longer loads"))?;
        let states = &setup.states;
        let mut l = shared.ledger.lock().unwrap_or_else(|e| e.into_inner());
        let candidates: Vec<usize> = std::iter::once(l.images).chain(l.in_flight).collect();
        let Some(&n) = candidates
            .iter()
            .find(|&&n| states[n].difference(&file).is_none())
        else {
            let d = states[l.images].difference(&file).unwrap_or_default();
            return Ok(Some(format!(
                "kill {kill}: the file is neither the {} image(s) answered nor the write in flight: {d}",
                l.images
            )));
        };
        if l.in_flight.is_some() {
            if n == l.images {
                l.dropped_unanswered += 1;
            } else {
                l.landed_unanswered += 1;
            }
        }
        l.images = n;
        l.in_flight = None;
        Ok(None)
    }

    /// The file after the last life: what was answered, or that plus the write in flight; and
    /// every write the service refused.
    fn check_last_file(setup: &Setup, shared: &Shared, failures: &mut Vec<String>) -> Result<()> {
        let file =
            RoomDatabase::load(&setup.path, &Device::flex()).context("the file after the run")?;
        let l = shared.ledger.lock().unwrap_or_else(|e| e.into_inner());
        if failures.is_empty()
            && std::iter::once(l.images)
                .chain(l.in_flight)
                .all(|n| setup.states[n].difference(&file).is_some())
        {
            failures.push(format!(
                "the file after the run does not hold the {} image(s) answered",
                l.images
            ));
        }
        failures.extend(
            shared
                .refused_writes
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .iter()
                .map(|w| format!("a write was refused: {w}")),
        );
        Ok(())
    }

    /// The p99 latency over the steady part's first and last fifths (after a 2 s warm-up), and
    /// with kills (after the steady part's `steady_s` seconds).
    fn latency_p99s(latencies: &[(f64, f64)], steady_s: f64) -> [Option<f64>; 3] {
        let warm = 2.0f64.min(steady_s / 2.0);
        let fifth = (steady_s - warm) / 5.0;
        let window = |from: f64, to: f64| {
            p99(latencies
                .iter()
                .filter(|(t, _)| *t >= from && *t < to)
                .map(|(_, ms)| *ms)
                .collect())
        };
        let kills = window(steady_s, f64::INFINITY);
        match fifth > 0.0 {
            true => [
                window(warm, warm + fifth),
                window(steady_s - fifth, steady_s),
                kills,
            ],
            false => [None, None, kills],
        }
    }

    /// The soak's figures, printed and in its JSON; an error if anything was lost.
    fn report(
        a: &SoakArgs,
        backend: &str,
        device: &Device,
        shared: &Shared,
        lives: Lives,
    ) -> Result<()> {
        let Lives {
            rss,
            failures,
            kills,
            mut restart_ms,
            life_end_rss,
        } = lives;
        let total = Duration::from_secs_f64(a.minutes * 60.0);
        let steady = total.mul_f64(a.steady_share);
        let l = shared.ledger.lock().unwrap_or_else(|e| e.into_inner());
        let latencies = shared
            .latencies
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone();
        let statuses = shared
            .statuses
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone();
        let ok = statuses.get(&200).copied().unwrap_or(0);
        let steady_s = steady.as_secs_f64();
        let [p99_first, p99_last, p99_kills] = latency_p99s(&latencies, steady_s);
        // Memory after a third of the steady part (allocators and thread pools settle in the
        // first tens of seconds), against its end.
        let rss_warm = steady_s / 3.0;
        let after_warm: Vec<f64> = rss
            .iter()
            .filter(|(t, _)| *t >= rss_warm)
            .map(|r| r.1)
            .collect();
        let (rss_start, rss_end) = (after_warm.first().copied(), after_warm.last().copied());
        let others: u64 = statuses
            .iter()
            .filter(|(s, _)| **s != 200)
            .map(|(_, n)| n)
            .sum();
        let fmt = |v: Option<f64>, unit: &str| {
            v.map(|x| format!("{x:.1} {unit}"))
                .unwrap_or_else(|| "-".into())
        };
        let elapsed = shared.start.elapsed().as_secs_f64();
        restart_ms.sort_by(f64::total_cmp);
        let restart_median = restart_ms.get(restart_ms.len() / 2).copied();
        let json = &a.json;
        crate::json::say!(
            json,
            "soak of {:.1} min on {backend}, {} cores, {} rooms + the written one, {} query clients:",
            elapsed / 60.0,
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1),
            a.rooms,
            a.clients
        );
        crate::json::say!(
            json,
            "  queries answered 200: {ok} ({:.0}/s); other statuses: {}; connections cut or refused at kills: {}",
            ok as f64 / elapsed,
            if others == 0 {
                "none".to_string()
            } else {
                format!(
                    "{:?}",
                    statuses
                        .iter()
                        .filter(|(s, _)| **s != 200)
                        .collect::<Vec<_>>()
                )
            },
            shared.connection_errors.load(Ordering::SeqCst)
        );
        crate::json::say!(
            json,
            "  writes answered 200: {}; kills: {kills} (restart {} ms median); writes in flight at a kill: {} in the file, {} not",
            l.answered,
            restart_median.map_or("-".into(), |m| format!("{m:.0}")),
            l.landed_unanswered,
            l.dropped_unanswered
        );
        crate::json::say!(
            json,
            "  lost or unexpected: {}",
            if failures.is_empty() {
                "nothing (every file after a kill was the writes answered, or those and the one in flight)".to_string()
            } else {
                failures.join("; ")
            }
        );
        crate::json::say!(
            json,
            "  service memory (RSS) without kills: {} at {rss_warm:.0} s, {} at {steady_s:.0} s; at the end of each later life: {}",
            fmt(rss_start, "MiB"),
            fmt(rss_end, "MiB"),
            if life_end_rss.len() > 1 {
                let v = &life_end_rss[1..];
                format!(
                    "{:.1} to {:.1} MiB",
                    v.iter().copied().fold(f64::INFINITY, f64::min),
                    v.iter().copied().fold(0.0, f64::max)
                )
            } else {
                "-".into()
            }
        );
        crate::json::say!(
            json,
            "  p99 latency without kills: {} in its first fifth, {} in its last; {} with kills",
            fmt(p99_first, "ms"),
            fmt(p99_last, "ms"),
            fmt(p99_kills, "ms")
        );
        json.write(&serde_json::json!({
            "minutes": elapsed / 60.0,
            "device": airloc_model::device_name(device),
            "rooms": a.rooms,
            "clients": a.clients,
            "queries_ok": ok,
            "other_statuses": statuses.iter().filter(|(s, _)| **s != 200).map(|(s, n)| (s.to_string(), *n)).collect::<BTreeMap<_, _>>(),
            "connection_errors": shared.connection_errors.load(Ordering::SeqCst),
            "writes_ok": l.answered,
            "kills": kills,
            "in_flight_landed": l.landed_unanswered,
            "in_flight_dropped": l.dropped_unanswered,
            "failures": failures,
            "rss_mib_steady": rss,
            "rss_mib_life_end": life_end_rss,
            "p99_ms_steady_first": p99_first,
            "p99_ms_steady_last": p99_last,
            "p99_ms_with_kills": p99_kills,
        }))?;
        if !failures.is_empty() {
            bail!(
                "the soak found {} failure(s): {}",
                failures.len(),
                failures.join("; ")
            );
        }
        if kills == 0 {
            bail!(
                "the run ended before its first kill: give it more --minutes or a smaller --steady-share"
            );
        }
        Ok(())
    }
}
