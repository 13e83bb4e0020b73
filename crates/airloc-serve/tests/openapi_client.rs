//! A property-based client driven by the service's own OpenAPI document: for every operation it
//! sends requests drawn from the document's schemas (valid ones, fixture queries, and both
//! mutated), with documented and undocumented content types, good, wrong and missing tokens,
//! and path parameters known, well formed or not. Every answer must be one the document lists
//! for its operation, never a 5xx; errors are problems; a created room's link leads to its
//! deletion; the service is alive at the end. Bounded by `AIRLOC_OPENAPI_CASES` requests per
//! operation (default 400) and a minute a service, on a service without SuperPoint and one with it.

mod common;

use std::time::{Duration, Instant};

use common::*;
use serde_json::{Map, Value, json};

/// xorshift64*: the draws, reproducible from the seed a failure prints.
struct Draw(u64);

impl Draw {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
    fn chance(&mut self, p: f64) -> bool {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64 <= p
    }
    fn pick<'a, T>(&mut self, v: &'a [T]) -> &'a T {
        &v[self.below(v.len())]
    }
}

/// The document's node at a `#/...` reference, or the node itself.
fn resolve<'a>(doc: &'a Value, node: &'a Value) -> &'a Value {
    match node.get("$ref").and_then(Value::as_str) {
        Some(r) => r
            .trim_start_matches("#/")
            .split('/')
            .fold(doc, |at, part| &at[part]),
        None => node,
    }
}

/// A value of `schema`, mutated here and there with chance `wild`.
fn value_of(doc: &Value, schema: &Value, d: &mut Draw, wild: f64, depth: usize) -> Value {
    let schema = resolve(doc, schema);
    if d.chance(wild) || depth > 6 {
        return junk(d);
    }
    if let Some(options) = schema
        .get("oneOf")
        .or(schema.get("anyOf"))
        .and_then(Value::as_array)
    {
        return value_of(doc, d.pick(options), d, wild, depth + 1);
    }
    if let Some(values) = schema.get("enum").and_then(Value::as_array) {
        return d.pick(values).clone();
    }
    let kind = match &schema["type"] {
        Value::Array(kinds) => d.pick(kinds).as_str().unwrap_or("null").to_string(),
        Value::String(k) => k.clone(),
        _ if schema.get("properties").is_some() => "object".into(),
        _ => "string".into(),
    };
    match kind.as_str() {
        "object" => {
            let mut out = Map::new();
            let required: Vec<&str> = (schema["required"].as_array().into_iter().flatten())
                .filter_map(Value::as_str)
                .collect();
            for (name, s) in schema["properties"].as_object().into_iter().flatten() {
                let keep = required.contains(&name.as_str()) && !d.chance(wild);
                if keep || d.chance(0.5) {
                    out.insert(name.clone(), value_of(doc, s, d, wild, depth + 1));
                }
            }
            if d.chance(wild) {
                out.insert("unknown_field".into(), junk(d));
            }
            Value::Object(out)
        }
        "array" => {
            let n = d.below(4);
            Value::Array(
                (0..n)
                    .map(|_| value_of(doc, &schema["items"], d, wild, depth + 1))
                    .collect(),
            )
        }
        "integer" => json!(d.below(12) as i64 - 2),
        "number" => json!(d.below(2000) as f64 / 100.0 - 2.0),
        "boolean" => json!(d.chance(0.5)),
        "null" => Value::Null,
        _ => json!(text(d)),
    }
}

/// A value of any type.
fn junk(d: &mut Draw) -> Value {
    match d.below(7) {
        0 => Value::Null,
        1 => json!(d.chance(0.5)),
        2 => json!(-1e308),
        3 => json!(d.below(1 << 20)),
        4 => json!([text(d), 1, null]),
        5 => json!({"a": text(d)}),
        _ => json!(text(d)),
    }
}

/// A short string: names, numbers, unicode, control characters.
fn text(d: &mut Draw) -> String {
    let pieces = [
        "a", "Z9", "_", "-", ".", "é", "房间", "\u{7f}", "\u{0}", " ", "%", "/", "1e9", "NaN",
    ];
    (0..d.below(6) + 1).map(|_| *d.pick(&pieces)).collect()
}

/// `s` percent-encoded for a path segment.
fn segment(s: &str) -> String {
    s.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'_' | b'.' | b'-' => (b as char).to_string(),
            _ => format!("%{b:02X}"),
        })
        .collect()
}

/// A multipart form of `schema`'s fields (text and binary), now and then a field named by a
/// control character or a part cut short.
fn multipart(doc: &Value, schema: &Value, d: &mut Draw) -> (String, Vec<u8>) {
    let schema = resolve(doc, schema);
    let boundary = "airloc-boundary-7f3a";
    let mut body = Vec::new();
    for (name, s) in schema["properties"].as_object().into_iter().flatten() {
        if !d.chance(0.8) {
            continue;
        }
        let name = if d.chance(0.05) {
            "\u{7f}".to_string()
        } else {
            name.clone()
        };
        let binary = s["format"] == "binary";
        let content: Vec<u8> = match binary {
            true => (0..d.below(64)).map(|_| d.next() as u8).collect(),
            false => value_of(doc, s, d, 0.2, 0)
                .to_string()
                .trim_matches('"')
                .as_bytes()
                .to_vec(),
        };
        let file = if binary { "; filename=\"x.png\"" } else { "" };
        body.extend(
            format!(
                "--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"{file}\r\n\r\n"
            )
            .as_bytes(),
        );
        body.extend(content);
        body.extend(b"\r\n");
    }
    if !d.chance(0.05) {
        body.extend(format!("--{boundary}--\r\n").as_bytes());
    }
    (format!("multipart/form-data; boundary={boundary}"), body)
}

struct Operation {
    method: String,
    path: String,
    spec: Value,
}

fn operations(doc: &Value) -> Vec<Operation> {
    let mut out = Vec::new();
    for (path, ops) in doc["paths"].as_object().into_iter().flatten() {
        for (method, spec) in ops.as_object().into_iter().flatten() {
            out.push(Operation {
                method: method.to_uppercase(),
                path: path.clone(),
                spec: spec.clone(),
            });
        }
    }
    out
}

/// Where the client stands: the rooms it knows, the fixture's queries to start from.
struct Known {
    rooms: Vec<(String, String)>,
    queries: Vec<Value>,
}

/// The request path with its parameters filled: a known room, a well-formed name or junk.
fn fill(op: &Operation, known: &Known, d: &mut Draw) -> (String, Vec<(String, String)>) {
    let (b, r) = match d.below(10) {
        0..=4 => d.pick(&known.rooms).clone(),
        5..=7 => (format!("b{}", d.below(4)), format!("room{}", d.below(4))),
        _ => (text(d), text(d)),
    };
    let values = [("building", b), ("room", r)];
    let mut path = op.path.clone();
    let mut used = Vec::new();
    for (name, v) in values {
        let slot = format!("{{{name}}}");
        if path.contains(&slot) {
            path = path.replace(&slot, &segment(&v));
            used.push((name.to_string(), v));
        }
    }
    (path, used)
}

/// One request of `op`: its path, headers and body.
fn request(
    doc: &Value,
    op: &Operation,
    known: &Known,
    d: &mut Draw,
) -> (
    String,
    Vec<(String, String)>,
    Vec<u8>,
    Vec<(String, String)>,
) {
    let (path, params) = fill(op, known, d);
    let mut headers = Vec::new();
    match d.below(10) {
        0 => {}
        1 => headers.push(("Authorization".to_string(), "Bearer wrong".to_string())),
        _ => headers.push(("Authorization".to_string(), format!("Bearer {TOKEN}"))),
    }
    let content = op.spec["requestBody"]["content"]
        .as_object()
        .cloned()
        .unwrap_or_default();
    let mut body = Vec::new();
    if !content.is_empty() || d.chance(0.05) {
        let types: Vec<&String> = content.keys().collect();
        match (types.is_empty() || d.chance(0.05), d.chance(0.5)) {
            (true, _) => {
                headers.push(("Content-Type".into(), "text/plain".into()));
                body = text(d).into_bytes();
            }
            (false, _) if types.iter().any(|t| t.starts_with("multipart")) && d.chance(0.3) => {
                let (t, b) = multipart(doc, &content["multipart/form-data"]["schema"], d);
                headers.push(("Content-Type".into(), t));
                body = b;
            }
            (false, fixture) => {
                let schema = &content["application/json"]["schema"];
                let mut v = match fixture && !known.queries.is_empty() {
                    true => d.pick(&known.queries).clone(),
                    false => value_of(doc, schema, d, 0.1, 0),
                };
                if fixture && d.chance(0.3) {
                    mutate(&mut v, d);
                }
                headers.push(("Content-Type".into(), "application/json".into()));
                body = serde_json::to_vec(&v).unwrap_or_default();
                if d.chance(0.03) {
                    body.truncate(body.len() / 2);
                }
            }
        }
    }
    (path, headers, body, params)
}

/// One field of a fixture query changed to junk.
fn mutate(v: &mut Value, d: &mut Draw) {
    fn at(v: &mut Value, d: &mut Draw, depth: usize) {
        if depth < 3 && d.chance(0.7) {
            match v {
                Value::Object(m) if !m.is_empty() => {
                    let k = m.keys().nth(d.below(m.len())).cloned().unwrap_or_default();
                    if let Some(n) = m.get_mut(&k) {
                        return at(n, d, depth + 1);
                    }
                }
                Value::Array(a) if !a.is_empty() => {
                    let i = d.below(a.len());
                    return at(&mut a[i], d, depth + 1);
                }
                _ => {}
            }
        }
        *v = junk(d);
    }
    at(v, d, 0)
}

/// What is wrong with an answer to `op`: an undocumented status, a 5xx, an error that is not a
/// problem.
fn faults(doc: &Value, op: &Operation, status: u16, body: &[u8]) -> Vec<String> {
    let mut out = Vec::new();
    let responses = &op.spec["responses"];
    let code = status.to_string();
    if status >= 500 && status != 503 {
        out.push(format!("{status} (a server error)"));
    }
    if responses.get(&code).is_none() && responses.get("default").is_none() {
        out.push(format!("{status}, which the document does not list"));
    }
    if status >= 400 {
        let v: Value = serde_json::from_slice(body).unwrap_or(Value::Null);
        let problem = &doc["components"]["schemas"]["Problem"];
        for r in problem["required"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(Value::as_str)
        {
            if v.get(r).is_none() {
                out.push(format!("{status} without the problem's `{r}`"));
            }
        }
    }
    out
}

/// The operation a link names.
fn linked<'a>(ops: &'a [Operation], id: &str) -> Option<&'a Operation> {
    ops.iter().find(|o| o.spec["operationId"] == id)
}

/// What a client run found: requests sent, answers by status, links followed, faults.
#[derive(Default)]
struct Findings {
    sent: usize,
    by_status: std::collections::BTreeMap<u16, usize>,
    links: usize,
    faults: Vec<String>,
}

/// `cases` requests per operation of `run`'s document (fewer if `budget` runs out), seeded.
fn drive(run: &Running, known: &Known, cases: usize, budget: Duration, seed: u64) -> Findings {
    let doc: Value = run.get("/v1/openapi.json").json();
    let ops = operations(&doc);
    let start_at = Instant::now();
    let mut d = Draw(seed);
    let mut client = run.client();
    let mut out = Findings::default();
    'all: for op in &ops {
        for case in 0..cases {
            if start_at.elapsed() > budget {
                break 'all;
            }
            let (path, headers, body, params) = request(&doc, op, known, &mut d);
            let h: Vec<(&str, &str)> = headers
                .iter()
                .map(|(k, v)| (k.as_str(), v.as_str()))
                .collect();
            let r = client
                .request(&op.method, &path, &h, &body)
                .expect("the service answers");
            out.sent += 1;
            *out.by_status.entry(r.status).or_default() += 1;
            for f in faults(&doc, op, r.status, &r.body) {
                out.faults.push(format!(
                    "{} {} (seed {seed:#x}, case {case}, path {path}): {f}: {}",
                    op.method,
                    op.path,
                    String::from_utf8_lossy(&r.body)
                ));
            }
            let answer = &op.spec["responses"][r.status.to_string()];
            for (_, link) in answer["links"].as_object().into_iter().flatten() {
                follow(&mut client, &ops, op, link, &path, &params, &mut out);
            }
        }
    }
    out
}

/// Follow `link` of an answer to `op` (made at `path` with `params`): its operation must answer
/// 200.
fn follow(
    client: &mut airloc_serve::client::Client,
    ops: &[Operation],
    op: &Operation,
    link: &Value,
    path: &str,
    params: &[(String, String)],
    out: &mut Findings,
) {
    let Some(next) = linked(ops, link["operationId"].as_str().unwrap_or_default()) else {
        out.faults.push(format!(
            "a link of {} {} names no operation: {link}",
            op.method, op.path
        ));
        return;
    };
    let mut to = next.path.clone();
    for (name, expr) in link["parameters"].as_object().into_iter().flatten() {
        let from = expr
            .as_str()
            .unwrap_or_default()
            .trim_start_matches("$request.path.");
        let v = params
            .iter()
            .find(|(n, _)| n == from)
            .map(|(_, v)| v.as_str())
            .unwrap_or_default();
        to = to.replace(&format!("{{{name}}}"), &segment(v));
    }
    let auth = format!("Bearer {TOKEN}");
    let l = client
        .request(&next.method, &to, &[("Authorization", &auth)], &[])
        .expect("answers");
    out.links += 1;
    out.sent += 1;
    if l.status != 200 {
        out.faults.push(format!(
            "the link {} {to} after {} {path}: {}",
            next.method, op.method, l.status
        ));
    }
}

#[test]
fn a_client_generated_from_the_openapi_document_finds_every_answer_documented() {
    let dir = tempfile::tempdir().unwrap();
    let scenes = scenes();
    let mut known = Known {
        rooms: Vec::new(),
        queries: Vec::new(),
    };
    for q in scenes.iter().flat_map(|s| s.queries.iter().take(2)) {
        known.queries.push(query_json(&q.image, true, json!({})));
        known
            .queries
            .push(serde_json::to_value(airloc_serve::api::ImageJson::compact(&q.image)).unwrap());
    }
    let cases: usize = std::env::var("AIRLOC_OPENAPI_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(400);
    // Without SuperPoint (photos refused), then with it (photos decoded), each its own seed.
    for (superpoint, seed) in [
        (false, 0x9E37_79B9_7F4A_7C15),
        (true, 0xD1B5_4A32_D192_ED03),
    ] {
        // A database of its own: the client deletes rooms it finds.
        let path = dir.path().join(format!("db-{superpoint}.safetensors"));
        write_db(&scenes, &path);
        let run = start(vec![path], options(), superpoint);
        known.rooms.clear();
        for b in run
            .get("/v1/buildings")
            .json()
            .as_array()
            .into_iter()
            .flatten()
        {
            for r in b["rooms"].as_array().into_iter().flatten() {
                let name = |v: &Value| v.as_str().unwrap_or_default().to_string();
                known.rooms.push((name(&b["building"]), name(&r["name"])));
            }
        }
        assert!(!known.rooms.is_empty());
        let start_at = Instant::now();
        let f = drive(&run, &known, cases, Duration::from_secs(60), seed);
        eprintln!(
            "SuperPoint {superpoint}: {} requests ({} by links) in {:.1} s; answers by status: {:?}",
            f.sent,
            f.links,
            start_at.elapsed().as_secs_f64(),
            f.by_status
        );
        assert!(
            f.faults.is_empty(),
            "{} answers the document does not describe:\n{}",
            f.faults.len(),
            f.faults.join("\n")
        );
        assert!(
            f.links > 0,
            "no link was followed: a created room must lead to its deletion"
        );
        assert_eq!(
            run.get("/health/live").status,
            200,
            "the service is alive after the client"
        );
    }
}
