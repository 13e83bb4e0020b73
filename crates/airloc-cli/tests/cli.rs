//! The `airloc` binary end to end on reloc110-mini: db build, db info, locate, eval, and the
//! errors (non-zero exit, a message naming the file or field, nothing already written lost).

use std::path::PathBuf;
mod common;
use common::{airloc, failed, text};

fn parity(name: &str) -> String {
    airloc_testkit::parity().join(name).display().to_string()
}

fn reloc() -> PathBuf {
    airloc_testkit::reloc_mini()
}

/// The fixture's scenes.
fn scenes() -> Vec<String> {
    common::scenes_of(&reloc())
}

/// `db build` of every fixture building at K = 1 into `out`.
fn db_build<'a>(data: &'a str, netvlad: &'a str, out: &'a str) -> [&'a str; 10] {
    [
        "db",
        "build",
        "--data",
        data,
        "--k",
        "1",
        "--netvlad",
        netvlad,
        "--out",
        out,
    ]
}

/// `eval` of appearance alone on `data`.
fn eval_appearance<'a>(data: &'a str, netvlad: &'a str) -> [&'a str; 7] {
    [
        "eval",
        "--data",
        data,
        "--method",
        "appearance",
        "--netvlad",
        netvlad,
    ]
}

#[test]
fn build_a_database_then_locate_a_query_from_its_files() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("mini.safetensors");
    let data = reloc().display().to_string();
    let scene = scenes().pop().expect("a scene");
    let (nv, geo) = (parity("netvlad.pth"), parity("geometry_dataparallel.pth"));
    let o = airloc(&[
        "db",
        "build",
        "--data",
        &data,
        "--building",
        &scene,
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
    let o = airloc(&["db", "info", db.to_str().unwrap()]);
    assert!(
        o.status.success() && text(&o).contains(&scene),
        "{}",
        text(&o)
    );
    // Every room by building and name, the rooms left out and why, the weights by file.
    let saved = airloc_infer::RoomDatabase::load(&db, &airloc_model::Device::flex()).unwrap();
    let info = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        info.contains(&format!("netvlad {} ({nv})", saved.fingerprints.netvlad)),
        "{info}"
    );
    let b = &saved.scenes[0];
    for key in &b.rooms.keys {
        let line = format!("{scene:<20} {:<20}", b.room_name(key));
        assert!(info.lines().any(|l| l.starts_with(&line)), "{key}: {info}");
    }
    for (key, _) in &b.skipped {
        let left = info
            .lines()
            .find(|l| l.contains(&format!(" {} ", b.room_name(key))));
        assert!(
            left.is_some_and(|l| l.ends_with("left out: 4 objects or fewer")),
            "{key}: {info}"
        );
    }
    // Other weights than the database's: both files named, before any query is read.
    let mut changed = airloc_model::state::StateDict::load(&nv).unwrap();
    if let Some(e) = changed.tensors.values_mut().next() {
        e.data[0] += 1.0;
    }
    let other = dir.path().join("other.safetensors");
    changed.save_safetensors(&other).unwrap();
    let other = other.display().to_string();
    let o = airloc(&[
        "locate",
        "--db",
        db.to_str().unwrap(),
        "--netvlad",
        &other,
        "--points",
        "nowhere.pkl",
        "--mask",
        "nowhere.png",
    ]);
    let said = common::failed(&o, 1);
    assert!(
        said.contains(&format!("({nv})")) && said.contains(&format!("({other})")),
        "{said}"
    );

    // A room the database kept: its image 0 is located in it.
    let (dataset, key) = (
        &saved.scenes[0].dataset,
        saved.scenes[0].rooms.keys[0].clone(),
    );
    let name = key
        .strip_prefix(&format!("{dataset}_{scene}_"))
        .expect("room keys are <dataset>_<scene>_<room>");
    let room = reloc().join(format!("database_raw/{dataset}/{scene}/rooms/{name}"));
    let (pts, mask) = (
        room.join("points/0.pkl"),
        room.join("raw_data/0_instance-seg.png"),
    );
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
    assert!(o.status.success(), "{}", text(&o));
    // `--json -`: standard output carries the JSON and nothing else.
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["ranked"][0]["room"], key.as_str());

    // Other weights than the database's: refused, naming the database.
    let o = airloc(&[
        "locate",
        "--db",
        db.to_str().unwrap(),
        "--points",
        pts.to_str().unwrap(),
        "--mask",
        mask.to_str().unwrap(),
        "--netvlad",
        &parity("netvlad.pth"),
        "--geometry",
        &parity("geometry_small.pth"),
    ]);
    failed(&o, 1);
    assert!(
        text(&o).contains("mini.safetensors") && text(&o).contains("geometry weights"),
        "{}",
        text(&o)
    );

    // A failed build leaves the database that was there.
    let before = std::fs::read(&db).unwrap();
    let o = airloc(&[
        "db",
        "build",
        "--data",
        &data,
        "--building",
        &scene,
        "--k",
        "9",
        "--netvlad",
        &nv,
        "--out",
        db.to_str().unwrap(),
    ]);
    failed(&o, 1);
    assert!(
        text(&o).contains("a database of K = 9 needs images 0..8")
            && text(&o).contains("is missing"),
        "{}",
        text(&o)
    );
    assert_eq!(std::fs::read(&db).unwrap(), before);
}

#[test]
fn eval_writes_json_and_a_plot() {
    let dir = tempfile::tempdir().unwrap();
    let (json, png) = (dir.path().join("r.json"), dir.path().join("pr.png"));
    let predictions = dir.path().join("p.json");
    let o = airloc(&[
        "eval",
        "--data",
        &reloc().display().to_string(),
        "--k",
        "1,2",
        "--method",
        "airloc,appearance,netvlad,netvlad-mean",
        "--netvlad",
        &parity("netvlad.pth"),
        "--geometry",
        &parity("geometry_dataparallel.pth"),
        "--t-diff",
        "0.05,0.1",
        "--json",
        json.to_str().unwrap(),
        "--plot",
        png.to_str().unwrap(),
        "--predictions",
        predictions.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let out = text(&o);
    assert!(
        out.contains("Accuracy (%) [95 % interval], as Table I") && out.contains("as Table V"),
        "{out}"
    );
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let rows = v["results"].as_array().unwrap();
    // airloc at 2 T_diff values, three other methods, two K.
    assert_eq!(rows.len(), (2 + 3) * 2);
    for key in [
        "method",
        "k",
        "t_diff",
        "w",
        "queries",
        "skipped",
        "used_geometry",
        "accuracy",
        "accuracy_interval",
        "pr_auc",
        "f1",
        "precision",
        "recall",
    ] {
        assert!(rows[0].get(key).is_some(), "{key}");
    }
    for key in ["node_encoding", "appearance", "geometry", "overall"] {
        assert!(v["timing_ms_per_query"][key].as_f64().unwrap() >= 0.0);
    }
    // What produced it: version, weights files with their SHA-256, device, scope; and each
    // row's whole PR curve (201 thresholds), so the plot can be redrawn from the JSON.
    assert_eq!(v["airloc_version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(v["schema_version"], 1);
    let sha = v["netvlad"]["sha256"].as_str().unwrap();
    assert!(
        sha.len() == 64 && sha.chars().all(|c| c.is_ascii_hexdigit()),
        "{sha}"
    );
    assert!(
        v["netvlad"]["path"]
            .as_str()
            .unwrap()
            .ends_with("netvlad.pth")
    );
    assert!(v["geometry"]["sha256"].is_string() && v["gcn"].is_null());
    assert!(
        v["device"] == "flex (CPU)" && v["scope"] == "all",
        "{}",
        v["device"]
    );
    assert_eq!(rows[0]["curve"]["points"].as_array().unwrap().len(), 201);
    let png = std::fs::read(&png).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    // Beside it: each plot the report has data for, as PNG and SVG, titled with what it shows.
    for name in ["pr", "accuracy_k", "t_diff", "confusion"] {
        let png = std::fs::read(dir.path().join(format!("{name}.png"))).unwrap();
        assert_eq!(&png[1..4], b"PNG", "{name}");
        let svg = std::fs::read_to_string(dir.path().join(format!("{name}.svg"))).unwrap();
        assert!(
            svg.contains("<svg") && svg.contains("scope all"),
            "{name}.svg"
        );
    }
    assert!(!dir.path().join("w.png").exists(), "one w: no w sweep");
    // The predictions: one per query asked for each main row, agreeing with its accuracy; the
    // answer ranked first; a right answer is the query's room.
    let bytes = std::fs::read(&predictions).unwrap();
    // Floats as short as they were computed: 0.05, not 0.05000000074505806.
    let raw = String::from_utf8_lossy(&bytes);
    assert!(
        raw.contains("\"t_diff\": 0.05,") && !raw.contains("0.0500000"),
        "{raw:.400}"
    );
    let p: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
    assert_eq!(p["schema_version"], 1);
    let p = p["predictions"].as_array().unwrap();
    for r in rows
        .iter()
        .filter(|r| r["t_diff"].is_null() || r["t_diff"] == 0.05)
    {
        let mine: Vec<_> = p
            .iter()
            .filter(|q| q["method"] == r["method"] && q["k"] == r["k"])
            .collect();
        assert_eq!(
            mine.len() as u64,
            r["queries"].as_u64().unwrap(),
            "{}",
            r["method"]
        );
        let right = mine.iter().filter(|q| q["correct"] == true).count() as f64;
        let accuracy = r["accuracy"].as_f64().unwrap();
        assert!(
            (right / mine.len() as f64 - accuracy).abs() < 1e-12,
            "{}",
            r["method"]
        );
        let used = mine.iter().filter(|q| q["used_geometry"] == true).count() as u64;
        assert_eq!(used, r["used_geometry"].as_u64().unwrap());
        for q in mine {
            let ranked = q["ranked"].as_array().unwrap();
            assert_eq!(q["correct"] == true, ranked[0]["room"] == q["truth"], "{q}");
            assert!(!q["query"].as_array().unwrap().is_empty());
        }
    }
}

#[test]
fn unknown_scenes_and_bad_weights_fail_with_a_message() {
    let data = reloc().display().to_string();
    let o = airloc(&[
        "eval",
        "--data",
        &data,
        "--building",
        "NoSuchScene",
        "--method",
        "appearance",
        "--netvlad",
        &parity("netvlad.pth"),
    ]);
    failed(&o, 1);
    assert!(
        text(&o).contains("unknown building `NoSuchScene`") && text(&o).contains(&scenes()[0]),
        "{}",
        text(&o)
    );
    let o = airloc(&[
        "eval",
        "--data",
        &data,
        "--method",
        "airloc",
        "--netvlad",
        &parity("netvlad.pth"),
        "--geometry",
        &parity("netvlad.pth"),
    ]);
    failed(&o, 1);
    assert!(
        text(&o).contains("netvlad.pth") && text(&o).contains("this is a NetVLAD checkpoint"),
        "{}",
        text(&o)
    );
    let o = airloc(&[
        "eval",
        "--data",
        &data,
        "--method",
        "nearest",
        "--netvlad",
        &parity("netvlad.pth"),
    ]);
    // A value clap knows the choices of: exit status 2 and the list of methods.
    failed(&o, 2);
    assert!(
        text(&o).contains("invalid value 'nearest'") && text(&o).contains("netvlad-mean"),
        "{}",
        text(&o)
    );
}

/// An error names its cause once: weights that are not there, a dataset folder that is not there.
#[test]
fn an_error_says_its_cause_once() {
    let dir = tempfile::tempdir().unwrap();
    let data = reloc().display().to_string();
    let missing = dir.path().join("missing.pth").display().to_string();
    let o = airloc(&["eval", "--data", &data, "--netvlad", &missing]);
    let t = failed(&o, 1);
    assert!(t.contains(&missing), "{t}");
    assert_eq!(t.matches("no such file").count(), 1, "{t}");
    let nowhere = dir.path().join("nowhere").display().to_string();
    let o = airloc(&["train", "--data", &nowhere, "--building", "train00"]);
    let t = failed(&o, 1);
    assert!(t.contains(&nowhere), "{t}");
    assert_eq!(t.matches("os error 2").count(), 1, "{t}");
}

/// Mistakes in the command line exit 2 as clap's own do; output cut short by its reader ends
/// the process quietly (no panic, no exit 101).
#[test]
fn usage_mistakes_exit_2_and_a_closed_pipe_ends_quietly() {
    let nv = parity("netvlad.pth");
    let o = airloc(&[
        "locate",
        "--db",
        "x",
        "--netvlad",
        &nv,
        "--points",
        "a.pkl",
        "--points",
        "b.pkl",
        "--mask",
        "a.png",
    ]);
    let t = failed(&o, 2);
    // The message, under the usage of the command it was made in.
    assert!(t.contains("--points and --mask come in pairs"), "{t}");
    assert!(t.contains("Usage: airloc locate"), "{t}");
    let o = airloc(&["train"]);
    let t = failed(&o, 2);
    assert!(t.contains("--config") && t.contains("--data"), "{t}");
    let o = airloc(&["train", "--data", "D", "--split", "test"]);
    let t = failed(&o, 2);
    assert!(
        t.contains("test split") && t.contains("Usage: airloc train"),
        "{t}"
    );
    // A query is keypoints or a photo: the error names both.
    let o = airloc(&["locate", "--db", "x", "--netvlad", &nv, "--mask", "a.png"]);
    let t = failed(&o, 2);
    assert!(t.contains("--points") && t.contains("--image"), "{t}");
    let o = airloc(&[
        "eval",
        "--data",
        "D",
        "--netvlad",
        &nv,
        "--building",
        "a",
        "--split",
        "test",
    ]);
    failed(&o, 2);

    // The reader is gone before the first line is written: the reference, and the stages'
    // table of `bench` (which once panicked there).
    for args in [
        &["cli-reference"][..],
        &["bench", "--no-superpoint", "--seconds", "0"],
    ] {
        let (reader, writer) = std::io::pipe().unwrap();
        drop(reader);
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_airloc"))
            .args(args)
            .stdout(writer)
            .stderr(std::process::Stdio::piped())
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        #[cfg(unix)]
        {
            use std::os::unix::process::ExitStatusExt;
            assert_eq!(
                o.status.signal(),
                Some(libc_sigpipe()),
                "{args:?}: {:?}: {err}",
                o.status
            );
        }
    }
}

/// SIGPIPE's number on the Unix systems this runs on.
#[cfg(unix)]
fn libc_sigpipe() -> i32 {
    13
}

/// Without the `wgpu` feature `--device wgpu` says how to get it, exits non-zero, writes nothing.
#[cfg(not(feature = "wgpu"))]
#[test]
fn wgpu_without_the_feature_says_how_to_build_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("eval.json");
    let o = airloc(&[
        "eval",
        "--data",
        &reloc().display().to_string(),
        "--method",
        "appearance",
        "--netvlad",
        &parity("netvlad.pth"),
        "--device",
        "wgpu",
        "--json",
        &out.display().to_string(),
    ]);
    failed(&o, 1);
    assert!(
        text(&o).contains("device `wgpu`") && text(&o).contains("--features wgpu"),
        "{}",
        text(&o)
    );
    assert!(!out.exists());
    let o = airloc(&["parity", "--device", "wgpu"]);
    assert!(failed(&o, 1).contains("--features wgpu"), "{}", text(&o));
}

/// Without the `ndarray` feature `--device ndarray` says how to get it and exits non-zero.
#[cfg(not(feature = "ndarray"))]
#[test]
fn ndarray_without_the_feature_says_how_to_build_it() {
    let o = airloc(&["parity", "--device", "ndarray"]);
    failed(&o, 1);
    assert!(
        text(&o).contains("device `ndarray`") && text(&o).contains("--features ndarray"),
        "{}",
        text(&o)
    );
}

#[test]
fn the_quickstart_runs_end_to_end_and_reuses_its_work() {
    let dir = tempfile::tempdir().unwrap();
    let p = |s: &str| dir.path().join(s).display().to_string();
    let args = [
        "quickstart",
        "--size",
        "tiny",
        "--data",
        &p("world"),
        "--checkpoints",
        &p("ck"),
        "--results",
        &p("results"),
    ];
    let o = airloc(&args);
    assert!(o.status.success(), "{}", text(&o));
    let out = text(&o);
    assert!(
        out.contains("Accuracy (%) [95 % interval], as Table I") && out.contains("as Table VI"),
        "{out}"
    );
    let v: serde_json::Value = serde_json::from_slice(
        &std::fs::read(dir.path().join("results/quickstart-tiny.json")).unwrap(),
    )
    .unwrap();
    // What produced it, as `eval --json` says it: version, weights with their SHA-256.
    assert_eq!(v["schema_version"], 1);
    assert_eq!(v["airloc_version"], env!("CARGO_PKG_VERSION"));
    for w in ["netvlad", "geometry", "gcn"] {
        assert_eq!(
            v[w]["sha256"].as_str().map(str::len),
            Some(64),
            "{w}: {}",
            v[w]
        );
    }
    let methods: Vec<&str> = v["results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["method"].as_str().unwrap())
        .collect();
    for m in [
        "airloc",
        "appearance",
        "netvlad",
        "netvlad-mean",
        "gcn",
        "gcn-mean",
    ] {
        assert!(methods.contains(&m), "{m}");
    }
    // Every accuracy with its interval; airloc with geometry's gain over appearance; and the
    // comparison with the paper's rows.
    for r in v["results"].as_array().unwrap() {
        let (a, iv) = (r["accuracy"].as_f64().unwrap(), &r["accuracy_interval"]);
        let (lo, hi) = (iv[0].as_f64().unwrap(), iv[1].as_f64().unwrap());
        assert!(lo <= a && a <= hi, "{r}");
        assert_eq!(
            r["method"] == "airloc",
            r.get("gain_over_appearance").is_some(),
            "{r}"
        );
    }
    // The tiny world is not set beside Reloc110's rows: its 6 queries say nothing of them.
    assert!(
        out.contains("Beside the paper's Reloc110 accuracies: not shown")
            && out.contains("Geometry's gain: airloc minus appearance")
            && !out.contains("calibration: appearance"),
        "{out}"
    );
    // What it wrote is status, on stderr; the report alone on stdout.
    let (stdout, stderr) = (
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
    );
    assert!(
        !stdout.contains("wrote ") && !stdout.contains("generated "),
        "{stdout}"
    );
    assert!(
        stderr.contains("wrote ") && stderr.contains("quickstart-tiny.json"),
        "{stderr}"
    );
    for trained in ["geometry-tiny", "objects_gcn-tiny", "objects_netvlad-tiny"] {
        let f = dir.path().join("ck").join(trained).join("best.safetensors");
        assert!(f.is_file(), "{}", f.display());
    }
    assert!(
        out.contains("held-out buildings, object re-identification")
            && out.contains("appearance and whole-image NetVLAD use the k-means NetVLAD"),
        "{out}"
    );
    // A second run reuses the world, NetVLAD, both object encoders and the geometry module.
    let o = airloc(&args);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(text(&o).matches("reusing").count(), 5, "{}", text(&o));
}

/// A NaN in one database image's descriptors (the case a new user met: `eval` used to exit 0 and
/// score with NaN): `eval` exits non-zero naming the file, the field and the index, and the
/// JSON it was asked for is not written.
#[test]
fn a_nan_descriptor_stops_eval_naming_the_file() {
    use airloc_data::pickle_write::{Py, TensorOut, dumps};
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    common::copy_dir(&reloc(), &data);
    let scene = scenes().pop().expect("a scene");
    let dataset = airloc_data::reloc::dataset_of(&data, &scene).unwrap();
    let room = airloc_data::reloc::subdirs(
        &data
            .join("database_raw")
            .join(&dataset)
            .join(&scene)
            .join("rooms"),
    )
    .unwrap()
    .remove(0);
    let file = airloc_data::reloc::room_dir(&data, &dataset, &scene, &room).join("points/0.pkl");
    let mut descs = vec![0.1f32; 2 * 256];
    descs[257] = f32::NAN;
    std::fs::write(
        &file,
        dumps(
            &Py::Dict(vec![
                (
                    Py::Str("points".into()),
                    TensorOut::i64(&[1, 2, 3, 4], &[2, 2]),
                ),
                (
                    Py::Str("point_descs".into()),
                    TensorOut::f32(&descs, &[2, 256]),
                ),
            ]),
            4,
        ),
    )
    .unwrap();
    let json = dir.path().join("report.json");
    let o = airloc(&[
        "eval",
        "--data",
        &data.display().to_string(),
        "--building",
        &scene,
        "--netvlad",
        &parity("netvlad.pth"),
        "--json",
        &json.display().to_string(),
    ]);
    let t = failed(&o, 1);
    assert!(
        t.contains("points/0.pkl") && t.contains("`point_descs`") && t.contains("index 257"),
        "{t}"
    );
    assert!(!json.exists(), "nothing is written for a failed evaluation");
}

/// docs/reloc110.md's commands, as written there, on the fixture: its variables set as its
/// comments say, the parity fixture's checkpoints under the release's file names. Each step's
/// outputs are checked; `AIRLOC_RECIPE_TIMES=1` prints each command's time (the doc's table).
#[test]
fn the_reloc110_recipe_runs_on_the_fixture() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let doc = std::fs::read_to_string(root.join("docs/reloc110.md")).unwrap();
    let block = doc
        .split("```sh\n")
        .nth(1)
        .and_then(|b| b.split("```").next())
        .expect("docs/reloc110.md has a ```sh block");
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("reloc110");
    common::copy_dir(&reloc(), &data);
    let w = dir.path().join("release");
    std::fs::create_dir_all(&w).unwrap();
    for (ours, release) in [
        ("netvlad.pth", "netvlad_model.pth"),
        ("geometry_dataparallel.pth", "airloc_geometry_model.pth"),
        ("gcn_small.pth", "gcn_model.pth"),
    ] {
        std::fs::copy(parity(ours), w.join(release)).unwrap();
    }
    let out = dir.path().join("out");
    let mut scenes = scenes();
    scenes.sort();
    let fixture_vars: Vec<(String, String)> = vec![
        ("R".into(), data.display().to_string()),
        ("W".into(), w.display().to_string()),
        ("TEST".into(), format!("--building {}", scenes.join(","))),
        (
            "TRAIN".into(),
            format!(
                "--building {} --val-building {} --epochs 2",
                scenes[1], scenes[0]
            ),
        ),
        ("K".into(), "1,2,3".into()),
        ("OUT".into(), out.display().to_string()),
        (
            "CAL".into(),
            format!("--building {} --distractors {}", scenes[0], scenes[1]),
        ),
    ];
    // The block's variables are the ones the test sets; its commands, with continuations joined.
    let mut names = Vec::new();
    let mut commands = Vec::new();
    let mut pending = String::new();
    for line in block.lines() {
        let code = line.split(" #").next().unwrap_or("").trim_end();
        let code = if code.trim_start().starts_with('#') {
            ""
        } else {
            code
        };
        if let Some((name, _)) = code.split_once('=')
            && !code.starts_with("airloc")
            && pending.is_empty()
        {
            names.push(name.to_string());
            continue;
        }
        if code.is_empty() {
            continue;
        }
        pending.push_str(code.trim_end_matches('\\'));
        pending.push(' ');
        if !code.ends_with('\\') {
            commands.push(std::mem::take(&mut pending));
        }
    }
    let mut set: Vec<String> = fixture_vars.iter().map(|(n, _)| n.clone()).collect();
    set.sort();
    names.sort();
    assert_eq!(names, set, "the recipe's variables");
    assert!(commands.len() >= 6, "{commands:?}");
    let times = std::env::var_os("AIRLOC_RECIPE_TIMES").is_some();
    for c in &commands {
        let mut c = c.clone();
        for (n, v) in &fixture_vars {
            c = c.replace(&format!("${n}"), v);
        }
        let args: Vec<&str> = c.split_whitespace().collect();
        assert_eq!(args[0], "airloc", "{c}");
        let start = std::time::Instant::now();
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_airloc"))
            .args(&args[1..])
            .current_dir(&root)
            .output()
            .unwrap();
        assert!(o.status.success(), "{c}: {}", text(&o));
        if times {
            eprintln!(
                "| `{}` | {:.2} s |",
                args[..3].join(" "),
                start.elapsed().as_secs_f64()
            );
        }
    }
    // What the steps made: both tables' JSON with every K, a PR plot, the trained module, its
    // ensemble, and a database of the test buildings.
    for json in ["release.json", "trained.json"] {
        let v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join(json)).unwrap()).unwrap();
        let rows = v["results"].as_array().unwrap();
        for k in [1, 2, 3] {
            assert!(rows.iter().any(|r| r["k"] == k), "{json}: K = {k}");
        }
        for r in rows {
            let a = r["accuracy"].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&a), "{json}: {r}");
        }
    }
    assert_eq!(
        &std::fs::read(out.join("release_pr.png")).unwrap()[1..4],
        b"PNG"
    );
    assert!(out.join("geometry/best.bpk").is_file());
    assert!(out.join("geometry_recommended/best.bpk").is_file());
    assert!(out.join("calibration.json").is_file());
    assert!(out.join("geometry/ensemble.toml").is_file());
    let info = airloc(&["db", "info", out.join("test.safetensors").to_str().unwrap()]);
    for s in &scenes {
        assert!(text(&info).contains(s.as_str()), "{}", text(&info));
    }
    let kept = format!("calibration: fitted on {} for", scenes[0]);
    assert!(text(&info).contains(&kept), "{}", text(&info));
}

/// Every output is checked before the work starts: a folder, a missing folder or a wrong
/// extension is a usage mistake (exit 2) that names the flag, with nothing printed or written;
/// `-` takes standard output wherever a JSON output is written, which then carries it alone.
#[test]
fn outputs_are_checked_before_the_work_and_dash_is_standard_output() {
    let dir = tempfile::tempdir().unwrap();
    let data = reloc().display().to_string();
    let nv = parity("netvlad.pth");
    let d = dir.path().display().to_string();
    let at = |name: &str| dir.path().join(name).display().to_string();
    std::fs::write(dir.path().join("report.txt"), "a file").unwrap();
    let eval = |extra: &[&str]| {
        let mut args = vec!["eval", "--data", &data, "--netvlad", &nv, "--k", "1"];
        args.extend_from_slice(extra);
        airloc(&args)
    };
    for (extra, flag) in [
        (vec!["--json", d.as_str()], "--json"),
        (vec!["--predictions", d.as_str()], "--predictions"),
        (vec!["--json", &at("report.txt/r.json")], "--json"),
        (vec!["--plot", &at("pr.jpg")], "--plot"),
        (vec!["--plot", "-"], "--plot"),
        (vec!["--json", "-", "--predictions", "-"], "--predictions"),
    ] {
        let o = eval(&extra);
        let t = failed(&o, 2);
        assert!(t.contains(flag), "{extra:?}: {t}");
        assert!(o.stdout.is_empty(), "{extra:?} printed: {t}");
    }
    let o = airloc(&db_build(&data, &nv, &at("db.txt")));
    assert!(failed(&o, 2).contains(".safetensors"));
    // Nothing written beside the file the test made.
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        1,
        "nothing written"
    );

    // `--predictions -`: the predictions alone on standard output, the JSON report in its file.
    let report = at("report.json");
    let o = eval(&["--predictions", "-", "--json", &report]);
    assert!(o.status.success(), "{}", text(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap_or_else(|e| {
        panic!(
            "standard output is not the predictions alone: {e}: {}",
            text(&o)
        )
    });
    assert!(
        v["predictions"].as_array().is_some_and(|p| !p.is_empty()),
        "{v}"
    );
    assert!(std::path::Path::new(&report).is_file());
}

/// Every output keeps the umask's mode, the atomically written ones (JSON, PNG, SVG, databases,
/// the world and its caches) as much as the checkpoints: 0644 under umask 022, so that a
/// database one user builds another can serve; 0600 under 077.
#[cfg(unix)]
#[test]
fn outputs_keep_the_umasks_mode() {
    use std::os::unix::fs::PermissionsExt;
    let (data, nv) = (reloc().display().to_string(), parity("netvlad.pth"));
    for (umask, mode) in [("022", 0o644), ("077", 0o600)] {
        let dir = tempfile::tempdir().unwrap();
        let d = |name: &str| dir.path().join(name).display().to_string();
        let with_umask = |args: &[&str]| {
            let o = std::process::Command::new("sh")
                .arg("-c")
                .arg(format!("umask {umask} && exec \"$0\" \"$@\""))
                .arg(env!("CARGO_BIN_EXE_airloc"))
                .args(args)
                .output()
                .unwrap();
            assert!(o.status.success(), "umask {umask} {args:?}: {}", text(&o));
        };
        with_umask(&[
            "dataset",
            "generate",
            "--size",
            "tiny",
            "--out",
            &d("world"),
        ]);
        let (db, json, plot) = (d("db.safetensors"), d("e.json"), d("e.png"));
        with_umask(&db_build(&data, &nv, &db));
        let eval = eval_appearance(&data, &nv);
        with_umask(&[&eval[..], &["--json", &json, "--plot", &plot]].concat());
        let mut files = Vec::new();
        let mut dirs = vec![dir.path().to_path_buf()];
        while let Some(p) = dirs.pop() {
            for e in std::fs::read_dir(&p).unwrap().flatten() {
                match e.file_type().unwrap().is_dir() {
                    true => dirs.push(e.path()),
                    false => files.push(e.path()),
                }
            }
        }
        assert!(files.len() >= 6, "{files:?}");
        for f in files {
            let m = std::fs::metadata(&f).unwrap().permissions().mode() & 0o777;
            assert_eq!(m, mode, "umask {umask}: {} is {m:o}", f.display());
        }
    }
}

/// Status lines (what was written, how long it took) go to stderr, and `-q` silences them:
/// standard output carries results alone, so `eval > table.txt` holds the tables only.
#[test]
fn status_goes_to_stderr_and_quiet_silences_it() {
    let dir = tempfile::tempdir().unwrap();
    let (data, nv) = (reloc().display().to_string(), parity("netvlad.pth"));
    let d = |name: &str| dir.path().join(name).display().to_string();
    let streams = |o: &std::process::Output| {
        assert!(o.status.success(), "{}", text(o));
        let s = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
        (s(&o.stdout), s(&o.stderr))
    };
    let build = |out: &str, quiet: bool| {
        let mut args = db_build(&data, &nv, out).to_vec();
        if quiet {
            args.push("-q");
        }
        streams(&airloc(&args))
    };
    let (out, err) = build(&d("a.safetensors"), false);
    assert!(out.is_empty() && err.contains("built"), "{out} | {err}");
    assert_eq!(
        build(&d("b.safetensors"), true),
        (String::new(), String::new())
    );
    let json = d("e.json");
    let eval = eval_appearance(&data, &nv);
    let (out, err) = streams(&airloc(&[&eval[..], &["--json", &json]].concat()));
    assert!(
        out.contains("Accuracy") && !out.contains("wrote") && !out.contains("evaluated in"),
        "{out}"
    );
    assert!(
        err.contains("wrote") && err.contains("evaluated in"),
        "{err}"
    );
    let (out, err) = streams(&airloc(&[&eval[..], &["--json", &json, "-q"]].concat()));
    assert!(out.contains("Accuracy") && err.is_empty(), "{out} | {err}");
}

/// The quickstart never writes its world beside a dataset it did not make: a folder holding a
/// dataset (here the fixture) is refused by name, before anything is written into it.
#[test]
fn the_quickstart_refuses_a_folder_it_did_not_make() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("reloc110");
    common::copy_dir(&reloc(), &data);
    let before = std::fs::read_dir(&data).unwrap().count();
    let (ck, res) = (dir.path().join("ck"), dir.path().join("res"));
    let o = airloc(&[
        "quickstart",
        "--size",
        "tiny",
        "--data",
        data.to_str().unwrap(),
        "--checkpoints",
        ck.to_str().unwrap(),
        "--results",
        res.to_str().unwrap(),
    ]);
    let t = failed(&o, 1);
    assert!(
        t.contains(data.to_str().unwrap()) && t.contains("world.json"),
        "{t}"
    );
    assert_eq!(std::fs::read_dir(&data).unwrap().count(), before);
    assert!(!data.join("world.json").exists() && !ck.exists());
}
