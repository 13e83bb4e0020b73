//! The service over a real socket: answers as `airloc locate` gives them, every fault of the
//! issue answered with a clear status and message, writes that lose nothing.

mod common;

use std::io::Write;
use std::time::{Duration, Instant};

use airloc_infer::{Ensemble, Method, RoomDatabase, locate};
use airloc_model::Device;
use airloc_serve::ServeOptions;
use common::*;
use serde_json::{Value, json};

/// A value as JSON text reads it back (so that f32 scores compare as the wire carries them).
fn wire(v: &impl serde::Serialize) -> Value {
    serde_json::from_str(&serde_json::to_string(v).unwrap()).unwrap()
}

/// Two answers the same, number by number ([`airloc_testkit::same_answer`]).
fn same_answer(got: &Value, want: &Value, what: &str) {
    if let Err(e) = airloc_testkit::same_answer(got, want) {
        panic!("{what}: {e}");
    }
}

/// An error answer's detail; every error is an RFC 9457 problem naming its status.
/// The answer on a raw socket the service closes after it (parsed by `httparse`).
fn reply_of(stream: &mut std::net::TcpStream) -> airloc_serve::client::Reply {
    use std::io::Read;
    let mut bytes = Vec::new();
    stream.read_to_end(&mut bytes).unwrap();
    let mut headers = [httparse::EMPTY_HEADER; 32];
    let mut resp = httparse::Response::new(&mut headers);
    let httparse::Status::Complete(head) = resp.parse(&bytes).unwrap() else {
        panic!("an incomplete answer: {}", String::from_utf8_lossy(&bytes));
    };
    airloc_serve::client::Reply {
        status: resp.code.unwrap(),
        headers: resp
            .headers
            .iter()
            .map(|h| (h.name.to_string(), String::from_utf8_lossy(h.value).into()))
            .collect(),
        body: bytes[head..].to_vec(),
    }
}

fn error_of(r: &airloc_serve::client::Reply) -> String {
    if r.status >= 400 {
        assert_eq!(
            r.header("content-type"),
            Some(airloc_serve::service::PROBLEM_JSON),
            "{} {}",
            r.status,
            String::from_utf8_lossy(&r.body)
        );
        let p = r.json();
        assert_eq!(p["status"], r.status, "{p}");
        assert!(p["title"].is_string() && p["type"] == "about:blank", "{p}");
    }
    r.json()["detail"].as_str().unwrap_or_default().to_string()
}

/// Every query image of the fixture, by method and scope, answered as `locate` answers it on
/// the same database file: the same ranking, scores, geometry decision and gap, to the bit.
#[test]
fn a_query_answers_as_locate_does() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.safetensors");
    let scenes = scenes();
    write_db(&scenes, &path);
    let db = RoomDatabase::load(&path, &Device::flex()).unwrap();
    let enc = encoders();
    let run = start(vec![path], options(), false);
    let mut client = run.client();
    let (mut same, mut refused) = (0, 0);
    for (i, q) in scenes.iter().flat_map(|s| &s.queries).enumerate() {
        for method in [Method::Airloc, Method::Appearance, Method::Gcn] {
            let building = (i % 2 == 1).then(|| scenes[i % scenes.len()].scene.clone());
            let body = query_json(
                &q.image,
                i % 3 == 0,
                json!({ "method": method.name(), "building": building, "top": 1000 }),
            );
            let r = client.json("POST", "/v1/locate", None, &body).unwrap();
            let want = locate(
                &db,
                &enc,
                std::slice::from_ref(&q.image),
                method,
                Ensemble::default(),
                building.as_deref(),
            );
            match want {
                Ok(want) => {
                    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
                    let got = r.json();
                    let want = wire(&want);
                    same_answer(&got, &want, &format!("query {i} ({})", method.name()));
                    assert!(got["timing"]["total_ms"].as_f64().unwrap() > 0.0);
                    same += 1;
                }
                Err(e) => {
                    assert_eq!(r.status, 422);
                    assert_eq!(error_of(&r), e.to_string());
                    refused += 1;
                }
            }
        }
    }
    eprintln!("{same} answers identical to locate's, {refused} refusals identical");
    assert!(same > 30, "{same}");
    // `top` cuts the ranking; the default is 5.
    let q = &scenes[0].queries[0].image;
    let r = run.post("/v1/locate", None, &query_json(q, true, json!({})));
    assert_eq!(
        r.json()["ranked"].as_array().unwrap().len(),
        5.min(db.room_count())
    );
}

/// Each bad request gets its status and a message that names what was wrong; the service
/// answers the next good query as before, and its metrics count what happened.
#[test]
fn bad_requests_get_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.safetensors");
    let scenes = scenes();
    write_db(&scenes, &path);
    let run = start(
        vec![path],
        ServeOptions {
            max_body_bytes: 4 << 20,
            ..options()
        },
        false,
    );
    let image = &scenes[0].queries[0].image;
    let good = query_json(image, false, json!({}));
    let raw = |body: &[u8]| {
        run.client()
            .request(
                "POST",
                "/v1/locate",
                &[("Content-Type", "application/json")],
                body,
            )
            .unwrap()
    };
    let mut seen = Vec::new();
    let mut case = |what: &str, r: airloc_serve::client::Reply, status: u16, says: &[&str]| {
        let e = error_of(&r);
        eprintln!("{what}: {} {e}", r.status);
        assert_eq!(r.status, status, "{what}: {e}");
        for s in says {
            assert!(e.contains(s), "{what}: `{e}` should say `{s}`");
        }
        seen.push((what.to_string(), r.status, e));
    };

    case(
        "malformed JSON",
        raw(br#"{"images": [{"ids": ["#),
        400,
        &["malformed JSON", "EOF"],
    );
    case(
        "a field of the wrong type",
        raw(br#"{"images": 3}"#),
        400,
        &["malformed JSON", "expected a sequence"],
    );
    let mut wrong = good.clone();
    wrong["images"][0]["descs"][1][2]
        .as_array_mut()
        .unwrap()
        .pop();
    case(
        "a descriptor of 255 values",
        run.post("/v1/locate", None, &wrong),
        422,
        &["images[0].descs[1][2]", "255 values, expected 256"],
    );
    case(
        "NaN as a JSON literal",
        raw(br#"{"images": [{"ids": ["1"], "points": [[[1, 2]]], "descs": [[[NaN]]]}]}"#),
        400,
        &["malformed JSON"],
    );
    let mut nan = query_json(image, true, json!({}));
    {
        use base64::Engine;
        let mut v = image.objects[0].descs.clone();
        v[7] = f32::NAN;
        let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        nan["images"][0]["descs_b64"][0] =
            json!(base64::engine::general_purpose::STANDARD.encode(bytes));
    }
    case(
        "NaN in base64 descriptors",
        run.post("/v1/locate", None, &nan),
        422,
        &["images[0].descs_b64[0]", "not a finite number"],
    );
    let mut ragged = good.clone();
    ragged["images"][0]["ids"].as_array_mut().unwrap().pop();
    case(
        "fewer ids than instances",
        run.post("/v1/locate", None, &ragged),
        422,
        &["images[0]", "one entry per instance"],
    );
    let mut unknown = good.clone();
    unknown["building"] = json!("nowhere");
    case(
        "an unknown building",
        run.post("/v1/locate", None, &unknown),
        404,
        &["unknown building `nowhere`", &scenes[0].scene],
    );
    let mut method = good.clone();
    method["method"] = json!("magic");
    case(
        "an unknown method",
        run.post("/v1/locate", None, &method),
        422,
        &["unknown method `magic`"],
    );
    let mut few = image.clone();
    few.objects.truncate(2);
    case(
        "a query of 2 objects",
        run.post("/v1/locate", None, &query_json(&few, false, json!({}))),
        422,
        &["AirLoc needs 5 or more"],
    );
    let big = vec![b' '; 5 << 20];
    case(
        "a 5 MiB body (limit 4 MiB)",
        raw(&big),
        413,
        &["over the limit of 4194304 bytes"],
    );
    case(
        "an unknown route",
        run.get("/v2/nothing"),
        404,
        &["no such route"],
    );
    let img = airloc_serve::api::ImageJson::of(image);
    let room = format!("/v1/buildings/{}/rooms/r1/images", scenes[0].scene);
    case(
        "a write without the token",
        run.post(&room, None, &json!(img)),
        401,
        &["Authorization: Bearer"],
    );
    case(
        "a write with a wrong token",
        run.post(&room, Some("not-the-token-at-all"), &json!(img)),
        401,
        &["wrong bearer token"],
    );
    case(
        "a photo without --superpoint",
        {
            let body = b"--b\r\nContent-Disposition: form-data; name=\"photo\"; filename=\"p.png\"\r\n\r\nx\r\n--b\r\nContent-Disposition: form-data; name=\"mask\"; filename=\"m.png\"\r\n\r\ny\r\n--b--\r\n";
            run.client()
                .request(
                    "POST",
                    "/v1/locate",
                    &[("Content-Type", "multipart/form-data; boundary=b")],
                    body,
                )
                .unwrap()
        },
        422,
        &["without --superpoint"],
    );

    // Unharmed: the good query answers, health says so, the metrics counted every status.
    assert_eq!(run.post("/v1/locate", None, &good).status, 200);
    let h = run.get("/health").json();
    assert_eq!(h["status"], "ok");
    assert_eq!(
        h["rooms"].as_u64().unwrap() as usize,
        run.service.store.current().db.room_count()
    );
    let m = String::from_utf8(run.get("/metrics").body).unwrap();
    // Each status counted as often as a case above received it, over every route.
    let counted = |status: u16| -> u64 {
        m.lines()
            .filter(|l| {
                l.starts_with("http_requests_total{") && l.contains(&format!("code=\"{status}\""))
            })
            .map(|l| l.rsplit(' ').next().unwrap().parse::<u64>().unwrap())
            .sum()
    };
    for status in [400, 401, 404, 413, 422] {
        let sent = seen.iter().filter(|c| c.1 == status).count() as u64;
        assert!(sent > 0, "no case got {status}");
        assert_eq!(
            counted(status),
            sent,
            "status {status} in the metrics:\n{m}"
        );
    }
    assert!(counted(200) >= 1, "{m}");
    assert!(
        m.contains("http_request_duration_seconds_bucket{route=\"/v1/locate\",code=\"200\""),
        "{m}"
    );
    for name in [
        "airloc_build_info{version=",
        "process_resident_memory_bytes ",
        "process_cpu_seconds_total ",
        "process_start_time_seconds ",
    ] {
        assert!(m.contains(name), "{name} in {m}");
    }
    assert!(m.contains("airloc_queue_depth 0"), "{m}");
    assert_eq!(run.service.metrics.count(413), 1);
    // A service started without a token refuses writes outright.
    let dir2 = tempfile::tempdir().unwrap();
    let p2 = dir2.path().join("db.safetensors");
    write_db(&scenes[..1], &p2);
    let open = start(vec![p2], ServeOptions::default(), false);
    let r = open.post(&room, Some(TOKEN), &json!(img));
    assert_eq!(r.status, 403, "{}", error_of(&r));
    assert!(error_of(&r).contains("without --token-file"));
}

/// A client that sends half a body and stalls gets 408 after the timeout; others are answered
/// meanwhile.
#[test]
fn a_slow_client_times_out_without_holding_others_up() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.safetensors");
    let scenes = scenes();
    write_db(&scenes, &path);
    let run = start(
        vec![path],
        ServeOptions {
            read_timeout: Duration::from_millis(800),
            ..options()
        },
        false,
    );
    // A raw socket: a client that stalls on purpose.
    let mut slow = std::net::TcpStream::connect(run.addr).unwrap();
    let start = Instant::now();
    slow.write_all(b"POST /v1/locate HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 100000\r\n\r\n{\"images\": [")
        .unwrap();
    let good = query_json(&scenes[0].queries[0].image, true, json!({}));
    let r = run.post("/v1/locate", None, &good);
    assert_eq!(r.status, 200);
    let meanwhile = start.elapsed();
    let r = reply_of(&mut slow);
    let took = start.elapsed();
    eprintln!(
        "another query answered after {meanwhile:?}; the slow one got {} after {took:?}",
        r.status
    );
    assert_eq!(r.status, 408);
    assert!(error_of(&r).contains("within 800 ms"), "{}", error_of(&r));
    assert!(meanwhile < Duration::from_millis(800), "{meanwhile:?}");
    assert!(took >= Duration::from_millis(800), "{took:?}");
}

/// A service that cannot answer in time says it is busy (503 with Retry-After), not that the
/// client was slow: here every batch waits 400 ms for company and answers are due in 100 ms.
#[test]
fn a_busy_service_answers_503_and_a_slow_client_408() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.safetensors");
    let scenes = scenes();
    write_db(&scenes, &path);
    let mut o = options();
    o.answer_timeout = Duration::from_millis(100);
    o.batch.wait = Duration::from_millis(400);
    let run = start(vec![path], o, false);
    let good = query_json(&scenes[0].queries[0].image, true, json!({}));
    let start = Instant::now();
    let r = run.post("/v1/locate", None, &good);
    let took = start.elapsed();
    assert_eq!(r.status, 503, "{}", error_of(&r));
    assert_eq!(r.header("retry-after"), Some("1"));
    // Every answer carries a request id (a UUID when the client sent none).
    assert_eq!(r.header("x-request-id").map(str::len), Some(36));
    assert_eq!(r.header("content-type"), Some("application/problem+json"));
    assert!(
        error_of(&r).contains("within 100 ms (--answer-timeout-ms)"),
        "{}",
        error_of(&r)
    );
    assert!(took < Duration::from_millis(400), "{took:?}");
    // Reads that need no batch are still answered at once.
    assert_eq!(run.get("/health/live").status, 200);
    assert_eq!(run.service.metrics.count(503), 1);
}

/// Six clients give one new room an image each at once: every write is answered, none is lost,
/// and the file equals the database the six updates make one after the other (in the order
/// the service answered them).
#[test]
fn concurrent_writes_to_one_room_lose_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.safetensors");
    let scenes = scenes();
    let before = write_db(&scenes, &path);
    let run = start(vec![path.clone()], options(), false);
    let building = scenes[0].scene.clone();
    let images: Vec<_> = scenes[0]
        .queries
        .iter()
        .map(|q| q.image.clone())
        .filter(|i| i.objects.iter().filter(|o| o.points.len() > 3).count() > 4)
        .take(6)
        .collect();
    assert_eq!(images.len(), 6, "the fixture has six usable query images");
    let url = format!("/v1/buildings/{building}/rooms/shared/images");
    let answers: Vec<Value> = std::thread::scope(|s| {
        let handles: Vec<_> = images
            .iter()
            .map(|img| {
                let (url, run) = (&url, &run);
                s.spawn(move || {
                    let r = run.post(
                        url,
                        Some(TOKEN),
                        &json!(airloc_serve::api::ImageJson::of(img)),
                    );
                    assert_eq!(r.status, 200, "{}", error_of(&r));
                    r.json()
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    // The image counts the answers report are 1..=6: each write saw the ones before it.
    let mut order: Vec<(u64, usize)> = answers
        .iter()
        .enumerate()
        .map(|(i, a)| (a["images"].as_u64().unwrap(), i))
        .collect();
    order.sort();
    assert_eq!(
        order.iter().map(|o| o.0).collect::<Vec<_>>(),
        (1..=6).collect::<Vec<_>>()
    );
    // The same updates in that order, one after the other.
    let enc = encoders();
    let s = before
        .scenes
        .iter()
        .position(|sc| sc.scene == building)
        .unwrap();
    let mut scene = before.scenes[s].clone();
    let key = format!("{}_{building}_shared", scene.dataset);
    for (_, i) in &order {
        scene = scene
            .with_image(&enc, before.wants, &key, images[*i].clone())
            .unwrap();
    }
    let file = RoomDatabase::load(&path, &Device::flex()).unwrap();
    let mut want = before.clone();
    want.scenes[s] = scene;
    assert_same_database(&file, &want, "six concurrent writes");
    // Listed, then deleted (twice: the second is 404).
    let list = run.get("/v1/buildings").json();
    let b = list
        .as_array()
        .unwrap()
        .iter()
        .find(|b| b["building"] == json!(building))
        .unwrap();
    let room = b["rooms"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["name"] == "shared")
        .unwrap();
    assert_eq!(room["images"], 6);
    let del = format!("/v1/buildings/{building}/rooms/shared");
    let r = run
        .client()
        .json("DELETE", &del, Some(TOKEN), &Value::Null)
        .unwrap();
    assert_eq!(r.status, 200, "{}", error_of(&r));
    let r = run
        .client()
        .json("DELETE", &del, Some(TOKEN), &Value::Null)
        .unwrap();
    assert_eq!(r.status, 404);
    let file = RoomDatabase::load(&path, &Device::flex()).unwrap();
    assert_eq!(file.scenes[s].rooms.keys, before.scenes[s].rooms.keys);
    // A new building lands in the file too, and queries can be scoped to it.
    let r = run.post(
        "/v1/buildings/annex/rooms/lobby/images",
        Some(TOKEN),
        &json!(airloc_serve::api::ImageJson::of(&images[0])),
    );
    assert_eq!(r.status, 200, "{}", error_of(&r));
    let q = run.post(
        "/v1/locate",
        None,
        &query_json(&images[0], true, json!({"building": "annex"})),
    );
    assert_eq!(q.status, 200, "{}", error_of(&q));
    assert_eq!(q.json()["ranked"][0]["room"], "airloc_annex_lobby");
    let file = RoomDatabase::load(&path, &Device::flex()).unwrap();
    assert!(file.scenes.iter().any(|s| s.scene == "annex"));
}

/// The database file truncated, then replaced, under a running service: queries keep their
/// answers from memory, a reload refuses the broken file and says why, and takes the new one.
#[test]
fn a_database_changed_on_disk_keeps_serving_from_memory() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.safetensors");
    let scenes = scenes();
    write_db(&scenes, &path);
    let run = start(vec![path.clone()], options(), false);
    let q = query_json(&scenes[0].queries[0].image, true, json!({}));
    let first = run.post("/v1/locate", None, &q).json();
    let len = std::fs::metadata(&path).unwrap().len();
    std::fs::OpenOptions::new()
        .write(true)
        .open(&path)
        .unwrap()
        .set_len(len / 2)
        .unwrap();
    let r = run.post("/v1/locate", None, &q);
    assert_eq!(r.status, 200);
    same_answer(&r.json(), &first, "answered from memory");
    let r = run.post("/v1/reload", Some(TOKEN), &Value::Null);
    let e = error_of(&r);
    eprintln!("reload of a truncated file: {} {e}", r.status);
    assert_eq!(r.status, 422);
    assert!(
        e.contains("reload refused") && e.contains(&path.display().to_string()),
        "{e}"
    );
    same_answer(
        &run.post("/v1/locate", None, &q).json(),
        &first,
        "after the refused reload",
    );
    // Replaced by a valid database of one building: the reload takes it.
    let one = write_db(&scenes[..1], &dir.path().join("one.safetensors"));
    std::fs::rename(dir.path().join("one.safetensors"), &path).unwrap();
    let r = run.post("/v1/reload", Some(TOKEN), &Value::Null);
    assert_eq!(r.status, 200, "{}", error_of(&r));
    assert_eq!(
        r.json()["rooms"].as_u64().unwrap() as usize,
        one.room_count()
    );
    assert_eq!(run.get("/v1/buildings").json().as_array().unwrap().len(), 1);
}

/// A photo and its mask as a multipart upload: the answer `airloc locate --image --seg` gives.
#[test]
fn a_photo_and_its_mask_answer_as_locate_does() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.safetensors");
    let scenes = scenes();
    write_db(&scenes, &path);
    let photo = airloc_testkit::parity().join("superpoint_image.png");
    let (w, h) = image::image_dimensions(&photo).unwrap();
    // A 3 x 3 grid of instances.
    let mask = image::GrayImage::from_fn(w, h, |x, y| {
        image::Luma([(1 + 3 * (3 * y / h) + 3 * x / w) as u8])
    });
    let mask_path = dir.path().join("mask.png");
    mask.save(&mask_path).unwrap();
    let run = start(vec![path.clone()], options(), true);
    let x = run.service.extractor.clone().unwrap();
    let objects = x.objects(&photo, &mask_path).unwrap();
    let db = RoomDatabase::load(&path, &Device::flex()).unwrap();
    let want = locate(
        &db,
        &encoders(),
        &[objects],
        Method::Airloc,
        Ensemble::default(),
        None,
    );
    let mut body = Vec::new();
    for (name, file, bytes) in [
        ("photo", "photo.png", std::fs::read(&photo).unwrap()),
        ("mask", "mask.png", std::fs::read(&mask_path).unwrap()),
        ("top", "", b"1000".to_vec()),
    ] {
        let filename = if file.is_empty() {
            String::new()
        } else {
            format!("; filename=\"{file}\"")
        };
        body.extend(
            format!("--XyZ\r\nContent-Disposition: form-data; name=\"{name}\"{filename}\r\n\r\n")
                .bytes(),
        );
        body.extend(bytes);
        body.extend(b"\r\n");
    }
    body.extend(b"--XyZ--\r\n");
    let r = run
        .client()
        .request(
            "POST",
            "/v1/locate",
            &[("Content-Type", "multipart/form-data; boundary=XyZ")],
            &body,
        )
        .unwrap();
    match want {
        Ok(want) => {
            assert_eq!(r.status, 200, "{}", error_of(&r));
            let (got, want) = (r.json(), wire(&want));
            same_answer(&got, &want, "multipart");
            assert!(got["timing"]["keypoints_ms"].as_f64().unwrap() > 0.0);
        }
        Err(e) => {
            assert_eq!(r.status, 422);
            assert_eq!(error_of(&r), e.to_string());
        }
    }
}

/// Past the queue's bound a query is refused at once with 503 and `Retry-After`, not queued
/// without end; the queries taken are answered.
#[test]
fn a_full_queue_answers_503() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.safetensors");
    let scenes = scenes();
    write_db(&scenes, &path);
    let run = start(
        vec![path],
        ServeOptions {
            batch: airloc_serve::BatchOptions {
                queue: 1,
                max_batch: 1,
                wait: Duration::ZERO,
                workers: 1,
            },
            ..options()
        },
        false,
    );
    let body = query_json(&scenes[0].queries[0].image, true, json!({}));
    let replies: Vec<_> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..24)
            .map(|_| s.spawn(|| run.post("/v1/locate", None, &body)))
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let ok = replies.iter().filter(|r| r.status == 200).count();
    let busy: Vec<_> = replies.iter().filter(|r| r.status == 503).collect();
    eprintln!(
        "24 queries at once, queue 1: {ok} answered, {} refused",
        busy.len()
    );
    assert_eq!(ok + busy.len(), 24);
    assert!(
        ok >= 1 && !busy.is_empty(),
        "{ok} answered, {} refused",
        busy.len()
    );
    assert_eq!(busy[0].header("retry-after"), Some("1"));
    assert!(
        error_of(busy[0]).contains("queue is full"),
        "{}",
        error_of(busy[0])
    );
}

/// With `protect_reads`, queries and listings need the token too; health stays open.
#[test]
fn protected_reads_need_the_token() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.safetensors");
    let scenes = scenes();
    write_db(&scenes[..1], &path);
    let run = start(
        vec![path],
        ServeOptions {
            protect_reads: true,
            ..options()
        },
        false,
    );
    let body = query_json(&scenes[0].queries[0].image, true, json!({}));
    assert_eq!(run.post("/v1/locate", None, &body).status, 401);
    assert_eq!(run.post("/v1/locate", Some(TOKEN), &body).status, 200);
    assert_eq!(run.get("/v1/buildings").status, 401);
    assert_eq!(run.get("/metrics").status, 401);
    assert_eq!(run.get("/health").status, 200);
}

/// Two database files, a building each: queries rank the rooms of both as one database holding
/// both would, a write rewrites only its building's file, and a building in both files is
/// refused at start, naming the file.
#[test]
fn several_database_files_serve_as_one() {
    let dir = tempfile::tempdir().unwrap();
    let scenes = scenes();
    let (a, b) = (
        dir.path().join("a.safetensors"),
        dir.path().join("b.safetensors"),
    );
    write_db(&scenes[..1], &a);
    write_db(&scenes[1..2], &b);
    let both = write_db(&scenes[..2], &dir.path().join("both.safetensors"));
    let run = start(vec![a.clone(), b.clone()], options(), false);
    let enc = encoders();
    for q in scenes.iter().flat_map(|s| s.queries.iter().take(3)) {
        let r = run.post(
            "/v1/locate",
            None,
            &query_json(&q.image, true, json!({"top": 1000})),
        );
        match locate(
            &both,
            &enc,
            std::slice::from_ref(&q.image),
            Method::Airloc,
            Ensemble::default(),
            None,
        ) {
            Ok(want) => same_answer(&r.json(), &wire(&want), "two files"),
            Err(e) => assert_eq!(error_of(&r), e.to_string()),
        }
    }
    let list = run.get("/v1/buildings").json();
    let files: Vec<&str> = list
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b["file"].as_str().unwrap())
        .collect();
    // Each building's file by name, its folder on the server not shown.
    assert_eq!(files, vec!["a.safetensors", "b.safetensors"]);
    let before_a = std::fs::read(&a).unwrap();
    let url = format!("/v1/buildings/{}/rooms/added/images", scenes[1].scene);
    let img = airloc_serve::api::ImageJson::of(&scenes[1].queries[0].image);
    assert_eq!(run.post(&url, Some(TOKEN), &json!(img)).status, 200);
    assert_eq!(
        std::fs::read(&a).unwrap(),
        before_a,
        "the other building's file is untouched"
    );
    let b_now = RoomDatabase::load(&b, &Device::flex()).unwrap();
    assert!(
        b_now.scenes[0]
            .rooms
            .keys
            .iter()
            .any(|k| k.ends_with("_added"))
    );
    drop(run);
    let twice = airloc_serve::Service::new(vec![a.clone(), a.clone()], encoders(), None, options());
    let e = twice
        .err()
        .expect("a building in two files is refused")
        .to_string();
    assert!(
        e.contains("also in another database file") && e.contains("a.safetensors"),
        "{e}"
    );
}

/// The API's contract: every route is in the OpenAPI document and the document names no other;
/// errors are problems (405 with its `Allow`, 415, 404); unknown fields are ignored; the
/// listing shows no server path; liveness and readiness answer with the version.
#[test]
fn the_api_follows_its_openapi_document() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.safetensors");
    let scenes = scenes();
    write_db(&scenes, &path);
    let run = start(vec![path], options(), false);

    let doc = run.get("/v1/openapi.json");
    assert_eq!(doc.status, 200);
    let doc = doc.json();
    assert_eq!(
        doc,
        serde_json::from_str::<Value>(airloc_serve::service::OPENAPI).unwrap()
    );
    assert!(doc["openapi"].as_str().unwrap().starts_with("3.1"));
    assert_eq!(doc["info"]["version"], env!("CARGO_PKG_VERSION"));
    let paths = doc["paths"].as_object().unwrap();
    let mut documented = 0;
    for (method, route) in airloc_serve::service::ROUTES {
        assert!(
            paths.get(route).and_then(|p| p.get(method)).is_some(),
            "{method} {route} is not in the OpenAPI document"
        );
        // The router has it: a GET without parameters answers, anything else is not a 404.
        if method == "get" {
            let r = run.get(route);
            assert!(r.status == 200, "GET {route}: {}", r.status);
        }
    }
    for (route, ops) in paths {
        for method in ops.as_object().unwrap().keys() {
            assert!(
                airloc_serve::service::ROUTES.contains(&(method.as_str(), route.as_str())),
                "the document has {method} {route}, which the service does not route"
            );
            documented += 1;
        }
    }
    assert_eq!(documented, airloc_serve::service::ROUTES.len());
    // Every $ref points at a component that exists.
    let text = airloc_serve::service::OPENAPI;
    for r in text.split("\"$ref\": \"#/").skip(1) {
        let target = r.split('"').next().unwrap();
        let mut at = &doc;
        for part in target.split('/') {
            at = &at[part];
        }
        assert!(!at.is_null(), "$ref #/{target} points nowhere");
    }

    // 405 and 404 as problems; 415 for a body neither JSON nor multipart.
    let r = run
        .client()
        .request(
            "PUT",
            "/v1/locate",
            &[("Content-Type", "application/json")],
            b"{}",
        )
        .unwrap();
    assert_eq!(r.status, 405);
    assert!(
        error_of(&r).contains("/v1/locate does not take PUT"),
        "{}",
        error_of(&r)
    );
    assert_eq!(r.header("allow"), Some("POST"));
    let r = run.get("/v2/nothing");
    assert_eq!(r.status, 404);
    assert!(error_of(&r).contains("/v1/openapi.json"));
    let image = &scenes[0].queries[0].image;
    let good = query_json(image, false, json!({}));
    let body = serde_json::to_vec(&good).unwrap();
    let r = run
        .client()
        .request(
            "POST",
            "/v1/locate",
            &[("Content-Type", "text/plain")],
            &body,
        )
        .unwrap();
    assert_eq!(r.status, 415);
    assert!(error_of(&r).contains("text/plain"));

    // Unknown fields, in the request and in an image, are ignored: the same answer.
    let plain = run.post("/v1/locate", None, &good);
    assert_eq!(plain.status, 200);
    let mut extra = good.clone();
    extra["client"] = json!("a newer client");
    extra["images"][0]["camera"] = json!({"fx": 960});
    let r = run.post("/v1/locate", None, &extra);
    assert_eq!(r.status, 200, "{}", error_of(&r));
    assert_eq!(r.json()["ranked"], plain.json()["ranked"]);
    // The ranking names buildings and room keys, as the listing does.
    let ranked = &plain.json()["ranked"][0];
    assert!(
        ranked["building"].is_string() && ranked.get("scene").is_none(),
        "{ranked}"
    );

    // The listing: file names only; `room` the key, `name` the room's own name.
    let list = run.get("/v1/buildings").json();
    for b in list.as_array().unwrap() {
        let file = b["file"].as_str().unwrap();
        assert!(
            !file.contains('/') && file.ends_with(".safetensors"),
            "{file}"
        );
        for room in b["rooms"].as_array().unwrap() {
            let (key, name) = (
                room["room"].as_str().unwrap(),
                room["name"].as_str().unwrap(),
            );
            assert!(
                key.ends_with(&format!("_{name}")) && key.contains(b["building"].as_str().unwrap()),
                "{room}"
            );
        }
    }
    for probe in ["/health/live", "/health/ready", "/health"] {
        let h = run.get(probe).json();
        assert_eq!(h["status"], "ok", "{probe}: {h}");
        assert_eq!(h["version"], env!("CARGO_PKG_VERSION"), "{probe}");
    }
}

/// Fields of `value` that the schema `name` of the OpenAPI document does not list, and the
/// required ones it lacks.
fn undocumented(doc: &Value, name: &str, value: &Value) -> Vec<String> {
    let schema = &doc["components"]["schemas"][name];
    let props = schema["properties"].as_object().expect("properties");
    let mut off: Vec<String> = value
        .as_object()
        .expect("an object")
        .keys()
        .filter(|k| !props.contains_key(*k))
        .map(|k| format!("{name}.{k} undocumented"))
        .collect();
    for r in schema["required"].as_array().into_iter().flatten() {
        if value.get(r.as_str().unwrap_or_default()).is_none() {
            off.push(format!("{name}.{r} required and absent"));
        }
    }
    off
}

/// A calibrated database: the service's answers carry the verdict, the confidence and, with
/// `explain`, the matches, all as `locate` gives them, and every field is the document's.
#[test]
fn a_calibrated_answer_is_locates_and_the_documents() {
    use airloc_infer::eval::{EvalOptions, Loaded, calibrate};
    use airloc_infer::locate::{Query, locate_batch};
    let scenes = scenes();
    let enc = encoders();
    let opts = EvalOptions {
        ks: vec![1],
        methods: vec![Method::Airloc, Method::Appearance],
        ..EvalOptions::default()
    };
    let first = std::slice::from_ref(&scenes[0]);
    let c = calibrate(&enc, &Loaded(first), &opts, 0.25, 0.9, &|_, _| {}).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.safetensors");
    let mut db = write_db(&scenes[1..], &path);
    db.calibration = Some(c);
    db.save(&path).unwrap();
    let db = RoomDatabase::load(&path, &Device::flex()).unwrap();
    let run = start(vec![path], options(), false);
    let doc: Value = serde_json::from_str(airloc_serve::service::OPENAPI).unwrap();
    let mut client = run.client();
    let (mut answered, mut unknown) = (0, 0);
    for q in &scenes[1].queries {
        for method in [Method::Airloc, Method::Appearance, Method::Gcn] {
            let query = Query {
                images: vec![q.image.clone()],
                method,
                ensemble: Ensemble::default(),
                scene: None,
                matches: true,
            };
            let Ok(want) = locate_batch(&db, &enc, &[query]).pop().unwrap() else {
                continue;
            };
            let body = query_json(
                &q.image,
                true,
                json!({ "method": method.name(), "top": 1000, "explain": true }),
            );
            let r = client.json("POST", "/v1/locate", None, &body).unwrap();
            assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
            let got = r.json();
            same_answer(
                &got,
                &wire(&want),
                &format!("{} ({})", q.image.name, method.name()),
            );
            // A method the calibration does not cover (gcn) says so.
            assert_eq!(got["calibrated"], json!(method != Method::Gcn));
            let mut off = undocumented(&doc, "LocateResponse", &got);
            for m in got["matches"].as_array().expect("matches") {
                off.extend(undocumented(&doc, "Match", m));
            }
            for room in got["ranked"].as_array().unwrap() {
                off.extend(undocumented(&doc, "RankedRoom", room));
            }
            assert!(off.is_empty(), "{off:?}");
            let verdicts = doc["components"]["schemas"]["LocateResponse"]["properties"]["verdict"]
                ["enum"]
                .as_array()
                .unwrap();
            assert!(verdicts.contains(&got["verdict"]));
            unknown += (got["verdict"] == "unknown") as usize;
            answered += 1;
        }
    }
    assert!(answered > 0);
    println!("{answered} answers compared, {unknown} of them unknown");
}
