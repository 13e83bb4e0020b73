//! The atomic writer: several threads writing one file each leave it whole, and no temporary
//! file behind (each write has a temporary of its own, never one named by the process alone).

use airloc_data::atomic::{is_left_temporary, temp_beside, write_atomic};

#[test]
fn threads_writing_one_file_leave_one_writers_bytes_whole() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("out.bin");
    let contents: Vec<Vec<u8>> = (0..8u8).map(|i| vec![i; 1 << 20]).collect();
    std::thread::scope(|s| {
        for c in &contents {
            let path = &path;
            s.spawn(move || {
                for _ in 0..5 {
                    write_atomic(path, c).expect("every write succeeds");
                }
            });
        }
    });
    let got = std::fs::read(&path).unwrap();
    assert!(
        contents.contains(&got),
        "the file is not one writer's bytes whole ({} bytes, first {:?})",
        got.len(),
        got.first()
    );
    let left: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n != "out.bin")
        .collect();
    assert!(left.is_empty(), "left beside the file: {left:?}");
}

#[test]
fn a_write_killed_before_its_rename_leaves_what_the_cleaner_removes() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.safetensors");
    // What a write leaves when the process dies before the rename: the temporary, kept.
    let (_, kept) = temp_beside(&path, "", ".tmp")
        .unwrap()
        .keep()
        .expect("keep the temporary");
    let name = kept.file_name().unwrap().to_string_lossy().into_owned();
    assert!(is_left_temporary(&path, &name), "{name}");
    // Not another file's, nor the cache writer's spools, nor the file itself.
    for other in [
        "db.safetensors",
        ".other.safetensors.abc123.tmp",
        ".db.safetensors.points.abc123.tmp",
        ".db.safetensors..tmp",
    ] {
        assert!(!is_left_temporary(&path, other), "{other}");
    }
}
