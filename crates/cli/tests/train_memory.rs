//! The training child of `bench perf`'s memory measurement, run as the benchmark runs
//! it: a few finetuning steps on a store, one JSON line with the peak RSS. Pieces of a
//! batch must lower the peak (activations scale with the piece, not the batch).

use std::process::Command;

use coinbench_core::TaskSpec;
use coinbench_train::bench::write_synthetic_store;

fn peak_rss_gb(store: &std::path::Path, micro_batch: Option<usize>) -> f64 {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_coinbench"));
    cmd.args(["bench", "train-memory", "--store"]).arg(store);
    cmd.args(["--model", "vit-ti16", "--batch", "8", "--steps", "1"]);
    if let Some(m) = micro_batch {
        cmd.args(["--micro-batch", &m.to_string()]);
    }
    let out = cmd.output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let line = String::from_utf8(out.stdout).unwrap();
    let point: serde_json::Value = serde_json::from_str(line.trim()).unwrap();
    assert_eq!(point["store_frames"], 300);
    assert_eq!(point["micro_batch"], micro_batch.map_or(serde_json::Value::Null, |m| m.into()));
    point["peak_rss_gb"].as_f64().unwrap()
}

#[test]
fn micro_batches_lower_the_peak_memory_of_finetuning() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    write_synthetic_store(&store, &TaskSpec::load("metaworld-drawer-open").unwrap(), 300, 100).unwrap();
    let whole = peak_rss_gb(&store, None);
    let pieces = peak_rss_gb(&store, Some(2));
    // 24 images keep ~0.8 GB of ViT-Ti activations, pieces of 6 images a quarter of that.
    assert!(
        pieces < whole - 0.3,
        "peak {pieces:.2} GB in pieces of 2 samples against {whole:.2} GB for whole batches of 8"
    );
}
