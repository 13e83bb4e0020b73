//! The service killed (SIGKILL) while it updates rooms: after a restart the database file is
//! the one before the update in flight or the one after it, never anything else.
//!
//! The service runs in a child process: this test binary again, running only `serve_child`
//! (ignored unless asked for, and a no-op without the variables the parent sets).

mod common;

use std::path::Path;
use std::process::{Child, Command};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use airloc_infer::RoomDatabase;
use airloc_model::Device;
use common::*;
use serde_json::json;

const DB: &str = "AIRLOC_SERVE_CHILD_DB";
const ADDR: &str = "AIRLOC_SERVE_CHILD_ADDR";

/// The child: serve the database named by the parent until killed.
#[test]
#[ignore = "run by a_kill_mid_update_leaves_the_old_or_the_new_database in a child process"]
fn serve_child() {
    let (Ok(db), Ok(addr_file)) = (std::env::var(DB), std::env::var(ADDR)) else {
        return;
    };
    let service = airloc_serve::Service::new(vec![db.into()], encoders(), None, options())
        .expect("the service starts");
    airloc_serve::run(service, "127.0.0.1:0".parse().unwrap(), |addr| {
        airloc_data::atomic::write_atomic(Path::new(&addr_file), addr.to_string().as_bytes())
            .expect("the address is written");
    })
    .expect("serves");
}

/// The child and where it listens; the caller kills it and waits for it.
#[allow(clippy::zombie_processes)]
fn spawn(db: &Path, addr_file: &Path) -> (Child, std::net::SocketAddr) {
    let _ = std::fs::remove_file(addr_file);
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args(["serve_child", "--exact", "--ignored", "--nocapture"])
        .env(DB, db)
        .env(ADDR, addr_file)
        .spawn()
        .expect("the child starts");
    let start = Instant::now();
    loop {
        if let Ok(a) = std::fs::read_to_string(addr_file)
            && let Ok(addr) = a.trim().parse()
        {
            return (child, addr);
        }
        if start.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("the child never listened");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn has_temporary(dir: &Path) -> bool {
    std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .any(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
}

/// Images of room `grow` in the file (0 when it has none yet).
fn grown(db: &Path) -> usize {
    let db = RoomDatabase::load(db, &Device::flex()).expect("the file loads after a kill");
    db.scenes
        .iter()
        .flat_map(|s| s.rooms.keys.iter().zip(&s.rooms.images))
        .find(|(k, _)| k.ends_with("_grow"))
        .map_or(0, |(_, i)| i.len())
}

#[test]
fn a_kill_mid_update_leaves_the_old_or_the_new_database() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("db.safetensors");
    let addr_file = dir.path().join("addr");
    let scenes = scenes();
    write_db(&scenes, &db);
    let building = scenes[0].scene.clone();
    let image = scenes[0].queries[0].image.clone();
    let body = json!(airloc_serve::api::ImageJson::of(&image));
    let mut mid_update = 0;
    let mut temporaries = 0;
    let mut total_acked = 0;
    let enc = encoders();
    let mut expected = RoomDatabase::load(&db, &Device::flex()).unwrap();
    let mut expected_grown = 0;
    for round in 0..8u64 {
        let before = grown(&db);
        let (mut child, addr) = spawn(&db, &addr_file);
        // The service restarted on the file holds what the file holds.
        let mut c = airloc_serve::client::Client::connect(addr).unwrap();
        let list = c.request("GET", "/v1/buildings", &[], &[]).unwrap().json();
        let listed = list
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|b| b["rooms"].as_array().unwrap().iter())
            .find(|r| r["name"] == "grow")
            .map_or(0, |r| r["images"].as_u64().unwrap() as usize);
        assert_eq!(listed, before);
        // Writes back to back on one thread; the kill comes at a different moment each round.
        let acked = Arc::new(AtomicUsize::new(0));
        let writer = {
            let (acked, body) = (acked.clone(), body.clone());
            let url = format!("/v1/buildings/{building}/rooms/grow/images");
            // Ends when the kill cuts the connection; any answer but 200 before that is a
            // failure of the test (the join below passes it on).
            std::thread::spawn(move || {
                let mut c = airloc_serve::client::Client::connect(addr)
                    .expect("the writer connects to the restarted service");
                while let Ok(r) = c.json("POST", &url, Some(TOKEN), &body) {
                    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
                    acked.fetch_add(1, Ordering::SeqCst);
                }
            })
        };
        if round % 2 == 0 {
            // In the middle of writing the file: as soon as its temporary file appears.
            let start = Instant::now();
            while !has_temporary(dir.path()) {
                assert!(start.elapsed() < Duration::from_secs(30), "no write began");
                std::thread::sleep(Duration::from_micros(200));
            }
        } else {
            // At some moment of encoding, writing or answering.
            std::thread::sleep(Duration::from_millis(150 + 37 * round));
        }
        let at_kill = acked.load(Ordering::SeqCst);
        child.kill().expect("SIGKILL");
        let _ = child.wait();
        writer
            .join()
            .expect("the writer connected and every answer before the kill was 200");
        let acked = acked.load(Ordering::SeqCst);
        let after = grown(&db);
        total_acked += acked;
        temporaries += has_temporary(dir.path()) as usize;
        eprintln!(
            "round {round}: {before} images before, {acked} writes answered ({at_kill} when killed), {after} in the file after the kill"
        );
        // Every answered write is in the file, and at most the one in flight besides.
        assert!(
            after == before + acked || after == before + acked + 1,
            "{before} + {acked} vs {after}"
        );
        mid_update += (after == before + acked + 1) as usize;
        // And nothing else changed: the file is the start with `after` copies of the image
        // added to room `grow`, every room's tensors to the bit.
        let file = RoomDatabase::load(&db, &Device::flex()).unwrap();
        while expected_grown < after {
            let s = &mut expected.scenes[0];
            let key = format!("{}_{building}_grow", s.dataset);
            *s = s
                .with_image(&enc, expected.wants, &key, image.clone())
                .unwrap();
            expected_grown += 1;
        }
        assert_same_database(&file, &expected, &format!("round {round}"));
    }
    assert!(total_acked > 0, "no write was answered in 8 rounds");
    eprintln!(
        "{mid_update} of 8 kills fell after a write reached the disk but before its answer; \
         {temporaries} kills left a temporary file (killed mid-write)"
    );
    // The next start removes what a kill left.
    let (mut child, _) = spawn(&db, &addr_file);
    let left = has_temporary(dir.path());
    child.kill().unwrap();
    let _ = child.wait();
    assert!(temporaries >= 4, "the kills at a temporary file left it");
    assert!(!left, "a restart removes the temporary files a kill left");
}
