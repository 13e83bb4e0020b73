//! Where a GCN keeps an object's identity: held-out re-identification from each stage's
//! features averaged over the object's keypoints (the input's average is the descriptor mean,
//! the no-learning floor), as trained and with the positions zeroed (docs/accuracy.md).
//!
//! `cargo run --release -p airloc-train --example gcn_probe -- DATA SCENE GCN.bpk...`

use std::path::Path;

use airloc_data::Dataset;
use airloc_model::nn::{l2_normalize, tensor_from};
use airloc_model::{Checkpoint, Gcn};
use airloc_train::data::{PairLimits, PairSet, TrainObject};
use airloc_train::objects::{EncodesObjects, reidentify};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

const STAGES: [&str; 5] = ["input", "atten1", "atten2", "tran1", "output"];

struct Stage<'a> {
    gcn: &'a Gcn,
    stage: usize,
    zero_positions: bool,
}

impl Stage<'_> {
    /// One object's features after `self.stage`, averaged over its keypoints (the GCN's own
    /// output at the last stage).
    fn object(&self, o: &TrainObject, device: &Device) -> Tensor<2> {
        let (g, n) = (self.gcn, o.points.len() / 2);
        let d = o.descs.len() / n.max(1);
        let x = tensor_from(o.descs.clone(), [1, n, d], device);
        let mean = |t: Tensor<3>| t.mean_dim(1).reshape([1, -1]);
        if self.stage == 0 {
            return mean(x);
        }
        if self.stage == STAGES.len() - 1 {
            let zeros = vec![0.0; o.points.len()];
            let p = if self.zero_positions {
                &zeros
            } else {
                &o.points
            };
            let out = g.encode(&[(p.as_slice(), o.descs.as_slice())], device);
            return out.unwrap_or_else(|e| panic!("encoding an object: {e}"));
        }
        let mask = Tensor::<3>::ones([1, n, 1], device);
        let points = if self.zero_positions {
            Tensor::zeros([1, n, 2], device)
        } else {
            tensor_from(o.points.clone(), [1, n, 2], device)
        };
        let x = Tensor::cat(vec![x, g.point_codes(points, &mask)], 2);
        let key_bias = Tensor::<3>::zeros([1, 1, n], device);
        let x = g
            .atten1
            .forward(x, key_bias.clone(), &mask, g.alpha, g.batch_statistics);
        if self.stage == 1 {
            return mean(x);
        }
        let x = g
            .atten2
            .forward(x, key_bias, &mask, g.alpha, g.batch_statistics);
        if self.stage == 2 {
            return mean(x);
        }
        mean(relu(g.tran1.forward(x)))
    }
}

impl EncodesObjects for Stage<'_> {
    fn encode_images(
        &self,
        images: &[&[TrainObject]],
        device: &Device,
    ) -> airloc_train::Result<Vec<Tensor<2>>> {
        Ok(images
            .iter()
            .map(|objects| {
                let rows: Vec<Tensor<2>> = objects.iter().map(|o| self.object(o, device)).collect();
                l2_normalize(Tensor::cat(rows, 0), 1)
            })
            .collect())
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 4 {
        return Err("usage: gcn_probe DATA SCENE GCN.bpk...".into());
    }
    let device = Device::flex();
    let scenes = Dataset::open(&args[1])?.load_all(&[args[2].clone()])?;
    for path in &args[3..] {
        let gcn = Gcn::load(Path::new(path), &device)?;
        // The pairs `airloc train objects` validates on with the synthetic configuration.
        let set = PairSet::with_limits(
            &scenes,
            PairLimits {
                queries_per_room: Some(4),
                max_points: gcn.max_points,
            },
        );
        let (pairs, _) = set.fixed_pairs();
        for zero_positions in [false, true] {
            let mut line = format!("{path}, positions zeroed: {zero_positions}:");
            for (stage, name) in STAGES.iter().enumerate() {
                let probe = Stage {
                    gcn: &gcn,
                    stage,
                    zero_positions,
                };
                let margins = airloc_model::loss::Margins::default();
                let (c, n, _) = reidentify(&probe, &set, &pairs, margins, &device)?;
                line += &format!(" {name} {:.2}%", 100.0 * c as f64 / n.max(1) as f64);
            }
            println!("{line}");
        }
    }
    Ok(())
}
