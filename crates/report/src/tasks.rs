//! The protocol's tasks as the report orders and names them, read from the task
//! specs (`envs/*.json`, the one place a task's id, domain, paper name, metric and
//! column order are written).
//!
//! The report works from the fields of the result files alone; the specs only fix
//! the order of columns, the paper's column names and how many tasks a domain has,
//! so that a domain with a missing task is shown as incomplete. Tasks or domains
//! outside them are still reported, after the known ones.

use std::sync::OnceLock;

use coinbench_core::{all_tasks, Domain, TaskSpec};

/// Every task spec, in the paper's column order. A spec directory that cannot be
/// read is reported once on stderr; the report then treats every task as unknown.
pub fn known_tasks() -> &'static [TaskSpec] {
    static TASKS: OnceLock<Vec<TaskSpec>> = OnceLock::new();
    TASKS.get_or_init(|| {
        all_tasks().unwrap_or_else(|err| {
            eprintln!("warning: the task specs cannot be read ({err}); tables list tasks in file order");
            Vec::new()
        })
    })
}

pub fn known_task(id: &str) -> Option<&'static TaskSpec> {
    known_tasks().iter().find(|t| t.id == id)
}

/// The protocol's tasks of a domain, in column order.
pub fn known_tasks_of(domain: Domain) -> impl Iterator<Item = &'static TaskSpec> {
    known_tasks().iter().filter(move |t| t.domain == domain)
}
