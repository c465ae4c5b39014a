//! CoIn: identity at initialisation, the deformable attention against a
//! per-point bilinear loop, and gradients reaching every CoIn parameter.

use crate::common;

use coinbench_models::coin::{grid_centres, Injector};
use coinbench_models::*;
use common::*;
use tch::{nn, Device, Kind, Tensor};

fn tiny(flavour: Flavour, addon: Addon) -> EncoderConfig {
    let vit = ViTConfig::custom(flavour, 64, 2, 4, 16);
    let addon = coinbench_models::config::addon_config(addon, &vit);
    EncoderConfig::Vit { vit, addon }
}

fn images(n: i64, size: i64) -> Tensor {
    tch::manual_seed(7);
    Tensor::randn([n, 3, size, size], (Kind::Float, Device::Cpu))
}

/// ViT+CoIn at init against the same ViT without CoIn: bit-identical features. Then
/// each parameter that makes the add-on the identity (see [`zero_at_init`]), made
/// non-zero on its own, must move the features: an add-on that is not wired into the
/// forward at all would pass the identity check alone.
fn identity_at_init(flavour: Flavour, addon: Addon) {
    tch::set_num_threads(1);
    let with = tiny(flavour, addon);
    let plain = tiny(flavour, Addon::None);
    let vs_coin = nn::VarStore::new(Device::Cpu);
    let enc_coin = build_encoder_with(&with, vs_coin.root()).unwrap();
    randomize_backbone(&vs_coin);
    let mut vs_plain = nn::VarStore::new(Device::Cpu);
    let enc_plain = build_encoder_with(&plain, vs_plain.root()).unwrap();
    vs_plain.copy(&vs_coin).unwrap();
    let x = images(2, 64);
    for train in [false, true] {
        let a = coinbench_models::no_grad(|| enc_coin.forward_t(&x, train));
        let b = coinbench_models::no_grad(|| enc_plain.forward_t(&x, train));
        assert!(
            a.equal(&b),
            "{addon:?} ({flavour:?}, train={train}) changes the features at init: {}",
            rel_err(&a, &b)
        );
    }
    let base = coinbench_models::no_grad(|| enc_coin.forward_t(&x, false));
    let mut zeros: Vec<(String, Tensor)> = vs_coin.variables().into_iter().filter(|(n, _)| zero_at_init(n)).collect();
    zeros.sort_by(|a, b| a.0.cmp(&b.0));
    assert!(!zeros.is_empty(), "{addon:?} has no zero-initialised parameter to wire-check");
    tch::manual_seed(11);
    for (name, v) in &zeros {
        let at_init = v.copy();
        assert_eq!(at_init.abs().max().double_value(&[]), 0.0, "{name} starts at zero");
        coinbench_models::no_grad(|| v.shallow_clone().copy_(&(Tensor::randn_like(v) * 0.1)));
        let moved = coinbench_models::no_grad(|| enc_coin.forward_t(&x, false));
        coinbench_models::no_grad(|| v.shallow_clone().copy_(&at_init));
        let e = rel_err(&moved, &base);
        assert!(e > 1e-4, "{addon:?} ({flavour:?}): {name} made non-zero moves the features by only {e:.1e}");
    }
}

/// What keeps an add-on the identity at init: the adapters' up-projections (AdaptFormer's
/// "lora" init) and the injectors' γ (CoIn, ViT-Adapter).
fn zero_at_init(name: &str) -> bool {
    name.ends_with(".up.weight") || name.ends_with("injector.gamma")
}

/// Random backbone weights (the adapters' zero up-projections and γ stay as built).
fn randomize_backbone(vs: &nn::VarStore) {
    tch::manual_seed(3);
    coinbench_models::no_grad(|| {
        for (name, mut v) in vs.variables() {
            if !["coin.", "adapters.", "vit_adapter."].iter().any(|r| name.starts_with(r)) {
                let _ = v.g_add_(&(Tensor::randn_like(&v) * 0.05));
            }
        }
    });
}

#[test]
fn coin_is_the_identity_at_init() {
    identity_at_init(Flavour::Timm, Addon::Coin);
    identity_at_init(Flavour::Clip, Addon::Coin);
    identity_at_init(Flavour::Timm, Addon::CoinF2);
    identity_at_init(Flavour::Timm, Addon::CoinPeft);
}

#[test]
fn adapters_are_the_identity_at_init() {
    identity_at_init(Flavour::Timm, Addon::AdaptFormer(64));
    identity_at_init(Flavour::Timm, Addon::RoboAdapter(64));
    identity_at_init(Flavour::Clip, Addon::VitAdapter);
}

/// Bilinear sample of channel-last `map` (h, w, c) at normalised (x, y),
/// `align_corners=false`, zero outside.
#[allow(clippy::too_many_arguments)] // the reference loop's own variables, kept flat to read like grid_sample
fn bilinear(map: &[f64], h: usize, w: usize, c: usize, x: f64, y: f64, out: &mut [f64], weight: f64) {
    let px = x * w as f64 - 0.5;
    let py = y * h as f64 - 0.5;
    let (x0, y0) = (px.floor(), py.floor());
    let (fx, fy) = (px - x0, py - y0);
    for (dy, wy) in [(0.0, 1.0 - fy), (1.0, fy)] {
        for (dx, wx) in [(0.0, 1.0 - fx), (1.0, fx)] {
            let (xi, yi) = (x0 + dx, y0 + dy);
            if xi < 0.0 || yi < 0.0 || xi >= w as f64 || yi >= h as f64 {
                continue;
            }
            let base = (yi as usize * w + xi as usize) * c;
            for ch in 0..c {
                out[ch] += weight * wy * wx * map[base + ch];
            }
        }
    }
}

fn to_vec(t: &Tensor) -> Vec<f64> {
    Vec::<f64>::try_from(t.to_kind(Kind::Double).flatten(0, -1)).unwrap()
}

fn lin(x: &Tensor, w: &Tensor, b: &Tensor) -> Tensor {
    x.to_kind(Kind::Double).matmul(&w.to_kind(Kind::Double).tr()) + b.to_kind(Kind::Double)
}

#[test]
fn deformable_attention_matches_a_per_point_loop() {
    tch::set_num_threads(1);
    let (d, dv, m, l, k) = (32i64, 16i64, 4i64, 3i64, 4i64);
    let shapes = [(8i64, 8i64), (4, 4), (2, 3)];
    let vs = nn::VarStore::new(Device::Cpu);
    let inj = Injector::new(&(vs.root() / "inj"), d, dv, m, l, k);
    randomize(&vs, 11, 0.3);
    // Offsets of a few pixels so that points fall between pixels and off the maps' edges.
    coinbench_models::no_grad(|| {
        let vars = vs.variables();
        let mut w = vars["inj.attn.sampling_offsets.weight"].shallow_clone();
        let _ = w.g_mul_scalar_(8.0);
    });
    let (b, lq) = (2i64, 6i64);
    tch::manual_seed(5);
    let query = Tensor::randn([b, lq, d], (Kind::Float, Device::Cpu));
    let s: i64 = shapes.iter().map(|(h, w)| h * w).sum();
    let feat = Tensor::randn([b, s, d], (Kind::Float, Device::Cpu));
    let reference = grid_centres(2, 3, Device::Cpu);
    let got = coinbench_models::no_grad(|| inj.forward(&query, &reference, &feat, &shapes));

    // Independent evaluation from the raw parameters, in f64.
    let v = vs.variables();
    let p = |n: &str| v[&format!("inj.{n}")].shallow_clone();
    let ln = |x: &Tensor, n: &str| {
        let x = x.to_kind(Kind::Double);
        let mu = x.mean_dim(-1, true, Kind::Double);
        let var = (&x - &mu).square().mean_dim(-1, true, Kind::Double);
        (&x - &mu) / (var + 1e-6).sqrt() * p(&format!("{n}.weight")).to_kind(Kind::Double)
            + p(&format!("{n}.bias")).to_kind(Kind::Double)
    };
    let q = ln(&query, "query_norm");
    let f = ln(&feat, "feat_norm");
    let value = to_vec(&lin(&f, &p("attn.value_proj.weight"), &p("attn.value_proj.bias"))); // (B, S, Dv)
    let offsets = to_vec(&lin(&q, &p("attn.sampling_offsets.weight"), &p("attn.sampling_offsets.bias")));
    let logits = to_vec(&lin(&q, &p("attn.attention_weights.weight"), &p("attn.attention_weights.bias")));
    let refs = to_vec(&reference);
    let dh = (dv / m) as usize;
    let (bu, lqu, mu, lu, ku, dvu) = (b as usize, lq as usize, m as usize, l as usize, k as usize, dv as usize);
    let mut mixed = vec![0.0; bu * lqu * dvu];
    let (mut sampled, mut outside) = (0usize, 0usize);
    for bi in 0..bu {
        for qi in 0..lqu {
            for h in 0..mu {
                let base = ((bi * lqu + qi) * mu + h) * lu * ku;
                let mx = (0..lu * ku).map(|j| logits[base + j]).fold(f64::MIN, f64::max);
                let z: f64 = (0..lu * ku).map(|j| (logits[base + j] - mx).exp()).sum();
                let mut start = 0;
                for (li, &(hh, ww)) in shapes.iter().enumerate() {
                    let (hh, ww) = (hh as usize, ww as usize);
                    // This head's channels of this level, channel-last.
                    let mut map = vec![0.0; hh * ww * dh];
                    for pix in 0..hh * ww {
                        for ch in 0..dh {
                            map[pix * dh + ch] = value[(bi * s as usize + start + pix) * dvu + h * dh + ch];
                        }
                    }
                    start += hh * ww;
                    for pi in 0..ku {
                        let j = li * ku + pi;
                        let a = (logits[base + j] - mx).exp() / z;
                        let o = (base + j) * 2;
                        let x = refs[qi * 2] + offsets[o] / ww as f64;
                        let y = refs[qi * 2 + 1] + offsets[o + 1] / hh as f64;
                        sampled += 1;
                        // A point whose bilinear footprint leaves the map reads zero padding.
                        let (px, py) = (x * ww as f64 - 0.5, y * hh as f64 - 0.5);
                        if px < 0.0 || py < 0.0 || px > (ww - 1) as f64 || py > (hh - 1) as f64 {
                            outside += 1;
                        }
                        let out = &mut mixed[(bi * lqu + qi) * dvu + h * dh..(bi * lqu + qi) * dvu + (h + 1) * dh];
                        bilinear(&map, hh, ww, dh, x, y, out, a);
                    }
                }
            }
        }
    }
    let mixed = Tensor::from_slice(&mixed).reshape([b, lq, dv]);
    let attn = lin(&mixed, &p("attn.output_proj.weight"), &p("attn.output_proj.bias"));
    let want = query.to_kind(Kind::Double) + p("gamma").to_kind(Kind::Double) * attn;
    let err = (&got.to_kind(Kind::Double) - &want).abs().max().double_value(&[]);
    let scale = want.abs().max().double_value(&[]);
    println!("injector vs loop: max abs error {err:.2e} (scale {scale:.2})");
    assert!(err <= 1e-5 * scale.max(1.0), "max abs error {err}");
    // Some points must have landed (partly) outside a map for the zero padding to be exercised.
    println!("{outside} of {sampled} sampling points reach outside their map");
    assert!(outside > 0 && outside < sampled, "{outside} of {sampled} points outside: the padding is not tested");
}

#[test]
fn every_coin_parameter_gets_a_gradient() {
    tch::set_num_threads(1);
    for addon in [Addon::Coin, Addon::CoinF2] {
        let cfg = tiny(Flavour::Timm, addon);
        let vs = nn::VarStore::new(Device::Cpu);
        let enc = build_encoder_with(&cfg, vs.root() / "enc").unwrap();
        let x = images(2, 64);
        // At init γ = 0: γ itself still learns.
        let y = enc.forward_t(&x, true).square().sum(Kind::Float);
        y.backward();
        let gamma = &vs.variables()["enc.coin.injector.gamma"];
        assert!(gamma.grad().defined() && gamma.grad().abs().sum(Kind::Float).double_value(&[]) > 0.0);
        // With γ ≠ 0 and random weights (at init the zero offset and attention
        // weights hide the query from its norm) every CoIn parameter gets a gradient.
        coinbench_models::no_grad(|| {
            let mut g = gamma.shallow_clone();
            let _ = g.fill_(0.5);
            for (name, mut v) in vs.variables() {
                if enc.is_added(&name) && v.requires_grad() {
                    let _ = v.g_add_(&(Tensor::randn_like(&v) * 0.02));
                }
            }
        });
        for (_, v) in vs.variables() {
            let mut g = v.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
        let y = enc.forward_t(&x, true).square().sum(Kind::Float);
        y.backward();
        let mut names: Vec<_> =
            vs.variables().into_iter().filter(|(n, v)| enc.is_added(n) && v.requires_grad()).collect();
        names.sort_by(|a, b| a.0.cmp(&b.0));
        assert!(names.len() > 20, "CoIn has {} parameters?", names.len());
        for (name, v) in names {
            let g = v.grad();
            assert!(g.defined(), "{name} ({addon:?}) got no gradient");
            let n = g.abs().sum(Kind::Float).double_value(&[]);
            assert!(n > 0.0 && n.is_finite(), "{name} ({addon:?}) gradient norm {n}");
        }
    }
}

/// The block trace of ViT+CoIn starts after the injection: with γ ≠ 0 its
/// embedded patch tokens (not [CLS]) differ from the plain ViT's, and every
/// block's attention rows are probabilities.
#[test]
fn trace_of_coin_starts_after_the_injection() {
    tch::set_num_threads(1);
    let vs_coin = nn::VarStore::new(Device::Cpu);
    let enc_coin = build_encoder_with(&tiny(Flavour::Timm, Addon::Coin), vs_coin.root()).unwrap();
    randomize_backbone(&vs_coin);
    let mut vs_plain = nn::VarStore::new(Device::Cpu);
    let enc_plain = build_encoder_with(&tiny(Flavour::Timm, Addon::None), vs_plain.root()).unwrap();
    vs_plain.copy(&vs_coin).unwrap();
    coinbench_models::no_grad(|| {
        let _ = vs_coin.variables()["coin.injector.gamma"].shallow_clone().fill_(0.5);
    });
    let x = images(2, 64);
    let (coin, plain) = coinbench_models::no_grad(|| (enc_coin.trace(&x).unwrap(), enc_plain.trace(&x).unwrap()));
    assert_eq!(coin.grid, (4, 4));
    assert_eq!((coin.blocks.len(), coin.attentions.len()), (2, 2));
    let cls = |t: &Tensor| t.narrow(1, 0, 1);
    let patches = |t: &Tensor| t.narrow(1, 1, 16);
    assert!(cls(&coin.embedded).equal(&cls(&plain.embedded)), "the injection leaves [CLS] alone");
    assert!(
        rel_err(&patches(&coin.embedded), &patches(&plain.embedded)) > 1e-3,
        "the injection changes the patch tokens"
    );
    assert!(rel_err(&coin.blocks[1], &plain.blocks[1]) > 1e-3);
    for a in &coin.attentions {
        assert_eq!(a.size(), [2, 4, 17, 17]);
        let row_sums = a.sum_dim_intlist(-1, false, Kind::Float);
        assert!((row_sums - 1.0).abs().max().double_value(&[]) < 1e-5);
    }
    assert_eq!(BlockTrace::patch_grid(&coin.blocks[0], coin.grid).size(), [2, 64, 4, 4]);
}
