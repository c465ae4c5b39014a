//! The plots are written, as PNG and SVG, and are not blank.

mod common;

use coinbench_report::{build_tables, load_runs, plot_domain_bars, plot_learning_curves, Paper, TableOptions};
use std::path::Path;

fn assert_real_png(path: &Path) {
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    let pixels = &buf[..info.buffer_size()];
    let channels = info.color_type.samples();
    let first = &pixels[..channels];
    let differing = pixels.chunks(channels).filter(|p| *p != first).count();
    assert!(differing > 1000, "{}: only {differing} pixels differ from the first", path.display());
}

#[test]
fn curves_and_bars_are_written_and_not_empty() {
    let dir = tempfile::tempdir().unwrap();
    common::write_fixture(&dir.path().join("runs"));
    let runs_dir = dir.path().join("runs");
    // Two seeds of one row have metrics logs (a frozen encoder: no encoder rate on one).
    for (seed, encoder_lr) in [(100, "1e-4"), (200, "null")] {
        let lines: String = (1..=8)
            .map(|e| {
                let loss = 0.5 / e as f64;
                format!("{{\"epoch\":{e},\"mean_loss\":{loss},\"policy_lr\":0.001,\"encoder_lr\":{encoder_lr}}}\n")
            })
            .collect();
        let log = runs_dir.join(format!("paper/adroit-pen/mvp-finetuned-coin/seed{seed}.metrics.jsonl"));
        std::fs::write(log, lines).unwrap();
    }
    let (runs, _) = load_runs(&runs_dir);
    let out =
        std::env::var_os("COINBENCH_KEEP_PLOTS").map_or_else(|| dir.path().join("plots"), std::path::PathBuf::from);

    let curves = plot_learning_curves(&runs, &runs_dir, &out).unwrap();
    // 7 (preset, task, row) groups in the fixture (paper: pen ×3 rows, relocate ×2, walker stand; smoke: pen), two formats each.
    assert_eq!(curves.len(), 14, "{curves:?}");
    let curve = out.join("paper/curves/adroit-pen/mvp-finetuned-coin.png");
    assert!(curves.contains(&curve), "{curves:?}");
    // A row with metrics logs gets the loss and learning-rate panels below its scores.
    let height = |p: &Path| {
        png::Decoder::new(std::io::BufReader::new(std::fs::File::open(p).unwrap())).read_info().unwrap().info().height
    };
    assert_eq!(height(&curve), 800);
    assert_eq!(height(&out.join("paper/curves/adroit-pen/mvp-finetuned.png")), 500, "no logs, no panels");
    let svg = std::fs::read_to_string(curve.with_extension("svg")).unwrap();
    assert!(svg.contains("training loss") && svg.contains("learning rate") && svg.contains("encoder"), "panels");

    let sets = build_tables(&runs, Paper::embedded(), TableOptions::default());
    let mut bars = Vec::new();
    for set in &sets {
        bars.extend(plot_domain_bars(set, &out).unwrap());
    }
    // paper: Adroit and DMC have results; smoke: Adroit.
    assert!(bars.contains(&out.join("paper/bars/adroit.png")), "{bars:?}");
    assert!(bars.contains(&out.join("paper/bars/dmc.svg")), "{bars:?}");
    assert_eq!(bars.len(), 6, "{bars:?}");

    for path in curves.iter().chain(&bars) {
        let size = std::fs::metadata(path).unwrap().len();
        assert!(size > 2000, "{} is only {size} bytes", path.display());
        match path.extension().and_then(|e| e.to_str()) {
            Some("png") => assert_real_png(path),
            Some("svg") => {
                let text = std::fs::read_to_string(path).unwrap();
                assert!(text.contains("<svg") && text.contains("<text"), "{}", path.display());
            }
            other => panic!("unexpected file {other:?}"),
        }
    }
    // No temporary files left beside the figures.
    let leftovers: Vec<_> = std::fs::read_dir(out.join("paper/bars"))
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with('.'))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}
