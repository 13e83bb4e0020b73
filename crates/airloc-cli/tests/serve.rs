//! `airloc serve` as users start it: the binary on a free port, queried over HTTP, answering
//! what `airloc locate --json -` prints for the same files (in a build with `--features
//! serve`; without it, the command says how to get one).

mod common;
use common::{airloc, text};

#[cfg(not(feature = "serve"))]
#[test]
fn serve_without_the_feature_says_how_to_build_it() {
    let o = airloc(&["serve", "--db", "x.safetensors", "--netvlad", "x.pth"]);
    assert!(
        o.status.code() == Some(1) && text(&o).contains("--features serve"),
        "{}",
        text(&o)
    );
    let o = airloc(&["bench", "serve", "--rooms", "20"]);
    assert!(
        o.status.code() == Some(1) && text(&o).contains("--features serve"),
        "{}",
        text(&o)
    );
}

#[cfg(feature = "serve")]
#[test]
fn the_service_answers_as_locate_does() {
    use std::io::{BufRead, BufReader};
    use std::process::{Command, Stdio};

    use airloc_serve::api::ImageJson;
    use airloc_serve::client::Client;

    let parity = |n: &str| airloc_testkit::parity().join(n).display().to_string();
    let reloc = airloc_testkit::reloc_mini();
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("mini.safetensors");
    let (nv, geo) = (parity("netvlad.pth"), parity("geometry_dataparallel.pth"));
    let o = airloc(&[
        "db",
        "build",
        "--data",
        reloc.to_str().unwrap(),
        "--k",
        "1",
        "--netvlad",
        &nv,
        "--geometry",
        &geo,
        "--out",
        db.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let token = dir.path().join("token");
    std::fs::write(&token, "0123456789abcdef0123\n").unwrap();

    let mut child = Command::new(env!("CARGO_BIN_EXE_airloc"))
        .args([
            "serve",
            "--db",
            db.to_str().unwrap(),
            "--netvlad",
            &nv,
            "--geometry",
            &geo,
            "--listen",
            "127.0.0.1:0",
            "--token-file",
            token.to_str().unwrap(),
        ])
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(dir.path().join("serve.log")).unwrap())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    eprintln!("{line}");
    let addr = line
        .split("http://")
        .nth(1)
        .and_then(|s| s.split_whitespace().next());
    let addr = addr
        .and_then(|a| a.parse().ok())
        .unwrap_or_else(|| panic!("{line}"));
    let mut client = Client::connect(addr).unwrap();

    let saved = airloc_infer::RoomDatabase::load(&db, &airloc_model::Device::flex()).unwrap();
    let mut compared = 0;
    let mut requests = 0;
    for s in &saved.scenes {
        for key in s.rooms.keys.iter().take(3) {
            let name = key
                .strip_prefix(&format!("{}_{}_", s.dataset, s.scene))
                .unwrap();
            let room = reloc.join(format!(
                "database_raw/{}/{}/rooms/{name}",
                s.dataset, s.scene
            ));
            let (pts, mask) = (
                room.join("points/1.pkl"),
                room.join("raw_data/1_instance-seg.png"),
            );
            if !pts.exists() {
                continue;
            }
            let o = airloc(&[
                "locate",
                "--db",
                db.to_str().unwrap(),
                "--points",
                pts.to_str().unwrap(),
                "--mask",
                mask.to_str().unwrap(),
                "--netvlad",
                &nv,
                "--geometry",
                &geo,
                "--json",
                "-",
            ]);
            // The body as `airloc request` writes it from the same files.
            let body = airloc(&[
                "request",
                "--points",
                pts.to_str().unwrap(),
                "--mask",
                mask.to_str().unwrap(),
                "--top",
                "1000",
            ]);
            assert!(body.status.success(), "{}", text(&body));
            let r = client
                .request(
                    "POST",
                    "/v1/locate",
                    &[("Content-Type", "application/json")],
                    &body.stdout,
                )
                .unwrap();
            requests += 1;
            if !o.status.success() {
                // Too few objects: both refuse it, with the same reason.
                assert_eq!(r.status, 422);
                let e = r.json()["detail"].as_str().unwrap_or_default().to_string();
                assert!(text(&o).contains(&e), "{} vs {e}", text(&o));
                continue;
            }
            assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
            let (got, want): (serde_json::Value, serde_json::Value) =
                (r.json(), serde_json::from_slice(&o.stdout).unwrap());
            if let Err(e) = airloc_testkit::same_answer(&got, &want) {
                panic!("{}: {e}", pts.display());
            }
            compared += 1;
        }
    }
    eprintln!("{compared} answers of the service identical to `airloc locate --json -`");
    assert!(compared >= 2, "{compared}");
    // A write with the file's token is taken; the service's health counts the new room.
    let image = airloc_data::reloc::read_image(
        &reloc.join(format!(
            "database_raw/{}/{}/rooms/{}/points/0.pkl",
            saved.scenes[0].dataset,
            saved.scenes[0].scene,
            saved.scenes[0].rooms.keys[0].rsplit('_').next().unwrap()
        )),
        &reloc.join(format!(
            "database_raw/{}/{}/rooms/{}/raw_data/0_instance-seg.png",
            saved.scenes[0].dataset,
            saved.scenes[0].scene,
            saved.scenes[0].rooms.keys[0].rsplit('_').next().unwrap()
        )),
        "copy".into(),
    )
    .unwrap();
    let url = format!("/v1/buildings/{}/rooms/copy/images", saved.scenes[0].scene);
    let r = client
        .json(
            "POST",
            &url,
            Some("0123456789abcdef0123"),
            &serde_json::json!(ImageJson::of(&image)),
        )
        .unwrap();
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let h = client
        .request("GET", "/health", &[("x-request-id", "given-id-7")], &[])
        .unwrap();
    requests += 2;
    // A client's request id comes back; one access-log line per request carries it.
    assert_eq!(h.header("x-request-id"), Some("given-id-7"));
    let h = h.json();
    assert_eq!(
        h["rooms"].as_u64().unwrap() as usize,
        saved.room_count() + 1
    );
    let _ = child.kill();
    let _ = child.wait();
    let log = std::fs::read_to_string(dir.path().join("serve.log")).unwrap();
    let access: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("finished processing request"))
        .collect();
    assert_eq!(access.len(), requests, "{log}");
    let given: Vec<&&str> = access
        .iter()
        .filter(|l| l.contains("id=given-id-7"))
        .collect();
    assert_eq!(given.len(), 1, "{log}");
    assert!(
        given[0].contains("method=GET")
            && given[0].contains("path=/health")
            && given[0].contains("status=200"),
        "{}",
        given[0]
    );
    let after = airloc_infer::RoomDatabase::load(&db, &airloc_model::Device::flex()).unwrap();
    assert_eq!(after.room_count(), saved.room_count() + 1);
}

/// `bench serve` and `bench soak` as CI and users run them: children of the binary on the
/// `--device` flag's value, every query answered, nothing a kill loses.
#[cfg(feature = "serve")]
#[test]
fn the_service_benches_run_through_the_binary() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("serve.json");
    let o = airloc(&[
        "bench",
        "serve",
        "--rooms",
        "20",
        "--seconds",
        "0.3",
        "--clients",
        "2",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    // Its progress lines are info log lines, which -q silences.
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("INFO 20 rooms, gap clear, 1 client:"), "{err}");
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(v["device"], "flex (CPU)");
    let rows = v["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 6, "{v}");
    for r in rows {
        assert_eq!(r["result"]["errors"], 0, "{r}");
        assert!(r["result"]["answered"].as_u64().unwrap() > 0, "{r}");
    }
    let o = airloc(&["-q", "bench", "serve", "--rooms", "20", "--seconds", "0.1"]);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(String::from_utf8_lossy(&o.stderr), "");
    assert!(String::from_utf8_lossy(&o.stdout).contains("| 20 | gap clear | 1 client |"));
    let json = dir.path().join("soak.json");
    let o = airloc(&[
        "bench",
        "soak",
        "--minutes",
        "0.1",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(v["failures"], serde_json::json!([]), "{v}");
    assert!(v["kills"].as_u64().unwrap() >= 1, "{v}");
    assert!(v["queries_ok"].as_u64().unwrap() > 0, "{v}");
    assert!(v["writes_ok"].as_u64().unwrap_or(0) > 0, "{v}");
}
