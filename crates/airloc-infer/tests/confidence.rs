//! Confidence and verdicts on reloc110-mini: a calibration fitted on one building judges the
//! other's answers in `evaluate` and in `locate` alike, travels with a database file, is
//! refused on a building it was fitted on, and an answer without one says so.

mod common;

use airloc_infer::eval::{EvalOptions, UnknownRooms, calibrate};
use airloc_infer::locate::{Query, locate_batch};
use airloc_infer::methods::wants_of;
use airloc_infer::{Calibration, Ensemble, Method, RoomDatabase, Verdict, evaluate};
use airloc_model::Device;
use common::*;

fn options() -> EvalOptions {
    EvalOptions {
        ks: vec![1, 2],
        methods: vec![Method::Airloc, Method::Appearance, Method::Netvlad],
        predictions: true,
        ..EvalOptions::default()
    }
}

/// Fitted on the fixture's first building.
fn fitted(enc: &airloc_infer::Encoders, scenes: &[airloc_data::scene::SceneData]) -> Calibration {
    let first = std::slice::from_ref(&scenes[0]);
    let source = airloc_infer::eval::Loaded(first);
    calibrate(enc, &source, &options(), 0.25, 0.9, &|_, _| {}).expect("calibrates")
}

#[test]
fn a_calibration_judges_every_answer_and_is_refused_on_its_own_building() {
    let enc = encoders();
    let scenes = scenes();
    let c = fitted(&enc, &scenes);
    assert_eq!(c.buildings, vec![scenes[0].scene.clone()]);
    assert_eq!(c.methods.len(), 3);
    for m in &c.methods {
        assert!(m.right + m.wrong > 0 && m.unknown > 0, "{m:?}");
        assert!((0.0..=1.0).contains(&m.threshold) && m.ece.is_finite());
    }

    // On the building it was fitted on: refused, by name.
    let opts = EvalOptions {
        calibration: Some(c.clone()),
        ..options()
    };
    let err = evaluate(&enc, &scenes, &opts, &|_, _| {}).expect_err("refused");
    assert!(err.to_string().contains(&scenes[0].scene), "{err}");

    // On the other building, one room of it unknown (two or more left to compare): every
    // answer judged.
    let other = std::slice::from_ref(&scenes[1]);
    let opts = EvalOptions {
        unknown_rooms: UnknownRooms::Share {
            share: 0.25,
            seed: 3,
        },
        ..opts
    };
    let report = evaluate(&enc, other, &opts, &|_, _| {}).expect("evaluates");
    assert!(!report.unknown_rooms.is_empty());
    // A list of one room (chance 1) is not judged; every other row is.
    let judged: Vec<_> = report.results.iter().filter(|r| r.chance < 0.99).collect();
    assert!(!judged.is_empty(), "no list of two rooms or more");
    for row in &report.results {
        assert_eq!(
            row.verdicts.is_some(),
            row.chance < 0.99,
            "{} K={}",
            row.method,
            row.k
        );
    }
    for row in judged {
        let v = row.verdicts.as_ref().expect("verdicts");
        assert_eq!(v.queries, row.queries);
        assert_eq!(v.unknown_queries, row.room_missing);
        assert!(v.unknown_queries > 0);
        let bins: f64 = v.reliability.iter().map(|b| b.answers).sum();
        assert_eq!(bins as usize, v.queries);
    }
    for p in report.predictions.iter().filter(|p| p.ranked.len() > 1) {
        let conf = p.confidence.expect("a confidence");
        assert!((0.0..=1.0).contains(&conf));
        assert_eq!(p.building, scenes[1].scene);
        if !p.truth_in_database {
            assert!(!p.correct);
        }
    }
}

/// Distractors: the second building's rooms join the first's list, its queries unasked. The
/// first building's answers are sampled in both lists (more samples than alone), and a table
/// of the distractor is refused like one of the validation building.
#[test]
fn distractors_add_rooms_to_answer_with_and_no_queries() {
    let enc = encoders();
    let scenes = scenes();
    let alone = fitted(&enc, &scenes);
    let (first, second) = (scenes[0].scene.clone(), scenes[1].scene.clone());
    let both = airloc_infer::eval::Loaded(&scenes);
    let with = |distractors: Vec<String>| EvalOptions {
        distractors,
        ..options()
    };
    let c = calibrate(
        &enc,
        &both,
        &with(vec![second.clone()]),
        0.25,
        0.9,
        &|_, _| {},
    )
    .expect("calibrates");
    assert_eq!(
        (c.buildings.clone(), c.distractors.clone()),
        (vec![first], vec![second.clone()])
    );
    for (m, a) in c.methods.iter().zip(&alone.methods) {
        assert_eq!(m.method, a.method);
        let answers =
            |m: &airloc_infer::confidence::MethodCalibration| m.right + m.wrong + m.unknown;
        assert!(
            answers(m) > answers(a),
            "{} {} {}",
            m.method,
            answers(m),
            answers(a)
        );
    }
    let opts = EvalOptions {
        calibration: Some(c),
        ..options()
    };
    let err = evaluate(&enc, &scenes[1..], &opts, &|_, _| {}).expect_err("refused");
    assert!(err.to_string().contains(&second), "{err}");
    // Refused: a distractor not evaluated, distractors outside the pooled list, no query left.
    let everyone: Vec<String> = scenes.iter().map(|s| s.scene.clone()).collect();
    let per_building = EvalOptions {
        scope: airloc_infer::Scope::Building,
        ..with(vec![second])
    };
    for (bad, why) in [
        (with(vec!["nope".into()]), "nope"),
        (per_building, "scope"),
        (with(everyone), "no queries"),
    ] {
        let err = calibrate(&enc, &both, &bad, 0.25, 0.9, &|_, _| {}).expect_err(why);
        assert!(err.to_string().contains(why), "{err}");
    }
}

/// The service and `locate` read the calibration a database file holds; their answers'
/// confidence is the one `evaluate` gives the same query.
#[test]
fn locate_answers_with_the_calibration_the_database_holds() {
    let enc = encoders();
    let scenes = scenes();
    let c = fitted(&enc, &scenes);
    let other = std::slice::from_ref(&scenes[1]);
    let mut db = RoomDatabase::build(&enc, other, 1, wants_of(&Method::ALL)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (bare, held) = (
        dir.path().join("bare.safetensors"),
        dir.path().join("held.safetensors"),
    );
    db.save(&bare).unwrap();
    db.calibration = Some(c.clone());
    db.save(&held).unwrap();
    let bare = RoomDatabase::load(&bare, &Device::flex()).unwrap();
    let held = RoomDatabase::load(&held, &Device::flex()).unwrap();
    assert_eq!(held.calibration.as_ref(), Some(&c));
    assert!(bare.calibration.is_none());

    let opts = EvalOptions {
        ks: vec![1],
        calibration: Some(c),
        ..options()
    };
    let report = evaluate(&enc, other, &opts, &|_, _| {}).unwrap();
    let mut compared = 0;
    for q in &scenes[1].queries {
        let name = q.image.name.clone();
        let Some(want) = report
            .predictions
            .iter()
            .find(|p| p.method == "appearance" && p.query == [name.clone()])
        else {
            continue; // 4 objects or fewer: not asked
        };
        let query = Query {
            images: vec![q.image.clone()],
            method: Method::Appearance,
            ensemble: Ensemble::default(),
            scene: None,
            matches: true,
        };
        let got = locate_batch(&held, &enc, std::slice::from_ref(&query))
            .pop()
            .unwrap()
            .unwrap();
        let (g, w) = (got.confidence.unwrap(), want.confidence.unwrap());
        assert!((g - w).abs() < 1e-5, "{name}: {g} against {w}");
        assert!(got.calibrated);
        assert_eq!(got.verdict == Verdict::Room, want.verdict == Verdict::Room);
        // Every query object matched to an object of the answered room, by its instance id.
        let matches = got.matches.as_ref().expect("matches asked");
        assert_eq!(matches.len(), got.objects);
        assert!(
            matches
                .iter()
                .all(|m| !m.room_object.is_empty() && m.cosine <= 1.0 + 1e-5)
        );
        let alone = locate_batch(
            &bare,
            &enc,
            &[Query {
                matches: false,
                ..query
            }],
        )
        .pop()
        .unwrap()
        .unwrap();
        assert!(!alone.calibrated && alone.confidence.is_none() && alone.matches.is_none());
        assert_eq!(alone.verdict, Verdict::Room);
        compared += 1;
    }
    assert!(compared > 0);
}
