//! The `coinbench` binary as users run it: listings, renders and its errors.

use std::process::Command;

fn coinbench() -> Command {
    Command::new(env!("CARGO_BIN_EXE_coinbench"))
}

#[test]
fn tasks_lists_the_twelve_tasks() {
    let out = coinbench().arg("tasks").output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    let rows: Vec<&str> = text.lines().skip(1).collect();
    assert_eq!(rows.len(), 12, "{text}");
    assert!(rows[0].starts_with("adroit-pen") && rows[11].starts_with("dmc-cheetah-run"), "{text}");
    assert!(text.contains("vil_camera") && text.contains("normalized_return"), "{text}");
}

#[test]
fn unknown_task_names_the_valid_ones() {
    let dir = tempfile::tempdir().unwrap();
    let out = coinbench().args(["render", "adroit-door", "--out"]).arg(dir.path().join("x.png")).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(err.contains("unknown task `adroit-door`") && err.contains("metaworld-assembly"), "{err}");
}

#[test]
fn render_writes_the_policy_view_from_any_directory() {
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("reacher.png");
    let out = coinbench()
        .current_dir(dir.path())
        .env_remove("COINBENCH_ROOT")
        .args(["render", "dmc-reacher-easy", "--seed", "3", "--fast", "--out"])
        .arg(&png)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&png).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!((info.width, info.height), (224, 224));
    let pixels = &buf[..info.buffer_size()];
    assert!(pixels.iter().any(|&p| p != pixels[0]), "the render is one colour");
}

#[test]
fn missing_setup_says_to_run_make_setup() {
    let dir = tempfile::tempdir().unwrap();
    let out = coinbench()
        .env_remove("COINBENCH_SITE_PACKAGES")
        .env("COINBENCH_VENV", dir.path().join("no-venv"))
        .args(["render", "dmc-reacher-easy", "--out"])
        .arg(dir.path().join("x.png"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(err.contains("make setup"), "{err}");
}
