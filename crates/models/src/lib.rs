//! Encoders for coinbench, in tch: ViT-B/16, L/14, S/16, Ti/16 in the timm/MAE
//! (MVP, VC-1) and OpenAI CLIP layouts, ResNet-50 (R3M, VIP), the Convolution
//! Injector (CoIn) and the baselines the paper compares it with (AdaptFormer,
//! RoboAdapter, ViT-Adapter); and checkpoint loading (parameter and MAC counts are in `analysis::counts`).
//!
//! ```no_run
//! use coinbench_models::*;
//! let id = ModelId::parse("vit-b16+coin")?;
//! let weights = Weights::parse("vc1:/ckpt/vc1_vitb.pth")?;
//! let id = id.with_weights(&weights);
//! let mut vs = tch::nn::VarStore::new(tch::Device::Cpu);
//! let enc = build_encoder(&id, vs.root() / "encoder")?;
//! load_weights(&mut vs, &id, &weights)?;
//! # anyhow::Ok(())
//! ```

pub mod adam;
pub mod adapters;
pub mod coin;
pub mod config;
pub mod convert;
pub mod encoder;
pub mod layers;
pub mod named;
pub mod placement;
pub mod preprocess;
pub mod resnet;
pub mod roles;
pub mod vit;
pub mod vit_adapter;
pub mod weights;

pub use config::{
    AdapterConfig, AdapterPlacement, Addon, AddonConfig, Backbone, CoinConfig, EncoderConfig, Flavour, ModelId,
    Normalization, PyramidLevel, ViTConfig, VitAdapterConfig,
};
pub use encoder::{build_encoder, build_encoder_with, BlockTrace, Encoder};
pub use placement::{build_on, no_grad};
pub use weights::{load_weights, load_weights_with, Weights};
