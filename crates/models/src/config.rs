//! Model identifiers (`vit-b16+coin`, `resnet50`, …) and the configurations
//! they stand for.
//!
//! A [`ModelId`] is what users type; an [`EncoderConfig`] is every size and
//! setting needed to build the module tree. Tests and experiments that need a
//! model no preset describes (a tiny ViT for parity tests, CoIn with a narrow
//! value projection) edit the config and build from it directly.

use std::fmt;

use anyhow::{bail, Result};

/// Which checkpoint family a ViT's module tree follows. The two families hold
/// the same computation up to `ln_pre`, QuickGELU and the norm epsilon, but
/// their parameter names and shapes differ, so the tree is chosen before the
/// weights are read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Flavour {
    /// timm / MAE layout (MVP, VC-1, timm): `patch_embed.proj`, `blocks.N`, `norm`.
    Timm,
    /// OpenAI CLIP visual tower: `conv1`, `ln_pre`, `transformer.resblocks.N`, `ln_post`.
    Clip,
}

/// Image normalisation applied to pixel values scaled to [0, 1].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Normalization {
    pub mean: [f64; 3],
    pub std: [f64; 3],
}

impl Normalization {
    pub const IMAGENET: Normalization = Normalization { mean: [0.485, 0.456, 0.406], std: [0.229, 0.224, 0.225] };
    pub const CLIP: Normalization =
        Normalization { mean: [0.48145466, 0.4578275, 0.40821073], std: [0.26862954, 0.26130258, 0.27577711] };
}

/// Sizes of a plain Vision Transformer.
#[derive(Debug, Clone, PartialEq)]
pub struct ViTConfig {
    pub flavour: Flavour,
    pub width: i64,
    pub depth: usize,
    pub heads: i64,
    pub patch_size: i64,
    /// The image size the positional embedding is laid out for; other sizes
    /// interpolate it at forward time.
    pub image_size: i64,
    pub mlp_hidden: i64,
    pub norm_eps: f64,
    /// CLIP's output projection `proj` (width → this), applied after `ln_post`
    /// when set. `None` keeps the width-wide [CLS] feature before it, which is
    /// what CortexBench's CLIP port feeds the policy (its forward never applies
    /// the head); `@clip-proj` ids set it to OpenAI's embedding width.
    pub output_proj: Option<i64>,
}

impl ViTConfig {
    fn preset(flavour: Flavour, width: i64, depth: usize, heads: i64, patch: i64) -> ViTConfig {
        ViTConfig {
            flavour,
            width,
            depth,
            heads,
            patch_size: patch,
            image_size: 224,
            mlp_hidden: 4 * width,
            norm_eps: match flavour {
                Flavour::Timm => 1e-6,
                Flavour::Clip => 1e-5,
            },
            output_proj: None,
        }
    }
    pub fn vit_base_patch16(flavour: Flavour) -> ViTConfig {
        Self::preset(flavour, 768, 12, 12, 16)
    }
    pub fn vit_large_patch14(flavour: Flavour) -> ViTConfig {
        Self::preset(flavour, 1024, 24, 16, 14)
    }
    /// ViT-L/16: the patch size of the MVP and VC-1 large checkpoints.
    pub fn vit_large_patch16(flavour: Flavour) -> ViTConfig {
        Self::preset(flavour, 1024, 24, 16, 16)
    }
    pub fn vit_small_patch16(flavour: Flavour) -> ViTConfig {
        Self::preset(flavour, 384, 12, 6, 16)
    }
    pub fn vit_tiny_patch16(flavour: Flavour) -> ViTConfig {
        Self::preset(flavour, 192, 12, 3, 16)
    }
    /// A free-form ViT (tests, experiments); the MLP is 4× wide.
    pub fn custom(flavour: Flavour, width: i64, depth: usize, heads: i64, patch: i64) -> ViTConfig {
        Self::preset(flavour, width, depth, heads, patch)
    }
    /// Width of the feature the ViT hands the policy.
    pub fn feature_dim(&self) -> i64 {
        self.output_proj.unwrap_or(self.width)
    }
    pub fn grid(&self) -> i64 {
        self.image_size / self.patch_size
    }
    pub fn normalization(&self) -> Normalization {
        match self.flavour {
            Flavour::Timm => Normalization::IMAGENET,
            Flavour::Clip => Normalization::CLIP,
        }
    }

    /// CLIP's MLPs use QuickGELU (x·σ(1.702x)), as its weights were trained with; timm's GELU.
    pub fn quick_gelu(&self) -> bool {
        self.flavour == Flavour::Clip
    }
}

/// One level of CoIn's feature pyramid (F1 at 1/8, F2 at 1/16, F3 at 1/32).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PyramidLevel {
    F1,
    F2,
    F3,
}

impl PyramidLevel {
    pub fn stride(self) -> i64 {
        match self {
            PyramidLevel::F1 => 8,
            PyramidLevel::F2 => 16,
            PyramidLevel::F3 => 32,
        }
    }
}

/// Convolution Injector settings.
#[derive(Debug, Clone, PartialEq)]
pub struct CoinConfig {
    /// Pyramid levels the injector attends to: all three, or F2 alone (`+coin-f2`).
    pub levels: Vec<PyramidLevel>,
    pub heads: i64,
    pub points: i64,
    /// Width of the deformable attention's value projection. The paper's
    /// counts (+3.1M for ViT-B) fit the full ViT width; its text's "192/256"
    /// does not, so it stays a setting (`None` = ViT width).
    pub value_width: Option<i64>,
    /// Channels of the CNN stem (ViT-Adapter's `conv_inplane`); F1 has 2×, F2 and F3 4×.
    pub cnn_channels: i64,
    /// PEFT variant: bottleneck MLPs of this width on the first `peft_blocks` blocks.
    pub peft_bottleneck: Option<i64>,
    pub peft_blocks: usize,
}

impl CoinConfig {
    pub fn for_vit(vit: &ViTConfig) -> CoinConfig {
        CoinConfig {
            levels: vec![PyramidLevel::F1, PyramidLevel::F2, PyramidLevel::F3],
            heads: vit.heads,
            points: 4,
            value_width: None,
            cnn_channels: 64,
            peft_bottleneck: None,
            peft_blocks: 2,
        }
    }
}

/// Where a bottleneck adapter sits in a block.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AdapterPlacement {
    /// AdaptFormer: parallel to the MLP, reading the MLP branch's input, scaled by 0.1.
    ParallelMlp,
    /// RoboAdapter (Houlsby-style): in series after the MLP, with its own residual.
    SerialMlp,
}

#[derive(Debug, Clone, PartialEq)]
pub struct AdapterConfig {
    pub placement: AdapterPlacement,
    pub bottleneck: i64,
    /// Output scale (AdaptFormer's fixed 0.1; 1.0 for serial adapters).
    pub scale: f64,
    /// Blocks that carry an adapter (all by default).
    pub blocks: Vec<usize>,
}

/// ViT-Adapter (Chen et al. 2023) settings, as used by the CoIn paper's comparison.
#[derive(Debug, Clone, PartialEq)]
pub struct VitAdapterConfig {
    pub cnn_channels: i64,
    pub heads: i64,
    pub points: i64,
    /// Value-projection width as a fraction of the ViT width (ViT-Adapter's `deform_ratio`).
    pub deform_ratio: f64,
    /// Hidden width of the extractor's ConvFFN as a fraction of the ViT width.
    pub cffn_ratio: f64,
    /// Blocks covered by each interaction, e.g. `[[0,2],[3,5],[6,8],[9,11]]`.
    pub interactions: Vec<(usize, usize)>,
    /// Extractors after the last interaction (ViT-Adapter's `use_extra_extractor` adds 2).
    pub extra_extractors: usize,
}

impl VitAdapterConfig {
    /// The comparison preset. No ViT-Adapter-B layout reproduces both of the
    /// paper's counts (103.2M, 26.07 GMACs): ViT-Adapter's defaults (value
    /// width D, 2 extra extractors, dense head) give 105.4M / 30.2G, its
    /// ViT-Adapter-B detection config (value width D/2) 99.5M / 26.6G. Value
    /// width D with one extra extractor and no dense head gives 101.4M / 27.0G,
    /// within 2% and 4% of both; the fields keep the other layouts reachable.
    pub fn for_vit(vit: &ViTConfig) -> VitAdapterConfig {
        let d = vit.depth;
        let q = (d / 4).max(1);
        let interactions =
            (0..4.min(d)).map(|i| (i * q, if i == 3.min(d - 1) { d - 1 } else { (i + 1) * q - 1 })).collect();
        VitAdapterConfig {
            cnn_channels: 64,
            heads: vit.heads,
            points: 4,
            deform_ratio: 1.0,
            cffn_ratio: 0.25,
            interactions,
            extra_extractors: 1,
        }
    }
}

/// Where the added modules live, relative to the encoder's root: beside the
/// backbone's tree, so a checkpoint of the plain backbone loads unchanged and the
/// loader knows which variables no checkpoint holds.
pub const COIN_ROOT: &str = "coin";
pub const ADAPTERS_ROOT: &str = "adapters";
pub const VIT_ADAPTER_ROOT: &str = "vit_adapter";

/// Whether a variable (named relative to the encoder's root) belongs to an added module.
pub fn is_added_param(relative_name: &str) -> bool {
    [COIN_ROOT, ADAPTERS_ROOT, VIT_ADAPTER_ROOT]
        .iter()
        .any(|root| relative_name.strip_prefix(root).is_some_and(|rest| rest.starts_with('.')))
}

/// What is added to the plain ViT.
#[derive(Debug, Clone, PartialEq)]
pub enum AddonConfig {
    None,
    Coin(CoinConfig),
    Adapters(AdapterConfig),
    VitAdapter(VitAdapterConfig),
}

/// Everything needed to build an encoder's module tree.
#[derive(Debug, Clone, PartialEq)]
pub enum EncoderConfig {
    Vit { vit: ViTConfig, addon: AddonConfig },
    ResNet50,
}

impl EncoderConfig {
    pub fn vit(&self) -> Option<&ViTConfig> {
        match self {
            EncoderConfig::Vit { vit, .. } => Some(vit),
            EncoderConfig::ResNet50 => None,
        }
    }
}

/// The backbone named by the first part of a model id.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Backbone {
    VitB16,
    VitL14,
    VitL16,
    VitS16,
    VitTi16,
    ResNet50,
}

/// The add-on named after `+` in a model id.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Addon {
    None,
    Coin,
    /// Single-scale CoIn (F2 only).
    CoinF2,
    /// CoIn for parameter-efficient finetuning: CoIn plus bottleneck MLPs on the first two blocks.
    CoinPeft,
    AdaptFormer(i64),
    RoboAdapter(i64),
    VitAdapter,
}

const BACKBONES: &[(&str, Backbone)] = &[
    ("vit-b16", Backbone::VitB16),
    ("vit-l14", Backbone::VitL14),
    ("vit-l16", Backbone::VitL16),
    ("vit-s16", Backbone::VitS16),
    ("vit-ti16", Backbone::VitTi16),
    ("resnet50", Backbone::ResNet50),
];

const ADDONS: &[(&str, Addon)] = &[
    ("coin", Addon::Coin),
    ("coin-f2", Addon::CoinF2),
    ("coin-peft", Addon::CoinPeft),
    ("adaptformer64", Addon::AdaptFormer(64)),
    ("roboadapter64", Addon::RoboAdapter(64)),
    ("roboadapter192", Addon::RoboAdapter(192)),
    ("vitadapter", Addon::VitAdapter),
];

/// A model as users name it: `vit-b16`, `vit-b16+coin`, `vit-l14+coin-f2`,
/// `resnet50`, … An optional `@clip` / `@timm` suffix fixes the checkpoint
/// layout; without it a ViT is built in the timm/MAE layout, and
/// [`ModelId::with_weights`] switches it to CLIP when CLIP weights are given.
/// `@clip-proj` is the CLIP layout with OpenAI's output projection applied
/// (`ln_post(x[:, 0]) @ proj`, 512-d for ViT-B/16, 768-d for ViT-L/14).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ModelId {
    pub backbone: Backbone,
    pub addon: Addon,
    pub flavour: Flavour,
    /// CLIP's projected feature instead of the [CLS] feature before `proj`.
    pub clip_proj: bool,
}

/// OpenAI CLIP's embedding width (the output of `visual.proj`) for a backbone.
/// ViT-B/16 and ViT-L/14 are OpenAI's; the other backbones have no CLIP
/// release, so their projection is square (tests, experiments).
fn clip_embed_dim(backbone: Backbone, width: i64) -> i64 {
    match backbone {
        Backbone::VitB16 => 512,
        Backbone::VitL14 | Backbone::VitL16 => 768,
        _ => width,
    }
}

impl ModelId {
    /// Every valid id (without flavour suffix), for help texts and error messages.
    pub fn valid_ids() -> Vec<String> {
        let mut ids = Vec::new();
        for (b, bb) in BACKBONES {
            ids.push(b.to_string());
            if *bb != Backbone::ResNet50 {
                for (a, _) in ADDONS {
                    ids.push(format!("{b}+{a}"));
                }
            }
        }
        ids
    }

    pub fn parse(s: &str) -> Result<ModelId> {
        let s = s.trim();
        let (body, flavour, clip_proj) = match s.rsplit_once('@') {
            Some((body, "clip")) => (body, Some(Flavour::Clip), false),
            Some((body, "clip-proj")) => (body, Some(Flavour::Clip), true),
            Some((body, "timm")) | Some((body, "mae")) => (body, Some(Flavour::Timm), false),
            Some((_, other)) => {
                bail!("unknown layout suffix '@{other}' in model id '{s}' (use @clip, @clip-proj or @timm)")
            }
            None => (s, None, false),
        };
        let (bb, addon) = match body.split_once('+') {
            Some((bb, addon)) => (bb, Some(addon)),
            None => (body, None),
        };
        let invalid = || {
            let ids = Self::valid_ids();
            let nearest = coinbench_core::vocab::nearest(body, &ids)
                .map(|id| format!("did you mean '{id}'? "))
                .unwrap_or_default();
            anyhow::anyhow!(
                "unknown model id '{s}'; {nearest}valid ids: {} (optionally with @clip, @clip-proj or @timm)",
                ids.join(", ")
            )
        };
        let backbone =
            BACKBONES.iter().find(|(n, _)| n.eq_ignore_ascii_case(bb)).map(|(_, b)| *b).ok_or_else(invalid)?;
        let addon = match addon {
            None => Addon::None,
            Some(a) => ADDONS.iter().find(|(n, _)| n.eq_ignore_ascii_case(a)).map(|(_, x)| *x).ok_or_else(invalid)?,
        };
        if backbone == Backbone::ResNet50 && (addon != Addon::None || flavour == Some(Flavour::Clip)) {
            return Err(invalid());
        }
        Ok(ModelId { backbone, addon, flavour: flavour.unwrap_or(Flavour::Timm), clip_proj })
    }

    /// The variant to build for parameter-efficient finetuning: CoIn gets its
    /// bottleneck MLPs (`+coin-peft`); other models are unchanged.
    pub fn peft_variant(self) -> ModelId {
        match self.addon {
            Addon::Coin => ModelId { addon: Addon::CoinPeft, ..self },
            _ => self,
        }
    }

    pub fn is_vit(&self) -> bool {
        self.backbone != Backbone::ResNet50
    }

    pub fn config(&self) -> EncoderConfig {
        let f = self.flavour;
        let mut vit = match self.backbone {
            Backbone::VitB16 => ViTConfig::vit_base_patch16(f),
            Backbone::VitL14 => ViTConfig::vit_large_patch14(f),
            Backbone::VitL16 => ViTConfig::vit_large_patch16(f),
            Backbone::VitS16 => ViTConfig::vit_small_patch16(f),
            Backbone::VitTi16 => ViTConfig::vit_tiny_patch16(f),
            Backbone::ResNet50 => return EncoderConfig::ResNet50,
        };
        if self.clip_proj && f == Flavour::Clip {
            vit.output_proj = Some(clip_embed_dim(self.backbone, vit.width));
        }
        let addon = addon_config(self.addon, &vit);
        EncoderConfig::Vit { vit, addon }
    }
}

/// The add-on's configuration for a given ViT.
pub fn addon_config(addon: Addon, vit: &ViTConfig) -> AddonConfig {
    let all_blocks: Vec<usize> = (0..vit.depth).collect();
    match addon {
        Addon::None => AddonConfig::None,
        Addon::Coin => AddonConfig::Coin(CoinConfig::for_vit(vit)),
        Addon::CoinF2 => AddonConfig::Coin(CoinConfig { levels: vec![PyramidLevel::F2], ..CoinConfig::for_vit(vit) }),
        Addon::CoinPeft => AddonConfig::Coin(CoinConfig { peft_bottleneck: Some(64), ..CoinConfig::for_vit(vit) }),
        Addon::AdaptFormer(b) => AddonConfig::Adapters(AdapterConfig {
            placement: AdapterPlacement::ParallelMlp,
            bottleneck: b,
            scale: 0.1,
            blocks: all_blocks,
        }),
        Addon::RoboAdapter(b) => AddonConfig::Adapters(AdapterConfig {
            placement: AdapterPlacement::SerialMlp,
            bottleneck: b,
            scale: 1.0,
            blocks: all_blocks,
        }),
        Addon::VitAdapter => AddonConfig::VitAdapter(VitAdapterConfig::for_vit(vit)),
    }
}

impl fmt::Display for ModelId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let bb = BACKBONES.iter().find(|(_, b)| *b == self.backbone).map(|(n, _)| *n).unwrap_or("?");
        write!(f, "{bb}")?;
        if let Some((name, _)) = ADDONS.iter().find(|(_, a)| *a == self.addon) {
            write!(f, "+{name}")?;
        }
        match (self.flavour, self.clip_proj) {
            (Flavour::Clip, true) => write!(f, "@clip-proj")?,
            (Flavour::Clip, false) => write!(f, "@clip")?,
            (Flavour::Timm, _) => {}
        }
        Ok(())
    }
}

impl std::str::FromStr for ModelId {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        ModelId::parse(s)
    }
}
