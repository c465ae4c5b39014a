mod common;

use coinbench_report::{build_tables, load_runs, Paper, Problem, TableOptions};

#[test]
fn print_tables_draft() {
    let dir = tempfile::tempdir().unwrap();
    let bad = common::write_fixture(dir.path());
    let (runs, warnings) = load_runs(dir.path());
    for w in &warnings { println!("WARN {w}"); }
    let sets = build_tables(&runs, Paper::embedded(), TableOptions::default());
    for s in &sets {
        println!("=====\n{}\n=====\n{}\n=====\n{}\n=====\n{}", s.main_markdown(), s.per_task_markdown(), s.main_latex(), s.per_task_latex());
    }
    let _ = (bad, Problem::NoSchema);
}
