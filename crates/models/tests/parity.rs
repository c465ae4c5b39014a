//! Features of the Rust encoders against the reference implementations (timm,
//! open_clip, torchvision) with random weights, saved in the official formats
//! and loaded through the converter.

use crate::common;

use std::path::PathBuf;
use std::sync::OnceLock;

use coinbench_models::*;
use common::*;
use tch::{nn, Device, Tensor};

/// The reference models (MAE/MVP, CLIP, R3M, VC-1, VIP), written once per test binary
/// by one Python process.
fn references() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("coinbench-parity");
        let _ = std::fs::remove_dir_all(&dir);
        run_tool("ref_models.py", &["all", dir.to_str().unwrap(), "--width", "64", "--depth", "2", "--heads", "2"]);
        dir
    })
}

fn tiny_vit(flavour: Flavour) -> EncoderConfig {
    EncoderConfig::Vit { vit: ViTConfig::custom(flavour, 64, 2, 2, 16), addon: AddonConfig::None }
}

fn check(cfg: &EncoderConfig, weights: Weights, reference: &std::path::Path, sizes: &[i64]) {
    check_feature(cfg, weights, reference, "features", sizes)
}

/// `key`: which reference output to compare (`features`, or `projected` for CLIP's `@ proj`).
fn check_feature(cfg: &EncoderConfig, weights: Weights, reference: &std::path::Path, key: &str, sizes: &[i64]) {
    isolate_cache();
    tch::set_num_threads(1);
    let mut vs = nn::VarStore::new(Device::Cpu);
    let enc = build_encoder_with(cfg, vs.root() / "encoder").unwrap();
    load_weights_with(&mut vs, cfg, &weights).unwrap();
    let r = tensor_map(reference);
    for s in sizes {
        let x = &r[&format!("images_{s}")];
        let want = &r[&format!("{key}_{s}")];
        let got = coinbench_models::no_grad(|| enc.forward_t(x, false));
        assert_eq!(got.size(), want.size(), "feature shape at {s}px");
        let e = rel_err(&got, want);
        // Guard against a vacuous comparison: the features are non-trivial and differ per image.
        assert!(want.norm().double_value(&[]) > 1e-3, "reference features are zero");
        assert!(
            rel_err(&want.get(0), &want.get(-1)) > 1e-3 || want.size()[0] == 1,
            "identical features for different images"
        );
        println!("{cfg:?} at {s}px: relative error {e:.2e}");
        assert!(e <= 1e-4, "relative error {e} at {s}px");
    }
}

#[test]
fn mae_layout_matches_timm() {
    let dir = references().join("mae");
    check(
        &tiny_vit(Flavour::Timm),
        Weights::Mvp(dir.join("checkpoint.pth")),
        &dir.join("reference.safetensors"),
        &[224, 160],
    );
}

#[test]
fn clip_layout_matches_open_clip() {
    let dir = references().join("clip");
    check(
        &tiny_vit(Flavour::Clip),
        Weights::Clip(dir.join("checkpoint.pt")),
        &dir.join("reference.safetensors"),
        &[224, 160],
    );
}

/// `@clip-proj`: open_clip's own output, `ln_post(x[:, 0]) @ proj` (the reference's embedding is 32-d).
#[test]
fn clip_projected_feature_matches_open_clip() {
    let dir = references().join("clip");
    let mut cfg = tiny_vit(Flavour::Clip);
    let EncoderConfig::Vit { vit, .. } = &mut cfg else { unreachable!() };
    vit.output_proj = Some(32);
    check_feature(
        &cfg,
        Weights::Clip(dir.join("checkpoint.pt")),
        &dir.join("reference.safetensors"),
        "projected",
        &[224, 160],
    );
    let mut vs = nn::VarStore::new(Device::Cpu);
    assert_eq!(build_encoder_with(&cfg, vs.root() / "encoder").unwrap().feature_dim(), 32);
    // A file without `proj` (a conversion from before it was kept) is refused by name.
    let full = Tensor::read_safetensors(converted_clip()).unwrap();
    let without: Vec<(String, Tensor)> = full.into_iter().filter(|(k, _)| k != "proj").collect();
    let old = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("clip-without-proj.safetensors");
    Tensor::write_safetensors(&without, &old).unwrap();
    let err = load_weights_with(&mut vs, &cfg, &Weights::Safetensors(old)).unwrap_err().to_string();
    assert!(err.contains("proj") && err.contains("coinbench convert"), "{err}");
}

/// The reference CLIP through the converter, once per test binary (tests run in parallel).
fn converted_clip() -> PathBuf {
    static OUT: OnceLock<PathBuf> = OnceLock::new();
    OUT.get_or_init(|| {
        let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("clip-converted.safetensors");
        coinbench_models::weights::convert_checkpoint(
            coinbench_models::weights::SourceFormat::Clip,
            &references().join("clip").join("checkpoint.pt"),
            &out,
        )
        .unwrap();
        out
    })
    .clone()
}

#[test]
fn resnet50_matches_torchvision() {
    let dir = references().join("resnet");
    check(
        &EncoderConfig::ResNet50,
        Weights::R3m(dir.join("checkpoint.pth")),
        &dir.join("reference.safetensors"),
        &[64, 224],
    );
}

/// VC-1's file as eai-vc publishes it (`{'model': …}` with MAE's decoder and mask token;
/// the reference read it back with vc_models' own strict `load_mae_encoder` rule) through
/// the `vc1:` converter, against vc_models' forward. At 224 px only, the size VC-1's
/// config builds it for.
#[test]
fn vc1_layout_matches_vc_models() {
    let dir = references().join("vc1");
    check(
        &tiny_vit(Flavour::Timm),
        Weights::Vc1(dir.join("checkpoint.pth")),
        &dir.join("reference.safetensors"),
        &[224],
    );
}

/// VIP's file as its trainer writes it (DataParallel(VIP)'s state dict under `vip`:
/// `module.convnet.*` with VIP's 2048 → 1024 `fc`; the reference read it back with
/// `load_vip`'s strict rule) through the `vip:` converter, against torchvision's
/// ResNet-50 trunk (the pooled 2048-d feature, VIP's `fc` not applied).
#[test]
fn vip_layout_matches_torchvision() {
    let dir = references().join("vip");
    check(
        &EncoderConfig::ResNet50,
        Weights::Vip(dir.join("checkpoint.pt")),
        &dir.join("reference.safetensors"),
        &[64, 224],
    );
    // Each run's reference is a new file, so its ~100 MB conversion is a new cache entry.
    let cache = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("coinbench-cache").join("checkpoints");
    for entry in std::fs::read_dir(cache).unwrap().flatten() {
        if entry.file_name().to_string_lossy().starts_with("checkpoint-vip-") {
            let _ = std::fs::remove_file(entry.path());
        }
    }
}

/// The paper's ViT-B/16 at full size (the `vit-b16` preset: width 768, 12 blocks, 12
/// heads, 224 px) against timm on two images: what the tiny configurations above cannot
/// show (12 heads' split, the preset's MLP width and norm epsilon). Its 343 MB of weights
/// are timm's state dict written as safetensors (timm's names are the harness's layout;
/// the converters are checked by the tiny cases) and removed afterwards.
#[test]
fn full_size_vit_b16_matches_timm() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("coinbench-parity-vit-b16");
    let _ = std::fs::remove_dir_all(&dir);
    let args = ["timm", dir.to_str().unwrap(), "--width", "768", "--depth", "12", "--heads", "12"];
    run_tool("ref_models.py", &[&args[..], &["--sizes", "224", "--batch", "2"]].concat());
    let weights = Weights::Safetensors(dir.join("weights.safetensors"));
    let cfg = ModelId::parse("vit-b16").unwrap().with_weights(&weights).config();
    check(&cfg, weights, &dir.join("reference.safetensors"), &[224]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn converted_file_loads_as_safetensors_and_records_its_layout() {
    isolate_cache();
    let dir = references().join("clip");
    let w = Weights::Safetensors(converted_clip());
    let id = ModelId::parse("vit-b16").unwrap().with_weights(&w);
    assert_eq!(id.flavour, Flavour::Clip, "the layout comes from the file's metadata");
    check(&tiny_vit(Flavour::Clip), w, &dir.join("reference.safetensors"), &[224]);
}

#[test]
fn block_trace_matches_timm() {
    isolate_cache();
    tch::set_num_threads(1);
    let dir = references().join("mae");
    let cfg = tiny_vit(Flavour::Timm);
    let mut vs = nn::VarStore::new(Device::Cpu);
    let enc = build_encoder_with(&cfg, vs.root() / "encoder").unwrap();
    load_weights_with(&mut vs, &cfg, &Weights::Mvp(dir.join("checkpoint.pth"))).unwrap();
    let r = tensor_map(&dir.join("reference.safetensors"));
    let trace = coinbench_models::no_grad(|| enc.trace(&r["images_224"])).expect("a ViT has a block trace");
    assert_eq!(trace.grid, (14, 14));
    assert_eq!(trace.blocks.len(), 2);
    for (i, (blk, attn)) in trace.blocks.iter().zip(&trace.attentions).enumerate() {
        let (want_blk, want_attn) = (r["blocks_224"].get(i as i64), r["attentions_224"].get(i as i64));
        assert_eq!(attn.size(), want_attn.size(), "block {i} attention shape");
        let (eb, ea) = (rel_err(blk, &want_blk), rel_err(attn, &want_attn));
        println!("block {i}: tokens relative error {eb:.2e}, attention {ea:.2e}");
        assert!(eb <= 1e-4 && ea <= 1e-4, "block {i}: tokens {eb}, attention {ea}");
    }
}
