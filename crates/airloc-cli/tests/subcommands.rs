//! Every `airloc` subcommand not covered by cli.rs or photo.rs, end to end on a tiny generated
//! world or the fixtures, with its outputs checked: files written and readable, values finite
//! and in range, exports loaded back.

use airloc_model::Checkpoint;
use std::path::{Path, PathBuf};
mod common;
use common::{airloc, config, failed, text};

use airloc_data::scene::SceneData;
use airloc_model::state::StateDict;
use airloc_model::{Device, Geometry, NetVlad};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn ok(args: &[&str]) -> String {
    let o = airloc(args);
    assert!(o.status.success(), "airloc {args:?}: {}", text(&o));
    text(&o)
}

/// The tiny world (1 training, 1 held-out building of 3 rooms) in `dir/world`.
fn tiny_world(dir: &Path) -> PathBuf {
    let world = dir.join("world");
    let out = ok(&[
        "dataset",
        "generate",
        "--out",
        s(&world),
        "--size",
        "tiny",
        "--seed",
        "3",
    ]);
    assert!(
        out.contains("train00") || world.join("database_raw").is_dir(),
        "{out}"
    );
    world
}

/// `airloc netvlad init` on the tiny world's training building, to `dir/nv.bpk`.
fn kmeans_netvlad(dir: &Path, world: &Path) -> PathBuf {
    let nv = dir.join("nv.bpk");
    ok(&[
        "netvlad",
        "init",
        "--data",
        s(world),
        "--building",
        "train00",
        "--k",
        "3",
        "--samples",
        "3000",
        "--out",
        s(&nv),
    ]);
    nv
}

/// Every value of every tensor of a checkpoint is finite.
fn all_finite(path: &Path) -> usize {
    let state = StateDict::load(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    for (k, e) in &state.tensors {
        assert!(
            e.data.iter().all(|v| v.is_finite()),
            "{}: `{k}` holds a non-finite value",
            path.display()
        );
    }
    state.tensors.len()
}

/// The numbers of a CSV log's column `name` (after its header).
fn column(log: &Path, name: &str) -> Vec<f64> {
    let text = std::fs::read_to_string(log).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let i = header
        .iter()
        .position(|h| *h == name)
        .unwrap_or_else(|| panic!("{}: no column `{name}` in {header:?}", log.display()));
    lines
        .map(|l| l.split(',').nth(i).unwrap().parse::<f64>().unwrap())
        .collect()
}

#[test]
fn dataset_generate_import_and_stats_agree() {
    let dir = tempfile::tempdir().unwrap();
    let world = tiny_world(dir.path());
    for scene in ["train00", "test00"] {
        let cache = world.join("cache").join(format!("{scene}.safetensors"));
        let loaded = SceneData::load_cache(&cache).unwrap();
        let raw = SceneData::read_release(&world, scene).unwrap();
        assert_eq!(loaded.rooms.len(), 3, "{scene}: 3 rooms");
        assert_eq!(
            loaded, raw,
            "{scene}: the cache against the files written beside it"
        );
    }
    let stats = ok(&["dataset", "stats", "--data", s(&world)]);
    assert!(
        stats.contains("train00") && stats.contains("test00"),
        "{stats}"
    );

    // The release's layout (the mini fixture) into a cache elsewhere: the cache reads back as
    // the raw files do, and `stats` says the same of both.
    let mini = airloc_testkit::reloc_mini();
    let cache = dir.path().join("mini-cache");
    ok(&["dataset", "import", "--data", s(&mini), "--out", s(&cache)]);
    let scenes = common::scenes_of(&mini);
    assert!(!scenes.is_empty());
    for scene in &scenes {
        let cached = SceneData::load_cache(&cache.join(format!("{scene}.safetensors"))).unwrap();
        let raw = SceneData::read_release(&mini, scene).unwrap();
        assert!(!raw.rooms.is_empty() && !raw.queries.is_empty(), "{scene}");
        // Every room, image, object, keypoint and descriptor, value for value.
        assert_eq!(
            cached, raw,
            "{scene}: the cache against the release's files"
        );
    }
    // The same table but for the load times.
    let table = |data: &Path| -> Vec<String> {
        ok(&["dataset", "stats", "--data", s(data)])
            .lines()
            .map(|l| l.split("(loaded in").next().unwrap().trim_end().to_string())
            .collect()
    };
    let of_raw = table(&mini);
    // A row per scene in the counts, and in the layout signal's table with the pooled row.
    for scene in scenes.iter().map(String::as_str).chain(["all"]) {
        let rows = of_raw
            .iter()
            .filter(|l| l.starts_with(&format!("{scene} ")))
            .count();
        assert_eq!(
            rows,
            if scene == "all" { 1 } else { 2 },
            "{scene}: {of_raw:?}"
        );
    }
    assert!(
        of_raw.iter().any(|l| l.starts_with("Layout signal")),
        "{of_raw:?}"
    );
    assert_eq!(of_raw, table(&cache));
}

#[test]
fn netvlad_init_checkpoint_info_and_convert_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let world = tiny_world(dir.path());
    let nv = kmeans_netvlad(dir.path(), &world);
    assert_eq!(all_finite(&nv), 3, "centroids, conv weight and bias");
    let info = ok(&["checkpoint", "info", s(&nv)]);
    assert!(info.contains("netvlad.centroids\t[32, 256]"), "{info}");
    assert!(info.starts_with("kind: netvlad (tagged)"), "{info}");
    // The release's files carry no tag: their keys name the module.
    let parity = airloc_testkit::parity();
    for (file, kind) in [
        ("geometry_small.pth", "geometry"),
        ("gcn_small.pth", "gcn"),
        ("superpoint_dataparallel.pth", "superpoint"),
    ] {
        let info = ok(&["checkpoint", "info", s(&parity.join(file))]);
        assert!(
            info.starts_with(&format!("kind: {kind} (by its keys)")),
            "{file}: {info}"
        );
    }

    // Ours to safetensors, and the release's .pth to safetensors: same encodings after.
    let d = Device::flex();
    let descs: Vec<f32> = (0..40 * 256)
        .map(|i| ((i * 7919) % 97) as f32 / 97.0 - 0.5)
        .collect();
    let objects = [&descs[..10 * 256], &descs[10 * 256..]];
    let pth = airloc_testkit::parity().join("netvlad.pth");
    let outputs = [
        ("converted.safetensors", vec![]),
        ("converted.pth", vec!["--data-parallel"]),
        ("converted.bin", vec!["--to", "pth"]),
    ];
    for (source, (name, flags)) in [nv.clone(), pth.clone(), pth].into_iter().zip(outputs) {
        let out = dir.path().join(name);
        let mut args = vec![
            "checkpoint",
            "convert",
            "--kind",
            "netvlad",
            s(&source),
            s(&out),
        ];
        args.extend(flags);
        ok(&args);
        let a = NetVlad::load(&source, &d).unwrap();
        let b = NetVlad::load(&out, &d).unwrap();
        let (ea, eb) = (
            airloc_model::nn::to_vec(a.encode(&objects, &d).unwrap()),
            airloc_model::nn::to_vec(b.encode(&objects, &d).unwrap()),
        );
        assert_eq!(ea.len(), 2 * 8192);
        assert_eq!(
            airloc_model::parity::max_abs_diff(&ea, &eb),
            0.0,
            "{}",
            source.display()
        );
    }
    // A checkpoint of another module is refused, naming the file.
    let o = airloc(&[
        "checkpoint",
        "convert",
        "--kind",
        "geometry",
        s(&nv),
        s(&dir.path().join("no.safetensors")),
    ]);
    assert!(failed(&o, 1).contains("nv.bpk"), "{}", text(&o));
    assert!(!dir.path().join("no.safetensors").exists());
}

/// Without `--val-scenes`, the last of the training buildings is held out for validation and
/// said so; `--no-val` trains on all and validates on none.
#[test]
fn train_holds_out_a_training_building_for_validation() {
    let dir = tempfile::tempdir().unwrap();
    let world = tiny_world(dir.path());
    let nv = kmeans_netvlad(dir.path(), &world);
    // The synthetic configuration without its validation buildings.
    let cfg = dir.path().join("no_val.toml");
    let toml = std::fs::read_to_string(config("train_geometry_synthetic.toml")).unwrap();
    let kept: Vec<&str> = toml
        .lines()
        .filter(|l| !l.starts_with("val_buildings"))
        .collect();
    std::fs::write(&cfg, kept.join("\n")).unwrap();
    let run = |out: &str, extra: &[&str]| {
        let out = dir.path().join(out);
        let mut args = vec![
            "train",
            "--config",
            s(&cfg),
            "--data",
            s(&world),
            "--building",
            "train00,test00",
            "--netvlad",
            s(&nv),
            "--epochs",
            "1",
            "--out",
            s(&out),
        ];
        args.extend_from_slice(extra);
        let o = airloc(&args);
        assert!(o.status.success(), "{}", text(&o));
        // The log's val_loss cells (empty without validation).
        let log = std::fs::read_to_string(out.join("log.csv")).unwrap();
        let mut lines = log.lines();
        let i = lines
            .next()
            .unwrap()
            .split(',')
            .position(|h| h == "val_loss")
            .unwrap();
        let cells: Vec<String> = lines
            .map(|l| l.split(',').nth(i).unwrap().to_string())
            .collect();
        (text(&o), cells)
    };
    let (said, val) = run("held", &[]);
    assert!(
        said.contains("validating on training building test00, held out of training"),
        "{said}"
    );
    assert!(
        val.len() == 1 && val[0].parse::<f64>().is_ok_and(f64::is_finite),
        "{val:?}"
    );
    let (said, val) = run("all", &["--no-val"]);
    assert!(!said.contains("validating on"), "{said}");
    assert!(
        val.len() == 1 && val.iter().all(|v| v.is_empty()),
        "no validation: {val:?}"
    );
}

/// `--recipe` trains with a named recipe on any dataset (here the release's layout, not the
/// synthetic world), and a run whose loss ends at the constant embedding's says it collapsed.
#[test]
fn train_recipes_by_name_on_the_releases_layout() {
    let dir = tempfile::tempdir().unwrap();
    let data = airloc_testkit::reloc_mini();
    let buildings = common::scenes_of(&data);
    assert!(buildings.len() >= 2, "{buildings:?}");
    let run = |recipe: &str| {
        let out = dir.path().join(recipe);
        let said = ok(&[
            "train",
            "--recipe",
            recipe,
            "--data",
            s(&data),
            "--building",
            &buildings[0],
            "--val-building",
            &buildings[1],
            "--epochs",
            "1",
            "--out",
            s(&out),
        ]);
        let dict = StateDict::load(&out.join("best.bpk")).unwrap();
        let widths = dict
            .metadata
            .get("airloc.config")
            .cloned()
            .unwrap_or_default();
        let loss = column(&out.join("log.csv"), "train_loss")[0];
        (said, widths, loss)
    };
    let (said, widths, loss) = run("recommended");
    assert!(
        widths.contains("\"hidden_dim\":128") && widths.contains("\"nout\":256"),
        "{widths}"
    );
    // Said either way: collapsed exactly when the loss sits at 0.8 (the release's margins).
    let at_constant = (loss - 0.8).abs() < airloc_train::geometry::COLLAPSE_TOLERANCE;
    assert_eq!(
        said.contains("the run ended collapsed"),
        at_constant,
        "loss {loss}: {said}"
    );
    let (_, widths, _) = run("release");
    assert!(
        widths.contains("\"hidden_dim\":512") && widths.contains("\"nout\":1024"),
        "{widths}"
    );
    let o = airloc(&["train", "--recipe", "recommended", "--config", "x.toml"]);
    failed(&o, 2);
}

#[test]
fn train_and_train_objects_write_checkpoints_that_load() {
    let dir = tempfile::tempdir().unwrap();
    let world = tiny_world(dir.path());
    let nv = kmeans_netvlad(dir.path(), &world);

    // The geometry module, at the synthetic configuration's widths, 2 epochs.
    let geo = dir.path().join("geometry");
    let out = ok(&[
        "train",
        "--config",
        s(&config("train_geometry_synthetic.toml")),
        "--data",
        s(&world),
        "--building",
        "train00",
        "--val-building",
        "val00",
        "--netvlad",
        s(&nv),
        "--epochs",
        "2",
        "--out",
        s(&geo),
    ]);
    assert!(out.contains("trained 2 epochs"), "{out}");
    // The ensemble chosen on validation: one of the paper's sweeps, at least as good there as
    // the paper's, and reported by eval beside the main one.
    let chosen = airloc_train::geometry::ChosenEnsemble::read(&geo.join("ensemble.toml")).unwrap();
    assert!(
        out.contains("ensemble chosen on validation: T_diff"),
        "{out}"
    );
    assert!(airloc_infer::paper::ensemble_grid().contains(&chosen.ensemble));
    assert!(
        chosen.val_accuracy >= chosen.paper_val_accuracy,
        "{chosen:?}"
    );
    assert_eq!(chosen.val_scenes, vec!["val00"]);
    assert!(chosen.val_queries > 0);
    let eval = ok(&[
        "eval",
        "--data",
        s(&world),
        "--building",
        "test00",
        "--netvlad",
        s(&nv),
        "--geometry",
        s(&geo.join("best.bpk")),
        "--method",
        "airloc",
        "--ensemble",
        s(&geo.join("ensemble.toml")),
    ]);
    assert!(
        eval.contains("airloc with the ensemble chosen on validation")
            && eval.contains("K=1: chosen "),
        "{eval}"
    );
    let o = airloc(&[
        "eval",
        "--data",
        s(&world),
        "--netvlad",
        s(&nv),
        "--ensemble",
        s(&geo.join("log.csv")),
    ]);
    assert!(
        failed(&o, 1).contains("log.csv: not an ensemble chosen on validation"),
        "{}",
        text(&o)
    );
    // The output is a pipe, not a terminal: one line per epoch still, as under `> log 2>&1`.
    let epochs = |out: &str| out.lines().filter(|l| l.starts_with("epoch ")).count();
    assert_eq!(epochs(&out), 2, "{out}");
    let log = geo.join("log.csv");
    for name in ["train_loss", "val_loss"] {
        let v = column(&log, name);
        assert_eq!(v.len(), 2, "{name}: one row per epoch");
        assert!(
            v.iter().all(|x| x.is_finite() && *x >= 0.0),
            "{name}: {v:?}"
        );
    }
    assert!(all_finite(&geo.join("best.bpk")) > 10);
    let d = Device::flex();
    let g = Geometry::load(geo.join("best.bpk"), &d).unwrap();
    let exported = std::fs::read_dir(&geo)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .expect("an export with the release's keys");
    let h = Geometry::load(&exported, &d).unwrap();
    let feats: Vec<f32> = (0..6 * 12).map(|i| (i % 13) as f32 * 3.0 + 1.0).collect();
    let room = [&feats[..]];
    let (a, b) = (
        airloc_model::nn::to_vec(g.embed_rooms(&room, &d).unwrap()),
        airloc_model::nn::to_vec(h.embed_rooms(&room, &d).unwrap()),
    );
    assert_eq!(airloc_model::parity::max_abs_diff(&a, &b), 0.0);
    let norm: f32 = a.iter().map(|v| v * v).sum::<f32>().sqrt();
    assert!(
        (norm - 1.0).abs() < 1e-4,
        "a room embedding is a unit vector: {norm}"
    );

    // The GCN object encoder, at the synthetic configuration's widths, 1 epoch.
    let gcn = dir.path().join("gcn");
    let out = ok(&[
        "train",
        "objects",
        "--config",
        s(&config("train_objects_synthetic.toml")),
        "--encoder",
        "gcn",
        "--data",
        s(&world),
        "--building",
        "train00",
        "--val-building",
        "test00",
        "--epochs",
        "1",
        "--out",
        s(&gcn),
    ]);
    assert!(out.contains("trained the gcn encoder 1 epochs"), "{out}");
    assert_eq!(epochs(&out), 1, "{out}");
    let acc = column(&gcn.join("log.csv"), "val_reid_accuracy");
    assert!(acc.len() == 1 && (0.0..=1.0).contains(&acc[0]), "{acc:?}");
    assert!(all_finite(&gcn.join("best.bpk")) > 10);
    airloc_model::Gcn::load(gcn.join("best.bpk"), &d).unwrap();
}

#[test]
fn bench_prints_a_finite_time_for_every_stage_beside_its_limit() {
    let out = ok(&["bench", "--seconds", "0", "--no-superpoint"]);
    assert!(
        out.contains("| median | limit | median / limit | runs |"),
        "{out}"
    );
    let o = airloc(&["bench", "--seconds", "0", "--no-superpoint", "--json", "-"]);
    assert!(o.status.success());
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for rate in ["peak_gflops", "gemm_gflops", "read_gb_per_s"] {
        let r = v[rate].as_f64().unwrap();
        assert!(r.is_finite() && r > 0.0, "{rate}: {v}");
    }
    let rows = v["rows"].as_array().unwrap();
    assert!(rows.len() >= 6, "{v}");
    let mut limited = 0;
    for r in rows {
        let ms = r["median_ms"].as_f64().unwrap();
        assert!(ms.is_finite() && ms > 0.0, "{r}");
        assert!(r["runs"].as_u64().unwrap() >= 3, "{r}");
        let name = r["measurement"].as_str().unwrap();
        let counted = name.starts_with("NetVLAD")
            || name.starts_with("locate")
            || name.starts_with("the database read by one core")
            || (name.starts_with("geometry") && !name.contains("direct sums"));
        match r["limit_ms"].as_f64() {
            Some(l) => {
                assert!(counted && l.is_finite() && l > 0.0, "{r}");
                limited += 1;
            }
            None => assert!(!counted, "{r}"),
        }
    }
    assert!(limited >= 6, "{v}");
    // One core's stream of 1,000 rooms, as rooms and bytes a second of its row's median.
    let stream = rows
        .iter()
        .find(|r| {
            r["measurement"]
                .as_str()
                .unwrap()
                .starts_with("the database read by one core")
        })
        .unwrap();
    let seconds = stream["median_ms"].as_f64().unwrap() / 1e3;
    let rooms = v["one_core_rooms_per_s"].as_f64().unwrap();
    assert!((rooms * seconds - 1000.0).abs() < 1e-6, "{v}");
    let gb = v["one_core_read_gb_per_s"].as_f64().unwrap();
    assert!(
        (gb * 1e9 * seconds - 1000.0 * 10.0 * 8192.0 * 4.0).abs() < 1.0,
        "{v}"
    );
    assert!(out.contains("one core reads"), "{out}");
}

#[test]
fn parity_passes_on_the_fixtures_and_fails_on_a_changed_output() {
    let out = ok(&["parity"]);
    let checks: Vec<&str> = out.lines().filter(|l| l.ends_with("ok")).collect();
    assert!(checks.len() >= 10, "{out}");
    assert!(!out.contains("FAILED"), "{out}");
    // The JSON: versioned, one entry per printed check.
    let o = airloc(&["parity", "--json", "-"]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["schema_version"], 1);
    let rows = v["checks"].as_array().unwrap();
    assert_eq!(rows.len(), checks.len());
    assert!(rows.iter().all(|r| r["passed"] == true));

    // The same fixtures with NetVLAD's expected output moved by 1e-3: the check fails.
    let dir = tempfile::tempdir().unwrap();
    let src = airloc_testkit::parity();
    for e in std::fs::read_dir(&src).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, dir.path().join(p.file_name().unwrap())).unwrap();
    }
    let cases = dir.path().join("netvlad_cases.safetensors");
    let mut state = StateDict::load(&cases).unwrap();
    let expected = state.tensors.get_mut("expected").unwrap();
    expected.data[0] += 1e-3;
    state.save_safetensors(&cases).unwrap();
    let o = airloc(&["parity", "--fixtures", s(dir.path())]);
    let t = failed(&o, 1);
    assert!(
        t.lines()
            .any(|l| l.starts_with("netvlad (netvlad.pth)") && l.ends_with("FAILED")),
        "{t}"
    );
}

/// `study geometry` over 2 tiny worlds x 1 training seed: a row per module with every K's gain,
/// null and geometry alone, the summary over modules, the JSON; a second run reuses everything;
/// a world without validation buildings is refused.
#[test]
fn study_geometry_repeats_over_seeds_and_reuses_what_it_made() {
    let dir = tempfile::tempdir().unwrap();
    let world = dir.path().join("tiny.json");
    let tiny = airloc_data::synth::WorldConfig::tiny(0);
    std::fs::write(&world, serde_json::to_vec(&tiny).unwrap()).unwrap();
    let cfg = dir.path().join("train.toml");
    let toml = std::fs::read_to_string(config("train_geometry_synthetic.toml")).unwrap();
    std::fs::write(&cfg, toml.replace("epochs = 25", "epochs = 2")).unwrap();
    let out = dir.path().join("study");
    let json = dir.path().join("study.json");
    let args = [
        "study",
        "geometry",
        "--world",
        s(&world),
        "--world-seeds",
        "4,5",
        "--train-seeds",
        "1",
        "--config",
        s(&cfg),
        "--k",
        "1,2",
        "--out",
        s(&out),
        "--json",
        s(&json),
    ];
    let said = ok(&args);
    for w in [
        "world 4 seed 1",
        "world 5 seed 1",
        "Over 2 modules",
        "K=1: gain",
        "K=2: gain",
    ] {
        assert!(said.contains(w), "{w}: {said}");
    }
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let rows = v["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    for r in rows {
        let cells = r["cells"].as_array().unwrap();
        assert_eq!(cells.len(), 2);
        for c in cells {
            let chance = c["chance"].as_f64().unwrap();
            assert!(chance > 0.0 && chance < 100.0, "{c}");
            assert!(c["null_p95"].as_f64().unwrap() >= c["null_mean"].as_f64().unwrap());
            assert!(c["gain"].as_f64().unwrap().is_finite());
        }
        assert!(r["best_epoch"].as_u64().unwrap() >= 1, "{r}");
    }
    for seed in [4, 5] {
        assert!(
            out.join(format!("world-{seed}/geometry-1/best.bpk"))
                .is_file()
        );
    }
    // Everything is reused: the same rows again.
    ok(&args);
    let again: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(again["rows"], v["rows"]);
    // No validation building: refused before anything is generated.
    let none = dir.path().join("none.json");
    let no_val = airloc_data::synth::WorldConfig {
        val_buildings: 0,
        ..tiny
    };
    std::fs::write(&none, serde_json::to_vec(&no_val).unwrap()).unwrap();
    let mut bad = args.to_vec();
    bad[3] = s(&none);
    let o = airloc(&bad);
    assert!(failed(&o, 1).contains("val_buildings = 0"), "{}", text(&o));
}

/// Every training configuration in configs/ runs as docs/training.md shows it (`--config FILE --data
/// DIR --building A --val-building B`, here for one epoch on the tiny world), and every world
/// configuration is one `airloc dataset generate --config` reads.
#[test]
fn every_config_runs_as_the_readme_shows_it() {
    let dir = tempfile::tempdir().unwrap();
    let world = tiny_world(dir.path());
    let nv = kmeans_netvlad(dir.path(), &world);
    let configs = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let mut ran = Vec::new();
    for e in std::fs::read_dir(&configs).unwrap() {
        let path = e.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if name.ends_with(".json") {
            let text = std::fs::read(&path).unwrap();
            let cfg: airloc_data::synth::WorldConfig = serde_json::from_slice(&text)
                .unwrap_or_else(|e| panic!("{name}: not a world configuration: {e}"));
            assert!(cfg.buildings() > 0, "{name}");
            ran.push(name);
            continue;
        }
        if !name.ends_with(".toml") {
            continue;
        }
        let out = dir.path().join(name.trim_end_matches(".toml"));
        let mut args = vec!["train"];
        if name.contains("objects") {
            args.push("objects");
        }
        args.extend([
            "--config",
            s(&path),
            "--data",
            s(&world),
            "--building",
            "train00",
            "--val-building",
            "val00",
            "--netvlad",
            s(&nv),
            "--epochs",
            "1",
            "--out",
            s(&out),
        ]);
        let o = ok(&args);
        assert!(
            o.contains("trained") && o.contains(" 1 epochs"),
            "{name}: {o}"
        );
        assert!(out.join("best.bpk").is_file(), "{name}: no best.bpk");
        ran.push(name);
    }
    ran.sort();
    assert!(
        ran.len() >= 6 && ran.iter().any(|n| n == "train_geometry.toml"),
        "{ran:?}"
    );
}

/// The path from a fit to an answer a person acts on, on the tiny world: `calibrate` on the
/// validation building (a test building refused by name), `eval` judging every answer with
/// rooms left out (the calibration's own building refused), a database holding the
/// calibration, and `locate` answering with a verdict, a confidence, the matches and a picture.
#[test]
fn calibrate_then_eval_and_locate_give_verdicts_and_confidence() {
    let dir = tempfile::tempdir().unwrap();
    let world = tiny_world(dir.path());
    let nv = kmeans_netvlad(dir.path(), &world);
    let cal = dir.path().join("cal.json");
    let base = |cmd: &str| -> Vec<String> {
        [cmd, "--data", s(&world), "--netvlad", s(&nv)]
            .map(String::from)
            .to_vec()
    };
    let run = |args: Vec<String>, extra: &[&str]| {
        let mut all: Vec<&str> = args.iter().map(String::as_str).collect();
        all.extend_from_slice(extra);
        airloc(&all)
    };
    let t = failed(
        &run(
            base("calibrate"),
            &["--building", "test00", "--out", s(&cal)],
        ),
        2,
    );
    assert!(t.contains("test00") && t.contains("validation"), "{t}");
    assert!(!cal.exists());
    // Distractors from the tables' buildings, or the validation building itself: refused.
    for (named, why) in [("test00", "held out"), ("val00", "already a validation")] {
        let args = [
            "--building",
            "val00",
            "--distractors",
            named,
            "--out",
            s(&cal),
        ];
        let t = failed(&run(base("calibrate"), &args), 2);
        assert!(t.contains(named) && t.contains(why), "{t}");
    }
    assert!(!cal.exists());
    let fit = [
        "--building",
        "val00",
        "--distractors",
        "train00",
        "--k",
        "1,2",
        "--method",
        "appearance",
        "--out",
        s(&cal),
    ];
    assert!(run(base("calibrate"), &fit).status.success());
    let c: serde_json::Value = serde_json::from_slice(&std::fs::read(&cal).unwrap()).unwrap();
    assert_eq!(c["buildings"], serde_json::json!(["val00"]));
    assert_eq!(c["distractors"], serde_json::json!(["train00"]));

    // Evaluated on its own building: refused, by name, before any work.
    let own = [
        "--building",
        "val00",
        "--method",
        "appearance",
        "--calibration",
        s(&cal),
    ];
    let t = failed(&run(base("eval"), &own), 1);
    assert!(t.contains("val00") && t.contains("fitted on"), "{t}");
    let (json, predictions) = (dir.path().join("ev.json"), dir.path().join("p.json"));
    let plot = dir.path().join("ev_pr.png");
    let held_out = [
        "--building",
        "test00",
        "--method",
        "appearance",
        "--calibration",
        s(&cal),
        "--unknown-rooms",
        "0.34",
        "--seed",
        "1",
        "--json",
        s(&json),
        "--predictions",
        s(&predictions),
        "--plot",
        s(&plot),
    ];
    let o = run(base("eval"), &held_out);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("right answers accepted"), "{}", text(&o));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let v = &report["results"][0]["verdicts"];
    assert!(
        v["precision"].is_number() && v["ece"].as_f64().unwrap() <= 1.0,
        "{v}"
    );
    assert!(v["unknown_queries"].as_u64().unwrap() > 0, "{v}");
    let p: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&predictions).unwrap()).unwrap();
    for q in p["predictions"].as_array().unwrap() {
        assert!(
            q["confidence"]
                .as_f64()
                .is_some_and(|c| (0.0..=1.0).contains(&c)),
            "{q}"
        );
        assert!(
            ["room", "unknown"].contains(&q["verdict"].as_str().unwrap()),
            "{q}"
        );
        assert_eq!(q["building"], "test00");
    }
    assert!(dir.path().join("ev_reliability.png").is_file());
    assert!(dir.path().join("ev_risk_coverage.png").is_file());

    // A database that holds the calibration; locate answers with it, and draws why.
    let db = dir.path().join("db.safetensors");
    let build = [
        "--building",
        "test00",
        "--calibration",
        s(&cal),
        "--out",
        s(&db),
    ];
    let mut args = base("db");
    args.insert(1, "build".into());
    assert!(run(args, &build).status.success());
    assert!(ok(&["db", "info", s(&db)]).contains("calibration: fitted on val00"));
    // The last image of the first room (past the database's K = 1).
    let rooms = world.join("database_raw/synthetic/test00/rooms");
    let room = rooms.join(&airloc_data::reloc::subdirs(&rooms).unwrap()[0]);
    let last = airloc_data::reloc::room_image_ids(&room)
        .unwrap()
        .pop()
        .unwrap();
    let points = room.join(format!("points/{last}.pkl"));
    let mask = room.join(format!("raw_data/{last}_instance-seg.png"));
    let picture = dir.path().join("why.png");
    let locate = |db: &Path, extra: &[&str]| {
        let mut a = vec![
            "locate",
            "--db",
            s(db),
            "--netvlad",
            s(&nv),
            "--points",
            s(&points),
        ];
        a.extend_from_slice(&["--mask", s(&mask), "--method", "appearance"]);
        a.extend_from_slice(extra);
        airloc(&a)
    };
    let t = failed(&locate(&db, &["--explain", "why.jpg"]), 2);
    assert!(t.contains(".png"), "{t}");
    let o = locate(&db, &["--explain", s(&picture), "--json", "-"]);
    assert!(o.status.success(), "{}", text(&o));
    let answer: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(answer["calibrated"], true, "{answer}");
    assert!(
        answer["confidence"]
            .as_f64()
            .is_some_and(|c| (0.0..=1.0).contains(&c))
    );
    assert!(!answer["matches"].as_array().unwrap().is_empty());
    assert!(std::fs::read(&picture).unwrap().starts_with(b"\x89PNG"));
    // The text answer leads with the verdict and its confidence.
    let o = locate(&db, &[]);
    assert!(o.status.success(), "{}", text(&o));
    let first = text(&o);
    let lead: Vec<&str> = first.lines().take(2).collect();
    assert!(
        lead[0].starts_with("room ") || lead[0].starts_with("unknown"),
        "{first}"
    );
    assert!(lead[1].starts_with("confidence "), "{first}");
    // Without a calibration the answer says so, and guesses no confidence.
    let bare = dir.path().join("bare.safetensors");
    let mut args = base("db");
    args.insert(1, "build".into());
    assert!(
        run(args, &["--building", "test00", "--out", s(&bare)])
            .status
            .success()
    );
    let o = locate(&bare, &["--json", "-"]);
    let answer: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        (answer["calibrated"].clone(), answer["confidence"].clone()),
        (false.into(), serde_json::Value::Null)
    );
    let o = locate(&bare, &[]);
    assert!(text(&o).contains("not calibrated"), "{}", text(&o));
}
