//! `pgcm-score model FILE`: what a segmentation export is and whether the scorer can use it.
//!
//! Prints the model's inputs and outputs, its fixed sizes, K and Q, what the scorer will feed it
//! with the given segmentation flags, and the start-up contract check's verdict (exit 3 when
//! the scoring command would refuse the model, as it would).

use std::path::{Path, PathBuf};

use clap::Args;
use pgcm::segment::{Segmenter, Signature};

use crate::Failure;
use crate::args::SegmentationArgs;

/// Flags of `model`.
#[derive(Debug, Args)]
pub struct ModelArgs {
    /// The ONNX model.
    #[arg(value_name = "FILE")]
    pub file: PathBuf,
    #[command(flatten)]
    pub segmentation: SegmentationArgs,
}

fn shape(s: &[i64]) -> String {
    let dims: Vec<String> = s.iter().map(|&d| if d < 0 { "?".to_owned() } else { d.to_string() }).collect();
    format!("[{}]", dims.join(", "))
}

fn known<T: std::fmt::Display>(v: Option<T>, symbolic: &str) -> String {
    v.map_or_else(|| symbolic.to_owned(), |v| v.to_string())
}

/// Runs `model`.
pub fn run(args: &ModelArgs, ort_lib: Option<&Path>) -> Result<(), Failure> {
    let settings = args.segmentation.resolve().map_err(Failure::Usage)?;
    let rt = pgcm::runtime::load(ort_lib).map_err(|e| Failure::Runtime(e.into()))?;
    let sig = Signature::of_file(&rt, &args.file).map_err(|e| Failure::Runtime(e.into()))?;
    println!("model {}", args.file.display());
    println!("inputs:");
    for (name, s) in &sig.inputs {
        println!("  {name:<28} {}", shape(s));
    }
    println!("outputs:");
    for (name, s) in &sig.outputs {
        println!("  {name:<28} {}", shape(s));
    }
    println!("fixed batch:   {}", known(sig.fixed_batch, "no (dynamic)"));
    println!("fixed input:   {}", known(sig.fixed_size.map(|(w, h)| format!("{w}x{h}")), "no (dynamic)"));
    println!(
        "classes K:     {}",
        known(sig.classes.map(|k| format!("{k} (+1 no-object)")), "symbolic (read from a run)")
    );
    println!("queries Q:     {}", known(sig.queries, "symbolic"));
    let (w, h) = settings.preprocess.network_size();
    println!("scorer feeds:  {w}x{h} ({})", settings.preprocess.describe());
    let (uw, uh) = settings.postprocess.upsampled_size((w, h));
    println!("post-process:  {:?}: mask logits upsampled to {uw}x{uh} before the sigmoid", settings.postprocess);
    println!("expects:       {} classes, road ids {:?}", settings.classes, settings.road_ids);
    match Segmenter::open(&rt, &args.file, &settings.options(pgcm::segment::Device::Cpu, 0)) {
        Ok(seg) => {
            println!("contract:      ok ({} classes, input {}x{})", seg.classes, seg.input_size.0, seg.input_size.1);
            Ok(())
        }
        Err(e) => {
            println!("contract:      REFUSED");
            Err(Failure::Runtime(e.into()))
        }
    }
}
