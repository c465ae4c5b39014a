//! The add-ons (CoIn, ViT-Adapter, AdaptFormer, RoboAdapter) against references written
//! independently of the harness from the upstream code and the papers
//! (`python/tools/ref_addons.py`, whose docstring names each source), not against the
//! project's own Python port.
//!
//! Each case builds a small model (width 64, 2–3 blocks), moves every constant off its
//! initial value (γ = 0 and zero up-projections would switch the add-on off) and makes
//! the add-on's contribution large, saves the variables under the harness's names, and
//! compares the Rust [CLS] feature with the reference's. Each case also checks that the
//! add-on changes the feature (against the reference's plain ViT) and that references
//! with one thing changed (γ or the scale, the placement, the offsets' normaliser) are
//! far from the Rust feature, so a match means the add-on, its scale and its place.

use crate::common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use coinbench_models::coin::{grid_centres, Injector};
use coinbench_models::config::{addon_config, PyramidLevel, VitAdapterConfig};
use coinbench_models::*;
use common::*;
use serde_json::{json, Value};
use tch::{nn, Device, Kind, Tensor};

/// The Rust features against the reference (f64), as parity.rs.
const TOL: f64 = 1e-4;
/// What the guard and every control must exceed: 100× the tolerance, so that a control
/// that passes shows the comparison can tell that change apart by a wide margin.
const APART: f64 = 1e-2;
const WIDTH: i64 = 64;
const HEADS: i64 = 4;
/// Non-square images: a 4×6 patch grid and 8×12, 4×6, 2×3 pyramid maps. With square
/// maps a swap of width and height (offset normaliser, reshapes) would go unseen.
const IMAGE: (i64, i64) = (64, 96);

fn vit(depth: usize) -> ViTConfig {
    ViTConfig::custom(Flavour::Timm, WIDTH, depth, HEADS, 16)
}

/// The sizes the reference needs; the constants upstream fixes are the reference's own.
fn backbone_json(kind: &str, v: &ViTConfig) -> Value {
    json!({"kind": kind, "width": v.width, "depth": v.depth, "heads": v.heads, "patch": v.patch_size,
           "image_size": v.image_size})
}

fn merge(mut a: Value, b: Value) -> Value {
    a.as_object_mut().unwrap().extend(b.as_object().unwrap().clone());
    a
}

/// The encoder cases: name, harness config, what the reference is told.
fn encoder_cases() -> Vec<(&'static str, EncoderConfig, Value)> {
    let mut out = Vec::new();
    for (name, levels) in
        [("coin", vec![PyramidLevel::F1, PyramidLevel::F2, PyramidLevel::F3]), ("coin_f2", vec![PyramidLevel::F2])]
    {
        let v = vit(2);
        let AddonConfig::Coin(mut c) = addon_config(Addon::Coin, &v) else { unreachable!() };
        // A narrow CNN keeps the case fast; a value width below D exercises the
        // attention's value projection as the paper's "hidden dimension" does.
        c.cnn_channels = 16;
        c.value_width = Some(32);
        c.levels = levels;
        let j = json!({"cnn_channels": c.cnn_channels, "deform_heads": c.heads, "value_width": 32,
                       "levels": c.levels.iter().map(|l| l.stride()).collect::<Vec<_>>()});
        assert_eq!(c.points, 4, "the reference fixes CoIn's 4 points from the paper");
        out.push((
            name,
            EncoderConfig::Vit { vit: v.clone(), addon: AddonConfig::Coin(c) },
            merge(backbone_json(name, &v), j),
        ));
    }
    let v = vit(3);
    let a = VitAdapterConfig { cnn_channels: 16, deform_ratio: 0.5, ..VitAdapterConfig::for_vit(&v) };
    assert!(a.interactions.len() == 3 && a.extra_extractors > 0, "{a:?}");
    let j = json!({"cnn_channels": a.cnn_channels, "deform_heads": a.heads, "points": a.points,
                   "deform_ratio": a.deform_ratio, "cffn_ratio": a.cffn_ratio,
                   "interactions": a.interactions, "extra_extractors": a.extra_extractors});
    out.push((
        "vit_adapter",
        EncoderConfig::Vit { vit: v.clone(), addon: AddonConfig::VitAdapter(a) },
        merge(backbone_json("vit_adapter", &v), j),
    ));
    for (name, addon) in [("adaptformer", Addon::AdaptFormer(16)), ("roboadapter", Addon::RoboAdapter(16))] {
        let v = vit(3);
        let AddonConfig::Adapters(a) = addon_config(addon, &v) else { unreachable!() };
        // The scale is not passed: the reference applies AdaptFormer's 0.1 (and none for
        // RoboAdapter) itself.
        let j = json!({"bottleneck": a.bottleneck, "blocks": a.blocks});
        out.push((
            name,
            EncoderConfig::Vit { vit: v.clone(), addon: AddonConfig::Adapters(a) },
            merge(backbone_json(name, &v), j),
        ));
    }
    out
}

fn save(dir: &Path, vs: &nn::VarStore, inputs: &[(&str, &Tensor)], config: &Value, rust: &Tensor) {
    std::fs::create_dir_all(dir).unwrap();
    let mut named: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    named.extend(inputs.iter().map(|(k, t)| (format!("input.{k}"), t.shallow_clone())));
    Tensor::write_safetensors(&named, dir.join("weights.safetensors")).unwrap();
    Tensor::write_safetensors(&[("features", rust)], dir.join("rust.safetensors")).unwrap();
    std::fs::write(dir.join("config.json"), serde_json::to_string_pretty(config).unwrap()).unwrap();
}

/// After `perturb_constants` γ and the up-projections are N(0, 0.1²); scaled to
/// N(0, 1) and N(0, 0.5²) the add-on moves the [CLS] feature by several percent (it
/// reaches [CLS] through the blocks' attention only), so that the controls (γ doubled,
/// a scale of 1 for 0.1, …) move it far beyond the tolerance.
fn emphasise_addon(vs: &nn::VarStore) {
    coinbench_models::no_grad(|| {
        for (name, mut v) in vs.variables() {
            if name.ends_with(".gamma") {
                let _ = v.g_mul_scalar_(10.0);
            } else if name.contains(".up.") {
                let _ = v.g_mul_scalar_(5.0);
            }
        }
    });
}

/// Every case written and the reference run once per test binary (one Python process:
/// importing torch and timm is most of its time).
fn cases() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        tch::set_num_threads(1);
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("coinbench-addon-reference");
        let _ = std::fs::remove_dir_all(&dir);
        tch::manual_seed(17);
        let images = Tensor::randn([2, 3, IMAGE.0, IMAGE.1], (Kind::Float, Device::Cpu));
        for (i, (name, cfg, json)) in encoder_cases().into_iter().enumerate() {
            let vs = nn::VarStore::new(Device::Cpu);
            tch::manual_seed(100 + i as i64);
            let enc = build_encoder_with(&cfg, vs.root()).unwrap();
            perturb_constants(&vs, 200 + i as i64);
            emphasise_addon(&vs);
            let got = coinbench_models::no_grad(|| enc.forward_t(&images, false));
            save(&dir.join(name), &vs, &[("images", &images)], &json, &got);
        }
        write_injector_case(&dir.join("injector"));
        run_tool("ref_addons.py", &[dir.to_str().unwrap()]);
        dir
    })
}

/// The Injector alone, on inputs of its own: three non-square levels, a 3×5 query
/// grid, offsets of several pixels so that points fall between pixels and off the maps.
const INJ_SHAPES: [(i64, i64); 3] = [(6, 10), (3, 5), (2, 3)];

fn write_injector_case(dir: &Path) {
    let (d, dv, m, k) = (32i64, 16i64, 4i64, 4i64);
    let vs = nn::VarStore::new(Device::Cpu);
    let inj = Injector::new(&(vs.root() / "inj"), d, dv, m, INJ_SHAPES.len() as i64, k);
    perturb_constants(&vs, 300);
    randomize(&vs, 301, 0.2);
    coinbench_models::no_grad(|| {
        let _ = vs.variables()["inj.attn.sampling_offsets.weight"].shallow_clone().g_mul_scalar_(8.0);
        let _ = vs.variables()["inj.gamma"].shallow_clone().g_mul_scalar_(5.0);
    });
    tch::manual_seed(302);
    let query = Tensor::randn([2, 15, d], (Kind::Float, Device::Cpu));
    let s: i64 = INJ_SHAPES.iter().map(|(h, w)| h * w).sum();
    let feat = Tensor::randn([2, s, d], (Kind::Float, Device::Cpu));
    let reference = grid_centres(3, 5, Device::Cpu);
    let got = coinbench_models::no_grad(|| inj.forward(&query, &reference, &feat, &INJ_SHAPES));
    let config = json!({"kind": "injector", "width": d, "value_width": dv, "deform_heads": m, "points": k,
                        "shapes": INJ_SHAPES});
    save(dir, &vs, &[("query", &query), ("feat", &feat), ("reference", &reference)], &config, &got);
}

/// The Rust feature against the reference, the guard and the controls. `plain` is what
/// the output would be without the add-on; `controls` are exactly the reference's.
fn check(case: &str, plain: Option<&Tensor>, controls: &[&str]) {
    let dir = cases().join(case);
    let got = tensor_map(&dir.join("rust.safetensors")).remove("features").unwrap();
    let r: HashMap<String, Tensor> = tensor_map(&dir.join("reference.safetensors"));
    let want = &r["features"];
    assert_eq!(got.size(), want.size(), "{case}: feature shape");
    let e = rel_err(&got, want);
    let plain = plain.unwrap_or_else(|| &r["plain"]);
    let effect = rel_err(plain, want);
    let per_image = rel_err(&want.get(0), &want.get(1));
    println!("{case}: relative error {e:.2e}; the add-on moves the output by {effect:.2e}");
    let mut written: Vec<&str> = r.keys().filter_map(|k| k.strip_prefix("control_")).collect();
    written.sort_unstable();
    let mut listed = controls.to_vec();
    listed.sort_unstable();
    assert_eq!(written, listed, "{case}: the reference's controls are not the ones this test checks");
    let mut far = Vec::new();
    for c in controls {
        let d = rel_err(&got, &r[&format!("control_{c}")]);
        println!("{case}: control {c} is {d:.2e} from the harness");
        far.push((c, d));
    }
    assert!(e <= TOL, "{case}: relative error {e:.3e} to the reference (tolerance {TOL:e})");
    assert!(effect > APART, "{case}: the add-on moves the output by only {effect:.3e}: the comparison is vacuous");
    assert!(per_image > APART, "{case}: the two images give the same output");
    for (c, d) in far {
        assert!(d > APART, "{case}: control {c} is only {d:.3e} from the harness: the test cannot tell it apart");
    }
}

#[test]
fn injector_matches_upstream_deformable_attention() {
    let dir = cases().join("injector");
    // Without the injection the output would be the query itself.
    let query = tensor_map(&dir.join("weights.safetensors")).remove("input.query").unwrap();
    check("injector", Some(&query), &["gamma_x2", "offsets_hw_swapped"]);
}

#[test]
fn coin_matches_its_paper_reference() {
    check("coin", None, &["after_first_block", "gamma_x2", "inject_cls_too", "offsets_hw_swapped"]);
}

#[test]
fn coin_f2_matches_its_paper_reference() {
    check("coin_f2", None, &["after_first_block", "gamma_x2", "inject_cls_too", "offsets_hw_swapped"]);
}

#[test]
fn vit_adapter_matches_upstream_reference() {
    check("vit_adapter", None, &["gamma_x2", "no_extractors", "offsets_hw_swapped"]);
}

#[test]
fn adaptformer_matches_upstream_block() {
    check("adaptformer", None, &["next_block", "reads_norm2", "scale_1", "serial"]);
}

#[test]
fn roboadapter_matches_houlsby_placement() {
    check("roboadapter", None, &["after_residual", "houlsby_gelu", "next_block", "on_attention", "parallel"]);
}
