//! Pretrained weights: which file, in which format, and loading it into a
//! VarStore with every missing, unexpected or mis-shaped key named.
//!
//! Official formats (CLIP TorchScript, MVP/VC-1 `.pth`, R3M/VIP) are converted
//! by `python/tools/checkpoints.py` into the harness's safetensors layout
//! (the backbone's own key names) and cached; harness safetensors files are
//! read directly. Added modules (CoIn, adapters, ViT-Adapter) may be absent
//! from a file, since pretrained checkpoints predate them; backbone keys may not.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use tch::{nn, Tensor};

pub use coinbench_core::weights::Weights;

pub use crate::convert::{convert_checkpoint, convert_checkpoint_with, SourceFormat};

use crate::config::{is_added_param, Backbone, EncoderConfig, Flavour, ModelId};
use crate::layers::resample_grid;
use crate::roles::{roles_of, ParamKind};

/// The converter's format for official checkpoints; `None` for random init and
/// files already in the harness's layout.
fn source_format(weights: &Weights) -> Option<SourceFormat> {
    match weights {
        Weights::Clip(_) => Some(SourceFormat::Clip),
        Weights::Mvp(_) => Some(SourceFormat::Mvp),
        Weights::Vc1(_) => Some(SourceFormat::Vc1),
        Weights::R3m(_) => Some(SourceFormat::R3m),
        Weights::Vip(_) => Some(SourceFormat::Vip),
        Weights::Named(n) => SourceFormat::parse(n.format).ok(),
        Weights::Random | Weights::Safetensors(_) => None,
    }
}

impl ModelId {
    /// The same model in the layout the weights need (CLIP weights → CLIP tree;
    /// a harness safetensors file records its layout in its metadata).
    pub fn with_weights(self, weights: &Weights) -> ModelId {
        if self.backbone == Backbone::ResNet50 {
            return self;
        }
        match weights_flavour(weights) {
            // Weights of the timm layout drop the CLIP projection with the CLIP tree.
            Some(flavour) => ModelId { flavour, clip_proj: self.clip_proj && flavour == Flavour::Clip, ..self },
            None => self,
        }
    }
}

/// The ViT layout the weights need, when it can be told without converting.
pub(crate) fn weights_flavour(weights: &Weights) -> Option<Flavour> {
    match weights {
        Weights::Clip(_) => Some(Flavour::Clip),
        Weights::Mvp(_) | Weights::Vc1(_) => Some(Flavour::Timm),
        Weights::Named(n) => match SourceFormat::parse(n.format).ok()? {
            SourceFormat::Clip => Some(Flavour::Clip),
            SourceFormat::R3m | SourceFormat::Vip => None,
            SourceFormat::Mvp | SourceFormat::Vc1 | SourceFormat::Timm => Some(Flavour::Timm),
        },
        Weights::Safetensors(p) => match SafetensorsHeader::read(p).ok()?.layout()? {
            Layout::VitClip => Some(Flavour::Clip),
            Layout::VitTimm => Some(Flavour::Timm),
            Layout::ResNet50 => None,
        },
        _ => None,
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layout {
    VitTimm,
    VitClip,
    ResNet50,
}

impl Layout {
    fn describe(self) -> &'static str {
        match self {
            Layout::VitTimm => "a ViT in the timm/MAE layout",
            Layout::VitClip => "a ViT in the CLIP layout",
            Layout::ResNet50 => "a ResNet-50",
        }
    }
    fn of_config(cfg: &EncoderConfig) -> Layout {
        match cfg {
            EncoderConfig::ResNet50 => Layout::ResNet50,
            EncoderConfig::Vit { vit, .. } => match vit.flavour {
                Flavour::Timm => Layout::VitTimm,
                Flavour::Clip => Layout::VitClip,
            },
        }
    }
    /// The first variable each tree creates; finds the encoder's prefix in a VarStore.
    fn anchor(self) -> &'static str {
        match self {
            Layout::VitTimm => "cls_token",
            Layout::VitClip => "class_embedding",
            Layout::ResNet50 => "layer4.2.conv3.weight",
        }
    }
}

/// The `__metadata__` of a safetensors file's header (empty where it has none), the
/// header read and checked against the file's length as every weights file is.
pub fn safetensors_metadata(path: &Path) -> Result<HashMap<String, String>> {
    Ok(SafetensorsHeader::read(path)?.metadata)
}

/// The JSON header of a safetensors file, checked against the file's length.
struct SafetensorsHeader {
    shapes: BTreeMap<String, Vec<i64>>,
    metadata: HashMap<String, String>,
}

impl SafetensorsHeader {
    fn read(path: &Path) -> Result<SafetensorsHeader> {
        use std::io::Read;
        let mut f =
            std::fs::File::open(path).with_context(|| format!("cannot open weights file {}", path.display()))?;
        let len = f.metadata()?.len();
        let mut n = [0u8; 8];
        f.read_exact(&mut n)
            .map_err(|_| anyhow!("{} is not a safetensors file: only {len} bytes long", path.display()))?;
        let n = u64::from_le_bytes(n);
        if n > 100_000_000 || n + 8 > len {
            bail!(
                "{} is not a safetensors file (or is truncated): its first 8 bytes announce a {n}-byte header, \
                 the file has {len} bytes",
                path.display()
            );
        }
        let mut header = vec![0u8; n as usize];
        f.read_exact(&mut header)?;
        let json: serde_json::Value = serde_json::from_slice(&header)
            .map_err(|e| anyhow!("{} is not a safetensors file: its header is not JSON ({e})", path.display()))?;
        let obj = json.as_object().ok_or_else(|| anyhow!("{}: safetensors header is not an object", path.display()))?;
        let mut shapes = BTreeMap::new();
        let mut metadata = HashMap::new();
        let mut data_end = 0u64;
        for (k, v) in obj {
            if k == "__metadata__" {
                if let Some(m) = v.as_object() {
                    for (mk, mv) in m {
                        metadata.insert(mk.clone(), mv.as_str().unwrap_or_default().to_string());
                    }
                }
                continue;
            }
            let shape =
                v["shape"].as_array().ok_or_else(|| anyhow!("{}: tensor '{k}' has no shape", path.display()))?;
            shapes.insert(k.clone(), shape.iter().map(|d| d.as_i64().unwrap_or(-1)).collect());
            if let Some(end) = v["data_offsets"].get(1).and_then(|e| e.as_u64()) {
                data_end = data_end.max(end);
            }
        }
        if 8 + n + data_end > len {
            bail!(
                "{} is truncated: its header describes {} bytes of tensor data, the file holds {}",
                path.display(),
                data_end,
                len - 8 - n
            );
        }
        Ok(SafetensorsHeader { shapes, metadata })
    }

    fn layout(&self) -> Option<Layout> {
        match self.metadata.get("layout").map(String::as_str) {
            Some("vit-timm") => return Some(Layout::VitTimm),
            Some("vit-clip") => return Some(Layout::VitClip),
            Some("resnet50") => return Some(Layout::ResNet50),
            _ => {}
        }
        if self.shapes.contains_key("cls_token") {
            Some(Layout::VitTimm)
        } else if self.shapes.contains_key("class_embedding") {
            Some(Layout::VitClip)
        } else if self.shapes.contains_key("layer4.2.conv3.weight") {
            Some(Layout::ResNet50)
        } else {
            None
        }
    }

    /// "width 768, 12 blocks, patch 16, 14×14 grid" — to explain a size mismatch.
    fn describe_vit(&self, layout: Layout) -> String {
        let (patch_key, block_prefix, pos_key) = match layout {
            Layout::VitTimm => ("patch_embed.proj.weight", "blocks.", "pos_embed"),
            Layout::VitClip => ("conv1.weight", "transformer.resblocks.", "positional_embedding"),
            Layout::ResNet50 => return "a ResNet-50".into(),
        };
        let blocks = self
            .shapes
            .keys()
            .filter_map(|k| k.strip_prefix(block_prefix)?.split('.').next()?.parse::<usize>().ok())
            .max()
            .map_or(0, |b| b + 1);
        match self.shapes.get(patch_key) {
            Some(s) if s.len() == 4 => {
                let tokens = self.shapes.get(pos_key).map(|p| p[p.len() - 2]).unwrap_or(0);
                let grid = ((tokens - 1).max(0) as f64).sqrt() as i64;
                format!("a ViT of width {}, {blocks} blocks, patch {}, {grid}×{grid} positional grid", s[0], s[2])
            }
            _ => "an unrecognised ViT".into(),
        }
    }
}

fn describe_model(cfg: &EncoderConfig) -> String {
    match cfg {
        EncoderConfig::ResNet50 => "a ResNet-50".into(),
        EncoderConfig::Vit { vit, .. } => format!(
            "a ViT of width {}, {} blocks, patch {}, {g}×{g} positional grid",
            vit.width,
            vit.depth,
            vit.patch_size,
            g = vit.grid()
        ),
    }
}

fn cache_dir() -> PathBuf {
    coinbench_core::paths::cache_dir().join("checkpoints")
}

/// Converts an official checkpoint once; later calls reuse the cached file
/// (keyed by path, size, modification time and format).
fn converted(format: SourceFormat, input: &Path) -> Result<PathBuf> {
    use std::hash::{Hash, Hasher};
    let meta = std::fs::metadata(input).map_err(|_| anyhow!("weights file {} does not exist", input.display()))?;
    let canonical = input.canonicalize().unwrap_or_else(|_| input.to_path_buf());
    let mut h = std::collections::hash_map::DefaultHasher::new();
    // The trailing number is the converter's output version: 2 keeps CLIP's `proj`.
    (canonical.to_string_lossy().as_ref(), meta.len(), format.name(), 2u32).hash(&mut h);
    if let Ok(m) = meta.modified() {
        m.hash(&mut h);
    }
    let stem = input.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "ckpt".into());
    let out = cache_dir().join(format!("{stem}-{}-{:016x}.safetensors", format.name(), h.finish()));
    if !out.is_file() {
        std::fs::create_dir_all(out.parent().unwrap())?;
        convert_checkpoint(format, input, &out)?;
    }
    Ok(out)
}

/// Loads `weights` into the encoder `id` built in `vs` (anywhere in it: the
/// encoder's prefix is found from its variable names).
pub fn load_weights(vs: &mut nn::VarStore, id: &ModelId, weights: &Weights) -> Result<()> {
    load_weights_with(vs, &id.config(), weights).with_context(|| format!("loading weights {weights} into {id}"))
}

/// [`load_weights`] for an explicit configuration.
pub fn load_weights_with(vs: &mut nn::VarStore, cfg: &EncoderConfig, weights: &Weights) -> Result<()> {
    let Some(path) = weights.path() else { return Ok(()) };
    let model_layout = Layout::of_config(cfg);
    if let Some(fmt) = source_format(weights) {
        if fmt.is_resnet() != (model_layout == Layout::ResNet50) {
            bail!(
                "{} weights are for {}, but the model is {}",
                fmt.name(),
                if fmt.is_resnet() { "a ResNet-50" } else { "a ViT" },
                model_layout.describe()
            );
        }
        if fmt == SourceFormat::Clip && model_layout == Layout::VitTimm {
            bail!(
                "CLIP weights need the CLIP layout: build the model from ModelId::with_weights (or name it MODEL@clip)"
            );
        }
        if matches!(fmt, SourceFormat::Mvp | SourceFormat::Vc1) && model_layout == Layout::VitClip {
            bail!("{} weights are in the timm/MAE layout, but the model was built in the CLIP layout", fmt.name());
        }
    }
    let file = match (weights, source_format(weights)) {
        // A registry name: its converted file, fetched on first use.
        (Weights::Named(named), _) => crate::named::cached(named)?,
        _ if !path.is_file() => bail!("weights file {} does not exist", path.display()),
        (_, Some(fmt)) => converted(fmt, path)?,
        (_, None) => path.to_path_buf(),
    };
    load_safetensors(vs, cfg, &file)
}

fn find_prefix(vs: &nn::VarStore, layout: Layout) -> Result<String> {
    let anchor = layout.anchor();
    let mut found: Vec<String> = vs
        .variables()
        .keys()
        .filter_map(|k| {
            if k == anchor {
                Some(String::new())
            } else {
                k.strip_suffix(anchor).filter(|p| p.ends_with('.')).map(str::to_string)
            }
        })
        .collect();
    found.sort();
    match found.len() {
        1 => Ok(found.pop().unwrap()),
        0 => bail!("the VarStore holds no encoder built as {} (no variable '{anchor}')", layout.describe()),
        _ => bail!("the VarStore holds several encoders ({}): load each with an explicit prefix", found.join(", ")),
    }
}

/// Reads a harness safetensors file into the encoder of layout `cfg`.
fn load_safetensors(vs: &mut nn::VarStore, cfg: &EncoderConfig, file: &Path) -> Result<()> {
    let header = SafetensorsHeader::read(file)?;
    let model_layout = Layout::of_config(cfg);
    let file_layout = header.layout().ok_or_else(|| {
        anyhow!(
            "{} is not an encoder checkpoint in the harness layout (tensors: {}); convert official files with `coinbench convert`",
            file.display(),
            header.shapes.keys().take(6).cloned().collect::<Vec<_>>().join(", ")
        )
    })?;
    if file_layout != model_layout {
        bail!("{} holds {}, but the model is {}", file.display(), file_layout.describe(), model_layout.describe());
    }
    let prefix = find_prefix(vs, model_layout)?;
    let roles = roles_of(vs);
    let model: BTreeMap<String, Tensor> = vs
        .variables()
        .into_iter()
        .filter_map(|(k, v)| Some((k.strip_prefix(prefix.as_str())?.to_string(), v)))
        .collect();

    let mut unexpected = Vec::new();
    let mut misshaped = Vec::new();
    let mut resample = Vec::new();
    for (k, shape) in &header.shapes {
        match model.get(k) {
            // CLIP's output projection is only read by `@clip-proj` models.
            None if is_clip_projection(file_layout, k) => {}
            None => unexpected.push(k.clone()),
            Some(v) if v.size() != *shape => {
                let positional = roles.get(&format!("{prefix}{k}")).is_some_and(|r| r.kind == ParamKind::Positional);
                if positional && shape.len() == v.dim() && shape.last() == v.size().last() {
                    resample.push(k.clone());
                } else {
                    misshaped.push(format!("{k}: file {shape:?}, model {:?}", v.size()));
                }
            }
            Some(_) => {}
        }
    }
    let missing: Vec<&String> =
        model.keys().filter(|k| !header.shapes.contains_key(*k) && !is_added_param(k)).collect();
    if !(unexpected.is_empty() && misshaped.is_empty() && missing.is_empty()) {
        let mut msg = format!(
            "{} does not fit the model: the file holds {}, the model is {}",
            file.display(),
            header.describe_vit(file_layout),
            describe_model(cfg)
        );
        let list = |title: &str, items: &[String]| {
            if items.is_empty() {
                String::new()
            } else {
                format!("\n  {} {title}: {}", items.len(), items.join(", "))
            }
        };
        msg += &list("mis-shaped", &misshaped);
        msg += &list("missing from the file", &missing.iter().map(|s| s.to_string()).collect::<Vec<_>>());
        msg += &list("unexpected in the file", &unexpected);
        if missing.iter().any(|k| is_clip_projection(file_layout, k)) {
            msg += "\n  the CLIP projection `proj` is missing: convert the OpenAI checkpoint again with `coinbench convert` (older conversions dropped it), or use `@clip` for the feature before it";
        }
        bail!(msg);
    }

    let tensors = Tensor::read_safetensors(file).with_context(|| format!("reading {}", file.display()))?;
    crate::no_grad(|| -> Result<()> {
        for (k, t) in tensors {
            let Some(var) = model.get(&k) else { continue };
            let mut var = var.shallow_clone();
            let t = if resample.contains(&k) { resample_positional(&t, &var.size())? } else { t };
            var.f_copy_(&t.to_kind(var.kind()).to_device(var.device()))?;
        }
        Ok(())
    })
}

fn is_clip_projection(layout: Layout, key: &str) -> bool {
    layout == Layout::VitClip && key == "proj"
}

/// A checkpoint's positional embedding laid out for another image size →
/// the model's grid (bicubic, as timm does when loading).
fn resample_positional(t: &Tensor, target: &[i64]) -> Result<Tensor> {
    let d = *t.size().last().unwrap();
    let flat = t.reshape([1, -1, d]);
    let n_old = flat.size()[1] - 1;
    let n_new = target[target.len() - 2] - 1;
    let (g_old, g_new) = ((n_old as f64).sqrt() as i64, (n_new as f64).sqrt() as i64);
    if g_old * g_old != n_old || g_new * g_new != n_new {
        bail!("cannot resample a positional embedding of {} tokens to {} (not square grids)", n_old + 1, n_new + 1);
    }
    let grid = resample_grid(&flat.narrow(1, 1, n_old).to_kind(tch::Kind::Float), (g_old, g_old), (g_new, g_new));
    Ok(Tensor::cat(&[flat.narrow(1, 0, 1).to_kind(tch::Kind::Float), grid], 1).reshape(target))
}

/// Moves every variable that starts constant (CoIn's and the Injector's γ = 0, the
/// adapters' zero up-projections, zero biases and offsets, unit norms, BatchNorm
/// statistics) off its value, from libtorch's generator (seed it first for repeatable
/// values). Comparisons run on models treated so: at γ = 0 or a zero up-projection an
/// add-on is multiplied by zero, and a constant hides a transposed, permuted or
/// misassigned tensor (`bench gpu`'s CPU-against-CUDA check, the parity tests).
pub fn perturb_constants(vs: &tch::nn::VarStore) {
    crate::no_grad(|| {
        let mut vars: Vec<_> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        for (name, mut v) in vars {
            if v.min().double_value(&[]) != v.max().double_value(&[]) {
                continue;
            }
            let moved =
                if name.ends_with("running_var") { v.rand_like() * 0.5 + 0.75 } else { &v + v.randn_like() * 0.1 };
            v.copy_(&moved);
        }
    });
}
