//! `coinbench info`, `convert`, `embed` and `bench model`.

use std::io::BufReader;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use coinbench_analysis::counts::count;
use coinbench_models::preprocess::crop_normalize;
use coinbench_models::weights::{convert_checkpoint, SourceFormat};
use coinbench_models::{build_encoder, load_weights, ModelId, Weights};
use serde_json::json;
use tch::{Device, Kind, Tensor};

/// Parameter and MAC counts of a model at 224×224, as one JSON object.
#[derive(clap::Args, Debug)]
pub struct InfoArgs {
    /// Model id, e.g. vit-b16, vit-b16+coin, vit-l14+coin-f2, resnet50.
    #[arg(value_name = "MODEL")]
    pub model: String,
}

impl InfoArgs {
    pub fn run(self) -> Result<()> {
        let id = ModelId::parse(&self.model)?;
        let c = count(&id);
        let out = json!({
            "model": id.to_string(),
            "params": c.params,
            "trainable_params": c.trainable_params,
            "added_params": c.added_params,
            "macs": c.macs,
            "image_size": 224,
        });
        println!("{out}");
        Ok(())
    }
}

/// Converts an official checkpoint into the harness's safetensors layout.
#[derive(clap::Args, Debug)]
pub struct ConvertArgs {
    /// Source format: clip (TorchScript archive), mvp, vc1 (.pth with a 'model' key), r3m, vip, timm (state dict).
    #[arg(long = "from")]
    pub from: String,
    /// The official checkpoint.
    #[arg(value_name = "INPUT")]
    pub input: PathBuf,
    /// Output .safetensors file.
    #[arg(value_name = "OUTPUT")]
    pub output: PathBuf,
}

impl ConvertArgs {
    pub fn run(self) -> Result<()> {
        let fmt = SourceFormat::parse(&self.from)?;
        if self.output.extension().and_then(|e| e.to_str()) != Some("safetensors") {
            bail!("the output {} must end in .safetensors", self.output.display());
        }
        let summary = convert_checkpoint(fmt, &self.input, &self.output)?;
        println!("{summary}");
        Ok(())
    }
}

/// Encoder features for PNG images.
///
/// Images are prepared as the policy sees frames: a 224×224 image is used as
/// it is; any other image is resized (bilinear, antialiased) so that its
/// shorter side is 256, then its centre 224×224 is cropped (a 256×256 frame
/// is only cropped).
#[derive(clap::Args, Debug)]
pub struct EmbedArgs {
    /// Model id, e.g. vit-b16+coin.
    #[arg(value_name = "MODEL")]
    pub model: String,
    /// A registry name (vc1-vit-b16, …; fetched on first use) | clip:PATH | mvp:PATH | vc1:PATH |
    /// r3m:PATH | vip:PATH | PATH.safetensors | none.
    #[arg(long, default_value = "none")]
    pub weights: String,
    /// PNG images (one or more).
    #[arg(long = "image", value_name = "PNG", required = true, num_args = 1..)]
    pub images: Vec<PathBuf>,
    /// Write the features (N×D, key `features`) to this safetensors file instead of printing them.
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
}

const CROP: i64 = 224;
const RESIZE: i64 = 256;

/// An RGB PNG as an H×W×3 uint8 tensor.
fn read_png(path: &Path) -> Result<Tensor> {
    let file = std::fs::File::open(path).with_context(|| format!("cannot open image {}", path.display()))?;
    let mut decoder = png::Decoder::new(BufReader::new(file));
    decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = decoder.read_info().with_context(|| format!("{} is not a PNG image", path.display()))?;
    let mut buf = vec![0u8; reader.output_buffer_size().context("PNG too large")?];
    let info = reader.next_frame(&mut buf).with_context(|| format!("cannot decode {}", path.display()))?;
    let (w, h) = (info.width as usize, info.height as usize);
    let data = &buf[..info.buffer_size()];
    let rgb: Vec<u8> = match info.color_type {
        png::ColorType::Rgb => data.to_vec(),
        png::ColorType::Rgba => data.chunks(4).flat_map(|p| [p[0], p[1], p[2]]).collect(),
        png::ColorType::Grayscale => data.iter().flat_map(|&g| [g, g, g]).collect(),
        png::ColorType::GrayscaleAlpha => data.chunks(2).flat_map(|p| [p[0], p[0], p[0]]).collect(),
        png::ColorType::Indexed => bail!("{}: indexed PNG was not expanded", path.display()),
    };
    Ok(Tensor::from_slice(&rgb).reshape([h as i64, w as i64, 3]))
}

/// H×W×3 uint8 → 224×224×3 uint8, as documented on [`EmbedArgs`].
fn frame_for_policy(img: &Tensor) -> Tensor {
    let (h, w, _) = img.size3().unwrap();
    if (h, w) == (CROP, CROP) || (h.min(w) == RESIZE) {
        return img.shallow_clone();
    }
    let scale = RESIZE as f64 / h.min(w) as f64;
    let (nh, nw) = (((h as f64) * scale).round() as i64, ((w as f64) * scale).round() as i64);
    let x = img.permute([2, 0, 1]).unsqueeze(0).to_kind(Kind::Float);
    let y = x.internal_upsample_bilinear2d_aa([nh, nw], false, None, None);
    y.round().clamp(0.0, 255.0).to_kind(Kind::Uint8).squeeze_dim(0).permute([1, 2, 0])
}

impl EmbedArgs {
    pub fn run(self) -> Result<()> {
        let weights = Weights::parse(&self.weights)?;
        let id = ModelId::parse(&self.model)?.with_weights(&weights);
        let (vs, enc) = coinbench_models::build_on(coinbench_run::job::default_device(), |vs| {
            let enc = build_encoder(&id, vs.root() / "encoder")?;
            load_weights(vs, &id, &weights)?;
            Ok(enc)
        })?;
        let mut frames = Vec::new();
        for p in &self.images {
            let f = frame_for_policy(&read_png(p)?);
            // Frames of one batch must share a size; non-square images keep their aspect, so crop here.
            frames.push(crop_normalize(&f.unsqueeze(0), CROP, &enc.normalization()));
        }
        let x = Tensor::cat(&frames, 0).to_device(vs.device());
        let feats = coinbench_models::no_grad(|| enc.forward_t(&x, false)).to_device(Device::Cpu).contiguous();
        match &self.out {
            Some(out) => {
                Tensor::write_safetensors(&[("features", &feats)], out)
                    .with_context(|| format!("cannot write {}", out.display()))?;
                if coinbench_core::progress::show_bars() {
                    eprintln!("wrote {} features of {} to {}", feats.size()[0], feats.size()[1], out.display());
                }
            }
            None => {
                for (i, p) in self.images.iter().enumerate() {
                    let v = Vec::<f32>::try_from(feats.get(i as i64))?;
                    println!("{}", json!({ "image": p.display().to_string(), "model": id.to_string(), "feature": v }));
                }
            }
        }
        Ok(())
    }
}
