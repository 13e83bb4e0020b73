//! The JSON body of `POST /v1/locate` for a query in the release's files: a keypoints file
//! (`points/<id>.pkl`) and its instance mask, twice for a pair. Descriptors go as base64
//! (`descs_b64`) unless `--lists` asks for the release's nested lists.
//!
//! `cargo run --release -p airloc-serve --example request -- points/0.pkl raw_data/0_instance-seg.png > query.json`

use std::path::Path;
use std::process::ExitCode;

use airloc_serve::api::ImageJson;

fn main() -> ExitCode {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let lists = args.iter().any(|a| a == "--lists");
    args.retain(|a| a != "--lists");
    if args.is_empty() || !args.len().is_multiple_of(2) || args.len() > 4 {
        eprintln!("usage: request [--lists] POINTS.pkl MASK.png [POINTS.pkl MASK.png]");
        return ExitCode::FAILURE;
    }
    let mut images = Vec::new();
    for pair in args.chunks(2) {
        let (points, mask) = (Path::new(&pair[0]), Path::new(&pair[1]));
        match airloc_data::reloc::read_image(points, mask, pair[0].clone()) {
            Ok(img) if lists => images.push(ImageJson::of(&img)),
            Ok(img) => images.push(ImageJson::compact(&img)),
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::FAILURE;
            }
        }
    }
    println!("{}", serde_json::json!({ "images": images }));
    ExitCode::SUCCESS
}
